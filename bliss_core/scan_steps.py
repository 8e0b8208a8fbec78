"""The per-scan steps of a round on a workspace: a training pair of f, register (g + f + pose), score
(Chamfer), evaluate (against ground truth), and registering a scan file outside of a round.

Each takes the workspace, the round number and a scan id (or a previous step's record) and returns a small
record; arrays go to per-scan .npz files under rounds/<n>/ (`round_store`) and rows to the workspace tables. A
result already stored under the same key (scan sha256 and the round's model version, which covers its shape
space, deformer and settings) is reused. A scan whose data makes it fail (a BlissError: too few points,
unusable fit...) comes back as a record with status "failed" and its reason; anything else raises.

`models` (a `ModelCache`) shares the round's loaded models between the steps; `log` is where they report.
"""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path

import numpy as np

from bliss_core import tables
from bliss_core.chamfer import kdtree_threads
from bliss_core.errors import BlissError
from bliss_core.models import ModelCache
from bliss_core.register import deform_pair, evaluate_registration, register_points, scan_index, score_registration
from bliss_core.report import write_mesh_ply
from bliss_core.round_store import (RoundPaths, load_candidate, round_config, save_npz, sha256_arrays,
                                    stored_model)
from bliss_core.selection import fit_status
from bliss_core.workspace import load_scan

__all__ = ["evaluate_scan", "fit_model_without", "prepare_pair", "register_file", "register_scan", "score_scan"]

_LOG = logging.getLogger("bliss")


def failed_record(scan_id: str, exc: BaseException, what: str, log=None) -> dict:
    """The record of a scan that could not go through step `what` because of its data (logged as a warning)."""
    reason = getattr(exc, "reason", type(exc).__name__)
    (log or _LOG).warning(f"scan {scan_id}: could not {what} ({reason}): {exc}")
    return dict(scan_id=scan_id, status="failed", reason=str(reason), message=str(exc))


def _sha256_of(ws, scan_id: str) -> str:
    scans = tables.read_table(ws.table_path("scans"), "scans")
    rows = scans.loc[scans["scan_id"] == scan_id, "sha256"]
    return str(rows.iloc[0]) if len(rows) else ""


def prepare_pair(ws, number: int, scan_id: str, *, leave_one_out: bool = False, models: ModelCache | None = None,
                 log=None) -> dict:
    """A training pair of f for a manually registered scan S_X: X0 = g(S_X).x0 with this round's shape space,
    the scan un-posed with the fitted pose, the fitted pose, and the target X (its manual registration), saved
    as rounds/<n>/pairs/<scan_id>.npz. For a scan of R_PCA (`leave_one_out`), the space is the round's rebuilt
    without its registration (same k and weights), so that X0 errs as it does on a scan the space has not seen."""
    t0 = time.perf_counter()
    models = models or ModelCache()
    cfg = round_config(ws, number)
    fit_model, pca_version = models.fit_model(ws, number)
    path = RoundPaths.of(ws, number).pair(scan_id)
    sha = _sha256_of(ws, scan_id)
    fit_key = sha256_arrays(np.frombuffer(repr(sorted(cfg.to_dict()["fit"].items())).encode(), np.uint8))
    expect = dict(scan_id=scan_id, scan_sha256=sha, pca_version=pca_version, fit=fit_key, pair_format=2)
    if leave_one_out:
        expect["leave_one_out"] = True
    found = load_candidate(path, expect)
    if found is not None:
        meta = found[0]
        return dict(scan_id=scan_id, status="ok", path=str(path), key=meta["key"],
                    fit_chamfer_mm=meta["fit_chamfer_mm"], reused=True, seconds=time.perf_counter() - t0)
    regs = tables.read_table(ws.table_path("registrations"), "registrations")
    manual = regs[(regs["scan_id"] == scan_id) & (regs["source"] == "manual")]
    if manual.empty:
        return failed_record(scan_id, BlissError("no manual registration"), "prepare a training pair", log)
    target = tables.list_to_verts(manual["verts"].iloc[0])
    if leave_one_out:
        fit_model = fit_model_without(ws, number, scan_id, fit_model, pca_version, models)
    try:
        scan = load_scan(ws, scan_id)
        with kdtree_threads(cfg.torch_threads):
            x0, canonical, fit = deform_pair(fit_model, scan.points)
    except BlissError as exc:
        return failed_record(scan_id, exc, "prepare a training pair", log)
    pose = np.asarray(fit.pose, dtype=np.float64)
    key = sha256_arrays(x0.astype(np.float32), canonical.astype(np.float32), target, pose)
    meta = dict(expect, key=key, fit_chamfer_mm=fit.fit_chamfer_mm, converged=fit.converged)
    save_npz(path, meta, x0=x0, scan_canonical=canonical.astype(np.float32), target=target, pose=pose)
    return dict(scan_id=scan_id, status="ok", path=str(path), key=key, fit_chamfer_mm=fit.fit_chamfer_mm,
                reused=False, seconds=time.perf_counter() - t0)


def fit_model_without(ws, number: int, scan_id: str, fit_model, pca_version: str, models: ModelCache):
    """g with round `number`'s shape space rebuilt without `scan_id`'s registration (a member of R_PCA)."""
    from bliss_core.fit import FitModel
    from bliss_core.plan import plan_round
    from bliss_core.round_steps import pca_training_set
    from bliss_core.shape_space import fit_shape_space_without

    def load():
        scans = tables.read_table(ws.table_path("scans"), "scans")
        plan = plan_round(scans, tables.read_table(ws.table_path("registrations"), "registrations"), number)
        return list(plan.r_pca), *pca_training_set(ws, number, plan.r_pca)

    r_pca, verts, weights, k = models.get(("pca training set", str(ws.root), number, pca_version), load)
    if scan_id not in r_pca:
        raise BlissError(f"{scan_id} is not in round {number}'s R_PCA: it has no leave-one-out space")
    space = fit_shape_space_without(verts, r_pca.index(scan_id), k, weights)
    return FitModel(fit_model.template, space, fit_model.config)


def register_scan(ws, number: int, scan_id: str, *, models: ModelCache | None = None, log=None) -> dict:
    """Register an unregistered scan with the round's model: g (pose + shape), f (X' from X0), the final fit
    (X), X posed. Saves X (`verts`), X0, the deformer's X' (`deformed`), the posed X, pose and betas as
    rounds/<n>/candidates/<scan_id>.npz."""
    t0 = time.perf_counter()
    models = models or ModelCache()
    version = stored_model(ws, number)["model_version"]
    path = RoundPaths.of(ws, number).candidate(scan_id)
    sha = _sha256_of(ws, scan_id)
    found = load_candidate(path, dict(scan_id=scan_id, scan_sha256=sha, model_version=version))
    cfg = round_config(ws, number)
    ceiling = cfg.fit.max_fit_chamfer_mm
    if found is not None:
        meta = found[0]
        return dict(scan_id=scan_id, status=fit_status(meta["fit_chamfer_mm"], ceiling), path=str(path),
                    model_version=version, reused=True, fit_chamfer_mm=meta["fit_chamfer_mm"],
                    converged=meta["converged"], seconds=meta["seconds"])
    try:
        model = models.round_model(ws, number)
        scan = load_scan(ws, scan_id)
        with kdtree_threads(cfg.torch_threads):
            reg = register_points(model, scan.points)
    except BlissError as exc:
        return dict(failed_record(scan_id, exc, "register", log), model_version=version,
                    seconds=time.perf_counter() - t0)
    seconds = time.perf_counter() - t0
    meta = dict(scan_id=scan_id, scan_sha256=sha, model_version=version, config_digest=cfg.digest(),
                fit_chamfer_mm=reg.fit_chamfer_mm, converged=reg.converged, message=reg.message, seconds=seconds)
    save_npz(path, meta, verts=reg.verts.astype(np.float32), x0=reg.x0.astype(np.float32),
             deformed=reg.deformed.astype(np.float32),
             posed=reg.posed.astype(np.float32), pose=reg.pose, betas=reg.betas)
    status = fit_status(reg.fit_chamfer_mm, ceiling)
    if status != "ok":
        (log or _LOG).warning(f"scan {scan_id}: the fit failed ({reg.message or 'fit Chamfer too high'}); it is "
                              "not accepted this round and stays pending")
    return dict(scan_id=scan_id, status=status, path=str(path), model_version=version, reused=False,
                fit_chamfer_mm=reg.fit_chamfer_mm, converged=reg.converged, seconds=seconds)


def score_scan(ws, number: int, registration: dict, *, log=None) -> dict:
    """D(S): Chamfer (mm) of the posed registration (a `register_scan` record) to its scan; recorded as the
    scan's `scores` row of the round (threshold and decision follow when the round is committed). A failed
    registration scores NaN."""
    t0 = time.perf_counter()
    scan_id, version = registration["scan_id"], registration.get("model_version", "")
    scores = tables.read_table(ws.table_path("scores"), "scores")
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
            with kdtree_threads(cfg.torch_threads):
                chamfer_mm = score_registration(found[1]["posed"], scan.points,
                                                trim_fraction=cfg.chamfer_trim_fraction, threads=cfg.torch_threads)
            fit_mm = float(registration["fit_chamfer_mm"])
        except BlissError as exc:
            registration = failed_record(scan_id, exc, "score", log)
            status = "failed"
    elif status == "fit_failed":  # not scored: it must not widen the round's threshold, nor be accepted
        fit_mm = float(registration["fit_chamfer_mm"])
    seconds = float(registration.get("seconds", 0.0)) + time.perf_counter() - t0
    tables.upsert_rows(ws.table_path("scores"), tables.SCORES, [dict(
        round=number, scan_id=scan_id, chamfer_mm=chamfer_mm, fit_chamfer_mm=fit_mm, threshold_mm=math.nan,
        accepted=False, model_version=version, seconds=seconds)], key=("round", "scan_id"))
    return dict(scan_id=scan_id, status=status, chamfer_mm=chamfer_mm, fit_chamfer_mm=fit_mm, reused=False)


def _register_and_score(model, points, cfg):
    """(ScanRegistration, D(S) in mm) of scan points with a round's model and settings."""
    with kdtree_threads(cfg.torch_threads):
        index = scan_index(points)  # one KD-tree of the scan for g, the final fit and the score
        reg = register_points(model, points, index)
        return reg, score_registration(reg.posed, index, trim_fraction=cfg.chamfer_trim_fraction,
                                       threads=cfg.torch_threads)


def evaluate_scan(ws, number: int, scan_id: str, *, models: ModelCache | None = None, log=None) -> dict:
    """Register a held-out scan with the round's model and compare X0 (PCA only), the deformer's X' and the
    registration with its ground truth (`register.evaluate_registration`); recorded in the `evaluations`
    table."""
    from bliss_core.synth import load_truth

    t0 = time.perf_counter()
    models = models or ModelCache()
    version = stored_model(ws, number)["model_version"]
    path = ws.table_path("evaluations")
    old = tables.read_table(path, tables.EVALUATIONS)
    old = old[(old["round"] == number) & (old["scan_id"] == scan_id) & (old["model_version"] == version)]
    if len(old):
        return dict(old.iloc[0].to_dict(), status="ok", reused=True)
    cfg = round_config(ws, number)
    try:
        model = models.round_model(ws, number)
        scan = load_scan(ws, scan_id)
        truth = load_truth(ws.truth_dir / f"{scan_id}.npz")
        reg, chamfer_mm = _register_and_score(model, scan.points, cfg)
        with kdtree_threads(cfg.torch_threads):
            metrics = evaluate_registration(model.template, reg, scan, truth)
    except BlissError as exc:
        return failed_record(scan_id, exc, "evaluate", log)
    row = dict(round=number, scan_id=scan_id, **{k: float(v) for k, v in metrics.items()},
               fit_chamfer_mm=reg.fit_chamfer_mm, chamfer_mm=chamfer_mm, model_version=version,
               seconds=time.perf_counter() - t0)
    tables.upsert_rows(path, tables.EVALUATIONS, [row], key=("round", "scan_id"))
    return dict(row, status="ok", reused=False)


def register_file(ws, number: int, scan_path: str, out_dir: str, stem: str, units: str | None = None,
                  up_axis: str | None = None, *, models: ModelCache | None = None, log=None) -> dict:
    """Register one scan file (any supported type and units) with round `number`'s model and write
    OUT/<stem>.canonical.ply and OUT/<stem>.posed.ply (template topology and vertex order; the posed one
    in the scan's own frame, in metres). Returns the scan's row of registrations.parquet
    (`tables.REGISTER_OUTPUT`)."""
    from bliss_core.scan_io import UNITS
    from bliss_core.workspace import read_workspace_scan

    t0 = time.perf_counter()
    models = models or ModelCache()
    version = stored_model(ws, number)["model_version"]
    cfg = round_config(ws, number)
    out = Path(out_dir)
    row = dict(scan=str(scan_path), stem=stem, sha256="", status="failed", reason="", message="",
               chamfer_mm=math.nan, fit_chamfer_mm=math.nan, converged=False, betas=[], pose=[], to_pipeline=[],
               units="", canonical_path="", posed_path="", round=number, model_version=version)
    try:
        scan = read_workspace_scan(ws, scan_path, units, up_axis, min_points=100)
        row.update(sha256=scan.sha256, units=scan.units, to_pipeline=scan.to_pipeline.ravel().tolist())
        reg, chamfer_mm = _register_and_score(models.round_model(ws, number), scan.points, cfg)
    except BlissError as exc:
        failed = failed_record(Path(scan_path).name, exc, "register", log)
        row.update(reason=failed["reason"], message=failed["message"], seconds=time.perf_counter() - t0)
        return row
    # posed: the scan's own frame (axes and origin of the file), in metres
    posed_file = scan.from_pipeline(reg.posed) * UNITS[scan.units]
    faces = models.round_model(ws, number).template.faces
    canonical_path = write_mesh_ply(out / f"{stem}.canonical.ply", reg.verts, faces)
    posed_path = write_mesh_ply(out / f"{stem}.posed.ply", posed_file, faces)
    status = fit_status(reg.fit_chamfer_mm, cfg.fit.max_fit_chamfer_mm)
    message = reg.message if status == "ok" else (f"the fit failed: {reg.message or 'fit Chamfer too high'}; check "
                                                  "that the file holds one person standing in A-pose")
    row.update(status=status, reason="" if status == "ok" else "fit_failed", chamfer_mm=chamfer_mm,
               fit_chamfer_mm=reg.fit_chamfer_mm, converged=reg.converged, message=message,
               betas=reg.betas.tolist(), pose=reg.pose.tolist(), canonical_path=str(canonical_path),
               posed_path=str(posed_path), seconds=time.perf_counter() - t0)
    return row
