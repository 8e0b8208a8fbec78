"""`bliss check WORKSPACE [--repair]`: are the workspace's tables readable and consistent with its files, and
bring back what the files allow.

What each table holds and where it comes back from is `tables.RECOVERY`. The one table that cannot be
recomputed is `registrations` (manual registrations and the accepted ones); so that it stays recoverable, every
completed round leaves a snapshot of it (and of `scans`) beside its models: rounds/NNN/registrations.parquet and
rounds/NNN/scans.parquet (`workspace_repair.snapshot_round`).

A check reads every table and compares it with the files: scans/ and quarantine/ against `scans`, each completed
round (rounds/NNN/round.json marked complete) against its `rounds` row, its scores and candidates, and its
accepted count against the `registrations` rows of that round. A repair moves a damaged table file aside
(`tables/<name>.parquet.damaged-<UTC time>`, never deleted), rebuilds the table from the files (rows that are
still readable are kept) and reports, table by table, what it did and what it could not bring back.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from datetime import datetime, timezone

import pandas as pd

from . import tables
from .errors import BlissError
from .workspace import Workspace
from .workspace_repair import REBUILD, candidate_files, complete_rounds, manual_needed, stored_files

ORDER = ("scans", "scores", "registrations", "candidates", "rounds", "evaluations")


@dataclass
class TableCheck:
    """The state of one table: 'ok', 'missing', 'damaged' (unreadable) or 'inconsistent' (readable, but rows
    that the files say should be there are not); what a repair did; what it could not bring back."""

    name: str
    state: str = "ok"
    detail: str = ""
    repaired: str = ""
    lost: list[str] = field(default_factory=list)

    def lines(self) -> list[str]:
        what, recomputable, _ = tables.RECOVERY[self.name]
        head = f"{self.name:14s} {self.state}" + (f": {self.detail}" if self.detail else "")
        out = [head]
        if self.state != "ok":
            out.append(f"{'':14s} holds {what}; " + ("can be rebuilt from the files" if recomputable
                                                       else "cannot be recomputed"))
        if self.repaired:
            out.append(f"{'':14s} repaired: {self.repaired}")
        out += [f"{'':14s} LOST: {item}" for item in self.lost]
        return out


@dataclass
class CheckReport:
    workspace: Path
    checks: dict[str, TableCheck]
    repair: bool
    notes: list[str] = field(default_factory=list)

    @property
    def problems(self) -> list[TableCheck]:
        return [c for c in self.checks.values() if c.state != "ok" and not c.repaired]

    @property
    def lost(self) -> list[str]:
        return [f"{c.name}: {item}" for c in self.checks.values() for item in c.lost]

    @property
    def healthy(self) -> bool:
        """Nothing left to repair and nothing lost."""
        return not self.problems and not self.lost

    def lines(self) -> list[str]:
        out = [f"workspace {self.workspace}"]
        for name in ORDER:
            out += self.checks[name].lines()
        out += [f"note: {n}" for n in self.notes]
        if self.healthy:
            out.append("all tables ok" + (" after the repair" if any(c.repaired for c in self.checks.values()) else ""))
        elif self.problems and not self.repair:
            out.append(f"{len(self.problems)} table(s) need a repair: run `bliss check {self.workspace} --repair`")
        elif self.lost:
            out.append(f"{len(self.lost)} item(s) could not be brought back from the files: restore them from a "
                       "backup of the workspace")
        return out


def check_workspace(root, repair: bool = False, now: datetime | None = None) -> CheckReport:
    """Check every table of the workspace at `root` (and rebuild what the files allow with `repair`)."""
    ws = Workspace.open(root)
    now = now or datetime.now(timezone.utc)
    report = CheckReport(ws.root, {name: TableCheck(name) for name in ORDER}, repair)
    frames: dict[str, pd.DataFrame | None] = {}
    for name in ORDER:
        frames[name] = _probe(ws, name, report.checks[name])
    complete = complete_rounds(ws)
    _check_consistency(ws, frames, complete, report)
    if not repair:
        return report
    for name in ORDER:
        check = report.checks[name]
        if check.state == "ok":
            continue
        if check.state == "damaged":
            aside = ws.table_path(name).with_name(f"{name}.parquet.damaged-{now.strftime('%Y%m%dT%H%M%SZ')}")
            os.replace(ws.table_path(name), aside)
            check.repaired = f"damaged file kept as {aside.relative_to(ws.root)}; "
        rebuild = REBUILD[name]
        rows, done, lost = rebuild(ws, frames, complete)
        if rows is not None:
            tables.write_table(_schema(name), rows, ws.table_path(name))
            frames[name] = tables.read_table(ws.table_path(name), _schema(name))
        check.repaired += done
        check.lost += lost
    return report


def _schema(name: str):
    return tables.schema_for(name)


def _probe(ws: Workspace, name: str, check: TableCheck) -> pd.DataFrame | None:
    path = ws.table_path(name)
    if not path.exists():
        check.state, check.detail = "missing", f"no {path.relative_to(ws.root)}"
        return None
    try:
        return tables.read_table(path, _schema(name))
    except BlissError as exc:
        check.state, check.detail = "damaged", str(exc).split("; it holds")[0]
        return None


def _check_consistency(ws, frames, complete, report) -> None:
    """Readable (or missing) tables against the files: a missing table is fine when nothing needs it yet."""
    checks = report.checks
    files = stored_files(ws)
    scans = frames["scans"]
    if checks["scans"].state == "missing" and not files:
        checks["scans"].state, checks["scans"].detail = "ok", "no scans yet"
    elif scans is not None:
        recorded = set(scans["path"])
        unrecorded = [p.relative_to(ws.root).as_posix() for p, _ in files
                      if p.relative_to(ws.root).as_posix() not in recorded]
        gone = [p for p in scans["path"] if not (ws.root / p).is_file()]
        if gone:
            checks["scans"].state = "inconsistent"
            checks["scans"].detail = f"{len(gone)} row(s) whose file is missing, e.g. {gone[:3]}"
        if unrecorded:
            report.notes.append(f"{len(unrecorded)} stored file(s) without a scans row (an interrupted ingest): the "
                                f"next `bliss inbox` puts them back in the inbox, e.g. {unrecorded[:3]}")
    if not complete:
        for name in ("scores", "candidates", "rounds", "evaluations"):
            if checks[name].state == "missing":
                checks[name].state, checks[name].detail = "ok", "no completed round yet"
    else:
        for name in ("scores", "candidates", "rounds"):
            df = frames[name]
            if df is None:
                continue
            absent = sorted(set(complete) - set(int(r) for r in df["round"]))
            if name in ("scores", "candidates"):  # a round that registered nothing has no rows: its files tell
                absent = [r for r in absent if candidate_files(ws, r, complete[r])]
            if absent:
                checks[name].state = "inconsistent"
                checks[name].detail = f"no rows of completed round(s) {absent}"
        if checks["evaluations"].state == "missing":
            checks["evaluations"].state = "ok"
            checks["evaluations"].detail = "absent (recomputed by `bliss evaluate`)"
    regs = frames["registrations"]
    needed = manual_needed(ws, scans)
    if regs is None:
        if checks["registrations"].state == "missing" and not complete and not needed:
            checks["registrations"].state, checks["registrations"].detail = "ok", "no registrations yet"
        return
    short = []
    for number, info in complete.items():
        have = int(((regs["source"] == "bliss") & (regs["round"] == number)).sum())
        if have < int(info.get("n_accepted", 0)):
            short.append(f"round {number}: {have} of {info['n_accepted']} accepted")
    manual = set(regs.loc[regs["source"] == "manual", "scan_id"])
    no_manual = sorted(needed - manual)
    if no_manual:
        short.append(f"{len(no_manual)} scan(s) of the registered splits without their manual registration")
    if short:
        checks["registrations"].state, checks["registrations"].detail = "inconsistent", "; ".join(short)
