"""``compass eval --ray``: the runs as Ray tasks on a Ray started here give the local evaluation's results."""

import contextlib
import csv
import io

import pytest

pytest.importorskip("ray")
# Ray tests share one worker under pytest-xdist: they start and count Ray processes.
pytestmark = pytest.mark.xdist_group("ray")

from compass_sb3 import CompassPPO, make_vec_env  # noqa: E402
from compass_sb3.evaluation import main as eval_main  # noqa: E402

TINY = dict(n_nodes=30, k_neighbors=6, n_agents=2, n_targets=2, budget=10)
GRID = ["--nodes", "30", "--agents", "2", "--default-setting", "30", "2", "--targets", "2", "--budget", "10",
        "--runs", "3", "--fig3-runs", "3", "--env-kwargs", "k_neighbors:6", "--no-progress"]  # fmt: skip


def runs(path):
    """Each run's key and results (its decision time aside)."""
    with path.open(newline="") as stream:
        return sorted(tuple(v for k, v in row.items() if k != "inference_ms") for row in csv.DictReader(stream))


def test_ray_runs_equal_local_runs_and_the_driver_alone_writes(tmp_path):
    model = CompassPPO("CompassPolicy", make_vec_env(1, TINY, seed=0), n_steps=10, batch_size=20,
                       policy_kwargs=dict(d_model=16, n_heads=2), seed=0)  # fmt: skip
    model.save(tmp_path / "compass.zip")
    argv = [*GRID, "--methods", "compass", "random", "auction", "--models", f"compass={tmp_path / 'compass.zip'}"]
    with contextlib.redirect_stdout(io.StringIO()):
        eval_main([*argv, "--out", str(tmp_path / "local"), "--workers", "1"])
        eval_main([*argv, "--out", str(tmp_path / "ray"), "--ray"])
    assert runs(tmp_path / "ray" / "runs.csv") == runs(tmp_path / "local" / "runs.csv")
    assert len(runs(tmp_path / "ray" / "runs.csv")) == 3 * 3
    # resumption works as locally: a second call finds every run done
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        eval_main([*argv, "--out", str(tmp_path / "ray"), "--ray"])
    assert "9 of 9 runs already in" in printed.getvalue()

    def table(folder):  # decision times differ between machines and runs
        return [line for line in (folder / "table1.md").read_text().splitlines() if "Inference" not in line]

    assert table(tmp_path / "ray") == table(tmp_path / "local")
