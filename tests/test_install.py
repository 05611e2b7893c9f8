"""The built distribution puts only the ``deepteams`` namespace into site-packages."""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_wheel_has_only_the_deepteams_namespace(tmp_path: Path) -> None:
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
         "-w", str(tmp_path), str(ROOT)],
        check=True, capture_output=True, timeout=300,
    )
    (wheel,) = tmp_path.glob("deepteams-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    top = {n.split("/")[0] for n in names}
    assert top == {"deepteams", next(t for t in top if t.endswith(".dist-info"))}, top
    for sub in ("agents", "broker", "consensus", "common", "scenarios"):
        assert f"deepteams/{sub}/__init__.py" in names
    assert "deepteams/scenarios/example1-constrained.toml" in names
    assert "deepteams/broker/foxglove_schemas/foxglove.SceneUpdate.json" in names
    # Installed in a fresh target, the package imports from there, not from the source tree.
    target = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target",
                    str(target), str(wheel)], check=True, capture_output=True, timeout=300)
    code = ("import deepteams.common.model.scenario as s, deepteams.agents.cli as c; "
            "print(s.__file__); print(len(s.builtin_names())); import deepteams; "
            "print(deepteams.__version__, deepteams.load('example1', n=3).n); "
            "c.main(['scenarios', 'show', 'example1-constrained'])")
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True,
                         text=True, env={"PYTHONPATH": str(target), "PATH": ""}, check=True)
    path, count, version_n, *toml = out.stdout.splitlines()
    assert path.startswith(str(target)) and int(count) >= 4
    version, n = version_n.split()
    assert n == "3" and version != "0+unknown"  # the wheel's own metadata
    assert 'name = "example1-constrained"' in toml  # the built-ins, for who installed it
    assert not (target / "common").exists() and not (target / "agents").exists()
