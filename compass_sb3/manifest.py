"""The shipped models' manifest (``models/manifest.json``): which file holds which method, how trained, its hash.

The manifest is the one list of the models in ``models/``; the tests and the docs read it. Each entry::

    {"file": "compass_k200_m3.zip", "method": "compass", "tag": null, "env_id": "PersistentMonitoringCPU-v0",
     "env_kwargs": {"n_nodes": 200, ...}, "agent_steps": 1003200, "sha256": "...", "size_bytes": 1405511,
     "policy_kwargs": {"d_model": 64, ...}}

``method`` is a zoo config's stem without a leading ``compass_`` (``compass``, ``no_presence``, ``stamp_star``, ...);
``tag`` tells two models of one method apart, as ``compass eval`` names them (``METHOD:TAG``). Only the standard
library is used, so the manifest can be read without the learning stack.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

# The checkout's models/ folder, beside the package.
MODELS_DIR = Path(__file__).resolve().parents[1] / "models"
MANIFEST_NAME = "manifest.json"
# A sha256 digest written as lowercase hex.
SHA256_HEX_DIGITS = 64
HEX_DIGITS = set("0123456789abcdef")


@dataclass(frozen=True)
class ModelEntry:
    """One shipped model.

    :param file: the zip's name in the manifest's folder
    :param method: the method id (a zoo config's stem without ``compass_``)
    :param tag: the variant of the method (``compass eval``'s ``METHOD:TAG``), None for the method's main model
    :param env_id: the zoo config block it was trained with
    :param env_kwargs: the setting it was trained in and every non-default env keyword
    :param agent_steps: agent steps trained (the zip's ``num_timesteps``)
    :param sha256: hex digest of the file
    :param size_bytes: the file's size
    :param policy_kwargs: the policy keywords it was built with
    :param directory: the folder the manifest lies in (the file is there)
    """

    file: str
    method: str
    tag: str | None
    env_id: str
    env_kwargs: dict[str, Any]
    agent_steps: int
    sha256: str
    size_bytes: int
    policy_kwargs: dict[str, Any]
    directory: Path = field(default=MODELS_DIR, compare=False)

    @property
    def path(self) -> Path:
        """Where the model file is."""
        return self.directory / self.file

    @property
    def name(self) -> str:
        """``METHOD`` or ``METHOD:TAG``, as ``compass eval --models`` names it."""
        return self.method if self.tag is None else f"{self.method}:{self.tag}"


# The keys of a manifest entry and the types their values must have (bool is refused where int is asked).
_ENTRY_TYPES: dict[str, tuple[type, ...]] = {
    "file": (str,),
    "method": (str,),
    "tag": (str, type(None)),
    "env_id": (str,),
    "env_kwargs": (dict,),
    "agent_steps": (int,),
    "sha256": (str,),
    "size_bytes": (int,),
    "policy_kwargs": (dict,),
}


def _entry(raw: Any, index: int, where: Path) -> ModelEntry:
    """Validate one entry of the manifest's list."""
    prefix = f"{where}: entry {index}"
    if not isinstance(raw, dict):
        raise ValueError(f"{prefix} must be an object, got {raw!r}")
    missing, unknown = sorted(set(_ENTRY_TYPES) - set(raw)), sorted(set(raw) - set(_ENTRY_TYPES))
    if missing or unknown:
        raise ValueError(f"{prefix}: missing keys {missing}, unknown keys {unknown}")
    for key, types in _ENTRY_TYPES.items():
        if not isinstance(raw[key], types) or (isinstance(raw[key], bool) and bool not in types):
            names = " or ".join("null" if t is type(None) else t.__name__ for t in types)
            raise ValueError(f"{prefix}: {key} must be {names}, got {raw[key]!r}")
    if Path(raw["file"]).name != raw["file"] or not raw["file"].endswith(".zip"):
        raise ValueError(f"{prefix}: file must be a .zip name in the manifest's folder, got {raw['file']!r}")
    for key in ("agent_steps", "size_bytes"):
        if raw[key] <= 0:
            raise ValueError(f"{prefix}: {key} must be positive, got {raw[key]}")
    digest = raw["sha256"]
    if len(digest) != SHA256_HEX_DIGITS or not set(digest) <= HEX_DIGITS:
        raise ValueError(f"{prefix}: sha256 must be {SHA256_HEX_DIGITS} lowercase hex digits, got {digest!r}")
    return ModelEntry(**raw, directory=where.parent)


def read_manifest(path: Path | None = None) -> list[ModelEntry]:
    """The entries of a manifest (default: ``models/manifest.json`` of the checkout), validated.

    :param path: the manifest file; its entries' files are looked up in its folder
    :raises ValueError: if the file is not a JSON list of well-formed entries with distinct files and names
    """
    path = MODELS_DIR / MANIFEST_NAME if path is None else Path(path)
    try:
        raw = json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise ValueError(f"{path}: not valid JSON: {error}") from error
    if not isinstance(raw, list):
        raise ValueError(f"{path}: must be a JSON list of model entries, got {type(raw).__name__}")
    entries = [_entry(item, index, path) for index, item in enumerate(raw)]
    for attribute in ("file", "name"):
        values = [getattr(entry, attribute) for entry in entries]
        repeated = sorted({value for value in values if values.count(value) > 1})
        if repeated:
            raise ValueError(f"{path}: each {attribute} must be listed once, repeated: {repeated}")
    return entries


def shipped_model(method: str, tag: str | None = None, *, manifest: Path | None = None) -> Path:
    """The path of the shipped model of ``method`` (and ``tag``).

    :param method: a method id of the manifest, e.g. ``"compass"``
    :param tag: its variant, e.g. ``"seed11"``; None for the method's main model
    :param manifest: the manifest file (default: the checkout's)
    :raises ValueError: if the manifest lists no such model (the message names the ones it lists)
    """
    entries = read_manifest(manifest)
    for entry in entries:
        if (entry.method, entry.tag) == (method, tag):
            return entry.path
    wanted = method if tag is None else f"{method}:{tag}"
    raise ValueError(f"no shipped model {wanted!r}; shipped: {', '.join(entry.name for entry in entries)}")


def file_sha256(path: Path) -> str:
    """The hex sha256 digest of a file, read in chunks."""
    with open(path, "rb") as file:
        return hashlib.file_digest(file, "sha256").hexdigest()


def verify(entry: ModelEntry) -> None:
    """Check that the entry's file is the one the manifest describes.

    :param entry: a manifest entry
    :raises FileNotFoundError: if the file is missing
    :raises ValueError: if its size or sha256 differs from the manifest's
    """
    if not entry.path.is_file():
        raise FileNotFoundError(f"{entry.path}: listed in the manifest as {entry.name!r} but missing")
    size = entry.path.stat().st_size
    if size != entry.size_bytes:
        raise ValueError(f"{entry.path}: {size} bytes, the manifest says {entry.size_bytes}")
    digest = file_sha256(entry.path)
    if digest != entry.sha256:
        raise ValueError(f"{entry.path}: sha256 {digest}, the manifest says {entry.sha256}")
