"""Packaging and code health: the wheel's layout, the public API, lint, types."""

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# setup.cfg's mypy_path: links that give envs/ and policies/ their installed names (compass_sb3.envs, ...)
MYPY_LINK_TREE = ROOT / "build" / "mypy_path" / "compass_sb3"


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


def _make_mypy_link_tree() -> None:
    """mypy follows neither package_dir nor the editable install's import hook; these links stand in for them."""
    MYPY_LINK_TREE.mkdir(parents=True, exist_ok=True)
    for name in ("envs", "policies"):
        link = MYPY_LINK_TREE / name
        if not link.is_symlink():
            link.symlink_to(Path("..", "..", "..", name), target_is_directory=True)


def test_mypy_is_clean():
    try:
        _make_mypy_link_tree()
    except OSError as error:  # no symlinks on this file system (or for this Windows user)
        pytest.skip(f"cannot link {MYPY_LINK_TREE}: {error}")
    command = [sys.executable, "-m", "mypy", "--config-file", str(ROOT / "setup.cfg")]
    result = subprocess.run(command, cwd=ROOT, capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr


def test_a_non_editable_install_imports_from_the_checkouts_root_and_elsewhere(tmp_path):
    # `pip install .` (not -e), then Python started in the checkout's root: its compass_sb3/ folder shadows the
    # installed package, and envs/ and policies/ must still be found. Started elsewhere, the installed copy is used.
    target = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", str(ROOT), "--no-deps", "--no-build-isolation", "-q",
                    "--target", str(target)], check=True, capture_output=True)  # fmt: skip
    dependencies = next(p for p in map(Path, sys.path) if p.name == "site-packages" and (p / "numpy").is_dir())
    # -S: no site module, so the editable install's import hook (a .pth file) is not loaded
    env = {"PYTHONPATH": f"{target}{os.pathsep}{dependencies}", "PATH": os.environ.get("PATH", "")}
    code = (
        "import compass_sb3.policies, compass_sb3.envs.persistent_monitoring_v0 as pm; "
        "from compass_sb3.policies import CompassPolicy; print(compass_sb3.policies.__file__, pm.__file__)"
    )
    for cwd, home in ((ROOT, ROOT), (tmp_path, target)):
        result = subprocess.run([sys.executable, "-S", "-c", code], cwd=cwd, env=env, capture_output=True, text=True)
        assert result.returncode == 0, result.stderr
        policies_file, env_file = map(Path, result.stdout.split())
        assert policies_file.is_relative_to(home) and env_file.is_relative_to(home), result.stdout
