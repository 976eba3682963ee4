"""PettingZoo environments of compass_sb3 (installed as ``compass_sb3.envs``; no SB3 or torch in here)."""

from compass_sb3.envs import persistent_monitoring_v0

__all__ = ["persistent_monitoring_v0"]
