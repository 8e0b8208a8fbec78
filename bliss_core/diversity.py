"""Diversity of shape spaces (the paper's Table 4): farthest-point sampling and nearest-sample distances.

Each space is sampled with whitened coefficients z ~ N(0, I): x = mean + sum_k z_k sd_k b_k. From a pool of
such shapes, farthest-point sampling (FPS) keeps n that cover the space; then for the FPS samples of spaces
A and B, d(A -> B) is the mean over A's samples of the distance to the nearest sample of B (for A = B, the
nearest *other* sample). A space that covers another has a small distance to it.

Distance between two shapes (V, 3): the root-mean-square vertex distance ||x - y|| / sqrt(V), in cm (a
Euclidean distance, so FPS and the nearest-sample search agree with it).

Every shape of the spaces compared lies in the span of their means and components, so shapes are handled
as coordinates in one orthonormal basis Q of that span (3V x m, m <= sum of (K + 1)): distances in these
coordinates equal distances of the full vertex arrays, at a fraction of the memory.

Dimension letters: V vertices, K components, N shapes, m coordinates of the shared basis.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np

from bliss_core.errors import ConfigError

__all__ = [
    "diversity_table",
    "farthest_point_sampling",
    "farthest_point_sampling_naive",
    "nearest_distances",
    "nearest_distances_naive",
    "shared_basis",
]


def _check_points(x, name: str) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or len(x) == 0 or not np.isfinite(x).all():
        raise ConfigError(f"{name} must be a finite (N, D) array with N >= 1, got shape {x.shape}")
    return x


def farthest_point_sampling(points, n: int, start: int = 0) -> np.ndarray:
    """Indices (n,) of farthest-point samples of points (N, D): start with `start`, then repeatedly the point
    farthest from those chosen (ties: the lowest index). Keeps each point's distance to the chosen set and
    lowers it with every new sample: O(N D) per sample."""
    x = _check_points(points, "points")
    if not (isinstance(n, (int, np.integer)) and 1 <= n <= len(x)):
        raise ConfigError(f"n must be an integer in [1, {len(x)}] (the number of points), got {n!r}")
    if not (isinstance(start, (int, np.integer)) and 0 <= start < len(x)):
        raise ConfigError(f"start must be an index in [0, {len(x)}), got {start!r}")
    chosen = np.empty(n, dtype=np.int64)
    chosen[0] = start
    dist2 = ((x - x[start]) ** 2).sum(axis=1)
    for i in range(1, n):
        chosen[i] = int(np.argmax(dist2))
        dist2 = np.minimum(dist2, ((x - x[chosen[i]]) ** 2).sum(axis=1))
    return chosen


def farthest_point_sampling_naive(points, n: int, start: int = 0) -> np.ndarray:
    """Test oracle of `farthest_point_sampling`: each step recomputes every point's distance to every chosen
    point from scratch."""
    x = np.asarray(points, dtype=np.float64)
    chosen = [start]
    while len(chosen) < n:
        best, best_d = -1, -1.0
        for i in range(len(x)):
            d = min(float(np.sum((x[i] - x[j]) ** 2)) for j in chosen)
            if d > best_d:
                best, best_d = i, d
        chosen.append(best)
    return np.asarray(chosen, dtype=np.int64)


def nearest_distances(a, b, *, exclude_self: bool = False) -> np.ndarray:
    """(N_a,) Euclidean distance from each row of a (N_a, D) to its nearest row of b (N_b, D). exclude_self:
    a and b are the same set and each row's own match is skipped (needs N >= 2)."""
    from scipy.spatial import cKDTree

    a, b = _check_points(a, "a"), _check_points(b, "b")
    if a.shape[1] != b.shape[1]:
        raise ConfigError(f"a and b must have the same number of columns, got {a.shape[1]} and {b.shape[1]}")
    if exclude_self and (a.shape != b.shape or len(a) < 2):
        raise ConfigError("exclude_self needs the same set (N >= 2) as a and b")
    d, _ = cKDTree(b).query(a, k=2 if exclude_self else 1)
    return d[:, 1] if exclude_self else d


def nearest_distances_naive(a, b, *, exclude_self: bool = False) -> np.ndarray:
    """Test oracle of `nearest_distances`: all pairwise distances."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    d = np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(axis=2))
    if exclude_self:
        np.fill_diagonal(d, np.inf)
    return d.min(axis=1)


def shared_basis(spaces: Mapping[str, object]) -> np.ndarray:
    """Q (3V, m): an orthonormal basis of the span of every space's mean and components."""
    cols = []
    for space in spaces.values():
        cols.append(np.asarray(space.mean, np.float64).reshape(-1, 1))  # (3V, 1), vertex-major like components
        cols.append(np.asarray(space.components, np.float64).T)  # (3V, K)
    m = np.concatenate(cols, axis=1)
    q, r = np.linalg.qr(m)
    keep = np.abs(np.diag(r)) > 1e-10 * np.abs(np.diag(r)).max()  # drop directions already spanned
    return q[:, keep]


def _sample_coords(space, q: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, m) coordinates in Q of n shapes x = mean + B^T (sd * z), z ~ N(0, I)."""
    mean = q.T @ np.asarray(space.mean, np.float64).reshape(-1)  # (m,)
    comps = q.T @ (np.asarray(space.components, np.float64).T * np.asarray(space.stddev))  # (m, K), sd-scaled
    z = rng.standard_normal((n, len(space.stddev)))
    return mean + z @ comps.T


def diversity_table(spaces: Mapping[str, object], *, n_pool: int = 5000, n_samples: int = 500,
                    seed: int = 0) -> dict:
    """FPS of `n_samples` shapes from a pool of `n_pool` random shapes of each space (ShapeSpace objects of
    one template), then the mean nearest-sample distance (RMS vertex distance, cm) from each space's samples
    to each space's samples. Returns {"distance_cm": {a: {b: d(a -> b)}}, "n_samples": ..., "n_pool": ...}."""
    if len(spaces) < 1:
        raise ConfigError("diversity_table needs at least one shape space")
    if not (isinstance(n_pool, int) and isinstance(n_samples, int) and 2 <= n_samples <= n_pool):
        raise ConfigError(f"need integers 2 <= n_samples <= n_pool, got n_samples={n_samples!r}, n_pool={n_pool!r}")
    n_verts = {s.mean.shape[0] for s in spaces.values()}
    if len(n_verts) != 1:
        raise ConfigError(f"the shape spaces have different vertex counts {sorted(n_verts)}: not one template")
    scale_cm = 100.0 / np.sqrt(n_verts.pop())  # ||x - y|| in metres -> RMS vertex distance in cm
    q = shared_basis(spaces)
    rng = np.random.default_rng(seed)
    samples = {}
    for name, space in spaces.items():
        pool = _sample_coords(space, q, n_pool, rng)
        samples[name] = pool[farthest_point_sampling(pool, n_samples)]
    table = {a: {b: float(scale_cm * nearest_distances(samples[a], samples[b], exclude_self=a == b).mean())
                 for b in spaces} for a in spaces}
    return dict(distance_cm=table, n_samples=n_samples, n_pool=n_pool, seed=seed)
