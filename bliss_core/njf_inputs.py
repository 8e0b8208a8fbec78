"""What the deformation network f sees of one (X0, scan) pair: per-face features, point sets for the global
codes and the Jacobians of X0 (`prepare_sample` -> `Sample`), all independent of the weights (NumPy, float64).
The features are defined in `bliss_core.njf`'s module doc.

Dimension letters: V vertices, F faces, P scan points, C face features.
"""

from __future__ import annotations

import hashlib
import weakref
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import torch

from bliss_core import poisson
from bliss_core.njf_config import NJFConfig

__all__ = ["FACE_FEATURES", "Sample", "correction_features", "face_features", "pose_features", "prepare_sample",
           "sample_settings", "smoothing_matrix", "topology_digest", "vertex_normals"]

FACE_FEATURES = 34
"""C: per-face features written by `face_features` (12 of X0's geometry + 22 of scan evidence)."""


# ---- topology helpers, cached per Poisson system (they depend on the faces only) ----------------------------


@dataclass(frozen=True)
class _Topology:
    incidence: sp.csr_matrix  # (V, F): 1 where vertex v is a corner of face t
    smoothing: sp.csr_matrix  # (V, V): row-normalized 1-ring adjacency including the vertex itself
    digest: str  # of the faces and the vertex count


_TOPOLOGY: "weakref.WeakKeyDictionary[poisson.PoissonSystem, _Topology]" = weakref.WeakKeyDictionary()


def topology_digest(system: poisson.PoissonSystem) -> str:
    """16 hex digits of the sha256 of the source mesh's vertex count and faces (what a checkpoint fits)."""
    return _topology(system).digest


def _topology(system: poisson.PoissonSystem) -> _Topology:
    topo = _TOPOLOGY.get(system)
    if topo is None:
        faces, n_verts, n_faces = system.faces, system.n_verts, system.n_faces
        incidence = sp.csr_matrix((np.ones(3 * n_faces), (faces.ravel(), np.repeat(np.arange(n_faces), 3))),
                                  shape=(n_verts, n_faces))
        adjacency = (incidence @ incidence.T).tocsr()  # nonzero where two vertices share a face (and diagonal)
        adjacency.data[:] = 1.0
        smoothing = sp.csr_matrix(sp.diags(1.0 / np.asarray(adjacency.sum(1)).ravel()) @ adjacency)
        h = hashlib.sha256(f"V={n_verts};F={n_faces};".encode())
        h.update(np.ascontiguousarray(faces, dtype="<i8").tobytes())
        topo = _Topology(incidence=incidence, smoothing=smoothing, digest=h.hexdigest()[:16])
        _TOPOLOGY[system] = topo
    return topo


def smoothing_matrix(system: poisson.PoissonSystem) -> sp.csr_matrix:
    """(V, V) row-normalized 1-ring adjacency (the vertex itself included): one pass of 1-ring averaging."""
    return _topology(system).smoothing


# ---- per-sample precomputation -------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Sample:
    """Everything about one (X0, scan) pair that does not depend on the weights. Build with `prepare_sample`.

    face_features (F, C) float32; shape_points (n_shape_points, 3), scan_points (n_scan_points, 3) float32,
    relative to `centroid`; base_jacobians (F, 3, 3) float64: J(X0); base_tangent (F, 3, 2): J(X0) B;
    centroid (3,) float64: mean of X0; pose_features (D,) float64: the pose correction's inputs
    (`correction_features`: the fitted pose's joint rotations without the root's, and X0's coordinates in the
    space; D = 0 without a pose). With a target X: target (V, 3) float64 centred, target_tangent
    (F, 3, 2): J(X) B, residual (V, 3) float64: X - X0; else None. n_neighbours, n_scan_points, n_shape_points, smoothing_steps,
    max_offset_m: the settings the sample was prepared with; topology: digest of the template's faces.
    """

    face_features: torch.Tensor
    shape_points: torch.Tensor
    scan_points: torch.Tensor
    base_jacobians: torch.Tensor
    base_tangent: torch.Tensor
    centroid: torch.Tensor
    pose_features: torch.Tensor
    target: torch.Tensor | None
    target_tangent: torch.Tensor | None
    residual: torch.Tensor | None
    n_neighbours: int
    n_scan_points: int
    n_shape_points: int
    smoothing_steps: int
    max_offset_m: float
    topology: str

    @property
    def has_target(self) -> bool:
        return self.target is not None


def sample_settings(config: NJFConfig) -> tuple:
    """The settings a sample is prepared with (a model only takes samples prepared with its own)."""
    return (config.n_neighbours, config.n_scan_points, config.n_shape_points, config.smoothing_steps,
            float(config.max_offset_m))


def vertex_normals(system: poisson.PoissonSystem, verts: np.ndarray) -> np.ndarray:
    """Unit area-weighted vertex normals (V, 3) of `verts` (V, 3) in the system's topology."""
    _, normals = poisson.face_areas_normals(verts, system.faces)  # |N_t| = 2 area_t
    vn = _topology(system).incidence @ normals
    return vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-300)


def _clip_rows(vectors: np.ndarray, max_norm: float) -> np.ndarray:
    norm = np.linalg.norm(vectors, axis=-1, keepdims=True)
    return vectors * np.minimum(1.0, max_norm / np.maximum(norm, 1e-300))


def face_features(system: poisson.PoissonSystem, x0: np.ndarray, scan_canonical: np.ndarray,
                  config: NJFConfig) -> np.ndarray:
    """Per-face features (F, C = FACE_FEATURES) of X0 (V, 3) and the un-posed scan (P, 3); see the module doc."""
    from pykdtree.kdtree import KDTree

    faces, frames = system.faces, system.frames
    centroid = x0.mean(axis=0)
    _, normals = poisson.face_areas_normals(x0, faces)
    face_normals = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-300)
    face_centroids = x0[faces].mean(axis=1) - centroid
    base_tangent = poisson.jacobians(system, x0) @ frames  # (F, 3, 2)

    vn = vertex_normals(system, x0)
    k = config.n_neighbours
    dist, idx = KDTree(scan_canonical).query(x0, k=k)
    dist, idx = dist.reshape(len(x0), k), idx.reshape(len(x0), k)  # k = 1 returns flat arrays
    offsets = _clip_rows(scan_canonical[idx].mean(axis=1) - x0, config.max_offset_m)  # o_v (V, 3)
    along = (offsets * vn).sum(axis=1)  # s_v (V,)
    nearest = np.minimum(dist[:, 0], config.max_offset_m)  # r_v (V,)
    smooth = along
    smoothing = _topology(system).smoothing
    for _ in range(config.smoothing_steps):
        smooth = smoothing @ smooth

    def evidence_jacobian(s):  # J_t(s n) B_t (F, 6): the Jacobian change of the normal displacement field
        return (poisson.jacobians(system, s[:, None] * vn) @ frames).reshape(len(faces), 6)

    columns = [
        face_centroids, face_normals, base_tangent.reshape(len(faces), 6),  # 12: geometry of X0
        offsets[faces].mean(axis=1), along[faces], nearest[faces].max(axis=1, keepdims=True),  # 7
        evidence_jacobian(along),  # 6
        smooth[faces], evidence_jacobian(smooth),  # 9
    ]
    out = np.concatenate(columns, axis=1)
    assert out.shape[1] == FACE_FEATURES  # a code invariant, not a user-reachable condition
    return out


def _fixed_subsample(n_total: int, n: int, seed: int) -> np.ndarray:
    """n indices into range(n_total) from a fixed seed (without replacement when possible), sorted."""
    rng = np.random.default_rng(seed)
    if n_total >= n:
        return np.sort(rng.choice(n_total, size=n, replace=False))
    return np.sort(rng.choice(n_total, size=n, replace=True))


def _as_verts(name: str, a, n_verts: int) -> np.ndarray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.shape != (n_verts, 3):
        raise ValueError(f"{name} must have shape ({n_verts}, 3) (the template's vertices), got {arr.shape}.")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} holds NaN or infinite coordinates.")
    return arr


def pose_features(pose) -> np.ndarray:
    """(D,) the joint rotations of a pose vector (J*3 + 3: axis-angles, then the root translation) without the
    root joint's rotation and the translation, which only place the body in the scanner."""
    pose = np.asarray(pose, dtype=np.float64).ravel()
    if pose.size < 9 or pose.size % 3:
        raise ValueError(f"pose must be a pose vector of J*3 + 3 numbers with J >= 2, got {pose.size} numbers.")
    return pose[3:-3].copy()


def correction_features(pose, x0, space, config: NJFConfig) -> np.ndarray:
    """(D,) inputs of the pose correction: the fitted pose's joint rotations (`pose_features`), then, when
    `config.correction_shape`, X0's whitened coordinates in the round's shape space (K,; `space` required)."""
    if not config.correction_shape:
        return pose_features(pose)
    if space is None:
        raise ValueError("this f's pose correction reads X0's coordinates in the round's shape space: pass space=")
    from bliss_core.shape_space import project

    return np.concatenate([pose_features(pose), project(space, x0)])


def prepare_sample(system: poisson.PoissonSystem, x0, scan_canonical, target=None, *, pose=None, space=None,
                   config: NJFConfig | None = None) -> Sample:
    """Precompute one (X0, scan) pair for `train_njf` / `predict`.

    system: the Poisson system of the template (source mesh of every sample). x0 (V, 3): the canonical PCA
    fit. scan_canonical (P, 3): the scan's points un-posed into the canonical frame by the caller
    (`skinning.unpose_points`). target (V, 3) or None: the ground-truth canonical registration X, for
    training. pose (J*3 + 3,) or None: the fitted pose of g(S), input of the pose correction (a model with
    one needs it). space: the round's `ShapeSpace`, needed with a pose when `config.correction_shape` (the
    correction then also reads X0's coordinates in it, `correction_features`). config: the settings of the
    inputs (n_neighbours, n_scan_points, n_shape_points, smoothing_steps, max_offset_m, seed); use the model's
    config. Raises ValueError on malformed input.
    """
    config = NJFConfig() if config is None else config
    x0 = _as_verts("x0", x0, system.n_verts)
    scan = np.asarray(scan_canonical, dtype=np.float64)
    if scan.ndim != 2 or scan.shape[1] != 3:
        raise ValueError(f"scan_canonical must have shape (P, 3), got {scan.shape}.")
    if len(scan) < config.n_neighbours:
        raise ValueError(f"scan_canonical has {len(scan)} points, fewer than n_neighbours = {config.n_neighbours}.")
    if not np.isfinite(scan).all():
        raise ValueError("scan_canonical holds NaN or infinite coordinates; drop them first.")
    feats = face_features(system, x0, scan, config)
    centroid = x0.mean(axis=0)
    shape_idx = _fixed_subsample(system.n_verts, config.n_shape_points, config.seed)
    scan_idx = _fixed_subsample(len(scan), config.n_scan_points, config.seed + 1)
    base = poisson.jacobians(system, x0)
    f32 = lambda a: torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))  # noqa: E731
    f64 = lambda a: torch.from_numpy(np.ascontiguousarray(a, dtype=np.float64))  # noqa: E731
    tgt = tgt_tangent = residual = None
    if target is not None:
        tgt = _as_verts("target", target, system.n_verts)
        tgt_tangent = f64(poisson.jacobians(system, tgt) @ system.frames)
        residual = f64(tgt - x0)
        tgt = f64(tgt - tgt.mean(axis=0))
    settings = sample_settings(config)
    return Sample(face_features=f32(feats), shape_points=f32(x0[shape_idx] - centroid),
                  scan_points=f32(scan[scan_idx] - centroid), base_jacobians=f64(base),
                  base_tangent=f64(base @ system.frames), centroid=f64(centroid),
                  pose_features=f64(np.zeros(0) if pose is None else correction_features(pose, x0, space, config)),
                  target=tgt, target_tangent=tgt_tangent, residual=residual, n_neighbours=settings[0],
                  n_scan_points=settings[1], n_shape_points=settings[2], smoothing_steps=settings[3],
                  max_offset_m=settings[4],
                  topology=topology_digest(system))
