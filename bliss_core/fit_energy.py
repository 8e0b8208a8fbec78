"""The energy that g minimizes and its Gauss-Newton normal equations at a state (`_linearize`).

Energy, minimized by Levenberg-Marquardt (`fit._iterate`) with an analytic Jacobian and correspondences
recomputed every iteration (`_match`; coarse-to-fine subsets of the scan and of the model's vertices, `_Stage`):
  - model -> scan: point-to-plane residuals n_v . (v - s_nn(v)) for model vertices within a trust radius of
    the scan (annealed); vertices the scanner could not see (holes) carry no penalty;
  - scan -> model: point-to-plane residuals n_v(s) . (v(s) - s) for scan points, robust (Geman-McClure), which
    tolerates outliers;
  - priors: local rotations near the A-pose, the root upright, whitened betas (and segment lengths) near zero;
    in the fine stage the pose's and the lengths' let go, the betas' holds (`FitConfig.fine_shape_prior_scale`).
The Jacobian is taken with respect to the parameter update of `fit_model` (translation, world-axis rotation
increments about the posed joints, betas).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pykdtree.kdtree import KDTree

from bliss_core.chamfer import ScanIndex
from bliss_core.fit_config import FitConfig
from bliss_core.fit_model import FitModel, _Posed, _rotation_log, _State, _translation_shape_derivative, subtree_sums

# ---- residuals and their Jacobian --------------------------------------------------------------------------


def _skew(u: np.ndarray) -> np.ndarray:
    out = np.zeros(u.shape + (3,))
    out[..., 0, 1], out[..., 0, 2], out[..., 1, 2] = -u[..., 2], u[..., 1], -u[..., 0]
    return out - np.swapaxes(out, -1, -2)


def _geman_mcclure_weights(r: np.ndarray, c: float) -> np.ndarray:
    return (c * c / (r * r + c * c)) ** 2


def _vertex_rows(m: FitModel, posed: _Posed) -> np.ndarray:
    """(V, n_params): d(n_v . v)/d(params) for every model vertex v with its posed normal n_v.

    Every residual of the fit is n_v . (v - s) for some vertex v, so its Jacobian row is the row of v.
    Parameter order: translation (3), one rotation increment per optimized bone (G*3), betas (K).
    """
    w, normals = m.weights, posed.normals
    n_verts, n_groups = w.shape
    rows = np.empty((n_verts, 3 + 3 * n_groups + m.basis.shape[-1]))
    rows[:, :3] = normals
    # u[b, v] = sum_{g in subtree(b)} w_g(v) (A_g v - p_b), A_g v = R_g x0_v + t_g
    u = subtree_sums(m.parent, w.T[..., None] * (posed.x0 @ posed.glob_r.transpose(0, 2, 1) + posed.glob_t[:, None]))
    u -= m.subtree_weights[..., None] * posed.joints_posed[:, None, :]
    # rotation rows, written in place as (V, G, 3): n.(delta x u) = delta.(u x n); np.cross is slow on small axes
    rot_rows, u, n = rows[:, 3:3 + 3 * n_groups].reshape(n_verts, n_groups, 3), u.transpose(1, 0, 2), normals[:, None]
    rot_rows[..., 0] = u[..., 1] * n[..., 2] - u[..., 2] * n[..., 1]
    rot_rows[..., 1] = u[..., 2] * n[..., 0] - u[..., 0] * n[..., 2]
    rot_rows[..., 2] = u[..., 0] * n[..., 1] - u[..., 1] * n[..., 0]
    # shape: d v / d beta = sum_g w_g (R_g basis_v + d t_g / d beta)
    rn = np.einsum("vji,vj->vi", posed.blended, normals)  # n^T R_blend
    dt = (w @ _translation_shape_derivative(m, posed).reshape(n_groups, -1)).reshape(n_verts, 3, -1)
    rows[:, 3 + 3 * n_groups:] = np.einsum("vi,vik->vk", rn, m.basis) + np.einsum("vi,vik->vk", normals, dt)
    return rows


def _prior_terms(m: FitModel, s: _State, posed: _Posed, cfg: FitConfig, fine: bool):
    """Prior residuals (R,) and their Jacobian rows (R, n_params). In the fine stage (`fine`) the pose priors and
    the segment lengths' are scaled by `fine_prior_scale`, the betas' by `fine_shape_prior_scale`."""
    n_groups, k = len(m.bones), len(s.betas)
    n_params = 3 + 3 * n_groups + k
    let_go = cfg.fine_prior_scale if fine else 1.0
    rows, res = [], []
    # pose prior on bones other than the root: residual = log(R_b) - aa_A (approximate derivative G_parent^T)
    wp = np.sqrt(cfg.pose_prior_weight * let_go) / np.where(m.is_trunk[1:], np.radians(cfg.trunk_prior_deg),
                                                            np.radians(cfg.pose_prior_deg))
    aa = _rotation_log(s.rot[1:])
    res.append((wp[:, None] * (aa - m.a_pose_aa[1:])).ravel())
    jac = np.zeros((3 * (n_groups - 1), n_params))
    for b in range(1, n_groups):
        jac[3 * (b - 1):3 * b, 3 + 3 * b:6 + 3 * b] = wp[b - 1] * posed.glob_r[m.parent[b]].T
    rows.append(jac)
    # the root stays upright: horizontal components of its rotated up axis
    wu = np.sqrt(cfg.upright_prior_weight * let_go) * 10.0
    up = posed.glob_r[0][:, 2]
    res.append(wu * up[:2])
    jac = np.zeros((2, n_params))
    jac[:, 3:6] = wu * (-_skew(up))[:2]  # d(R(delta) up) = delta x up = -[up]_x delta
    rows.append(jac)
    # betas: the space's K coefficients, then the segment lengths (whitened both)
    ws = np.full(k, cfg.shape_prior_weight * let_go)
    if fine and cfg.fine_shape_prior_scale is not None:
        ws[:m.space.n_components] = cfg.shape_prior_weight * cfg.fine_shape_prior_scale
    ws = np.sqrt(ws)
    res.append(ws * s.betas)
    jac = np.zeros((k, n_params))
    jac[:, 3 + 3 * n_groups:] = np.diag(ws)
    rows.append(jac)
    return np.concatenate(res), np.concatenate(rows)


# ---- correspondences and the normal equations --------------------------------------------------------------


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
    vertices: np.ndarray | None = None  # model vertices in the energy (None: all)

    @classmethod
    def of(cls, points: np.ndarray, target: np.ndarray | None = None, tree: KDTree | None = None,
           vertices: np.ndarray | None = None) -> "_Stage":
        target = points if target is None else target
        return cls(points, target, tree if tree is not None else KDTree(target), vertices)

    @classmethod
    def of_index(cls, points: np.ndarray, index: ScanIndex) -> "_Stage":
        """`points` for the scan -> model terms, the whole scan of `index` (its KD-tree) for the model -> scan."""
        return cls(points, index.points_sorted, index.tree)


def _match(verts: np.ndarray, stage: _Stage) -> _Match:
    """Nearest neighbours both ways between posed model vertices (V, 3) and a stage's scan points."""
    d, nn = stage.tree.query(verts, k=1)
    d_s, nn_s = KDTree(verts).query(stage.points, k=1)
    return _Match(d, stage.target[nn], d_s, nn_s)


def _linearize(m: FitModel, s: _State, posed: _Posed, match: _Match, scan: np.ndarray, radius: float,
               cfg: FitConfig, fine: bool, need_jacobian: bool = True) -> _Linearization:
    """Energy (and Gauss-Newton normal equations) at a state, for scan points `scan` (this stage's subset);
    `fine`: the fine stage's priors (`_prior_terms`)."""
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
    r_p, j_p = _prior_terms(m, s, posed, cfg, fine)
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
