"""The ``compass`` command line: train (layout, TensorBoard, continuation, resume, -optimize), enjoy, demo, errors."""

import csv
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from PIL import Image
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecMonitor
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from tensorboard.plugins.hparams import plugin_data_pb2

from compass_sb3 import CompassPPO, demo, make_vec_env
from compass_sb3.callbacks import AtomicEvalCallback
from compass_sb3.cli import main as cli_main
from compass_sb3.config_files import ConfigError
from compass_sb3.enjoy import find_model
from compass_sb3.enjoy import main as enjoy_main
from compass_sb3.process import BLAS_THREAD_VARIABLES
from compass_sb3.registration import env_constructor, resolve_env_kwargs
from compass_sb3.train import main as train_main
from compass_sb3.tuning import SEARCHED_KEYWORDS, sample_compass_ppo_params
from compass_sb3.zoo import load_hyperparameters, parse_block

CONFIGS = Path(__file__).parents[1] / "zoo_configs"
COMPASS_YML = CONFIGS / "compass.yml"
TINY = "PersistentMonitoringTiny-v0"
# The tiny block: 4 env copies of M = 2 agents, n_steps 20: one rollout is 160 agent steps.
ROLLOUT = 4 * 2 * 20
BUDGET = 10
METRICS = ("avg_unc", "jsd", "rmse", "min_visits", "avg_visits")


def train_args(root: Path, *extra: str, n: int = 320) -> list[str]:
    """Flags of a quiet tiny run writing under ``root``."""
    return ["--algo", "compass_ppo", "--env", TINY, "-conf", str(COMPASS_YML), "-f", str(root / "logs"),
            "-n", str(n), "--seed", "0", "--verbose", "0", *extra]  # fmt: skip


def experiment(root: Path, n: int = 1) -> Path:
    return root / "logs" / "compass_ppo" / f"{TINY}_{n}"


def events(run: Path) -> EventAccumulator:
    accumulator = EventAccumulator(str(run), size_guidance={"scalars": 0, "images": 0, "tensors": 0})
    accumulator.Reload()
    return accumulator


def system_exit_message(argv: list[str], main=train_main) -> str:
    with pytest.raises(SystemExit) as error:
        main(argv)
    return str(error.value)


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    """One tiny run with every output: TensorBoard, evaluations, checkpoints, -params and --env-kwargs overrides."""
    root = tmp_path_factory.mktemp("trained")
    train_main(train_args(root, "-tb", str(root / "runs"), "--eval-freq", "160", "--eval-episodes", "1",
                          "--save-freq", "160", "-params", "n_epochs:1", "learning_rate:lin_3e-4",
                          "--env-kwargs", "target_speed:0.5"))  # fmt: skip
    return root


# ----------------------------------------------------------------------------------------- compass train
def test_train_writes_the_zoo_layout(trained):
    folder = experiment(trained)
    assert sorted(p.name for p in (trained / "logs" / "compass_ppo").iterdir()) == [f"{TINY}_1"]
    assert {p.name for p in folder.iterdir()} == {
        f"{TINY}.zip",
        "best_model.zip",
        "rl_model_160_steps.zip",
        "rl_model_320_steps.zip",
        "evaluations.npz",
        TINY,
    }
    assert sorted(p.name for p in (folder / TINY).iterdir()) == ["args.yml", "config.yml"]
    np.testing.assert_array_equal(np.load(folder / "evaluations.npz")["timesteps"], [160, 320])
    for name, steps in (("rl_model_160_steps.zip", 160), ("rl_model_320_steps.zip", 320), ("best_model.zip", None)):
        model = CompassPPO.load(folder / name)
        assert steps is None or model.num_timesteps == steps, name


def test_config_yml_round_trips_with_the_overrides(trained):
    saved = yaml.safe_load((experiment(trained) / TINY / "config.yml").read_text())
    block = yaml.safe_load(COMPASS_YML.read_text())[TINY]
    # every env keyword of the run, K, M, N and B among them (YAML writes tuples as lists)
    env_kwargs = {
        key: list(v) if isinstance(v, tuple) else v for key, v in resolve_env_kwargs(TINY, target_speed=0.5).items()
    }
    assert saved == {**block, "n_epochs": 1, "learning_rate": "lin_3e-4", "env_kwargs": env_kwargs}
    assert {key: saved["env_kwargs"][key] for key in ("n_nodes", "n_agents", "n_targets", "budget")} == {
        "n_nodes": 30,
        "n_agents": 2,
        "n_targets": 2,
        "budget": 10,
    }
    again = parse_block(saved, TINY, CompassPPO, "config.yml")
    expected = load_hyperparameters(COMPASS_YML, TINY, overrides={"n_epochs": 1, "learning_rate": "lin_3e-4"})
    assert (again.n_envs, again.n_timesteps, again.policy) == (expected.n_envs, expected.n_timesteps, expected.policy)
    assert again.env_kwargs == env_kwargs
    learning_rate = again.algo_kwargs.pop("learning_rate")
    assert learning_rate(1.0) == pytest.approx(3e-4) and learning_rate(0.5) == pytest.approx(1.5e-4)
    expected.algo_kwargs.pop("learning_rate")
    assert again.algo_kwargs == expected.algo_kwargs

    args = yaml.safe_load((experiment(trained) / TINY / "args.yml").read_text())
    assert args["env"] == TINY and args["n_timesteps"] == 320 and args["conf_file"] == str(COMPASS_YML)
    assert args["seed"] == 0 and args["hyperparams"] == {"n_epochs": 1, "learning_rate": "lin_3e-4"}
    assert args["env_kwargs"] == {"target_speed": 0.5} and args["trained_agent"] is None


def test_evaluations_npz_is_replaced_whole_or_not_at_all(tmp_path):
    class FailsAtTheSecondEvaluation(BaseCallback):
        def _on_step(self) -> bool:
            if self.n_calls == 2:  # after SB3 has written the second evaluation's file
                raise RuntimeError("crash")
            return True

    small = dict(n_nodes=30, k_neighbors=6, n_agents=2, n_targets=2, budget=5)
    model = CompassPPO("CompassPolicy", make_vec_env(1, small, seed=0), n_steps=5, batch_size=10, n_epochs=1,
                       policy_kwargs=dict(d_model=32, n_heads=2), seed=0)  # fmt: skip
    callback = AtomicEvalCallback(VecMonitor(make_vec_env(1, small, seed=1)), n_eval_episodes=2, eval_freq=5,
                                  log_path=str(tmp_path), callback_after_eval=FailsAtTheSecondEvaluation())  # fmt: skip
    with pytest.raises(RuntimeError, match="crash"):
        model.learn(40, callback=callback)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["evaluations.npz"]  # no temporary file left
    np.testing.assert_array_equal(np.load(tmp_path / "evaluations.npz")["timesteps"], [10])  # the first one, whole


def test_the_final_model_loads_with_the_overrides_and_acts(trained):
    model = CompassPPO.load(experiment(trained) / f"{TINY}.zip")
    assert model.num_timesteps == 320 and model.n_epochs == 1 and model.team_size == 2
    assert model.lr_schedule(0.5) == pytest.approx(1.5e-4)
    assert model.policy.d_model == 32
    env = env_constructor(TINY, target_speed=0.5)()
    observations, _ = env.reset(seed=0)
    steps = 0
    while env.agents:
        actions = model.act(observations)
        assert set(actions) == set(env.agents)
        assert all(observations[agent]["action_mask"][action] == 1 for agent, action in actions.items())
        observations, *_ = env.step(actions)
        steps += 1
    assert steps == BUDGET
    with pytest.raises(ValueError, match="observations holds no agent"):
        model.act({agent: observations[agent] for agent in env.agents})  # the episode is over: no agent left
    observations, _ = env_constructor(TINY, history=16)().reset(seed=0)  # 8 pooled slots
    with pytest.raises(ValueError, match="2 targets and 4 history slots, the env gives 2 and 8"):
        model.act(observations)


def test_tensorboard_gets_sb3_compass_image_and_hparams(trained):
    (run,) = (trained / "runs").iterdir()
    assert run.name == f"{TINY}_1"
    accumulator = events(run)
    tags = accumulator.Tags()
    expected = {"rollout/ep_rew_mean", "train/value_loss", "train/learning_rate", "time/fps", "eval/mean_reward"}
    expected |= {f"compass/{name}" for name in ("team_return", "alpha_info", "curriculum_progress", *METRICS)}
    assert expected <= set(tags["scalars"])
    assert [event.step for event in accumulator.Scalars("compass/team_return")] == [160, 320]
    assert [event.step for event in accumulator.Scalars("eval/mean_reward")] == [160, 320]
    # The belief picture after each evaluation.
    assert tags["images"] == ["eval/belief_map"]
    images = accumulator.Images("eval/belief_map")
    assert [image.step for image in images] == [160, 320] and images[0].width > 100 and images[0].height > 100
    # SB3 writes HParam as the three HParams-plugin summaries of torch's `hparams()` (no tensor values).
    content = accumulator.PluginTagToContent("hparams")
    assert {"_hparams_/experiment", "_hparams_/session_start_info", "_hparams_/session_end_info"} <= set(content)
    start = plugin_data_pb2.HParamsPluginData.FromString(content["_hparams_/session_start_info"]).session_start_info
    assert start.hparams["env_id"].string_value == TINY
    assert start.hparams["n_epochs"].number_value == 1 and start.hparams["learning_rate"].string_value == "lin_3e-4"
    assert start.hparams["policy_kwargs"].string_value == "dict(d_model=32, n_heads=2)"
    experiment_info = plugin_data_pb2.HParamsPluginData.FromString(content["_hparams_/experiment"]).experiment
    metrics = {info.name.tag for info in experiment_info.metric_infos}
    assert metrics == {"compass/team_return", "compass/avg_unc", "eval/mean_reward"}


def copied_run(trained: Path, root: Path) -> None:
    """The trained run's logs and TensorBoard folder copied under ``root``, as if it had been trained there."""
    shutil.copytree(trained, root, dirs_exist_ok=True)
    args = experiment(root) / TINY / "args.yml"
    args.write_text(yaml.safe_dump({**yaml.safe_load(args.read_text()), "tensorboard_log": str(root / "runs")}))


def test_continuing_with_i_adds_steps_and_extends_the_tensorboard_run(trained, tmp_path):
    copied_run(trained, tmp_path)
    first = experiment(tmp_path) / f"{TINY}.zip"
    train_main(train_args(tmp_path, "-i", str(first), "-tb", str(tmp_path / "runs"), "--eval-freq", "-1"))
    folder = experiment(tmp_path, 2)  # a second run goes to _2
    assert sorted(p.name for p in folder.iterdir()) == [TINY, f"{TINY}.zip"]
    assert yaml.safe_load((folder / TINY / "args.yml").read_text())["trained_agent"] == str(first)
    model = CompassPPO.load(folder / f"{TINY}.zip")
    assert 320 + 320 <= model.num_timesteps < 320 + 320 + ROLLOUT and model.num_timesteps % ROLLOUT == 0
    assert CompassPPO.load(first).num_timesteps == 320
    # The TensorBoard curve goes on in the same run folder.
    assert [p.name for p in (tmp_path / "runs").iterdir()] == [f"{TINY}_1"]
    steps = [event.step for event in events(tmp_path / "runs" / f"{TINY}_1").Scalars("compass/team_return")]
    assert steps[:2] == [160, 320] and steps[2:] and min(steps[2:]) > 320 and max(steps) == model.num_timesteps


def test_continuing_under_another_tensorboard_folder_starts_a_new_run_there(trained, tmp_path):
    # another -tb holds a run of the same name from another experiment: it is left alone
    first, other = experiment(trained) / f"{TINY}.zip", tmp_path / "other_runs"
    (other / f"{TINY}_1").mkdir(parents=True)
    train_main(train_args(tmp_path, "-i", str(first), "-tb", str(other), "--eval-freq", "-1", n=160))
    assert sorted(p.name for p in other.iterdir()) == [f"{TINY}_1", f"{TINY}_2"]
    assert not any((other / f"{TINY}_1").iterdir())
    assert max(event.step for event in events(other / f"{TINY}_2").Scalars("compass/team_return")) > 320


def test_continuing_an_older_run_writes_to_its_own_tensorboard_folder(trained, tmp_path):
    copied_run(trained, tmp_path)
    runs = tmp_path / "runs"
    train_main(train_args(tmp_path, "-tb", str(runs), "--eval-freq", "-1", n=160))  # a newer run: _2 and runs/_2
    assert yaml.safe_load((experiment(tmp_path, 2) / TINY / "args.yml").read_text())["tensorboard_run"] == f"{TINY}_2"
    newer = sorted(event.step for event in events(runs / f"{TINY}_2").Scalars("compass/team_return"))
    train_main(train_args(tmp_path, "-i", str(experiment(tmp_path) / f"{TINY}.zip"), "-tb", str(runs),
                          "--eval-freq", "-1", n=160))  # fmt: skip
    assert sorted(p.name for p in runs.iterdir()) == [f"{TINY}_1", f"{TINY}_2"]
    assert sorted(event.step for event in events(runs / f"{TINY}_2").Scalars("compass/team_return")) == newer
    steps = [event.step for event in events(runs / f"{TINY}_1").Scalars("compass/team_return")]
    assert max(steps) > 320  # run 1's curve goes on
    assert yaml.safe_load((experiment(tmp_path, 3) / TINY / "args.yml").read_text())["tensorboard_run"] == f"{TINY}_1"


def test_continuing_applies_params_overrides_and_the_new_seed(trained, tmp_path):
    first = experiment(trained) / f"{TINY}.zip"
    extra = ("-i", str(first), "--eval-freq", "-1", "-params", "n_epochs:3", "--seed", "7")
    train_main(train_args(tmp_path, *extra, n=160))
    assert yaml.safe_load((experiment(tmp_path) / TINY / "config.yml").read_text())["n_epochs"] == 3
    continued = CompassPPO.load(experiment(tmp_path) / f"{TINY}.zip")
    assert continued.n_epochs == 3
    assert (CompassPPO.load(first).seed, continued.seed) == (0, 7)


def test_a_killed_run_leaves_loadable_checkpoints_and_resumes(tmp_path):
    folder = experiment(tmp_path)
    command = [sys.executable, "-m", "compass_sb3.train",
               *train_args(tmp_path, "--save-freq", "80", "--eval-freq", "-1", n=200_000)]  # fmt: skip
    process = subprocess.Popen(command, cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 90
        while len(list(folder.glob("rl_model_*_steps.zip"))) < 2:
            assert process.poll() is None, process.stderr.read().decode()
            assert time.monotonic() < deadline, "no checkpoint within 90 s"
            time.sleep(0.02)
        process.send_signal(signal.SIGKILL)
        process.wait(timeout=30)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait(timeout=30)
        process.stderr.close()
    assert process.returncode == -signal.SIGKILL
    assert not (folder / f"{TINY}.zip").exists()  # killed before the final save
    checkpoints = sorted(folder.glob("rl_model_*_steps.zip"), key=lambda p: int(p.name.split("_")[2]))
    for checkpoint in checkpoints:
        assert CompassPPO.load(checkpoint).num_timesteps == int(checkpoint.name.split("_")[2]), checkpoint
    # A save cut short can leave only its hidden temporary file, never a half-written model under a model's name.
    for path in folder.iterdir():
        if path.suffix == ".zip" and not path.name.startswith("."):
            CompassPPO.load(path)
        else:
            assert path.name == TINY or (path.name.startswith(".rl_model_") and ".tmp" in path.name), path

    last = checkpoints[-1]
    steps = int(last.name.split("_")[2])
    train_main(train_args(tmp_path, "-i", str(last), "--eval-freq", "-1", n=320))
    resumed = CompassPPO.load(experiment(tmp_path, 2) / f"{TINY}.zip")
    assert resumed.num_timesteps >= steps + 320 and (resumed.num_timesteps - steps) % ROLLOUT == 0


def test_optimize_writes_a_ready_zoo_block_and_the_trials(tmp_path):
    train_main(train_args(tmp_path, "-optimize", "--n-trials", "1", "--eval-episodes", "1", "--n-evaluations", "1"))
    folder = experiment(tmp_path)
    assert sorted(p.name for p in folder.iterdir()) == ["best_hyperparameters.yml", "trials.csv"]
    assert list(yaml.safe_load((folder / "best_hyperparameters.yml").read_text())) == [TINY]
    config = load_hyperparameters(folder / "best_hyperparameters.yml", TINY)
    assert config.n_envs == 4 and config.n_timesteps == 2000 and config.policy == "CompassPolicy"
    assert config.algo_kwargs["batch_size"] % 2 == 0 and config.algo_kwargs["policy_kwargs"]["d_model"] in (32, 64, 128)
    with (folder / "trials.csv").open() as stream:
        (row,) = list(csv.DictReader(stream))
    assert row["number"] == "0" and row["state"] == "COMPLETE" and math.isfinite(float(row["value"]))
    assert int(row["d_model"]) == config.algo_kwargs["policy_kwargs"]["d_model"]
    assert float(row["learning_rate"]) == pytest.approx(config.algo_kwargs["learning_rate"])


def test_a_resumed_study_does_not_replay_its_first_suggestions(tmp_path):
    study = ["-optimize", "--n-trials", "1", "--eval-episodes", "1", "--n-evaluations", "1", "--sampler", "random",
             "--storage", f"sqlite:///{tmp_path / 'study.db'}", "--study-name", "s"]  # fmt: skip
    for _ in range(2):  # the same command twice, with the same --seed
        train_main(train_args(tmp_path, *study))
    with (experiment(tmp_path, 2) / "trials.csv").open() as stream:
        first, second = list(csv.DictReader(stream))
    assert (first["number"], second["number"]) == ("0", "1")
    assert first["learning_rate"] != second["learning_rate"]


def test_optimizing_an_ablation_keeps_its_switch(tmp_path):
    argv = train_args(tmp_path, "-optimize", "--n-trials", "1", "--eval-episodes", "1", "--n-evaluations", "1")
    argv[argv.index(str(COMPASS_YML))] = str(CONFIGS / "compass_no_presence.yml")
    train_main(argv)
    config = load_hyperparameters(experiment(tmp_path) / "best_hyperparameters.yml", TINY)
    assert config.algo_kwargs["policy_kwargs"].get("presence") is False


def test_optimizing_a_block_whose_heads_fit_no_d_model_fails_before_any_output(tmp_path):
    argv = train_args(tmp_path, "-optimize", "--n-trials", "1", "-params", 'policy_kwargs:"dict(n_heads=3)"')
    message = system_exit_message(argv)
    assert message.startswith("compass train: error: -optimize: the block's n_heads (3) divides none of")
    assert not (tmp_path / "logs").exists()


def test_optimizing_a_block_with_a_value_out_of_range_fails_before_the_study(tmp_path, monkeypatch):
    import optuna

    def no_study(*args, **kwargs):
        raise AssertionError("the study was created: the value was refused only in a trial (with Optuna's traceback)")

    monkeypatch.setattr(optuna, "create_study", no_study)
    argv = train_args(tmp_path, "-optimize", "--n-trials", "2", "-params", "gamma:1.5")
    message = system_exit_message(argv)
    assert message.startswith("compass train: error: gamma") and "[0, 1]" in message
    assert not (tmp_path / "logs").exists()


def test_a_searched_keyword_out_of_range_in_the_block_is_not_refused(tmp_path):
    # The trial's sampled value replaces the block's: a block's learning rate of 0 never reaches CompassPPO.
    argv = train_args(tmp_path, "-optimize", "--n-trials", "1", "--eval-episodes", "1", "--n-evaluations", "1",
                      "-params", "learning_rate:0")  # fmt: skip
    train_main(argv)
    config = load_hyperparameters(experiment(tmp_path) / "best_hyperparameters.yml", TINY)
    assert config.algo_kwargs["learning_rate"] > 0


def test_the_searched_keywords_are_those_a_trial_sets():
    import optuna

    trial = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0)).ask()
    assert set(sample_compass_ppo_params(trial, 3, {})) == set(SEARCHED_KEYWORDS)


def test_an_interrupted_study_reports_the_trials_it_finished(tmp_path, monkeypatch):
    learn = CompassPPO.learn
    calls = []

    def learn_then_interrupt(model, *args, **kwargs):  # Ctrl-C during the second trial
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return learn(model, *args, **kwargs)

    monkeypatch.setattr(CompassPPO, "learn", learn_then_interrupt)
    train_main(train_args(tmp_path, "-optimize", "--n-trials", "3", "--eval-episodes", "1", "--n-evaluations", "1"))
    folder = experiment(tmp_path)
    with (folder / "trials.csv").open() as stream:
        assert [row["state"] for row in csv.DictReader(stream)] == ["COMPLETE", "FAIL"]
    assert list(yaml.safe_load((folder / "best_hyperparameters.yml").read_text())) == [TINY]


def test_a_study_whose_every_trial_diverged_ends_with_one_line_naming_its_trials(tmp_path, monkeypatch):
    def diverge(model, *args, **kwargs):  # a diverged trial is pruned, as the zoo does
        raise FloatingPointError("nan in the loss")

    monkeypatch.setattr(CompassPPO, "learn", diverge)
    message = system_exit_message(train_args(tmp_path, "-optimize", "--n-trials", "2", "--n-evaluations", "1"))
    csv_path = experiment(tmp_path) / "trials.csv"
    assert message == f"compass train: error: -optimize: no trial of 2 completed; see {csv_path}"
    with csv_path.open() as stream:
        assert [row["state"] for row in csv.DictReader(stream)] == ["PRUNED", "PRUNED"]
    assert not (csv_path.parent / "best_hyperparameters.yml").exists()


def test_compass_train_runs_one_blas_thread_unless_a_thread_variable_is_set(tmp_path, monkeypatch):
    from threadpoolctl import threadpool_info, threadpool_limits

    def blas_threads() -> set[int]:
        return {pool["num_threads"] for pool in threadpool_info() if pool["user_api"] == "blas"}

    for name in BLAS_THREAD_VARIABLES:
        monkeypatch.delenv(name, raising=False)
    with threadpool_limits(2, user_api="blas"):  # restored on exit: the limit is the process's
        if blas_threads() != {2}:
            pytest.skip("this BLAS cannot run two threads here")
        train_main(train_args(tmp_path))
        assert blas_threads() == {1}
    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "2")
    with threadpool_limits(2, user_api="blas"):
        train_main(train_args(tmp_path / "with_variable"))
        assert blas_threads() == {2}  # the user's choice stands


# Counts the page faults of five 64 MiB tensors made after one, after an optional `compass train` run.
FAULTS_AFTER_TRAIN = """
import resource, sys
import torch
from compass_sb3.train import main
if len(sys.argv) > 1:
    main(sys.argv[1:])
torch.ones(2**24)
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(5):
    torch.ones(2**24)
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc")
def test_compass_train_keeps_freed_memory_unless_a_malloc_variable_is_set(tmp_path):
    clean_env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_") and k != "GLIBC_TUNABLES"}

    def page_faults(*args: str, **env: str) -> int:
        command = [sys.executable, "-c", FAULTS_AFTER_TRAIN, *args]
        result = subprocess.run(command, env={**clean_env, **env}, capture_output=True, text=True, check=True)
        return int(result.stdout.split()[-1])

    bare = page_faults()
    after_train = page_faults(*train_args(tmp_path / "tuned"))
    after_train_with_variable = page_faults(*train_args(tmp_path / "with_variable"), MALLOC_ARENA_MAX="4")
    after_train_with_other_tunable = page_faults(*train_args(tmp_path / "other"), GLIBC_TUNABLES="glibc.pthread.rseq=0")
    assert after_train * 3 <= bare  # freed tensors are reused instead of mapped afresh
    assert after_train_with_variable * 3 > bare  # the user's malloc settings stand
    assert after_train_with_other_tunable * 3 <= bare  # a tunable of another part of glibc does not count


# ----------------------------------------------------------------------------------------- train: bad flags
def test_unknown_algo_is_named(tmp_path):
    message = system_exit_message(train_args(tmp_path) + ["--algo", "a2c"])
    assert message == "compass train: error: unknown --algo 'a2c'; available: ['compass_ppo']"


@pytest.mark.parametrize("flag", ["-params", "--env-kwargs"])
def test_overrides_without_a_colon_are_refused(tmp_path, flag):
    message = system_exit_message(train_args(tmp_path, flag, "n_epochs"))
    assert message == f"compass train: error: {flag}: expected key:value, got 'n_epochs'"
    assert not (tmp_path / "logs").exists()


@pytest.mark.parametrize(
    "main, flag",
    [(train_main, "-n/--n-timesteps"), (train_main, "--eval-episodes"), (train_main, "--n-trials"),
     (train_main, "--n-jobs"), (train_main, "--n-evaluations"), (enjoy_main, "-n/--n-episodes"),
     (demo.main, "-n/--n-timesteps"), (demo.main, "--runs"), (demo.main, "--model-runs")],
)  # fmt: skip
def test_counts_below_one_are_refused_by_the_parser(main, flag, capsys):
    with pytest.raises(SystemExit) as error:
        main([flag.split("/")[0], "0"])
    assert error.value.code == 2 and f"argument {flag}: must be an integer >= 1, got 0" in capsys.readouterr().err


def test_unknown_env_id_and_unknown_override_key(tmp_path):
    message = system_exit_message(train_args(tmp_path) + ["--env", "Nope-v0"])
    assert message.startswith("compass train: error: --env: unknown env id 'Nope-v0'; compass_sb3 registers [")
    assert TINY in message
    message = system_exit_message(train_args(tmp_path, "--env-kwargs", "nodes:30"))
    assert (
        message == "compass train: error: --env-kwargs: ['nodes'] are not keywords of persistent_monitoring_v0 "
        "(docs/environment.md)"
    )
    message = system_exit_message(train_args(tmp_path, "-params", "n_epoch:3"))
    assert message.startswith(f"compass train: error: {COMPASS_YML}:{TINY}: unknown key(s) ['n_epoch']")
    message = system_exit_message(train_args(tmp_path, "-conf", str(tmp_path / "none.yml")))
    assert message == f"compass train: error: {tmp_path / 'none.yml'}: no such hyperparameter file"


def test_folders_that_are_files_are_named(trained, tmp_path):
    (tmp_path / "file").write_text("")
    message = system_exit_message(train_args(tmp_path, "-f", str(tmp_path / "file")))
    assert message == f"compass train: error: -f/--log-folder: {tmp_path / 'file'} is a file, not a folder"
    message = system_exit_message(["--env", TINY, "-f", str(tmp_path / "file")], enjoy_main)
    assert message == f"compass enjoy: error: -f/--log-folder: {tmp_path / 'file'} is a file, not a folder"
    logs = str(trained / "logs")
    message = system_exit_message(["--env", TINY, "-f", logs, "-o", str(tmp_path / "file")], enjoy_main)
    assert message == f"compass enjoy: error: -o/--output-folder: {tmp_path / 'file'} is a file, not a folder"


@pytest.mark.parametrize(
    "flags, message",
    [(["--seed", "-7"], "--seed must be an integer from 0 to 2147483646, got -7"),
     (["--verbose", "9"], "argument --verbose: invalid choice: 9")],
)  # fmt: skip
def test_out_of_range_flags_are_refused_not_replaced(tmp_path, flags, message, capsys):
    with pytest.raises(SystemExit) as error:
        train_main([*train_args(tmp_path), *flags])
    assert message in str(error.value) + capsys.readouterr().err
    assert not (tmp_path / "logs").exists()


def test_a_run_whose_set_up_fails_saves_no_model(tmp_path, monkeypatch):
    from compass_sb3.vec_env import CompassVecEnv

    def reset_fails(self):
        raise RuntimeError("the env copies could not be reset")

    monkeypatch.setattr(CompassVecEnv, "reset", reset_fails)  # SB3's learn resets the env in its set-up
    with pytest.raises(RuntimeError, match="could not be reset"):
        train_main(train_args(tmp_path, "--eval-freq", "-1"))
    assert list((tmp_path / "logs").rglob("*.zip")) == []


def test_i_with_a_missing_model_is_refused(tmp_path):
    message = system_exit_message(train_args(tmp_path, "-i", str(tmp_path / "missing.zip"), "--eval-freq", "-1"))
    assert message == f"compass train: error: -i: no such model file {tmp_path / 'missing.zip'}"


def test_a_refused_i_creates_no_experiment_folder(tmp_path):
    system_exit_message(train_args(tmp_path, "-i", str(tmp_path / "missing.zip"), "--eval-freq", "-1"))
    assert not (tmp_path / "logs").exists()


def test_a_block_setting_seed_is_refused_in_one_line_naming_the_flag(tmp_path):
    block = yaml.safe_load(COMPASS_YML.read_text())[TINY] | {"n_envs": 1, "seed": 3}
    (tmp_path / "seed.yml").write_text(yaml.safe_dump({TINY: block}))
    argv = train_args(tmp_path, "-conf", str(tmp_path / "seed.yml"), "--eval-freq", "-1", n=40)
    assert system_exit_message(argv) == (f"compass train: error: {tmp_path / 'seed.yml'}:{TINY}: ['seed'] are set on "
                                         "the command line, not in a block: seed (--seed)")  # fmt: skip
    assert not (tmp_path / "logs").exists()


# ----------------------------------------------------------------------------------------- compass enjoy
def test_enjoy_writes_a_gif_and_metrics(trained, tmp_path):
    out = tmp_path / "videos"
    enjoy_main(["--env", TINY, "-f", str(trained / "logs"), "-o", str(out), "--seed", "5", "-n", "1",
                "--env-kwargs", "target_speed:0.5"])  # fmt: skip
    assert sorted(p.name for p in out.iterdir()) == [f"{TINY}_seed5.gif", f"{TINY}_seed5.json"]
    with Image.open(out / f"{TINY}_seed5.gif") as gif:
        assert gif.n_frames == BUDGET + 1 and gif.size[0] > 100
    metrics = json.loads((out / f"{TINY}_seed5.json").read_text())
    assert metrics["seed"] == 5 and set(METRICS) | {"team_return"} <= set(metrics)
    assert all(math.isfinite(metrics[key]) for key in METRICS)
    assert 0 <= metrics["avg_unc"] and 0 <= metrics["min_visits"] <= metrics["avg_visits"]


@pytest.fixture
def two_experiments(trained, tmp_path) -> Path:
    """Experiments _1 (the trained run), _2 (a final model only) and _10 (a final model only) under tmp_path."""
    shutil.copytree(experiment(trained), experiment(tmp_path, 1))
    for n in (2, 10):
        experiment(tmp_path, n).mkdir()
        shutil.copy(experiment(trained) / "rl_model_160_steps.zip", experiment(tmp_path, n) / f"{TINY}.zip")
    return tmp_path


def test_enjoy_selects_the_experiment_and_model(two_experiments):
    logs = str(two_experiments / "logs")

    def selected(**flags) -> Path:
        return find_model(Path(logs), "compass_ppo", TINY, **flags)

    assert selected() == experiment(two_experiments, 10) / f"{TINY}.zip"  # the latest, by number
    assert selected(exp_id=2) == experiment(two_experiments, 2) / f"{TINY}.zip"
    assert selected(exp_id=1, load_best=True) == experiment(two_experiments, 1) / "best_model.zip"
    checkpoint = selected(exp_id=1, load_checkpoint=160)
    assert checkpoint == experiment(two_experiments, 1) / "rl_model_160_steps.zip"
    with pytest.raises(ConfigError, match="no model .*_2/best_model.zip"):
        selected(exp_id=2, load_best=True)
    # without --exp-id: the newest run that holds the model asked for (_10 and _2 hold no best model)
    assert selected(load_best=True) == experiment(two_experiments, 1) / "best_model.zip"
    experiment(two_experiments, 11).mkdir()  # a tuning study's folder: trials, no model
    assert selected() == experiment(two_experiments, 10) / f"{TINY}.zip"

    enjoy_main(["--env", TINY, "-f", logs, "--exp-id", "1", "--load-best", "--deterministic"])
    videos = experiment(two_experiments, 1) / "videos"  # next to the selected model
    assert sorted(p.name for p in videos.iterdir()) == [f"{TINY}_seed0.gif", f"{TINY}_seed0.json"]
    assert not (experiment(two_experiments, 10) / "videos").exists()


def test_enjoy_plays_in_the_env_of_the_experiment(two_experiments):
    logs, config = str(two_experiments / "logs"), experiment(two_experiments, 1) / TINY / "config.yml"
    saved = yaml.safe_load(config.read_text())
    assert saved["env_kwargs"]["target_speed"] == 0.5  # the run's --env-kwargs were saved
    # budget: played as saved; track_metrics and render_target (which enjoy sets itself) do not clash with it
    picture = {"track_metrics": False, "render_target": 1}
    config.write_text(yaml.safe_dump({**saved, "env_kwargs": {**saved["env_kwargs"], "budget": 3, **picture}}))
    for flags, frames in (([], 3 + 1), (["--env-kwargs", "budget:4"], 4 + 1)):  # the command line overrides it
        out = two_experiments / f"videos_{frames}"
        enjoy_main(["--env", TINY, "-f", logs, "--exp-id", "1", "-o", str(out), *flags])
        with Image.open(out / f"{TINY}_seed0.gif") as gif:
            assert gif.n_frames == frames
    # A model outside an experiment folder plays the registered env (budget 10); an env it does not fit is refused.
    loose = shutil.copy(experiment(two_experiments, 1) / "best_model.zip", two_experiments / "loose.zip")
    enjoy_main(["--env", TINY, "-i", str(loose), "-o", str(two_experiments / "videos_loose")])
    with Image.open(two_experiments / "videos_loose" / f"{TINY}_seed0.gif") as gif:
        assert gif.n_frames == env_constructor(TINY)().budget + 1
    message = system_exit_message(["--env", TINY, "-i", str(loose), "--env-kwargs", "n_targets:3"], enjoy_main)
    assert message.startswith("compass enjoy: error: act: the model was trained with 2 targets")


@pytest.mark.parametrize(
    ("content", "expected"),
    [
        ("env_kwargs: {budget: [3\n", "not valid YAML: line 2, column 1: expected ',' or ']'"),
        ("!!python/object/apply:os.system ['touch {marker}']\n", "not valid YAML: line 1, column 1: could not"),
        ("just a string\n", "must be a mapping of keys to values, got str"),
        ("env_kwargs: [1, 2]\n", "env_kwargs must be a mapping of keywords, got list"),
    ],
)
def test_a_run_folder_from_others_is_read_as_data(two_experiments, content, expected):
    # compass enjoy -f reads the run's config.yml, compass train -i its args.yml: one line each, no tag runs
    marker = two_experiments / "PWNED"
    config = experiment(two_experiments, 1) / TINY / "config.yml"
    config.write_text(content.replace("{marker}", str(marker)))
    message = system_exit_message(["--env", TINY, "-f", str(two_experiments / "logs"), "--exp-id", "1"], enjoy_main)
    assert message.startswith(f"compass enjoy: error: {config}: {expected}") and "\n" not in message
    args = experiment(two_experiments, 1) / TINY / "args.yml"
    args.write_text(content.replace("{marker}", str(marker)).replace("env_kwargs", "tensorboard_run"))
    message = system_exit_message(train_args(two_experiments, "-tb", str(two_experiments / "runs"), "-i",
                                             str(experiment(two_experiments, 1) / f"{TINY}.zip")))  # fmt: skip
    assert message.startswith(f"compass train: error: {args}: ") and "\n" not in message
    assert not marker.exists()


def test_enjoy_errors_name_what_is_missing(two_experiments, tmp_path):
    logs = str(two_experiments / "logs")
    message = system_exit_message(["--env", TINY, "-f", logs, "--exp-id", "7"], enjoy_main)
    assert message == f"compass enjoy: error: no model {experiment(two_experiments, 7) / f'{TINY}.zip'}"
    message = system_exit_message(["--env", "PersistentMonitoring-v0", "-f", logs], enjoy_main)
    root = two_experiments / "logs" / "compass_ppo"
    assert message == f"compass enjoy: error: no experiment of PersistentMonitoring-v0 under {root}"
    message = system_exit_message(["--env", TINY, "-i", str(tmp_path / "gone.zip")], enjoy_main)
    assert message == f"compass enjoy: error: -i: no such model file {tmp_path / 'gone.zip'}"
    message = system_exit_message(["--env", TINY, "-f", logs, "--env-kwargs", "render_target:1"], enjoy_main)
    assert message.startswith("compass enjoy: error: --env-kwargs: ['render_target'] are set by compass enjoy")
    # a run killed before its final save: the message names the checkpoints there
    final = experiment(two_experiments, 1) / f"{TINY}.zip"
    final.unlink()
    checkpoints = sorted(int(p.name.split("_")[2]) for p in final.parent.glob("rl_model_*_steps.zip"))
    assert checkpoints
    message = system_exit_message(["--env", TINY, "-f", logs, "--exp-id", "1"], enjoy_main)
    assert message == (f"compass enjoy: error: no model {final} (its checkpoints: --load-checkpoint "
                       f"{', '.join(map(str, checkpoints))})")  # fmt: skip


# ----------------------------------------------------------------------------------------- compass
@pytest.mark.parametrize("argv", [[], ["fly"], ["--help"]], ids=["none", "unknown", "help-first"])
def test_compass_without_a_known_command_prints_usage(argv):
    with pytest.raises(SystemExit) as error:
        cli_main(argv)
    match = re.match(r"usage: compass \{(.*)\} \[options\]", str(error.value))
    assert match and {"train", "enjoy", "demo"} <= set(match.group(1).split(", ")), error.value


def test_compass_dispatches_to_the_subcommand(tmp_path, capsys):
    message = system_exit_message(["train", *train_args(tmp_path), "--algo", "dqn"], cli_main)
    assert message == "compass train: error: unknown --algo 'dqn'; available: ['compass_ppo']"
    with pytest.raises(SystemExit) as error:
        cli_main(["enjoy", "--help"])
    assert error.value.code == 0 and "usage: compass enjoy" in capsys.readouterr().out


def test_the_compass_console_script_runs_the_demo(tmp_path):
    """``compass demo``: a brief tiny training run and its evaluation, then the shipped model against the baselines
    at the paper's setting (kept short: one run per method)."""
    script = Path(sys.executable).parent / "compass"
    assert script.is_file()
    out = tmp_path / "demo"
    result = subprocess.run([str(script), "demo", "--out", str(out), "-n", "320", "--runs", "1", "--model-runs", "1"],
                            env={**os.environ, "MPLBACKEND": "Agg"}, capture_output=True, text=True,
                            timeout=600)  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert f"TensorBoard: tensorboard --logdir {out / 'runs'}" in result.stdout
    assert "compass_k200_m3.zip at the paper's setting" in result.stdout
    assert CompassPPO.load(out / "logs" / "compass_ppo" / f"{TINY}_1" / f"{TINY}.zip").num_timesteps == 320
    assert list((out / "runs" / f"{TINY}_1").glob("events.out.tfevents.*"))
    eval_files = {"runs.csv", "table1.md", "table2.md", "fig3_uncertainty.png", "fig1_episode.png"}
    for folder, n_nodes in ((f"tiny_eval/{TINY}_1", 30), ("eval", 200)):
        assert eval_files <= {p.name for p in (out / folder).iterdir()}
        for figure in ("fig3_uncertainty.png", "fig1_episode.png"):
            with Image.open(out / folder / figure) as image:
                assert image.size[0] > 100 and image.size[1] > 100, figure
        table = (out / folder / "table1.md").read_text()
        assert all(method in table for method in ("COMPASS", "Auction", "Coverage", "Random"))
        assert f"| {n_nodes} |" in table and table in result.stdout


def test_demo_refuses_a_missing_model_before_training(tmp_path, capsys):
    with pytest.raises(SystemExit) as error:
        demo.main(["--out", str(tmp_path / "demo"), "--model", str(tmp_path / "missing.zip")])
    assert error.value.code == 2 and "--model: no model file" in capsys.readouterr().err
    assert not (tmp_path / "demo").exists()


# ----------------------------------------------------------------------------------------- compass train on Ray
def ray_processes() -> set[int]:
    """The process ids of the Ray head processes (raylet, gcs_server) running on this machine."""
    found = set()
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                command = (entry / "cmdline").read_bytes().decode(errors="replace")
            except OSError:
                continue
            if "raylet" in command or "gcs_server" in command:
                found.add(int(entry.name))
    return found


@pytest.mark.xdist_group("ray")  # with the other Ray tests under pytest-xdist: it counts Ray processes
def test_train_on_ray_workers_from_the_flags_and_from_the_block(tmp_path, monkeypatch):
    pytest.importorskip("ray")
    from compass_sb3.ray_vec_env import RayVecEnv

    workers = []
    ray_init = RayVecEnv.__init__

    def recorded_init(self, *args, **kwargs):
        ray_init(self, *args, **kwargs)
        workers.append(self.num_workers)

    monkeypatch.setattr(RayVecEnv, "__init__", recorded_init)
    before = ray_processes()
    train_main(train_args(tmp_path, "--ray", "--ray-workers", "2", "--eval-freq", "-1", n=160))
    model = CompassPPO.load(experiment(tmp_path) / f"{TINY}.zip")
    assert model.num_timesteps == ROLLOUT
    args = yaml.safe_load((experiment(tmp_path) / TINY / "args.yml").read_text())
    assert (args["ray_workers"], args["ray_address"]) == (2, None)
    block = yaml.safe_load(COMPASS_YML.read_text())[TINY] | {"ray_workers": 2}
    (tmp_path / "ray.yml").write_text(yaml.safe_dump({TINY: block}))
    train_main(train_args(tmp_path, "-conf", str(tmp_path / "ray.yml"), "--eval-freq", "-1", n=160))
    args = yaml.safe_load((experiment(tmp_path, 2) / TINY / "args.yml").read_text())
    assert args["ray_workers"] == 2
    assert workers == [2, 2]  # both runs stepped their envs in two Ray workers
    deadline = time.monotonic() + 30  # the Ray the runs started is shut down (whichever process is their parent now)
    while ray_processes() - before and time.monotonic() < deadline:
        time.sleep(0.5)
    assert not ray_processes() - before


def test_ray_flags_are_checked(tmp_path):
    message = system_exit_message(train_args(tmp_path, "--ray-workers", "2"))
    assert message == "compass train: error: --ray-workers: give --ray [ADDRESS] too"
    block = yaml.safe_load(COMPASS_YML.read_text())[TINY] | {"ray_workers": 9}
    (tmp_path / "ray.yml").write_text(yaml.safe_dump({TINY: block}))
    message = system_exit_message(train_args(tmp_path, "-conf", str(tmp_path / "ray.yml")))
    assert message.endswith("ray_workers must be an integer from 1 to n_envs (4), got 9")
