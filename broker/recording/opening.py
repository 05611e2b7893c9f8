"""What a recording is opened with: the recorder's options, their checks, the run's metadata.

:class:`RecorderOptions` says what :func:`.loop.record` records, where to and how it stops;
:func:`check_options` checks them, :func:`earlier_segments` and :func:`faults_path` find the
segments a recording continues and the fault log it watches; :func:`open_recording` creates the
MCAP file with the run's metadata and returns the :class:`.recorder.Recorder` writing to it.
"""

from __future__ import annotations

import json
import re
import time
from dataclasses import dataclass, field
from pathlib import Path

from deepteams.broker.recording.layout import META_RUN, META_SCENARIO, SCENARIO_ATTACHMENT
from deepteams.broker.recording.panels import LAYOUT_NAME, layout_path, viewer_layout, write_layout
from deepteams.broker.recording.recorder import Recorder
from deepteams.broker.recording.writer import LogWriter
from deepteams.common.errors import ConfigError, ProtocolError
from deepteams.common.model.scenario import load_text
from deepteams.common.runtime.rundir import RunDir
from deepteams.common.wire import VERSION, Keys

__all__ = ["RecorderOptions", "open_recording", "check_options", "MODES", "JOURNAL_ENV",
           "earlier_segments", "faults_path"]

MODES = ("client", "peer", "router")

JOURNAL_ENV = "DEEPTEAMS_RECORDER_JOURNALS"
"""Environment variable: ``0`` keeps a recorder from taking what it missed from the processes'
journals at its end (:func:`.loop.from_journals`; for fault studies and tests, with
``DEEPTEAMS_PUBLISHER_CACHE=0`` to see what a crash loses without them)."""

_SEGMENT = re.compile(r"run\.[0-9]+\.mcap")



@dataclass
class RecorderOptions:
    """What :func:`.loop.record` records, where to, and how it stops.

    ``scenario_text`` (the TOML), ``scenario_name`` and ``overrides`` (dotted keys as for
    ``load_text``, e.g. ``{"team.n": 6, "team.T": 30}``) describe the scenario; with them the
    log alone can be analyzed. ``params``: any JSON-able run parameters. ``wait_s``: in client
    mode, keep trying to reach the router this long, quickly (0: the clients' default, retrying
    for 60 s with back-off: deepteams.common.runtime.bus.CONNECT_TIMEOUT_MS).
    ``foxglove_port``: also serve the JSON and derived channels live on the Foxglove WebSocket
    protocol on 127.0.0.1 (0 picks a free port, printed with the ready line of the CLI).
    ``earlier``: the segments this recording continues (a restarted recorder's predecessors;
    what they hold counts as recorded and is not written again); None: found by name, for an
    ``out`` named ``<stem>.<k>.mcap`` the existing ``<stem>.mcap`` .. ``<stem>.<k-1>.mcap``
    (:func:`earlier_segments`). ``faults``: a JSON file of a list of fault entries, or a
    journal whose fact ``faults`` is one (the supervisor's, ``RUN_DIR/state/supervisor.jnl``),
    whose new or changed entries go on the log channel; None: the supervisor's journal of the
    run directory of ``out``; ``False``: none. A SIGKILLed recorder loses what it had not
    written; its successor gets it from the publishers' caches and, at its end, from the
    processes' journals (:func:`.loop.from_journals`).
    """

    run: str
    connect: list[str]
    out: Path
    scenario_text: str = ""
    params: dict = field(default_factory=dict)
    ready_fd: int | None = None
    report_path: Path | None = None
    quiet_s: float = 0.5
    finish_timeout: float = 10.0
    mode: str = "client"
    scenario_name: str = "scenario"
    overrides: dict = field(default_factory=dict)
    listen: list[str] = field(default_factory=list)
    wait_s: float = 0.0
    overwrite: bool = False
    foxglove_port: int | None = None
    state: Path | None = None  # a supervised run: the recorder's journal (RUN_DIR/state), its reports
    segment: int = 0  # ... and which segment of the run's recording this recorder writes
    earlier: list[Path] | None = None
    faults: Path | None | bool = None
    until_stop: bool = False  # also finish on the run's own stop (the cloud server's ctl/stop)


def earlier_segments(out: Path) -> list[Path]:
    """The segments before ``out`` = ``<stem>.<k>.mcap`` (k >= 1) that exist, in order."""
    parts = Path(out).name.split(".")
    if len(parts) != 3 or parts[2] != "mcap" or not parts[1].isdigit() or int(parts[1]) < 1:
        return []
    names = [f"{parts[0]}.mcap", *(f"{parts[0]}.{j}.mcap" for j in range(1, int(parts[1])))]
    return [p for p in (Path(out).with_name(nm) for nm in names) if p.is_file()]


def faults_path(opts: RecorderOptions) -> Path | None:
    """The fault log the recorder watches (see :class:`RecorderOptions`), or None."""
    if opts.faults is False:
        return None
    if opts.faults is None or opts.faults is True:
        return RunDir(Path(opts.out).parent).supervisor
    return Path(opts.faults)


def check_options(opts: RecorderOptions) -> Keys:
    """The run's keys; ConfigError for an unknown mode, negative seconds or a bad run id."""
    if opts.mode not in MODES:
        raise ConfigError("mode", f"expected one of {', '.join(MODES)}, found {opts.mode!r}")
    for name in ("quiet_s", "finish_timeout", "wait_s"):
        value = getattr(opts, name)
        if not value >= 0:
            raise ConfigError(name, f"expected seconds >= 0, found {value!r}")
    try:
        return Keys(opts.run)
    except ProtocolError as e:
        raise ConfigError("run", str(e)) from e


def _metadata(opts: RecorderOptions, keys: Keys, started_ns: int) -> dict[str, dict[str, str]]:
    try:
        params = json.dumps(opts.params, sort_keys=True, default=str)
        overrides = json.dumps(opts.overrides, sort_keys=True)
    except (TypeError, ValueError) as e:
        raise ConfigError("params", f"must be JSON-serializable: {e}") from e
    meta = {
        META_RUN: {
            "run": opts.run, "keys": keys.all, "wire_version": str(VERSION), "params": params,
            # "recorder" names the producer as logs have always named it (kept for readers).
            "started_ns": str(started_ns), "recorder": "deepteams.broker.recorder",
        }
    }
    if opts.scenario_text:
        # The TOML itself is the attachment (stored once; scenario_from_metadata reads it).
        meta[META_SCENARIO] = {"name": opts.scenario_name, "overrides": overrides,
                               "attachment": SCENARIO_ATTACHMENT}
    return meta


def open_recording(opts: RecorderOptions) -> Recorder:
    """A new MCAP file at ``opts.out`` with the run's metadata, and the Recorder writing to it.

    No Zenoh here: feed it with :meth:`Recorder.on_sample`, end with :meth:`Recorder.finish`.
    Also writes the viewer layout beside the file (:func:`.panels.layout_path`; attached to the
    file too) and the ``world`` frame (``/deepteams/tf``) as the first message.
    """
    keys = check_options(opts)
    sc = (load_text(opts.scenario_text, name=opts.scenario_name, overrides=dict(opts.overrides))
          if opts.scenario_text else None)
    started = time.time_ns()
    meta = _metadata(opts, keys, started)
    out = Path(opts.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    log = LogWriter(out, overwrite=opts.overwrite)
    consensus = opts.params.get("mode") == "consensus"
    layout = viewer_layout(sc, consensus=consensus)
    try:
        for name, data in meta.items():
            log.add_metadata(name, data)
        if opts.scenario_text:
            log.add_attachment(SCENARIO_ATTACHMENT, "application/toml", opts.scenario_text.encode(), started)
        log.add_attachment(LAYOUT_NAME, "application/json", json.dumps(layout, indent=1).encode(),
                           started)
        if not _SEGMENT.fullmatch(Path(out).name):  # a later segment's layout is the first's
            write_layout(layout_path(out), layout)
        rec = Recorder(log, keys, sc, started_ns=started, edges=opts.params.get("edges"),
                       from_states=opts.params.get("mode") in ("consensus", "predicted"))
        rec.start_frame(started)
        rec.earlier = list(earlier_segments(out) if opts.earlier is None else opts.earlier)
    except BaseException:
        log.finish()
        raise
    return rec
