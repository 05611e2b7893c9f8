"""The swarm's point cloud, packed: one layout of bytes however its colors are given, and the
writer's JSON for keys that are not strings (the encoder's slower option, taken on demand)."""

from __future__ import annotations

import base64
from pathlib import Path

import numpy as np
import pytest

from deepteams.broker import foxglove
from deepteams.broker.recording.reader import read_messages
from deepteams.broker.recording.writer import LogWriter
from deepteams.common.errors import DimensionError


def _points(cloud: dict) -> np.ndarray:
    """The cloud's data as (x, y, z, rgba) rows, read with the layout its fields declare."""
    fields = {f["name"]: f["offset"] for f in cloud["fields"]}
    dtype = np.dtype({"names": ["x", "y", "z", "rgba"], "formats": ["<f4", "<f4", "<f4", "<u4"],
                      "offsets": [fields["x"], fields["y"], fields["z"], fields["rgba"]],
                      "itemsize": cloud["point_stride"]})
    return np.frombuffer(base64.b64decode(cloud["data"]), dtype=dtype)


def test_packed_colors_give_the_same_cloud_as_colors_and_rows_not_finite_are_left_out() -> None:
    rng = np.random.default_rng(7)
    pos = rng.random((6, 2))
    pos[2, 1] = np.nan
    colors = rng.random((6, 4))
    by_colors = foxglove.point_cloud(5, "world", pos, colors)
    by_rgba = foxglove.point_cloud(5, "world", pos, rgba=foxglove.pack_rgba(colors))
    assert by_rgba == by_colors
    got = _points(by_colors)
    keep = [0, 1, 3, 4, 5]
    np.testing.assert_array_equal(got["x"], pos[keep, 0].astype(np.float32))
    np.testing.assert_array_equal(got["y"], pos[keep, 1].astype(np.float32))
    assert not got["z"].any()
    c = np.rint(colors[keep] * 255).astype(np.uint32)  # 0xAARRGGBB
    np.testing.assert_array_equal(got["rgba"], c[:, 3] << 24 | c[:, 0] << 16 | c[:, 1] << 8 | c[:, 2])
    one = _points(foxglove.point_cloud(5, "world", pos, color=(1.0, 0.0, 0.0, 1.0)))
    assert (one["rgba"] == 0xFFFF0000).all() and len(one) == 5
    with pytest.raises(DimensionError, match="rgba"):
        foxglove.point_cloud(5, "world", pos, rgba=np.zeros(5, dtype=np.uint32))


def test_a_message_with_keys_that_are_not_strings_is_written_with_them_as_strings(tmp_path: Path) -> None:
    path = tmp_path / "k.mcap"
    with LogWriter(path) as log:
        log.channel("/k", "deepteams.test.K", {"type": "object"})
        log.write("/k", {"per_agent": {3: 1.5, 10: np.float64(2.0)}, "v": np.arange(2)}, log_time_ns=1)
    (got,) = read_messages(path)
    assert got.message == {"per_agent": {"3": 1.5, "10": 2.0}, "v": [0, 1]}
