"""The pieces of the inbox ingest that need no server: which files are complete, the workspace lock, and
files that an interrupted ingest stored without recording."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import numpy as np
import pytest

from bliss_core import tables
from bliss_core.errors import ConfigError, WorkspaceError
from bliss_core.ingest import ingest_files, return_orphans
from bliss_core.workspace import Workspace, ready_inbox_files, workspace_lock
from tests.conftest import PROJECT
from tests.ops.scans import crude_body, xyz_bytes


def _body(seed: int) -> np.ndarray:
    """A crude body (1.7 m tall, 3,000 points) that passes the ingest rules."""
    return crude_body(seed)


def test_ready_files_are_complete_and_quiet(tmp_path):
    ws = Workspace.create(tmp_path / "ws")
    now = time.time()
    for name, age in (("old.xyz", 60), ("fresh.xyz", 1), ("upload.ply.part", 600), ("x.TMP", 600),
                      (".hidden.xyz", 600)):
        p = ws.inbox_dir / name
        p.write_bytes(b"1 2 3\n")
        os.utime(p, (now - age, now - age))
    ready, waiting = ready_inbox_files(ws, settle_seconds=10, now=now)
    assert [p.name for p in ready] == ["old.xyz"]
    assert sorted(p.name for p in waiting) == ["fresh.xyz", "upload.ply.part", "x.TMP"]
    ready, _ = ready_inbox_files(ws, settle_seconds=0, now=now)
    assert [p.name for p in ready] == ["fresh.xyz", "old.xyz"]
    with pytest.raises(ConfigError, match="settle_seconds"):
        ready_inbox_files(ws, settle_seconds=-1)


_HOLD = """
import sys, time
from bliss_core.workspace import Workspace, workspace_lock
with workspace_lock(Workspace(sys.argv[1]), "ingest-flow"):
    print("held", flush=True)
    time.sleep(120)
"""


def test_the_workspace_lock_is_exclusive_and_dies_with_its_holder(tmp_path):
    ws = Workspace.create(tmp_path / "ws")
    holder = subprocess.Popen([sys.executable, "-c", _HOLD, str(ws.root)], stdout=subprocess.PIPE, text=True,
                              cwd=PROJECT, env={**os.environ, "PYTHONPATH": str(PROJECT)})
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(WorkspaceError, match=rf"another ingest-flow is running on workspace .*pid {holder.pid}"):
            with workspace_lock(ws, "ingest-flow"):
                pass
        with workspace_lock(ws, "other-name"):  # locks are per name
            pass
    finally:
        holder.kill()  # a crash: no chance to clean up
        holder.wait()
    with workspace_lock(ws, "ingest-flow"):  # the lock went with its process
        with pytest.raises(WorkspaceError):
            with workspace_lock(ws, "ingest-flow"):  # and it excludes within one process too
                pass


def test_files_stored_without_a_row_go_back_to_the_inbox(tmp_path):
    ws = Workspace.create(tmp_path / "ws")
    (ws.inbox_dir / "a.xyz").write_bytes(xyz_bytes(_body(0)))
    (ws.inbox_dir / "b.xyz").write_bytes(b"junk\n")
    records = ingest_files(ws, sorted(ws.inbox_dir.iterdir()))
    assert [r["status"] for r in records] == ["ok", "quarantined"]
    assert return_orphans(ws) == []  # everything stored is recorded
    # an ingest killed between moving a file and recording it
    (ws.scans_dir / "c.xyz").write_bytes(xyz_bytes(_body(1)))
    (ws.quarantine_dir / "d.xyz").write_bytes(b"junk too\n")
    (ws.quarantine_dir / "d.xyz.reason.txt").write_text("reason: unreadable\n")
    back = return_orphans(ws)
    assert sorted(p.name for p in back) == ["c.xyz", "d.xyz"]
    assert all(p.parent == ws.inbox_dir for p in back)
    assert not (ws.quarantine_dir / "d.xyz.reason.txt").exists()
    again = ingest_files(ws, back)
    assert sorted((r["scan_id"], r["status"]) for r in again) == [("c", "ok"), ("d", "quarantined")]
    scans = tables.read_table(ws.table_path("scans"), tables.SCANS)
    assert sorted(scans.scan_id) == ["a", "b", "c", "d"] and return_orphans(ws) == []
