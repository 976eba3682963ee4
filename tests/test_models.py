"""The shipped models (``models/``): the manifest lists them truly, they load with their method's architecture and
setting, have model cards, and COMPASS monitors better than Random."""

import importlib.resources
import inspect
import json
import zipfile

import numpy as np
import pytest

from compass_sb3 import evaluation
from compass_sb3.config_files import read_blocks
from compass_sb3.envs import persistent_monitoring_v0
from compass_sb3.manifest import MODELS_DIR, read_manifest, shipped_model, verify
from compass_sb3.policies import CompassPolicy
from compass_sb3.ppo import CompassPPO
from compass_sb3.registration import PAPER_SETTING
from compass_sb3.zoo import parse_policy_kwargs

ENTRIES = read_manifest()
# Issue 30: models/ holds exactly these six, as (method, tag): COMPASS at two training seeds, STAMP* as the paper
# defines it (no communication) and the paper's three ablations, all trained in the calibrated regime.
SHIPPED = {
    ("compass", None),
    ("compass", "seed11"),
    ("stamp_star_no_communication", None),
    ("no_presence", None),
    ("no_spatial_attention", None),
    ("no_temporal_attention", None),
}
# The model cards' training length (models/README.md) and the size bound of the issue that asked for it.
TRAINED_AGENT_STEPS = 1_000_000
MAX_MODEL_BYTES = 10 * 2**20
ZOO_CONFIGS = importlib.resources.files("compass_sb3.zoo_configs")
# A method's id is its zoo config's stem without a leading "compass_".
CONFIG_OF_METHOD = {
    path.name.removesuffix(".yml").removeprefix("compass_"): path
    for path in ZOO_CONFIGS.iterdir()
    if path.name.endswith(".yml")
}
# CompassPolicy's architecture switches (its bool keywords but use_sde, which SB3 passes itself) and their defaults.
SWITCH_DEFAULTS = {
    name: parameter.default
    for name, parameter in inspect.signature(CompassPolicy.__init__).parameters.items()
    if isinstance(parameter.default, bool) and name != "use_sde"
}


def zoo_block(entry):
    """The zoo config block the entry's model was trained with."""
    return read_blocks(CONFIG_OF_METHOD[entry.method])[entry.env_id]


def zip_data(path):
    """The JSON part of an SB3 zip (``data``), read without unpickling anything."""
    with zipfile.ZipFile(path) as archive:
        return json.loads(archive.read("data"))


def test_the_manifest_lists_every_model_file_once_and_each_has_a_model_card():
    listed = sorted(entry.file for entry in ENTRIES)
    assert sorted(path.name for path in MODELS_DIR.glob("*.zip")) == listed
    assert len(ENTRIES) == len(SHIPPED) and {(entry.method, entry.tag) for entry in ENTRIES} == SHIPPED
    cards = (MODELS_DIR / "README.md").read_text()
    assert "manifest.json" in cards
    for entry in ENTRIES:
        assert f"## {entry.file} (model card)" in cards, entry.file
    assert cards.count("(model card)") == len(ENTRIES)


def test_every_method_of_the_manifest_has_a_zoo_config_and_the_default_model_is_shipped():
    assert {entry.method for entry in ENTRIES} <= set(CONFIG_OF_METHOD)
    assert shipped_model("compass") == MODELS_DIR / "compass_k200_m3.zip"


@pytest.mark.parametrize("entry", ENTRIES, ids=[entry.name for entry in ENTRIES])
def test_each_file_matches_its_entry_hash_size_and_agent_steps(entry):
    verify(entry)
    assert entry.size_bytes < MAX_MODEL_BYTES
    data = zip_data(entry.path)
    assert data["num_timesteps"] == entry.agent_steps >= TRAINED_AGENT_STEPS
    recorded = {key: value for key, value in data["policy_kwargs"].items() if key != ":serialized:"}
    assert recorded == entry.policy_kwargs


@pytest.mark.parametrize("entry", ENTRIES, ids=[entry.name for entry in ENTRIES])
def test_each_model_loads_with_its_methods_architecture_and_setting(entry):
    block = zoo_block(entry)
    config_kwargs = parse_policy_kwargs(block["policy_kwargs"], f"{CONFIG_OF_METHOD[entry.method]}:{entry.env_id}")
    model = CompassPPO.load(entry.path, device="cpu")
    assert model.num_timesteps == entry.agent_steps
    switches = {name: config_kwargs.get(name, default) for name, default in SWITCH_DEFAULTS.items()}
    assert {name: model.policy_kwargs.get(name, default) for name, default in SWITCH_DEFAULTS.items()} == switches
    if entry.tag is None:  # the method's own model is its config's block as written
        assert model.policy_kwargs == config_kwargs
    # The manifest's setting is the registered one with the block's env keywords (communication for STAMP*).
    assert entry.env_kwargs == PAPER_SETTING | block.get("env_kwargs", {})
    env = persistent_monitoring_v0.parallel_env(**entry.env_kwargs)
    assert model.observation_space == env.observation_space("agent_0")
    assert model.action_space == env.action_space("agent_0")


def test_the_shipped_model_has_less_uncertainty_than_random_on_paired_episodes(tmp_path):
    """Eight paired episodes at the paper's setting, on evaluation seeds: COMPASS's Avg Unc is lower on average by
    more than two standard errors of the paired difference (docs/results.md has the 50-run numbers)."""
    evaluation.main(
        ["--models", f"compass={shipped_model('compass')}", "--methods", "compass", "random", "--nodes", "200",
         "--agents", "3", "--runs", "8", "--fig3-runs", "8", "--workers", "2", "--no-progress", "--out", str(tmp_path)]
    )  # fmt: skip
    rows = evaluation.read_results(tmp_path / "runs.csv")
    by_method = {m: {r["run"]: r["avg_unc"] for r in rows if r["method"] == m} for m in ("compass", "random")}
    differences = np.array([by_method["random"][run] - by_method["compass"][run] for run in range(8)])
    assert differences.mean() > 2 * differences.std(ddof=1) / np.sqrt(len(differences)), differences
