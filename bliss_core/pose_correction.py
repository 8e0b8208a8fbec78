"""The pose correction of f: a ridge regression from the fitted pose's joint rotations (root excluded), and X0's
coordinates in the round's space (`njf_inputs.correction_features`), to the per-vertex residual X - X0, in closed
form, in two parts (the residual's shape and its mean), each with its ridge weight picked by exact leave-one-out
error and kept only where an outer leave-one-out of that choice beats a zero correction. See `bliss_core.njf`'s
module doc for its role.

Dimension letters: N pairs, D pose features (and shape coordinates), V vertices, R rank of the solution.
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
    coefficients (R, 3V) are the ridge solution in the pairs' principal directions (R <= number of pairs), the
    sum of two parts (`fit_pose_correction`): the residual's shape and its mean. ridge_weight /
    translation_ridge_weight: each part's weight, None where that part is zero (both None: R = 0, bias 0).
    loo_rmse_m / zero_rmse_m: RMS per-vertex error over the pairs of X0 + the leave-one-out correction / of X0.
    loo (N, V, 3): each pair's leave-one-out correction (or None)."""

    mean: np.ndarray
    scale: np.ndarray
    basis: np.ndarray
    coefficients: np.ndarray
    bias: np.ndarray
    ridge_weight: float | None = None
    translation_ridge_weight: float | None = None
    loo_rmse_m: float = math.nan
    zero_rmse_m: float = math.nan
    loo: np.ndarray | None = None

    def evaluate(self, features) -> np.ndarray:
        """C(f) (..., 3V) for features f (..., D), metres."""
        finite = np.isfinite(self.scale)
        z = np.where(finite, (np.asarray(features, np.float64) - self.mean) / np.where(finite, self.scale, 1.0), 0.0)
        return (z @ self.basis.T) @ self.coefficients + self.bias

    @classmethod
    def empty(cls, n_features: int, rank: int = 0, n_verts: int = 0) -> "PoseCorrection":
        return cls(np.zeros(n_features), np.ones(n_features), np.zeros((rank, n_features)),
                   np.zeros((rank, 3 * n_verts)), np.zeros(3 * n_verts if n_features else 0))


@dataclass(frozen=True)
class _Ridge:
    """Ridge regressions of several targets on one standardized, centred design, in its principal directions."""

    mean: np.ndarray
    scale: np.ndarray
    U: np.ndarray
    sv: np.ndarray
    Vt: np.ndarray

    @classmethod
    def of(cls, F: np.ndarray) -> "_Ridge":
        mean, std = F.mean(0), F.std(0)
        varies = std > 1e-9
        A = np.where(varies, (F - mean) / np.where(varies, std, 1.0), 0.0)  # (N, D), centred
        U, sv, Vt = np.linalg.svd(A, full_matrices=False)
        keep = sv > 1e-9 * max(sv.max(initial=0.0), 1.0)
        return cls(mean, np.where(varies, std, np.inf), U[:, keep], sv[keep], Vt[keep])

    def select(self, Y: np.ndarray, ridge_weights) -> tuple[float | None, np.ndarray]:
        """(the weight with the lowest exact leave-one-out MSE, if it beats zero, else None; the (N, M)
        leave-one-out residuals with that weight, Y itself for None) for targets Y (N, M), intercept
        unpenalized (hat-matrix shortcut)."""
        n = len(Y)
        Yc = Y - Y.mean(0)
        UtY = self.U.T @ Yc
        best = (float((Y ** 2).sum(1).mean()), None, Y)
        for lam in ridge_weights:
            shrink = self.sv ** 2 / (self.sv ** 2 + lam)
            hat_diag = (self.U ** 2) @ shrink + 1.0 / n  # diagonal of the hat matrix, intercept included
            loo_residual = (Yc - self.U @ (shrink[:, None] * UtY)) / (1.0 - hat_diag)[:, None]
            mse = float((loo_residual ** 2).sum(1).mean())
            if mse < best[0]:
                best = (mse, float(lam), loo_residual)
        return best[1], best[2]

    def coefficients(self, Y: np.ndarray, lam: float) -> np.ndarray:
        """(R, M): the solution for targets Y (N, M) with weight lam (intercept: Y's mean)."""
        return (self.sv / (self.sv ** 2 + lam))[:, None] * (self.U.T @ (Y - Y.mean(0)))


def _nested_mse(ridge: _Ridge, Y: np.ndarray, ridge_weights) -> float:
    """MSE of the whole procedure (choose the weight by leave-one-out, fit) on each pair when it is fitted without
    that pair (outer leave-one-out): the choice of the weight is part of what is measured.

    `ridge`: the design of all N pairs, standardized once (with the intercept unpenalized its mean drops out; the
    scale of N - 1 pairs is N's to O(1/N)). Then each fold's inner leave-one-out is a leave-two-out of one ridge: with
    the hat matrix H of a weight, R = I - H and the residuals r = R Y, pairs i and j fitted without both have the
    residuals R[{i,j},{i,j}]^-1 (r_i, r_j). Only Gram matrices (N, N) of r are needed: all the folds of a weight
    cost O(N^3) together, where refitting each fold costs O(N^3) a fold (at N = 600, 330 s -> 14 s for a
    calibration: docs/BENCHMARKS.md, "Made pairs at k = 11")."""
    n = len(Y)
    gram = Y @ Y.T  # (N, N)
    sq = np.diag(gram)
    others = ~np.eye(n, dtype=bool)
    best_inner = (sq.sum() - sq) / (n - 1)  # fold i's zero correction: the mean |Y_j|^2 of its N - 1 pairs
    outer_error = sq.copy()  # and its error on pair i when it keeps zero
    for lam in ridge_weights:
        shrink = ridge.sv ** 2 / (ridge.sv ** 2 + lam)
        R = np.eye(n) - (ridge.U * shrink) @ ridge.U.T - 1.0 / n  # I - H, the intercept's 11^T / N included
        C = R @ gram @ R  # r r^T
        d, c = np.diag(R), np.diag(C)
        # |e_j|^2 of pair j in fold i: |R_ii r_j - R_ij r_i|^2 / (R_ii R_jj - R_ij^2)^2
        num = d[:, None] ** 2 * c[None, :] - 2.0 * d[:, None] * R * C + R ** 2 * c[:, None]
        det = d[:, None] * d[None, :] - R ** 2
        inner = np.where(others, num / np.where(others, det, 1.0) ** 2, 0.0).sum(1) / (n - 1)
        better = inner < best_inner
        best_inner = np.where(better, inner, best_inner)
        outer_error = np.where(better, c / d ** 2, outer_error)  # pair i's leave-one-out residual r_i / R_ii
    return float(outer_error.mean())


def fit_pose_correction(features, residuals, ridge_weights=RIDGE_WEIGHTS) -> PoseCorrection:
    """Ridge regression of residuals (N, V, 3) (X - X0) on pose features (N, D), with an unpenalized intercept,
    in two parts: the residual's shape (each pair's residual less its mean over the vertices: what the paper's
    centred v2v sees) and its mean (the shift of the centroid: only the raw canonical v2v sees it; for a head it
    is the neck's unobservable length, and with one weight for both it chose a weight that made the shape worse).
    Each part gets the weight of `ridge_weights` with the lowest exact leave-one-out error (hat-matrix shortcut),
    and is kept only if the whole procedure, the choice of the weight included, beats a zero correction under
    an outer leave-one-out (the best of several weights on 20 pairs looks better than it is). Fewer than 3
    pairs: zero."""
    F = np.asarray(features, dtype=np.float64)
    Y = np.asarray(residuals, dtype=np.float64)
    n, d = F.shape
    n_verts = Y.shape[1]
    zero_rmse = math.sqrt(float((Y ** 2).sum((1, 2)).mean()) / n_verts) if n else 0.0
    zero = dataclasses.replace(PoseCorrection.empty(d, 0, n_verts), loo_rmse_m=zero_rmse, zero_rmse_m=zero_rmse)
    if n < 3:
        return zero
    shift = Y.mean(axis=1)  # (N, 3)
    parts = {"shape": (Y - shift[:, None, :]).reshape(n, -1), "translation": shift}
    ridge = _Ridge.of(F)
    weights, loo_residuals = {}, {}
    for name, target in parts.items():
        lam, loo_residual = ridge.select(target, ridge_weights)
        if lam is not None and _nested_mse(ridge, target, ridge_weights) < float((target ** 2).sum(1).mean()):
            weights[name], loo_residuals[name] = lam, loo_residual
    if not weights:
        return zero
    coefficients = np.zeros((len(ridge.sv), 3 * n_verts))
    bias = np.zeros(3 * n_verts)
    loo_residual = Y.copy()
    if "shape" in weights:
        coefficients += ridge.coefficients(parts["shape"], weights["shape"])
        bias += parts["shape"].mean(0)
        loo_residual += (loo_residuals["shape"] - parts["shape"]).reshape(n, n_verts, 3)
    if "translation" in weights:
        coefficients += np.tile(ridge.coefficients(shift, weights["translation"]), n_verts)
        bias += np.tile(shift.mean(0), n_verts)
        loo_residual += (loo_residuals["translation"] - shift)[:, None, :]
    loo_rmse = math.sqrt(float((loo_residual ** 2).sum((1, 2)).mean()) / n_verts)
    return PoseCorrection(ridge.mean, ridge.scale, ridge.Vt, coefficients, bias, weights.get("shape"),
                          weights.get("translation"), loo_rmse, zero_rmse, loo=Y - loo_residual)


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
    info = dict(correction_ridge_weight=fit.ridge_weight,
                correction_translation_ridge_weight=fit.translation_ridge_weight,
                correction_loo_rmse_cm=100 * fit.loo_rmse_m,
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
