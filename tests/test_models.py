"""The shipped models (``models/``): they load, match their model cards, and COMPASS monitors better than Random."""

from pathlib import Path

import numpy as np
import pytest

from compass_sb3 import evaluation
from compass_sb3.envs import persistent_monitoring_v0
from compass_sb3.ppo import CompassPPO
from compass_sb3.registration import PAPER_SETTING

MODELS = Path(__file__).resolve().parents[1] / "models"
SHIPPED = MODELS / "compass_k200_m3.zip"
# Every trained model of the model cards and the method whose architecture switches it must have.
TRAINED_MODELS = {
    "compass_k200_m3.zip": "compass",
    "compass_seed11_k200_m3.zip": "compass",
    "no_presence_k200_m3.zip": "no_presence",
    "no_presence_seed11_k200_m3.zip": "no_presence",
    "stamp_star_k200_m3.zip": "stamp_star",
    "stamp_star_no_communication_k200_m3.zip": "stamp_star_no_comm",
    "stamp_star_no_communication_seed11_k200_m3.zip": "stamp_star_no_comm",
    "no_spatial_attention_k200_m3.zip": "no_spatial_attention",
    "no_spatial_attention_seed11_k200_m3.zip": "no_spatial_attention",
    "no_temporal_attention_k200_m3.zip": "no_temporal_attention",
    "no_presence_distance_k200_m3.zip": "no_presence_distance",
    "compass_positions_k200_m3.zip": "compass",
    "no_presence_distance_positions_k200_m3.zip": "no_presence_distance",
    "compass_positions_seed21_k200_m3.zip": "compass",
    "no_presence_distance_positions_seed21_k200_m3.zip": "no_presence_distance",
    "compass_d128_k200_m3.zip": "compass",
    "no_spatial_attention_d128_k200_m3.zip": "no_spatial_attention",
    "no_presence_d128_k200_m3.zip": "no_presence",
    "no_spatial_attention_d128_seed21_k200_m3.zip": "no_spatial_attention",
    "compass_neighbour_scope_d128_k200_m3.zip": "compass",
    "no_presence_neighbour_scope_d128_k200_m3.zip": "no_presence",
    "compass_neighbour_scope_d128_seed21_k200_m3.zip": "compass",
    "no_presence_neighbour_scope_d128_seed21_k200_m3.zip": "no_presence",
    "no_temporal_attention_neighbour_scope_d128_k200_m3.zip": "no_temporal_attention",
}
# Kept for a finding, not trained to the end (its card says so).
UNFINISHED_MODELS = ("compass_node_info_gain_336k.zip",)
# The model card's training length (models/README.md) and the size bound of the issue that asked for it.
TRAINED_AGENT_STEPS = 1_000_000
MAX_MODEL_BYTES = 10 * 2**20


def test_every_model_file_is_listed_and_has_a_model_card():
    cards = (MODELS / "README.md").read_text()
    assert sorted(p.name for p in MODELS.glob("*.zip")) == sorted([*TRAINED_MODELS, *UNFINISHED_MODELS])
    for name in TRAINED_MODELS:
        assert f"| `{name}` |" in cards and f"## {name} (model card)" in cards, name


@pytest.mark.parametrize("name, method", TRAINED_MODELS.items())
def test_each_shipped_model_is_small_fully_trained_and_has_its_methods_architecture(name, method):
    path = MODELS / name
    model = CompassPPO.load(path, device="cpu")
    assert path.stat().st_size < MAX_MODEL_BYTES
    assert model.num_timesteps >= TRAINED_AGENT_STEPS
    switches = evaluation.METHOD_SWITCHES[method]
    assert {key: model.policy_kwargs.get(key, True) for key in switches} == switches
    env = persistent_monitoring_v0.parallel_env(**PAPER_SETTING)
    assert model.observation_space == env.observation_space("agent_0")
    assert model.action_space == env.action_space("agent_0")


def test_the_shipped_model_has_less_uncertainty_than_random_on_paired_episodes(tmp_path):
    """Eight paired episodes at the paper's setting, on evaluation seeds: COMPASS's Avg Unc is lower on average by
    more than two standard errors of the paired difference (docs/results.md has the 50-run numbers)."""
    evaluation.main(
        ["--models", f"compass={SHIPPED}", "--methods", "compass", "random", "--nodes", "200", "--agents", "3",
         "--runs", "8", "--fig3-runs", "8", "--workers", "2", "--no-progress", "--out", str(tmp_path)]
    )  # fmt: skip
    rows = evaluation.read_results(tmp_path / "runs.csv")
    by_method = {m: {r["run"]: r["avg_unc"] for r in rows if r["method"] == m} for m in ("compass", "random")}
    differences = np.array([by_method["random"][run] - by_method["compass"][run] for run in range(8)])
    assert differences.mean() > 2 * differences.std(ddof=1) / np.sqrt(len(differences)), differences
