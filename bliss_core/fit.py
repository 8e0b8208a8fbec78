"""Projection g(S): fit pose and shape coefficients of the PCA body model to a raw scan.

The model: X0(beta) = mean + sum_k beta_k sigma_k c_k (whitened betas), posed by LBS with the template's
skeleton. Only the bones that matter for an A-posed scan are optimized (`FIT_BONES`); every other bone keeps
a zero local rotation, so it moves rigidly with its nearest optimized ancestor, and its skinning weight is
summed into that ancestor's group: skinning becomes a (V x G) weight matrix over G = 20 groups.

Energy, minimized by Levenberg-Marquardt with an analytic Jacobian and correspondences recomputed every
iteration (coarse-to-fine scan subsets):
  - model -> scan: point-to-plane residuals n_v . (v - s_nn(v)) for model vertices within a trust radius of
    the scan (annealed); vertices the scanner could not see (holes) carry no penalty;
  - scan -> model: point-to-plane residuals n_v(s) . (v(s) - s) for scan points, robust (Geman-McClure), which
    tolerates outliers;
  - priors: local rotations near the A-pose, the root upright, whitened betas near zero.
Parameter updates of a bone are rotations delta (axis-angle, world axes) about its current posed joint,
applied to its whole subtree: d v / d delta_b = -[u_b]_x with u_b = sum_{g in subtree(b)} w_g(v) (A_g v - p_b).

The facing direction is unknown: the scan's horizontal principal axis gives the left-right axis up to a
half turn; both candidates are tried briefly and the better one is continued.

The start of each candidate is searched, not the mean body in the A-pose (which failed on the tails: a 2.05 m
body fitted ~1.75 m tall with its arms on the torso): the betas of smallest norm whose A-posed body has the
scan's height (`_height_betas`), a horizontal placement by a grid search of a capped two-sided Chamfer
(`_horizontal_shift`), and each upper arm's angle below horizontal from ARM_DOWN_DEG (`_choose_arm_angles`).
The first (rigid) iterations then move the body as a whole only, and beta steps are capped, so that an early
misalignment is not absorbed by the shape. `benchmarks/bm_tails.py` is the probe of these failures.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np
from pykdtree.kdtree import KDTree
from scipy.spatial.transform import Rotation

from bliss_core.errors import ConfigError, ScanError, TemplateError
from bliss_core.shape_space import ShapeSpace
from bliss_core.template import Template

FIT_BONES = (
    "root", "spine05", "spine03", "spine01", "neck01", "head", "clavicle.L", "clavicle.R",
    "upperarm01.L", "upperarm01.R", "lowerarm01.L", "lowerarm01.R", "wrist.L", "wrist.R",
    "upperleg01.L", "upperleg01.R", "lowerleg01.L", "lowerleg01.R", "foot.L", "foot.R",
)


@dataclass(frozen=True)
class FitConfig:
    """Settings of the projection g(S). Lengths in metres, angles in degrees."""

    coarse_points: int = 3000  # scan points used in the first iterations (and the facing search)
    fine_points: int = 10000  # scan points used afterwards
    facing_iterations: int = 6  # coarse iterations run from each facing candidate before one is chosen
    coarse_iterations: int = 16  # iterations on the coarse scan subset, the facing ones included
    fine_iterations: int = 8
    trust_radius: tuple[float, float] = (0.15, 0.02)  # model->scan inclusion radius, annealed start -> end
    robust_scale: float = 0.5  # Geman-McClure scale of the scan->model residuals, relative to the trust radius
    residual_scale: float = 0.005  # residuals are measured in units of this (typical scan noise)
    pose_prior_deg: float = 12.0  # spread of each limb bone's rotation around the A-pose
    trunk_prior_deg: float = 5.0  # spread for spine, neck, head and clavicles, which vary little
    pose_prior_weight: float = 0.5
    fine_prior_scale: float = 0.1  # priors are scaled by this in the fine stage (they guide, then let go)
    rigid_iterations: int = 2  # first iterations move only the body as a whole (translation, root rotation)
    max_rotation_step: float = 0.25  # radians: a larger step is scaled down (a trust region on rotations)
    max_shape_step: float | None = 1.0  # whitened units: a longer step of the betas is scaled down (a trust
    # region); None: no cap (as rounds recorded before it ran)
    upright_prior_weight: float = 1.0
    shape_prior_weight: float = 0.02  # on whitened betas (units of each component's std)
    damping: float = 1e-3  # initial Levenberg-Marquardt damping, relative to the diagonal
    tolerance: float = 0.05  # relative energy change in the last iteration that counts as converged
    max_fit_chamfer_mm: float = 25.0  # a fit whose Chamfer exceeds this is flagged as not converged
    seed: int = 0

    def __post_init__(self):
        for name in ("coarse_points", "fine_points", "facing_iterations", "coarse_iterations", "fine_iterations"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"fit config: {name} must be >= 1, got {getattr(self, name)}")
        for name in ("robust_scale", "residual_scale", "pose_prior_deg", "max_fit_chamfer_mm"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"fit config: {name} must be > 0, got {getattr(self, name)}")
        if self.max_shape_step is not None and not self.max_shape_step > 0:
            raise ConfigError(f"fit config: max_shape_step must be > 0 or null (no cap), got {self.max_shape_step}")
        if not (self.trust_radius[0] >= self.trust_radius[1] > 0):
            raise ConfigError(f"fit config: trust_radius must be (start >= end > 0), got {self.trust_radius}")


@dataclass(frozen=True)
class FitResult:
    """Outcome of one projection. Arrays in metres; `pose` is the template's full pose vector (J*3 + 3)."""

    betas: np.ndarray  # (K,) whitened
    pose: np.ndarray  # (J*3 + 3,)
    translation: np.ndarray  # (3,) root translation (also the last 3 entries of `pose`)
    x0: np.ndarray  # (V, 3) canonical PCA fit
    posed: np.ndarray  # (V, 3) posed model, in the scan's frame
    fit_chamfer_mm: float  # two-sided mean Chamfer of `posed` against the whole scan
    iterations: int
    converged: bool
    seconds: float
    yaw_deg: float
    message: str = ""


@dataclass
class FitModel:
    """Everything about (template, shape space) that the fit needs, precomputed once per round."""

    template: Template
    space: ShapeSpace
    config: FitConfig = field(default_factory=FitConfig)

    def __post_init__(self):
        t, s = self.template, self.space
        if s.mean.shape != (t.n_verts, 3):
            raise TemplateError(f"shape space has {s.mean.shape[0]} vertices, template {t.name!r} has {t.n_verts}: "
                                "they must share the template's topology")
        names = list(t.bone_names)
        self.bones = np.array([names.index(b) for b in FIT_BONES])
        # group of each of the J bones: its nearest optimized ancestor (or itself)
        is_fit = {int(b): g for g, b in enumerate(self.bones)}
        group = np.empty(t.n_joints, dtype=np.int64)
        for j in range(t.n_joints):
            a = j
            while a not in is_fit:
                a = int(t.parents[a])
            group[j] = is_fit[a]
        self.parent = np.array([-1] + [int(group[t.parents[b]]) for b in self.bones[1:]])
        n_groups = len(self.bones)
        self.weights = np.zeros((t.n_verts, n_groups))
        for j in range(t.n_joints):
            self.weights[:, group[j]] += t.weights[:, j]
        # in_subtree[b, g]: group g moves with bone b
        self.in_subtree = np.eye(n_groups, dtype=bool)
        for g in range(n_groups):
            a = self.parent[g]
            while a >= 0:
                self.in_subtree[a, g] = True
                a = self.parent[a]
        # shape: X0 = mean + basis @ betas, joints likewise (the regressor is linear)
        k = s.n_components
        self.basis = (s.components * s.stddev[:, None]).T.reshape(t.n_verts, 3, k)  # (V, 3, K)
        regressor = t.joint_regressor[self.bones]
        self.joint_mean = np.asarray(regressor @ s.mean)  # (G, 3)
        self.joint_basis = np.stack([regressor @ self.basis[:, :, i] for i in range(k)], axis=-1)  # (G, 3, K)
        a_pose = t.a_pose[: t.n_joints * 3].reshape(t.n_joints, 3)[self.bones]
        self.a_pose_rot = Rotation.from_rotvec(a_pose).as_matrix()  # (G, 3, 3)
        self.a_pose_aa = a_pose
        self.is_trunk = np.array([b.startswith(("spine", "neck", "head", "clavicle")) for b in FIT_BONES])
        self.faces = t.faces
        self.vertex_faces = incidence(t.faces, t.n_verts)


# ---- model evaluation ---------------------------------------------------------------------------------


def _skew(u: np.ndarray) -> np.ndarray:
    out = np.zeros(u.shape + (3,))
    out[..., 0, 1], out[..., 0, 2], out[..., 1, 2] = -u[..., 2], u[..., 1], -u[..., 0]
    return out - np.swapaxes(out, -1, -2)


def _chain(m: FitModel, rot: np.ndarray, joints: np.ndarray, transl: np.ndarray):
    """Global rotations (G,3,3) and translations (G,3) of the optimized bones (see `skinning`)."""
    glob_r = np.empty_like(rot)
    glob_t = np.empty((len(rot), 3))
    for g in range(len(rot)):
        local_t = joints[g] - rot[g] @ joints[g]
        p = m.parent[g]
        if p < 0:
            glob_r[g], glob_t[g] = rot[g], local_t + transl
        else:
            glob_r[g] = glob_r[p] @ rot[g]
            glob_t[g] = glob_r[p] @ local_t + glob_t[p]
    return glob_r, glob_t


def vertex_normals(verts: np.ndarray, faces: np.ndarray, vertex_faces=None) -> np.ndarray:
    """Area-weighted unit vertex normals (V, 3); `vertex_faces` (V x F incidence, sparse) speeds it up."""
    fn = np.cross(verts[faces[:, 1]] - verts[faces[:, 0]], verts[faces[:, 2]] - verts[faces[:, 0]])
    if vertex_faces is None:
        vertex_faces = incidence(faces, len(verts))
    n = vertex_faces @ fn
    return n / np.linalg.norm(n, axis=1, keepdims=True).clip(1e-12)


def incidence(faces: np.ndarray, n_verts: int):
    """Sparse (V, F) matrix with a 1 where vertex v is a corner of face f."""
    import scipy.sparse as sp

    cols = np.repeat(np.arange(len(faces)), 3)
    return sp.csr_matrix((np.ones(faces.size), (faces.ravel(), cols)), shape=(n_verts, len(faces)))


@dataclass
class _State:
    rot: np.ndarray  # (G, 3, 3) local rotations of the optimized bones
    transl: np.ndarray  # (3,)
    betas: np.ndarray  # (K,)

    def copy(self) -> "_State":
        return _State(self.rot.copy(), self.transl.copy(), self.betas.copy())


@dataclass
class _Posed:
    verts: np.ndarray  # (V, 3)
    weighted: np.ndarray  # (G, V, 3) w_g(v) A_g v: the posed vertices are its sum over groups
    glob_r: np.ndarray
    glob_t: np.ndarray
    joints_posed: np.ndarray  # (G, 3)
    joints: np.ndarray  # (G, 3) canonical
    normals: np.ndarray


def _evaluate(m: FitModel, s: _State) -> _Posed:
    x0 = m.space.mean + m.basis @ s.betas
    joints = m.joint_mean + m.joint_basis @ s.betas
    glob_r, glob_t = _chain(m, s.rot, joints, s.transl)
    # weighted[g, v] = w_g(v) (R_g x0_v + t_g)
    weighted = m.weights.T[..., None] * (x0 @ glob_r.transpose(0, 2, 1) + glob_t[:, None])
    verts = weighted.sum(0)
    joints_posed = np.einsum("gij,gj->gi", glob_r, joints) + glob_t
    return _Posed(verts, weighted, glob_r, glob_t, joints_posed, joints,
                  vertex_normals(verts, m.faces, m.vertex_faces))


# ---- residuals and their Jacobian -------------------------------------------------------------------------


def _geman_mcclure_weights(r: np.ndarray, c: float) -> np.ndarray:
    return (c * c / (r * r + c * c)) ** 2


def _vertex_rows(m: FitModel, posed: _Posed) -> np.ndarray:
    """(V, n_params): d(n_v . v)/d(params) for every model vertex v with its posed normal n_v.

    Every residual of the fit is n_v . (v - s) for some vertex v, so its Jacobian row is the row of v.
    Parameter order: translation (3), one rotation increment per optimized bone (G*3), betas (K).
    """
    w, normals = m.weights, posed.normals
    n_verts, n_groups = w.shape
    # u[b, v] = sum_{g in subtree(b)} w_g(v) (A_g v - p_b)
    u = (m.in_subtree @ posed.weighted.reshape(n_groups, -1)).reshape(n_groups, n_verts, 3)
    u -= (m.in_subtree @ w.T)[..., None] * posed.joints_posed[:, None, :]
    n = normals[None]
    rot_rows = np.empty_like(u)  # n.(delta x u) = delta.(u x n); np.cross is slow on small last axes
    rot_rows[..., 0] = u[..., 1] * n[..., 2] - u[..., 2] * n[..., 1]
    rot_rows[..., 1] = u[..., 2] * n[..., 0] - u[..., 0] * n[..., 2]
    rot_rows[..., 2] = u[..., 0] * n[..., 1] - u[..., 1] * n[..., 0]
    rot_rows = rot_rows.transpose(1, 0, 2).reshape(n_verts, -1)
    # shape: d v / d beta = sum_g w_g (R_g basis_v + d t_g / d beta)
    blended_r = (w @ posed.glob_r.reshape(len(m.bones), 9)).reshape(-1, 3, 3)
    rn = np.einsum("vji,vj->vi", blended_r, normals)  # n^T R_blend
    shape_rows = np.einsum("vi,vik->vk", rn, m.basis)
    dt = (w @ _translation_shape_derivative(m, posed).reshape(n_groups, -1)).reshape(n_verts, 3, -1)
    shape_rows += np.einsum("vi,vik->vk", normals, dt)
    return np.concatenate([normals, rot_rows, shape_rows], axis=1)


def _translation_shape_derivative(m: FitModel, posed: _Posed) -> np.ndarray:
    """d t_g / d beta (G, 3, K): t_g = t + sum_{c on the path to g} (R_parent(c) - R_c) j_c, joints linear in beta."""
    return _translation_shape_derivative_of(m, posed.glob_r)


def _translation_shape_derivative_of(m: FitModel, glob_r: np.ndarray) -> np.ndarray:
    n_groups = len(m.bones)
    eye = np.eye(3)
    contrib = np.empty((n_groups, 3, m.joint_basis.shape[-1]))
    for c in range(n_groups):
        parent_r = eye if m.parent[c] < 0 else glob_r[m.parent[c]]
        contrib[c] = (parent_r - glob_r[c]) @ m.joint_basis[c]
    # sum over ancestors-or-self of g
    return np.einsum("cg,cik->gik", m.in_subtree.astype(float), contrib)


def _rotation_log(r: np.ndarray) -> np.ndarray:
    return Rotation.from_matrix(r).as_rotvec()


def _prior_terms(m: FitModel, s: _State, posed: _Posed, cfg: FitConfig):
    """Prior residuals (R,) and their Jacobian rows (R, n_params)."""
    n_groups, k = len(m.bones), len(s.betas)
    n_params = 3 + 3 * n_groups + k
    rows, res = [], []
    # pose prior on bones other than the root: residual = log(R_b) - aa_A (approximate derivative G_parent^T)
    wp = np.sqrt(cfg.pose_prior_weight) / np.where(m.is_trunk[1:], np.radians(cfg.trunk_prior_deg),
                                                   np.radians(cfg.pose_prior_deg))
    aa = _rotation_log(s.rot[1:])
    res.append((wp[:, None] * (aa - m.a_pose_aa[1:])).ravel())
    jac = np.zeros((3 * (n_groups - 1), n_params))
    for b in range(1, n_groups):
        jac[3 * (b - 1):3 * b, 3 + 3 * b:6 + 3 * b] = wp[b - 1] * posed.glob_r[m.parent[b]].T
    rows.append(jac)
    # the root stays upright: horizontal components of its rotated up axis
    wu = np.sqrt(cfg.upright_prior_weight) * 10.0
    up = posed.glob_r[0][:, 2]
    res.append(wu * up[:2])
    jac = np.zeros((2, n_params))
    jac[:, 3:6] = wu * (-_skew(up))[:2]  # d(R(delta) up) = delta x up = -[up]_x delta
    rows.append(jac)
    # betas
    ws = np.sqrt(cfg.shape_prior_weight)
    res.append(ws * s.betas)
    jac = np.zeros((k, n_params))
    jac[:, 3 + 3 * n_groups:] = ws * np.eye(k)
    rows.append(jac)
    return np.concatenate(res), np.concatenate(rows)


@dataclass
class _Linearization:
    energy: float
    hessian: np.ndarray
    gradient: np.ndarray


@dataclass
class _Match:
    """Nearest neighbours both ways between the posed model and a set of scan points (radius-independent)."""

    model_dist: np.ndarray  # (V,) distance of each model vertex to its nearest scan point
    model_target: np.ndarray  # (V, 3) that scan point
    scan_dist: np.ndarray  # (P,) distance of each scan point to its nearest model vertex
    scan_nn: np.ndarray  # (P,)


@dataclass
class _Stage:
    """Scan points of one stage: `points` for the scan -> model terms, `target` (indexed by `tree`) for the
    model -> scan terms (the whole scan in the fine stage, where those terms must be exact)."""

    points: np.ndarray
    target: np.ndarray
    tree: KDTree

    @classmethod
    def of(cls, points: np.ndarray, target: np.ndarray | None = None, tree: KDTree | None = None) -> "_Stage":
        target = points if target is None else target
        return cls(points, target, tree if tree is not None else KDTree(target))


def _match(verts: np.ndarray, stage: _Stage) -> _Match:
    """Nearest neighbours both ways between posed model vertices (V, 3) and a stage's scan points."""
    d, nn = stage.tree.query(verts, k=1)
    d_s, nn_s = KDTree(verts).query(stage.points, k=1)
    return _Match(d, stage.target[nn], d_s, nn_s)


def _linearize(m: FitModel, s: _State, posed: _Posed, match: _Match, scan: np.ndarray, radius: float,
               cfg: FitConfig, need_jacobian: bool = True) -> _Linearization:
    """Energy (and Gauss-Newton normal equations) at a state, for scan points `scan` (this stage's subset)."""
    scale = cfg.residual_scale
    n_verts = len(posed.verts)
    # model -> scan: vertices within the trust radius
    near = np.flatnonzero(match.model_dist < radius)
    r_m = np.einsum("ni,ni->n", posed.normals[near], posed.verts[near] - match.model_target[near]) / scale
    w_m = np.full(len(near), 1.0 / max(len(near), 1))
    # scan -> model: robust
    nn_s = match.scan_nn
    r_s = np.einsum("ni,ni->n", posed.normals[nn_s], posed.verts[nn_s] - scan) / scale
    w_s = _geman_mcclure_weights(match.scan_dist, cfg.robust_scale * radius) / len(scan)
    r_p, j_p = _prior_terms(m, s, posed, cfg)
    energy = float(w_m @ r_m ** 2 + w_s @ r_s ** 2 + r_p @ r_p)
    if not need_jacobian:
        return _Linearization(energy, None, None)
    # every residual's row is its vertex's row: aggregate weights and weighted residuals per vertex
    weight = np.bincount(near, w_m, n_verts) + np.bincount(nn_s, w_s, n_verts)
    weighted_r = np.bincount(near, w_m * r_m, n_verts) + np.bincount(nn_s, w_s * r_s, n_verts)
    used = np.flatnonzero(weight > 0)
    rows = _vertex_rows(m, posed)[used] / scale
    hessian = (rows * weight[used, None]).T @ rows + j_p.T @ j_p
    gradient = rows.T @ weighted_r[used] + j_p.T @ r_p
    return _Linearization(energy, hessian, gradient)


def _apply_step(m: FitModel, s: _State, posed: _Posed, step: np.ndarray) -> _State:
    """New state after translation and world-axis rotation increments about the posed joints."""
    n_groups = len(m.bones)
    out = s.copy()
    out.transl = s.transl + step[:3]
    deltas = Rotation.from_rotvec(step[3:3 + 3 * n_groups].reshape(n_groups, 3)).as_matrix()
    for b in range(n_groups):
        parent_r = np.eye(3) if m.parent[b] < 0 else posed.glob_r[m.parent[b]]
        # R_b <- G_parent^T R(delta) G_parent R_b: a world rotation about the posed joint (see module doc)
        out.rot[b] = parent_r.T @ deltas[b] @ parent_r @ s.rot[b]
    # a root rotation about the posed root joint p0 = t + j0 keeps t unchanged (the joint is the pivot)
    out.betas = s.betas + step[3 + 3 * n_groups:]
    return out


# ---- the fit ---------------------------------------------------------------------------------------------------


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


def scan_height(scan: np.ndarray) -> float:
    """Robust vertical extent (m) of a scan: from its lowest point to its top, the top taken below the few
    highest points (a stray outlier over the head does not count)."""
    z = scan[:, 2]
    rank = len(z) - 1 - min(len(z) - 1, max(2, len(z) // 5000))  # 2e-4 of the points (20 of 100k) above it
    return float(np.partition(z, rank)[rank] - z.min())


def _height_betas(m: FitModel, s: _State, height: float, rounds: int = 2) -> np.ndarray:
    """Whitened betas of smallest norm whose A-posed body (the state's rotations) is `height` tall.

    At fixed rotations the posed vertices are linear in the betas, so the vertical extent (top vertex minus
    bottom vertex) is linear too once those two vertices are chosen: d z_v / d beta = sum_g w_g(v)
    (R_g basis_v + d t_g / d beta)_z. The smallest-norm solution of one linear equation is the prior's most
    likely body of that height (whitened betas: an isotropic Gaussian). Re-chosen extreme vertices, twice.
    """
    betas = s.betas.copy()
    everything = np.arange(m.template.n_verts)
    # the rotations are fixed, so are the global rotations (joints move with the betas, rotations do not)
    glob_r, _ = _chain(m, s.rot, m.joint_mean, s.transl)
    dt = _translation_shape_derivative_of(m, glob_r)  # (G, 3, K)
    for _ in range(rounds):
        z = _posed_subset(m, _State(s.rot, s.transl, betas), everything)[:, 2]
        top, bottom = int(z.argmax()), int(z.argmin())
        grad = []
        for v in (top, bottom):
            r_z = np.einsum("g,gj->j", m.weights[v], glob_r[:, 2, :])  # blended third row
            grad.append(r_z @ m.basis[v] + m.weights[v] @ dt[:, 2, :])
        g = grad[0] - grad[1]
        betas = betas + g * (height - (z[top] - z[bottom])) / max(float(g @ g), 1e-12)
    return betas


def _initial_state(m: FitModel, scan: np.ndarray, yaw: float, height: float | None = None) -> _State:
    """The A-pose turned by `yaw`, standing on the scan's lowest point, centred on the scan horizontally;
    with `height` (m), shaped to that A-posed height (see `_height_betas`), else the mean body."""
    k = m.space.n_components
    rot = m.a_pose_rot.copy()
    rot[0] = Rotation.from_euler("z", yaw).as_matrix()
    s = _State(rot, np.zeros(3), np.zeros(k))
    if height is not None:
        s.betas = _height_betas(m, s, height)
    verts = _posed_subset(m, s, np.arange(m.template.n_verts))
    lo, hi = np.percentile(scan, [1, 99], axis=0)
    s.transl = np.array([(lo[0] + hi[0]) / 2 - (verts[:, 0].min() + verts[:, 0].max()) / 2,
                         (lo[1] + hi[1]) / 2 - (verts[:, 1].min() + verts[:, 1].max()) / 2,
                         scan[:, 2].min() - verts[:, 2].min()])
    if height is not None:  # the searched start (see _horizontal_shift, _choose_arm_angles)
        sub = scan[:: max(1, len(scan) // PLACEMENT_POINTS[1])]
        tree = KDTree(sub)
        s.transl[:2] += _horizontal_shift((verts + s.transl)[:: max(1, len(verts) // PLACEMENT_POINTS[0])], sub, tree)
        _choose_arm_angles(m, s, sub, tree)
    return s


ARM_DOWN_DEG = (30.0, 45.0, 60.0, 70.0)  # initial angles of the upper arms below horizontal that are tried
PLACEMENT_POINTS = (400, 600)  # model vertices and scan points that score a placement


def _posed_subset(m: FitModel, s: _State, index: np.ndarray) -> np.ndarray:
    """Posed positions of the model vertices `index` (no normals: a cheap `_evaluate` for scoring)."""
    x0 = m.space.mean[index] + m.basis[index] @ s.betas
    glob_r, glob_t = _chain(m, s.rot, m.joint_mean + m.joint_basis @ s.betas, s.transl)
    return np.einsum("vg,gvi->vi", m.weights[index], x0 @ glob_r.transpose(0, 2, 1) + glob_t[:, None])


def _capped_chamfer(verts: np.ndarray, scan: np.ndarray, scan_tree: KDTree, cap: float = 0.08) -> np.ndarray:
    """Two-sided mean of squared nearest-neighbour distances, each capped at `cap` (a placement score that a
    far part or a few outliers cannot dominate), for each of B placements of the model: verts (B, n, 3)
    (a subset of the model's vertices). Returns (B,)."""
    n_b, n_v = verts.shape[:2]
    d_m, _ = scan_tree.query(verts.reshape(-1, 3), k=1)
    d_s = np.stack([KDTree(v).query(scan, k=1)[0] for v in verts])
    return np.mean(np.minimum(d_m, cap).reshape(n_b, n_v) ** 2, axis=1) + np.mean(np.minimum(d_s, cap) ** 2, axis=1)


def _choose_arm_angles(m: FitModel, s: _State, scan: np.ndarray, scan_tree: KDTree) -> None:
    """Start each upper arm at the angle of ARM_DOWN_DEG whose posed model overlays the scan best.

    Scan poses hold the arms 30-70 degrees below horizontal; from the A-pose's 45 degrees, an arm held 60+
    degrees down starts 15-20 cm off its scan points, and the iterations pull the hand onto the hips or the
    torso (the pose prior, centred on the A-pose, pulls the same way). One side at a time, the other fixed."""
    names = list(FIT_BONES)
    index = np.arange(0, m.template.n_verts, max(1, m.template.n_verts // PLACEMENT_POINTS[0]))
    for side, sign in (("L", 1.0), ("R", -1.0)):
        g = names.index(f"upperarm01.{side}")
        rots = Rotation.from_rotvec([[0.0, sign * np.radians(a), 0.0] for a in ARM_DOWN_DEG]).as_matrix()
        placed = []
        for r in rots:
            s.rot[g] = r
            placed.append(_posed_subset(m, s, index))
        s.rot[g] = rots[int(np.argmin(_capped_chamfer(np.stack(placed), scan, scan_tree)))]


def _horizontal_shift(verts: np.ndarray, scan: np.ndarray, scan_tree: KDTree, reach: float = 0.2,
                      step: float = 0.1, cap: float = 0.08) -> np.ndarray:
    """(2,) horizontal shift of the model `verts` (a subset) that best overlays `scan`: a grid search
    (+-reach, then a finer grid around the best) of `_capped_chamfer`.

    The bounding-box placement can be 10-25 cm off in depth (a belly, arms across the world axes) and from
    there the Gauss-Newton steps, whose correspondences are wrong, do not find the way: the betas absorb
    the offset instead (a flattened torso)."""
    model_tree = KDTree(verts)
    best = np.zeros(3)
    for h, n in ((step, int(round(reach / step))), (step / 4, 2)):  # 5 x 5 placements, twice
        grid = np.array([best + [dx * h, dy * h, 0.0] for dx in range(-n, n + 1) for dy in range(-n, n + 1)])
        d_m, _ = scan_tree.query((verts[None] + grid[:, None]).reshape(-1, 3), k=1)  # the shift moves the queries
        d_s, _ = model_tree.query((scan[None] - grid[:, None]).reshape(-1, 3), k=1)
        cost = (np.mean(np.minimum(d_m, cap).reshape(len(grid), -1) ** 2, axis=1)
                + np.mean(np.minimum(d_s, cap).reshape(len(grid), -1) ** 2, axis=1))
        best = grid[int(np.argmin(cost))]
    return best[:2]


def facing_candidates(scan: np.ndarray) -> list[float]:
    """Yaw angles (radians) that turn the body's left-right axis (canonical x) onto the scan's widest
    horizontal direction: two candidates, half a turn apart."""
    xy = scan[:, :2] - scan[:, :2].mean(0)
    _, vecs = np.linalg.eigh(xy.T @ xy)
    axis = vecs[:, -1]
    yaw = float(np.arctan2(axis[1], axis[0]))
    return [yaw, yaw + np.pi]


def _free_parameters(m: FitModel, rigid: bool) -> np.ndarray:
    """Indices of the parameters optimized: all, or only the translation and the root rotation (rigid)."""
    n_groups, k = len(m.bones), m.space.n_components
    n_params = 3 + 3 * n_groups + k
    if not rigid:
        return np.arange(n_params)
    return np.r_[0:6]


def _iterate(m: FitModel, s: _State, stage: _Stage, radii, cfg: FitConfig, rigid=()):
    """Levenberg-Marquardt on one stage's scan points, one iteration per trust radius.

    Each iteration linearizes at the current state (correspondences recomputed) and raises the damping until
    a step lowers the energy; rotation steps are capped at `max_rotation_step`. `rigid[i]` true: iteration i
    moves only the body as a whole. Returns (state, posed, energy, converged).
    """
    lam = cfg.damping
    converged = False
    n_rot = 3 * len(m.bones)
    posed = _evaluate(m, s)
    match = _match(posed.verts, stage)
    scan = stage.points
    energy = np.inf
    for i, radius in enumerate(radii):
        lin = _linearize(m, s, posed, match, scan, radius, cfg)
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
            trial_match = _match(trial_posed.verts, stage)
            trial_energy = _linearize(m, trial, trial_posed, trial_match, scan, radius, cfg,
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


def project_scan(model: FitModel, points, config: FitConfig | None = None) -> FitResult:
    """g(S): fit pose and whitened shape coefficients to scan points (P, 3) in the pipeline frame
    (metres, z up, on the floor z=0). Deterministic for the same inputs."""
    from bliss_core.chamfer import ScanIndex, chamfer

    t0 = time.perf_counter()
    cfg = config or model.config
    scan = _check_scan(points)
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
    coarse_stage = _Stage.of(coarse)

    # facing: start the coarse stage from each candidate, continue the one with the lower energy
    best = None
    height = scan_height(scan)
    for yaw in facing_candidates(coarse):
        state, _, energy, _ = _iterate(model, _initial_state(model, coarse, yaw, height), coarse_stage, facing_radii,
                                       cfg, rigid)
        if best is None or energy < best[1]:
            best = (state, energy)
    s, _, _, _ = _iterate(model, best[0], coarse_stage, coarse_radii, cfg)
    fine_cfg = dataclasses.replace(cfg, **{k: getattr(cfg, k) * cfg.fine_prior_scale for k in
                                           ("pose_prior_weight", "upright_prior_weight", "shape_prior_weight")})
    s, posed, _, converged = _iterate(model, s, _Stage.of(fine, scan), fine_radii, fine_cfg)

    score = chamfer(posed.verts, ScanIndex(scan))
    ok = converged and score.chamfer_mm <= cfg.max_fit_chamfer_mm
    message = "" if ok else (f"fit Chamfer {score.chamfer_mm:.1f} mm exceeds {cfg.max_fit_chamfer_mm} mm"
                             if score.chamfer_mm > cfg.max_fit_chamfer_mm else "energy still decreasing")
    pose = np.zeros(model.template.n_joints * 3 + 3)
    aa = pose[:-3].reshape(-1, 3)
    aa[model.bones] = _rotation_log(s.rot)
    pose[-3:] = s.transl
    x0 = model.space.mean + model.basis @ s.betas
    yaw = float(np.degrees(Rotation.from_matrix(s.rot[0]).as_euler("zyx")[0]))
    return FitResult(betas=s.betas, pose=pose, translation=s.transl.copy(), x0=x0, posed=posed.verts,
                     fit_chamfer_mm=float(score.chamfer_mm), iterations=n_facing + cfg.coarse_iterations + cfg.fine_iterations,
                     converged=bool(ok), seconds=time.perf_counter() - t0, yaw_deg=yaw, message=message)
