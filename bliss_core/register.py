"""The per-scan path of a round (paper Algorithm 1, lines 14-20): register scan points with a round's model.

`register_points` runs the stages in order, each a call with a clear seam:

1. g: projection of the scan on the shape space, (betas, theta) (`fit.project_scan`), X0 = mean + B betas;
2. f: the round's deformer, X' = f(X0, theta, S) (`deformers`; X' = X0 for PCA only);
3. the final fit of the registration to the scan (`final_fit`, `refine`): pose, shape coefficients and smooth
   canonical offsets, so that the posed registration X overlays the scan (X = X' when the config turns it off);
   from X0 as well when the fit from X' ends farther from the scan than g's fit, or X' starts far from it;
   then, where the round has one, the calibration of the registration (`calibration`, `calibrate`);
4. pose: X posed with its pose (LBS, joints regressed from X), in the scan's pipeline frame; the final fit
   returns X posed already, and a deformer that poses X' itself (the baselines) keeps its posing when there
   is no final fit;
then, by the caller, 5. score: D(S) = two-sided Chamfer of the posed X to the scan (`score_registration`, mm).

`deform_pair` prepares a training pair of f (X0 and the un-posed scan) with the same g.

Dimension letters: V vertices, P scan points, J joints, K components.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from bliss_core import skinning
from bliss_core.chamfer import ScanIndex, chamfer
from bliss_core.deformers import unpose_scan
from bliss_core.final_fit import final_fit
from bliss_core.fit import FitModel, project_scan
from bliss_core.models import RoundModel
from bliss_core.subsample import subsample_points
from bliss_core.template import Template

__all__ = ["ScanRegistration", "calibrate", "deform_pair", "evaluate_registration", "pose_registration", "refine",
           "register_points", "scan_index", "score_registration"]


@dataclass(frozen=True, eq=False)
class ScanRegistration:
    """One scan registered by a round's model. Arrays in metres; the posed ones in the pipeline frame."""

    betas: np.ndarray  # (K,) whitened
    pose: np.ndarray  # (J*3 + 3,) the registration's pose: LBS(X', pose) overlays the scan
    fit_pose: np.ndarray  # (J*3 + 3,) g's pose, for X0: the same but for the root translation (f's shift)
    x0: np.ndarray  # (V, 3) canonical PCA fit
    deformed: np.ndarray  # (V, 3) the deformer's canonical X' (X0 for PCA only), before the final fit
    verts: np.ndarray  # (V, 3) canonical registration X (X' after the final fit)
    posed: np.ndarray  # (V, 3) X posed with `pose`
    fit_chamfer_mm: float  # posed X0 vs the scan
    converged: bool  # whether g converged
    message: str  # g's note on its convergence
    seconds_fit: float  # time of g
    seconds_deform: float  # time of f
    seconds_final_fit: float  # time of the final fit and posing


def pose_registration(template: Template, verts: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """(V, 3) canonical vertices posed with `pose` (J*3 + 3) by LBS, joints regressed from `verts`."""
    return skinning.pose_verts(verts, pose, template.weights, template.joint_regressor, template.parents)


def register_points(model: RoundModel, points, index: ScanIndex | None = None) -> ScanRegistration:
    """Register scan points (P, 3; pipeline frame: metres, z up, floor z=0) with a round's model: g, f, the
    final fit, posing (module doc, stages 1-4). `index` may be passed (`scan_index(points)`) to share the scan's
    KD-tree with the score. Raises ScanError for unusable points."""
    t0 = time.perf_counter()
    points = np.asarray(subsample_points(points), dtype=np.float64)  # bounded time and memory, any scan size
    index = index if index is not None else ScanIndex(points)  # one KD-tree of the scan for g and the final fit
    fit = project_scan(model.fit_model, points, index=index)  # 1. g
    t1 = time.perf_counter()
    fit_pose = np.asarray(fit.pose, dtype=np.float64)
    deformed = model.deformer.deform(model.template, fit.x0, fit_pose, points)  # 2. f
    t2 = time.perf_counter()
    verts, pose, posed = deformed.verts, deformed.pose, deformed.posed
    if model.offset_solver is not None:  # 3. the final fit
        refined = refine(model.final_fit_model, verts, pose, points, model.config.final_fit, model.offset_solver,
                         index, fallback=(fit.x0, fit_pose, fit.fit_chamfer_mm))
        if model.calibration is not None:  # 3b. its calibration, the pose fitted to it
            refined = calibrate(model.calibration, model.final_fit_model, refined, points, model.config.final_fit,
                                model.offset_solver, index)
        verts, pose, posed = refined.verts, refined.pose, refined.posed
    if posed is None:  # 4. pose
        posed = pose_registration(model.template, verts, pose)
    return ScanRegistration(betas=np.asarray(fit.betas), pose=pose, fit_pose=fit_pose, x0=np.asarray(fit.x0),
                            deformed=np.asarray(deformed.verts), verts=np.asarray(verts), posed=posed,
                            fit_chamfer_mm=float(fit.fit_chamfer_mm), converged=bool(fit.converged),
                            message=fit.message, seconds_fit=t1 - t0, seconds_deform=t2 - t1,
                            seconds_final_fit=time.perf_counter() - t2)


FAR_START_RATIO = 2.0
"""`refine` also fits from X0 when f's posed X' is this many times farther from the scan (Chamfer) than g's posed
X0: the final fit is local, and from such a start it can put the surface back on the scan with the body's
parts slid along it (paper preset, 90 scans: 2 started that far, and both ended closer to the scan and to the
truth from X0, posed 2.05 -> 0.91 and 1.37 -> 0.88 cm; none of the demo's 30 did)."""


def refine(fit_model: FitModel, verts, pose, points, config, solver, index: ScanIndex, fallback):
    """Stage 3: the final fit from f's X' (`verts`, `pose`). fallback: (X0, g's pose, g's fit Chamfer in mm).
    When the fit from X' ends farther from the scan (Chamfer) than g's fit did, or posed X' starts more than
    `FAR_START_RATIO` times as far from it as g's fit, X' may be a start the fit cannot recover from (f moved the
    posed body centimetres off the scan): it runs from X0 with g's pose too, and the closer of the two is kept.
    Returns a `final_fit.FinalFitResult`."""
    x0, x0_pose, x0_chamfer_mm = fallback
    refined = final_fit(fit_model, verts, pose, points, config, solver, index)
    if verts is x0:  # no deformer: X' is X0
        return refined
    refined_mm = chamfer(refined.posed, index).chamfer_mm
    if refined_mm <= x0_chamfer_mm:
        start_mm = chamfer(pose_registration(fit_model.template, verts, pose), index).chamfer_mm
        if start_mm <= FAR_START_RATIO * x0_chamfer_mm:
            return refined
    from_x0 = final_fit(fit_model, x0, x0_pose, points, config, solver, index)
    return from_x0 if chamfer(from_x0.posed, index).chamfer_mm < refined_mm else refined


def calibrate(calibration, fit_model: FitModel, refined, points, config, solver, index: ScanIndex):
    """Stage 3b: the final fit's registration `refined` (a `final_fit.FinalFitResult`) calibrated
    (`calibration.Calibration`), and its pose fitted anew to the scan with that shape held (a pose step of the
    final fit, `config.first_pose_iterations` iterations): the calibrated shape sits off the scan with the final
    fit's pose where the calibration moved it, and closer than before with its own (paper preset, 30 eval scans:
    posed v2v 0.84 cm mean before, 1.05 with the old pose, 0.76 with its own; docs/BENCHMARKS.md, "The calibration
    of the registrations"). Returns a `final_fit.FinalFitResult` whose `verts` are the calibrated shape."""
    pose_only = dataclasses.replace(config, alternations=0, fit_betas=False)
    return final_fit(fit_model, calibration.apply(refined.verts), refined.pose, points, pose_only, solver, index)


def scan_index(points) -> ScanIndex:
    """The KD-tree of the scan points (P, 3) a registration is made from (at most MAX_REGISTRATION_POINTS)."""
    return ScanIndex(np.asarray(subsample_points(points), dtype=np.float64))


def score_registration(posed, points, *, trim_fraction: float = 0.0, threads: int | None = None) -> float:
    """D(S): two-sided Chamfer (mm) of a posed registration (V, 3) to the scan points (P, 3; or their
    `scan_index`), both metres; `trim_fraction` in [0, 1) of the scan points farthest from the registration
    left out."""
    index = points if isinstance(points, ScanIndex) else scan_index(points)  # the points registered
    return float(chamfer(posed, index, trim_fraction=trim_fraction, threads=threads).chamfer_mm)


def deform_pair(fit_model: FitModel, points) -> tuple[np.ndarray, np.ndarray, Any]:
    """Inputs of a training pair of f for scan points (P, 3): (X0 (V, 3), the un-posed scan (P, 3), the fit)."""
    points = subsample_points(points)  # at most MAX_REGISTRATION_POINTS, the same ones every time
    fit = project_scan(fit_model, points)
    canonical = unpose_scan(fit_model.template, np.asarray(points, np.float64), fit.x0, fit.pose)
    return fit.x0, canonical, fit


def evaluate_registration(template: Template, reg: ScanRegistration, scan, truth: dict) -> dict[str, float]:
    """The figures (cm) of a registration against the synthetic truth (`synth.load_truth`: canonical_verts and
    posed_verts, the latter in the scan file's frame): for X0 (PCA only), the deformer's X' and the registration
    X, the paper's v2v (centred canonical), the raw canonical v2v, the posed v2v in the scan's frame and v2p;
    keys as the columns of `tables.EVALUATIONS`. `scan` is the `scan_io.Scan` registered."""
    from bliss_core.metrics import posed_v2v_cm, v2p_cm, v2v_centred_cm, v2v_cm

    canonical = np.asarray(truth["canonical_verts"], np.float64)
    posed_truth, faces = truth["posed_verts"], template.faces
    return dict(
        v2v_centred_pca_cm=v2v_centred_cm(reg.x0, canonical),
        v2v_centred_deformer_cm=v2v_centred_cm(reg.deformed, canonical),
        v2v_centred_cm=v2v_centred_cm(reg.verts, canonical),
        v2v_pca_cm=v2v_cm(reg.x0, canonical), v2v_cm=v2v_cm(reg.verts, canonical),
        posed_v2v_pca_cm=posed_v2v_cm(pose_registration(template, reg.x0, reg.fit_pose), scan, posed_truth),
        posed_v2v_cm=posed_v2v_cm(reg.posed, scan, posed_truth),
        v2p_pca_cm=v2p_cm(reg.x0, canonical, faces), v2p_cm=v2p_cm(reg.verts, canonical, faces))
