"""Zoo-style hyperparameter files: the shipped configs, parsing, validation errors, registered ids, atomic saves."""

import inspect
import zipfile
from pathlib import Path

import numpy as np
import pytest
import stable_baselines3.common.base_class as base_class
import torch
import yaml

from compass_sb3 import CompassPPO, make_vec_env
from compass_sb3.config_files import ConfigError, parse_override, read_blocks
from compass_sb3.registration import ENV_IDS, env_constructor
from compass_sb3.train import build_parser
from compass_sb3.train import main as train_main
from compass_sb3.zoo import ZOO_KEYS, load_hyperparameters, parse_block, parse_policy_kwargs

CONFIGS = Path(__file__).parents[1] / "zoo_configs"
COMPASS_YML = CONFIGS / "compass.yml"
TINY = "PersistentMonitoringTiny-v0"
ALGO_KEYWORDS = {
    name
    for cls in CompassPPO.__mro__
    if "__init__" in vars(cls)
    for name in inspect.signature(cls.__init__).parameters
    if name not in ("self", "policy", "env", "kwargs", "_init_setup_model")
}
# The switch each ablation file sets in every block's policy_kwargs (paper Table II, Section V-A).
ABLATIONS = {
    "compass_no_presence.yml": {"presence": False},
    "compass_no_presence_distance.yml": {"presence": False, "nearest_agent_distance": False},
    "compass_no_spatial_attention.yml": {"spatial_attention": False},
    "compass_no_temporal_attention.yml": {"temporal_attention": False},
    "stamp_star.yml": {"share_parameters": False, "centralized_critic": False},
    "stamp_star_no_communication.yml": {"share_parameters": False, "centralized_critic": False},
}
# The env keywords an ablation file adds to every block's env_kwargs.
ABLATION_ENV_KWARGS = {"stamp_star_no_communication.yml": {"communication": "none"}}
CONFIG_BLOCKS = [
    (path.name, env_id) for path in sorted(CONFIGS.glob("*.yml")) for env_id in yaml.safe_load(path.read_text())
]


def vec_env_of(config):
    """One env copy of a parsed block (its id's setting and env keywords)."""
    return make_vec_env(1, seed=0, env_fn=env_constructor(config.env_id, **config.env_kwargs))


def write_config(tmp_path: Path, text: str, name: str = "config.yml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def tiny_block(**changes) -> dict:
    """The tiny block of compass.yml with ``changes`` (a value of None removes the key)."""
    block = yaml.safe_load(COMPASS_YML.read_text())[TINY] | changes
    return {key: value for key, value in block.items() if value is not None}


# ----------------------------------------------------------------------------------------- the shipped configs
def test_every_shipped_file_has_the_three_registered_blocks():
    assert {path.name for path in CONFIGS.glob("*.yml")} == {"compass.yml", *ABLATIONS}
    for path in CONFIGS.glob("*.yml"):
        assert set(yaml.safe_load(path.read_text())) == set(ENV_IDS), path


def test_the_default_config_is_the_packaged_compass_yml():
    default = build_parser().parse_args([]).conf_file
    assert default.is_file() and default.read_text() == COMPASS_YML.read_text()


@pytest.mark.parametrize("name, env_id", CONFIG_BLOCKS, ids=[f"{n}:{e}" for n, e in CONFIG_BLOCKS])
def test_every_block_loads_in_the_zoo_format(name, env_id):
    raw = yaml.safe_load((CONFIGS / name).read_text())[env_id]
    # The zoo's format: n_envs, n_timesteps, policy, policy_kwargs as a dict(...) string, the rest algorithm keywords.
    assert isinstance(raw["n_envs"], int) and isinstance(raw["n_timesteps"], (int, float))
    assert raw["policy"] == "CompassPolicy"
    assert isinstance(raw["policy_kwargs"], str) and raw["policy_kwargs"].startswith("dict(")
    assert set(raw) - set(ZOO_KEYS) <= ALGO_KEYWORDS

    config = load_hyperparameters(CONFIGS / name, env_id)
    assert (config.env_id, config.n_envs, config.n_timesteps) == (env_id, raw["n_envs"], int(raw["n_timesteps"]))
    assert config.policy == "CompassPolicy" and config.raw == raw
    assert set(config.algo_kwargs) == set(raw) - {"n_envs", "n_timesteps", "policy", "env_kwargs"}
    assert config.env_kwargs == raw.get("env_kwargs", {})
    assert isinstance(config.algo_kwargs["policy_kwargs"], dict)
    assert {"d_model", "n_heads"} <= set(config.algo_kwargs["policy_kwargs"])
    for key in set(raw) - set(ZOO_KEYS):
        assert config.algo_kwargs[key] == raw[key], key


@pytest.mark.parametrize("name", sorted(ABLATIONS))
def test_ablation_files_are_compass_yml_with_their_switch(name):
    compass = yaml.safe_load(COMPASS_YML.read_text())
    ablation = yaml.safe_load((CONFIGS / name).read_text())
    for env_id, block in ablation.items():
        base = compass[env_id]
        changed = ("policy_kwargs", "env_kwargs")
        assert {k: v for k, v in block.items() if k not in changed} == {
            k: v for k, v in base.items() if k not in changed
        }, env_id
        assert block.get("env_kwargs", {}) == base.get("env_kwargs", {}) | ABLATION_ENV_KWARGS.get(name, {}), env_id
        parsed = load_hyperparameters(CONFIGS / name, env_id).algo_kwargs["policy_kwargs"]
        expected = load_hyperparameters(COMPASS_YML, env_id).algo_kwargs["policy_kwargs"] | ABLATIONS[name]
        assert parsed == expected, env_id


@pytest.mark.parametrize("name", sorted(ABLATIONS))
def test_ablation_switch_reaches_the_policy(name):
    config = load_hyperparameters(CONFIGS / name, TINY)
    model = CompassPPO(config.policy, vec_env_of(config), **config.algo_kwargs)
    for switch, value in ABLATIONS[name].items():
        assert getattr(model.policy, switch) is value, switch
    for keyword, value in ABLATION_ENV_KWARGS.get(name, {}).items():
        assert model.get_env().get_attr(keyword) == [value] * model.get_env().num_envs, keyword
    assert model.policy.d_model == 32 and model.n_steps == 20 and model.batch_size == 40


# ----------------------------------------------------------------------------------------- registered env ids
@pytest.mark.parametrize(
    "env_id, sizes",
    [
        ("PersistentMonitoring-v0", dict(n_nodes=200, n_agents=3, n_targets=8, budget=30)),
        ("PersistentMonitoringCPU-v0", dict(n_nodes=200, n_agents=3, n_targets=8, budget=30)),
        (TINY, dict(n_nodes=30, k_neighbors=6, n_agents=2, n_targets=2, budget=10)),
    ],
)
def test_registered_ids_build_envs_of_the_documented_sizes(env_id, sizes):
    env = env_constructor(env_id)()
    assert {key: getattr(env, key) for key in sizes} == sizes
    observations, _ = env.reset(seed=0)
    assert len(observations) == sizes["n_agents"]
    assert observations["agent_0"]["node_graph"].shape[0] == sizes["n_nodes"]
    if env_id == TINY:  # an episode lasts `budget` team steps
        steps = 0
        while env.agents:
            observations, *_ = env.step({a: int(np.flatnonzero(o["action_mask"])[0]) for a, o in observations.items()})
            steps += 1
        assert steps == sizes["budget"]


def test_env_constructor_applies_overrides_and_rejects_unknown_ids():
    env = env_constructor(TINY, budget=4, target_speed=0.5)()
    assert (env.budget, env.target_speed, env.n_nodes, env.n_agents) == (4, 0.5, 30, 2)
    with pytest.raises(ValueError, match=r"unknown env id 'NoSuchEnv-v0'.*PersistentMonitoringTiny-v0"):
        env_constructor("NoSuchEnv-v0")
    with pytest.raises(ValueError, match=r"^env_kwargs: \['nodes'\] are not keywords of persistent_monitoring_v0"):
        env_constructor(TINY, nodes=30)


def test_ids_live_in_the_projects_registry_not_gymnasiums():
    import gymnasium

    import compass_sb3.experiment  # noqa: F401  (the whole training stack, imported)

    assert not set(ENV_IDS) & set(gymnasium.registry)


# ----------------------------------------------------------------------------------------- values and schedules
def test_lin_schedules_become_linear_schedules(tmp_path):
    block = tiny_block(learning_rate="lin_3e-4", clip_range="lin_0.2")
    config = load_hyperparameters(write_config(tmp_path, yaml.safe_dump({TINY: block})), TINY)
    learning_rate, clip_range = config.algo_kwargs["learning_rate"], config.algo_kwargs["clip_range"]
    assert learning_rate(1.0) == pytest.approx(3e-4) and learning_rate(0.5) == pytest.approx(1.5e-4)
    assert learning_rate(0.0) == pytest.approx(0.0)
    assert clip_range(1.0) == pytest.approx(0.2) and clip_range(0.5) == pytest.approx(0.1)
    model = CompassPPO(config.policy, vec_env_of(config), **config.algo_kwargs)
    assert model.lr_schedule(1.0) == pytest.approx(3e-4) and model.lr_schedule(0.5) == pytest.approx(1.5e-4)
    assert model.clip_range(0.5) == pytest.approx(0.1)


def test_yaml_float_tags_and_policy_kwargs_names(tmp_path):
    text = f"""
{TINY}:
  n_envs: 1
  n_timesteps: !!float 2e3
  policy: CompassPolicy
  policy_kwargs: "dict(d_model=16, n_heads=2, optimizer_class=th.optim.AdamW, optimizer_kwargs=dict(eps=1e-5))"
  n_steps: 10
  batch_size: 20
  learning_rate: !!float 1e-4
  ent_coef: !!float 1e-3
"""
    config = load_hyperparameters(write_config(tmp_path, text), TINY)
    assert config.n_timesteps == 2000 and isinstance(config.n_timesteps, int)
    assert config.algo_kwargs["learning_rate"] == 1e-4 and config.algo_kwargs["ent_coef"] == 1e-3
    assert config.algo_kwargs["policy_kwargs"] == dict(
        d_model=16, n_heads=2, optimizer_class=torch.optim.AdamW, optimizer_kwargs=dict(eps=1e-5)
    )
    model = CompassPPO(config.policy, vec_env_of(config), **config.algo_kwargs)
    assert type(model.policy.optimizer) is torch.optim.AdamW and model.policy.d_model == 16


def test_policy_kwargs_parse_literals_and_known_names():
    parsed = parse_policy_kwargs("dict(act=nn.ReLU, t=torch.nn.Tanh, a=[1, 2], b=(3,), c={'x': -1.5}, d=None)", "w")
    assert parsed == dict(act=torch.nn.ReLU, t=torch.nn.Tanh, a=[1, 2], b=(3,), c={"x": -1.5}, d=None)
    assert parsed["act"] is torch.nn.ReLU


def test_policy_kwargs_may_be_a_yaml_mapping(tmp_path):
    block = tiny_block(n_envs=1, policy_kwargs={"d_model": 16, "n_heads": 2, "presence": False})
    config = load_hyperparameters(write_config(tmp_path, yaml.safe_dump({TINY: block})), TINY)
    assert config.algo_kwargs["policy_kwargs"] == {"d_model": 16, "n_heads": 2, "presence": False}
    model = CompassPPO(config.policy, vec_env_of(config), **config.algo_kwargs)
    assert model.policy.d_model == 16 and model.policy.presence is False


def test_policy_kwargs_mapping_resolves_known_names():
    parsed = parse_policy_kwargs({"d_model": 16, "optimizer_class": "optim.AdamW"}, "w")
    assert parsed["optimizer_class"] is torch.optim.AdamW


@pytest.mark.parametrize("text", ["[1, 2]", "5"])
def test_policy_kwargs_must_be_a_dict(text):
    with pytest.raises(ConfigError, match="policy_kwargs"):
        parse_policy_kwargs(text, "w")


def test_overrides_update_the_block():
    overrides = parse_override(
        ["n_epochs:2", "learning_rate:lin_3e-4", "policy_kwargs:dict(d_model=16, n_heads=2)"], "p"
    )
    assert overrides == {"n_epochs": 2, "learning_rate": "lin_3e-4", "policy_kwargs": "dict(d_model=16, n_heads=2)"}
    config = load_hyperparameters(COMPASS_YML, TINY, overrides=overrides)
    assert config.algo_kwargs["n_epochs"] == 2 and config.raw["n_epochs"] == 2
    assert config.algo_kwargs["learning_rate"](0.5) == pytest.approx(1.5e-4)
    assert config.algo_kwargs["policy_kwargs"] == {"d_model": 16, "n_heads": 2}
    assert config.raw["learning_rate"] == "lin_3e-4"  # config.yml keeps what was written
    assert parse_override(["reward_weights:[1, 0.5, 0]", "curriculum:false"], "p") == {
        "reward_weights": [1, 0.5, 0],
        "curriculum": False,
    }


def test_a_keyword_whose_annotation_admits_none_takes_null(tmp_path):
    path = write_config(tmp_path, yaml.safe_dump({TINY: {**tiny_block(), "torch_threads": None}}))
    assert load_hyperparameters(path, TINY).algo_kwargs["torch_threads"] is None  # CompassPPO: torch's own setting


def test_parse_block_round_trips_through_yaml():
    config = load_hyperparameters(COMPASS_YML, "PersistentMonitoringCPU-v0")
    again = parse_block(yaml.safe_load(yaml.safe_dump(config.raw)), config.env_id, CompassPPO, "config.yml")
    assert (again.n_envs, again.n_timesteps, again.policy) == (config.n_envs, config.n_timesteps, config.policy)
    assert again.algo_kwargs == config.algo_kwargs and again.env_kwargs == config.env_kwargs


# ----------------------------------------------------------------------------------------- bad files: clear errors
BAD_BLOCKS = {
    "unknown-key": (tiny_block(n_epoch=3), r"unknown key\(s\) \['n_epoch'\]"),
    "string-int": (tiny_block(n_epochs="three"), r"n_epochs must be int, got 'three'"),
    "float-int": (tiny_block(batch_size=2.5), r"batch_size must be int, got 2.5"),
    "int-bool": (tiny_block(curriculum=3), r"curriculum must be bool, got 3"),
    "bool-float": (tiny_block(gamma=True), r"gamma must be int or float, got True"),
    "no-n_timesteps": (tiny_block(n_timesteps=None), r"n_timesteps is required"),
    "no-policy": (tiny_block(policy=None), r"policy is required"),
    "zero-envs": (tiny_block(n_envs=0), r"n_envs must be an integer >= 1, got 0"),
    "normalize": (tiny_block(normalize=True), r"normalize is not supported"),
    "frame_stack": (tiny_block(frame_stack=4), r"frame_stack is not supported"),
    "lin_abc": (tiny_block(learning_rate="lin_abc"), r"learning_rate: 'lin_abc' is not lin_<number>"),
    "bare-string-rate": (tiny_block(learning_rate="fast"), r"learning_rate must be a number or lin_<number>"),
    "unknown-name": (tiny_block(policy_kwargs="dict(act=nn.Foo)"), r"policy_kwargs uses unknown name 'nn.Foo'"),
    "call": (tiny_block(policy_kwargs="dict(act=nn.ReLU())"), r"policy_kwargs may hold only literals"),
    "not-python": (tiny_block(policy_kwargs="dict(d_model=="), r"policy_kwargs is not a dict\(\.\.\.\) expression"),
    "env_kwargs-list": (tiny_block(env_kwargs=[1, 2]), r"env_kwargs must be a mapping"),
    "wrapper-two-keys": (tiny_block(env_wrapper={"a.b": {}, "c.d": {}}), r"env_wrapper: a mapping names one module"),
    "policy-typo": (tiny_block(policy="CompassPolcy"), r"policy must be one of \['CnnPolicy', 'CompassPolicy'"),
    "policy-list": (tiny_block(policy=["CompassPolicy"]), r"policy must be one of .*, got \['CompassPolicy'\]"),
    "policy_kwargs-typo": (
        tiny_block(policy_kwargs="dict(d_modl=32)"),
        r"policy_kwargs: \['d_modl'\] are not keywords of CompassPolicy",
    ),
    "policy_kwargs-positional": (
        tiny_block(policy_kwargs={"lr_schedule": 0.1}),
        r"policy_kwargs: \['lr_schedule'\] are not keywords",
    ),
    "string-optional-int": (tiny_block(torch_threads="two"), r"torch_threads must be int or None, got 'two'"),
}


@pytest.mark.parametrize("block, match", BAD_BLOCKS.values(), ids=BAD_BLOCKS.keys())
def test_bad_blocks_fail_naming_file_block_and_key(tmp_path, block, match):
    path = write_config(tmp_path, yaml.safe_dump({TINY: block}))
    with pytest.raises(ConfigError, match=match) as error:
        load_hyperparameters(path, TINY)
    assert str(error.value).startswith(f"{path}:{TINY}: ")
    # The command line reports the same error, before it creates any output.
    with pytest.raises(SystemExit) as exit_:
        train_main(["--env", TINY, "-conf", str(path), "-f", str(tmp_path / "logs"), "--verbose", "0"])
    assert str(exit_.value) == f"compass train: error: {error.value}"
    assert not (tmp_path / "logs").exists()


@pytest.mark.parametrize(
    "text, match",
    [
        (f"{TINY}:\n  n_envs: [1, 2\n", "not valid YAML"),
        ("- just\n- a list\n", "must map env ids to blocks"),
        (f"{TINY}: 3\n", "must map env ids to blocks"),
        ("", "must map env ids to blocks"),
        (f"{TINY}:\n  n_epochs: 1\n  n_epochs: 3\n", "line 3, column 3: the key 'n_epochs' is given twice"),
    ],
    ids=["syntax", "list", "scalar-block", "empty", "duplicate-key"],
)
def test_malformed_files_fail_naming_the_file(tmp_path, text, match):
    path = write_config(tmp_path, text)
    with pytest.raises(ConfigError, match=match) as error:
        load_hyperparameters(path, TINY)
    assert str(error.value).startswith(f"{path}: ")


def test_yaml_merge_keys_still_work_and_may_be_overridden(tmp_path):
    text = f"base: &base {{n_epochs: 1, gamma: 0.9}}\n{TINY}:\n  <<: *base\n  n_epochs: 3\n"
    assert read_blocks(write_config(tmp_path, text))[TINY] == {"n_epochs": 3, "gamma": 0.9}


def test_missing_file_and_missing_block(tmp_path):
    with pytest.raises(ConfigError, match="no such hyperparameter file") as error:
        load_hyperparameters(tmp_path / "nope.yml", TINY)
    assert str(tmp_path / "nope.yml") in str(error.value)
    path = write_config(tmp_path, yaml.safe_dump({"Other-v0": tiny_block(), "Another-v0": tiny_block()}))
    with pytest.raises(ConfigError) as error:
        load_hyperparameters(path, TINY)
    assert str(error.value) == f"{path}: no block for env id '{TINY}'; blocks: ['Another-v0', 'Other-v0']"
    with pytest.raises(ConfigError, match="unknown --algo 'a2c'"):
        load_hyperparameters(COMPASS_YML, TINY, algo="a2c")


def test_yaml_tags_that_build_objects_are_refused(tmp_path):
    path = write_config(tmp_path, f"{TINY}:\n  n_envs: !!python/object/apply:os.getcwd []\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_hyperparameters(path, TINY)


@pytest.mark.parametrize(
    "template",
    [
        "__import__('os').system('touch {marker}')",
        "dict(a=open('{marker}', 'w'))",
        "dict(a=__import__('pathlib').Path('{marker}').touch())",
        "dict(**__import__('os').system('touch {marker}'))",
    ],
    ids=["system", "open", "touch", "double-star"],
)
def test_malicious_policy_kwargs_are_rejected_without_being_evaluated(tmp_path, template):
    marker = tmp_path / "pwned"
    path = write_config(tmp_path, yaml.safe_dump({TINY: tiny_block(policy_kwargs=template.format(marker=marker))}))
    with pytest.raises(ConfigError, match="policy_kwargs") as error:
        load_hyperparameters(path, TINY)
    assert str(path) in str(error.value)
    assert not marker.exists()


# ----------------------------------------------------------------------------------------- atomic saves
@pytest.fixture
def tiny_model():
    vec_env = make_vec_env(1, dict(n_nodes=20, k_neighbors=4, n_agents=2, n_targets=1, budget=4), seed=0)
    return CompassPPO("CompassPolicy", vec_env, n_steps=4, batch_size=8, policy_kwargs=dict(d_model=16, n_heads=2))


def test_save_replaces_an_existing_file(tmp_path, tiny_model):
    path = tmp_path / "model.zip"
    tiny_model.save(path)
    first = path.read_bytes()
    tiny_model.num_timesteps = 777
    tiny_model.save(path)
    assert path.read_bytes() != first
    assert CompassPPO.load(path).num_timesteps == 777
    tiny_model.save(tmp_path / "no_suffix")  # SB3 adds .zip
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.zip", "no_suffix.zip"]


@pytest.mark.parametrize("partial", [True, False], ids=["half-written", "nothing-written"])
def test_a_failed_save_keeps_the_previous_file(tmp_path, tiny_model, monkeypatch, partial):
    path = tmp_path / "model.zip"
    tiny_model.num_timesteps = 123
    tiny_model.save(path)
    before = path.read_bytes()
    targets = []

    def crashing_save(save_path, data=None, params=None, pytorch_variables=None, verbose=0):
        targets.append(Path(save_path))
        if partial:
            with zipfile.ZipFile(save_path, "w") as archive:
                archive.writestr("data", '{"half": ')
        raise OSError("disk full")

    monkeypatch.setattr(base_class, "save_to_zip_file", crashing_save)
    tiny_model.num_timesteps = 456
    with pytest.raises(OSError, match="disk full"):
        tiny_model.save(path)
    assert targets and targets[0] != path and targets[0].parent == tmp_path  # written next to it, not over it
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["model.zip"]  # no temporary file left
    monkeypatch.undo()
    assert CompassPPO.load(path).num_timesteps == 123


# ----------------------------------------------------------------------------------------- configs are data
def test_an_untrusted_config_cannot_run_code(tmp_path):
    marker = tmp_path / "PWNED"
    block = tiny_block(callback=[{"subprocess.getoutput": {"cmd": f"touch {marker}"}}])
    path = write_config(tmp_path, yaml.safe_dump({TINY: block}))
    with pytest.raises(ConfigError) as error:
        load_hyperparameters(path, TINY)
    assert not marker.exists()
    assert str(error.value).startswith(
        f"{path}:{TINY}: callback: 'subprocess.getoutput' is not allowed in an untrusted"
    )
    assert "--trust-config" in str(error.value)
    for key in ("env_wrapper", "vec_env_wrapper"):
        path = write_config(tmp_path, yaml.safe_dump({TINY: tiny_block(**{key: "builtins.print"})}))
        with pytest.raises(ConfigError, match=rf"^{path}:{TINY}: {key}: 'builtins.print' is not allowed"):
            load_hyperparameters(path, TINY)
    # the command line refuses it before any output, and runs it only when told the file is trusted
    path = write_config(tmp_path, yaml.safe_dump({TINY: block}))
    argv = ["--env", TINY, "-conf", str(path), "-f", str(tmp_path / "logs"), "--verbose", "0", "--eval-freq", "-1"]
    with pytest.raises(SystemExit, match="is not allowed in an untrusted config"):
        train_main(argv)
    assert not marker.exists() and not (tmp_path / "logs").exists()
    with pytest.raises(SystemExit, match="callback"):  # getoutput's result is no callback: SB3 refuses it
        train_main([*argv, "--trust-config", "-n", "40"])
    assert marker.exists()


def test_allowed_callables_load_from_an_untrusted_config(tmp_path):
    block = tiny_block(
        n_envs=1,
        callback=[{"stable_baselines3.common.callbacks.StopTrainingOnMaxEpisodes": {"max_episodes": 1}}],
        env_wrapper=[{"supersuit.clip_reward_v0": {"lower_bound": -1, "upper_bound": 1}}],
        vec_env_wrapper="stable_baselines3.common.vec_env.VecCheckNan",
    )
    config = load_hyperparameters(write_config(tmp_path, yaml.safe_dump({TINY: block})), TINY)
    assert type(config.callbacks[0]).__name__ == "StopTrainingOnMaxEpisodes"
    assert len(config.env_wrappers) == 1 and len(config.vec_env_wrappers) == 1


def test_a_fractional_step_count_is_refused(tmp_path):
    path = write_config(tmp_path, yaml.safe_dump({TINY: tiny_block(n_timesteps=160.7)}))
    with pytest.raises(ConfigError, match=r"n_timesteps must be a whole number >= 1, got 160.7"):
        load_hyperparameters(path, TINY)
