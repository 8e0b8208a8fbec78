"""`register`: register scan files with a trained round's model, outside of any round (DESIGN.md section 4).

For each scan file (any supported type and units) it writes OUT/<stem>.canonical.ply and OUT/<stem>.posed.ply
(template topology and vertex order; the posed one overlays the scan in the scan's own frame, in metres) and
one table OUT/registrations.parquet with a row per scan: betas, pose, Chamfer, status and the reason for a
scan it could not register. The workspace is only read.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

from prefect import flow, unmapped
from prefect.artifacts import create_table_artifact
from prefect.logging import get_run_logger
from prefect.task_runners import ThreadPoolTaskRunner

from bliss_core import tables
from bliss_core.errors import ConfigError
from bliss_core.round_store import stored_model
from bliss_core.tables import REGISTER_OUTPUT
from bliss_core.workspace import Workspace
from bliss_core.scan_io import check_options
from flows._runtime import artifact_key, cpu_count, latest_round, plain
from tasks import register_file


def output_stems(paths) -> list[str]:
    """<file stem> per scan; a stem given twice gets '-<8 hex of its path's sha1>' so no output is overwritten."""
    stems, seen = [], set()
    for p in map(Path, paths):
        stem = p.stem
        if stem.lower() in seen:
            stem = f"{stem}-{hashlib.sha1(str(p.resolve()).encode()).hexdigest()[:8]}"
        seen.add(stem.lower())
        stems.append(stem)
    return stems


@flow(name="register", task_runner=ThreadPoolTaskRunner(max_workers=cpu_count()))
def register_scans(workspace: str, scans: list[str], out: str, round: int | None = None,
                   units: str | None = None, up_axis: str | None = None) -> dict:
    """Register `scans` with round `round`'s model (default: the latest completed round); see the module doc.
    Returns {"table": path, "round": n, "n_ok": ..., "n_failed": ...}."""
    log = get_run_logger()
    if not scans:
        raise ConfigError("no scan files given; pass one or more scan files to register")
    check_options(units, up_axis)
    ws = Workspace.open(workspace)
    number = latest_round(ws, round)
    version = stored_model(ws, number)["model_version"]
    out_dir = Path(out)
    if out_dir.exists() and not out_dir.is_dir():
        raise ConfigError(f"the output folder {out_dir} is a file; give a folder (it is created when missing)")
    out_dir.mkdir(parents=True, exist_ok=True)
    stems = output_stems(scans)
    log.info(f"registering {len(scans)} scan(s) with the model of round {number} ({version}) into {out_dir}")
    futures = register_file.map(unmapped(str(ws.root)), unmapped(number), [str(s) for s in scans],
                                unmapped(str(out_dir)), stems, unmapped(units), unmapped(up_axis))
    rows = [f.result() for f in futures]
    table = tables.write_table(REGISTER_OUTPUT, rows, out_dir / "registrations.parquet")
    ok = [r for r in rows if r["status"] == "ok"]
    fit_failed = [r for r in rows if r["status"] == "fit_failed"]
    for r in rows:
        if r["status"] == "ok":
            log.info(f"{r['scan']}: registered, Chamfer {r['chamfer_mm']:.1f} mm -> {r['posed_path']}")
        elif r["status"] == "fit_failed":
            log.warning(f"{r['scan']}: NOT registered, the fit failed (fit Chamfer {r['fit_chamfer_mm']:.1f} mm): "
                        f"{r['message']}; its meshes are in {out_dir} for a look")
        else:
            log.warning(f"{r['scan']}: not registered ({r['reason']}): {r['message']}")
    create_table_artifact(
        table=[plain({k: r[k] for k in ("scan", "status", "reason", "chamfer_mm", "fit_chamfer_mm", "posed_path")})
               for r in rows],
        key=artifact_key(ws, "register"), description=f"scans registered with round {number} of {ws.root}")
    return dict(table=str(table), round=number, model_version=version, n_ok=len(ok), n_fit_failed=len(fit_failed),
                n_failed=len(rows) - len(ok) - len(fit_failed))
