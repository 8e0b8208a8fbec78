"""Per-scan tasks of a BLiSS round: training pairs of f, register (g + f + pose), score (Chamfer), prune
(threshold), evaluate (against ground truth), and registering a scan file outside of a round.

Each task takes ids and paths and returns a small record; arrays go to per-scan .npz files under
rounds/<n>/ and rows to the workspace tables. A result already stored under the same key (scan sha256 and
the round's model version, which covers its shape space, deformation model and settings) is reused.
A scan whose data makes it fail (a BlissError: too few points, unusable fit...) comes back as a record with
status "failed" and its reason; anything else is a crash of the task.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
from prefect import task
from prefect.cache_policies import NO_CACHE

from bliss_core import tables
from bliss_core.errors import BlissError
from bliss_core.registration import (EVALUATIONS, accept, deform_pair, evaluate_registration, load_candidate,
                                     register_points, save_npz, score_registration, sha256_arrays, worker_threads,
                                     write_mesh_ply)
from bliss_core.workspace import load_scan
from tasks._common import (fit_model_of, logger, model_info, open_workspace, read, round_config, round_model_of,
                           round_paths)

_NO_CACHE = dict(cache_policy=NO_CACHE, persist_result=False)  # the workspace tables are the record


def _failed(scan_id: str, exc: BaseException, what: str) -> dict:
    reason = getattr(exc, "reason", type(exc).__name__)
    logger().warning(f"scan {scan_id}: could not {what} ({reason}): {exc}")
    return dict(scan_id=scan_id, status="failed", reason=str(reason), message=str(exc))


def _sha256_of(ws, scan_id: str) -> str:
    scans = read(ws, "scans")
    rows = scans.loc[scans["scan_id"] == scan_id, "sha256"]
    return str(rows.iloc[0]) if len(rows) else ""


@task(name="prepare_pair", task_run_name="prepare-pair-{scan_id}", **_NO_CACHE)
def prepare_pair(workspace: str, number: int, scan_id: str) -> dict:
    """A training pair of f for a registered_deform scan S_X: X0 = g(S_X).x0 with this round's shape space,
    the scan un-posed with the fitted pose, the fitted pose, and the target X (its manual registration), saved
    as rounds/<n>/pairs/<scan_id>.npz."""
    t0 = time.perf_counter()
    ws = open_workspace(workspace)
    cfg = round_config(ws, number)
    fit_model, pca_version = fit_model_of(ws, number)
    path = round_paths(ws, number).pair(scan_id)
    sha = _sha256_of(ws, scan_id)
    fit_key = sha256_arrays(np.frombuffer(repr(sorted(cfg.to_dict()["fit"].items())).encode(), np.uint8))
    expect = dict(scan_id=scan_id, scan_sha256=sha, pca_version=pca_version, fit=fit_key, pair_format=2)
    found = load_candidate(path, expect)
    if found is not None:
        meta = found[0]
        return dict(scan_id=scan_id, status="ok", path=str(path), key=meta["key"],
                    fit_chamfer_mm=meta["fit_chamfer_mm"], reused=True, seconds=time.perf_counter() - t0)
    regs = read(ws, "registrations")
    manual = regs[(regs["scan_id"] == scan_id) & (regs["source"] == "manual")]
    if manual.empty:
        return _failed(scan_id, BlissError("no manual registration"), "prepare a training pair")
    target = tables.list_to_verts(manual["verts"].iloc[0])
    try:
        scan = load_scan(ws, scan_id)
        with worker_threads(cfg.torch_threads):
            x0, canonical, fit = deform_pair(fit_model, scan.points)
    except BlissError as exc:
        return _failed(scan_id, exc, "prepare a training pair")
    pose = np.asarray(fit.pose, dtype=np.float64)
    key = sha256_arrays(x0.astype(np.float32), canonical.astype(np.float32), target, pose)
    meta = dict(expect, key=key, fit_chamfer_mm=fit.fit_chamfer_mm, converged=fit.converged)
    save_npz(path, meta, x0=x0, scan_canonical=canonical.astype(np.float32), target=target, pose=pose)
    return dict(scan_id=scan_id, status="ok", path=str(path), key=key, fit_chamfer_mm=fit.fit_chamfer_mm,
                reused=False, seconds=time.perf_counter() - t0)


@task(name="register_scan", task_run_name="register-{scan_id}", **_NO_CACHE)
def register_scan(workspace: str, number: int, scan_id: str) -> dict:
    """Register an unregistered scan with the round's model: g (pose + shape), f (X' from X0), X' posed.
    Saves X', X0, the posed X', pose and betas as rounds/<n>/candidates/<scan_id>.npz."""
    t0 = time.perf_counter()
    ws = open_workspace(workspace)
    version = model_info(ws, number)["model_version"]
    path = round_paths(ws, number).candidate(scan_id)
    sha = _sha256_of(ws, scan_id)
    found = load_candidate(path, dict(scan_id=scan_id, scan_sha256=sha, model_version=version))
    if found is not None:
        meta = found[0]
        return dict(scan_id=scan_id, status="ok", path=str(path), model_version=version, reused=True,
                    fit_chamfer_mm=meta["fit_chamfer_mm"], converged=meta["converged"], seconds=meta["seconds"])
    cfg = round_config(ws, number)
    try:
        model = round_model_of(ws, number)
        scan = load_scan(ws, scan_id)
        with worker_threads(cfg.torch_threads):
            reg = register_points(model, scan.points)
    except BlissError as exc:
        return dict(_failed(scan_id, exc, "register"), model_version=version, seconds=time.perf_counter() - t0)
    seconds = time.perf_counter() - t0
    meta = dict(scan_id=scan_id, scan_sha256=sha, model_version=version, config_digest=cfg.digest(),
                fit_chamfer_mm=reg.fit_chamfer_mm, converged=reg.converged, message=reg.message, seconds=seconds)
    save_npz(path, meta, verts=reg.verts.astype(np.float32), x0=reg.x0.astype(np.float32),
             posed=reg.posed.astype(np.float32), pose=reg.pose, betas=reg.betas)
    return dict(scan_id=scan_id, status="ok", path=str(path), model_version=version, reused=False,
                fit_chamfer_mm=reg.fit_chamfer_mm, converged=reg.converged, seconds=seconds)


@task(name="score_scan", task_run_name="score-{registration[scan_id]}", **_NO_CACHE)
def score_scan(workspace: str, number: int, registration: dict) -> dict:
    """D(S): Chamfer (mm) of the posed registration to its scan; recorded as the scan's `scores` row of the
    round (threshold and decision follow when the round is committed). A failed registration scores NaN."""
    t0 = time.perf_counter()
    ws = open_workspace(workspace)
    scan_id, version = registration["scan_id"], registration.get("model_version", "")
    scores = read(ws, "scores")
    old = scores[(scores["round"] == number) & (scores["scan_id"] == scan_id)
                 & (scores["model_version"] == version)]
    if registration.get("reused") and len(old) and math.isfinite(old["chamfer_mm"].iloc[0]):
        row = old.iloc[0]
        return dict(scan_id=scan_id, status="ok", chamfer_mm=float(row["chamfer_mm"]),
                    fit_chamfer_mm=float(row["fit_chamfer_mm"]), reused=True)
    cfg = round_config(ws, number)
    chamfer_mm = fit_mm = math.nan
    status = registration["status"]
    if status == "ok":
        try:
            found = load_candidate(Path(registration["path"]), dict(model_version=version))
            if found is None:
                raise BlissError(f"the registration file {registration['path']} is missing or stale")
            scan = load_scan(ws, scan_id)
            with worker_threads(cfg.torch_threads):
                chamfer_mm = score_registration(found[1]["posed"], scan.points,
                                                trim_fraction=cfg.chamfer_trim_fraction, threads=cfg.torch_threads)
            fit_mm = float(registration["fit_chamfer_mm"])
        except BlissError as exc:
            registration = _failed(scan_id, exc, "score")
            status = "failed"
    seconds = float(registration.get("seconds", 0.0)) + time.perf_counter() - t0
    tables.upsert_rows(ws.table_path("scores"), tables.SCORES, [dict(
        round=number, scan_id=scan_id, chamfer_mm=chamfer_mm, fit_chamfer_mm=fit_mm, threshold_mm=math.nan,
        accepted=False, model_version=version, seconds=seconds)], key=("round", "scan_id"))
    return dict(scan_id=scan_id, status=status, chamfer_mm=chamfer_mm, fit_chamfer_mm=fit_mm, reused=False)


@task(name="prune_scan", task_run_name="prune-{score[scan_id]}", **_NO_CACHE)
def prune_scan(score: dict, threshold_mm: float) -> dict:
    """Accept the candidate into R_PCA when its score is below the round's threshold."""
    return dict(scan_id=score["scan_id"], chamfer_mm=score.get("chamfer_mm", math.nan),
                accepted=accept(float(score.get("chamfer_mm", math.nan)), float(threshold_mm)))


@task(name="evaluate_scan", task_run_name="evaluate-{scan_id}", **_NO_CACHE)
def evaluate_scan(workspace: str, number: int, scan_id: str) -> dict:
    """Register a held-out scan with the round's model and compare X0 (PCA only) and X' (PCA + NJF) with
    its ground truth (v2v and v2p, cm); recorded in the `evaluations` table."""
    from bliss_core.synth import load_truth

    t0 = time.perf_counter()
    ws = open_workspace(workspace)
    version = model_info(ws, number)["model_version"]
    path = ws.table_path("evaluations")
    old = read(ws, "evaluations", EVALUATIONS)
    old = old[(old["round"] == number) & (old["scan_id"] == scan_id) & (old["model_version"] == version)]
    if len(old):
        return dict(old.iloc[0].to_dict(), status="ok", reused=True)
    cfg = round_config(ws, number)
    try:
        model = round_model_of(ws, number)
        scan = load_scan(ws, scan_id)
        truth = load_truth(ws.truth_dir / f"{scan_id}.npz")["canonical_verts"]
        with worker_threads(cfg.torch_threads):
            reg = register_points(model, scan.points)
            chamfer_mm = score_registration(reg.posed, scan.points, trim_fraction=cfg.chamfer_trim_fraction,
                                            threads=cfg.torch_threads)
            metrics = evaluate_registration(reg.x0, reg.verts, truth, model.template.faces)
    except BlissError as exc:
        return _failed(scan_id, exc, "evaluate")
    row = dict(round=number, scan_id=scan_id, **{k: float(v) for k, v in metrics.items()},
               fit_chamfer_mm=reg.fit_chamfer_mm, chamfer_mm=chamfer_mm, model_version=version,
               seconds=time.perf_counter() - t0)
    tables.upsert_rows(path, EVALUATIONS, [row], key=("round", "scan_id"))
    return dict(row, status="ok", reused=False)


@task(name="register_file", task_run_name="register-file-{stem}", **_NO_CACHE)
def register_file(workspace: str, number: int, scan_path: str, out_dir: str, stem: str,
                  units: str | None = None, up_axis: str | None = None) -> dict:
    """Register one scan file (any supported type and units) with round `number`'s model and write
    OUT/<stem>.canonical.ply and OUT/<stem>.posed.ply (template topology and vertex order; the posed one
    in the scan's own frame, in metres). Returns the scan's row of registrations.parquet."""
    from bliss_core.scan_io import UNITS, read_scan

    t0 = time.perf_counter()
    ws = open_workspace(workspace)
    version = model_info(ws, number)["model_version"]
    cfg = round_config(ws, number)
    out = Path(out_dir)
    row = dict(scan=str(scan_path), stem=stem, sha256="", status="failed", reason="", message="",
               chamfer_mm=math.nan, fit_chamfer_mm=math.nan, converged=False, betas=[], pose=[], to_pipeline=[],
               units="", canonical_path="", posed_path="", round=number, model_version=version)
    try:
        scan = read_scan(scan_path, units, up_axis, min_points=100)
        row.update(sha256=scan.sha256, units=scan.units, to_pipeline=scan.to_pipeline.ravel().tolist())
        model = round_model_of(ws, number)
        with worker_threads(cfg.torch_threads):
            reg = register_points(model, scan.points)
            chamfer_mm = score_registration(reg.posed, scan.points, trim_fraction=cfg.chamfer_trim_fraction,
                                            threads=cfg.torch_threads)
    except BlissError as exc:
        failed = _failed(Path(scan_path).name, exc, "register")
        row.update(reason=failed["reason"], message=failed["message"], seconds=time.perf_counter() - t0)
        return row
    # posed: the scan's own frame (axes and origin of the file), in metres
    posed_file = scan.from_pipeline(reg.posed) * UNITS[scan.units]
    faces = model.template.faces
    canonical_path = write_mesh_ply(out / f"{stem}.canonical.ply", reg.verts, faces)
    posed_path = write_mesh_ply(out / f"{stem}.posed.ply", posed_file, faces)
    row.update(status="ok", chamfer_mm=chamfer_mm, fit_chamfer_mm=reg.fit_chamfer_mm, converged=reg.converged,
               message=reg.message, betas=reg.betas.tolist(), pose=reg.pose.tolist(),
               canonical_path=str(canonical_path), posed_path=str(posed_path), seconds=time.perf_counter() - t0)
    return row
