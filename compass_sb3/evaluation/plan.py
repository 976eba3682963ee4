"""What an evaluation is: :class:`EvaluationPlan` (methods, model files, grid, seeds, folder), and its runs.

A plan checks itself when it is built: every problem that needs neither an env nor a model file raises
``ValueError`` in one line naming the ``compass eval`` flag. ``compass eval`` builds one from its flags; a script
builds one with keywords (the defaults are the paper's evaluation) and calls
:func:`compass_sb3.evaluation.driver.run_evaluation`.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from compass_sb3.evaluation.methods import (
    VARIANT_SEPARATOR,
    all_methods,
    is_learned,
    is_method_name,
    learned_methods,
)
from compass_sb3.evaluation.play import RunSpec
from compass_sb3.registration import PAPER_SETTING, check_env_kwargs
from compass_sb3.validation import MAX_SEED, is_bool, is_integer, is_list

# The paper's evaluation grid (Section V-B, Table I): K x M; its default setting is PAPER_SETTING's.
PAPER_NODES = (100, 200, 400)
PAPER_AGENTS = (2, 3, 5)
# Runs per method and setting for the tables, and at the default setting for Fig. 3.
DEFAULT_RUNS = 10
DEFAULT_FIG3_RUNS = 20
# Seed of run 0, away from training seeds (run r uses DEFAULT_SEED + r).
DEFAULT_SEED = 100_000
# Env keywords the evaluation sets itself, refused in env_kwargs.
RESERVED_ENV_KEYWORDS = ("n_nodes", "n_agents", "n_targets", "budget", "track_metrics", "render_mode")
# A method whose agents do not see their teammates' moves.
SILENT = "none"


@dataclass(frozen=True)
class EvaluationPlan:
    """One evaluation: methods x settings x runs, the model files, the seeds and the output folder.

    Sequences are stored as tuples, ``out`` as a Path; the plan is checked when built (:meth:`check`).

    :param methods: the methods, in the tables' order (variants ``METHOD:TAG`` of learned ones too); a learned
        method without a model file is skipped when the evaluation runs
    :param models: the model file of each learned method (or variant) to run
    :param nodes: the graph sizes K of Table I
    :param agents: the team sizes M of Table I
    :param n_targets: targets N of every setting
    :param budget: decision steps B of every setting
    :param runs: runs per setting and method (the tables)
    :param fig3_runs: runs at the default setting (Fig. 3; the tables use the first ``runs``)
    :param default_setting: (K, M) of Table II, comparison.md and the figures, on the grid (None: the paper's, or
        the grid's only setting when the paper's is not on it)
    :param env_kwargs: other env keywords, for every run (as in training, e.g. ``k_neighbors=6``)
    :param seed: seed of run 0 (run r of every method and setting uses ``seed + r``: common random numbers)
    :param out: the output folder
    :param workers: worker processes of the default Executor
    :param reference: the method comparison.md compares every other against (None: ``compass``)
    :param distinct_destinations: learned teams draw their moves in turn, each agent avoiding its teammates'
        destinations (ours, not the paper's; teams that communicate only)
    :param std: tables show mean ± std
    :param progress: show a progress bar
    """

    methods: Sequence[str] = field(default_factory=all_methods)
    models: Mapping[str, str | Path] = field(default_factory=dict)
    nodes: Sequence[int] = PAPER_NODES
    agents: Sequence[int] = PAPER_AGENTS
    n_targets: int = PAPER_SETTING["n_targets"]
    budget: int = PAPER_SETTING["budget"]
    runs: int = DEFAULT_RUNS
    fig3_runs: int = DEFAULT_FIG3_RUNS
    default_setting: tuple[int, int] | None = None
    env_kwargs: Mapping[str, Any] = field(default_factory=dict)
    seed: int = DEFAULT_SEED
    out: Path = Path("results")
    workers: int = 2
    reference: str | None = None
    distinct_destinations: bool = False
    std: bool = False
    progress: bool = True

    def __post_init__(self) -> None:
        for name in ("methods", "nodes", "agents"):  # a str or an int is no list of them (a str would be its letters)
            value = getattr(self, name)
            if not is_list(value):
                raise ValueError(f"{name} must be a list, got {value!r}")
            object.__setattr__(self, name, tuple(value))
        for name in ("models", "env_kwargs"):
            if not isinstance(getattr(self, name), Mapping):
                raise ValueError(f"{name} must be a dict, got {getattr(self, name)!r}")
        if not isinstance(self.out, (str, os.PathLike)):
            raise ValueError(f"out must be a folder path, got {self.out!r}")
        for name in ("distinct_destinations", "std", "progress"):
            if not is_bool(getattr(self, name)):
                raise ValueError(f"{name} must be True or False, got {getattr(self, name)!r}")
        if self.default_setting is not None and not is_list(self.default_setting):
            raise ValueError(f"default_setting must be None or (K, M), got {self.default_setting!r}")
        given = self.default_setting
        object.__setattr__(self, "default_setting", _default_setting(self.nodes, self.agents) if given is None
                           else tuple(given))  # fmt: skip
        object.__setattr__(self, "models", {method: str(path) for method, path in dict(self.models).items()})
        object.__setattr__(self, "env_kwargs", dict(self.env_kwargs))
        object.__setattr__(self, "out", Path(self.out))
        self.check()

    def check(self) -> None:
        """Raise ``ValueError`` naming the flag of the first problem that needs no env and no model file."""
        for flag, values in (("--nodes", self.nodes), ("--agents", self.agents)):
            if not values or not all(is_integer(v) for v in values):
                raise ValueError(f"{flag} must be one or more integers, got {list(values)}")
        for flag, value, least in (("--targets", self.n_targets, None), ("--budget", self.budget, None),
                                   ("--runs", self.runs, 1), ("--fig3-runs", self.fig3_runs, 0),
                                   ("--seed", self.seed, 0), ("--workers", self.workers, 1)):  # fmt: skip
            if not is_integer(value) or (least is not None and value < least):
                bound = f" >= {least}" if least is not None else ""
                raise ValueError(f"{flag} must be an integer{bound}, got {value!r}")
        last_run = max(self.runs, self.fig3_runs) - 1
        if self.seed + last_run > MAX_SEED:
            raise ValueError(
                f"--seed must be an integer from 0 to {MAX_SEED - last_run} (run r uses seed + r, at most {MAX_SEED}),"
                f" got {self.seed}"
            )
        if self.out.exists() and not self.out.is_dir():
            raise ValueError(f"--out: {self.out} is a file, not a folder")
        listed: tuple[tuple[str, Sequence[Any]], ...] = (
            ("--methods", self.methods),
            ("--nodes", self.nodes),
            ("--agents", self.agents),
        )
        for flag, values in listed:
            repeated = sorted({v for v in values if values.count(v) > 1}, key=values.index)
            if repeated:
                raise ValueError(f"{flag} gives {repeated} more than once")
        for method in self.models:
            if not is_learned(method):
                raise ValueError(
                    f"--models: {method!r} is not a learned method; learned methods: {list(learned_methods())}, or "
                    f"METHOD{VARIANT_SEPARATOR}TAG with a TAG of letters, digits, '_', '.' or '-' for another model"
                )
        table_setting = self.default_setting
        assert table_setting is not None  # resolved in __post_init__
        if len(table_setting) != 2 or table_setting not in self.settings():
            raise ValueError(f"--default-setting {list(table_setting)} is not in --nodes x --agents; give one "
                             "of the grid's settings (K M), the one of Table II and the figures")  # fmt: skip
        reserved = sorted(set(self.env_kwargs) & set(RESERVED_ENV_KEYWORDS))
        if reserved:
            raise ValueError(
                f"--env-kwargs: {reserved} are set by the evaluation (--nodes, --agents, --targets, --budget)"
            )
        check_env_kwargs(self.env_kwargs, "--env-kwargs")
        unknown = [m for m in self.methods if not is_method_name(m)]
        if unknown:
            raise ValueError(
                f"unknown method(s) {unknown}; methods: {list(all_methods())}, or METHOD{VARIANT_SEPARATOR}TAG (a "
                "learned METHOD, a TAG of letters, digits, '_', '.' or '-') for another model of a learned method"
            )
        unused = sorted(set(self.models) - set(self.methods))
        if unused:
            raise ValueError(f"--models names {unused}, which --methods does not include")
        if self.distinct_destinations:
            extra = tuple(self.env_kwargs.items())
            setting = (*table_setting, self.n_targets, self.budget, 0, self.seed, extra)
            communication = {m: RunSpec(m, *setting).env_kwargs().get("communication") for m in self.methods}
            silent = [m for m in self.methods if is_learned(m) and communication[m] == SILENT]
            if silent:
                raise ValueError(
                    f"--distinct-destinations: the agents of {silent} do not communicate (communication='none'), so "
                    "they cannot avoid their teammates' destinations; evaluate them without it, in another --out"
                )
        runnable = self.runnable_methods()
        if not runnable:
            raise ValueError("no method to evaluate")
        if self.reference is not None and self.reference not in runnable:
            if self.reference in self.methods:
                raise ValueError(
                    f"--reference {self.reference!r} has no model file (give --models {self.reference}=PATH)"
                )
            raise ValueError(f"--reference {self.reference!r} is not one of the methods to evaluate {runnable}")

    def model_files(self) -> dict[str, str]:
        """The model file of each learned method given one, as a string."""
        return {method: str(path) for method, path in self.models.items()}

    def settings(self) -> list[tuple[int, int]]:
        """Every (K, M) of the grid."""
        return [(n_nodes, n_agents) for n_nodes in self.nodes for n_agents in self.agents]

    def runnable_methods(self) -> list[str]:
        """The methods that can run: the heuristics, and the learned methods given a model file."""
        return [m for m in self.methods if not is_learned(m) or m in self.models]

    def skipped_methods(self) -> list[str]:
        """The learned methods without a model file (skipped, never replaced)."""
        return [m for m in self.methods if is_learned(m) and m not in self.models]

    def reference_method(self) -> str:
        """The method comparison.md compares every other against."""
        return self.reference or "compass"


def plan_runs(plan: EvaluationPlan, methods: Sequence[str]) -> list[RunSpec]:
    """Every run of ``methods`` in the plan: settings x runs x methods (more runs at the default setting for Fig. 3).

    :param plan: the evaluation
    :param methods: the methods to run (of the plan's)
    :return: the runs, setting by setting, run by run, method by method
    """
    extra = tuple(sorted(plan.env_kwargs.items()))
    specs = []
    for n_nodes, n_agents in plan.settings():
        n_runs = max(plan.runs, plan.fig3_runs) if (n_nodes, n_agents) == plan.default_setting else plan.runs
        for run in range(n_runs):
            for method in methods:
                specs.append(
                    RunSpec(method, n_nodes, n_agents, plan.n_targets, plan.budget, run, plan.seed + run, extra,
                            plan.distinct_destinations)
                )  # fmt: skip
    return specs


def _default_setting(nodes: Sequence[int], agents: Sequence[int]) -> tuple[int, int]:
    """The paper's setting, or the grid's only setting when the paper's is not on it."""
    paper = (PAPER_SETTING["n_nodes"], PAPER_SETTING["n_agents"])
    if paper[0] in nodes and paper[1] in agents or len(set(nodes)) * len(set(agents)) != 1:
        return paper  # off a larger grid, check() refuses it and names the flag
    return (nodes[0], agents[0])
