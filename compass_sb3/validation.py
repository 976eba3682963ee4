"""Checks of keyword and command-line values, shared by the env, the vec env, the policy, CompassPPO and the zoo loader.

``bool`` is a subclass of ``int`` in Python, so ``isinstance(True, int)`` holds; a flag passed where a count or a
weight is meant is a mistake, and none of these predicates accept one.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np

# The largest seed a run may use: numpy's legacy seeds are 32-bit values, and a few offsets are added to a run's seed
# (evaluation and picture episodes, at most 20 000: compass_sb3.experiment), so the seeds used stay below 2**32.
MAX_SEED = 2**31 - 2


def is_integer(value: Any) -> bool:
    """Whether ``value`` is a Python or numpy integer (not a bool)."""
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool)


def is_seed(value: Any) -> bool:
    """Whether ``value`` is a seed a run may use: an integer in [0, :data:`MAX_SEED`]."""
    return is_integer(value) and 0 <= value <= MAX_SEED


def is_list(value: Any) -> bool:
    """Whether ``value`` is an iterable of items, not a str or bytes (whose items would be its characters)."""
    return isinstance(value, Iterable) and not isinstance(value, (str, bytes))


def is_bool(value: Any) -> bool:
    """Whether ``value`` is a Python or numpy bool."""
    return isinstance(value, (bool, np.bool_))


def is_real(value: Any) -> bool:
    """Whether ``value`` is a finite Python or numpy number (not a bool)."""
    number = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
    return number and bool(np.isfinite(value))


def is_choice(value: Any, choices: Any) -> bool:
    """Whether ``value`` is one of the strings ``choices`` (an array or other non-string is not, whatever it holds)."""
    return isinstance(value, str) and value in choices


def require(name: str, value: Any, ok: bool, allowed: str) -> None:
    """Raise ``ValueError("<name> must be <allowed>, got <value>")`` unless ``ok``."""
    if not ok:
        raise ValueError(f"{name} must be {allowed}, got {value!r}")
