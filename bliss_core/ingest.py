"""Scan ingest: validating scan files and bringing them into a workspace, and their scan ids.

Ingest never deletes a user file: each file ends up either in scans/ or in quarantine/ (or stays
where it was, with move=False), and every file that entered the workspace has a row in the
`scans` table. Files are keyed by content (sha256): the same bytes are never processed twice.
The folders are those of `bliss_core.workspace`.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import os
import re
import shutil
import stat
import unicodedata
from datetime import datetime, timezone
from pathlib import Path
from typing import Iterable

from . import tables
from .errors import ConfigError, ScanError, WorkspaceError
from .scan_io import DEFAULT_MIN_POINTS, check_options, sha256_file
from .workspace import Workspace, _scan_row, read_workspace_scan

MAX_NAME_LENGTH = 64
_RESERVED = {"con", "prn", "aux", "nul", *(f"com{i}" for i in range(10)), *(f"lpt{i}" for i in range(10))}


def sanitize_name(name: str, max_length: int = MAX_NAME_LENGTH) -> str:
    """A safe scan id from any name: ascii letters, digits, '-' and '_' only, 1..max_length chars.

    Accents are folded ('é' -> 'e'), every other run of characters becomes '_', leading and
    trailing '_'/'-' are dropped; an empty result becomes 'scan'. A name longer than max_length
    keeps its start plus 8 hex of its sha1, so long names stay distinct.
    """
    text = unicodedata.normalize("NFKD", str(name)).encode("ascii", "ignore").decode()
    safe = re.sub(r"[^A-Za-z0-9_-]+", "_", text).strip("_-") or "scan"
    if safe.lower() in _RESERVED:  # Windows device names
        safe = f"scan_{safe}"
    if len(safe) > max_length:
        digest = hashlib.sha1(str(name).encode("utf-8", "surrogatepass")).hexdigest()[:8]
        safe = f"{safe[: max_length - 9].rstrip('_-')}-{digest}"
    return safe


def return_orphans(ws: Workspace) -> list[Path]:
    """Move files of scans/ and quarantine/ that have no `scans` row back to the inbox (an ingest killed
    between moving a file and recording it leaves one), so the next ingest records them; returns their new
    paths. Call it holding the lock of ingest_files (tables.file_lock(ws.root / 'ingest'))."""
    known = set(tables.read_table(ws.table_path("scans"), tables.SCANS)["path"])
    back = []
    for folder in (ws.scans_dir, ws.quarantine_dir):
        if not folder.is_dir():
            continue
        for p in sorted(folder.iterdir()):
            if (not p.is_file() or p.name.startswith(".") or p.name.endswith(".reason.txt")
                    or p.relative_to(ws.root).as_posix() in known):
                continue
            dest = ws.inbox_dir / p.name
            if dest.exists():
                continue  # a file of that name waits in the inbox: left for a person to sort out
            ws.inbox_dir.mkdir(exist_ok=True)
            os.replace(p, dest)
            Path(f"{p}.reason.txt").unlink(missing_ok=True)  # our own note, rewritten on ingest
            back.append(dest)
    return back


def ingest_files(
    ws: Workspace,
    paths: Iterable,
    *,
    split: str = "unregistered",
    units: str | None = None,
    up_axis: str | None = None,
    move: bool = True,
    now: datetime | None = None,
    min_points: int = DEFAULT_MIN_POINTS,
) -> list[dict]:
    """Validate scan files and bring them into the workspace, one `scans` row per file.

    Each file is hashed; content already in `scans` is a duplicate: with move=True it goes to
    quarantine/ (reason "duplicate"), with move=False it is skipped. Otherwise it is read with
    `read_workspace_scan(units, up_axis, min_points)`: valid files go to scans/, rejected ones to
    quarantine/ with a `.reason.txt`. move=False copies and leaves the original in place.
    Missing paths and files already inside scans/ or quarantine/ are skipped.

    Returns one record per path: scan_id, status ("ok", "quarantined", "skipped"), reason,
    message, path (stored file relative to the workspace root; '' when skipped), source, sha256.
    """
    if not split or not isinstance(split, str):
        raise ConfigError(f"split must be a non-empty string, got {split!r}")
    check_options(units, up_axis)  # before any file moves
    now = _utc(now)
    table = ws.table_path("scans")
    records = []
    with tables.file_lock(ws.root / "ingest"):  # one ingest at a time per workspace
        scans = tables.read_table(table, tables.SCANS)
        by_sha = {r["sha256"]: r for r in scans.to_dict("records")}
        taken = _taken_ids(ws, scans["scan_id"])
        for src in map(Path, paths):
            skip = _skip_reason(ws, src)
            if skip:
                records.append(_record("", "skipped", skip[0], f"{src}: {skip[1]}", "", src, ""))
                continue
            try:
                sha = sha256_file(src)
            except OSError as exc:  # e.g. permission denied: this file is skipped, the batch goes on
                records.append(_record("", "skipped", "unreadable", f"{src}: cannot read it ({exc.strerror or exc}); "
                                       "give the pipeline's user read permission and ingest it again "
                                       "(it was left where it is)", "", src, ""))
                continue
            row = dict(sha256=sha, n_points=0, units=units or "", up_axis=up_axis or "",
                       split=split, ingested_at=now, source_name=src.name, reason="")
            if sha in by_sha:
                old = by_sha[sha]
                message = (f"scan {src}: same content (sha256 {sha[:12]}) as scan {old['scan_id']!r} "
                           f"({old['status']}, {old['path']}); not processed again")
                if not move:
                    records.append(_record(old["scan_id"], "skipped", "duplicate", message, old["path"], src, sha))
                    continue
                row.update(status="quarantined", reason="duplicate")
            else:
                try:
                    # plausible for the workspace's template; a body: one person, upright
                    scan = read_workspace_scan(ws, src, units, up_axis, min_points=min_points)
                    row.update(status="ok", n_points=scan.n_points, units=scan.units, up_axis=scan.up_axis)
                    message = f"{scan.n_points} points, units {scan.units}, {scan.up_axis} up"
                except ScanError as exc:
                    row.update(status="quarantined", reason=exc.reason)
                    message = str(exc)
            scan_id = _unique_id(sanitize_name(src.stem), sha, taken)
            folder = ws.scans_dir if row["status"] == "ok" else ws.quarantine_dir
            dest = folder / f"{scan_id}{_safe_ext(src)}"
            try:
                _transfer(src, dest, move)
            except OSError as exc:  # the source vanished or cannot be moved/copied: skipped, the batch goes on
                records.append(_record("", "skipped", "unreadable", f"{src}: cannot {'move' if move else 'copy'} it "
                                       f"into {folder.name}/ ({exc.strerror or exc}); check its permissions and "
                                       "ingest it again", "", src, sha))
                continue
            if row["status"] != "ok":
                _write_reason(dest, row["reason"], message, src, sha, now)
            row.update(scan_id=scan_id, path=dest.relative_to(ws.root).as_posix())
            tables.upsert_rows(table, tables.SCANS, [row])  # one row at a time: a crash loses nothing
            by_sha[sha] = row
            taken.add(scan_id.lower())
            records.append(_record(scan_id, row["status"], row["reason"], message, row["path"], src, sha))
    return records


def reingest_quarantined(
    ws: Workspace,
    scan_id: str,
    *,
    units: str | None = None,
    up_axis: str | None = None,
    min_points: int = DEFAULT_MIN_POINTS,
    now: datetime | None = None,
) -> dict:
    """Validate a quarantined scan again with other options (e.g. explicit units) and, if it now
    passes, move it to scans/. Returns a record like `ingest_files`."""
    check_options(units, up_axis)
    table = ws.table_path("scans")
    with tables.file_lock(ws.root / "ingest"):
        row = _scan_row(ws, scan_id)
        if row["status"] != "quarantined" or row["reason"] == "duplicate":
            raise ConfigError(f"scan {scan_id!r} is {row['status']} ({row['reason'] or 'no reason'}); nothing to retry")
        src = ws.root / row["path"]
        now = _utc(now)
        try:
            scan = read_workspace_scan(ws, src, units, up_axis, min_points=min_points, check_subject=False)
        except ScanError as exc:
            _write_reason(src, exc.reason, str(exc), src, row["sha256"], now)
            row.update(reason=exc.reason, units=units or "", up_axis=up_axis or "")
            tables.upsert_rows(table, tables.SCANS, [row])
            return _record(scan_id, "quarantined", exc.reason, str(exc), row["path"], src, row["sha256"])
        dest = ws.scans_dir / src.name
        _transfer(src, dest, move=True)
        Path(f"{src}.reason.txt").unlink(missing_ok=True)  # our own note, not a user file
        row.update(status="ok", reason="", n_points=scan.n_points, units=scan.units, up_axis=scan.up_axis,
                   path=dest.relative_to(ws.root).as_posix(), ingested_at=now)
        tables.upsert_rows(table, tables.SCANS, [row])
        message = f"{scan.n_points} points, units {scan.units}, {scan.up_axis} up"
        return _record(scan_id, "ok", "", message, row["path"], src, row["sha256"])


# ---------------------------------------------------------------- helpers


def _utc(now: datetime | None) -> datetime:
    if now is None:
        return datetime.now(timezone.utc)
    return now.replace(tzinfo=timezone.utc) if now.tzinfo is None else now.astimezone(timezone.utc)


def _record(scan_id, status, reason, message, path, source, sha) -> dict:
    return dict(scan_id=scan_id, status=status, reason=reason, message=message, path=path,
                source=str(source), sha256=sha)


def _skip_reason(ws: Workspace, src: Path) -> tuple[str, str] | None:
    if src.is_symlink():
        target = src.resolve()
        if not target.is_relative_to(src.parent.resolve()):
            return "symlink", (f"a symbolic link to {target}, outside its folder {src.parent}; links are not "
                               "followed out of the source folder: ingest the file itself from where it is")
    if not src.is_file():
        return "missing", "not found or not a regular file; check the path"
    resolved = src.resolve()
    for folder in (ws.scans_dir, ws.quarantine_dir):
        if resolved.is_relative_to(folder.resolve()):
            return "inside_workspace", f"already stored in {folder.name}/ of the workspace; ingest files from elsewhere"
    return None


def _taken_ids(ws: Workspace, ids: Iterable[str]) -> set[str]:
    # ids compared in lower case (case-insensitive filesystems); ids are dot-free, so a stored
    # file's id is its name up to the first dot
    taken = {i.lower() for i in ids}
    for folder in (ws.scans_dir, ws.quarantine_dir):
        if folder.is_dir():
            taken.update(p.name.split(".", 1)[0].lower() for p in folder.iterdir())
    return taken


def _unique_id(base: str, sha: str, taken: set[str]) -> str:
    if base.lower() not in taken:
        return base
    candidate = f"{base}-{sha[:8]}"
    n = 2
    while candidate.lower() in taken:
        candidate = f"{base}-{sha[:8]}-{n}"
        n += 1
    return candidate


def _safe_ext(src: Path) -> str:
    ext = src.suffix.lower()
    return ext if re.fullmatch(r"\.[a-z0-9]{1,10}", ext) else ""


def _transfer(src: Path, dest: Path, move: bool) -> None:
    """Move (or copy) src to dest atomically; never overwrites. A copy keeps the source's permission bits
    (without execute bits, within the process umask: never wider than the source). A symbolic link (one
    `_skip_reason` let through: its target is in the same folder) is never moved itself: its target's bytes
    are copied, and with move=True the link is then removed (the target stays)."""
    if dest.exists():
        raise WorkspaceError(f"refusing to overwrite {dest} with {src}; the workspace is inconsistent, check it")
    dest.parent.mkdir(parents=True, exist_ok=True)
    if move and not src.is_symlink():
        try:
            os.replace(src, dest)
            tables.fsync_dir(dest.parent)
            return
        except OSError as exc:
            if exc.errno != errno.EXDEV:  # across filesystems: copy, then unlink the source
                raise
    with open(src, "rb") as fin:
        st = os.fstat(fin.fileno())
        with tables.atomic_open(dest, mode=stat.S_IMODE(st.st_mode) & 0o666 & ~_umask()) as fout:
            shutil.copyfileobj(fin, fout, 1 << 20)
    os.utime(dest, ns=(st.st_atime_ns, st.st_mtime_ns))
    if move:
        src.unlink()


def _umask() -> int:
    """The process umask, read without changing it (from /proc; 0o022 where that is not available)."""
    with contextlib.suppress(OSError, ValueError):
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    return 0o022


def _write_reason(dest: Path, reason: str, message: str, src: Path, sha: str, now: datetime) -> None:
    text = (f"reason: {reason}\nmessage: {message}\nsource: {src}\nsha256: {sha}\n"
            f"quarantined_at: {now.isoformat()}\n")
    with tables.atomic_open(Path(f"{dest}.reason.txt")) as f:
        f.write(text.encode("utf-8", "replace"))
