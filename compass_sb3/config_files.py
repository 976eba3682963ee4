"""Reading zoo-style YAML files and ``key:value`` overrides, with nothing but PyYAML (no torch, no SB3).

:mod:`compass_sb3.zoo` turns a block into algorithm keywords; this module only reads, so a tool that needs the
blocks as data (``compass eval``'s method registry, say) does not load the learning stack.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml


class ConfigError(ValueError):
    """A problem in a hyperparameter file or in command-line overrides."""


def read_blocks(path: str | Path) -> dict[str, Any]:
    """All blocks of a YAML file (``yaml.safe_load``: no tags that build objects)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such hyperparameter file")
    try:
        blocks = yaml.safe_load(path.read_text())
    except yaml.YAMLError as error:
        raise ConfigError(f"{path}: not valid YAML: {error}") from error
    if not isinstance(blocks, dict) or not all(isinstance(block, dict) for block in blocks.values()):
        raise ConfigError(f"{path}: must map env ids to blocks of hyperparameters")
    return blocks


def parse_override(pairs: list[str] | None, flag: str) -> dict[str, Any]:
    """``k:v`` pairs of ``--env-kwargs``/``-params``; values are read as YAML scalars or flow collections."""
    parsed: dict[str, Any] = {}
    for pair in pairs or []:
        key, sep, value = pair.partition(":")
        if not sep or not key:
            raise ConfigError(f"{flag}: expected key:value, got {pair!r}")
        try:
            parsed[key] = yaml.safe_load(value)
        except yaml.YAMLError as error:
            raise ConfigError(f"{flag}: value of {key!r} is not valid YAML: {error}") from error
    return parsed
