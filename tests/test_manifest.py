"""compass_sb3.manifest: reading the models' manifest, finding a model, refusing a file that is not the listed one."""

import dataclasses
import hashlib
import json
import shutil
import subprocess
import sys

import pytest

from compass_sb3.manifest import (
    MANIFEST_NAME,
    MODELS_DIR,
    ModelEntry,
    file_sha256,
    read_manifest,
    shipped_model,
    verify,
)

# FIPS 180-2's example: the sha256 digest of b"abc".
ABC_SHA256 = "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"


def shipped_entry() -> dict:
    """The checkout's manifest entry of the default COMPASS model, as JSON."""
    raw = json.loads((MODELS_DIR / MANIFEST_NAME).read_text())
    return next(item for item in raw if item["method"] == "compass" and item["tag"] is None)


def write_manifest(folder, entries) -> object:
    path = folder / MANIFEST_NAME
    path.write_text(json.dumps(entries))
    return path


@pytest.fixture
def copied(tmp_path):
    """A manifest in tmp_path listing a copy of the shipped COMPASS model."""
    entry = shipped_entry()
    shutil.copyfile(MODELS_DIR / entry["file"], tmp_path / entry["file"])
    return write_manifest(tmp_path, [entry])


def test_file_sha256_matches_the_standards_example_and_hashlib(tmp_path):
    path = tmp_path / "abc.bin"
    path.write_bytes(b"abc")
    assert file_sha256(path) == ABC_SHA256
    big = tmp_path / "big.bin"
    big.write_bytes(bytes(range(256)) * 5000)  # several read chunks
    assert file_sha256(big) == hashlib.sha256(big.read_bytes()).hexdigest()


def test_a_faithful_copy_verifies_and_its_path_is_in_the_manifests_folder(copied):
    (entry,) = read_manifest(copied)
    assert entry.path == copied.parent / entry.file
    assert entry.name == "compass"
    verify(entry)
    assert shipped_model("compass", manifest=copied) == entry.path


def test_a_tampered_copy_of_the_same_size_is_refused(copied):
    (entry,) = read_manifest(copied)
    data = bytearray(entry.path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    entry.path.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="sha256"):
        verify(entry)


def test_a_truncated_copy_is_refused_by_its_size(copied):
    (entry,) = read_manifest(copied)
    entry.path.write_bytes(entry.path.read_bytes()[:-1])
    with pytest.raises(ValueError, match=f"{entry.size_bytes - 1} bytes, the manifest says {entry.size_bytes}"):
        verify(entry)


def test_a_missing_file_is_refused(copied):
    (entry,) = read_manifest(copied)
    entry.path.unlink()
    with pytest.raises(FileNotFoundError, match="missing"):
        verify(entry)


def test_an_unknown_model_is_refused_naming_the_shipped_ones(copied):
    with pytest.raises(ValueError, match=r"no shipped model 'compass:seed99'; shipped: compass$"):
        shipped_model("compass", "seed99", manifest=copied)
    with pytest.raises(ValueError, match="no shipped model 'auction'"):
        shipped_model("auction", manifest=copied)


def test_the_checkouts_manifest_names_every_model_in_its_error():
    names = [entry.name for entry in read_manifest()]
    with pytest.raises(ValueError) as error:
        shipped_model("no_such_method")
    assert all(name in str(error.value) for name in names)


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda e: e.pop("sha256"), r"missing keys \['sha256'\]"),
        (lambda e: e.update(seed=1), r"unknown keys \['seed'\]"),
        (lambda e: e.update(agent_steps="1003200"), "agent_steps must be int"),
        (lambda e: e.update(agent_steps=True), "agent_steps must be int"),
        (lambda e: e.update(agent_steps=0), "agent_steps must be positive"),
        (lambda e: e.update(size_bytes=-1), "size_bytes must be positive"),
        (lambda e: e.update(tag=11), "tag must be str or null"),
        (lambda e: e.update(env_kwargs=[]), "env_kwargs must be dict"),
        (lambda e: e.update(sha256="ABC"), "sha256 must be 64 lowercase hex digits"),
        (lambda e: e.update(sha256=ABC_SHA256.upper()), "sha256 must be 64 lowercase hex digits"),
        (lambda e: e.update(file="../compass_k200_m3.zip"), "file must be a .zip name in the manifest's folder"),
        (lambda e: e.update(file="compass_k200_m3.pt"), "file must be a .zip name in the manifest's folder"),
    ],
)
def test_a_malformed_entry_is_refused_with_the_key_named(tmp_path, change, message):
    entry = shipped_entry()
    change(entry)
    with pytest.raises(ValueError, match=message):
        read_manifest(write_manifest(tmp_path, [entry]))


def test_a_manifest_that_is_not_a_json_list_of_objects_is_refused(tmp_path):
    path = tmp_path / MANIFEST_NAME
    path.write_text("[{")
    with pytest.raises(ValueError, match="not valid JSON"):
        read_manifest(path)
    with pytest.raises(ValueError, match="must be a JSON list of model entries, got dict"):
        read_manifest(write_manifest(tmp_path, {"compass_k200_m3.zip": shipped_entry()}))
    with pytest.raises(ValueError, match="entry 1 must be an object"):
        read_manifest(write_manifest(tmp_path, [shipped_entry(), "compass_k200_m3.zip"]))


def test_a_file_or_a_name_listed_twice_is_refused(tmp_path):
    entry = shipped_entry()
    with pytest.raises(ValueError, match=r"each file must be listed once, repeated: \['compass_k200_m3.zip'\]"):
        read_manifest(write_manifest(tmp_path, [entry, entry | {"tag": "copy"}]))
    with pytest.raises(ValueError, match=r"each name must be listed once, repeated: \['compass'\]"):
        read_manifest(write_manifest(tmp_path, [entry, entry | {"file": "other.zip"}]))


def test_entries_are_frozen_and_the_default_folder_is_the_checkouts_models():
    entry = read_manifest()[0]
    assert isinstance(entry, ModelEntry) and entry.directory == MODELS_DIR
    assert MODELS_DIR.name == "models" and (MODELS_DIR.parent / "setup.cfg").is_file()
    with pytest.raises(dataclasses.FrozenInstanceError):
        entry.file = "other.zip"  # type: ignore[misc]


def test_reading_the_manifest_loads_no_learning_stack():
    code = (
        "import sys, compass_sb3.manifest as m; m.read_manifest(); "
        "print(sorted({'torch', 'stable_baselines3'} & set(sys.modules)))"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "[]"
