"""Projection g(S): fit pose and shape coefficients of the PCA body model to a raw scan (`project_scan`).

g poses the body model of `fit_model` and minimizes the energy of `fit_energy` by Levenberg-Marquardt with an
analytic Jacobian and correspondences recomputed every iteration, on a coarse then a fine scan subset
(`_iterate`; the coarse stage's energy at a subset of the model's vertices too, the fine stage's at all of
them and against the whole scan), with the settings of `FitConfig` (`fit_config`). The facing direction is unknown: both
candidates of `fit_start` are iterated briefly from their searched starts, and the better one is continued.
The first (rigid) iterations move the body as a whole only, and beta steps are capped, so that an early
misalignment is not absorbed by the shape.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from bliss_core.chamfer import ScanIndex, chamfer
from bliss_core.errors import ScanError
from bliss_core.fit_config import FitConfig
from bliss_core.fit_energy import _linearize, _match, _Stage
from bliss_core.fit_model import FitModel, _apply_step, _evaluate, _rotation_log, _State
from bliss_core.fit_start import _initial_state, facing_candidates, scan_height

__all__ = ["FitConfig", "FitModel", "FitResult", "project_scan"]


@dataclass(frozen=True)
class FitResult:
    """Outcome of one projection. Arrays in metres; `pose` is the template's full pose vector (J*3 + 3)."""

    betas: np.ndarray  # (K,) whitened coefficients of the shape space
    pose: np.ndarray  # (J*3 + 3,)
    translation: np.ndarray  # (3,) root translation (also the last 3 entries of `pose`)
    x0: np.ndarray  # (V, 3) canonical PCA fit (the space's shape, its segments lengthened by `lengths_m`)
    posed: np.ndarray  # (V, 3) posed model, in the scan's frame
    fit_chamfer_mm: float  # two-sided mean Chamfer of `posed` against the whole scan
    iterations: int
    converged: bool
    seconds: float
    yaw_deg: float
    message: str = ""
    attempts: int = 1  # 2 when the first fit's Chamfer was above `FitConfig.retry_chamfer_mm` and it was refitted
    lengths_m: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (E,) lengthening of each of the
    # template's length segments (`TemplateProfile.length_segments`), metres; empty when g fits none


def _check_scan(points) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ScanError(f"scan points must be an array of shape (P, 3), got {points.shape}", reason="empty")
    if len(points) < 100:
        raise ScanError(f"scan has {len(points)} points, at least 100 are needed to fit a body", reason="too_few_points")
    if not np.isfinite(points).all():
        raise ScanError("scan contains NaN or infinite coordinates; remove them or re-export the scan",
                        reason="non_finite")
    return points


def _free_parameters(m: FitModel, rigid: bool) -> np.ndarray:
    """Indices of the parameters optimized: all, or only the translation and the root rotation (rigid)."""
    n_groups, k = len(m.bones), m.n_shape
    n_params = 3 + 3 * n_groups + k
    if not rigid:
        return np.arange(n_params)
    return np.r_[0:6]


def _iterate(m: FitModel, s: _State, stage: _Stage, radii, cfg: FitConfig, rigid=(), fine: bool = False):
    """Levenberg-Marquardt on one stage's scan points, one iteration per trust radius, with the fine stage's
    priors where `fine` (`fit_energy._prior_terms`).

    Each iteration linearizes at the current state (correspondences recomputed) and raises the damping until
    a step lowers the energy; rotation steps are capped at `max_rotation_step`. `rigid[i]` true: iteration i
    moves only the body as a whole. Returns (state, posed, energy, converged).
    """
    lam = cfg.damping
    converged = False
    n_rot = 3 * len(m.bones)
    # the energy at the stage's subset of the model vertices, if any (the model is evaluated whole: normals)
    sub = stage.vertices
    m_energy = m if sub is None else m.of_vertices(sub)
    at = (lambda p: p) if sub is None else (lambda p: p.of_vertices(sub))  # noqa: E731
    posed = _evaluate(m, s)
    match = _match(at(posed).verts, stage)
    scan = stage.points
    energy = np.inf
    for i, radius in enumerate(radii):
        lin = _linearize(m_energy, s, at(posed), match, scan, radius, cfg, fine)
        energy = lin.energy
        free = _free_parameters(m, i < len(rigid) and rigid[i])
        h, g = lin.hessian[np.ix_(free, free)], lin.gradient[free]
        diag = np.diag(h) + 1e-9
        for _ in range(8):
            step = np.zeros(len(lin.gradient))
            step[free] = np.linalg.solve(h + lam * np.diag(diag), -g)
            biggest = np.abs(step[3:3 + n_rot]).max()
            if biggest > cfg.max_rotation_step:
                step *= cfg.max_rotation_step / biggest
            shape_step = np.linalg.norm(step[3 + n_rot:])
            if cfg.max_shape_step is not None and shape_step > cfg.max_shape_step:
                step *= cfg.max_shape_step / shape_step
            trial = _apply_step(m, s, posed, step)
            trial_posed = _evaluate(m, trial)
            trial_match = _match(at(trial_posed).verts, stage)
            trial_energy = _linearize(m_energy, trial, at(trial_posed), trial_match, scan, radius, cfg, fine,
                                      need_jacobian=False).energy
            if trial_energy <= lin.energy:
                converged = lin.energy - trial_energy < cfg.tolerance * lin.energy
                s, posed, match, energy = trial, trial_posed, trial_match, trial_energy
                lam = max(lam / 3, 1e-7)
                break
            lam *= 4
        else:
            converged = True  # no step lowers the energy: a minimum at this radius
    return s, posed, energy, converged


def project_scan(model: FitModel, points, config: FitConfig | None = None,
                 index: ScanIndex | None = None) -> FitResult:
    """g(S): fit pose and whitened shape coefficients to scan points (P, 3) in the pipeline frame
    (metres, z up, on the floor z=0). `index` (a `ScanIndex` of the same points) may be passed to share its
    KD-tree with later stages. Deterministic for the same inputs.

    A fit whose Chamfer exceeds `retry_chamfer_mm` is run once more from other subsamples of the scan (seed + 1)
    and the one with the lower Chamfer kept: a limb captured by the wrong body part in the coarse stage is a
    local minimum that the subsample decides (docs/BENCHMARKS.md, *A fit that fails once*)."""
    t0 = time.perf_counter()
    cfg = config or model.config
    scan = _check_scan(points)
    index = index if index is not None else ScanIndex(scan)
    result = _fit(model, scan, index, cfg)
    if cfg.retry_chamfer_mm is not None and result.fit_chamfer_mm > cfg.retry_chamfer_mm:
        again = _fit(model, scan, index, dataclasses.replace(cfg, seed=cfg.seed + 1))
        if again.fit_chamfer_mm < result.fit_chamfer_mm:
            result = again
        result = dataclasses.replace(result, attempts=2)
    return dataclasses.replace(result, seconds=time.perf_counter() - t0)


def _fit(model: FitModel, scan: np.ndarray, index: ScanIndex, cfg: FitConfig) -> FitResult:
    """One fit of the model to the scan (`project_scan`), from the subsamples that `cfg.seed` draws."""
    rng = np.random.default_rng(cfg.seed)
    coarse = scan[rng.choice(len(scan), min(cfg.coarse_points, len(scan)), replace=False)]
    fine = scan[rng.choice(len(scan), min(cfg.fine_points, len(scan)), replace=False)]
    # trust radii: annealed over the coarse and fine stages, the last two iterations at the final radius
    n_total = cfg.coarse_iterations + cfg.fine_iterations
    radii = np.r_[np.geomspace(*cfg.trust_radius, n_total - 2), [cfg.trust_radius[1]] * 2]
    n_facing = min(cfg.facing_iterations, cfg.coarse_iterations)
    facing_radii, coarse_radii = radii[:n_facing], radii[n_facing:cfg.coarse_iterations]
    fine_radii = radii[cfg.coarse_iterations:]
    rigid = [True] * cfg.rigid_iterations
    n_verts = model.template.n_verts
    vertices = (None if cfg.coarse_vertices is None or cfg.coarse_vertices >= n_verts else
                np.sort(rng.choice(n_verts, cfg.coarse_vertices, replace=False)))
    coarse_stage = _Stage.of(coarse, vertices=vertices)

    # facing: start the coarse stage from each candidate, continue the one with the lower energy
    best = None
    height = scan_height(scan)
    for yaw in facing_candidates(coarse, model.profile.widest_axis):
        state, _, energy, _ = _iterate(model, _initial_state(model, coarse, yaw, height), coarse_stage, facing_radii,
                                       cfg, rigid)
        if best is None or energy < best[1]:
            best = (state, energy)
    s, _, _, _ = _iterate(model, best[0], coarse_stage, coarse_radii, cfg)
    s, posed, _, converged = _iterate(model, s, _Stage.of_index(fine, index), fine_radii, cfg, fine=True)

    score = chamfer(posed.verts, index)
    ok = converged and score.chamfer_mm <= cfg.max_fit_chamfer_mm
    message = "" if ok else (f"fit Chamfer {score.chamfer_mm:.1f} mm exceeds {cfg.max_fit_chamfer_mm} mm"
                             if score.chamfer_mm > cfg.max_fit_chamfer_mm else "energy still decreasing")
    pose = np.zeros(model.template.n_joints * 3 + 3)
    aa = pose[:-3].reshape(-1, 3)
    aa[model.bones] = _rotation_log(s.rot)
    pose[-3:] = s.transl
    x0 = model.mean + model.basis @ s.betas
    yaw = float(np.degrees(Rotation.from_matrix(s.rot[0]).as_euler("zyx")[0]))
    k = model.space.n_components
    return FitResult(betas=s.betas[:k], pose=pose, translation=s.transl.copy(), x0=x0, posed=posed.verts,
                     fit_chamfer_mm=float(score.chamfer_mm),
                     iterations=n_facing + cfg.coarse_iterations + cfg.fine_iterations,
                     converged=bool(ok), seconds=0.0, yaw_deg=yaw, message=message,
                     lengths_m=s.betas[k:] * (model.config.bone_length_sd or 0.0))
