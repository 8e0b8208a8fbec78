"""Where g starts: the facing candidates (`facing_candidates`) and the searched start of each (`_initial_state`).

The facing direction is unknown: the scan's horizontal principal axis gives the left-right axis up to a
half turn; both candidates are tried briefly and the better one is continued (`fit.project_scan`).

The start of each candidate is searched, not the mean body in the A-pose (which failed on the tails: a 2.05 m
body fitted ~1.75 m tall with its arms on the torso): the betas of smallest norm whose A-posed body has the
scan's height (`scan_height`, `_height_betas`), a horizontal placement by a grid search of a capped two-sided
Chamfer (`_horizontal_shift`), and each upper arm's angle below horizontal from ARM_DOWN_DEG
(`_choose_arm_angles`). `benchmarks/bm_tails.py` is the probe of these failures.
"""

from __future__ import annotations

import numpy as np
from pykdtree.kdtree import KDTree
from scipy.spatial.transform import Rotation

from bliss_core.fit_model import FitModel, _chain, _posed_subset, _State, _translation_shape_derivative_of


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
    k = m.n_shape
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
    if m.profile.arm_bones is None:  # a head: no arms
        return
    names = list(m.fit_bones)
    index = np.arange(0, m.template.n_verts, max(1, m.template.n_verts // PLACEMENT_POINTS[0]))
    for bone, sign in zip(m.profile.arm_bones, (1.0, -1.0)):
        g = names.index(bone)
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


def facing_candidates(scan: np.ndarray, widest_axis: str = "x") -> list[float]:
    """Yaw angles (radians) that turn the canonical axis along which the subject is widest (`widest_axis`: "x",
    a body's left-right; "y", a head's front-back, see `template_profile`) onto the scan's widest horizontal
    direction: two candidates, half a turn apart."""
    xy = scan[:, :2] - scan[:, :2].mean(0)
    _, vecs = np.linalg.eigh(xy.T @ xy)
    axis = vecs[:, -1]
    yaw = float(np.arctan2(axis[1], axis[0]))
    if widest_axis == "y":  # canonical +y turned by yaw - 90 degrees lies along the scan's axis
        yaw -= np.pi / 2
    return [yaw, yaw + np.pi]
