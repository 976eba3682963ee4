"""``EvaluationPlan``: the paper's defaults, the command line's plan, and bad plans refused in one line."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import pytest

from compass_sb3.evaluation import EvaluationPlan, plan_runs
from compass_sb3.evaluation.cli import plan_from_argv
from compass_sb3.registration import PAPER_SETTING
from compass_sb3.validation import MAX_SEED

# A small valid plan; each case below changes one field.
SMALL = dict(methods=["compass", "random"], models={"compass": "c.zip"}, nodes=[30, 40], agents=[2], n_targets=2,
             budget=10, runs=2, fig3_runs=3, default_setting=(30, 2))  # fmt: skip


def test_the_defaults_are_the_papers_evaluation_and_the_command_lines():
    plan = EvaluationPlan()
    assert (plan.default_setting, plan.n_targets, plan.budget) == (
        (PAPER_SETTING["n_nodes"], PAPER_SETTING["n_agents"]), PAPER_SETTING["n_targets"], PAPER_SETTING["budget"]
    )  # fmt: skip
    grid = (plan.nodes, plan.agents, plan.runs, plan.fig3_runs, plan.seed)
    assert grid == ((100, 200, 400), (2, 3, 5), 10, 20, 100_000)
    assert plan.methods[0] == "compass" and plan.methods[-3:] == ("auction", "coverage", "random")
    assert plan.runnable_methods() == ["auction", "coverage", "random"]  # no model files: the heuristics alone
    assert plan_from_argv([]) == plan


def test_the_last_seed_may_be_max_seed():
    assert EvaluationPlan(**{**SMALL, "seed": MAX_SEED - 2}).seed == MAX_SEED - 2  # runs 0-2 use up to MAX_SEED


def test_a_grid_of_one_setting_is_its_own_default_setting():
    assert plan_from_argv(["--nodes", "100", "--agents", "2"]).default_setting == (100, 2)
    assert plan_from_argv(["--nodes", "200", "400", "--agents", "3"]).default_setting == (200, 3)  # the paper's
    with pytest.raises(ValueError, match=r"^--default-setting \[200, 3\] is not in --nodes x --agents; give one"):
        plan_from_argv(["--nodes", "100", "400", "--agents", "2"])
    assert EvaluationPlan(nodes=[100], agents=[2]).default_setting == (100, 2)  # the Python API as the command line
    with pytest.raises(ValueError, match=r"^--default-setting \[200, 3\] is not in --nodes x --agents; give one"):
        EvaluationPlan(nodes=[100], agents=[2], default_setting=(200, 3))  # given, not replaced


def test_the_command_line_fills_every_field():
    argv = ["--methods", "compass", "random", "--models", "compass=c.zip", "--nodes", "30", "40", "--agents", "2",
            "--targets", "2", "--budget", "10", "--runs", "2", "--fig3-runs", "3", "--default-setting", "30", "2",
            "--env-kwargs", "k_neighbors:6", "--seed", "7", "--out", "somewhere", "--workers", "3", "--reference",
            "random", "--distinct-destinations", "--std", "--no-progress"]  # fmt: skip
    plan = plan_from_argv(argv)
    assert plan == EvaluationPlan(**SMALL, env_kwargs={"k_neighbors": 6}, seed=7, out=Path("somewhere"), workers=3,
                                  reference="random", distinct_destinations=True, std=True, progress=False)  # fmt: skip


def test_a_plan_is_frozen_and_holds_tuples_and_a_path():
    plan = EvaluationPlan(**{**SMALL, "out": "results/x"})
    assert (plan.methods, plan.nodes, plan.out) == (("compass", "random"), (30, 40), Path("results/x"))
    with pytest.raises(dataclasses.FrozenInstanceError):
        plan.runs = 3  # type: ignore[misc]


def test_plan_runs_gives_common_random_numbers_and_more_runs_at_the_default_setting():
    plan = EvaluationPlan(**SMALL, seed=500, env_kwargs={"k_neighbors": 6})
    specs = plan_runs(plan, ["compass", "random"])
    assert len(specs) == 2 * (3 + 2)  # K=30 (default): runs 0-2, K=40: runs 0-1
    assert all(spec.seed == 500 + spec.run and spec.extra_env_kwargs == (("k_neighbors", 6),) for spec in specs)
    assert {(s.n_nodes, s.run) for s in specs} == {(30, 0), (30, 1), (30, 2), (40, 0), (40, 1)}


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(runs=0), "--runs must be an integer >= 1, got 0"),
        (dict(seed=-5), "--seed must be an integer >= 0, got -5"),
        # three runs at the default setting: seeds seed .. seed + 2, the last at most MAX_SEED = 2**31 - 2
        (dict(seed=2**31 - 3), "--seed must be an integer from 0 to 2147483644 (run r uses seed + r"),
        (dict(out=Path("/dev/null")), "--out: /dev/null is a file, not a folder"),
        (dict(env_kwargs={"nodes": 30}), "--env-kwargs: ['nodes'] are not keywords of persistent_monitoring_v0"),
        (dict(workers=0), "--workers must be an integer >= 1, got 0"),
        (dict(fig3_runs=-1), "--fig3-runs must be an integer >= 0, got -1"),
        (dict(budget=2.5), "--budget must be an integer, got 2.5"),
        (dict(nodes=[]), "--nodes must be one or more integers"),
        (dict(agents=[2, 2]), "--agents gives [2] more than once"),
        (dict(methods=["random", "auction", "random"]), "--methods gives ['random'] more than once"),
        (dict(methods=["random", "nosuch"]), "unknown method(s) ['nosuch']"),
        (dict(methods=["random:x"]), "unknown method(s) ['random:x']"),
        (dict(models={"random": "r.zip"}), "--models: 'random' is not a learned method"),
        (dict(models={"compass": "c.zip", "no_presence": "n.zip"}), "--models names ['no_presence'], which --methods"),
        (dict(default_setting=(50, 2)), "--default-setting [50, 2] is not in --nodes x --agents"),
        (dict(env_kwargs={"n_nodes": 50}), "--env-kwargs: ['n_nodes'] are set by the evaluation"),
        (dict(methods=["compass"], models={}), "no method to evaluate"),
        (dict(reference="auction"), "--reference 'auction' is not one of the methods to evaluate"),
        (dict(methods=["compass", "no_presence", "random"], reference="no_presence"),
         "--reference 'no_presence' has no model file"),
        (dict(distinct_destinations=True, env_kwargs={"communication": "none"}), "do not communicate"),
        (dict(distinct_destinations=True, methods=["stamp_star_no_communication"],
              models={"stamp_star_no_communication": "s.zip"}), "the agents of ['stamp_star_no_communication'] do"),
        # the Python API's types (the command line gives lists and dicts)
        (dict(nodes=200), "nodes must be a list, got 200"),
        (dict(methods="random"), "methods must be a list, got 'random'"),
        (dict(models=["compass=c.zip"]), "models must be a dict, got ['compass=c.zip']"),
        (dict(env_kwargs="k_neighbors=6"), "env_kwargs must be a dict, got 'k_neighbors=6'"),
        (dict(out=5), "out must be a folder path, got 5"),
        (dict(std="no"), "std must be True or False, got 'no'"),
        (dict(default_setting=200), "default_setting must be None or (K, M), got 200"),
    ],
    ids=lambda value: None if isinstance(value, dict) else re.sub(r"\W+", "-", value)[:40],
)  # fmt: skip
def test_a_bad_plan_is_refused_in_one_line_naming_the_flag(change, message):
    with pytest.raises(ValueError) as failure:
        EvaluationPlan(**{**SMALL, **change})
    text = str(failure.value)
    assert message in text and "\n" not in text, text
