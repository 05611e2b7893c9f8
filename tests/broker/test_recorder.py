"""The recorder: what it wrote against what the senders say they published, Foxglove conformance,
malformed samples, the tail after the stop signal, and SIGKILL followed by ``log recover``."""

from __future__ import annotations

import json
import signal
import time
from collections import defaultdict
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh
from broker_procs import (
    LOGCLI,
    NODE_DIR,
    Procs,
    RecordedRun,
    cloud_points,
    new_run_id,
    run_cli,
    simulated_samples,
    validate,
)

from deepteams.agents.summary import server_report
from deepteams.broker import foxglove
from deepteams.broker.recording.layout import (
    LOG_TOPIC,
    META_REPORT,
    PLOT_COST_TOPIC,
    PLOT_DEEP_TOPIC,
    RAW_PREFIX,
    SCENE_TOPIC,
    SWARM_TOPIC,
    key_kind,
    raw_key,
    raw_topic,
    scenario_from_metadata,
    schema_name,
    wire_json,
    wire_schema,
)
from deepteams.broker.recording.loop import record
from deepteams.broker.recording.opening import RecorderOptions, open_recording
from deepteams.broker.recording.reader import is_finished, read_attachments, read_messages, read_metadata
from deepteams.broker.recording.writer import RAW_SCHEMA_NAME, LogWriter, decode_raw
from deepteams.broker.replay import iter_raw
from deepteams.common.errors import ConfigError, ProtocolError
from deepteams.common.model.cost import team_cost
from deepteams.common.model.scenario import load
from deepteams.common.runtime.bus import free_endpoint, make_config
from deepteams.common.runtime.views import result_npz
from deepteams.common.wire import (
    CLOUD,
    MESSAGE_TYPES,
    Control,
    Deep,
    Event,
    Keys,
    Report,
    State,
    decode,
    encode,
)

processes = pytest.mark.processes


# --- pure parts -------------------------------------------------------------------------


def test_wire_schemas_describe_every_message_type() -> None:
    for cls in MESSAGE_TYPES.values():
        schema = wire_schema(cls)
        assert schema["type"] == "object" and schema["title"] == schema_name(cls)
        assert set(schema["required"]) == set(schema["properties"])
        assert list(schema["properties"])[6:] == list(cls.KINDS)
    st = State(3, 7, 8, 1_700_000_000_000_000_001, x=(0.1, 1 / 3), contrib=(0.2, 0.4), u_prev=(0.0, -1.0))
    js = wire_json(st)
    assert js["type"] == "State" and js["x"] == [0.1, 1 / 3] and js["stamp_ns"] == st.stamp_ns
    assert set(js) == set(wire_schema(State)["properties"])


def test_key_kind_names_the_type_and_sender_of_every_key() -> None:
    keys = Keys("r1")
    assert key_kind(keys, keys.state(4)) == (State, 4)
    assert key_kind(keys, keys.deep) == (Deep, CLOUD)
    assert key_kind(keys, keys.report(CLOUD)) == (Report, CLOUD)
    assert key_kind(keys, keys.event(CLOUD)) == (Event, CLOUD)
    assert key_kind(keys, keys.ctl("stop")) == (Control, None)
    assert key_kind(keys, "deepteams/r1/agent/x/state") == (None, None)
    assert key_kind(keys, "deepteams/other/cloud/deep") == (None, None)


def test_options_are_checked(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="mode"):
        record(RecorderOptions("r", ["tcp/127.0.0.1:1"], tmp_path / "a.mcap", mode="bridge"))
    with pytest.raises(ConfigError, match="run"):
        record(RecorderOptions("a/b", ["tcp/127.0.0.1:1"], tmp_path / "a.mcap"))
    with pytest.raises(ConfigError, match="connect"):
        record(RecorderOptions("r", [], tmp_path / "a.mcap"))
    assert not (tmp_path / "a.mcap").exists()


def test_recorder_without_zenoh_rebuilds_the_simulated_run(tmp_path: Path) -> None:
    sc = load("example1-attacked", overrides={"team.n": 5, "team.T": 12})
    keys = Keys("sim")
    res, samples = simulated_samples(sc, keys)
    rec = open_recording(RecorderOptions("sim", [], tmp_path / "sim.mcap", scenario_text=sc.source,
                                         scenario_name=sc.name, overrides={"team.n": 5, "team.T": 12}))
    for t, (key, payload) in enumerate(samples):
        rec.on_sample(1_000 + t, key, payload)
    report = rec.finish(drain="test")
    assert report["complete"] and report["totals"]["missing"] == 0
    assert report["totals"]["written"] == len(samples) and report["totals"]["malformed"] == 0
    meta = read_metadata(tmp_path / "sim.mcap")
    assert "toml" not in meta["deepteams.scenario"]  # the scenario is stored once: the attachment
    rebuilt = scenario_from_metadata(meta, tmp_path / "sim.mcap")
    assert rebuilt is not None and rebuilt.n == 5 and rebuilt.T == 12 and rebuilt.source == sc.source
    scenes = [m.message for m in read_messages(tmp_path / "sim.mcap", topics=[SCENE_TOPIC])]
    assert len(scenes) == sc.T
    attacked = set(sc.attacked_agents)
    assert attacked
    red = dict(zip("rgba", foxglove.SceneStyle().attacked_color, strict=True))
    last = {e["id"]: e for e in scenes[-1]["entities"]}
    assert {i for i in last if i.startswith("agent/")} == {f"agent/{i}" for i in attacked}
    for i in attacked:  # a red sphere each, over the swarm's cloud
        sphere = last[f"agent/{i}"]["spheres"][0]
        assert sphere["color"] == red
        assert [sphere["pose"]["position"][c] for c in "xy"] == list(res.x[-1, i])
    clouds = [m.message for m in read_messages(tmp_path / "sim.mcap", topics=[SWARM_TOPIC])]
    assert len(clouds) == sc.T
    cloud = cloud_points(clouds[-1])  # every agent, at float32, the attacked ones red
    assert cloud["xyz"][:, :2] == pytest.approx(res.x[-1].astype(np.float32), abs=0)
    assert [tuple(c) == (230, 26, 26, 255) for c in cloud["rgba"]] == [i in attacked for i in range(sc.n)]
    assert [last["target"]["spheres"][0]["pose"]["position"][c] for c in "xy"] == list(sc.s[-1])
    costs = [m.message for m in read_messages(tmp_path / "sim.mcap", topics=[PLOT_COST_TOPIC])]
    assert [c["step"] for c in costs] == list(range(sc.T))
    assert costs[-1]["team_cost_so_far"] == pytest.approx(team_cost(sc, res.x, res.u), rel=1e-12)
    logs = [m.message for m in read_messages(tmp_path / "sim.mcap", topics=[LOG_TOPIC])]
    assert logs[0]["level"] == foxglove.LogLevel.WARNING and "attacked" in logs[0]["message"]


# --- a real run -------------------------------------------------------------------------


@processes
def test_every_published_message_is_written(recorded_run: RecordedRun) -> None:
    report = recorded_run.report
    assert report["complete"] and report["drain"] == "complete"
    n, T = recorded_run.scenario.n, recorded_run.scenario.T
    assert report["senders_reported"] == [CLOUD, *range(n)]
    for key, ch in report["channels"].items():
        assert ch["published"] is not None, key
        assert ch["written"] == ch["published"] and ch["missing"] == 0 and ch["seq_gaps"] == 0, key
    keys = Keys(recorded_run.run)
    written = {key: ch["written"] for key, ch in report["channels"].items()}
    for i in range(n):  # exact where the protocol fixes the count
        assert (written[keys.state(i)], written[keys.report(i)]) == (T, 1), i
        assert written[keys.register(i)] >= 1, i  # retried with back-off when unanswered
    assert (written[keys.deep], written[keys.params], written[keys.report(CLOUD)]) == (T, 1, 1)
    assert report["totals"]["written"] == report["totals"]["published"] == sum(written.values())
    assert is_finished(recorded_run.mcap)
    assert json.loads(read_metadata(recorded_run.mcap)[META_REPORT]["report"])["totals"] == report["totals"]
    att = {a.name: a for a in read_attachments(recorded_run.mcap)}
    assert set(att) == {"scenario.toml", "layout.json"}
    assert att["scenario.toml"].data.decode() == recorded_run.scenario.source
    assert json.loads(att["layout.json"].data) == json.loads((recorded_run.dir / "layout.json").read_text())
    assert "0 missing" in recorded_run.recorder_out
    # Independently of the Reports: the senders' own counters, from their result files.
    own: dict[str, int] = {}
    metas = [server_report(recorded_run.dir)]
    for i in range(n):
        with result_npz(recorded_run.dir, i) as z:
            metas.append(json.loads(str(z["meta"])))
    for meta in metas:
        for key, c in meta["per_key"].items():
            own[key] = own.get(key, 0) + c["messages"]
    assert {k: c["written"] for k, c in report["channels"].items()} == own


@processes
def test_json_channels_mirror_the_raw_payloads(recorded_run: RecordedRun) -> None:
    keys = Keys(recorded_run.run)
    typed: dict[str, list] = defaultdict(list)
    raw: dict[str, list] = defaultdict(list)
    for m in read_messages(recorded_run.mcap):
        if m.schema_name == RAW_SCHEMA_NAME:
            raw[raw_key(m.topic)].append((m.log_time_ns, m.publish_time_ns, m.sequence,
                                                     decode_raw(m.message)))
        elif m.schema_name.startswith("deepteams.wire."):
            typed[m.topic].append((m.log_time_ns, m.publish_time_ns, m.sequence, m.message))
    assert set(typed) == set(raw) and len(typed) == len(recorded_run.report["channels"])
    for key, rows in typed.items():
        assert len(rows) == len(raw[key])
        for (t, pub, seq, js), (t2, pub2, seq2, payload) in zip(rows, raw[key], strict=True):
            msg = decode(payload, expect=key_kind(keys, key)[0])
            assert (t, pub, seq) == (t2, pub2, seq2) == (t, msg.stamp_ns, msg.seq)
            assert js == wire_json(msg)
    scenes = list(read_messages(recorded_run.mcap, topics=[SCENE_TOPIC, PLOT_DEEP_TOPIC]))
    assert len(scenes) == 2 * recorded_run.scenario.T


@processes
def test_foxglove_reads_and_validates_the_recording(recorded_run: RecordedRun, node: str) -> None:
    rc, report = validate(node, recorded_run.mcap, "--require-indexed")
    assert (rc, report["errors"], report["reader"], report["finished"]) == (0, [], "indexed", True)
    assert report["validated"] == report["messages"] > 0
    topics = {m.topic: m.schema_name for m in read_messages(recorded_run.mcap)}
    assert topics[SCENE_TOPIC] == foxglove.SCENE_UPDATE and topics[LOG_TOPIC] == foxglove.LOG


def _client(endpoint: str) -> zenoh.Session:
    return zenoh.open(make_config("client", connect=[endpoint]))


def wait_on_disk(path: Path, ready, timeout: float, what: str) -> list:
    """Poll the recorder's unfinished file until ``ready(messages)``; returns the messages.
    The recorder closes a chunk after 50 ms without traffic, so what it received shows up."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        messages = list(read_messages(path)) if path.exists() and path.stat().st_size else []
        if ready(messages):
            return messages
        time.sleep(0.02)
    raise AssertionError(f"{path}: no {what} on disk within {timeout} s")


@processes
def test_malformed_samples_are_kept_raw_and_the_tail_is_not_dropped(procs: Procs, tmp_path: Path) -> None:
    endpoint, run = free_endpoint(), new_run_id("bad")
    keys = Keys(run)
    out, report_path = tmp_path / "bad.mcap", tmp_path / "bad.json"
    raw_state = raw_topic(keys.state(0))
    procs.router(endpoint)
    # The Report below claims a registration that never comes, so the drain cannot complete:
    # it lasts until the second signal (the finish timeout is only a backstop).
    rec = procs.recorder(endpoint, run, out, "--report", str(report_path), "--finish-timeout", "60",
                         "--quiet", "0.3")
    garbage = [b"\xc1not msgpack", msgpack.packb([99, 1, 0, 0, 1, 0]),
               encode(State(1, 0, 1, 5, x=(0.0, 0.0), contrib=(0.0, 0.0), u_prev=(0.0, 0.0)))]  # wrong sender

    def state(step: int) -> bytes:
        return encode(State(0, step, step, time.time_ns(), x=(1.0, 2.0), contrib=(1.0, 2.0),
                            u_prev=(0.0, 0.0)))

    def raws(messages: list) -> list[bytes]:
        return [decode_raw(m.message) for m in messages if m.topic == raw_state]

    report = encode(Report(0, -1, 1, time.time_ns(), per_key=json.dumps(
        {keys.state(0): 5, keys.register(0): 1, keys.report(0): 1})))
    sent = [*garbage, state(1)]
    with _client(endpoint) as session:
        for payload in sent:
            session.put(keys.state(0), payload)
        session.put(keys.report(0), report)
        wait_on_disk(out, lambda ms: len(raws(ms)) == 4 and any(m.topic == keys.report(0) for m in ms),
                     30, "4 state samples and the Report")
        rec.proc.send_signal(signal.SIGINT)
        sent.append(state(2))
        session.put(keys.state(0), sent[-1])  # after the stop signal: still recorded
        wait_on_disk(out, lambda ms: len(raws(ms)) == 5, 30, "the state sample sent after the stop")
    assert rec.proc.poll() is None  # still draining: the Report is not satisfied
    code, _, err = rec.stop(signal.SIGINT, timeout=30)  # the second signal ends the drain
    assert code == 0, err
    rep = json.loads(report_path.read_text())
    state_ch = rep["channels"][keys.state(0)]
    assert (state_ch["written"], state_ch["malformed"], state_ch["missing"]) == (5, 3, 0)
    assert rep["channels"][keys.register(0)] == {
        "written": 0, "published": 1, "missing": 1, "malformed": 0, "bytes": 0, "seq_gaps": 0,
        "duplicates": 0, "earlier": 0}
    assert rep["drain"] == "second signal" and not rep["complete"]
    assert rep["totals"]["malformed"] == 3
    assert raws(list(read_messages(out))) == sent
    typed = [m.message for m in read_messages(out, topics=[keys.state(0)])]
    assert [m["step"] for m in typed] == [1, 2]
    warnings = [m.message["message"] for m in read_messages(out, topics=[LOG_TOPIC])]
    assert sum("malformed sample" in w for w in warnings) == 3
    with pytest.raises(ProtocolError):
        decode(sent[0])


@processes
def test_sigkill_leaves_a_recoverable_file(recorded_run: RecordedRun, procs: Procs, tmp_path: Path,
                                          node: str) -> None:
    endpoint = free_endpoint()
    out = tmp_path / "killed.mcap"
    procs.router(endpoint)
    rec = procs.recorder(endpoint, recorded_run.run, out)
    states = f"deepteams/{recorded_run.run}/agent/*/state"  # the dense part, over and over
    original: dict[str, list[bytes]] = defaultdict(list)
    for s in iter_raw(recorded_run.mcap, pattern=states):
        original[s.key].append(s.payload)
    one_pass = sum(map(len, original.values()))
    replay = procs.start([*LOGCLI, "replay", str(recorded_run.mcap), "--connect", endpoint,
                          "--topics", states, "--loop"])
    # Kill once more than one pass of the replay is on disk (seen in the unfinished file).
    before = wait_on_disk(out, lambda ms: sum(m.topic.startswith(RAW_PREFIX) for m in ms) > one_pass,
                          60, "more than one pass of the replay")
    rec.proc.send_signal(signal.SIGKILL)
    rec.wait(10)
    replay.stop(signal.SIGINT)
    assert not is_finished(out)
    kept = list(read_messages(out))
    # Every complete chunk survives: nothing that was readable before the kill is lost.
    # (How much a SIGKILL loses in time: benchmarks/bench_crash_loss.py.)
    assert len(kept) >= len(before)
    assert [(m.topic, m.sequence, m.log_time_ns) for m in kept[:len(before)]] == [
        (m.topic, m.sequence, m.log_time_ns) for m in before]
    rc, report = validate(node, out)
    assert (rc, report["errors"], report["reader"]) == (0, [], "stream")
    recovered = tmp_path / "recovered.mcap"
    code, stdout, err = run_cli("log", "recover", str(out), "--out", str(recovered), timeout=60)
    assert code == 0, err
    assert "(truncated)" in stdout
    assert is_finished(recovered) and len(list(read_messages(recovered))) == len(kept)
    rc, report = validate(node, recovered, "--require-indexed")
    assert (rc, report["errors"], report["reader"]) == (0, [], "indexed")
    # What survived is, per key, the original payloads over and over, in order.
    got: dict[str, list[bytes]] = defaultdict(list)
    for s in iter_raw(recovered):
        if s.payload is not None:
            got[s.key].append(s.payload)
    assert set(got) == set(original)
    assert sum(map(len, got.values())) > one_pass  # more than one pass was recorded
    for key, payloads in got.items():
        assert payloads == (original[key] * (len(payloads) // len(original[key]) + 1))[: len(payloads)]


def test_a_recording_cannot_overwrite_a_file_by_accident(tmp_path: Path) -> None:
    path = tmp_path / "x.mcap"
    with LogWriter(path) as log:
        log.add_metadata("x", {"a": "b"})
    from deepteams.common.errors import LogError

    with pytest.raises(LogError, match="exists"):
        open_recording(RecorderOptions("r", [], path))
    assert read_metadata(path) == {"x": {"a": "b"}}


LIVE_CLIENT = r"""
// A Foxglove WebSocket client (Node's own WebSocket): subscribe to the wanted topics, validate
// every message of a foxglove.* schema against @foxglove/schemas, print one JSON line.
import Ajv from "ajv";
import addFormats from "ajv-formats";
import official from "@foxglove/schemas/jsonschema.js";
const [url, topicList, wantedCount] = process.argv.slice(1);
const topics = topicList.split(",");
const ajv = new Ajv({ allErrors: true, strict: true, strictTypes: false, strictTuples: false });
addFormats(ajv);
const channels = new Map();  // subscription id -> {topic, validate}
const counts = Object.fromEntries(topics.map((t) => [t, 0]));
const errors = [];
const advertised = new Map();  // topic -> channel
let subscribed = false;
let nextId = 1;
const ws = new WebSocket(url, ["foxglove.sdk.v1", "foxglove.websocket.v1"]);
ws.binaryType = "arraybuffer";
const finish = () => { console.log(JSON.stringify({ counts, errors })); process.exit(0); };
setTimeout(finish, 20000);
ws.onopen = () => console.log("connected");
ws.onmessage = (ev) => {
  if (typeof ev.data === "string") {
    const m = JSON.parse(ev.data);
    if (m.op !== "advertise") return;
    for (const c of m.channels) if (topics.includes(c.topic)) advertised.set(c.topic, c);
    if (subscribed || advertised.size < topics.length) return;
    subscribed = true;  // one subscribe op for all: quick successive ones were seen to get lost
    const subscriptions = [];
    for (const c of advertised.values()) {
      const id = nextId++;
      const validate = c.schemaName.startsWith("foxglove.")
        ? ajv.compile(official[c.schemaName.replace("foxglove.", "")]) : null;
      channels.set(id, { topic: c.topic, validate });
      subscriptions.push({ id, channelId: c.id });
    }
    ws.send(JSON.stringify({ op: "subscribe", subscriptions }));
    return;
  }
  const view = new DataView(ev.data);
  if (view.getUint8(0) !== 1) return;  // message data
  const sub = channels.get(view.getUint32(1, true));
  const message = JSON.parse(new TextDecoder().decode(new Uint8Array(ev.data, 13)));
  counts[sub.topic] += 1;
  if (sub.validate && !sub.validate(message)) {
    errors.push(`${sub.topic}: ${ajv.errorsText(sub.validate.errors)}`);
  }
  if (Object.values(counts).every((n) => n >= Number(wantedCount))) finish();
};
"""


@processes
def test_live_view_serves_the_channels_to_a_foxglove_client(recorded_run: RecordedRun, procs: Procs,
                                                           tmp_path: Path, node: str) -> None:
    endpoint = free_endpoint()
    procs.router(endpoint)
    rec = procs.recorder(endpoint, recorded_run.run, tmp_path / "live.mcap", "--foxglove", "0")
    port = int(rec.first_line.split("ws://127.0.0.1:")[1].split()[0])
    keys = Keys(recorded_run.run)
    topics = [SCENE_TOPIC, PLOT_DEEP_TOPIC, keys.deep]
    client = procs.start([node, "--experimental-websocket", "--input-type=module", "-e", LIVE_CLIENT,
                          f"ws://127.0.0.1:{port}", ",".join(topics), "5"], cwd=NODE_DIR)
    client.wait_line("connected", 20)
    # Over and over: what is logged before a subscription lands is not sent (a live view is
    # best effort), so keep traffic flowing until the client has seen every topic.
    replay = procs.start([*LOGCLI, "replay", str(recorded_run.mcap), "--connect", endpoint, "--speed", "4",
                          "--loop"])
    code, out, err = client.wait(30)
    assert code == 0, err
    result = json.loads(out.strip().splitlines()[-1])
    assert result["errors"] == [] and all(result["counts"][t] >= 5 for t in topics), result
    assert replay.stop(signal.SIGINT)[0] == 0
    assert rec.stop(signal.SIGINT)[0] == 0


@processes
def test_consensus_run_log_has_scenes_graph_and_consensus_error(procs: Procs, tmp_path: Path,
                                                                 node: str) -> None:
    """No cloud broadcast in consensus mode: the recorder draws each step from the states, with
    the communication graph as lines, and plots the consensus error of every round."""
    code, out, err = run_cli("run", "example1-constrained", "--n", "6", "--steps", "8", "--mode",
                             "consensus", "--topology", "ring", "--rounds", "3", "--out", str(tmp_path),
                             "--json", "--no-progress", timeout=120)
    assert code == 0, err[-2000:]
    summary = json.loads(out)
    assert summary["recording"]["complete"] and summary["recording"]["missing"] == 0
    scenes = [m.message for m in read_messages(tmp_path / "run.mcap", topics=[SCENE_TOPIC])]
    assert len(scenes) == 8
    graph = next(e for e in scenes[-1]["entities"] if e["id"] == "graph")
    assert len(graph["lines"][0]["indices"]) == 2 * 6  # a ring of 6: six edges, two ends each
    errors = [m.message for m in read_messages(tmp_path / "run.mcap",
                                               topics=["/deepteams/plot/consensus"])]
    assert [e["round"] for e in errors[:3]] == [0, 1, 2] and len(errors) == 8 * 3
    assert errors[2]["max_error"] < errors[0]["max_error"]  # the rounds contract
    code, result = validate(node, tmp_path / "run.mcap")
    assert code == 0 and result["error_count"] == 0, result


@processes
def test_hostile_batches_are_kept_raw_and_the_genuine_ones_drawn(procs: Procs, tmp_path: Path) -> None:
    """A real recorder of a real Zenoh session's genuine and hostile group batches: a wrong
    count, rows of the wrong length, NaN, another group's key, a sender that is not its
    group's first agent. None stops it; each is malformed and kept as sent; the genuine
    batches are recorded as their agents' states (analysis, the swarm's cloud)."""
    from broker_procs import cloud_points

    from deepteams.broker.analysis import analyze
    from deepteams.broker.recording.layout import SWARM_TOPIC
    from deepteams.common.wire import Batch

    endpoint, run = free_endpoint(), new_run_id("grp")
    keys = Keys(run)
    out, report_path = tmp_path / "grp.mcap", tmp_path / "grp.json"
    procs.router(endpoint)
    rec = procs.recorder(endpoint, run, out, "--report", str(report_path), "--scenario",
                         "example1-constrained", "--n", "4", "--steps", "2", "--quiet", "0.3")
    rows = np.array([[1.0, 2.0], [3.0, 4.0]])

    def batch(step: int, x: np.ndarray = rows, sender: int = 2, count: int = 2, partial=(2.0, 3.0)) -> bytes:
        return encode(Batch(sender, step, step + 1, time.time_ns(), count=count, x=x,
                            u_prev=np.zeros((len(x), 2)), partial=partial))

    nan = bytearray(batch(0))
    at = nan.index(np.float64(4.0).tobytes())
    nan[at:at + 8] = np.float64("nan").tobytes()  # one entry of x NaN
    hostile = [(keys.batch(2, 3), batch(0, count=3)), (keys.batch(2, 3), batch(0, x=rows[:1])),
               (keys.batch(2, 3), bytes(nan)), (keys.batch(0, 1), batch(0)),
               (keys.batch(2, 3), batch(0, sender=3)), (keys.batch(2, 3), batch(0, partial=(1.0,)))]
    genuine = [(keys.batch(2, 3), batch(0)), (keys.batch(2, 3), batch(1, x=rows + 1))]
    per_key = {keys.batch(2, 3): len(genuine) + 5, keys.batch(0, 1): 1, keys.group_report(2, 3): 1}
    report = encode(Report(2, -1, 1, time.time_ns(), per_key=json.dumps(per_key)))
    deep = encode(Deep(-1, 0, 1, time.time_ns(), xbar=(1.0, 1.0), X=(1.0, 1.0), s=(2.0, 2.0), live=4))
    with _client(endpoint) as session:
        for key, payload in [*hostile, genuine[0]]:
            session.put(key, payload)
        session.put(keys.deep, deep)
        session.put(*genuine[1])
        session.put(keys.group_report(2, 3), report)
        wait_on_disk(out, lambda ms: any(m.topic == keys.group_report(2, 3) for m in ms), 30, "the Report")
    code, _, err = rec.stop(signal.SIGINT)
    assert code == 0, err
    rep = json.loads(report_path.read_text())
    assert rep["totals"]["malformed"] == len(hostile) and rep["totals"]["missing"] == 0, rep["totals"]
    kept = [s.payload for s in iter_raw(out) if s.payload is not None]
    assert sorted(kept) == sorted([p for _, p in [*hostile, *genuine]] + [deep, report])
    warnings = [m.message["message"] for m in read_messages(out, topics=[LOG_TOPIC])]
    assert sum("malformed sample" in w for w in warnings) == len(hostile)
    assert any("count 3, group 2-3 has 2 agents" in w for w in warnings)
    cloud = cloud_points([m.message for m in read_messages(out, topics=[SWARM_TOPIC])][-1])
    assert cloud["xyz"][2:, :2].tolist() == rows.tolist()  # agents 2 and 3 where their batch put them
    res = analyze(out)
    assert res["malformed"] == len(hostile)
    assert np.array_equal(res["x"][:, 2:], np.stack([rows, rows + 1]))
    assert res["states_missing_by_agent"] == {0: 2, 1: 2}
