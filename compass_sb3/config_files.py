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


# YAML's merge key (``<<``), which SafeLoader resolves when it builds the mapping.
MERGE_TAG = "tag:yaml.org,2002:merge"


class _UniqueKeyLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` that refuses a key given twice in one mapping (PyYAML keeps the last, silently)."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        seen: set[Any] = set()
        for key_node, _ in node.value:
            if key_node.tag == MERGE_TAG:  # ``<<: *anchor``: its keys may be given again here, as overrides
                continue
            key = self.construct_object(key_node, deep=deep)  # type: ignore[no-untyped-call]
            if key in seen:
                raise yaml.constructor.ConstructorError(
                    None, None, f"the key {key!r} is given twice", key_node.start_mark
                )
            seen.add(key)
        return super().construct_mapping(node, deep=deep)


def safe_load(text: str) -> Any:
    """``yaml.safe_load`` of ``text`` (no tags that build objects), refusing a key given twice in a mapping."""
    return yaml.load(text, Loader=_UniqueKeyLoader)  # a SafeLoader: no tag builds an object


def yaml_problem(error: yaml.YAMLError) -> str:
    """One line of what PyYAML found wrong and where (its own message spans several, with the text quoted)."""
    if isinstance(error, yaml.MarkedYAMLError) and error.problem:
        mark = error.problem_mark
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
        return where + error.problem
    return " ".join(str(error).split())


def _read_yaml(path: Path) -> Any:
    """The content of a YAML file (:func:`safe_load`); ``ConfigError`` naming the file and the problem's place."""
    try:
        return safe_load(path.read_text())
    except yaml.YAMLError as error:
        raise ConfigError(f"{path}: not valid YAML: {yaml_problem(error)}") from None


def read_blocks(path: str | Path) -> dict[str, Any]:
    """All blocks of a YAML file (``yaml.safe_load``: no tags that build objects)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such hyperparameter file")
    blocks = _read_yaml(path)
    if not isinstance(blocks, dict) or not all(isinstance(block, dict) for block in blocks.values()):
        raise ConfigError(f"{path}: must map env ids to blocks of hyperparameters")
    return blocks


def read_run_file(path: str | Path) -> dict[str, Any]:
    """A run folder's ``args.yml`` or ``config.yml`` as a mapping (``yaml.safe_load``); an empty file gives ``{}``."""
    path = Path(path)
    content = _read_yaml(path)
    if content is None:
        return {}
    if not isinstance(content, dict):
        raise ConfigError(f"{path}: must be a mapping of keys to values, got {type(content).__name__}")
    return content


def parse_override(pairs: list[str] | None, flag: str) -> dict[str, Any]:
    """``k:v`` pairs of ``--env-kwargs``/``-params``; values are read as YAML scalars or flow collections."""
    parsed: dict[str, Any] = {}
    for pair in pairs or []:
        key, sep, value = pair.partition(":")
        if not sep or not key:
            raise ConfigError(f"{flag}: expected key:value, got {pair!r}")
        try:
            parsed[key] = safe_load(value)
        except yaml.YAMLError as error:
            raise ConfigError(f"{flag}: value of {key!r} is not valid YAML: {yaml_problem(error)}") from None
    return parsed
