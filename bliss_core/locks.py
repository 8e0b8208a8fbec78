"""Workspace locks: one process at a time for a kind of work on a workspace (`.<name>.lock` in its folder).

`workspace_lock` is the general one (the inbox flow takes "ingest-flow"); `round_lock` is the lock of the
processes that run rounds (issue 16: two `bliss bootstrap` on one workspace raced on its tables), re-entrant
within a process. Both are flocks: they go away with their process, so a crash leaves none behind.
"""

from __future__ import annotations

import contextlib
import os
import sys
import threading
from datetime import datetime, timezone

try:
    import fcntl
except ImportError:  # pragma: no cover - not POSIX
    fcntl = None

from .errors import WorkspaceError

__all__ = ["round_lock", "workspace_lock"]


@contextlib.contextmanager
def workspace_lock(ws, name: str, holder: str = ""):
    """Hold `.<name>.lock` in the workspace exclusively, or raise WorkspaceError at once when another
    process holds it (naming it: pid, `holder`, since when). The lock is an flock: it goes away with its
    process, so a crash leaves none behind."""
    path = ws.root / f".{name}.lock"
    if fcntl is None:  # pragma: no cover
        yield
        return
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 200, 0).decode("utf-8", "replace").strip() or "another process"
            raise WorkspaceError(f"another {name} is running on workspace {ws.root} ({holder}; lock {path}); "
                                 "wait for it to finish") from None
        os.ftruncate(fd, 0)
        who = f"pid {os.getpid()}" + (f" ({holder})" if holder else "")
        os.pwrite(fd, f"{who} since {datetime.now(timezone.utc).isoformat(timespec='seconds')}".encode(), 0)
        try:
            yield
        finally:
            os.ftruncate(fd, 0)
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)


_held_round_locks: dict[str, int] = {}  # workspace root -> nesting depth of round_lock in this process
_held_round_locks_guard = threading.Lock()


@contextlib.contextmanager
def round_lock(ws):
    """Hold the workspace's round lock `.round.lock` (one round-running process per workspace), or raise
    WorkspaceError at once naming the process that holds it. Re-entrant within a process: `bliss bootstrap`
    takes it before Prefect starts, the bootstrap flow and its rounds take it again."""
    key = str(ws.root.resolve())
    with _held_round_locks_guard:
        depth = _held_round_locks.get(key, 0)
        if depth:
            _held_round_locks[key] = depth + 1
    if depth:
        try:
            yield
        finally:
            with _held_round_locks_guard:
                _held_round_locks[key] -= 1
        return
    with workspace_lock(ws, "round", holder=f"bliss {' '.join(sys.argv[1:2])}".strip()):
        with _held_round_locks_guard:
            _held_round_locks[key] = 1
        try:
            yield
        finally:
            with _held_round_locks_guard:
                _held_round_locks.pop(key, None)
