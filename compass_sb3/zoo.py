"""rl-baselines3-zoo hyperparameter files: loading, validation, and turning a block into algorithm keywords.

A file maps env ids to blocks, in the zoo's format, unchanged::

    PersistentMonitoring-v0:
      n_envs: 16
      n_timesteps: !!float 2e6
      policy: 'CompassPolicy'
      policy_kwargs: "dict(d_model=64, n_heads=4)"
      learning_rate: lin_1e-4
      env_kwargs: {n_targets: 8}

Besides the zoo's own keys (:data:`ZOO_KEYS`), every key is a keyword of the algorithm. A config file is data: strings
are never passed to ``eval``: ``policy_kwargs`` is parsed as a literal ``dict(...)`` whose values are literals or
known names (activation and optimizer classes), and ``lin_<x>`` becomes a linear schedule; ``callback``,
``env_wrapper`` and ``vec_env_wrapper`` name callables from an allow-list (:data:`ALLOWED_CALLABLES`), unless the
file is trusted (``trusted=True``, ``compass train --trust-config``), when they may import and call any
``module.attribute``: a trusted config is code. Every problem raises :class:`ConfigError` naming the file, the block
and the key.
"""

from __future__ import annotations

import ast
import functools
import importlib
import inspect
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.utils import LinearSchedule

from compass_sb3.config_files import ConfigError, read_blocks
from compass_sb3.ppo import CompassPPO
from compass_sb3.validation import is_integer, is_real

ALGOS: dict[str, type[CompassPPO]] = {"compass_ppo": CompassPPO}
# Keys the zoo itself reads (the rest go to the algorithm).
ZOO_KEYS = (
    "n_envs",
    "n_timesteps",
    "policy",
    "policy_kwargs",
    "normalize",
    "env_wrapper",
    "vec_env_wrapper",
    "callback",
    "env_kwargs",
    "frame_stack",
    # ours: step the env copies in Ray actors (docs/scaling.md), as compass train's --ray-workers and --ray
    "ray_workers",
    "ray_address",
)
# Algorithm keywords the command line sets itself (--seed, --verbose, -tb), refused in a block.
COMMAND_LINE_KEYS = {"seed": "--seed", "verbose": "--verbose", "tensorboard_log": "-tb"}
# Arguments of a policy's constructor that the algorithm passes itself, never policy_kwargs.
POLICY_POSITIONAL_ARGUMENTS = ("self", "observation_space", "action_space", "lr_schedule")
# Keys whose value may be a ``lin_<initial>`` string, as in the zoo.
SCHEDULE_KEYS = ("learning_rate", "clip_range", "clip_range_vf")
# Names a policy_kwargs string may use besides literals.
POLICY_KWARGS_NAMES: dict[str, Any] = {
    **{f"{prefix}{name}": getattr(torch.nn, name) for prefix in ("nn.", "th.nn.", "torch.nn.")
       for name in ("ReLU", "Tanh", "GELU", "ELU", "LeakyReLU", "SiLU")},
    **{f"{prefix}{name}": getattr(torch.optim, name) for prefix in ("optim.", "th.optim.", "torch.optim.")
       for name in ("Adam", "AdamW", "SGD", "RMSprop")},
}  # fmt: skip

# What an untrusted config may name in its callable keys: the project's and SB3's callbacks, SuperSuit's reward clip
# (the one SuperSuit wrapper that fits these Dict observations with action masks) and SB3's monitoring vec wrappers.
ALLOWED_CALLABLES: dict[str, tuple[str, ...]] = {
    "callback": (
        "compass_sb3.callbacks.AtomicCheckpointCallback",
        "stable_baselines3.common.callbacks.CheckpointCallback",
        "stable_baselines3.common.callbacks.StopTrainingOnMaxEpisodes",
        "stable_baselines3.common.callbacks.ProgressBarCallback",
    ),
    "env_wrapper": ("supersuit.clip_reward_v0",),
    "vec_env_wrapper": (
        "stable_baselines3.common.vec_env.VecMonitor",
        "stable_baselines3.common.vec_env.VecCheckNan",
    ),
}


@dataclass
class Hyperparameters:
    """One parsed config block.

    :param env_id: the block's env id
    :param n_envs: env copies
    :param n_timesteps: agent steps to train
    :param policy: policy name or class
    :param env_kwargs: keywords of the env constructor
    :param algo_kwargs: keywords of the algorithm, schedules and policy_kwargs parsed
    :param env_wrappers: callables applied to every ParallelEnv copy
    :param vec_env_wrappers: callables applied to the vector env
    :param callbacks: SB3 callbacks
    :param ray_workers: Ray actors that step the env copies (None: in this process, or ``--num-cpus`` processes)
    :param ray_address: the Ray cluster of ``ray_workers`` (None: a Ray started on this machine)
    :param raw: the block as written (with overrides), for ``config.yml``
    """

    env_id: str
    n_envs: int
    n_timesteps: int
    policy: str
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    algo_kwargs: dict[str, Any] = field(default_factory=dict)
    env_wrappers: list[functools.partial] = field(default_factory=list)
    vec_env_wrappers: list[functools.partial] = field(default_factory=list)
    callbacks: list[Any] = field(default_factory=list)
    ray_workers: int | None = None
    ray_address: str | None = None
    raw: dict[str, Any] = field(default_factory=dict)


def algorithm(name: str) -> type[CompassPPO]:
    """The algorithm class of ``--algo name``."""
    if name not in ALGOS:
        raise ConfigError(f"unknown --algo {name!r}; available: {sorted(ALGOS)}")
    return ALGOS[name]


def load_hyperparameters(
    path: str | Path,
    env_id: str,
    algo: str = "compass_ppo",
    overrides: dict[str, Any] | None = None,
    trusted: bool = False,
) -> Hyperparameters:
    """The block of ``env_id`` in ``path``, updated by ``overrides`` (``-params``), validated and parsed.

    :param path: a zoo-format YAML file
    :param env_id: the env id whose block is read
    :param algo: the algorithm's name (``--algo``)
    :param overrides: keys that replace the block's
    :param trusted: the file may name any callable (it is code); otherwise only :data:`ALLOWED_CALLABLES`
    """
    blocks = read_blocks(path)
    if env_id not in blocks:
        raise ConfigError(f"{path}: no block for env id {env_id!r}; blocks: {sorted(blocks)}")
    block = dict(blocks[env_id]) | (overrides or {})
    return parse_block(block, env_id, algorithm(algo), f"{path}:{env_id}", trusted)


def _algo_parameters(algo: type[CompassPPO]) -> dict[str, inspect.Parameter]:
    """Keywords of the algorithm (its own and PPO's), without the positional ``policy`` and ``env``."""
    parameters: dict[str, inspect.Parameter] = {}
    for cls in reversed(algo.__mro__):
        if "__init__" in vars(cls):
            parameters.update(inspect.signature(vars(cls)["__init__"]).parameters)
    return {
        name: p for name, p in parameters.items()
        if name not in ("self", "policy", "env", "kwargs", "_init_setup_model") and p.kind is not p.VAR_KEYWORD
    }  # fmt: skip


def _check_type(where: str, key: str, value: Any, parameter: inspect.Parameter) -> None:
    """``value`` must have the type of the keyword's default (ints where ints are expected, and so on), or be None
    where the keyword's annotation admits None (``torch_threads: int | None = 1``)."""
    default = parameter.default
    if default is None or default is inspect.Parameter.empty or callable(default):
        return
    admits_none = "None" in str(parameter.annotation)  # annotations are strings (postponed evaluation)
    if value is None and admits_none:
        return
    expected: tuple[type, ...]
    if isinstance(default, bool):
        expected = (bool,)
    elif isinstance(default, int):
        expected = (int,)
    elif isinstance(default, float):
        expected = (int, float)
    elif isinstance(default, (tuple, list)):
        expected = (list, tuple)
    else:
        expected = (type(default),)
    if isinstance(value, bool) and bool not in expected:
        ok = False
    else:
        ok = isinstance(value, expected)
    if not ok:
        names = " or ".join([t.__name__ for t in expected] + ["None"] * admits_none)
        raise ConfigError(f"{where}: {key} must be {names}, got {value!r}")


def parse_block(
    block: dict[str, Any], env_id: str, algo: type[CompassPPO], where: str, trusted: bool = False
) -> Hyperparameters:
    """Validate a block and split it into what the zoo reads and what the algorithm takes.

    :param block: the block's keys and values
    :param env_id: the env id it configures
    :param algo: the algorithm class its other keys go to
    :param where: ``file:block``, the prefix of every error message
    :param trusted: callable keys may name any ``module.attribute`` (otherwise only :data:`ALLOWED_CALLABLES`)
    """
    parameters = _algo_parameters(algo)
    owned = sorted(key for key in block if key in COMMAND_LINE_KEYS)
    if owned:
        flags = ", ".join(f"{key} ({COMMAND_LINE_KEYS[key]})" for key in owned)
        raise ConfigError(f"{where}: {owned} are set on the command line, not in a block: {flags}")
    unknown = sorted(key for key in block if key not in ZOO_KEYS and key not in parameters)
    if unknown:
        raise ConfigError(
            f"{where}: unknown key(s) {unknown}; allowed: zoo keys {list(ZOO_KEYS)} and {algo.__name__} keywords"
        )
    for key in ("n_timesteps", "policy"):
        if key not in block:
            raise ConfigError(f"{where}: {key} is required")
    n_envs = block.get("n_envs", 1)
    if not is_integer(n_envs) or n_envs < 1:
        raise ConfigError(f"{where}: n_envs must be an integer >= 1, got {n_envs!r}")
    n_timesteps = block["n_timesteps"]
    # YAML reads 2e6 as a float; a fractional count is a mistake, not something to round
    if not is_real(n_timesteps) or n_timesteps < 1 or n_timesteps != int(n_timesteps):
        raise ConfigError(f"{where}: n_timesteps must be a whole number >= 1, got {n_timesteps!r}")
    if not isinstance(block["policy"], str) or block["policy"] not in algo.policy_aliases:
        raise ConfigError(f"{where}: policy must be one of {sorted(algo.policy_aliases)}, got {block['policy']!r}")
    if block.get("normalize", False):
        raise ConfigError(f"{where}: normalize is not supported (the observation holds indices and masks)")
    if block.get("frame_stack"):
        raise ConfigError(f"{where}: frame_stack is not supported (the observation already holds a history)")
    ray_workers, ray_address = block.get("ray_workers"), block.get("ray_address")
    if ray_workers is not None and not (is_integer(ray_workers) and 1 <= ray_workers <= n_envs):
        raise ConfigError(f"{where}: ray_workers must be an integer from 1 to n_envs ({n_envs}), got {ray_workers!r}")
    if ray_address is not None and (not isinstance(ray_address, str) or ray_workers is None):
        raise ConfigError(f"{where}: ray_address must be a string, with ray_workers, got {ray_address!r}")
    env_kwargs = block.get("env_kwargs", {}) or {}
    if not isinstance(env_kwargs, dict):
        raise ConfigError(f"{where}: env_kwargs must be a mapping, got {env_kwargs!r}")

    algo_kwargs: dict[str, Any] = {}
    for key, value in block.items():
        if key in ZOO_KEYS:
            continue
        if key in SCHEDULE_KEYS and isinstance(value, str):
            value = parse_schedule(value, where, key)
        else:
            _check_type(where, key, value, parameters[key])
        algo_kwargs[key] = value
    if "policy_kwargs" in block:
        algo_kwargs["policy_kwargs"] = parse_policy_kwargs(block["policy_kwargs"], where)
        check_policy_kwargs(algo_kwargs["policy_kwargs"], block["policy"], algo, where)
    return Hyperparameters(
        env_id=env_id,
        n_envs=n_envs,
        n_timesteps=int(n_timesteps),
        policy=block["policy"],
        env_kwargs=dict(env_kwargs),
        algo_kwargs=algo_kwargs,
        env_wrappers=load_callables(block.get("env_wrapper"), where, "env_wrapper", trusted),
        vec_env_wrappers=load_callables(block.get("vec_env_wrapper"), where, "vec_env_wrapper", trusted),
        callbacks=[
            _built(factory, where) for factory in load_callables(block.get("callback"), where, "callback", trusted)
        ],
        ray_workers=ray_workers,
        ray_address=ray_address,
        raw=dict(block),
    )


def parse_schedule(value: str, where: str, key: str) -> LinearSchedule | float:
    """``lin_<initial>``: a schedule from ``initial`` to 0 over training, as the zoo reads it; a number written as a
    string (YAML reads ``1e-4`` so) is that number; other strings fail."""
    try:
        return float(value)
    except ValueError:
        pass
    if value.startswith("lin_"):
        try:
            initial = float(value[len("lin_") :])
        except ValueError as error:
            raise ConfigError(f"{where}: {key}: {value!r} is not lin_<number>") from error
        return LinearSchedule(initial, 0.0, 1.0)
    raise ConfigError(f"{where}: {key} must be a number or lin_<number>, got {value!r}")


def parse_policy_kwargs(value: Any, where: str) -> dict[str, Any]:
    """A ``dict(...)`` string (or a YAML mapping) of literals and known names, never evaluated as code."""
    if isinstance(value, dict):
        return {key: _resolve_name(item) for key, item in value.items()}
    if not isinstance(value, str):
        raise ConfigError(f"{where}: policy_kwargs must be a dict(...) string or a mapping, got {value!r}")
    try:
        tree = ast.parse(value, mode="eval").body
    except SyntaxError as error:
        raise ConfigError(f"{where}: policy_kwargs is not a dict(...) expression: {value!r}") from error
    parsed = _literal(tree, where, value)
    if not isinstance(parsed, dict):
        raise ConfigError(f"{where}: policy_kwargs must be a dict(...) expression, got {value!r}")
    return parsed


def check_policy_kwargs(policy_kwargs: dict[str, Any], policy: str, algo: type[CompassPPO], where: str) -> None:
    """Refuse a policy keyword the block's policy does not take (a typo would otherwise fail at model construction)."""
    parameters = inspect.signature(algo.policy_aliases[policy].__init__).parameters
    if any(p.kind is p.VAR_KEYWORD for p in parameters.values()):
        return  # a policy that takes any keyword checks them itself
    unknown = sorted(set(policy_kwargs) - set(parameters) | set(policy_kwargs) & set(POLICY_POSITIONAL_ARGUMENTS))
    if unknown:
        raise ConfigError(f"{where}: policy_kwargs: {unknown} are not keywords of {policy} (see docs/policy.md)")


def _resolve_name(value: Any) -> Any:
    """A known name written as a string in a YAML mapping (``optimizer_class: th.optim.AdamW``) becomes the class."""
    if isinstance(value, str) and value in POLICY_KWARGS_NAMES:
        return POLICY_KWARGS_NAMES[value]
    return value


def format_policy_kwargs(kwargs: dict[str, Any]) -> str:
    """The ``dict(...)`` string of literal policy keywords (what :func:`parse_policy_kwargs` reads back)."""
    names = {value: name for name, value in POLICY_KWARGS_NAMES.items() if name.startswith(("nn.", "optim."))}
    parts = [f"{key}={names[value] if value in names else repr(value)}" for key, value in kwargs.items()]
    return f"dict({', '.join(parts)})"


def _literal(node: ast.AST, where: str, text: str) -> Any:
    if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "dict" and not node.args:
        return {keyword.arg: _literal(keyword.value, where, text) for keyword in node.keywords}
    if isinstance(node, ast.Dict):
        keys = [key for key in node.keys if key is not None]  # None: a ``**mapping`` entry, not a literal
        if len(keys) != len(node.keys):
            raise ConfigError(f"{where}: policy_kwargs may hold only literals and known names: {text!r}")
        return {_literal(k, where, text): _literal(v, where, text) for k, v in zip(keys, node.values, strict=True)}
    if isinstance(node, (ast.List, ast.Tuple)):
        items = [_literal(item, where, text) for item in node.elts]
        return items if isinstance(node, ast.List) else tuple(items)
    if isinstance(node, (ast.Name, ast.Attribute)):
        name = ast.unparse(node)
        if name in POLICY_KWARGS_NAMES:
            return POLICY_KWARGS_NAMES[name]
        if name in ("True", "False", "None"):
            return ast.literal_eval(node)
        raise ConfigError(f"{where}: policy_kwargs uses unknown name {name!r}; known: {sorted(POLICY_KWARGS_NAMES)}")
    try:
        return ast.literal_eval(node)
    except ValueError as error:
        raise ConfigError(f"{where}: policy_kwargs may hold only literals and known names: {text!r}") from error


def _built(factory: functools.partial, where: str) -> BaseCallback:
    """A callback built from its factory; a failure, or something that is no SB3 callback, names the block."""
    try:
        callback = factory()
    except (TypeError, ValueError) as error:
        raise ConfigError(f"{where}: callback: {error}") from error
    if not isinstance(callback, BaseCallback):
        name = f"{factory.func.__module__}.{factory.func.__qualname__}"
        raise ConfigError(f"{where}: callback: {name} returned {type(callback).__name__}, not an SB3 BaseCallback")
    return callback


def load_callables(spec: Any, where: str, key: str, trusted: bool = False) -> list[functools.partial]:
    """The zoo's wrapper/callback spec: a dotted path, a ``{path: kwargs}`` mapping, or a list of those.

    Nothing is imported before every name is checked against :data:`ALLOWED_CALLABLES` (unless ``trusted``).
    """
    if spec is None:
        return []
    items = spec if isinstance(spec, list) else [spec]
    loaded: list[functools.partial] = []
    for item in items:
        if isinstance(item, dict) and len(item) != 1:
            raise ConfigError(
                f"{where}: {key}: a mapping names one module.attribute (a list holds several), got {item!r}"
            )
        path, kwargs = next(iter(item.items())) if isinstance(item, dict) else (item, {})
        if not isinstance(path, str) or "." not in path:
            raise ConfigError(f"{where}: {key} must name module.attribute, got {item!r}")
        if not trusted and path not in ALLOWED_CALLABLES[key]:
            raise ConfigError(
                f"{where}: {key}: {path!r} is not allowed in an untrusted config; allowed: "
                f"{list(ALLOWED_CALLABLES[key])} (pass --trust-config to run any callable: a trusted config is code)"
            )
        if not isinstance(kwargs or {}, dict):
            raise ConfigError(f"{where}: {key}: the keywords of {path!r} must be a mapping, got {kwargs!r}")
        module_name, _, attribute = path.rpartition(".")
        try:
            target = getattr(importlib.import_module(module_name), attribute)
        except (ImportError, AttributeError) as error:
            raise ConfigError(f"{where}: {key}: cannot import {path!r}: {error}") from error
        loaded.append(functools.partial(target, **dict(kwargs or {})))
    return loaded
