"""Long checks at the paper's setting, skipped by default: run them with ``python -m pytest -m slow``."""

import pytest

from compass_sb3 import evaluation
from compass_sb3.experiment import Experiment
from compass_sb3.ppo import CompassPPO

pytestmark = pytest.mark.slow


def test_paper_setting_trains_and_evaluates(tmp_path):
    # One learn iteration of the CPU block (K=200, M=3, N=8, 16 envs, 4800 agent steps): about half a minute.
    from compass_sb3.training import train

    experiment = Experiment.from_config(
        env_id="PersistentMonitoringCPU-v0", seed=0, n_timesteps=4800, log_folder=tmp_path / "logs"
    )
    folder = train(experiment, eval_freq=-1, verbose=0)
    model_path = folder / "PersistentMonitoringCPU-v0.zip"
    assert CompassPPO.load(model_path).num_timesteps == 4800
    evaluation.main(
        ["--models", f"compass={model_path}", "--nodes", "200", "--agents", "3", "--runs", "2", "--fig3-runs", "2",
         "--workers", "2", "--no-progress", "--out", str(tmp_path / "eval")]
    )  # fmt: skip
    rows = evaluation.read_results(tmp_path / "eval" / "runs.csv")
    assert {row["method"] for row in rows} == {"compass", "auction", "coverage", "random"}
    assert all(len(row["unc_over_time"]) == 31 for row in rows)
