"""Classical non-rigid registration: the paper's baselines that replace the deformation model (Table 2, ii-iii).

Given the projection g(S) = (betas, pose) of a scan and its canonical PCA fit X0, the baselines pose X0,
Y0 = LBS(X0, pose), move every posed vertex freely, Y = Y0 + D, to fit the scan under a two-sided Chamfer
energy with one regularizer, and un-pose the result back to the canonical frame:

    E(Y) = w_m / V  sum_v |y_v - s_nn(v)|^2                       (model -> scan)
         + w_s / P' sum_p |y_nn(p) - s_p|^2                       (scan -> model, P' scan points)
         + lambda / V  sum_v |y_v - y0_v|^2                       BASELINE 1, kind="displacement"
         + lambda / E  sum_(i,j) (|y_i - y_j| - |y0_i - y0_j|)^2  BASELINE 2, kind="edge" (E template edges)

The rest edge lengths are those of the posed X0 (the variable is the offset field D on the posed vertices, so
D = 0 has zero penalty and a scan that X0 already fits is left unchanged).

Solver (alternating, every step lowers E for the current correspondences):
1. correspondences: each posed vertex queries the scan's KD-tree (built once, on every scan point); a KD-tree
   is built on the posed vertices and a fixed subsample of P' scan points queries it. Robust trimming: a
   match longer than `max_distance_m` is dropped in both directions, and the `trim_fraction` farthest
   scan points are dropped from the scan -> model term (outliers, clutter). Both data terms are then
   per-vertex quadratics: sum_v a_v |y_v - c_v|^2 + const.
2. edge directions (kind="edge"): (|e| - l)^2 = min over unit u of |e - l u|^2, so with u_ij fixed to the
   current direction of edge (i, j) the edge term is quadratic in Y (the local step of as-rigid-as-possible
   solvers; an exact majorizer of the edge term).
3. global step: the minimizer of the quadratic, one sparse solve with three right-hand sides,
       (diag(a) + lambda_d I + lambda_e B^T B) Y = a c + lambda_d Y0 + lambda_e B^T (l o u),
   B the (E, V) edge incidence matrix (B^T B the graph Laplacian). Only diag(a) changes between iterations:
   the first matrix is factored by CHOLMOD, later ones are solved by conjugate gradients warm-started at the
   current Y and preconditioned with that factor (about 6 steps; refactored when CG needs more than 12).
   For the displacement kind the matrix is diagonal and the step is a per-vertex weighted average.
Repeat until the RMS vertex move of an iteration is below `tolerance_m`, or for `iterations`.

Why this solver and not Adam on the Chamfer loss: it stops in a fraction of the iterations for the same or a
better canonical v2v (measured: docs/BENCHMARKS.md, "Figures behind design choices").

Un-posing: the vertex correspondence is known, so each vertex is un-posed with its own blended transform of
X0, T_v = sum_j W[v, j] A_j = [M_v | t_v]:  x'_v = T_v^-1 (y0_v + d_v) = x0_v + M_v^-1 d_v.
So `posed` is exactly the LBS of `canonical` with X0's joints (`NonRigidResult.joints`). Posing `canonical`
with `skinning.pose_verts` instead regresses the joints from `canonical` itself; the anny-7k joint regressor
has large cancelling weights (L1 norm up to ~1,400 per joint), so a few millimetres of per-vertex offsets
move some joints by centimetres, and that posed mesh misses the scan (docs/BENCHMARKS.md). Re-pose a
baseline's result with X0's joints.

Dimension letters: V vertices, F faces, E edges, J joints, P scan points (P' after subsampling).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from pykdtree.kdtree import KDTree

from bliss_core import skinning
from bliss_core.chamfer import ScanIndex, as_points, chamfer, kdtree_threads
from bliss_core.checks import is_int, is_number
from bliss_core.errors import ConfigError, ScanError, TemplateError
from bliss_core.poisson import factorize
from bliss_core.template import Template

__all__ = [
    "KINDS",
    "NonRigidConfig",
    "NonRigidResult",
    "blended_transforms",
    "edge_length_error",
    "mesh_edges",
    "register_nonrigid",
]

KINDS = ("displacement", "edge")
_DEFAULT_WEIGHT = {"displacement": 1.0, "edge": 100.0}


@dataclass(frozen=True)
class NonRigidConfig:
    """Settings of the non-rigid baselines. Lengths in metres. Validated on construction (ConfigError)."""

    kind: str = "displacement"
    """"displacement" (BASELINE 1: small offsets from the posed X0) or "edge" (BASELINE 2: edge lengths of
    the posed X0 preserved)."""
    weight: float | None = None
    """lambda, the weight of the kind's regularizer relative to the data terms (see the module docstring).
    None: the kind's default (1 for "displacement", 100 for "edge": the best canonical v2v of a small sweep
    on the demo collection's eval scans). Larger stays closer to X0."""
    model_to_scan_weight: float = 1.0
    """w_m, weight of the model -> scan Chamfer term."""
    scan_to_model_weight: float = 1.0
    """w_s, weight of the scan -> model Chamfer term."""
    iterations: int = 40
    """Maximum number of outer iterations (correspondences, then one global solve). 0 returns X0."""
    tolerance_m: float = 1e-4
    """Converged when the root-mean-square vertex move of the last iteration is below this."""
    trim_fraction: float = 0.01
    """In [0, 1): share of the (subsampled) scan points farthest from the model left out of the
    scan -> model term at each iteration (outliers, clutter)."""
    max_distance_m: float | None = 0.05
    """Matches longer than this are ignored in both directions (outliers; vertices over scan holes are not
    dragged to the hole's rim). None: no limit."""
    scan_points: int | None = 20000
    """P', the scan points used by the scan -> model term (a fixed random subsample); None: all of them.
    The model -> scan term always queries every scan point."""
    seed: int = 0
    """Seed of the scan subsample."""
    threads: int | None = None
    """OpenMP threads of the KD-tree queries; None keeps the runtime's setting (see `chamfer.kdtree_threads`).
    Use 1 inside a worker that runs one scan per core."""

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ConfigError(f"non-rigid config: kind must be one of {KINDS}, got {self.kind!r}.")
        if self.weight is not None and not _positive(self.weight):
            raise ConfigError(f"non-rigid config: weight must be a positive number or None (the kind's default), "
                              f"got {self.weight!r}.")
        for name in ("model_to_scan_weight", "scan_to_model_weight"):
            value = getattr(self, name)
            if not (is_number(value) and value >= 0):
                raise ConfigError(f"non-rigid config: {name} must be a number >= 0, got {value!r}.")
        if self.model_to_scan_weight + self.scan_to_model_weight <= 0:
            raise ConfigError("non-rigid config: model_to_scan_weight and scan_to_model_weight are both 0; "
                              "at least one data term is needed.")
        if not (is_int(self.iterations) and self.iterations >= 0):
            raise ConfigError(f"non-rigid config: iterations must be an integer >= 0, got {self.iterations!r}.")
        if not _positive(self.tolerance_m):
            raise ConfigError(f"non-rigid config: tolerance_m must be > 0, got {self.tolerance_m!r}.")
        if not (is_number(self.trim_fraction) and 0 <= self.trim_fraction < 1):
            raise ConfigError(f"non-rigid config: trim_fraction must be in [0, 1), got {self.trim_fraction!r}.")
        if self.max_distance_m is not None and not _positive(self.max_distance_m):
            raise ConfigError(f"non-rigid config: max_distance_m must be > 0 or None, got {self.max_distance_m!r}.")
        if self.scan_points is not None and not (is_int(self.scan_points) and self.scan_points >= 1):
            raise ConfigError(f"non-rigid config: scan_points must be a positive integer or None (all points), "
                              f"got {self.scan_points!r}.")
        if not is_int(self.seed):
            raise ConfigError(f"non-rigid config: seed must be an integer, got {self.seed!r}.")
        if self.threads is not None and not (is_int(self.threads) and self.threads >= 1):
            raise ConfigError(f"non-rigid config: threads must be a positive integer or None, got {self.threads!r}.")

    @property
    def penalty_weight(self) -> float:
        """lambda actually used: `weight`, or the kind's default."""
        return float(_DEFAULT_WEIGHT[self.kind] if self.weight is None else self.weight)


def _positive(x) -> bool:
    return is_number(x) and x > 0


@dataclass(frozen=True, eq=False)
class NonRigidResult:
    """Outcome of one non-rigid registration. Arrays in metres."""

    canonical: np.ndarray
    """(V, 3) the registration X' in the canonical pose (template topology and vertex order)."""
    posed: np.ndarray
    """(V, 3) X' posed with the given pose, in the scan's (pipeline) frame: posed X0 + offsets."""
    chamfer_mm: float
    """Two-sided mean Chamfer of `posed` against every scan point (untrimmed, like the fit's)."""
    initial_chamfer_mm: float
    """The same for the posed X0 (the starting point)."""
    seconds: float
    """Wall time of the call."""
    iterations: int
    """Outer iterations run."""
    converged: bool
    """True when the last iteration's RMS vertex move was below `tolerance_m` (False for 0 iterations)."""
    kind: str
    """The config's kind."""
    joints: np.ndarray
    """(J, 3) the canonical joints `posed` was skinned with: those of X0 (template.joints(x0)). To re-pose
    `canonical` consistently, use these joints; joints regressed from `canonical` itself can move by
    centimetres, because the template's joint regressor amplifies per-vertex offsets (see the module doc)."""


# ----------------------------------------------------------------------------------------------------
# Array functions


def mesh_edges(faces) -> np.ndarray:
    """(E, 2) unique undirected edges (i < j, sorted rows) of a triangle mesh's faces (F, 3)."""
    f = np.asarray(faces, dtype=np.int64)
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    n = int(f.max()) + 1 if f.size else 1
    key = np.unique(e[:, 0] * n + e[:, 1])  # one integer per edge: sorted unique rows, much faster than axis=0
    return np.stack([key // n, key % n], axis=1)


def edge_length_error(verts, rest_verts, edges) -> np.ndarray:
    """(E,) |(|v_i - v_j|) - (|r_i - r_j|)| per edge (i, j): how much `verts` (V, 3) stretch `rest_verts`."""
    v, r = np.asarray(verts), np.asarray(rest_verts)
    length = np.linalg.norm(v[edges[:, 0]] - v[edges[:, 1]], axis=1)
    rest = np.linalg.norm(r[edges[:, 0]] - r[edges[:, 1]], axis=1)
    return np.abs(length - rest)


def blended_transforms(template: Template, canonical_verts, pose) -> np.ndarray:
    """(V, 3, 4) per-vertex blended LBS transforms T_v = sum_j W[v, j] A_j (top 3x4 block), with A the bone
    transforms of `pose` and joints regressed from `canonical_verts` (V, 3), as in `skinning.pose_verts`."""
    transforms = skinning.global_transforms(canonical_verts, pose, template.joint_regressor, template.parents)
    # blended[v] = sum_j W[v, j] A_j[:3, :]
    return np.einsum("vj,jk->vk", template.weights,
                     transforms[:, :3, :].reshape(template.n_joints, 12)).reshape(-1, 3, 4)


# ----------------------------------------------------------------------------------------------------
# The solver's steps


@dataclass(frozen=True, eq=False)
class _Problem:
    y0: np.ndarray  # (V, 3) posed X0
    index: ScanIndex  # every scan point (model -> scan)
    points: np.ndarray  # (P, 3) every scan point, in the index's original order
    sub: np.ndarray  # (P', 3) scan points of the scan -> model term
    incidence: sp.csr_matrix  # (E, V) B: +1 at i, -1 at j
    rest: np.ndarray  # (E,) edge lengths of y0
    laplacian: sp.csr_matrix  # (V, V) B^T B
    lam_d: float  # scaled so that the data terms are per-vertex sums (module docstring times V)
    lam_e: float
    w_m: float
    w_s: float  # per scan point, scaled by V / P'


def _data_quadratic(p: _Problem, y: np.ndarray, cfg: NonRigidConfig) -> tuple[np.ndarray, np.ndarray]:
    """The data terms at the current correspondences as sum_v a_v |y_v - c_v|^2 + const: returns a (V,) and
    a c (V, 3)."""
    n_verts = len(y)
    a = np.zeros(n_verts)
    ac = np.zeros((n_verts, 3))
    cap = np.inf if cfg.max_distance_m is None else cfg.max_distance_m
    if p.w_m > 0:
        # 1. model -> scan: each vertex to its nearest scan point
        dist, nn = p.index.query(y, threads=cfg.threads)
        keep = dist <= cap
        a[keep] += p.w_m
        ac[keep] += p.w_m * p.points[nn[keep]]
    if p.w_s > 0:
        # 2. scan -> model: each kept scan point to its nearest vertex
        with kdtree_threads(cfg.threads):
            d2, nn = KDTree(y, leafsize=16).query(p.sub, k=1, sqr_dists=True)
        nn = nn.astype(np.int64)
        keep = d2 <= cap * cap
        n_drop = int(np.floor(cfg.trim_fraction * len(d2)))
        if n_drop:
            keep[np.argpartition(d2, len(d2) - n_drop)[len(d2) - n_drop:]] = False
        a += p.w_s * np.bincount(nn[keep], minlength=n_verts)
        for k in range(3):
            ac[:, k] += p.w_s * np.bincount(nn[keep], weights=p.sub[keep, k], minlength=n_verts)
    return a, ac


class _EdgeSolver:
    """Solves (lam_e L + diag(d)) Y = R for a diagonal d that changes every iteration (the data weights).

    Conjugate gradients on the three columns at once, warm-started at the current Y and preconditioned by a
    CHOLMOD factor of an earlier matrix of the same form: the matrices differ only on the diagonal, so a few
    CG steps suffice; the factor is renewed when CG needs more than `refactor_after` steps. Every CG step
    lowers the quadratic, so an inexact solve is still a descent step of the alternating scheme.
    """

    refactor_after = 12
    max_steps = 200
    rtol = 1e-8

    def __init__(self, laplacian: sp.csr_matrix, lam_e: float):
        self.stiffness = (lam_e * laplacian).tocsr()
        self.factor = None
        self.refactors = 0

    def _refactor(self, diag: np.ndarray) -> None:
        self.factor = factorize((self.stiffness + sp.diags(diag)).tocsr())
        self.refactors += 1

    def solve(self, diag: np.ndarray, rhs: np.ndarray, start: np.ndarray) -> np.ndarray:
        if self.factor is None:
            self._refactor(diag)
            return self.factor.solve(rhs)
        apply = lambda v: self.stiffness @ v + diag[:, None] * v  # noqa: E731
        x = start.copy()
        r = rhs - apply(x)
        goal = self.rtol * np.linalg.norm(rhs, axis=0).clip(1e-300)
        z = self.factor.solve(r)
        p = z.copy()
        rz = (r * z).sum(axis=0)
        for steps in range(1, self.max_steps + 1):
            if (np.linalg.norm(r, axis=0) <= goal).all():
                break
            q = apply(p)
            alpha = rz / (p * q).sum(axis=0).clip(1e-300)
            x += alpha * p
            r -= alpha * q
            z = self.factor.solve(r)
            rz_new = (r * z).sum(axis=0)
            p = z + (rz_new / rz.clip(1e-300)) * p
            rz = rz_new
        if steps > self.refactor_after:
            self._refactor(diag)
        return x


def _global_step(p: _Problem, solver: _EdgeSolver | None, y: np.ndarray, a: np.ndarray,
                 ac: np.ndarray) -> np.ndarray:
    """Minimizer (V, 3) of the data quadratic plus the regularizer with edge directions fixed at `y`."""
    # a tiny proximal term towards the current y keeps the matrix definite when a vertex set has no data
    # (it vanishes at a fixed point, so it does not bias the result)
    eps = 1e-9 * (p.lam_d + p.lam_e + p.w_m + 1.0)
    diag = a + p.lam_d + eps
    rhs = ac + p.lam_d * p.y0 + eps * y
    if solver is None:
        return rhs / diag[:, None]
    # local step: unit direction of every current edge (the rest direction where an edge collapsed)
    vec = p.incidence @ y  # (E, 3) y_i - y_j
    length = np.linalg.norm(vec, axis=1)
    rest_vec = p.incidence @ p.y0
    direction = np.where(length[:, None] > 1e-12, vec / np.maximum(length, 1e-300)[:, None],
                         rest_vec / np.maximum(p.rest, 1e-300)[:, None])
    rhs = rhs + p.lam_e * (p.incidence.T @ (p.rest[:, None] * direction))
    return solver.solve(diag, rhs, y)


def _check_inputs(template, x0, pose, scan_points):
    if not isinstance(template, Template):
        raise ConfigError(f"template must be a bliss_core.template.Template (load_template(path)), "
                          f"got {type(template).__name__}.")
    x0 = as_points(x0, "x0")
    if x0.shape[0] != template.n_verts:
        raise TemplateError(f"x0 has {x0.shape[0]} vertices but template {template.name!r} has "
                            f"{template.n_verts}: pass the PCA fit X0 in the template's topology.")
    try:
        pose = np.asarray(pose, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"pose must be a vector of {template.n_joints * 3 + 3} numbers: {exc}") from None
    if pose.shape != (template.n_joints * 3 + 3,):
        raise ConfigError(f"pose must have shape ({template.n_joints * 3 + 3},) (J*3 axis-angle + 3 translation "
                          f"for template {template.name!r}), got {pose.shape}.")
    if not np.isfinite(pose).all():
        raise ConfigError("pose has NaN or infinite entries; pass the pose of a successful projection g(S).")
    points = as_points(scan_points, "scan points", error=ScanError)
    return x0, pose, points


def register_nonrigid(template: Template, x0, pose, scan_points, config: NonRigidConfig | None = None,
                      ) -> NonRigidResult:
    """A baseline in place of the deformation model: X' from the canonical PCA fit X0, a pose and a scan.

    Args:
        template: the template (skinning weights, joint regressor, skeleton, faces).
        x0: (V, 3) canonical PCA fit, metres (`FitResult.x0`).
        pose: (J*3 + 3,) pose vector that overlays LBS(X0) on the scan (`FitResult.pose`).
        scan_points: (P, 3) scan points in the pipeline frame, metres (`Scan.points`).
        config: `NonRigidConfig` (kind, weights, iterations, trimming...); None: the defaults.
    Returns:
        NonRigidResult: canonical and posed registration, Chamfer before and after, time, iterations.
    Raises:
        TemplateError: x0 not in the template's topology.
        ScanError: scan points empty, not (P, 3) or non-finite (reason "empty", "bad_shape", "non_finite").
        ConfigError: x0 or pose malformed or non-finite; config not a NonRigidConfig.
    Never modifies its arguments; deterministic for the same inputs.
    """
    t0 = time.perf_counter()
    cfg = NonRigidConfig() if config is None else config
    if not isinstance(cfg, NonRigidConfig):
        raise ConfigError(f"config must be a NonRigidConfig, got {type(cfg).__name__}.")
    x0, pose, points = _check_inputs(template, x0, pose, scan_points)
    y0 = skinning.pose_verts(x0, pose, template.weights, template.joint_regressor, template.parents)
    index = ScanIndex(points)
    initial = chamfer(y0, index, threads=cfg.threads).chamfer_mm

    rng = np.random.default_rng(cfg.seed)
    n_sub = len(points) if cfg.scan_points is None else min(cfg.scan_points, len(points))
    sub = points if n_sub == len(points) else points[np.sort(rng.choice(len(points), n_sub, replace=False))]
    edges = mesh_edges(template.faces)
    n_verts, n_edges = len(x0), len(edges)
    rows = np.repeat(np.arange(n_edges), 2)
    incidence = sp.csr_matrix((np.tile([1.0, -1.0], n_edges), (rows, edges.ravel())), shape=(n_edges, n_verts))
    lam = cfg.penalty_weight
    problem = _Problem(
        y0=y0, index=index, points=points, sub=sub, incidence=incidence,
        rest=np.linalg.norm(incidence @ y0, axis=1), laplacian=(incidence.T @ incidence).tocsr(),
        # every term times V: data terms become per-vertex sums (w_s per scan point: V / P')
        lam_d=lam if cfg.kind == "displacement" else 0.0,
        lam_e=lam * n_verts / n_edges if cfg.kind == "edge" else 0.0,
        w_m=float(cfg.model_to_scan_weight), w_s=float(cfg.scan_to_model_weight) * n_verts / n_sub)

    solver = _EdgeSolver(problem.laplacian, problem.lam_e) if problem.lam_e > 0 else None
    y, done, converged = y0, 0, False
    for done in range(1, cfg.iterations + 1):
        a, ac = _data_quadratic(problem, y, cfg)
        y_new = _global_step(problem, solver, y, a, ac)
        step = float(np.sqrt(((y_new - y) ** 2).sum(axis=1).mean()))  # RMS vertex move
        y = y_new
        if step <= cfg.tolerance_m:
            converged = True
            break

    # un-pose with each vertex's own blended transform: x' = x0 + M_v^-1 d_v
    offsets = y - y0
    blended = blended_transforms(template, x0, pose)
    canonical = x0 + np.linalg.solve(blended[..., :3], offsets[..., None])[..., 0]
    final = chamfer(y, index, threads=cfg.threads).chamfer_mm if done else initial
    return NonRigidResult(canonical=canonical, posed=y if done else y0.copy(), chamfer_mm=float(final),
                          initial_chamfer_mm=float(initial), seconds=time.perf_counter() - t0,
                          iterations=int(done), converged=converged, kind=cfg.kind, joints=template.joints(x0))
