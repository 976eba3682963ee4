"""compass_sb3: COMPASS cooperative multi-agent persistent monitoring as a Stable-Baselines3 plugin."""

from compass_sb3.policies import CompassPolicy
from compass_sb3.ppo import CompassPPO
from compass_sb3.registration import register_envs
from compass_sb3.vec_env import CompassVecEnv, make_vec_env

__version__ = "0.1.0"

register_envs()

__all__ = ["CompassPPO", "CompassPolicy", "CompassVecEnv", "make_vec_env", "__version__"]
