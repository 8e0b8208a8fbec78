"""Final fit of a registration to its scan: pose, shape coefficients and per-vertex canonical offsets.

The registration X' (V, 3, canonical) and its pose theta come from g and f; neither was fitted to the scan
after f changed the shape. This stage refines them, in the SMPL+D / coregistration tradition:

    X = X' + B beta + D,        posed = LBS(X, theta)

with B beta the whitened shape components of the fit model it is given (`fit_model`: shape freedom while the
pose is fitted; a round's is its space widened by what the space misses of R_DEFORM's registrations,
`round_steps.widen_final_space`, and the template's segment lengths) and D (V, 3) free per-vertex offsets in
the canonical pose.
It alternates:

1. pose step: a few Levenberg-Marquardt iterations of g's energy (`fit_energy` module doc: robust two-way
   point-to-plane terms, holes carry no penalty, outliers down-weighted; g's priors at their fine-stage
   strength) over theta and beta, D fixed (`fit._iterate`); the first pose step of a pass runs more
   iterations (`first_pose_iterations`): g's pose was fitted to X0, not to the shape it now starts from;
2. offset step, theta fixed and the bones' transforms frozen (so a canonical offset D_v moves its posed vertex
   by exactly B_v D_v, B_v = sum_g w_g(v) R_g): repeated solves of

       (I + R) D_new = Delta,     R = w_lap L^T L + w_off I,

   L the template's uniform graph Laplacian. Delta (`_offset_targets`) moves each vertex's offset along its
   normal by the weighted mean point-to-plane distance of its matches (both directions, the same weights as
   g) and keeps the rest; so each solve pulls the surface onto the scan while smoothing the offsets, and
   repeated solves let smooth offsets (a stretch, a bulge) build up across the surface from where the scan
   sees them. The matrix depends only on the template and the weights: one factorization (`OffsetSolver`)
   serves every scan and solve. Correspondences are recomputed every `solves_per_match` solves;
   over-relaxation speeds up the build-up.

A last pose step fits the pose to the shape that is returned. The alternation runs in `passes`: a pass after
the first goes on from the last one's shape X, split anew as X = P + D with P its orthogonal projection on the
space, so that the offsets' smoothness and size are measured from a shape of the space instead of from X'
(whose detail, e.g. a deformer's sliding, the first pass keeps wherever the scan says nothing), and with the
betas' steps held by a stronger prior.

Dimension letters: V vertices, P scan points, G optimized bone groups, K components.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.spatial.transform import Rotation

from bliss_core import fit, fit_energy, fit_model, poisson
from bliss_core.chamfer import ScanIndex
from bliss_core.errors import ConfigError
from bliss_core.shape_space import project, reconstruct

__all__ = ["FinalFitConfig", "FinalFitResult", "OffsetSolver", "final_fit", "uniform_laplacian"]


@dataclass(frozen=True)
class FinalFitConfig:
    """Settings of the final fit. Lengths in metres."""

    enabled: bool = True
    """False: the registration is the deformer's X' as it is (rounds written before this stage existed)."""
    alternations: int = 2
    """Offset steps of each pass, each after a pose step (a last pose step follows the last offset step of the
    last pass)."""
    pose_iterations: int = 2
    """Levenberg-Marquardt iterations of each pose step after the first."""
    first_pose_iterations: int | None = 4
    """Levenberg-Marquardt iterations of each pass's first pose step, which fits g's pose to a shape it was not
    fitted to (the deformer's X'). 4 instead of 2: paper preset, round 1, the registration 1.269 -> 1.231 cm
    centred mean, worst posed 1.39 -> 1.13 cm, +0.09 s a scan (docs/BENCHMARKS.md, "The first pose step of the
    final fit"); None: `pose_iterations` (as rounds recorded before it)."""
    offset_iterations: int = 3
    """Correspondence searches of each offset step (each followed by `solves_per_match` solves)."""
    solves_per_match: int = 5
    """Offset solves per correspondence search (the solves are cheap, the nearest-neighbour searches are not)."""
    relaxation: float = 1.6
    """Step of each offset solve towards its solution, (0, 2): above 1 (over-relaxation) speeds up the slow
    build-up of smooth offsets (stretches) over the solves."""
    passes: int = 1
    """Fits in sequence. Each after the first goes on from where the last ended, its shape split anew into the
    space's projection of it and offsets D from that projection: D's smoothness and size are then measured from
    a shape of the space, not from the deformer's X' (whose detail the first pass keeps where the scan says
    nothing), and the betas' steps are held (`restart_shape_prior`). One since g's fine stage holds the betas'
    prior (`FitConfig.fine_shape_prior_scale`): a second pass then costs accuracy and time (docs/BENCHMARKS.md,
    "A prior that holds")."""
    restart_shape_prior: float = 30.0
    """Shape prior (on the betas' change) of the passes after the first, relative to g's fine-stage one."""
    fit_betas: bool = True
    """Let the space's shape coefficients move with the pose (else the pose steps fit only the pose)."""
    residual_components: int = 32
    """Components added to the shape coefficients of the pose steps where the round trains a deformer: the
    principal directions of what the round's space misses of R_DEFORM's manual registrations
    (`shape_space.widen_shape_space`; at most one per registration), learned with f from the same pairs. Only
    with `fit_betas`. 32: round-1 conditions, the registration's centred median 1.34 -> 1.26 cm on the small
    preset (20 directions, all there are), 1.17 -> 1.06 on the paper preset (docs/BENCHMARKS.md, "What the
    space misses of R_DEFORM"); 0: the space alone (rounds recorded before)."""
    calibration_components: int = 200
    """Where the round trains a deformer: the registration is calibrated after the final fit (`calibration`: a
    ridge from its coordinates in the principal directions of its training pairs' bodies to its error, learned
    from cross-fitted registrations of f's training pairs and from pairs made of earlier rounds' registrations).
    The directions: this many at most for the manual pairs, and one more for each made pair
    (`calibration_made_pairs`; at most one per pair in all). 200: all there are at paper scale (199); 0: none
    (rounds recorded before). Measured in docs/BENCHMARKS.md, "The calibration of the registrations"."""
    calibration_made_pairs: int = 1000
    """Beside the manual pairs, the calibration also learns from pairs made from registrations that earlier rounds
    accepted, this many at most (`calibration.made_scan`: each posed in a manual pair's pose and scanned with that
    pair's scan; round 1 has none). 0: the manual pairs alone (rounds recorded before). 1000: all there are at
    paper scale (790-895 in round 2); there, at k = 11, the registration goes 1.082 -> 0.935 cm centred on the 229
    eval scans with 400 and 0.910 with all 790 (docs/BENCHMARKS.md, "Pairs made from the round's registrations"
    and "Made pairs at k = 11"); each costs a registration."""
    laplacian_weight: float = 300.0
    """w_lap: smoothness of the offsets (larger: offsets vary more slowly over the surface)."""
    offset_weight: float = 0.01
    """w_off: size of the offsets (larger: closer to X' + B beta)."""
    radius: float = 0.02
    """Trust radius of the model -> scan terms: vertices farther than this from the scan carry no penalty."""
    points: int = 10000
    """Scan points of the scan -> model terms (a deterministic subset; the model -> scan terms use all)."""
    seed: int = 0

    def __post_init__(self):
        if not isinstance(self.enabled, bool):
            raise ConfigError(f"final fit config: enabled must be true or false, got {self.enabled!r}")
        if not isinstance(self.passes, int) or self.passes < 1:
            raise ConfigError(f"final fit config: passes must be a positive integer, got {self.passes!r}")
        counts = ("alternations", "pose_iterations", "offset_iterations", "solves_per_match", "points",
                  "residual_components", "calibration_components", "calibration_made_pairs")
        for name in counts + (() if self.first_pose_iterations is None else ("first_pose_iterations",)):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 0:
                raise ConfigError(f"final fit config: {name} must be a non-negative integer, got "
                                  f"{getattr(self, name)!r}")
        if not 0 < self.relaxation < 2:
            raise ConfigError(f"final fit config: relaxation must be in (0, 2), got {self.relaxation!r}")
        for name in ("laplacian_weight", "offset_weight", "radius", "restart_shape_prior"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"final fit config: {name} must be > 0, got {getattr(self, name)!r}")


@dataclass(frozen=True, eq=False)
class FinalFitResult:
    """The refined registration. Arrays in metres; `pose` is the template's pose vector (J*3 + 3)."""

    verts: np.ndarray  # (V, 3) canonical X = X' + B beta + D
    pose: np.ndarray  # (J*3 + 3,)
    posed: np.ndarray  # (V, 3) X posed with `pose` (the optimized bones; others keep zero rotation)
    offsets: np.ndarray  # (V, 3) D
    betas: np.ndarray  # (FitModel.n_shape,) whitened, relative to X' (after more than one pass: the space's
    # coefficients' change, the segment lengths' share in D)
    seconds: float


def uniform_laplacian(faces: np.ndarray, n_verts: int) -> sp.csr_matrix:
    """(V, V) uniform graph Laplacian L = I - D^-1 A of a triangle mesh: (L x)_v = x_v - mean of its neighbours."""
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    adj = sp.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n_verts, n_verts)).tocsr()
    adj = ((adj + adj.T) > 0).astype(np.float64)
    degree = np.asarray(adj.sum(axis=1)).ravel().clip(1)
    return (sp.identity(n_verts, format="csr") - sp.diags(1.0 / degree) @ adj).tocsr()


def _at_shape(model: fit.FitModel, verts: np.ndarray, shape_free: bool) -> fit.FitModel:
    """A shallow copy of a fit model whose shape at betas = 0 is `verts` (V, 3); its betas move along the same
    components (zero basis when not `shape_free`)."""
    m = copy.copy(model)
    m.mean = np.asarray(verts, np.float64)
    m.joint_mean = np.asarray(model.template.joint_regressor[model.bones] @ verts)
    if not shape_free:
        m.basis = np.zeros_like(model.basis)
        m.joint_basis = np.zeros_like(model.joint_basis)
    return m


def _state_of(model: fit.FitModel, pose: np.ndarray, betas: np.ndarray) -> fit_model._State:
    aa = np.asarray(pose, np.float64)[:-3].reshape(-1, 3)[model.bones]
    return fit_model._State(Rotation.from_rotvec(aa).as_matrix(), np.array(pose[-3:], np.float64), betas.copy())


def _pose_of(model: fit.FitModel, state: fit_model._State) -> np.ndarray:
    pose = np.zeros(model.template.n_joints * 3 + 3)
    pose[:-3].reshape(-1, 3)[model.bones] = Rotation.from_matrix(state.rot).as_rotvec()
    pose[-3:] = state.transl
    return pose


class OffsetSolver:
    """The factorized normal equations of the offset step for one template and setting (module doc, step 2):
    (I + R) D = Delta, R = w_lap L^T L + w_off I. Build it once per template and reuse it for every scan."""

    def __init__(self, faces: np.ndarray, n_verts: int, config: FinalFitConfig):
        lap = uniform_laplacian(np.asarray(faces), n_verts)
        regularizer = config.laplacian_weight * (lap.T @ lap) + config.offset_weight * sp.identity(n_verts)
        self.key = self.key_of(faces, n_verts, config)
        self._factor = poisson.factorize((sp.identity(n_verts) + regularizer).tocsr())

    @staticmethod
    def key_of(faces: np.ndarray, n_verts: int, config: FinalFitConfig) -> tuple:
        """What the factorization depends on."""
        return (n_verts, hashlib.sha256(np.ascontiguousarray(faces).tobytes()).hexdigest(),
                config.laplacian_weight, config.offset_weight)

    def solve(self, delta: np.ndarray) -> np.ndarray:
        """D (V, 3) for the per-vertex targets Delta (V, 3)."""
        return self._factor.solve(delta)


def _offset_targets(posed: np.ndarray, normals: np.ndarray, blended: np.ndarray, match: "fit_energy._Match",
                    scan: np.ndarray, offsets: np.ndarray, cfg: FinalFitConfig,
                    fit_cfg: fit.FitConfig) -> np.ndarray:
    """Delta (V, 3): per-vertex offsets that put each vertex on the scan's tangent plane (module doc, step 2).

    posed, normals (V, 3): the posed registration and its vertex normals; blended (V, 3, 3): B_v; match: its
    nearest neighbours both ways with the scan; scan (P, 3): the scan points of the scan -> model terms.
    A canonical offset d moves its posed vertex along the normal by a . d, a = B_v^T n. Each model -> scan
    match (vertex within the trust radius) and each scan -> model match (robust weight) asks for the signed
    move delta = -n . (p - s) onto the plane through the scan point s. A vertex's target is its offset moved
    along a by the weighted mean of its deltas (scaled down when its only evidence is down-weighted scan
    points); across a (sliding along the surface) the data say nothing, so the target keeps what the earlier
    solves built up there: smooth offsets drag a vertex along with its neighbours (a stretch builds up over
    the solves). Anchoring that part at the start of each step instead cost 0.25 cm median (bm_decompose).
    """
    n_verts = len(posed)
    near = np.flatnonzero(match.model_dist < cfg.radius)
    nn = match.scan_nn
    vert = np.concatenate([near, nn])
    w = np.concatenate([np.full(len(near), 1.0 / max(len(near), 1)),
                        fit_energy._geman_mcclure_weights(match.scan_dist, fit_cfg.robust_scale * cfg.radius)
                        / len(scan)])
    target = np.concatenate([match.model_target[near], scan])
    delta = -np.einsum("ni,ni->n", normals[vert], posed[vert] - target)  # (R,) signed distance to the plane
    weight = np.bincount(vert, w, n_verts)  # (V,)
    mean_delta = np.bincount(vert, w * delta, n_verts) / weight.clip(1e-300)
    confidence = np.minimum(1.0, weight * max(len(near), 1))  # 1: at least one full-weight match
    a = np.einsum("vji,vj->vi", blended, normals)  # (V, 3) B_v^T n_v
    # Delta = D + a t with a . (Delta - D) = confidence * mean delta
    return offsets + a * (confidence * mean_delta / np.einsum("vi,vi->v", a, a))[:, None]


def final_fit(model: fit.FitModel, verts, pose, points, config: FinalFitConfig | None = None,
              solver: OffsetSolver | None = None, index: ScanIndex | None = None) -> FinalFitResult:
    """Refine a registration (canonical `verts` (V, 3), `pose` (J*3 + 3,)) to scan `points` (P, 3), all in the
    pipeline frame (metres, z up). `model` is the round's fit model (template, shape space, g's settings);
    `solver` (`OffsetSolver` of the template and config) and `index` (`ScanIndex` of the points) may be passed
    to reuse a factorization and a KD-tree. Deterministic."""
    t0 = time.perf_counter()
    cfg = config or FinalFitConfig()
    fit_cfg = model.config
    scan = fit._check_scan(points)
    start = np.asarray(verts, np.float64)
    if solver is None or solver.key != OffsetSolver.key_of(model.faces, len(start), cfg):
        solver = OffsetSolver(model.faces, len(start), cfg)
    rng = np.random.default_rng(cfg.seed)
    subset = scan[rng.choice(len(scan), min(cfg.points, len(scan)), replace=False)]
    stage = fit_energy._Stage.of_index(subset, index if index is not None else ScanIndex(scan))
    state = _state_of(model, pose, np.zeros(model.n_shape))
    final, offsets = _fit_pass(model, start, np.zeros_like(start), state, stage, subset, solver, cfg, fit_cfg,
                               cfg.passes == 1)
    betas = state.betas.copy()
    held = dataclasses.replace(fit_cfg, shape_prior_weight=fit_cfg.shape_prior_weight * cfg.restart_shape_prior)
    for later in range(1, cfg.passes):
        # the same shape, split anew: its projection on the space, and offsets from it
        base = reconstruct(model.space, project(model.space, final))
        state.betas = np.zeros(model.n_shape)
        final, _ = _fit_pass(model, base, final - base, state, stage, subset, solver, cfg, held,
                             later == cfg.passes - 1)
    if cfg.passes > 1:  # X = X' + B beta + D: beta the change of the space's coefficients, D what they miss
        k = model.space.n_components
        betas = np.zeros(model.n_shape)  # (the segment lengths' share is in D)
        betas[:k] = project(model.space, final) - project(model.space, start)
        offsets = final - start - model.basis @ betas
    posed = fit_model._evaluate(_at_shape(model, final, False), state).verts
    return FinalFitResult(verts=final, pose=_pose_of(model, state), posed=posed, offsets=offsets,
                          betas=betas, seconds=time.perf_counter() - t0)


def _fit_pass(model, base, offsets, state, stage, subset, solver, cfg, fit_cfg, last: bool):
    """One pass of the final fit (module doc) from canonical `base` + `offsets` (V, 3 each) and `state` (updated
    in place: pose, and betas relative to `base` + `offsets`, held by the priors of g's fine stage with
    `fit_cfg`'s weights); returns the shape base + D + B beta and the offsets D. A pass that is not the `last`
    ends with its last offset step (the next pass starts with a pose step)."""
    m = _at_shape(model, base + offsets, cfg.fit_betas)
    first = cfg.pose_iterations if cfg.first_pose_iterations is None else cfg.first_pose_iterations
    for step in range(cfg.alternations + 1):
        iterations = first if step == 0 else cfg.pose_iterations
        if iterations and (last or step < cfg.alternations):
            new, _, _, _ = fit._iterate(m, state, stage, [cfg.radius] * iterations, fit_cfg, fine=True)
            state.rot, state.transl, state.betas = new.rot, new.transl, new.betas
        if step == cfg.alternations:
            break
        # offsets at the current pose, the betas folded into the shape they act on; the bones' transforms stay
        # as they are (joints included), so a canonical offset D_v moves its posed vertex by exactly B_v D_v
        shaped = base + m.basis @ state.betas
        posed = fit_model._evaluate(_at_shape(model, shaped + offsets, False), state)
        blended = posed.blended  # (V, 3, 3) B_v
        fixed = posed.verts - np.einsum("vij,vj->vi", blended, shaped + offsets)  # (V, 3) the rest of LBS
        for _ in range(cfg.offset_iterations):
            verts_posed = np.einsum("vij,vj->vi", blended, shaped + offsets) + fixed
            normals = fit_model.vertex_normals(verts_posed, model.faces, model.vertex_faces)
            match = fit_energy._match(verts_posed, stage)
            for solve in range(cfg.solves_per_match):
                if solve:  # the same correspondences, the vertices where the last solve put them
                    verts_posed = np.einsum("vij,vj->vi", blended, shaped + offsets) + fixed
                solved = solver.solve(_offset_targets(verts_posed, normals, blended, match, subset, offsets,
                                                      cfg, fit_cfg))
                offsets = offsets + cfg.relaxation * (solved - offsets)
        m = _at_shape(model, base + offsets, cfg.fit_betas)
    return base + offsets + m.basis @ state.betas, offsets
