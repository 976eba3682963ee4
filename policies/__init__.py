"""Policies of compass_sb3 (installed as ``compass_sb3.policies``): the COMPASS attention network for SB3."""

from compass_sb3.policies.compass_policy import CompassPolicy
from compass_sb3.policies.layout import ObservationLayout

__all__ = ["CompassPolicy", "ObservationLayout"]
