"""The network of f (`NJFModel`: parameters and buffers only) and the maths around it: the Jacobians it
predicts, a forward pass through the Poisson solve, and the loss (paper eq. 3; `bliss_core.njf`'s module doc).

Dimension letters: B batch, V vertices, F faces, C face features, D pose features, R correction rank.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import nn

from bliss_core import poisson
from bliss_core.njf_inputs import FACE_FEATURES
from bliss_core.pose_correction import PoseCorrection

if TYPE_CHECKING:
    from bliss_core.njf_config import NJFConfig

__all__ = ["NJFModel", "PointNet", "correction_shape", "forward_batch", "jacobians_of", "losses", "seeded_model",
           "stack_field"]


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

    def __init__(self, config: "NJFConfig", topology: str = "", n_pose_features: int = 0, correction_rank: int = 0,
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


def stack_field(samples, name: str, device) -> torch.Tensor:
    """The field `name` of every sample, stacked (B, ...) on `device`."""
    return torch.stack([getattr(s, name) for s in samples]).to(device)


def forward_batch(model: NJFModel, system, samples, device, generator=None, noise: float = 0.0):
    """(A (B, F, 3, 2) float32, P (B, F, 3, 3) float64, X' (B, V, 3) float64 centred) of a batch; with
    noise > 0, Gaussian feature noise drawn from `generator` (CPU)."""
    feats = stack_field(samples, "face_features", device)
    jitter = None
    if noise > 0:
        jitter = (noise * torch.randn(feats.shape, generator=generator)).to(device)
    deltas = model(feats, stack_field(samples, "shape_points", device), stack_field(samples, "scan_points", device), jitter)
    P = jacobians_of(system, stack_field(samples, "base_jacobians", device), deltas)
    return deltas, P, poisson.PoissonSolve.apply(P, system)


def losses(config: "NJFConfig", samples, deltas: torch.Tensor, verts: torch.Tensor, device):
    """(total, vertex L2, Jacobian L2) of a batch (paper eq. 3); see the module doc for the definitions."""
    target = stack_field(samples, "target", device)
    vertex = ((verts - target) / config.vertex_unit_m).square().sum(-1).mean()
    # P B - J(X) B = J(X0) B + A - J(X) B   (B^T B = I)
    residual = stack_field(samples, "base_tangent", device) - stack_field(samples, "target_tangent", device)
    jacobian = (residual + deltas.to(residual.dtype)).square().sum((-1, -2)).mean()
    return config.vertex_loss_weight * vertex + config.jacobian_loss_weight * jacobian, vertex, jacobian


def correction_shape(tensors) -> tuple[int, int, int]:
    """(n_pose_features, correction_rank, n_verts) of a state dict's pose-correction buffers ((0, 0, 0): none)."""
    if "pose_mean" not in tensors or "correction_coefficients" not in tensors:
        return 0, 0, 0
    n_verts = int(tensors["correction_bias"].shape[0]) // 3 if "correction_bias" in tensors else 0
    return int(tensors["pose_mean"].shape[0]), int(tensors["correction_coefficients"].shape[0]), n_verts


def seeded_model(config: "NJFConfig", topology: str, n_pose_features: int = 0, correction_rank: int = 0,
                 n_verts: int = 0) -> NJFModel:
    """A fresh NJFModel whose weights come from config.seed (the caller's global torch RNG is left as it was)."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(config.seed)
        return NJFModel(config, topology, n_pose_features, correction_rank, n_verts)
