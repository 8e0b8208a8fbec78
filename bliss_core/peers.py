"""A peer a user would otherwise pick: trimesh's non-rigid ICP (`trimesh.registration.nricp_amberg`,
Amberg et al. 2007), run from the same starting alignment as BLiSS's deformation step.

Start: the projection g(S) = (betas, pose) of the scan gives the posed PCA fit LBS(X0, pose), which overlays
the scan; nricp_amberg deforms that mesh onto the scan points (the job NJF does in BLiSS). Its posed result
is un-posed with each vertex's blended transform of X0 (as in `baselines`), giving a canonical registration
comparable with the ground truth.

Pitfalls handled (../shared/notes/peers.md): a point-cloud target needs `use_faces=False`; a failed call can
leave the caller's mesh rescaled in place, so the peer gets its own copies; `distance_threshold` is relative
to the source's bounding-box diagonal.

Dimension letters: V vertices, P scan points.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from bliss_core import skinning
from bliss_core.baselines import blended_transforms
from bliss_core.errors import ConfigError

__all__ = ["NricpConfig", "PeerResult", "register_nricp"]


@dataclass(frozen=True)
class NricpConfig:
    """Settings of the trimesh peer (trimesh's defaults, but for the point-cloud target and a subsample)."""

    scan_points: int | None = 50_000
    """Scan points given to the peer (fixed random subsample; None: all). peers.md measured it at 50k."""
    distance_threshold: float = 0.1
    """Matches farther than this share of the source's bounding-box diagonal are ignored (trimesh default)."""
    steps: tuple[tuple[float, float, float, int], ...] | None = None
    """nricp_amberg's schedule, (smoothness ws, landmark weight wl, normal weight wn, max iterations) per step;
    None: trimesh's default schedule (tests use a short one)."""
    seed: int = 0

    def __post_init__(self):
        if self.scan_points is not None and not (isinstance(self.scan_points, int) and self.scan_points >= 100):
            raise ConfigError(f"nricp: scan_points must be an integer >= 100 or None, got {self.scan_points!r}")
        if not (isinstance(self.distance_threshold, (int, float)) and self.distance_threshold > 0):
            raise ConfigError(f"nricp: distance_threshold must be > 0, got {self.distance_threshold!r}")


@dataclass(frozen=True, eq=False)
class PeerResult:
    canonical: np.ndarray  # (V, 3) un-posed result
    posed: np.ndarray  # (V, 3) the peer's output, in the scan's (pipeline) frame
    seconds: float  # the peer's own time (not the projection's)


def register_nricp(template, x0, pose, scan_points, config: NricpConfig | None = None) -> PeerResult:
    """Deform LBS(X0, pose) onto the scan points (P, 3) with trimesh's nricp_amberg; metres, pipeline frame."""
    import trimesh

    cfg = config or NricpConfig()
    x0 = np.array(x0, dtype=np.float64)
    pose = np.array(pose, dtype=np.float64)
    points = np.array(scan_points, dtype=np.float64)
    if x0.shape != template.verts.shape or points.ndim != 2 or points.shape[1] != 3 or len(points) < 100:
        raise ConfigError(f"nricp: need X0 of shape {template.verts.shape} and (P >= 100, 3) scan points, got "
                          f"{x0.shape} and {points.shape}")
    if cfg.scan_points is not None and len(points) > cfg.scan_points:
        rng = np.random.default_rng(cfg.seed)
        points = points[np.sort(rng.choice(len(points), cfg.scan_points, replace=False))]
    y0 = skinning.pose_verts(x0, pose, template.weights, template.joint_regressor, template.parents)
    source = trimesh.Trimesh(y0.copy(), np.array(template.faces), process=False)
    t0 = time.perf_counter()
    steps = [list(s) for s in cfg.steps] if cfg.steps else None
    posed = np.asarray(trimesh.registration.nricp_amberg(source, points.copy(), steps=steps, use_faces=False,
                                                         distance_threshold=cfg.distance_threshold),
                       dtype=np.float64)
    seconds = time.perf_counter() - t0
    # un-pose with X0's blended transforms: x' = x0 + M_v^-1 (y - y0)
    blended = blended_transforms(template, x0, pose)
    canonical = x0 + np.linalg.solve(blended[..., :3], (posed - y0)[..., None])[..., 0]
    return PeerResult(canonical=canonical, posed=posed, seconds=seconds)
