"""Policies of compass_sb3 (installed as ``compass_sb3.policies``): the COMPASS attention network for SB3.

The package is lazy (PEP 562): ``compass_sb3.policies.layout`` (the observation layout, no torch) loads without the
network; ``from compass_sb3.policies import CompassPolicy`` loads torch and SB3.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

_EXPORTS = {
    "CompassPolicy": "compass_sb3.policies.compass_policy",
    "ObservationLayout": "compass_sb3.policies.layout",
}
__all__ = ["CompassPolicy", "ObservationLayout"]

if TYPE_CHECKING:
    from compass_sb3.policies.compass_policy import CompassPolicy
    from compass_sb3.policies.layout import ObservationLayout


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'compass_sb3.policies' has no attribute {name!r}")
    value = getattr(importlib.import_module(_EXPORTS[name]), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(__all__)
