"""Policies of compass_sb3 (installed as ``compass_sb3.policies``): the COMPASS attention network comes here."""
