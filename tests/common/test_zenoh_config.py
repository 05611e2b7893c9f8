"""``--zenoh-config FILE.json5``: the user's Zenoh configuration merged over deepteams' for every
session of a command (its forked processes too), with a clear error for a key deepteams owns.
Before, every Zenoh setting was fixed in code (common/runtime/bus.py)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from deepteams.common.errors import ConfigError
from deepteams.common.runtime.bus import ZENOH_CONFIG_ENV, make_config, user_config


def _file(tmp_path: Path, text: str) -> Path:
    f = tmp_path / "zenoh.json5"
    f.write_text(text)
    return f


def test_the_users_settings_go_over_ours_and_ours_stay_elsewhere(tmp_path, monkeypatch) -> None:
    f = _file(tmp_path, """{
      // a comment, as zenohd's files have them
      transport: { link: { tx: { lease: 3000, keep_alive: 3 } } },
      connect: { endpoints: ["tcp/127.0.0.1:7999"] },
    }""")
    before = make_config("client", connect=["tcp/127.0.0.1:7447"])
    monkeypatch.setenv(ZENOH_CONFIG_ENV, str(f))
    conf = make_config("client", connect=["tcp/127.0.0.1:7447"])
    assert json.loads(before.get_json("transport/link/tx/lease")) == 10_000  # ours by default
    assert json.loads(conf.get_json("transport/link/tx/lease")) == 3000
    assert json.loads(conf.get_json("transport/link/tx/keep_alive")) == 3
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7999"]
    assert json.loads(conf.get_json("mode")) == "client"  # ours: not in the user's file
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False


@pytest.mark.parametrize(("text", "says"), [
    ('{mode: "peer"}', "'mode' is deepteams' own"),
    ('{access_control: {enabled: false}}', "'access_control' is deepteams' own"),
    ("{transport: {link: {tx: {lease: 'soon'}}}}", "Zenoh refuses it"),
    ("{not json5", "zenoh.json5"),
    ("[1, 2]", "expected an object"),
])
def test_a_file_we_cannot_use_is_refused_naming_the_flag(tmp_path, text: str, says: str) -> None:
    with pytest.raises(ConfigError, match=r"--zenoh-config") as exc:
        user_config(_file(tmp_path, text))
    assert says in str(exc.value)


def test_the_command_refuses_a_bad_file_with_exit_2(tmp_path, capsys) -> None:
    from deepteams.agents.cli import main

    f = _file(tmp_path, '{mode: "router"}')
    assert main(["run", "example1", "--n", "2", "--steps", "2", "--zenoh-config", str(f)]) == 2
    assert "--zenoh-config" in capsys.readouterr().err
