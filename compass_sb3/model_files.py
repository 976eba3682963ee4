"""Model files checked before they are loaded: no pickled code of a file runs; the shipped ones match the manifest.

An SB3 ``.zip`` keeps some attributes of the model as pickled Python (``:serialized:`` entries of its ``data``), which
``PPO.load`` unpickles: a crafted entry runs any code. ``CompassPPO.load`` (unless told the file is trusted) and
:func:`load_model` read ``data`` as JSON first (:func:`rebuilt_entries`), accept only the entries a ``CompassPPO``
file holds (:data:`REBUILT_ENTRIES`), build each of their values from the plain text beside the pickle (a space from
its printed form, a schedule from its numbers, a class by name) and hand them to SB3 as ``custom_objects``, so SB3
unpickles nothing; any other pickled entry is refused, naming it. (SB3 loads the torch weights with
``weights_only=True``.) A file of ``models/`` listed in ``models/manifest.json`` must also have the listed SHA-256
and size.
"""

from __future__ import annotations

import ast
import io
import json
import re
import zipfile
from collections import deque
from collections.abc import Callable, Collection
from pathlib import Path
from typing import IO, Any

import numpy as np
from gymnasium import spaces

from compass_sb3.manifest import MODELS_DIR, read_manifest, verify

SERIALIZED = ":serialized:"
# SB3's episode-statistics window when a file does not say (``stats_window_size``).
DEFAULT_STATS_WINDOW = 100
NUMBER = r"-?(?:inf|\d+(?:\.\d*)?(?:e[-+]?\d+)?)"
BOX = re.compile(rf"'(\w+)': Box\(({NUMBER}), ({NUMBER}), (\([\d, ]*\)), (\w+)\)")
BOX_DTYPES = ("int8", "int16", "int32", "int64", "float16", "float32", "float64")
SCHEDULE = re.compile(r"(ConstantSchedule|LinearSchedule)\((.*)\)")


def load_model(path: str | Path, env: Any = None, device: str = "cpu", **kwargs: Any) -> Any:
    """``CompassPPO.load`` (which checks the file: its pickled entries rebuilt, never unpickled), on the CPU.

    :param path: the ``.zip`` model file
    :param env: the env to attach (as ``CompassPPO.load``)
    :param device: torch device
    :param kwargs: constructor keywords to set on the loaded model (as ``CompassPPO.load``)
    :return: the model
    """
    from compass_sb3.ppo import CompassPPO

    return CompassPPO.load(Path(path), env=env, device=device, **kwargs)


def check_shipped(path: Path) -> None:
    """A file inside ``models/`` must be listed in the manifest with its SHA-256 and size."""
    if not path.resolve().is_relative_to(MODELS_DIR.resolve()):
        return
    for entry in read_manifest():
        if entry.path.resolve() == path.resolve():
            verify(entry)
            return
    raise ValueError(f"{path}: a file in {MODELS_DIR} that models/manifest.json does not list; refusing to load it")


def read_data(path: Path | IO[bytes] | io.BufferedIOBase) -> dict[str, Any]:
    """The ``data`` JSON of an SB3 model file (or of a binary file object of one, rewound after reading)."""
    if isinstance(path, Path) and not path.is_file():
        raise ValueError(f"{path}: no such model file")
    name = _name(path)
    try:
        with zipfile.ZipFile(path) as archive:
            text = archive.read("data")
        if not isinstance(path, Path):
            path.seek(0)
    except zipfile.BadZipFile:
        raise ValueError(f"{name}: not a model file (not a zip archive)") from None
    except KeyError:
        raise ValueError(f"{name}: not an SB3 model file (no 'data' entry)") from None
    try:
        data = json.loads(text)
    except ValueError:
        raise ValueError(f"{name}: its 'data' entry is not JSON") from None
    if not isinstance(data, dict):
        raise ValueError(f"{name}: its 'data' entry is not a JSON object")
    return data


def rebuilt_entries(path: Path | IO[bytes] | io.BufferedIOBase, replaced: Collection[str] = ()) -> dict[str, Any]:
    """A value for every pickled entry of the file's ``data``, built without unpickling; unexpected ones refused.

    :param path: the model file, or a binary file object of it (read from its start, then rewound)
    :param replaced: entries the caller replaces (SB3's ``custom_objects``): neither built nor refused
    """
    data = read_data(path)
    values = {}
    for key, entry in data.items():
        if not (isinstance(entry, dict) and SERIALIZED in entry) or key in replaced:
            continue
        build = REBUILT_ENTRIES.get(key)
        if build is None:
            raise ValueError(
                f"{_name(path)}: data entry {key!r} holds pickled Python ({entry.get(':type:')}), which "
                "compass_sb3 does not load (it could run code; trusted=True loads a file you trust)"
            )
        try:
            values[key] = build(entry, data)
        except (ValueError, KeyError, SyntaxError, TypeError) as error:
            raise ValueError(f"{_name(path)}: data entry {key!r} is not what a CompassPPO file holds: {error} "
                             "(trusted=True loads a file you trust)") from None  # fmt: skip
    return values


def _name(source: Path | IO[bytes] | io.BufferedIOBase) -> str:
    return str(source) if isinstance(source, Path) else str(getattr(source, "name", "the model file object"))


def _type_name(entry: dict[str, Any]) -> str:
    match = re.fullmatch(r"<class '([\w.]+)'>", str(entry.get(":type:")))
    if match is None:
        raise ValueError(f"unexpected type {entry.get(':type:')!r}")
    return match.group(1)


def _policy_class(entry: dict[str, Any], data: dict[str, Any]) -> type:
    """CompassPolicy, or SB3's policy for Dict observations (``CompassPPO("MultiInputPolicy", ...)``)."""
    from stable_baselines3.common.policies import MultiInputActorCriticPolicy

    from compass_sb3.policies import CompassPolicy

    if entry.get("__module__") == CompassPolicy.__module__:
        return CompassPolicy
    sb3, module = MultiInputActorCriticPolicy, entry.get("__module__")
    if module == sb3.__module__ and str(entry.get("__init__")).startswith(f"<function {sb3.__name__}."):
        return sb3
    raise ValueError(f"the policy is neither CompassPolicy nor SB3's {sb3.__name__} (module {module!r})")


def _rollout_buffer_class(entry: dict[str, Any], data: dict[str, Any]) -> type:
    from compass_sb3.buffers import TeamDictRolloutBuffer

    if entry.get("__module__") != TeamDictRolloutBuffer.__module__:
        raise ValueError(f"the rollout buffer is not TeamDictRolloutBuffer (module {entry.get('__module__')!r})")
    return TeamDictRolloutBuffer


def _curriculum(entry: dict[str, Any], data: dict[str, Any]) -> Any:
    from compass_sb3.curriculum import LinearCurriculum

    if _type_name(entry) != f"{LinearCurriculum.__module__}.{LinearCurriculum.__name__}":
        raise ValueError(f"the curriculum is not LinearCurriculum ({entry.get(':type:')})")
    start, slope = (tuple(float(v) for v in _literal(entry[name])) for name in ("start", "slope"))
    return LinearCurriculum(start, slope)  # type: ignore[arg-type]


def _literal(value: Any) -> Any:
    """A value SB3 wrote as JSON, or as the printed form of a Python literal."""
    return ast.literal_eval(value) if isinstance(value, str) else value


def _episode_buffer(entry: dict[str, Any], data: dict[str, Any]) -> deque:
    if _type_name(entry) != "collections.deque":
        raise ValueError(f"not a deque ({entry.get(':type:')})")
    return deque(maxlen=int(data.get("_stats_window_size", DEFAULT_STATS_WINDOW)))


def _observation_space(entry: dict[str, Any], data: dict[str, Any]) -> spaces.Dict:
    if _type_name(entry) != "gymnasium.spaces.dict.Dict":
        raise ValueError(f"the observation space is not a Dict ({entry.get(':type:')})")
    text = entry["spaces"]
    boxes = BOX.findall(text)
    if len(boxes) != text.count("Box("):
        raise ValueError("the observation space holds a space other than a Box of scalar bounds")
    built: dict[str, spaces.Space] = {}
    for key, low, high, shape, dtype in boxes:
        if dtype not in BOX_DTYPES:
            raise ValueError(f"{key}: dtype {dtype!r} is not one of {BOX_DTYPES}")
        kind = np.dtype(dtype)
        bound = float if kind.kind == "f" else int
        built[key] = spaces.Box(bound(float(low)), bound(float(high)), ast.literal_eval(shape), kind)
    return spaces.Dict(built)


def _action_space(entry: dict[str, Any], data: dict[str, Any]) -> spaces.Discrete:
    if _type_name(entry) != "gymnasium.spaces.discrete.Discrete":
        raise ValueError(f"the action space is not Discrete ({entry.get(':type:')})")
    return spaces.Discrete(int(_literal(entry["n"])), start=int(_literal(entry.get("start", 0))))


def _schedule(entry: dict[str, Any], data: dict[str, Any]) -> Any:
    """SB3's schedules (FloatSchedule of a constant or linear one) and CompassPPO's exponential one."""
    from stable_baselines3.common.utils import ConstantSchedule, FloatSchedule, LinearSchedule

    from compass_sb3.ppo import ExponentialSchedule

    name = _type_name(entry)
    if name == f"{ExponentialSchedule.__module__}.ExponentialSchedule":
        return ExponentialSchedule(float(_literal(entry["initial"])), float(_literal(entry["decay"])))
    if name == "stable_baselines3.common.utils.LinearSchedule":
        return LinearSchedule(*(float(_literal(entry[field])) for field in ("start", "end", "end_fraction")))
    if name == "stable_baselines3.common.utils.ConstantSchedule":
        return ConstantSchedule(float(_literal(entry["val"])))
    if name != "stable_baselines3.common.utils.FloatSchedule":
        raise ValueError(f"not a schedule compass_sb3 knows ({entry.get(':type:')})")
    match = SCHEDULE.fullmatch(entry["value_schedule"])
    if match is None:
        raise ValueError(f"unknown schedule {entry['value_schedule']!r}")
    fields = {}
    for item in match.group(2).split(","):
        field, _, value = item.strip().partition("=")
        fields[field] = float(value)
    inner = ConstantSchedule(**fields) if match.group(1) == "ConstantSchedule" else LinearSchedule(**fields)
    return FloatSchedule(inner)


# Each pickled entry a CompassPPO file holds, and how its value is built from the plain text beside the pickle.
REBUILT_ENTRIES: dict[str, Callable[[dict[str, Any], dict[str, Any]], Any]] = {
    "policy_class": _policy_class,
    "rollout_buffer_class": _rollout_buffer_class,
    "schedule": _curriculum,
    "ep_info_buffer": _episode_buffer,
    "ep_success_buffer": _episode_buffer,
    "observation_space": _observation_space,
    "action_space": _action_space,
    "learning_rate": _schedule,
    "lr_schedule": _schedule,
    "clip_range": _schedule,
    "clip_range_vf": _schedule,
}
