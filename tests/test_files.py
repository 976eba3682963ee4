"""Atomic writes: the file is replaced whole or not at all, and no temporary file is left behind."""

import pytest

from compass_sb3.files import atomic_path, write_text_atomic


def test_the_block_replaces_the_file_and_keeps_its_suffix(tmp_path):
    path = tmp_path / "sub" / "table.md"
    with atomic_path(path) as tmp:
        assert tmp.parent == path.parent and tmp.suffix == ".md" and tmp != path
        tmp.write_text("new")
        assert not path.exists()  # nothing visible before the block ends
    assert path.read_text() == "new"
    assert [p.name for p in path.parent.iterdir()] == ["table.md"]


def test_a_failure_keeps_the_previous_file_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "runs.json"
    write_text_atomic(path, "old")
    with pytest.raises(RuntimeError, match="disk full"):
        with atomic_path(path) as tmp:
            tmp.write_text("half of a new")
            raise RuntimeError("disk full")
    assert path.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["runs.json"]
