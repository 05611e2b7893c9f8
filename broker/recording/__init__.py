"""Recordings of runs: MCAP files of JSON messages, the recorder that writes them, its live view.

The MCAP logs
    ``writer`` (LogWriter: JSON channels, raw payloads, durability), ``reader`` (read back, also
    a file whose writer crashed), ``recover`` (rewrite such a file as a finished one).
The recorder
    ``layout`` (what a recording holds: topics, schemas, the JSON of wire messages, metadata),
    ``channels`` (the derived Foxglove scene, frame, log and plot channels), ``panels`` (the
    viewer layout shipped beside every recording), ``live`` (the live view on the Foxglove
    WebSocket protocol, reachable with either subprotocol name), ``recorder`` (the bookkeeping:
    decode, write, count, derive; no Zenoh), ``opening`` (what a recording is opened with: the
    options, their checks, the run's metadata, the new file), ``loop`` (the process:
    subscriptions, ready byte, drain, finish).

Nothing is imported here: reading a log needs neither Zenoh nor the recorder.
"""
