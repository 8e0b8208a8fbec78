"""A virtual 4-tower laser body scanner (pure numpy + open3d ray casting).

The body stands in the pipeline frame: z up, metres, feet on the floor z=0, body axis near x=y=0, facing -y
(its left is +x). Four towers stand around it on the diagonals; each carries a column of heads that look
horizontally (the end heads slightly tilted towards the body) and sweep a regular grid of rays. The first hit of
each ray is a raw return; realistic defects are then applied, one helper per effect, in this order:

1. incidence dropout: full return below 55 degrees between ray and surface normal, none past 80;
2. uneven density: a per-head gain times a smooth random field over space;
3. missing patches: Poisson(2) balls of radius 3-8 cm around random visible points are removed;
4. subsampling to the target count (order kept: head by head, ray by ray);
5. depth noise along the ray, sigma drawn per scan from 2-5 mm;
6. outliers (uniform in the scan's bounding box, and small clusters a few cm off the surface along the normal),
   inserted at random places in the point order;
7. a floor cut (z below 5 mm removed).

Occlusion holes (soles, top of the head, armpits, crotch, inner arms) come from the geometry alone. The head
scanner (`scanner_config.HEAD_SCANNER`) is the same machine with a ring of single heads at face height and one
more head above the axis looking down (`top_head_height_m`); a head stands with its neck's cut on the floor. Every
surface point keeps its ground truth: hit triangle, barycentric coordinates of the noise-free point, triangle
normal, head id. All randomness comes from the caller's generator; open3d ray casting is deterministic, so the
same seed gives the same scan whatever the thread count.

Its settings are `scanner_config.ScannerConfig`; `report.render_scans_png` draws scans.

Dimension letters: V vertices, F faces, P scan points, H heads, N rays.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import open3d as o3d

from bliss_core.scanner_config import STEP_LIMITS_DEG, ScannerConfig

__all__ = ["ScanResult", "head_poses", "scan_mesh"]

_PILOT_STEP_DEG = 1.0  # angular step of the cheap pilot pass that picks the real resolution


# --------------------------------------------------------------------------------------------------------------
# Result
# --------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class ScanResult:
    """One virtual scan with per-point ground truth. Arrays are read-only.

    points: (P,3) float32, metres, noisy positions (outliers included).
    face_ids: (P,) int32, triangle hit by the ray; -1 for outliers.
    barycentrics: (P,3) float32, of the noise-free surface point in that triangle (weights of its vertices
        0, 1, 2); zeros for outliers.
    normals: (P,3) float32, unit normal of the hit triangle; zeros for outliers.
    head_ids: (P,) int8, the head that produced the point (tower * heads_per_tower + level, see head_poses).
    config: the ScannerConfig used.
    noise_sigma_m: the depth-noise sigma drawn for this scan, metres.
    angular_step_deg: the ray-grid step used.
    n_rays, n_raw_hits: rays cast and first hits before any dropout.
    """

    points: np.ndarray
    face_ids: np.ndarray
    barycentrics: np.ndarray
    normals: np.ndarray
    head_ids: np.ndarray
    config: ScannerConfig
    noise_sigma_m: float
    angular_step_deg: float
    n_rays: int
    n_raw_hits: int

    @property
    def is_outlier(self) -> np.ndarray:
        """(P,) bool, True for points that are not on the surface."""
        return self.face_ids < 0


@dataclass
class _Points:
    """Per-point working arrays (internal). pos: (P,3) float64 true surface points (or outlier positions)."""

    pos: np.ndarray
    dirs: np.ndarray  # (P,3) unit ray directions (zeros for outliers)
    face_ids: np.ndarray  # (P,) int64
    bary: np.ndarray  # (P,3)
    normals: np.ndarray  # (P,3)
    head_ids: np.ndarray  # (P,)

    def take(self, index) -> "_Points":
        return _Points(*(getattr(self, f.name)[index] for f in dataclasses.fields(self)))

    @staticmethod
    def concat(parts: Sequence["_Points"]) -> "_Points":
        return _Points(*(np.concatenate([getattr(p, f.name) for p in parts]) for f in dataclasses.fields(_Points)))

    def __len__(self):
        return len(self.face_ids)


# --------------------------------------------------------------------------------------------------------------
# Heads and rays
# --------------------------------------------------------------------------------------------------------------


def head_poses(config: ScannerConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Positions and view directions of the heads.

    Returns origins (H,3) metres, forward (H,3) unit horizontal directions towards the body axis, and pitch
    (H,) degrees (positive: looking up). Head h = tower * heads_per_tower + level, levels from the bottom.
    """
    az = np.radians(np.asarray(config.tower_azimuths_deg))
    heights = np.linspace(*config.head_height_range_m, config.heads_per_tower)
    az_h = np.repeat(az, config.heads_per_tower)  # (H,) tower-major order
    z_h = np.tile(heights, len(az))
    origins = np.stack([config.tower_radius_m * np.cos(az_h), config.tower_radius_m * np.sin(az_h), z_h], axis=1)
    forward = np.stack([-np.cos(az_h), -np.sin(az_h), np.zeros_like(az_h)], axis=1)
    # pitch linear in height: 0 at mid-height, +tilt (up) at the bottom head, -tilt (down) at the top one
    low, high = config.head_height_range_m
    half = max((high - low) / 2, 1e-9)
    pitch = config.head_tilt_deg * np.clip(((low + high) / 2 - z_h) / half, -1.0, 1.0)
    return origins, forward, pitch


def _head_rays(config: ScannerConfig, step_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """The ray grid of every head: rays (N,6) float32 [origin, unit direction] and head ids (N,).

    Each head sweeps yaw and elevation in equal angular steps (a laser line scanner):
    dir = cos(el) (cos(yaw) forward + sin(yaw) right) + sin(el) z, with el = pitch + elevation offset.
    """
    origins, forward, pitch = head_poses(config)
    h_fov, v_fov = np.radians(config.fov_deg)
    step = np.radians(step_deg)
    yaw = np.arange(-h_fov / 2, h_fov / 2 + 1e-12, step)  # (Y,)
    dv = np.arange(-v_fov / 2, v_fov / 2 + 1e-12, step)  # (E,)
    right = np.stack([-forward[:, 1], forward[:, 0], np.zeros(len(forward))], axis=1)  # (H,3)
    el = np.radians(pitch)[:, None] + dv[None, :]  # (H,E)
    # horizontal part per (head, yaw): (H,Y,3)
    horiz = np.cos(yaw)[None, :, None] * forward[:, None, :] + np.sin(yaw)[None, :, None] * right[:, None, :]
    # dirs (H,E,Y,3) = cos(el) horiz + sin(el) z, then flattened in head, elevation, yaw order (scan lines)
    dirs = np.cos(el)[:, :, None, None] * horiz[:, None, :, :]
    dirs[..., 2] += np.sin(el)[:, :, None]
    n_per_head = len(dv) * len(yaw)
    rays = np.empty((len(origins), n_per_head, 6), dtype=np.float32)
    rays[:, :, :3] = origins[:, None, :]
    rays[:, :, 3:] = dirs.reshape(len(origins), n_per_head, 3)
    head_ids = np.repeat(np.arange(len(origins)), n_per_head)
    return rays.reshape(-1, 6), head_ids


def _top_head_rays(config: ScannerConfig, step_deg: float, head_id: int) -> tuple[np.ndarray, np.ndarray]:
    """The ray grid of the head above the axis looking down (`top_head_height_m`), like a tower head's with
    forward = -z, right = +x and up = +y: dir = cos(el) (cos(yaw) (-z) + sin(yaw) x) + sin(el) y."""
    h_fov, v_fov = np.radians(config.fov_deg)
    step = np.radians(step_deg)
    yaw = np.arange(-h_fov / 2, h_fov / 2 + 1e-12, step)  # (Y,)
    el = np.arange(-v_fov / 2, v_fov / 2 + 1e-12, step)  # (E,)
    ce, cy = np.cos(el)[:, None], np.cos(yaw)[None, :]  # (E,1), (1,Y)
    dirs = np.stack(np.broadcast_arrays(ce * np.sin(yaw)[None, :], np.sin(el)[:, None], -ce * cy), axis=-1)
    rays = np.empty((dirs.shape[0] * dirs.shape[1], 6), dtype=np.float32)
    rays[:, :3] = (0.0, 0.0, config.top_head_height_m)
    rays[:, 3:] = dirs.reshape(-1, 3)
    return rays, np.full(len(rays), head_id)


def _all_rays(config: ScannerConfig, step_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """The tower heads' rays (`_head_rays`), then the top head's when there is one (its id the last)."""
    rays, head_ids = _head_rays(config, step_deg)
    if config.top_head_height_m is None:
        return rays, head_ids
    top, top_ids = _top_head_rays(config, step_deg, config.n_heads - 1)
    return np.concatenate([rays, top]), np.concatenate([head_ids, top_ids])


def _build_scene(verts: np.ndarray, faces: np.ndarray) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene(nthreads=1)
    scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(verts, dtype=np.float32)),
                        o3d.core.Tensor(np.ascontiguousarray(faces, dtype=np.uint32)))
    return scene


def _cast(scene, rays: np.ndarray, head_ids: np.ndarray, threads: int) -> _Points:
    """First hits of the rays: true surface points with their triangle, barycentrics and normal."""
    out = scene.cast_rays(o3d.core.Tensor(rays), nthreads=threads)
    t = out["t_hit"].numpy()
    hit = np.flatnonzero(np.isfinite(t))
    o, d = rays[hit, :3].astype(np.float64), rays[hit, 3:].astype(np.float64)
    uv = out["primitive_uvs"].numpy()[hit].astype(np.float64)
    # Embree convention: point = (1-u-v) v0 + u v1 + v v2
    bary = np.column_stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]])
    return _Points(pos=o + t[hit, None] * d, dirs=d, face_ids=out["primitive_ids"].numpy()[hit].astype(np.int64),
                   bary=bary, normals=out["primitive_normals"].numpy()[hit].astype(np.float64),
                   head_ids=head_ids[hit])


# --------------------------------------------------------------------------------------------------------------
# Effects, one helper each
# --------------------------------------------------------------------------------------------------------------


def _incidence_keep_prob(hits: _Points, config: ScannerConfig) -> np.ndarray:
    """(P,) keep probability from the incidence angle: 1 below full, 0 past max, linear in the angle between."""
    cos_inc = np.abs(np.einsum("pi,pi->p", hits.dirs, hits.normals))  # |d . n|, either winding
    angle = np.degrees(np.arccos(np.clip(cos_inc, 0.0, 1.0)))
    span = config.incidence_max_deg - config.incidence_full_deg
    return np.clip((config.incidence_max_deg - angle) / span, 0.0, 1.0)


def _draw_density_field(config: ScannerConfig, rng: np.random.Generator):
    """A smooth random keep-probability field f(x) in [1 - depth, 1] (a callable on (P,3) points).

    s(x) = mean_k sin(2 pi u_k . x / lambda_k + phi_k), u_k random unit vectors; f = 1 - depth (s + 1) / 2.
    """
    k = config.density_terms
    u = rng.normal(size=(k, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    wavelength = rng.uniform(*config.density_wavelength_m, size=k)
    phase = rng.uniform(0.0, 2 * np.pi, size=k)
    wave = 2 * np.pi * u / wavelength[:, None]  # (k,3) wave vectors

    def field(points: np.ndarray) -> np.ndarray:
        s = np.sin(points @ wave.T + phase).mean(axis=1)
        return 1.0 - config.density_depth * (s + 1.0) / 2.0

    return field


def _keep_prob(hits: _Points, config: ScannerConfig, gains: np.ndarray, field) -> np.ndarray:
    """(P,) total keep probability: incidence x head gain x density field."""
    return _incidence_keep_prob(hits, config) * gains[hits.head_ids] * field(hits.pos)


def _patch_mask(hits: _Points, config: ScannerConfig, rng: np.random.Generator) -> np.ndarray:
    """(P,) True for points inside a missing patch: Poisson(rate) balls centred on random visible points."""
    n_patches = rng.poisson(config.patch_rate) if len(hits) else 0
    centres = hits.pos[rng.integers(0, len(hits), size=n_patches)]
    radii = rng.uniform(*config.patch_radius_m, size=n_patches)
    inside = np.zeros(len(hits), dtype=bool)
    for c, r in zip(centres, radii):
        inside |= np.einsum("pi,pi->p", hits.pos - c, hits.pos - c) < r * r
    return inside


def _subsample(points: _Points, n: int, rng: np.random.Generator) -> _Points:
    """At most n points drawn without replacement, in their original (scan-line) order."""
    if len(points) <= n:
        return points
    return points.take(np.sort(rng.choice(len(points), size=n, replace=False)))


def _add_depth_noise(points: _Points, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """(P,3) noisy positions: true point + N(0, sigma) along the unit ray direction."""
    return points.pos + rng.normal(0.0, sigma, size=len(points))[:, None] * points.dirs


def _outlier_points(pos: np.ndarray, head_ids: np.ndarray) -> _Points:
    n = len(pos)
    zeros = np.zeros((n, 3))
    return _Points(pos=pos, dirs=zeros, face_ids=np.full(n, -1, dtype=np.int64), bary=zeros, normals=zeros,
                   head_ids=head_ids)


def _uniform_outliers(n: int, box_points: np.ndarray, n_heads: int, rng: np.random.Generator) -> _Points:
    """n points uniform in the axis-aligned bounding box of box_points (the scan volume)."""
    if n == 0 or len(box_points) == 0:
        return _outlier_points(np.zeros((0, 3)), np.zeros(0, dtype=np.int64))
    lo, hi = box_points.min(axis=0), box_points.max(axis=0)
    return _outlier_points(rng.uniform(lo, hi, size=(n, 3)), rng.integers(0, n_heads, size=n))


def _cluster_outliers(n: int, surface: _Points, config: ScannerConfig, rng: np.random.Generator) -> _Points:
    """n points in clusters of ~cluster_size near random surface points, offset along the normal.

    Each point: seed + normal * U(offset range) + tangential Gaussian jitter (jitter with its normal part removed).
    """
    if n == 0 or len(surface) == 0:
        return _outlier_points(np.zeros((0, 3)), np.zeros(0, dtype=np.int64))
    n_clusters = -(-n // config.outlier_cluster_size)
    seeds = rng.integers(0, len(surface), size=n_clusters)[np.arange(n) % n_clusters]  # (n,) seed per point
    normal = _outward(surface.normals[seeds], surface.dirs[seeds])
    jitter = rng.normal(0.0, config.outlier_cluster_spread_m, size=(n, 3))
    jitter -= np.einsum("pi,pi->p", jitter, normal)[:, None] * normal
    offset = rng.uniform(*config.outlier_offset_m, size=n)[:, None] * normal
    return _outlier_points(surface.pos[seeds] + offset + jitter, surface.head_ids[seeds])


def _outward(normals: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Normals flipped to face the ray's origin (the visible side), whatever the mesh winding."""
    sign = np.where(np.einsum("pi,pi->p", normals, dirs) > 0, -1.0, 1.0)
    return normals * sign[:, None]


def _insert_randomly(surface: _Points, extra: _Points, rng: np.random.Generator) -> _Points:
    """surface in its order, with each extra point inserted at a random position."""
    positions = rng.integers(0, len(surface) + 1, size=len(extra)) - 0.5  # before surface point k
    order = np.argsort(np.concatenate([np.arange(len(surface)), positions]), kind="stable")
    return _Points.concat([surface, extra]).take(order)


# --------------------------------------------------------------------------------------------------------------
# Entry point
# --------------------------------------------------------------------------------------------------------------


def _check_mesh(verts, faces) -> tuple[np.ndarray, np.ndarray]:
    verts = np.asarray(verts, dtype=np.float64)
    faces = np.asarray(faces)
    if verts.ndim != 2 or verts.shape[1] != 3 or len(verts) < 3 or not np.isfinite(verts).all():
        raise ValueError(f"scan_mesh: verts must be a finite (V,3) array with V >= 3, got shape {verts.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0 or not np.issubdtype(faces.dtype, np.integer):
        raise ValueError(f"scan_mesh: faces must be a non-empty (F,3) integer array, got {faces.shape} "
                         f"{faces.dtype}")
    if faces.min() < 0 or faces.max() >= len(verts):
        raise ValueError(f"scan_mesh: face indices must be in [0, {len(verts)}), got [{faces.min()}, "
                         f"{faces.max()}]")
    return verts, faces


def _auto_step(scene, config, gains, field, n_surface: int, threads: int) -> float:
    """Angular step making the expected survivors of dropout and density oversample x n_surface.

    A pilot grid at step s0 gives expected survivors S0; the count scales as 1/step^2, so
    step = s0 sqrt(S0 / (oversample n_surface)).
    """
    rays, head_ids = _all_rays(config, _PILOT_STEP_DEG)
    pilot = _cast(scene, rays, head_ids, threads)
    expected = _keep_prob(pilot, config, gains, field).sum()
    if expected <= 0:
        raise ValueError("scan_mesh: the mesh is not visible from the scanner heads; it must stand on the floor "
                         "z=0 near the axis x=y=0, z up, in metres")
    step = _PILOT_STEP_DEG * math.sqrt(expected / (config.oversample * n_surface))
    return float(np.clip(step, *STEP_LIMITS_DEG))


def scan_mesh(verts, faces, config: ScannerConfig, rng: np.random.Generator, *, threads: int = 1) -> ScanResult:
    """Scan a triangle mesh with the virtual 4-tower scanner.

    verts: (V,3) metres, pipeline frame (z up, feet on z=0, axis near x=y=0, facing -y); faces: (F,3) int.
    rng: the only source of randomness (same seed, same scan). threads: ray-casting threads (0: all cores);
    the result does not depend on it.
    """
    verts, faces = _check_mesh(verts, faces)
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"scan_mesh: rng must be a numpy Generator (np.random.default_rng(seed)), got {type(rng)}")
    scene = _build_scene(verts, faces)
    # per-scan draws
    sigma = rng.uniform(*config.noise_mm) / 1000.0
    gains = rng.uniform(*config.head_gain_range, size=config.n_heads)
    field = _draw_density_field(config, rng)
    n_uniform = round(config.outlier_uniform_fraction * config.target_points)
    n_cluster = round(config.outlier_cluster_fraction * config.target_points)
    n_surface = config.target_points - n_uniform - n_cluster
    step = config.angular_step_deg or _auto_step(scene, config, gains, field, n_surface, threads)
    # 1. raw returns
    rays, ray_heads = _all_rays(config, step)
    hits = _cast(scene, rays, ray_heads, threads)
    # 2-4. dropout, density, patches, subsampling
    keep = rng.random(len(hits)) < _keep_prob(hits, config, gains, field)
    kept = hits.take(keep)
    kept = kept.take(~_patch_mask(kept, config, rng))
    surface = _subsample(kept, n_surface, rng)
    # 5. depth noise
    surface.pos = _add_depth_noise(surface, sigma, rng)
    # 6. outliers
    outliers = _Points.concat([_uniform_outliers(n_uniform, surface.pos, config.n_heads, rng),
                               _cluster_outliers(n_cluster, surface, config, rng)])
    scan = _insert_randomly(surface, outliers, rng)
    # 7. floor cut
    scan = scan.take(scan.pos[:, 2] >= config.floor_cut_m)
    return _result(scan, config, sigma, step, len(rays), len(hits))


def _result(scan: _Points, config, sigma, step, n_rays, n_raw_hits) -> ScanResult:
    arrays = dict(points=scan.pos.astype(np.float32), face_ids=scan.face_ids.astype(np.int32),
                  barycentrics=scan.bary.astype(np.float32), normals=scan.normals.astype(np.float32),
                  head_ids=scan.head_ids.astype(np.int8))
    for a in arrays.values():
        a.setflags(write=False)
    return ScanResult(**arrays, config=config, noise_sigma_m=float(sigma), angular_step_deg=float(step),
                      n_rays=int(n_rays), n_raw_hits=int(n_raw_hits))
