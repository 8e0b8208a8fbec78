"""The deformation network f of BLiSS: Neural Jacobian Fields conditioned on a scan (paper sections 3.3-3.4).

f maps the PCA fit X0 (V, 3, canonical pose) and the scan S to a registration X' in template topology:

    P_t = J_t(X0) + A_t B_t^T,      A = MLP(per-face features, global codes),      X' = Poisson(P) + mean(X0),

with J_t(X0) the Jacobian of X0 on face t of the source mesh of a `PoissonSystem` (the template), B_t that
face's tangent frame (3, 2) and A_t (3, 2) the predicted change of the Jacobian's in-plane part (its normal
part would drop out of the solve anyway). The MLP's last layer starts at zero, so an untrained model returns
X0 exactly (to float64 rounding of the solve). The solve fixes X' up to a translation and the losses are centred;
X' gets the centroid of X0, moved by the pose correction:

Pose correction (`fit_pose_correction`): the projection g trades shape for pose (a bent knee for a shorter shin,
the centroid off by about 1 cm per axis), and that error of X0 follows the fitted pose. A ridge regression
from the pose's joint rotations (root excluded: it only places the scan) to the per-vertex residual X - X0 is
fitted in closed form on the training pairs, its ridge weight picked by exact leave-one-out error (none, when
no weight beats a zero correction), and added to the output: X' = Poisson(P) + mean(X0) + C(pose). The
network is trained on what the correction leaves, X - C_loo(pose) (each pair's leave-one-out correction, so
it sees the error a new scan will have). Measured on data/demo (benchmarks/bm_njf.py --real: 19 pairs with
X0 = g(S), 30 eval scans): see docs/BENCHMARKS.md; without it the network tied PCA only (2.943 vs 2.941 cm).

Inputs are plain arrays (no dependency on the projection fit g):
- x0 (V, 3): the canonical PCA fit, metres.
- scan_canonical (P, 3): the scan's points un-posed into the canonical frame by the caller
  (`skinning.unpose_points` with the fitted pose), so that the scan and X0 live in one frame.

Per face t (`prepare_sample`, once per (scan, X0); an epoch does no KD-tree work), with every vertex v of X0,
its unit normal n_v and its k = n_neighbours nearest un-posed scan points q_1..k:
- geometry of X0 (12): face centroid (relative to the centroid of X0), unit normal, J_t(X0) B_t (stretch and
  rotation of the face against the template).
- scan evidence per vertex: o_v = mean(q) - x_v (clipped to max_offset_m), s_v = n_v . o_v (signed
  distance along the normal), r_v = distance to the nearest scan point (large over holes). Per face (22):
  mean of o over the corners (3), s at the 3 corners (3), max r over the corners (1), and the Jacobian of
  the normal displacement field s n, J_t(s n) B_t (6: the change of the face's Jacobian the scan asks
  for), the same two (3 + 6) for s smoothed over the mesh (`smoothing_steps` passes of 1-ring averaging:
  the 1-ring evidence is noisy).
- global codes (PointNet: shared 3 -> 64 -> 128 -> code_width layers, max-pooled) of n_shape_points fixed
  vertices of X0 and of n_scan_points scan points (fixed-seed subsample), both relative to the centroid of
  X0; their concatenation is projected once to the MLP's width and broadcast over the faces (cheaper than
  concatenating the codes to each of the F rows).
The per-point features of a PointNet before pooling are functions of one point's coordinates, so the
nearest scan points enter the face features as offsets, not through the scan encoder.

Loss (paper eq. 3): vertex_loss_weight * mean_v |X'_v - X_v|^2 (both centred, in vertex_unit_m^2: cm) +
jacobian_loss_weight * mean_t |P_t B_t - J_t(X) B_t|_F^2 (tangent-restricted Jacobians, unitless).

Training (`train_njf`): AdamW, one pair per step, cosine decay of the learning rate, and early stopping: a
seeded validation_fraction of the pairs is held out and the weights of the epoch with the lowest validation
loss are returned (the starting weights when no epoch beats them). Measured on the stand-in pairs of data/demo
(benchmarks/bm_njf.py, validation_fraction 0.1), without it a 3x
longer training over-fits (100 pairs: eval v2v 1.113 cm at 40 epochs, 1.219 cm at 120); with it the 3x
training is within 0.2 % of the default (1.121 vs 1.122 cm); with validation_fraction 0.3 (--paper-scale
--long 3) both reach 1.156 cm, the default in 203 s.

Checkpoints are safetensors files (tensors only) whose metadata holds the format, the config, the topology
of the template (vertex/face counts and a digest of the faces) and a sha256 over tensors and metadata, so a
tampered, truncated, wrong-shape or wrong-template checkpoint fails to load with `NJFCheckpointError`.

Dimension letters: V vertices, F faces, P scan points, C face features, B batch.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import math
import statistics
import time
import weakref
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import torch
from torch import nn

from bliss_core import poisson
from bliss_core.errors import BlissError, ConfigError

__all__ = [
    "FACE_FEATURES",
    "NJFCheckpointError",
    "NJFConfig",
    "NJFModel",
    "PoseCorrection",
    "Sample",
    "face_features",
    "fit_pose_correction",
    "load_checkpoint",
    "pose_features",
    "predict",
    "prepare_sample",
    "save_checkpoint",
    "train_njf",
]

FORMAT_NAME = "bliss-njf"
FORMAT_VERSION = 2  # 2: the pose correction (pose_* / correction_* buffers)
_READABLE_VERSIONS = ("1", "2")  # a version-1 checkpoint loads as a model without a pose correction
_CORRECTION_BUFFERS = ("pose_mean", "pose_scale", "correction_basis", "correction_coefficients", "correction_bias")
FACE_FEATURES = 34
"""C: per-face features written by `face_features` (12 of X0's geometry + 22 of scan evidence)."""
_DEVICES = ("auto", "cpu", "cuda")


class NJFCheckpointError(BlissError, ValueError):
    """An NJF checkpoint is unreadable, of another format, tampered with, or does not fit the template."""


@dataclass(frozen=True)
class NJFConfig:
    """Settings of the deformation network, its inputs and its training. Validated on construction."""

    width: int = 128
    """Width of the per-face MLP's hidden layers."""
    depth: int = 3
    """Number of hidden layers of the per-face MLP (each Linear + ReLU)."""
    code_width: int = 128
    """Size of each global code (PointNet of X0, PointNet of the scan)."""
    n_scan_points: int = 1024
    """Scan points sampled (fixed seed) for the scan encoder."""
    n_shape_points: int = 1024
    """Vertices of X0 (a fixed subset, same for every sample) for the shape encoder."""
    n_neighbours: int = 8
    """Nearest un-posed scan points averaged per vertex of X0 for the local scan evidence."""
    smoothing_steps: int = 8
    """1-ring averaging passes applied to the normal offsets for the smoothed evidence features."""
    max_offset_m: float = 0.05
    """Offsets to the scan are clipped to this length (metres): beyond it a vertex faces a hole or clutter."""
    epochs: int = 40
    """Passes over the training pairs."""
    lr: float = 1e-3
    """Adam(W) learning rate at the start; it decays along a cosine to lr * lr_final_ratio."""
    lr_final_ratio: float = 0.05
    """Learning rate at the last step as a fraction of lr (1 = constant)."""
    weight_decay: float = 0.0
    """Decoupled weight decay (AdamW) of the network's weights (0.1 did not reduce over-fitting here)."""
    feature_noise: float = 0.0
    """Standard deviation of Gaussian noise added to the standardized face features while training
    (a regularizer; 0.3 did not reduce over-fitting here)."""
    batch_size: int = 1
    """Pairs per optimizer step (the paper: one)."""
    validation_fraction: float = 0.3
    """Share of the training pairs held out (seeded choice, at least one when > 0 and there are >= 2 pairs)
    to keep the weights of the epoch with the lowest validation loss, or the starting weights when no epoch
    beats them (early stopping: with tens of pairs the network over-fits long trainings). 0: train on all
    pairs and keep the last epoch. Measured on data/demo (benchmarks/bm_njf.py): with the 19 usable pairs of
    round 1 (X0 from g(S), --real) 0.1 holds out 2 pairs, on which later epochs looked better, and eval v2v
    got worse than PCA only (mean 3.03 vs 2.94 cm); 0.3 holds out 6, keeps epoch 1 and ties PCA only (2.943
    vs 2.941). On the stand-in pairs 0.3 costs little (eval 1.486 -> 1.285 cm, 1.258 with 0.1)."""
    seed: int = 0
    """Seeds the weights, the order of the pairs and the scan / vertex subsamples."""
    threads: int | None = 1
    """torch CPU threads while training and predicting (None: leave torch's setting). One thread is faster
    and steadier than two on a loaded 2-core machine."""
    device: str = "auto"
    """"auto" (CUDA when available, else CPU), "cpu" or "cuda" (checked when training). The Poisson solve
    always runs on the CPU (float64, cached factor); the network on this device."""
    vertex_loss_weight: float = 10.0
    """Weight of the vertex L2 (mean over vertices of the squared distance, in vertex_unit_m^2)."""
    vertex_unit_m: float = 0.01
    """Length unit of the vertex L2, metres (default: cm). In metres, 10 * vertex L2 is ~1e-3 for 1 cm errors
    against a Jacobian L2 of ~0.1, so the vertex term would be ignored (measured: v2v on held-out scans gets
    worse than X0); in cm both terms matter."""
    jacobian_loss_weight: float = 1.0
    """Weight of the tangent-restricted Jacobian L2 (mean over faces of the squared Frobenius norm)."""

    def __post_init__(self):
        positive_ints = ("width", "depth", "code_width", "n_scan_points", "n_shape_points", "n_neighbours",
                         "epochs", "batch_size")
        for name in positive_ints:
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 1:
                raise ConfigError(f"NJFConfig.{name} must be a positive integer, got {value!r}.")
        for name in ("smoothing_steps", "seed"):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 0:
                raise ConfigError(f"NJFConfig.{name} must be a non-negative integer, got {value!r}.")
        for name in ("max_offset_m", "lr", "vertex_unit_m"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and np.isfinite(value) and value > 0):
                raise ConfigError(f"NJFConfig.{name} must be a positive number, got {value!r}.")
        for name in ("vertex_loss_weight", "jacobian_loss_weight", "weight_decay", "feature_noise"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and np.isfinite(value) and value >= 0):
                raise ConfigError(f"NJFConfig.{name} must be a non-negative number, got {value!r}.")
        if self.vertex_loss_weight == 0 and self.jacobian_loss_weight == 0:
            raise ConfigError("NJFConfig: vertex_loss_weight and jacobian_loss_weight cannot both be 0.")
        if not (isinstance(self.validation_fraction, (int, float)) and 0 <= self.validation_fraction < 1):
            raise ConfigError(f"NJFConfig.validation_fraction must be in [0, 1), got {self.validation_fraction!r}.")
        if not (isinstance(self.lr_final_ratio, (int, float)) and 0 < self.lr_final_ratio <= 1):
            raise ConfigError(f"NJFConfig.lr_final_ratio must be in (0, 1], got {self.lr_final_ratio!r}.")
        if self.threads is not None and (not isinstance(self.threads, (int, np.integer)) or self.threads < 1):
            raise ConfigError(f"NJFConfig.threads must be None or a positive integer, got {self.threads!r}.")
        if self.device not in _DEVICES:
            raise ConfigError(f"NJFConfig.device must be one of {_DEVICES}, got {self.device!r}.")

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> "NJFConfig":
        data = json.loads(text)
        if not isinstance(data, dict):
            raise ConfigError("an NJFConfig in JSON must be an object.")
        unknown = set(data) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ConfigError(f"unknown NJFConfig fields {sorted(unknown)}.")
        return cls(**data)


# --------------------------------------------------------------------------------------------------------
# Topology helpers, cached per Poisson system (they depend on the faces only)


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


# --------------------------------------------------------------------------------------------------------
# Per-sample precomputation (NumPy, float64)


@dataclass(frozen=True, eq=False)
class Sample:
    """Everything about one (X0, scan) pair that does not depend on the weights. Build with `prepare_sample`.

    face_features (F, C) float32; shape_points (n_shape_points, 3), scan_points (n_scan_points, 3) float32,
    relative to `centroid`; base_jacobians (F, 3, 3) float64: J(X0); base_tangent (F, 3, 2): J(X0) B;
    centroid (3,) float64: mean of X0; pose_features (D,) float64: the fitted pose's joint rotations without
    the root's (D = 0 without a pose). With a target X: target (V, 3) float64 centred, target_tangent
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


def _sample_settings(config: NJFConfig) -> tuple:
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


def prepare_sample(system: poisson.PoissonSystem, x0, scan_canonical, target=None, *, pose=None,
                   config: NJFConfig | None = None) -> Sample:
    """Precompute one (X0, scan) pair for `train_njf` / `predict`.

    system: the Poisson system of the template (source mesh of every sample). x0 (V, 3): the canonical PCA
    fit. scan_canonical (P, 3): the scan's points un-posed into the canonical frame by the caller
    (`skinning.unpose_points`). target (V, 3) or None: the ground-truth canonical registration X, for
    training. pose (J*3 + 3,) or None: the fitted pose of g(S), input of the pose correction (a model with
    one needs it). config: the settings of the inputs (n_neighbours, n_scan_points, n_shape_points,
    smoothing_steps, max_offset_m, seed); use the model's config. Raises ValueError on malformed input.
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
    settings = _sample_settings(config)
    return Sample(face_features=f32(feats), shape_points=f32(x0[shape_idx] - centroid),
                  scan_points=f32(scan[scan_idx] - centroid), base_jacobians=f64(base),
                  base_tangent=f64(base @ system.frames), centroid=f64(centroid),
                  pose_features=f64(np.zeros(0) if pose is None else pose_features(pose)), target=tgt,
                  target_tangent=tgt_tangent, residual=residual, n_neighbours=settings[0], n_scan_points=settings[1],
                  n_shape_points=settings[2], smoothing_steps=settings[3], max_offset_m=settings[4],
                  topology=topology_digest(system))


# --------------------------------------------------------------------------------------------------------
# The network (holds parameters and buffers; the maths around it are the functions below)


class PointNet(nn.Module):
    """Shared per-point layers 3 -> 64 -> 128 -> code_width (ReLU between), max-pooled: (B, P, 3) -> (B, code)."""

    def __init__(self, code_width: int):
        super().__init__()
        self.layers = nn.Sequential(nn.Linear(3, 64), nn.ReLU(), nn.Linear(64, 128), nn.ReLU(),
                                    nn.Linear(128, code_width))

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        return self.layers(points).amax(dim=-2)


class NJFModel(nn.Module):
    """f(X0, S): per-face changes A (B, F, 3, 2) of the in-plane Jacobians from precomputed inputs.

    Buffers feature_mean / feature_std (C,) standardize the face features (set from the training pairs by
    `train_njf`). The last layer is zero at construction: A = 0, so the solve returns X0. Buffers pose_mean,
    pose_scale (D,), correction_basis (R, D), correction_coefficients (R, 3V) and correction_bias (3V,) hold the
    pose correction (`PoseCorrection`); empty (D = 0) for a model without one.
    """

    def __init__(self, config: NJFConfig, topology: str = "", n_pose_features: int = 0, correction_rank: int = 0,
                 n_verts: int = 0):
        super().__init__()
        self.config = config
        self.topology = topology  # digest of the template the model was trained for ("" = not yet trained)
        w = config.width
        self.shape_encoder = PointNet(config.code_width)
        self.scan_encoder = PointNet(config.code_width)
        self.face_in = nn.Linear(FACE_FEATURES, w)
        self.code_in = nn.Linear(2 * config.code_width, w, bias=False)  # projected once, broadcast over faces
        self.hidden = nn.ModuleList(nn.Linear(w, w) for _ in range(config.depth - 1))
        self.head = nn.Linear(w, 6)
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)
        self.register_buffer("feature_mean", torch.zeros(FACE_FEATURES))
        self.register_buffer("feature_std", torch.ones(FACE_FEATURES))
        self.set_pose_correction(PoseCorrection.empty(int(n_pose_features), int(correction_rank), int(n_verts)))

    def set_pose_correction(self, c: "PoseCorrection") -> None:
        as64 = lambda a: torch.from_numpy(np.ascontiguousarray(a, dtype=np.float64))  # noqa: E731
        for name, value in (("pose_mean", c.mean), ("pose_scale", c.scale), ("correction_basis", c.basis),
                            ("correction_bias", c.bias)):
            self.register_buffer(name, as64(value))
        self.register_buffer("correction_coefficients",
                             torch.from_numpy(np.ascontiguousarray(c.coefficients, dtype=np.float32)))

    @property
    def n_pose_features(self) -> int:
        return int(self.pose_mean.shape[0])

    def pose_correction(self, pose_features: torch.Tensor) -> torch.Tensor:
        """(B, D) pose features -> (B, V, 3) correction C(pose) of X0, metres (float64)."""
        z = (pose_features.to(self.pose_mean) - self.pose_mean) / self.pose_scale  # constant features: scale inf
        # the (R, 3V) coefficients are float32: multiply in float32 rather than converting them on every call
        flat = ((z @ self.correction_basis.T).float() @ self.correction_coefficients).double() + self.correction_bias
        return flat.reshape(len(pose_features), -1, 3)

    def forward(self, face_features: torch.Tensor, shape_points: torch.Tensor,
                scan_points: torch.Tensor, feature_noise: torch.Tensor | None = None) -> torch.Tensor:
        """face_features (B, F, C), shape_points (B, Ps, 3), scan_points (B, Pscan, 3) -> A (B, F, 3, 2).

        feature_noise (B, F, C) or None: added to the standardized features (training only).
        """
        codes = torch.cat([self.shape_encoder(shape_points), self.scan_encoder(scan_points)], dim=-1)  # (B, 2c)
        x = (face_features - self.feature_mean) / self.feature_std
        if feature_noise is not None:
            x = x + feature_noise
        h = self.face_in(x)
        h = torch.relu(h + self.code_in(codes)[:, None, :])  # (B, F, w) + (B, 1, w)
        for layer in self.hidden:
            h = torch.relu(layer(h))
        return self.head(h).reshape(*h.shape[:-1], 3, 2)


def jacobians_of(system: poisson.PoissonSystem, base_jacobians: torch.Tensor, deltas: torch.Tensor) -> torch.Tensor:
    """P = J(X0) + A B^T (..., F, 3, 3) float64 from base_jacobians (..., F, 3, 3) and deltas A (..., F, 3, 2)."""
    frames_t = torch.from_numpy(system.frames).to(base_jacobians).transpose(-1, -2)  # B_t^T (F, 2, 3)
    # P[t, i, k] = J0[t, i, k] + sum_c A[t, i, c] B[t, k, c]
    return base_jacobians + deltas.to(base_jacobians.dtype) @ frames_t


def _stack(samples, name: str, device) -> torch.Tensor:
    return torch.stack([getattr(s, name) for s in samples]).to(device)


def _forward(model: NJFModel, system, samples, device, generator=None, noise: float = 0.0):
    """(A (B, F, 3, 2) float32, P (B, F, 3, 3) float64, X' (B, V, 3) float64 centred) of a batch; with
    noise > 0, Gaussian feature noise drawn from `generator` (CPU)."""
    feats = _stack(samples, "face_features", device)
    jitter = None
    if noise > 0:
        jitter = (noise * torch.randn(feats.shape, generator=generator)).to(device)
    deltas = model(feats, _stack(samples, "shape_points", device), _stack(samples, "scan_points", device), jitter)
    P = jacobians_of(system, _stack(samples, "base_jacobians", device), deltas)
    return deltas, P, poisson.PoissonSolve.apply(P, system)


def losses(config: NJFConfig, samples, deltas: torch.Tensor, verts: torch.Tensor, device):
    """(total, vertex L2, Jacobian L2) of a batch (paper eq. 3); see the module doc for the definitions."""
    target = _stack(samples, "target", device)
    vertex = ((verts - target) / config.vertex_unit_m).square().sum(-1).mean()
    # P B - J(X) B = J(X0) B + A - J(X) B   (B^T B = I)
    residual = _stack(samples, "base_tangent", device) - _stack(samples, "target_tangent", device)
    jacobian = (residual + deltas.to(residual.dtype)).square().sum((-1, -2)).mean()
    return config.vertex_loss_weight * vertex + config.jacobian_loss_weight * jacobian, vertex, jacobian


# --------------------------------------------------------------------------------------------------------
# The pose correction: ridge regression from the fitted pose to X - X0, in closed form

RIDGE_WEIGHTS = (1.0, 3.0, 10.0, 30.0, 100.0, 300.0, 1e3, 1e4, 1e5)
"""Candidate ridge weights (on standardized pose features) for `fit_pose_correction`."""


@dataclass(frozen=True)
class PoseCorrection:
    """C(f) = (((f - mean) / scale) @ basis.T) @ coefficients + bias, reshaped to (V, 3), metres; f the (D,)
    pose features. scale is inf for features that were constant on the pairs (no weight). basis (R, D) and
    coefficients (R, 3V) are the ridge solution in the pairs' principal directions (R <= number of pairs).
    ridge_weight None: no weight beat a zero correction (R = 0, bias 0). loo_rmse_m / zero_rmse_m: RMS
    per-vertex error over the pairs of X0 + the leave-one-out correction / of X0. loo (N, V, 3): each pair's
    leave-one-out correction (or None)."""

    mean: np.ndarray
    scale: np.ndarray
    basis: np.ndarray
    coefficients: np.ndarray
    bias: np.ndarray
    ridge_weight: float | None = None
    loo_rmse_m: float = math.nan
    zero_rmse_m: float = math.nan
    loo: np.ndarray | None = None

    @classmethod
    def empty(cls, n_features: int, rank: int = 0, n_verts: int = 0) -> "PoseCorrection":
        return cls(np.zeros(n_features), np.ones(n_features), np.zeros((rank, n_features)),
                   np.zeros((rank, 3 * n_verts)), np.zeros(3 * n_verts if n_features else 0))


def fit_pose_correction(features, residuals, ridge_weights=RIDGE_WEIGHTS) -> PoseCorrection:
    """Ridge regression of residuals (N, V, 3) (X - X0) on pose features (N, D), with an unpenalized intercept;
    the weight of `ridge_weights` with the lowest exact leave-one-out error (hat-matrix shortcut) is kept if it
    beats a zero correction, else the correction is zero. Fewer than 3 pairs: zero."""
    F = np.asarray(features, dtype=np.float64)
    Y = np.asarray(residuals, dtype=np.float64)
    n, d = F.shape
    n_verts = Y.shape[1]
    Y = Y.reshape(n, -1)
    zero_mse = float((Y ** 2).sum(1).mean()) if n else 0.0
    zero = dataclasses.replace(PoseCorrection.empty(d, 0, n_verts), loo_rmse_m=math.sqrt(zero_mse / n_verts),
                               zero_rmse_m=math.sqrt(zero_mse / n_verts))
    if n < 3:
        return zero
    mean, std = F.mean(0), F.std(0)
    varies = std > 1e-9
    scale = np.where(varies, std, np.inf)
    A = np.where(varies, (F - mean) / np.where(varies, std, 1.0), 0.0)  # (N, D), centred
    y_mean = Y.mean(0)
    Yc = Y - y_mean
    U, sv, Vt = np.linalg.svd(A, full_matrices=False)
    keep = sv > 1e-9 * max(sv.max(initial=0.0), 1.0)
    U, sv, Vt = U[:, keep], sv[keep], Vt[keep]
    UtY = U.T @ Yc  # (R, 3V)
    best = (zero_mse, None, None)
    for lam in ridge_weights:
        shrink = sv ** 2 / (sv ** 2 + lam)
        hat_diag = (U ** 2) @ shrink + 1.0 / n  # diagonal of the hat matrix, intercept included
        loo_residual = (Yc - U @ (shrink[:, None] * UtY)) / (1.0 - hat_diag)[:, None]
        mse = float((loo_residual ** 2).sum(1).mean())
        if mse < best[0]:
            best = (mse, lam, loo_residual)
    if best[1] is None:
        return zero
    lam = best[1]
    return PoseCorrection(mean, scale, Vt, (sv / (sv ** 2 + lam))[:, None] * UtY, y_mean, float(lam),
                          math.sqrt(best[0] / n_verts), math.sqrt(zero_mse / n_verts),
                          (Y - best[2]).reshape(n, n_verts, 3))


def _fit_correction_into(model: NJFModel, system, samples: list) -> tuple[list, dict]:
    """Fit the pose correction on all pairs (when each has pose features) into the model; returns the samples
    with targets less their leave-one-out correction (what the network learns) and figures for the history."""
    dims = {int(s.pose_features.shape[0]) for s in samples}
    if dims == {0}:
        return samples, {}
    if len(dims) != 1:
        raise ValueError(f"the samples' poses differ in length ({sorted(dims)} features): some were prepared "
                         "without pose= or for another skeleton; prepare them all alike.")
    fit = fit_pose_correction(torch.stack([s.pose_features for s in samples]).numpy(),
                              torch.stack([s.residual for s in samples]).numpy())
    model.set_pose_correction(fit)
    info = dict(correction_ridge_weight=fit.ridge_weight, correction_loo_rmse_cm=100 * fit.loo_rmse_m,
                x0_rmse_cm=100 * fit.zero_rmse_m)
    if fit.loo is None:
        return samples, info
    out = []
    for s, c in zip(samples, fit.loo):
        out.append(dataclasses.replace(
            s, target=s.target - torch.from_numpy(c - c.mean(axis=0)),
            target_tangent=s.target_tangent - torch.from_numpy(poisson.jacobians(system, c) @ system.frames),
            residual=s.residual - torch.from_numpy(c)))
    return out, info


# --------------------------------------------------------------------------------------------------------
# Training and inference


def _device(config: NJFConfig) -> torch.device:
    if config.device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if config.device == "cuda" and not torch.cuda.is_available():
        raise ConfigError("NJFConfig.device='cuda' but torch sees no CUDA device; use 'auto' or 'cpu'.")
    return torch.device(config.device)


@contextlib.contextmanager
def _threads(n: int | None):
    before = torch.get_num_threads()
    if n is not None:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _check_samples(system, samples, config: NJFConfig, need_target: bool) -> list:
    samples = list(samples)
    if not samples:
        raise ValueError("no samples given; build them with prepare_sample.")
    digest = topology_digest(system)
    for i, s in enumerate(samples):
        if not isinstance(s, Sample):
            raise ValueError(f"samples[{i}] is a {type(s).__name__}, not a Sample; build it with prepare_sample.")
        if s.topology != digest:
            raise ValueError(f"samples[{i}] was prepared for another template (faces digest {s.topology}, this "
                             f"system's is {digest}); prepare it with this system.")
        have = (s.n_neighbours, s.n_scan_points, s.n_shape_points, s.smoothing_steps, s.max_offset_m)
        if have != _sample_settings(config):
            raise ValueError(f"samples[{i}] was prepared with (n_neighbours, n_scan_points, n_shape_points, "
                             f"smoothing_steps, max_offset_m) = {have}, the model uses {_sample_settings(config)}; "
                             "prepare it with config=model.config.")
        if need_target and not s.has_target:
            raise ValueError(f"samples[{i}] has no target; training needs prepare_sample(..., target=X).")
    return samples


def _correction_shape(tensors) -> tuple[int, int, int]:
    """(n_pose_features, correction_rank, n_verts) of a state dict's pose-correction buffers ((0, 0, 0): none)."""
    if "pose_mean" not in tensors or "correction_coefficients" not in tensors:
        return 0, 0, 0
    n_verts = int(tensors["correction_bias"].shape[0]) // 3 if "correction_bias" in tensors else 0
    return int(tensors["pose_mean"].shape[0]), int(tensors["correction_coefficients"].shape[0]), n_verts


def _seeded_model(config: NJFConfig, topology: str, n_pose_features: int = 0, correction_rank: int = 0,
                  n_verts: int = 0) -> NJFModel:
    with torch.random.fork_rng(devices=[]):  # the caller's global RNG is left as it was
        torch.manual_seed(config.seed)
        return NJFModel(config, topology, n_pose_features, correction_rank, n_verts)


def train_njf(system: poisson.PoissonSystem, samples, config: NJFConfig | None = None, init_state=None,
              progress: bool = True):
    """Train f on pairs (X0, S_X) -> X. Returns (model in eval mode on the CPU, history).

    samples: Samples with targets (`prepare_sample(..., target=X, config=config)`); a seeded
    config.validation_fraction of them is held out to pick the best epoch (early stopping; epoch 0, the
    starting weights, counts too: when no epoch lowers the held-out loss, the fresh model (X' = X0) or the
    warm start is returned). init_state: None
    (fresh weights from config.seed; feature statistics from these samples), or a previous NJFModel or its
    state_dict to warm start from (its feature statistics are kept). history: loss, vertex_loss,
    jacobian_loss (per-epoch means over the training pairs), validation_loss (per epoch, empty without
    held-out pairs), initial_validation_loss (before the first epoch, with held-out pairs), best_epoch
    (1-based; 0: the starting weights were kept), seconds (wall, whole training),
    seconds_per_step (median), steps, n_train, n_validation, device, threads. Deterministic for a seed on the CPU with a fixed thread count.
    """
    from tqdm.auto import tqdm

    config = NJFConfig() if config is None else config
    samples = _check_samples(system, samples, config, need_target=True)
    device = _device(config)
    t_start = time.perf_counter()
    with _threads(config.threads):
        state = None
        if init_state is not None:
            state = init_state.state_dict() if isinstance(init_state, nn.Module) else init_state
        model = _seeded_model(config, topology_digest(system), *_correction_shape(state or {}))
        if state is not None:
            try:
                model.load_state_dict(state, strict=True)
            except RuntimeError as exc:
                raise ValueError(f"init_state does not fit this config's network ({exc}).") from None
        else:
            feats = torch.cat([s.face_features for s in samples]).double()
            model.feature_mean.copy_(feats.mean(0).float())
            model.feature_std.copy_(feats.std(0).clamp_min(1e-8).float())
        samples, correction_info = _fit_correction_into(model, system, samples)  # closed form, every training
        model.to(device)
        rng = np.random.default_rng(config.seed)
        train, held_out = _split_validation(samples, config.validation_fraction, rng)
        optimizer = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
        steps_per_epoch = -(-len(train) // config.batch_size)
        total_steps = config.epochs * steps_per_epoch
        schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=max(total_steps, 1),
                                                              eta_min=config.lr * config.lr_final_ratio)
        generator = torch.Generator().manual_seed(config.seed)
        history = {"loss": [], "vertex_loss": [], "jacobian_loss": [], "validation_loss": []}
        step_times = []
        best = (np.inf, 0, None)  # (validation loss, epoch, state)
        if held_out:  # epoch 0: the starting weights (X' = X0 when fresh) stay unless an epoch beats them
            best = (_validation_loss(model, system, held_out, config, device), 0,
                    {k: v.detach().clone() for k, v in model.state_dict().items()})
            history["initial_validation_loss"] = best[0]
        bar = tqdm(range(config.epochs), desc="njf", unit="epoch", disable=not progress, leave=False)
        for epoch in bar:
            model.train()
            order = rng.permutation(len(train))
            sums = np.zeros(3)
            for start in range(0, len(order), config.batch_size):
                t0 = time.perf_counter()
                batch = [train[i] for i in order[start:start + config.batch_size]]
                deltas, _, verts = _forward(model, system, batch, device, generator, config.feature_noise)
                total, vertex, jacobian = losses(config, batch, deltas, verts, device)
                optimizer.zero_grad(set_to_none=True)
                total.backward()
                optimizer.step()
                schedule.step()
                step_times.append(time.perf_counter() - t0)
                sums += len(batch) * np.array([total.item(), vertex.item(), jacobian.item()])
            for key, value in zip(("loss", "vertex_loss", "jacobian_loss"), sums / len(train)):
                history[key].append(float(value))
            postfix = {"loss": f"{history['loss'][-1]:.4g}"}
            if held_out:
                val = _validation_loss(model, system, held_out, config, device)
                history["validation_loss"].append(val)
                postfix["val"] = f"{val:.4g}"
                if val < best[0]:
                    best = (val, epoch + 1, {k: v.detach().clone() for k, v in model.state_dict().items()})
            bar.set_postfix(postfix)
        bar.close()
        optimizer.zero_grad(set_to_none=True)  # the returned model holds no stale gradients
        if best[2] is not None:
            model.load_state_dict(best[2])
    model.to("cpu").eval()
    history.update(seconds=time.perf_counter() - t_start, seconds_per_step=float(statistics.median(step_times)),
                   steps=len(step_times), best_epoch=best[1] if held_out else config.epochs,
                   n_train=len(train), n_validation=len(held_out), device=str(device), threads=config.threads,
                   **correction_info)
    return model, history


def _split_validation(samples: list, fraction: float, rng: np.random.Generator) -> tuple[list, list]:
    """(training, held-out) samples: round(fraction * N) held out (>= 1 when fraction > 0 and N >= 2)."""
    n_val = int(round(fraction * len(samples)))
    if fraction > 0 and len(samples) >= 2:
        n_val = min(max(n_val, 1), len(samples) - 1)
    else:
        n_val = 0
    held = set(rng.permutation(len(samples))[:n_val].tolist())
    return ([s for i, s in enumerate(samples) if i not in held], [s for i, s in enumerate(samples) if i in held])


def _validation_loss(model: NJFModel, system, samples: list, config: NJFConfig, device) -> float:
    model.eval()
    total = 0.0
    with torch.no_grad():
        for s in samples:
            deltas, _, verts = _forward(model, system, [s], device)
            total += losses(config, [s], deltas, verts, device)[0].item()
    return total / len(samples)


def predict(model: NJFModel, system: poisson.PoissonSystem, samples, batch_size: int = 8) -> list[np.ndarray]:
    """X' = f(X0, S) for each sample: a list of (V, 3) float64 arrays, canonical, with X0's centroid, plus the
    model's pose correction (none for a model without one; a model with one needs samples prepared with pose=).

    No gradient tracking; samples are processed `batch_size` at a time (same results as one by one, to
    float32 rounding).
    """
    if not isinstance(model, NJFModel):
        raise ValueError(f"model must be an NJFModel, got {type(model).__name__}.")
    if model.topology and model.topology != topology_digest(system):
        raise ValueError(f"the model was trained for another template (faces digest {model.topology}, this "
                         f"system's is {topology_digest(system)}).")
    if batch_size < 1:
        raise ValueError(f"batch_size must be positive, got {batch_size}.")
    samples = _check_samples(system, samples, model.config, need_target=False)
    if model.n_pose_features:
        bad = [i for i, s in enumerate(samples) if s.pose_features.shape[0] != model.n_pose_features]
        if bad:
            raise ValueError(f"samples {bad[:5]} have {samples[bad[0]].pose_features.shape[0]} pose features, the "
                             f"model's pose correction takes {model.n_pose_features}; prepare them with "
                             "pose=<the fitted pose>.")
    device = next(model.parameters()).device
    out = []
    with _threads(model.config.threads), torch.inference_mode():
        was_training = model.training
        model.eval()
        for start in range(0, len(samples), batch_size):
            batch = samples[start:start + batch_size]
            _, _, verts = _forward(model, system, batch, device)
            verts = verts + _stack(batch, "centroid", verts.device)[:, None, :]
            if model.n_pose_features:
                verts = verts + model.pose_correction(_stack(batch, "pose_features", verts.device))
            out.extend(verts.cpu().numpy())
        model.train(was_training)
    return out


# --------------------------------------------------------------------------------------------------------
# Checkpoints (safetensors: tensors only, with a content hash in the metadata)


def _content_hash(tensors: dict[str, torch.Tensor], metadata: dict[str, str]) -> str:
    h = hashlib.sha256()
    for key in sorted(metadata):
        if key != "content_sha256":
            h.update(f"{key}={metadata[key]};".encode())
    for name in sorted(tensors):
        t = tensors[name].detach().cpu().contiguous()
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)};".encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def save_checkpoint(model: NJFModel, config: NJFConfig, path) -> Path:
    """Write the model's weights and buffers, its config and template digest to `path` (safetensors),
    atomically. `config` must describe the model's network (normally model.config). Returns path."""

    if not isinstance(model, NJFModel):
        raise ConfigError(f"model must be an NJFModel, got {type(model).__name__}.")
    arch = ("width", "depth", "code_width")
    if any(getattr(config, a) != getattr(model.config, a) for a in arch):
        raise ConfigError(f"config's {arch} = {tuple(getattr(config, a) for a in arch)} do not match the model's "
                          f"{tuple(getattr(model.config, a) for a in arch)}; pass model.config.")
    tensors = {k: v.detach().cpu().contiguous().clone() for k, v in model.state_dict().items()}
    metadata = {"format": FORMAT_NAME, "format_version": str(FORMAT_VERSION), "config": config.to_json(),
                "topology": model.topology, "face_features": str(FACE_FEATURES)}
    metadata["content_sha256"] = _content_hash(tensors, metadata)
    from safetensors.torch import save

    from bliss_core.tables import atomic_open

    path = Path(path)
    with atomic_open(path) as f:
        f.write(save(tensors, metadata=metadata))
    return path


def load_checkpoint(path, system: poisson.PoissonSystem) -> NJFModel:
    """Read a checkpoint written by `save_checkpoint` for the template of `system`; returns the model (eval
    mode, CPU; its config is model.config).

    Raises FileNotFoundError when there is no file, NJFCheckpointError when it is not a readable NJF
    checkpoint, has another format version, fails its content hash (tampered or corrupted), holds tensors
    of the wrong shapes, or was trained for another template.
    """
    from safetensors import safe_open

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no NJF checkpoint at {path}; train one (train_njf + save_checkpoint).")
    try:
        with safe_open(str(path), framework="pt") as fh:
            metadata = dict(fh.metadata() or {})
            tensors = {name: fh.get_tensor(name) for name in fh.keys()}
    except Exception as exc:  # safetensors raises its own error types for truncated / garbled headers
        raise NJFCheckpointError(f"{path} is not a readable safetensors checkpoint ({type(exc).__name__}: "
                                 f"{exc}); re-create it with save_checkpoint.") from None
    if metadata.get("format") != FORMAT_NAME:
        raise NJFCheckpointError(f"{path} is not an NJF checkpoint (format {metadata.get('format')!r}, expected "
                                 f"{FORMAT_NAME!r}).")
    if metadata.get("format_version") not in _READABLE_VERSIONS:
        raise NJFCheckpointError(f"{path} has NJF checkpoint format {metadata.get('format_version')!r}; this code "
                                 f"reads {', '.join(_READABLE_VERSIONS)}. Retrain, or use a matching release.")
    stored = metadata.get("content_sha256", "")
    if stored != _content_hash(tensors, metadata):
        raise NJFCheckpointError(f"{path} fails its content hash: its weights or metadata were modified or "
                                 "corrupted after saving. Restore it or retrain.")
    try:
        config = NJFConfig.from_json(metadata["config"])
    except (KeyError, ValueError, TypeError) as exc:
        raise NJFCheckpointError(f"{path} holds no valid NJF config ({exc}).") from None
    digest = topology_digest(system)
    if metadata.get("topology") != digest:
        raise NJFCheckpointError(f"{path} was trained for another template (faces digest "
                                 f"{metadata.get('topology')!r}; this system, {system.n_verts} vertices and "
                                 f"{system.n_faces} faces, has {digest!r}). Retrain for this template.")
    if metadata.get("face_features") != str(FACE_FEATURES):
        raise NJFCheckpointError(f"{path} uses {metadata.get('face_features')} face features; this code computes "
                                 f"{FACE_FEATURES}. Retrain with this release.")
    try:
        model = NJFModel(config, digest, *_correction_shape(tensors))
    except (ValueError, IndexError, RuntimeError) as exc:
        raise NJFCheckpointError(f"{path} holds a malformed pose correction ({exc}).") from None
    if metadata["format_version"] == "1":  # written before the pose correction: none
        tensors.update({k: v for k, v in model.state_dict().items() if k in _CORRECTION_BUFFERS and k not in tensors})
    expected = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    got = {k: tuple(v.shape) for k, v in tensors.items()}
    if expected != got:
        wrong = sorted(k for k in expected.keys() & got.keys() if expected[k] != got[k])
        raise NJFCheckpointError(
            f"{path} does not fit the network of its config: missing {sorted(expected.keys() - got.keys())}, "
            f"unexpected {sorted(got.keys() - expected.keys())}, wrong shapes "
            f"{[(k, got[k], expected[k]) for k in wrong]}.")
    model.load_state_dict(tensors, strict=True)
    return model.eval()
