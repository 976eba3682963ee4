"""Atomic file writes: a crash mid-write leaves the previous file (or none), never half of a new one; the temporary
of a killed writer is removed by a later write in its folder."""

from __future__ import annotations

import contextlib
import os
import re
import time
from collections.abc import Iterator
from pathlib import Path

# What atomic_path names its temporaries: ``.<stem>.<pid of the writer>.tmp<suffix>``.
TEMPORARY_NAME = re.compile(r"^\..*\.(\d+)\.tmp(\.[^.]*)?$")
# A temporary untouched this long, whose writer's pid runs no process here, is a killed writer's (a write takes
# seconds; the age spares a writer on another machine of a shared folder, whose pid means nothing here).
STALE_AFTER_S = 600.0


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """A temporary path beside ``path`` that replaces it when the block ends without an error, and is removed if not.

    The temporary name keeps ``path``'s suffix, so writers that pick the format by it (matplotlib, PIL, SB3) work.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path.parent)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """``Path.write_text``, atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def remove_stale_temporaries(folder: Path) -> None:
    """Remove the temporaries in ``folder`` of writers that are no longer running: a killed process (SIGKILL) skips
    :func:`atomic_path`'s clean-up, so the next atomic write in the folder does it (:data:`STALE_AFTER_S`)."""
    now = time.time()
    for entry in folder.glob(".*.tmp*"):
        match = TEMPORARY_NAME.match(entry.name)
        if match and not _running(int(match.group(1))):
            with contextlib.suppress(FileNotFoundError):
                if now - entry.stat().st_mtime > STALE_AFTER_S:
                    entry.unlink()


def _running(pid: int) -> bool:
    """Whether a process ``pid`` exists (another user's counts)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
