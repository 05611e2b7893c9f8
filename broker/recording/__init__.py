"""Recordings of runs: MCAP files of JSON messages, the recorder that writes them, its live view.

``writer``, ``reader`` and ``recover`` write, read and repair the MCAP logs of JSON messages;
the recorder's modules build on them.
"""
