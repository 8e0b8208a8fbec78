"""A bounded, deterministic subsample of a scan's points for registration.

The fit, the un-posing and the Chamfer score cost time and memory in proportion to the scan's points, and need
far fewer than a dense scanner gives (issue 16: 5 million points took 60 s and 1.6 GB to register). Every scan is
registered from at most MAX_REGISTRATION_POINTS of its points: the same ones every time (a fixed seed, so reruns
reuse their results), in their file order. Scans of at most that many points (the synthetic presets have 20k and
100k) are used whole, exactly as before.
"""

from __future__ import annotations

import numpy as np

MAX_REGISTRATION_POINTS = 200_000
SEED = 20_240_501


def subsample_points(points, max_points: int = MAX_REGISTRATION_POINTS) -> np.ndarray:
    """(P, 3) points -> (min(P, max_points), 3): all of them, or a fixed random subset in file order.
    Deterministic: the same points give the same subset."""
    points = np.asarray(points)
    n = len(points)
    if n <= max_points:
        return points
    keep = np.random.default_rng(SEED).choice(n, size=max_points, replace=False)
    keep.sort()  # file order: neighbours in the file stay neighbours
    return points[keep]
