"""The pose correction of f: a ridge regression from the fitted pose's joint rotations (root excluded) to the
per-vertex residual X - X0, in closed form, its ridge weight picked by exact leave-one-out error (none when no
weight beats a zero correction). See `bliss_core.njf`'s module doc for its role.

Dimension letters: N pairs, D pose features, V vertices, R rank of the solution.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import torch

from bliss_core import poisson

__all__ = ["CORRECTION_BUFFERS", "PoseCorrection", "RIDGE_WEIGHTS", "fit_correction_into", "fit_pose_correction"]

CORRECTION_BUFFERS = ("pose_mean", "pose_scale", "correction_basis", "correction_coefficients", "correction_bias")
"""The buffers of an NJFModel that hold its pose correction."""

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


def fit_correction_into(model, system, samples: list) -> tuple[list, dict]:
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
