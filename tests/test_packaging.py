"""Packaging and code health: the wheel's layout, the public API, lint."""

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_wheel_installs_envs_and_policies_inside_the_namespace(tmp_path):
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            str(ROOT),
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(tmp_path),
        ],
        check=True,
        capture_output=True,
    )
    (wheel,) = tmp_path.glob("compass_sb3-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    top_level = {name.split("/")[0] for name in names}
    assert top_level == {"compass_sb3", next(n for n in top_level if n.endswith(".dist-info"))}
    for module in ("envs/persistent_monitoring_v0.py", "envs/belief.py", "policies/__init__.py", "vec_env.py"):
        assert f"compass_sb3/{module}" in names


def test_public_api_imports():
    from compass_sb3 import CompassVecEnv, make_vec_env
    from compass_sb3.envs import persistent_monitoring_v0

    assert callable(make_vec_env) and CompassVecEnv.__doc__
    assert persistent_monitoring_v0.parallel_env().metadata["name"] == "persistent_monitoring_v0"


@pytest.mark.skipif(shutil.which("ruff") is None, reason="ruff is installed by the test extra")
def test_ruff_is_clean():
    result = subprocess.run(["ruff", "check", str(ROOT)], capture_output=True, text=True)
    assert result.returncode == 0, result.stdout
