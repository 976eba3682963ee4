"""Atomic writes: the file is replaced whole or not at all, and no temporary file is left behind."""

import os
import subprocess
import sys
import time

import pytest

from compass_sb3.files import STALE_AFTER_S, atomic_path, write_text_atomic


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


def test_the_temporaries_of_killed_writers_are_removed_by_the_next_write(tmp_path):
    # SIGKILL skips the clean-up: a checkpoint's temporary stays until the next atomic write in its folder
    ended = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    running = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        stale = tmp_path / f".rl_model_3872_steps.{int(ended.stdout)}.tmp.zip"
        live = tmp_path / f".rl_model_4000_steps.{running.pid}.tmp.zip"
        other = tmp_path / ".notes.tmp"  # not one of atomic_path's names: left alone
        recent = tmp_path / f".rl_model_4100_steps.{int(ended.stdout)}.tmp.zip"  # perhaps a writer elsewhere
        long_ago = time.time() - 2 * STALE_AFTER_S
        for path in (stale, live, other, recent):
            path.write_text("half")
            if path is not recent:
                os.utime(path, (long_ago, long_ago))
        write_text_atomic(tmp_path / "table.md", "new")
        assert sorted(p.name for p in tmp_path.iterdir()) == sorted([live.name, other.name, recent.name, "table.md"])
    finally:
        running.kill()
        running.wait()
