"""The live view with a Foxglove WebSocket client under Node: either subprotocol name, the derived
channels announced before any traffic, history and the latest scene for a late subscriber.

No Zenoh: the recorder is fed a simulated run in this process, the client is Node's own
WebSocket. Every wait is bounded and on something the client printed.
"""

from __future__ import annotations

import base64
import json
import os
import select
import signal
import subprocess
import time
from pathlib import Path

import pytest
from broker_procs import NODE_DIR, simulated_samples

from deepteams.broker.recording.layout import (
    LOG_TOPIC,
    PLOT_COST_TOPIC,
    PLOT_DEEP_TOPIC,
    PLOT_SOLVE_TOPIC,
    SCENE_TOPIC,
    SWARM_TOPIC,
    TF_TOPIC,
    TRAILS_TOPIC,
)
from deepteams.broker.recording.live import OLD_SUBPROTOCOL, SDK_SUBPROTOCOL, LiveView, rename_request
from deepteams.broker.recording.opening import RecorderOptions, open_recording
from deepteams.common.model.scenario import load
from deepteams.common.wire import Keys

DERIVED = [SCENE_TOPIC, TF_TOPIC, LOG_TOPIC, PLOT_DEEP_TOPIC, PLOT_COST_TOPIC, PLOT_SOLVE_TOPIC]

CLIENT = r"""
// Connect asking for one subprotocol name; print the advertised topics; on "subscribe" from
// stdin subscribe to the wanted topics, validate foxglove.* messages, print what arrived.
import Ajv from "ajv";
import addFormats from "ajv-formats";
import official from "@foxglove/schemas/jsonschema.js";
const [url, protocol, topicList, wantedJson] = process.argv.slice(1);
const topics = topicList.split(",");
const wanted = JSON.parse(wantedJson);  // topic -> messages to wait for
const ajv = new Ajv({ allErrors: true, strict: true, strictTypes: false, strictTuples: false });
addFormats(ajv);
const advertised = new Map();
const subs = new Map();
const got = Object.fromEntries(topics.map((t) => [t, []]));
const errors = [];
const ws = new WebSocket(url, [protocol]);
ws.binaryType = "arraybuffer";
const finish = () => { console.log("result " + JSON.stringify({ got, errors })); process.exit(0); };
setTimeout(finish, 30000);
ws.onopen = () => console.log("open " + JSON.stringify({ protocol: ws.protocol }));
ws.onerror = (e) => { console.log("error " + JSON.stringify(String(e.message))); process.exit(1); };
let reported = false;
ws.onmessage = (ev) => {
  if (typeof ev.data === "string") {
    const m = JSON.parse(ev.data);
    if (m.op !== "advertise") return;
    for (const c of m.channels) advertised.set(c.topic, c);
    if (!reported && topics.every((t) => advertised.has(t))) {
      reported = true;
      console.log("advertised " + JSON.stringify([...advertised.keys()]));
    }
    return;
  }
  const view = new DataView(ev.data);
  if (view.getUint8(0) !== 1) return;
  const sub = subs.get(view.getUint32(1, true));
  const message = JSON.parse(new TextDecoder().decode(new Uint8Array(ev.data, 13)));
  got[sub.topic].push(message);
  if (sub.validate && !sub.validate(message)) {
    errors.push(`${sub.topic}: ${ajv.errorsText(sub.validate.errors)}`);
  }
  if (topics.every((t) => got[t].length >= wanted[t])) finish();
};
process.stdin.on("data", () => {
  const subscriptions = [];
  let id = 1;
  for (const t of topics) {
    const c = advertised.get(t);
    const validate = c.schemaName.startsWith("foxglove.")
      ? ajv.compile(official[c.schemaName.replace("foxglove.", "")]) : null;
    subs.set(id, { topic: t, validate });
    subscriptions.push({ id, channelId: c.id });
    id += 1;
  }
  ws.send(JSON.stringify({ op: "subscribe", subscriptions }));
});
"""


class Client:
    """The Node client above, in its own session; killed at the end."""

    def __init__(self, node: str, port: int, protocol: str, wanted: dict[str, int]) -> None:
        self.proc = subprocess.Popen(
            [node, "--experimental-websocket", "--input-type=module", "-e", CLIENT,
             f"ws://127.0.0.1:{port}", protocol, ",".join(wanted), json.dumps(wanted)],
            cwd=NODE_DIR, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
            start_new_session=True)
        self._buf = b""

    def line(self, prefix: str, timeout: float) -> object:
        """The JSON after ``prefix`` on the first stdout line that starts with it."""
        deadline = time.monotonic() + timeout
        fd = self.proc.stdout.fileno()
        while time.monotonic() < deadline:
            while b"\n" in self._buf:
                raw, self._buf = self._buf.split(b"\n", 1)
                line = raw.decode()
                if line.startswith(prefix + " "):
                    return json.loads(line[len(prefix) + 1:])
                if line.startswith("error "):
                    raise AssertionError(f"client failed: {line}")
            ready, _, _ = select.select([fd], [], [], 0.1)
            if ready:
                chunk = os.read(fd, 1 << 20)
                if not chunk:
                    break
                self._buf += chunk
        raise AssertionError(f"no {prefix!r} line within {timeout} s; stderr: {self._stderr()}")

    def _stderr(self) -> str:
        if self.proc.poll() is None:
            return "(still running)"
        return self.proc.stderr.read()[-2000:].decode(errors="replace")

    def send(self, text: str) -> None:
        self.proc.stdin.write((text + "\n").encode())
        self.proc.stdin.flush()

    def close(self) -> None:
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
        self.proc.wait(timeout=10)


def test_rename_request_keeps_a_name_the_sdk_knows() -> None:
    both = b"GET / HTTP/1.1\r\nSec-WebSocket-Protocol: foxglove.websocket.v1, foxglove.sdk.v1\r\n\r\n"
    assert rename_request(both) == (both, False)
    split = (b"GET / HTTP/1.1\r\nsec-websocket-protocol: x\r\nSec-WebSocket-Protocol: "
             b"foxglove.websocket.v1\r\nHost: h\r\n\r\n")
    head, renamed = rename_request(split)
    assert renamed and head.count(b"rotocol:") == 1 and b"foxglove.sdk.v1" in head and b"Host: h" in head
    none = b"GET / HTTP/1.1\r\nHost: h\r\n\r\n"
    assert rename_request(none) == (none, False)


@pytest.mark.parametrize("protocol", [SDK_SUBPROTOCOL, OLD_SUBPROTOCOL])
def test_a_late_viewer_gets_announced_channels_history_and_the_latest_scene(
        node: str, tmp_path: Path, protocol: str) -> None:
    sc = load("example1-attacked", overrides={"team.n": 5, "team.T": 12})
    _, samples = simulated_samples(sc, Keys("live"))
    rec = open_recording(RecorderOptions("live", [], tmp_path / "live.mcap", scenario_text=sc.source,
                                         scenario_name=sc.name, overrides={"team.n": 5, "team.T": 12}))
    rec.live = LiveView(0)
    wanted = {SCENE_TOPIC: 1, TRAILS_TOPIC: 1, SWARM_TOPIC: 1, TF_TOPIC: 1, LOG_TOPIC: 1,
              PLOT_DEEP_TOPIC: sc.T}
    client = Client(node, rec.live.port, protocol, wanted)
    try:
        assert client.line("open", 20) == {"protocol": protocol}
        # Announced before any sample was fed.
        advertised = client.line("advertised", 20)
        assert set(DERIVED) <= set(advertised)
        for t, (key, payload) in enumerate(samples):  # the whole run, nobody subscribed yet
            rec.on_sample(1_000 + t, key, payload)
        client.send("subscribe")
        result = client.line("result", 30)
    finally:
        client.close()
        rec.live.stop()
        rec.finish()
    got = result["got"]
    assert result["errors"] == []
    assert [m["step"] for m in got[PLOT_DEEP_TOPIC]] == list(range(sc.T))
    assert any("attacked" in m["message"] for m in got[LOG_TOPIC])
    assert got[TF_TOPIC][0]["parent_frame_id"] == "world"
    assert {e["id"] for e in got[SCENE_TOPIC][-1]["entities"]} >= {"deep_state", "target"}
    cloud = got[SWARM_TOPIC][-1]
    assert len(base64.b64decode(cloud["data"])) == sc.n * cloud["point_stride"]  # every agent
    scene = {e["id"]: e for e in got[TRAILS_TOPIC][-1]["entities"]}
    # The latest trails: a trail per agent, one point per step (an attacked one is dashed).
    calm = next(i for i in range(sc.n) if i not in sc.attacked_agents)
    assert len(scene[f"trail/{calm}"]["lines"][0]["points"]) == sc.T
    assert {f"trail/{i}" for i in range(sc.n)} | {"trail/deep_state"} <= set(scene)
