"""Is a scan plausibly one person standing upright? (issue 16: a sphere, a box, two people side by side and an
upside-down body passed ingest and came out "registered").

Measured in the pipeline frame (metres, z up, floor at z = 0) on horizontal slices, relative to the height H:
the top slice (z > 0.9 H) of a standing person is the head, narrow (at most 0.142 H over the small demo
collection's 170 synthetic bodies: 0.08-0.14 H); the bottom slice (z < 0.1 H) holds the feet and shins, wider
(at least 0.34 H there, with the A-pose stance the method assumes). A slice's width is the larger of its robust
extents (1st-99th percentile) along the principal horizontal axes of the whole scan.

- top slice more than MIN_FOOT_TO_HEAD (1.15) times as wide as the bottom: upside down (a head on the floor,
  feet at the top): `upside_down`;
- top slice wider than MAX_HEAD_WIDTH (0.25 H): two people, an object, a sphere: `not_a_body`;
- bottom slice less than MIN_FOOT_TO_HEAD times as wide as the top: a column or box with no head: `not_a_body`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .errors import ScanError
from .subsample import subsample_points

SLICE = 0.1  # fraction of the height in the top and bottom slices
MAX_HEAD_WIDTH = 0.25  # of the height
MIN_FOOT_TO_HEAD = 1.15
MIN_POINTS = 500  # fewer points than this: too few to judge, no check
REASONS = ("not_a_body", "upside_down")


def slice_widths(points) -> tuple[float, float, float]:
    """(height H in metres, top slice width / H, bottom slice width / H) of (P, 3) pipeline-frame points."""
    points = np.asarray(points, dtype=np.float64)
    z = points[:, 2]
    height = float(np.percentile(z, 99.9))
    xy = points[:, :2] - np.median(points[:, :2], axis=0)
    _, axes = np.linalg.eigh(np.cov(xy.T))  # columns: minor, major horizontal axis
    uv = xy @ axes  # (P, 2) coordinates along the two axes

    def width(mask) -> float:
        if mask.sum() < 10:
            return 0.0
        lo, hi = np.percentile(uv[mask], [1, 99], axis=0)
        return float((hi - lo).max()) / height

    return height, width(z > (1 - SLICE) * height), width(z < SLICE * height)


def check_standing_body(points, path=None) -> None:
    """Raise ScanError (reason `not_a_body` or `upside_down`, see the module doc) unless the points look like
    one person standing upright; scans of fewer than MIN_POINTS points are not judged."""
    points = np.asarray(points)
    if len(points) < MIN_POINTS:
        return
    height, top, bottom = slice_widths(subsample_points(points))  # percentiles of 200k points: bounded time
    where = f"scan {path}: " if path is not None else ""
    if top > MIN_FOOT_TO_HEAD * bottom:
        raise ScanError(
            f"{where}it looks upside down: its top is {top * height:.2f} m wide and its bottom {bottom * height:.2f} m "
            "(a standing person has the narrow head at the top and the feet on the floor); turn it over (rotate it "
            "180 degrees about a horizontal axis) in the scanner software and ingest it again",
            reason="upside_down", path=Path(path) if path is not None else None)
    if top > MAX_HEAD_WIDTH:
        raise ScanError(
            f"{where}it does not look like one standing person: its top {SLICE:.0%} is {top * height:.2f} m wide, a "
            f"head is narrower than {MAX_HEAD_WIDTH * height:.2f} m (two people, an object?); scan one person, "
            "standing, in A-pose",
            reason="not_a_body", path=Path(path) if path is not None else None)
    if bottom < MIN_FOOT_TO_HEAD * top:
        raise ScanError(
            f"{where}it does not look like one standing person: it is as wide at the floor ({bottom * height:.2f} m) "
            f"as at the top ({top * height:.2f} m), a column or box rather than a body with a head and feet; scan "
            "one person, standing, in A-pose (feet apart)",
            reason="not_a_body", path=Path(path) if path is not None else None)
