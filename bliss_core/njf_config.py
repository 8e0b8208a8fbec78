"""Settings of the deformation network f (NJF), its inputs and its training (`NJFConfig`).

See `bliss_core.njf` for the method these settings tune; measured effects of their values are in
docs/BENCHMARKS.md ("The deformation model f alone").
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass

import numpy as np

from bliss_core.errors import ConfigError

__all__ = ["DEVICES", "NJFConfig"]

DEVICES = ("auto", "cpu", "cuda")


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
    """Decoupled weight decay (AdamW) of the network's weights, >= 0."""
    feature_noise: float = 0.0
    """Standard deviation of Gaussian noise added to the standardized face features while training
    (a regularizer), >= 0."""
    batch_size: int = 1
    """Pairs per optimizer step (the paper: one)."""
    validation_fraction: float = 0.3
    """Share of the training pairs held out (seeded choice, at least one when > 0 and there are >= 2 pairs)
    to keep the weights of the epoch with the lowest validation loss, or the starting weights when no epoch
    beats them (early stopping: with tens of pairs the network over-fits long trainings). 0: train on all
    pairs and keep the last epoch. Range [0, 1). Why 0.3: docs/BENCHMARKS.md."""
    patience: int | None = 12
    """Training stops once this many epochs in a row have not lowered the held-out loss (with held-out pairs;
    the weights kept are those of the best epoch either way, so only a later new best is given up). None: all
    `epochs`. On round-1 pairs of three collections (14 trainings, several seeds) the best of 40 epochs came at
    0-27, new bests at most 9 epochs apart in 13 of them and 13 in one (a held-out loss 0.6 % lower); at 12, the
    default seeds train 16 epochs at paper scale (126 s against 384 s), 12 on the demo and 25 on heads, and keep
    the weights they kept before (docs/BENCHMARKS.md, "f's training stops when it stops learning"). Heads train
    every epoch (anny-head's default): on the head demo's collection f's first gain came after epoch 12."""
    seed: int = 0
    """Seeds the weights, the order of the pairs and the scan / vertex subsamples."""
    threads: int | None = 1
    """torch CPU threads while training and predicting (None: leave torch's setting); restored afterwards."""
    device: str = "auto"
    """"auto" (CUDA when available, else CPU), "cpu" or "cuda" (checked when training). The Poisson solve
    always runs on the CPU (float64, cached factor); the network on this device."""
    vertex_loss_weight: float = 10.0
    """Weight of the vertex L2 (mean over vertices of the squared distance, in vertex_unit_m^2)."""
    vertex_unit_m: float = 0.01
    """Length unit of the vertex L2, metres (default: cm, so that the vertex and Jacobian terms are of one order:
    in metres the vertex term would be ~1e-3 of the Jacobian term and be ignored)."""
    jacobian_loss_weight: float = 1.0
    """Weight of the tangent-restricted Jacobian L2 (mean over faces of the squared Frobenius norm)."""
    correction_shape: bool = True
    """The pose correction reads, beside the fitted pose, X0's coordinates in the round's shape space (g's
    error follows the shape it found as well as the pose: paper preset, round 1, registration 1.27 -> 1.20 cm
    centred, demo 1.37 -> 1.36; docs/BENCHMARKS.md, "What f learns"). False: the pose alone (checkpoints
    written before it)."""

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
        if self.patience is not None and (not isinstance(self.patience, (int, np.integer))
                                          or isinstance(self.patience, bool) or self.patience < 1):
            raise ConfigError(f"NJFConfig.patience must be None or a positive integer, got {self.patience!r}.")
        if self.threads is not None and (not isinstance(self.threads, (int, np.integer)) or self.threads < 1):
            raise ConfigError(f"NJFConfig.threads must be None or a positive integer, got {self.threads!r}.")
        if not isinstance(self.correction_shape, bool):
            raise ConfigError(f"NJFConfig.correction_shape must be true or false, got {self.correction_shape!r}.")
        if self.device not in DEVICES:
            raise ConfigError(f"NJFConfig.device must be one of {DEVICES}, got {self.device!r}.")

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
        data.setdefault("correction_shape", False)  # written before the correction read the shape
        return cls(**data)

