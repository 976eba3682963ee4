"""The methods ``compass eval`` knows: learned ones from the zoo configs, heuristics from :mod:`compass_sb3.baselines`.

A learned method is a config file of ``compass_sb3.zoo_configs`` (``zoo_configs/*.yml``): its id is the file's stem
without a leading ``compass_`` (``compass_no_presence.yml`` is ``no_presence``). Its architecture switches and its
own env keywords are read from the file's :data:`EVALUATION_BLOCK`, so a new config is a new method. A learned method
can run with more than one model file, as variants ``METHOD:TAG`` (``compass:seed11``), each a method of its own in
``runs.csv`` and the tables.

Listing the methods needs no torch; reading a config's switches and env keywords goes through
:mod:`compass_sb3.zoo`, which imports torch (learned methods need it anyway).
"""

from __future__ import annotations

import functools
import importlib.resources
import inspect
import re
from pathlib import Path
from typing import Any

ZOO_CONFIGS_PACKAGE = "compass_sb3.zoo_configs"
# The stem prefix of COMPASS's ablations (compass_no_presence.yml): dropped from their ids.
ABLATION_PREFIX = "compass_"
# The block whose policy_kwargs and env_kwargs define a method: the paper's setting (every file has one).
EVALUATION_BLOCK = "PersistentMonitoring-v0"
# Env keywords that are part of a method: what its agents observe of each other. A block's other env keywords
# shape training only (info_gain_at: the reward); evaluation leaves them at the env's defaults, so that every
# method is scored by the same reward.
METHOD_ENV_KEYS = ("communication",)
# Names in tables and figures, in the order the methods are shown (and coloured); a method missing here is shown
# by its id, after these.
LABELS = {
    "compass": "COMPASS",
    "stamp_star": "STAMP*",
    "stamp_star_no_communication": "STAMP* (no comm.)",
    "no_presence": "No PresenceInfo",
    "no_presence_distance": "No PresenceInfo+Distance",
    "no_spatial_attention": "No SpatialAttn",
    "no_temporal_attention": "No TemporalAttn",
    "auction": "Auction",
    "coverage": "Coverage",
    "random": "Random",
}
# A variant "METHOD:TAG" is another model file of a learned method.
VARIANT_SEPARATOR = ":"
VARIANT_TAG = re.compile(r"[A-Za-z0-9_.-]+")


@functools.cache
def learned_configs() -> dict[str, Path]:
    """Each learned method's config file, by method id, in the order of the file names."""
    folder = Path(str(importlib.resources.files(ZOO_CONFIGS_PACKAGE)))
    configs: dict[str, Path] = {}
    for path in sorted(folder.glob("*.yml")):
        method = path.stem.removeprefix(ABLATION_PREFIX)
        if method in configs:
            raise ValueError(f"{path} and {configs[method]} both define the method {method!r}")
        configs[method] = path
    return configs


def learned_methods() -> tuple[str, ...]:
    """The learned methods: one per zoo config file."""
    return tuple(learned_configs())


@functools.cache
def heuristic_methods() -> tuple[str, ...]:
    """The heuristic baselines (:data:`compass_sb3.baselines.HEURISTICS`)."""
    from compass_sb3.baselines import HEURISTICS

    return tuple(HEURISTICS)


def all_methods() -> tuple[str, ...]:
    """Every method, learned and heuristic, in the order of :data:`LABELS` (the default ``--methods``)."""
    order = list(LABELS)
    methods = (*learned_methods(), *heuristic_methods())
    return tuple(sorted(methods, key=lambda m: (order.index(m) if m in order else len(order), m)))


def ablations() -> tuple[str, ...]:
    """Table II's rows: COMPASS (``compass.yml``) and its ablations (``compass_*.yml``), in the order shown."""
    configs = learned_configs()
    return tuple(m for m in all_methods() if m in configs and configs[m].stem.startswith(ABLATION_PREFIX.rstrip("_")))


def base_method(name: str) -> str:
    """The method a name stands for: ``compass`` for ``compass`` and for its variant ``compass:seed11``."""
    return name.partition(VARIANT_SEPARATOR)[0]


def is_method_name(name: str) -> bool:
    """A method of :func:`all_methods`, or a variant ``METHOD:TAG`` of a learned one."""
    method, sep, tag = name.partition(VARIANT_SEPARATOR)
    if not sep:
        return method in all_methods()
    return method in learned_configs() and VARIANT_TAG.fullmatch(tag) is not None


def is_learned(name: str) -> bool:
    """A learned method or a variant of one (it runs a model file)."""
    return is_method_name(name) and base_method(name) in learned_configs()


def method_label(name: str) -> str:
    """The name shown in tables and figures: the method's label, with a variant's tag in brackets."""
    method, sep, tag = name.partition(VARIANT_SEPARATOR)
    return LABELS.get(method, method) + (f" [{tag}]" if sep else "")


@functools.cache
def _evaluation_block(method: str) -> dict[str, Any]:
    from compass_sb3.config_files import read_blocks

    path = learned_configs()[method]
    blocks = read_blocks(path)
    if EVALUATION_BLOCK not in blocks:
        raise ValueError(f"{path}: no {EVALUATION_BLOCK} block, which defines the method {method!r}")
    return blocks[EVALUATION_BLOCK]


def method_policy_kwargs(method: str) -> dict[str, Any]:
    """The ``policy_kwargs`` of a learned method's config (its :data:`EVALUATION_BLOCK`), parsed.

    :param method: a learned method or a variant of one
    """
    from compass_sb3.zoo import parse_policy_kwargs

    method = base_method(method)
    where = f"{learned_configs()[method]}:{EVALUATION_BLOCK}"
    return parse_policy_kwargs(_evaluation_block(method).get("policy_kwargs", {}), where)


@functools.cache
def _policy_defaults() -> dict[str, Any]:
    from compass_sb3.policies import CompassPolicy

    parameters = inspect.signature(CompassPolicy.__init__).parameters.values()
    return {p.name: p.default for p in parameters if p.default is not inspect.Parameter.empty}


@functools.cache
def switch_names() -> tuple[str, ...]:
    """The architecture switches that tell the learned methods apart: the boolean policy keywords some config sets,
    in the order of ``CompassPolicy``'s signature."""
    kwargs = [method_policy_kwargs(method) for method in learned_configs()]
    named = {key for keywords in kwargs for key, value in keywords.items() if isinstance(value, bool)}
    return tuple(name for name in _policy_defaults() if name in named)


def method_switches(method: str) -> dict[str, bool]:
    """The switches a model file of ``method`` must have: its config's, ``CompassPolicy``'s defaults for the rest.

    :param method: a learned method or a variant of one
    """
    kwargs = method_policy_kwargs(method)
    return {name: kwargs.get(name, _policy_defaults()[name]) for name in switch_names()}


def method_env_kwargs(method: str) -> dict[str, Any]:
    """The env keywords a method runs with on top of the evaluation's (:data:`METHOD_ENV_KEYS` of its config's
    ``env_kwargs``; none for a heuristic).

    :param method: a method or a variant of a learned one
    """
    if not is_learned(method):
        return {}
    env_kwargs = _evaluation_block(base_method(method)).get("env_kwargs") or {}
    return {key: value for key, value in env_kwargs.items() if key in METHOD_ENV_KEYS}
