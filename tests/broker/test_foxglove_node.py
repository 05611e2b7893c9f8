"""Foxglove builders, checked by Foxglove's own TypeScript reader and the official schemas.

The conformance tests run ``tests/node/validate.mjs`` (``@mcap/core``, ``@foxglove/schemas``,
ajv). They need Node.js >= 18 with npm on PATH and run ``npm ci`` in ``tests/node`` when its
``node_modules`` is missing, so they also work on a fresh checkout.
"""

from __future__ import annotations

import base64
import json
import shutil
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from deepteams.broker import foxglove
from deepteams.broker.recording.reader import read_messages
from deepteams.broker.recording.recover import recover
from deepteams.broker.recording.writer import RAW_SCHEMA, RAW_SCHEMA_NAME, LogWriter, raw_message
from deepteams.common.errors import DimensionError, LogError

NODE_DIR = Path(__file__).resolve().parents[1] / "node"
AGENT_SCHEMA: dict[str, Any] = {
    "title": "deepteams.test.AgentState",
    "type": "object",
    "properties": {
        "agent": {"type": "integer", "minimum": 0},
        "x": {"type": "array", "items": {"type": "number"}, "minItems": 2, "maxItems": 2},
        "attacked": {"type": "boolean"},
    },
    "required": ["agent", "x", "attacked"],
}


# --- the builders, without Node --------------------------------------------------------


def test_timestamp_splits_nanoseconds() -> None:
    assert foxglove.timestamp(0) == {"sec": 0, "nsec": 0}
    assert foxglove.timestamp(1_700_000_000_999_999_999) == {
        "sec": 1_700_000_000,
        "nsec": 999_999_999,
    }
    assert foxglove.timestamp(np.int64(2_000_000_001)) == {"sec": 2, "nsec": 1}
    with pytest.raises(LogError, match="negative"):
        foxglove.timestamp(-1)
    with pytest.raises(LogError, match="integer"):
        foxglove.timestamp(1.5)  # type: ignore[arg-type]


def test_scene_update_has_one_entity_per_agent_and_markers() -> None:
    agents = np.array([[0.0, 0.0], [1.0, 2.0], [3.0, -1.0]])
    scene = foxglove.scene_update(
        5_000_000_123, "world", agents, [1.0, 0.5], [4.0, 4.0], attacked={1}, edges=[(0, 1), (1, 2)]
    )
    ids = [e["id"] for e in scene["entities"]]
    assert ids == ["agent/0", "agent/1", "agent/2", "deep_state", "target", "graph"]
    assert all(e["timestamp"] == {"sec": 5, "nsec": 123} for e in scene["entities"])
    spheres = {e["id"]: e["spheres"][0] for e in scene["entities"] if e["spheres"]}
    assert spheres["agent/1"]["pose"]["position"] == {"x": 1.0, "y": 2.0, "z": 0.0}
    style = foxglove.SceneStyle()
    red = dict(zip("rgba", style.attacked_color, strict=True))
    assert spheres["agent/1"]["color"] == red
    assert spheres["agent/0"]["color"] != red and spheres["agent/2"]["color"] != red
    assert len({json.dumps(spheres[k]["color"]) for k in ("agent/0", "deep_state", "target")}) == 3
    assert scene["entities"][1]["metadata"] == [
        {"key": "index", "value": "1"},
        {"key": "attacked", "value": "true"},
    ]
    (line,) = scene["entities"][-1]["lines"]
    assert line["type"] == 2 and line["indices"] == [0, 1, 1, 2] and len(line["points"]) == 3


def test_scene_update_graph_entity_only_when_edges_are_given() -> None:
    agents = np.zeros((2, 3))
    without = foxglove.scene_update(0, "world", agents, [0, 0, 0], [1, 1, 1])
    assert [e["id"] for e in without["entities"]][-1] == "target"
    empty = foxglove.scene_update(0, "world", agents, [0, 0, 0], [1, 1, 1], edges=[])
    assert empty["entities"][-1]["id"] == "graph" and empty["entities"][-1]["lines"] == []


def test_trails_are_strips_dashes_and_dots() -> None:
    agents = np.array([[1.0, 0.0], [0.0, 1.0]])
    trails = {0: [[0.0, 0.0], [np.nan, np.nan], [1.0, 0.0]], 1: [[0.0, 0.0], [0.0, 1.0]]}
    style = foxglove.SceneStyle()
    scene = foxglove.scene_update(0, "world", agents, [0.5, 0.5], [2, 2], attacked={1}, trails=trails,
                                  com_trail=[[0.0, 0.0], [0.5, 0.5]])
    by_id = {e["id"]: e for e in scene["entities"]}
    (strip,) = by_id["trail/0"]["lines"]
    lift = style.agent_diameter  # a flat scene: drawn above the agents' spheres
    assert strip["type"] == 0 and [(p["x"], p["y"], p["z"]) for p in strip["points"]] == [
        (0.0, 0.0, lift), (1.0, 0.0, lift)]  # the step not seen (NaN) is left out
    (dashed,) = by_id["trail/1"]["lines"]
    assert dashed["type"] == 2 and len(dashed["points"]) % 2 == 0
    assert dashed["color"] == dict(zip("rgba", style.attacked_color, strict=True))
    on, off = style.dash
    assert len(dashed["points"]) == 2 * int(np.ceil(1.0 / (on + off)))
    (dotted,) = by_id["trail/deep_state"]["lines"]
    assert dotted["type"] == 2 and dotted["color"] == dict(zip("rgba", style.com_color, strict=True))
    ring = by_id["deep_state"]["lines"][0]
    assert ring["type"] == 1 and by_id["deep_state"]["spheres"][0]["size"]["x"] < style.agent_diameter
    r = [np.hypot(p["x"] - 0.5, p["y"] - 0.5) for p in ring["points"]]
    assert np.allclose(r, style.marker_diameter / 2)
    three = foxglove.scene_update(0, "world", np.zeros((1, 3)), [0, 0, 0], [0, 0, 1],
                                  trails={0: [[0, 0, 0], [0, 0, 1]]})
    trail = next(e for e in three["entities"] if e["id"] == "trail/0")
    assert {p["z"] for p in trail["lines"][0]["points"]} == {0.0, 1.0}  # 3-D: drawn where it is


def test_dashes_follow_the_arc_length() -> None:
    d = foxglove.dashes([[0.0, 0.0], [0.3, 0.0], [0.3, 0.7]], 0.2, 0.3)
    assert np.allclose(d, [[0.0, 0.0], [0.2, 0.0], [0.3, 0.2], [0.3, 0.4]])  # a dash per 0.5 of length
    assert foxglove.dashes([[1.0, 1.0]], 0.1, 0.1).shape == (0, 2)
    with pytest.raises(LogError, match="dash"):
        foxglove.dashes([[0, 0], [1, 1]], 0.0, 0.1)


def test_frame_transform() -> None:
    tf = foxglove.frame_transform(3_000_000_001, "world", "swarm")
    assert tf == {"timestamp": {"sec": 3, "nsec": 1}, "parent_frame_id": "world",
                  "child_frame_id": "swarm", "translation": {"x": 0.0, "y": 0.0, "z": 0.0},
                  "rotation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}


def test_scene_update_refuses_bad_input() -> None:
    with pytest.raises(DimensionError, match="agents"):
        foxglove.scene_update(0, "w", np.zeros((3, 4)), [0, 0], [0, 0])
    with pytest.raises(DimensionError, match="deep_state"):
        foxglove.scene_update(0, "w", np.zeros((3, 2)), [0, 0, 0, 0], [0, 0])
    with pytest.raises(LogError, match="attacked"):
        foxglove.scene_update(0, "w", np.zeros((3, 2)), [0, 0], [0, 0], attacked={3})
    with pytest.raises(LogError, match=r"edges\[1\]"):
        foxglove.scene_update(0, "w", np.zeros((3, 2)), [0, 0], [0, 0], edges=[(0, 1), (2, 5)])
    with pytest.raises(LogError, match=r"agents\[0\] = \[0.0, nan\] is not finite"):
        foxglove.scene_update(0, "w", [[0, np.nan]], [0, 0], [0, 0])
    with pytest.raises(LogError, match=r"agents\[2\] = .* is not finite"):  # the first bad one
        foxglove.scene_update(0, "w", [[0, 1], [2, 3], [np.inf, 0], [np.nan, 0]], [0, 0], [0, 0])


def test_log_message_levels() -> None:
    log = foxglove.log_message(1_000_000_001, "warn", "agent/3", "slow QP", file="rhc.py", line=9)
    assert log == {
        "timestamp": {"sec": 1, "nsec": 1},
        "level": 3,
        "message": "slow QP",
        "name": "agent/3",
        "file": "rhc.py",
        "line": 9,
    }
    assert foxglove.log_message(0, foxglove.LogLevel.FATAL, "n", "m")["level"] == 5
    assert foxglove.LogLevel.from_logging(40) is foxglove.LogLevel.ERROR
    with pytest.raises(LogError, match="not one of"):
        foxglove.log_message(0, "loud", "n", "m")


def test_json_schema_returns_copies() -> None:
    schema = foxglove.json_schema(foxglove.SCENE_UPDATE)
    assert schema["title"] == foxglove.SCENE_UPDATE and schema["type"] == "object"
    schema["type"] = "changed"
    assert foxglove.json_schema(foxglove.SCENE_UPDATE)["type"] == "object"
    with pytest.raises(LogError, match="known"):
        foxglove.json_schema("foxglove.Nope")


# --- conformance, with Node ------------------------------------------------------------


@pytest.fixture(scope="session")
def node() -> str:
    """The node executable, after ``npm ci`` in tests/node if its packages are missing."""
    node_exe, npm_exe = shutil.which("node"), shutil.which("npm")
    if node_exe is None or npm_exe is None:
        pytest.fail("the conformance tests need Node.js >= 18 and npm on PATH; install them")
    if not (NODE_DIR / "node_modules" / ".package-lock.json").exists():
        done = subprocess.run(
            [npm_exe, "ci", "--no-audit", "--no-fund"],
            cwd=NODE_DIR,
            capture_output=True,
            text=True,
            timeout=600,
        )
        assert done.returncode == 0, f"npm ci failed in {NODE_DIR}:\n{done.stderr}"
    return node_exe


def validate(node: str, path: Path, *flags: str) -> tuple[int, dict[str, Any]]:
    done = subprocess.run(
        [node, "validate.mjs", str(path), *flags],
        cwd=NODE_DIR,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.stdout.strip(), f"validate.mjs printed nothing:\n{done.stderr}"
    return done.returncode, json.loads(done.stdout.strip().splitlines()[-1])


def official_schemas(node: str) -> dict[str, Any]:
    script = (
        "const s = require('@foxglove/schemas/jsonschema');"
        "console.log(JSON.stringify({SceneUpdate: s.SceneUpdate, Log: s.Log,"
        " FrameTransform: s.FrameTransform, PointCloud: s.PointCloud}));"
    )
    done = subprocess.run(
        [node, "-e", script], cwd=NODE_DIR, capture_output=True, text=True, timeout=60, check=True
    )
    return json.loads(done.stdout)


def write_run(path: Path, *, steps: int = 20, chunk_size: int = 64 * 1024) -> int:
    """A small run: scenes (2-D and 3-D, with trails), logs of every level, a frame, a custom
    channel, raw payloads."""
    rng = np.random.default_rng(11)
    with LogWriter(path, chunk_size=chunk_size) as log:
        log.channel("/tf", foxglove.FRAME_TRANSFORM, foxglove.json_schema(foxglove.FRAME_TRANSFORM))
        log.write("/tf", foxglove.frame_transform(1_700_000_000_000_000_000, "world", "swarm"),
                  log_time_ns=1_700_000_000_000_000_000)
        paths = []
        log.channel("/scene", foxglove.SCENE_UPDATE, foxglove.json_schema(foxglove.SCENE_UPDATE))
        log.channel("/scene3d", foxglove.SCENE_UPDATE, foxglove.json_schema(foxglove.SCENE_UPDATE))
        log.channel("/log", foxglove.LOG, foxglove.json_schema(foxglove.LOG))
        log.channel("/agents", "deepteams.test.AgentState", AGENT_SCHEMA)
        log.channel("raw/agents", RAW_SCHEMA_NAME, RAW_SCHEMA)
        log.add_metadata("run", {"scenario": "conformance"})
        for k in range(steps):
            t = 1_700_000_000_000_000_000 + k * 50_000_000
            x = rng.standard_normal((6, 2))
            paths.append(x)
            attacked = {k % 6}
            edges = [(i, (i + 1) % 6) for i in range(6)]
            trails = {i: np.array(paths)[:, i] for i in range(6)}
            com = np.array(paths).mean(axis=1)
            log.write(
                "/scene",
                foxglove.scene_update(t, "world", x, x.mean(axis=0), [2.0, 2.0], attacked, edges,
                                      trails=trails, com_trail=com),
                log_time_ns=t,
                sequence=k,
            )
            x3 = rng.standard_normal((4, 3))
            log.write(
                "/scene3d",
                foxglove.scene_update(t, "world", x3, x3.mean(axis=0), [0, 0, 1], edges=None,
                                      attacked={1}, trails={1: x3[:2], 2: x3}, com_trail=x3[1:]),
                log_time_ns=t,
            )
            level = foxglove.LogLevel(k % 6)
            log.write("/log", foxglove.log_message(t, level, "broker", f"step {k}"), log_time_ns=t)
            for i in range(6):
                message = {"agent": i, "x": x[i], "attacked": i in attacked}
                log.write("/agents", message, log_time_ns=t, sequence=i)
                log.write("raw/agents", raw_message(bytes([0x90 + i])), log_time_ns=t, sequence=i)
        return log.messages_written


def test_embedded_schemas_are_the_official_ones(node: str) -> None:
    official = official_schemas(node)
    assert foxglove.json_schema(foxglove.SCENE_UPDATE) == official["SceneUpdate"]
    assert foxglove.json_schema(foxglove.LOG) == official["Log"]
    assert foxglove.json_schema(foxglove.FRAME_TRANSFORM) == official["FrameTransform"]
    assert foxglove.json_schema(foxglove.POINT_CLOUD) == official["PointCloud"]


def test_a_deepteams_log_passes_foxglove_conformance(node: str, tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    written = write_run(path)
    rc, report = validate(node, path, "--require-indexed")
    assert report["errors"] == [] and rc == 0
    assert report["reader"] == "indexed" and report["finished"]
    assert report["messages"] == written == report["validated"]
    assert report["channels"] == 6  # /tf, /scene, /scene3d, /log, /agents, raw/agents


def test_truncated_and_recovered_logs_pass(node: str, tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    write_run(path, steps=60, chunk_size=4096)
    cut = tmp_path / "cut.mcap"
    data = path.read_bytes()
    cut.write_bytes(data[: len(data) * 3 // 5])
    kept = len(list(read_messages(cut)))
    rc, report = validate(node, cut)
    assert (rc, report["errors"], report["reader"], report["finished"]) == (0, [], "stream", False)
    assert report["messages"] == kept == report["validated"] > 0
    recovered = recover(cut)
    rc, report = validate(node, recovered.dst, "--require-indexed")
    assert (rc, report["errors"], report["reader"]) == (0, [], "indexed")
    assert report["messages"] == recovered.messages == kept


def _bad_scene(log: LogWriter) -> str:
    log.channel("/scene", foxglove.SCENE_UPDATE, foxglove.json_schema(foxglove.SCENE_UPDATE))
    scene = foxglove.scene_update(0, "world", np.zeros((2, 2)), [0, 0], [1, 1])
    scene["entities"][0]["spheres"][0]["color"] = "red"
    del scene["entities"][1]["lines"]
    log.write("/scene", scene, log_time_ns=1)
    return "/scene"


def _bad_custom(log: LogWriter) -> str:
    log.channel("/agents", "deepteams.test.AgentState", AGENT_SCHEMA)
    log.write("/agents", {"agent": -1, "x": [0.0], "attacked": False}, log_time_ns=1)
    return "/agents"


def _tampered_schema(log: LogWriter) -> str:
    schema = foxglove.json_schema(foxglove.LOG)
    schema["required"].remove("file")
    log.channel("/log2", foxglove.LOG, schema)
    log.write("/log2", foxglove.log_message(0, "info", "test", "fine"), log_time_ns=1)
    return "differs from the one in @foxglove/schemas"


@pytest.mark.parametrize("make_error", [_bad_scene, _bad_custom, _tampered_schema])
def test_invalid_messages_are_reported(node: str, tmp_path: Path, make_error: Any) -> None:
    path = tmp_path / "bad.mcap"
    with LogWriter(path) as log:
        log.channel("/log", foxglove.LOG, foxglove.json_schema(foxglove.LOG))
        log.write("/log", foxglove.log_message(0, "info", "test", "fine"), log_time_ns=0)
        expected = make_error(log)
    rc, report = validate(node, path)
    assert rc == 1 and report["error_count"] >= 1
    assert all(expected in error for error in report["errors"]), report["errors"]


def test_a_swarm_cloud_passes_foxglove_conformance(node: str, tmp_path: Path) -> None:
    """Every agent in one foxglove.PointCloud, 2-D and 3-D, a color each or one for all."""
    path = tmp_path / "cloud.mcap"
    rng = np.random.default_rng(3)
    with LogWriter(path) as log:
        log.channel("/swarm", foxglove.POINT_CLOUD, foxglove.json_schema(foxglove.POINT_CLOUD))
        for k, (n, d) in enumerate([(5, 2), (1000, 3), (0, 2)]):
            colors = rng.random((n, 4)) if k == 1 else None
            cloud = foxglove.point_cloud(10 + k, "world", rng.random((n, d)), colors)
            assert len(base64.b64decode(cloud["data"])) == 16 * n
            log.write("/swarm", cloud, log_time_ns=10 + k)
    rc, report = validate(node, path, "--require-indexed")
    assert (rc, report["errors"], report["validated"]) == (0, [], 3)
    with pytest.raises(DimensionError):
        foxglove.point_cloud(0, "world", np.zeros((3, 4)))
