"""What a viewer is given: the shipped layout.json, a topic list with the user-facing channels
first and the raw ones last (sorted as the viewers sort it), trails for a subset at large n."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
from broker_procs import NODE_DIR, cloud_points, simulated_samples

from deepteams.broker import foxglove
from deepteams.broker.recording.channels import (
    TRAIL_AGENTS,
    TRAIL_POINTS,
    Derived,
    derived_schemas,
    trail_agents,
    trail_steps,
)
from deepteams.broker.recording.layout import (
    PLOT_CONSENSUS_TOPIC,
    PLOT_SOLVE_TOPIC,
    RAW_PREFIX,
    SCENE_TOPIC,
    SWARM_TOPIC,
    TF_TOPIC,
    TRAILS_TOPIC,
    raw_key,
)
from deepteams.broker.recording.opening import RecorderOptions, open_recording
from deepteams.broker.recording.panels import layout_path, viewer_layout
from deepteams.broker.recording.reader import read_messages
from deepteams.broker.replay import iter_raw
from deepteams.common.model.scenario import load
from deepteams.common.wire import CLOUD, Deep, Keys, State


def record(tmp_path: Path, n: int, T: int, **params) -> tuple[Path, object]:
    sc = load("example1-attacked", overrides={"team.n": n, "team.T": T})
    _, samples = simulated_samples(sc, Keys("view"))
    out = tmp_path / "run.mcap"
    rec = open_recording(RecorderOptions("view", [], out, scenario_text=sc.source, scenario_name=sc.name,
                                         overrides={"team.n": n, "team.T": T}, params=params))
    for t, (key, payload) in enumerate(samples):
        rec.on_sample(rec.started_ns + 1 + t, key, payload)  # received after the start
    rec.finish()
    return out, sc


def _plotted(layout: dict) -> set[str]:
    return {p["value"].split(".")[0] for k, c in layout["configById"].items() if k.startswith("Plot!")
            for p in c["paths"]}


def test_every_recording_ships_its_layout(tmp_path: Path) -> None:
    out, sc = record(tmp_path, 5, 6, mode="broadcast")
    layout = json.loads((tmp_path / "layout.json").read_text())
    assert layout == viewer_layout(sc)
    panels = layout["configById"]
    three_d = panels["3D!deepteams"]
    assert three_d["followTf"] == "world" and three_d["topics"][SCENE_TOPIC]["visible"]
    assert panels["RosOut!deepteams"]["topicToRender"] == "/deepteams/log"
    topics = {m.topic for m in read_messages(out)}
    assert _plotted(layout) <= topics  # every plot is of a channel the file has
    assert PLOT_CONSENSUS_TOPIC not in _plotted(layout)
    # Every panel of the layout tree is configured, and every configured panel is placed.
    placed, stack = [], [layout["layout"]]
    while stack:
        node = stack.pop()
        if isinstance(node, str):
            placed.append(node)
        else:
            stack += [node["first"], node["second"]]
    assert sorted(placed) == sorted(panels)
    first = next(iter(read_messages(out)))
    assert first.topic == TF_TOPIC and first.message["parent_frame_id"] == "world"


def test_consensus_layout_plots_the_consensus_error() -> None:
    sc = load("example1-constrained", overrides={"team.n": 4, "team.T": 5})
    assert PLOT_CONSENSUS_TOPIC in _plotted(viewer_layout(sc, consensus=True))
    assert set(_plotted(viewer_layout(sc, consensus=True))) <= set(derived_schemas())
    assert str(layout_path(Path("a") / "b.mcap")) == str(Path("a") / "b.layout.json")


def test_topics_sort_user_facing_first_and_raw_last(tmp_path: Path, node: str) -> None:
    out, _ = record(tmp_path, 6, 4)
    topics = sorted({m.topic for m in read_messages(out)})
    # Sorted as Lichtblick's topic list sorts them (String.prototype.localeCompare).
    done = subprocess.run([node, "-e", "const t = JSON.parse(process.argv[1]);"
                           "console.log(JSON.stringify(t.sort((a, b) => a.localeCompare(b))))",
                           json.dumps(topics)], cwd=NODE_DIR, capture_output=True, text=True,
                          timeout=60, check=True)
    shown = json.loads(done.stdout)
    derived = [t for t in shown if t.startswith("/")]
    raw = [t for t in shown if t.startswith(RAW_PREFIX)]
    assert shown[: len(derived)] == derived and len(derived) >= 6
    assert shown[len(shown) - len(raw):] == raw and raw
    # Replay still finds every key's payloads.
    assert {s.key for s in iter_raw(out) if s.payload is not None} == {raw_key(t) for t in raw}


@pytest.mark.parametrize(("n", "attacked"), [(5, ()), (100, (7,)), (1000, (3, 999))])
def test_trail_subset(n: int, attacked: tuple[int, ...]) -> None:
    chosen = trail_agents(n, attacked)
    assert len(chosen) == min(n, TRAIL_AGENTS) == len(set(chosen)) and set(attacked) <= set(chosen)
    assert all(0 <= i < n for i in chosen) and chosen == sorted(chosen)


def test_large_run_draws_every_agent_and_a_subset_of_trails(tmp_path: Path) -> None:
    """Every agent a point of one cloud per step, whatever n is; spheres for the attacked ones
    only; trails for a subset, on their own topic, the last step's always drawn."""
    out, sc = record(tmp_path, 60, 3)
    clouds = list(read_messages(out, topics=[SWARM_TOPIC]))
    assert len(clouds) == 3 and all(m.schema_name == foxglove.POINT_CLOUD for m in clouds)
    assert len(cloud_points(clouds[-1].message)) == 60
    last = list(read_messages(out, topics=[SCENE_TOPIC]))[-1].message
    ids = [e["id"] for e in last["entities"]]
    assert {i for i in ids if i.startswith("agent/")} == {f"agent/{i}" for i in sc.attacked_agents}
    assert not any(i.startswith("trail/") for i in ids)
    trails = list(read_messages(out, topics=[TRAILS_TOPIC]))[-1].message
    ids = [e["id"] for e in trails["entities"]]
    got = {int(i.split("/")[1]) for i in ids if i.startswith("trail/") and i != "trail/deep_state"}
    assert got == set(trail_agents(60, sc.attacked_agents)) and len(got) == TRAIL_AGENTS


def _last(made: list, topic: str) -> dict:
    return next(m for t, m in reversed(made) if t == topic)


@pytest.mark.parametrize("d", [1, 3, 4])
def test_states_of_other_dimensions_are_drawn(d: int) -> None:
    """1-D at (x, 0), 3-D as is, more than 3 at the first two components (no scenario: the
    default style, trails for agents 0..29)."""
    der = Derived(None, trail_period_s=0.0)
    for k in range(3):
        made = []
        for i in range(2):
            made += der.on_state(State(i, k, k + 1, 10 + k, x=tuple(float(10 * i + k + c) for c in range(d))))
        made += der.on_deep(Deep(CLOUD, k, k + 1, 20 + k, xbar=(0.5,) * d, s=(1.0,) * d, live=2))
    want = {1: (12.0, 0.0, 0.0), 3: (12.0, 13.0, 14.0), 4: (12.0, 13.0, 0.0)}[d]
    points = cloud_points(_last(made, SWARM_TOPIC))
    assert len(points) == 2 and tuple(points["xyz"][1]) == want
    lift = 0.0 if d == 3 else foxglove.SceneStyle().agent_diameter
    by_id = {e["id"]: e for e in _last(made, TRAILS_TOPIC)["entities"]}
    trail = by_id["trail/1"]["lines"][0]["points"]
    assert [(q["x"], q["y"]) for q in trail] == [(10.0 + k, 0.0 if d == 1 else 11.0 + k) for k in range(3)]
    assert {q["z"] for q in trail} == ({lift} if d != 3 else {12.0, 13.0, 14.0})


def test_a_group_batch_is_drawn_as_its_agents_states() -> None:
    """A batch of agents 2..4 moves their points as their own States would."""
    from deepteams.broker.recording.batches import BatchRows

    der = Derived(None, trail_period_s=0.0)
    der.on_state(State(0, 0, 1, 10, x=(0.0, 0.0)))
    rows = np.array([[2.0, 1.0], [3.0, 1.0], [4.0, 1.0]])
    der.on_batch(BatchRows(0, 2, rows, np.zeros((3, 2)), np.zeros(2)), 0.5, 3_000_000, 11)
    made = der.on_deep(Deep(CLOUD, 0, 1, 20, xbar=(1.0, 1.0), s=(1.0, 1.0), live=4))
    points = cloud_points(_last(made, SWARM_TOPIC))
    assert points["xyz"][:, :2].tolist() == [[0.0, 0.0], [1.0, 1.0], [2.0, 1.0], [3.0, 1.0], [4.0, 1.0]]
    solve = _last(made, PLOT_SOLVE_TOPIC)  # agent 1 never heard from: drawn at the deep state
    assert (solve["agents"], solve["max_slack"], solve["max_solve_ms"]) == (4, 0.5, 1.0)


def test_a_long_run_keeps_its_scenes_bounded() -> None:
    """Trails of a 2000-step run: at most TRAIL_POINTS points each, its first and last steps
    and all of its last TRAIL_POINTS // 2 at full resolution; a step, once thinned out, is
    never drawn again; the trails' size levels off instead of growing with the run."""
    der = Derived(None, trail_period_s=0.0)
    sizes, drawn_before = {}, set(range(10**6))
    for k in range(2000):
        made = der.on_state(State(0, k, k + 1, 10 + k, x=(float(k), float(k % 7))))
        made += der.on_deep(Deep(CLOUD, k, k + 1, 20 + k, xbar=(0.5, 0.5), s=(1.0, 1.0), live=1))
        scene = _last(made, TRAILS_TOPIC)
        if k == 0:
            continue  # one point: no line yet
        trail = {e["id"]: e for e in scene["entities"]}["trail/0"]["lines"][0]["points"]
        steps = [int(q["x"]) for q in trail]
        assert len(steps) == k + 1 if k < TRAIL_POINTS else len(steps) <= TRAIL_POINTS
        assert steps[0] == 0 and steps[-1] == k and steps == sorted(steps)
        assert all(q["y"] == float(j % 7) for q, j in zip(trail, steps, strict=True))
        recent = steps[-TRAIL_POINTS // 2:]
        assert recent == list(range(k - len(recent) + 1, k + 1))
        assert set(steps[:-1]) <= drawn_before  # nothing comes back once dropped
        drawn_before = set(steps)
        if k in (300, 1000, 1999):
            sizes[k] = len(json.dumps(scene))
    assert sizes[1999] < 1.2 * sizes[300], sizes
    assert trail_steps(dict.fromkeys(range(TRAIL_POINTS))) == list(range(TRAIL_POINTS))


def test_trails_are_drawn_at_a_bounded_rate() -> None:
    """With a trail period, steps in quick succession share one trail update (the swarm's
    cloud and the scene still come every step)."""
    der = Derived(None, trail_period_s=3600.0)
    made = []
    for k in range(5):
        made += der.on_state(State(0, k, k + 1, 10 + k, x=(float(k), 0.0)))
        made += der.on_deep(Deep(CLOUD, k, k + 1, 20 + k, xbar=(0.5, 0.5), s=(1.0, 1.0), live=1))
    topics = [t for t, _ in made]
    assert topics.count(SWARM_TOPIC) == topics.count(SCENE_TOPIC) == 5 and topics.count(TRAILS_TOPIC) == 1


def test_runs_without_broadcasts_plot_the_slack_of_every_step(tmp_path: Path) -> None:
    """Consensus and predicted modes: scenes and the slack plot come from the states."""
    sc = load("example1-attacked", overrides={"team.n": 4, "team.T": 5})
    _, samples = simulated_samples(sc, Keys("view"))
    out = tmp_path / "run.mcap"
    rec = open_recording(RecorderOptions("view", [], out, scenario_text=sc.source, scenario_name=sc.name,
                                         overrides={"team.n": 4, "team.T": 5}, params={"mode": "predicted"}))
    for t, (key, payload) in enumerate(samples):
        rec.on_sample(rec.started_ns + 1 + t, key, payload)
    rec.finish()
    solve = [m.message["step"] for m in read_messages(out, topics=[PLOT_SOLVE_TOPIC])]
    scenes = list(read_messages(out, topics=[SCENE_TOPIC]))
    assert solve == list(range(sc.T)) and len(scenes) == sc.T


def test_a_step_is_drawn_with_its_own_states_even_after_its_broadcast() -> None:
    """A Deep message may reach the recorder before some states of its step: the step's scene
    waits for them (or for a later broadcast, or the end) and shows that step."""
    sc = load("example1-attacked", overrides={"team.n": 3, "team.T": 4})
    der = Derived(sc, trail_period_s=0.0)

    def state(i: int, k: int) -> list:
        return der.on_state(State(i, k, k + 1, 10 + k, x=(float(i), float(k)), contrib=(0.0, 0.0),
                                  u_prev=(0.0, 0.0)))

    def deep(k: int) -> list:
        return der.on_deep(Deep(CLOUD, k, k + 1, 20 + k, xbar=(1.0, 1.0), s=(2.0, 2.0), live=3))

    state(0, 0)
    state(1, 0)
    assert not [t for t, _ in deep(0) if t == SWARM_TOPIC]  # agent 2's state of step 0 still out
    made = state(2, 0)
    points = cloud_points(_last(made, SWARM_TOPIC))["xyz"][:, :2].tolist()
    assert points == [[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]
    state(0, 1)
    assert not [t for t, _ in deep(1) if t == SWARM_TOPIC]
    made = deep(2)  # step 2's broadcast overtakes step 1: drawn with what it has
    points = cloud_points(_last(made, SWARM_TOPIC))["xyz"][:, :2].tolist()
    assert points == [[0.0, 1.0], [1.0, 0.0], [2.0, 0.0]]
    made = der.flush(final=True)  # the end: step 2's scene, its states never came
    assert [t for t, _ in made].count(SWARM_TOPIC) == 1


def test_a_state_of_an_unknown_agent_spoils_no_other_agents_view() -> None:
    """A State of an agent the scenario does not have (a hostile key) is recorded, not drawn;
    the step's other states are drawn as usual."""
    sc = load("example1-attacked", overrides={"team.n": 2, "team.T": 2})
    der = Derived(sc, trail_period_s=0.0)
    made = []
    for i in (0, 7, 1):
        made += der.on_state(State(i, 0, 1, 10, x=(float(i), 1.0), contrib=(0.0, 0.0), u_prev=(0.0, 0.0)))
    made += der.on_deep(Deep(CLOUD, 0, 1, 20, xbar=(1.0, 1.0), s=(2.0, 2.0), live=2))
    points = cloud_points(_last(made, SWARM_TOPIC))["xyz"][:, :2].tolist()
    assert points == [[0.0, 1.0], [1.0, 1.0]]
