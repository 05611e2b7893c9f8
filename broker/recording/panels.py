"""The viewer layout shipped with every recording: ``layout.json`` for Foxglove and Lichtblick.

:func:`viewer_layout` builds it (the JSON a viewer exports with "Export layout", importable with
"Import from file..."); the recorder writes it beside the recording (:func:`layout_path`:
``layout.json`` next to ``run.mcap``, so ``RUN_DIR/layout.json`` for ``deepteams run``;
``FILE.layout.json`` next to any other ``FILE.mcap``) and attaches it to the file.

Panels: a 3D panel on ``/deepteams/swarm`` (every agent a point of one cloud,
:func:`swarm_settings`), ``/deepteams/scene`` and ``/deepteams/trails``, following the ``world``
frame (top-down for 1-D and 2-D states, the camera on the scenario's initial states and
targets), a Log panel (type id
``RosOut``) on ``/deepteams/log``, and plots of the deep state against the target, the distance
to the target, the team cost so far, the largest QP slack and, in consensus mode, the
consensus error of every round.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from deepteams.broker.recording.channels import position
from deepteams.broker.recording.layout import (
    LOG_TOPIC,
    PLOT_CONSENSUS_TOPIC,
    PLOT_COST_TOPIC,
    PLOT_DEEP_TOPIC,
    PLOT_SOLVE_TOPIC,
    SCENE_TOPIC,
    SWARM_TOPIC,
    TF_TOPIC,
    TRAILS_TOPIC,
    WORLD_FRAME,
)
from deepteams.common.model.scenario import Scenario
from deepteams.common.runtime.files import replace_text

__all__ = ["viewer_layout", "layout_path", "write_layout", "LAYOUT_NAME"]

LAYOUT_NAME = "layout.json"
_FOVY = 45.0
_MARGIN = 2.0


def layout_path(recording: str | Path) -> Path:
    """Where the layout of a recording goes: ``layout.json`` beside ``run.mcap``, else
    ``<stem>.layout.json`` beside the file.

    >>> str(layout_path("logs/r1/run.mcap")), str(layout_path("x/other.mcap"))
    ('logs/r1/layout.json', 'x/other.layout.json')
    """
    p = Path(recording)
    return p.with_name(LAYOUT_NAME) if p.name == "run.mcap" else p.with_name(f"{p.stem}.{LAYOUT_NAME}")


def _camera(sc: Scenario | None) -> dict[str, Any]:
    center, extent, flat = np.zeros(2), 2.0, True
    if sc is not None:
        pts = np.array([position(v) for v in (*sc.x0, *sc.s)])
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        center = (lo + hi) / 2
        extent = max(float(np.max(hi - lo)), 1e-3)
        flat = pts.shape[1] == 2
    c = [float(v) for v in (*center.tolist(), 0.0)[:3]]
    # Far enough that the whole extent fits in the field of view twice over (paths may leave it).
    distance = _MARGIN * extent / (2 * math.tan(math.radians(_FOVY) / 2))
    return {
        "distance": distance, "perspective": not flat, "phi": 0.0 if flat else 45.0,
        # Following the world frame, the camera looks at the frame's origin plus targetOffset.
        "thetaOffset": 0.0 if flat else 30.0, "target": [0, 0, 0], "targetOffset": c,
        "targetOrientation": [0, 0, 0, 1], "fovy": _FOVY, "near": 0.001, "far": 5000,
    }


def _plot(title: str, paths: list[tuple[str, str]]) -> dict[str, Any]:
    return {
        "paths": [{"value": value, "enabled": True, "timestampMethod": "receiveTime", "label": label}
                  for value, label in paths],
        "showXAxisLabels": True, "showYAxisLabels": True, "showLegend": True,
        "legendDisplay": "floating", "showPlotValuesInLegend": True, "isSynced": True,
        "xAxisVal": "timestamp", "sidebarDimension": 240, "foxglovePanelTitle": title,
    }


def _column(ids: list[str]) -> str | dict[str, Any]:
    """Panels stacked top to bottom, each the same height."""
    if len(ids) == 1:
        return ids[0]
    return {"first": ids[0], "second": _column(ids[1:]), "direction": "column",
            "splitPercentage": 100.0 / len(ids)}


def swarm_settings(sc: Scenario | None) -> dict[str, Any]:
    """The 3D panel's settings of the swarm's cloud: round points, colored by their ``rgba``
    field (blue; red for the attacked agents), smaller the more agents there are (pixels)."""
    n = sc.n if sc is not None else 100
    return {"visible": True, "pointSize": float(min(8.0, max(2.0, 80.0 / math.sqrt(max(n, 1))))),
            "pointShape": "circle", "colorMode": "rgba", "colorField": "rgba", "rgbByteOrder": "rgba",
            "explicitAlpha": 1, "decayTime": 0}


def viewer_layout(sc: Scenario | None, *, consensus: bool = False) -> dict[str, Any]:
    """The layout of a recording of ``sc`` (None: no scenario known; generic camera)."""
    camera = _camera(sc)
    extent = camera["distance"] * 2 * math.tan(math.radians(_FOVY) / 2) / _MARGIN
    dims = min(position(sc.x0[0]).size, 3) if sc is not None else 2
    dim_names = "xyz"
    deep = [(f"{PLOT_DEEP_TOPIC}.xbar[{c}]", f"deep state {dim_names[c]}") for c in range(dims)]
    deep += [(f"{PLOT_DEEP_TOPIC}.s[{c}]", f"target {dim_names[c]}") for c in range(dims)]
    grid_size = float(10 ** math.ceil(math.log10(max(extent * 2, 1e-3))))
    three_d = {
        "cameraState": camera,
        "followMode": "follow-pose",
        "followTf": WORLD_FRAME,
        "scene": {"transforms": {"showLabel": False, "axisScale": 0.0}},
        "transforms": {f"frame:{WORLD_FRAME}": {"visible": False}, "frame:swarm": {"visible": False}},
        "topics": {SWARM_TOPIC: swarm_settings(sc), SCENE_TOPIC: {"visible": True},
                   TRAILS_TOPIC: {"visible": True}, TF_TOPIC: {"visible": True}},
        "layers": {"grid": {
            "visible": True, "frameLocked": True, "label": "Grid", "instanceId": "grid",
            "layerId": "foxglove.Grid", "size": grid_size, "divisions": 20, "lineWidth": 1,
            "color": "#248eff", "position": [*camera["targetOffset"][:2], 0], "rotation": [0, 0, 0],
            "order": 1}},
        "publish": {"type": "point", "poseTopic": "/move_base_simple/goal",
                    "pointTopic": "/clicked_point", "poseEstimateTopic": "/initialpose",
                    "poseEstimateXDeviation": 0.5, "poseEstimateYDeviation": 0.5,
                    "poseEstimateThetaDeviation": 0.26179939},
        "imageMode": {},
        "foxglovePanelTitle": "swarm (trails: paths so far; blue dots: center of mass)",
    }
    plots = {
        "Plot!deep_state": _plot("deep state and target", deep),
        "Plot!distance": _plot("distance to target",
                               [(f"{PLOT_DEEP_TOPIC}.distance_to_target", "|xbar - s|")]),
        "Plot!team_cost": _plot("team cost so far", [(f"{PLOT_COST_TOPIC}.team_cost_so_far", "J")]),
        "Plot!slack": _plot("largest QP slack", [(f"{PLOT_SOLVE_TOPIC}.max_slack", "max slack")]),
    }
    if consensus:
        plots["Plot!consensus"] = _plot("consensus error (every round)",
                                        [(f"{PLOT_CONSENSUS_TOPIC}.max_error", "max error")])
    config: dict[str, Any] = {
        "3D!deepteams": three_d,
        "RosOut!deepteams": {"searchTerms": [], "minLogLevel": 1, "topicToRender": LOG_TOPIC},
        **plots,
    }
    return {
        "configById": config,
        "globalVariables": {},
        "userNodes": {},
        "playbackConfig": {"speed": 1},
        "layout": {
            "first": "3D!deepteams",
            "second": {"first": "RosOut!deepteams", "second": _column(list(plots)),
                       "direction": "column", "splitPercentage": 30},
            "direction": "row",
            "splitPercentage": 55,
        },
    }


def write_layout(path: str | Path, layout: dict[str, Any]) -> Path:
    """Write ``layout`` as JSON (atomically: a temporary file, then renamed)."""
    return replace_text(path, json.dumps(layout, indent=1) + "\n")
