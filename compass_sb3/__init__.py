"""compass_sb3: COMPASS cooperative multi-agent persistent monitoring as a Stable-Baselines3 plugin.

The root is lazy (PEP 562): ``from compass_sb3 import CompassPPO`` loads the learning stack, while
``import compass_sb3.envs.persistent_monitoring_v0`` loads only the simulator.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

# Names of the root and the module that defines each, imported on first use.
_EXPORTS = {
    "CompassPPO": "compass_sb3.ppo",
    "CompassPolicy": "compass_sb3.policies",
    "CompassVecEnv": "compass_sb3.vec_env",
    "make_vec_env": "compass_sb3.vec_env",
}
__all__ = ["CompassPPO", "CompassPolicy", "CompassVecEnv", "make_vec_env", "__version__"]

# In a source checkout envs/, policies/ and zoo_configs/ sit beside this folder (setup.cfg's package_dir installs them
# inside compass_sb3): with the checkout's root on sys.path (Python started there), this folder shadows an installed
# copy, so its subpackages are looked up in the checkout's root too.
_CHECKOUT = Path(__file__).resolve().parent.parent
if (_CHECKOUT / "setup.cfg").is_file() and (_CHECKOUT / "envs" / "persistent_monitoring_v0.py").is_file():
    __path__.append(str(_CHECKOUT))

if TYPE_CHECKING:
    from compass_sb3.policies import CompassPolicy
    from compass_sb3.ppo import CompassPPO
    from compass_sb3.vec_env import CompassVecEnv, make_vec_env


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'compass_sb3' has no attribute {name!r}")
    value = getattr(importlib.import_module(_EXPORTS[name]), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(__all__)
