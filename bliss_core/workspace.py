"""The workspace folder contract: the folder, its marker, the inbox and the stored scans.

A workspace is one folder:

    workspace.json   format marker and version, and the template the workspace registers to ("template";
                     absent in workspaces made before there was a choice: the default anny-7k)
    inbox/           new scan files waiting for ingest
    scans/           accepted scan files, `<scan_id><ext>`
    quarantine/      rejected files, `<scan_id><ext>` + `<scan_id><ext>.reason.txt`
    truth/           ground truth (synthetic collections only)
    tables/          Parquet tables (`<name>.parquet`, schemas in bliss_core.tables)
    rounds/          models and artefacts per round
    reports/         evaluation reports and figures

Files come in through `bliss_core.ingest`, which keeps every file that entered the workspace in scans/ or
quarantine/ with a row in the `scans` table; `load_scan` reads a stored scan back.
"""

from __future__ import annotations

import json
import re
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

from . import tables
from .errors import ConfigError, ScanError, WorkspaceError
from .locks import round_lock, workspace_lock  # noqa: F401 - part of this module's interface
from .scan_io import Scan, read_scan, sha256_file
from .template import DEFAULT_TEMPLATE

FORMAT_VERSION = 1
MARKER = "workspace.json"
CREATE_HINT = "run `bliss synth {root}` to generate a synthetic collection there, or `bliss init {root}` to create an empty one"
_PARTIAL_SUFFIXES = (".part", ".partial", ".tmp", ".crdownload")


@dataclass(frozen=True)
class Workspace:
    """Paths of one workspace folder (no I/O; use `create` or `open` to check or make it)."""

    root: Path

    def __post_init__(self):
        object.__setattr__(self, "root", Path(self.root))

    @property
    def inbox_dir(self) -> Path:
        return self.root / "inbox"

    @property
    def scans_dir(self) -> Path:
        return self.root / "scans"

    @property
    def quarantine_dir(self) -> Path:
        return self.root / "quarantine"

    @property
    def truth_dir(self) -> Path:
        return self.root / "truth"

    @property
    def tables_dir(self) -> Path:
        return self.root / "tables"

    @property
    def rounds_dir(self) -> Path:
        return self.root / "rounds"

    @property
    def reports_dir(self) -> Path:
        return self.root / "reports"

    @property
    def dirs(self) -> tuple[Path, ...]:
        return (self.inbox_dir, self.scans_dir, self.quarantine_dir, self.truth_dir,
                self.tables_dir, self.rounds_dir, self.reports_dir)

    def table_path(self, name: str) -> Path:
        """tables/<name>.parquet; `name` is a plain identifier such as 'scans'."""
        if not re.fullmatch(r"[a-z][a-z0-9_]*", name or ""):
            raise ConfigError(f"table name must be a lowercase identifier, got {name!r}")
        return self.tables_dir / f"{name}.parquet"

    @classmethod
    def create(cls, root, template: str | None = None) -> "Workspace":
        """Make (or complete) a workspace at `root`; idempotent. Returns it.

        template: the name of the template its scans are registered to (a new workspace records it in
        workspace.json; default anny-7k). An existing workspace must already use that template."""
        ws = cls(root)
        if ws.root.exists() and not ws.root.is_dir():
            raise WorkspaceError(f"cannot create a workspace at {ws.root}: it is a file; choose a folder")
        if template is not None and (not isinstance(template, str) or not template):
            raise ConfigError(f"template must be a template name such as {DEFAULT_TEMPLATE!r}, got {template!r}")
        ws.root.mkdir(parents=True, exist_ok=True)
        marker = ws.root / MARKER
        if marker.exists():
            _check_marker(marker)
            if template is not None:
                check_workspace_template(ws, template, what=f"template {template!r}")
        else:
            info = {"format": "bliss-workspace", "version": FORMAT_VERSION,
                    "created_at": datetime.now(timezone.utc).isoformat(), "template": template or DEFAULT_TEMPLATE}
            with tables.atomic_open(marker) as f:
                f.write((json.dumps(info, indent=2) + "\n").encode())
        for d in ws.dirs:
            d.mkdir(exist_ok=True)
        return ws

    @classmethod
    def open(cls, root) -> "Workspace":
        """Open an existing workspace; raises WorkspaceError if `root` is not one."""
        ws = cls(root)
        marker = ws.root / MARKER
        if not marker.is_file():
            raise WorkspaceError(
                f"{ws.root} is not a BLiSS workspace (no {MARKER}); " + CREATE_HINT.format(root=ws.root)
            )
        _check_marker(marker)
        for d in ws.dirs:  # a copied workspace may have lost its empty folders
            d.mkdir(exist_ok=True)
        return ws


def _check_marker(marker: Path) -> None:
    try:
        info = json.loads(marker.read_text())
        version = int(info["version"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise WorkspaceError(f"workspace marker {marker} is unreadable ({exc}); restore it or recreate the workspace") from None
    if info.get("format") != "bliss-workspace":
        raise WorkspaceError(f"{marker} is not a BLiSS workspace marker; choose another folder")
    if version > FORMAT_VERSION:
        raise WorkspaceError(
            f"workspace {marker.parent} has format version {version}, newer than this bliss "
            f"({FORMAT_VERSION}); upgrade bliss"
        )


def workspace_template(ws: Workspace) -> str:
    """Name of the template the workspace registers to (workspace.json "template"; anny-7k without it)."""
    marker = ws.root / MARKER
    _check_marker(marker)
    name = json.loads(marker.read_text()).get("template", DEFAULT_TEMPLATE)
    if not isinstance(name, str) or not name:
        raise WorkspaceError(f"workspace marker {marker}: \"template\" must be a template name such as "
                             f"{DEFAULT_TEMPLATE!r}, got {name!r}; correct it (or remove it for {DEFAULT_TEMPLATE})")
    return name


def read_workspace_scan(ws: Workspace, path, units: str | None = None, up_axis: str | None = None, *,
                        min_points: int, check_subject: bool = True) -> Scan:
    """`read_scan` of a file for this workspace: the height must be plausible for its template's subject (a
    body or a head, `template_profile`), whose profile also says whether an up axis not given is detected (a
    body) or z (a head); with `check_subject`, a body must also be one person standing upright
    (`plausibility.check_standing_body`)."""
    from .plausibility import check_standing_body
    from .template_profile import profile_of

    profile = profile_of(workspace_template(ws))
    if up_axis is None and not profile.detect_up_axis:
        up_axis = "z"
    scan = read_scan(path, units, up_axis, min_points=min_points, height_range_m=profile.scan_height_range_m)
    if check_subject and profile.check_standing:
        check_standing_body(scan.points, path)
    return scan


def check_workspace_template(ws: Workspace, name: str, *, what: str, todo: str | None = None) -> None:
    """Raise WorkspaceError unless `name` is the workspace's template. what: the thing that carries `name`
    (a template file, a registration); todo: what to do instead (default: use the workspace's template or
    another workspace)."""
    expected = workspace_template(ws)
    if name != expected:
        raise WorkspaceError(
            f"{what} is for template {name!r}, but workspace {ws.root} registers to {expected!r} "
            f"({ws.root / MARKER}); " + (todo or f"use {expected!r} here, or a workspace of its own for {name!r} "
                                                  f"(`bliss init DIR --template {name}`)"))


def inbox_files(ws: Workspace) -> list[Path]:
    """Files waiting in the inbox, sorted; hidden files and partial uploads (.part, .tmp...) are
    left alone, so uploaders should write under such a name and rename when done."""
    if not ws.inbox_dir.is_dir():
        return []
    return sorted(
        p for p in ws.inbox_dir.iterdir()
        if p.is_file() and not p.name.startswith(".") and not p.name.lower().endswith(_PARTIAL_SUFFIXES)
    )


def ready_inbox_files(ws: Workspace, settle_seconds: float, now: float | None = None) -> tuple[list[Path], list[Path]]:
    """(ready, waiting): inbox files that are complete, and those still being written.

    A file is complete when it has no partial suffix (.part, .tmp...: an uploader that renames its file
    when done is picked up at once) and was last modified at least `settle_seconds` ago (an uploader that
    writes in place is picked up once it has been quiet that long). `now`: a time.time() value.
    """
    if settle_seconds < 0:
        raise ConfigError(f"settle_seconds must be >= 0, got {settle_seconds}")
    now = time.time() if now is None else now
    ready, waiting = [], []
    for p in inbox_files(ws):
        try:
            age = now - p.stat().st_mtime
        except FileNotFoundError:  # moved away meanwhile
            continue
        (ready if age >= settle_seconds else waiting).append(p)
    if ws.inbox_dir.is_dir():
        waiting += sorted(p for p in ws.inbox_dir.iterdir()
                          if p.is_file() and p.name.lower().endswith(_PARTIAL_SUFFIXES))
    return ready, waiting


def load_scan(ws: Workspace, scan_id: str, *, min_points: int = 1) -> Scan:
    """The stored scan `scan_id`, read with the units and up axis recorded at ingest."""
    row = _scan_row(ws, scan_id)
    if row["status"] != "ok":
        raise ScanError(
            f"scan {scan_id!r} is quarantined ({row['reason']}); see {ws.root / row['path']}.reason.txt",
            reason=row["reason"], path=ws.root / row["path"],
        )
    path = ws.root / row["path"]
    if not path.is_file():
        raise WorkspaceError(f"scan file {path} of {scan_id!r} is missing; restore it or re-ingest the scan")
    changed = WorkspaceError(f"scan file {path} changed since it was ingested (sha256 differs); "
                             "restore it or re-ingest it")
    try:
        scan = read_workspace_scan(ws, path, row["units"] or None, row["up_axis"] or None, min_points=min_points,
                                   check_subject=False)
    except ScanError:
        if sha256_file(path) != row["sha256"]:
            raise changed from None
        raise
    if scan.sha256 != row["sha256"]:
        raise changed
    return scan


def _scan_row(ws: Workspace, scan_id: str) -> dict:
    scans = tables.read_table(ws.table_path("scans"), tables.SCANS)
    rows = scans[scans["scan_id"] == scan_id].to_dict("records")
    if not rows:
        raise WorkspaceError(f"no scan {scan_id!r} in workspace {ws.root}; ingest it first")
    return rows[0]
