"""Settings of the virtual body scanner (`ScannerConfig`: towers, heads, resolution, and every defect the
scanner applies; `bliss_core.scanner` describes them), validated on construction, with named presets.

Units are in the field names (_m metres, _mm millimetres, _deg degrees).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from bliss_core.errors import ConfigError

__all__ = ["HEAD_SCANNER", "SCANNER_PRESETS", "STEP_LIMITS_DEG", "ScannerConfig"]

STEP_LIMITS_DEG = (0.01, 2.0)
"""Range (degrees) of the scanner's angular step: a given one must lie in it; the automatic one is clipped to it."""


@dataclass(frozen=True)
class ScannerConfig:
    """Every setting of the virtual scanner. Validated on construction (ConfigError).

    Ranges are (low, high) pairs; a scan draws its value uniformly in the range.
    """

    #: Number of points the scan aims at (outliers included); the result is within a few % of it.
    target_points: int = 100_000
    #: Azimuths of the towers around the body axis, degrees, counter-clockwise from +x.
    tower_azimuths_deg: tuple[float, ...] = (45.0, 135.0, 225.0, 315.0)
    #: Horizontal distance from the body axis (x=y=0) to each tower, metres.
    tower_radius_m: float = 1.4
    #: Heads per tower, evenly spaced over `head_height_range_m`.
    heads_per_tower: int = 8
    #: Height of the lowest and highest head, metres. No head below the floor (low >= 0) or far above a head.
    head_height_range_m: tuple[float, float] = (0.05, 2.0)
    #: Pitch of the end heads towards the body's mid-height, degrees (the middle heads look horizontally;
    #: the pitch varies linearly with height: the top head looks down by this much, the bottom one up).
    head_tilt_deg: float = 10.0
    #: Horizontal and vertical field of view of each head, degrees (80 covers an A-posed body from a diagonal
    #: tower: the nearer hand is ~25 degrees off axis; 30 makes neighbouring heads overlap ~2.7 times).
    fov_deg: tuple[float, float] = (80.0, 30.0)
    #: Angular step of each head's ray grid, degrees. None: chosen per scan from a coarse pilot pass so that
    #: the expected number of returns surviving dropout and density is `oversample` x target (the raw hit
    #: count then lands at about 2-3 x target).
    angular_step_deg: float | None = None
    #: Expected survivors / target points when `angular_step_deg` is None (margin for the final subsampling).
    oversample: float = 1.3
    #: Depth noise sigma range, millimetres, applied along the ray direction.
    noise_mm: tuple[float, float] = (2.0, 5.0)
    #: Incidence angle (ray vs surface normal, degrees) below which every return is kept.
    incidence_full_deg: float = 55.0
    #: Incidence angle (degrees) past which no return is kept; keep probability is linear in between.
    incidence_max_deg: float = 80.0
    #: Range of the per-head gain (a multiplicative keep probability drawn once per head per scan).
    head_gain_range: tuple[float, float] = (0.7, 1.0)
    #: Depth of the smooth density field: its keep probability spans [1 - depth, 1].
    density_depth: float = 0.5
    #: Number of random plane waves summed to make the smooth density field.
    density_terms: int = 4
    #: Wavelength range of those waves, metres.
    density_wavelength_m: tuple[float, float] = (0.3, 1.0)
    #: Fraction of target points that are outliers uniform in the scan's bounding box.
    outlier_uniform_fraction: float = 0.003
    #: Fraction of target points that are outliers in clusters near the surface.
    outlier_cluster_fraction: float = 0.002
    #: Points per outlier cluster.
    outlier_cluster_size: int = 20
    #: Range of the offset of clustered outliers along the outward surface normal, metres.
    outlier_offset_m: tuple[float, float] = (0.01, 0.05)
    #: Tangential spread (sigma) of a cluster, metres.
    outlier_cluster_spread_m: float = 0.01
    #: Mean number of missing patches per scan (Poisson).
    patch_rate: float = 2.0
    #: Radius range of a missing patch, metres.
    patch_radius_m: tuple[float, float] = (0.03, 0.08)
    #: Points with z below this height (metres) are removed, outliers included.
    floor_cut_m: float = 0.005
    #: Height (metres) of one more head above the body axis (x=y=0) looking straight down, with the towers'
    #: field of view (the head scanner's crown sensor); None: none (the body scanner).
    top_head_height_m: float | None = None

    def __post_init__(self):
        for name in _RANGE_FIELDS:  # accept lists, store tuples of floats (hashable, frozen)
            object.__setattr__(self, name, _as_float_tuple(name, getattr(self, name)))
        object.__setattr__(self, "tower_azimuths_deg", _as_float_tuple(
            "tower_azimuths_deg", self.tower_azimuths_deg, length=None))
        for check in _CHECKS:
            check(self)

    @classmethod
    def preset(cls, name: str, **overrides) -> "ScannerConfig":
        """The named preset ("tiny": 20k points, for tests; "default": 100k; "head": the head scanner), with
        field overrides."""
        if name not in SCANNER_PRESETS:
            raise ConfigError(f"unknown scanner preset {name!r}; choose one of {sorted(SCANNER_PRESETS)}")
        return dataclasses.replace(SCANNER_PRESETS[name], **overrides)

    @property
    def n_heads(self) -> int:
        return len(self.tower_azimuths_deg) * self.heads_per_tower + (self.top_head_height_m is not None)


_RANGE_FIELDS = ("head_height_range_m", "fov_deg", "noise_mm", "head_gain_range", "density_wavelength_m",
                 "outlier_offset_m", "patch_radius_m")


def _as_float_tuple(name, value, length=2):
    try:
        out = tuple(float(x) for x in value)
    except (TypeError, ValueError):
        raise ConfigError(f"scanner config: {name} must be a sequence of numbers, got {value!r}") from None
    if (length is not None and len(out) != length) or not out:
        raise ConfigError(f"scanner config: {name} must have {length or 'at least 1'} values, got {value!r}")
    if not all(math.isfinite(x) for x in out):
        raise ConfigError(f"scanner config: {name} must be finite, got {value!r}")
    return out


def _require(ok: bool, message: str):
    if not ok:
        raise ConfigError(f"scanner config: {message}")


def _check_range(cfg, name, lo, hi):
    low, high = getattr(cfg, name)
    _require(lo <= low <= high <= hi, f"{name} must be (low, high) with {lo} <= low <= high <= {hi}, "
                                      f"got {(low, high)}")


def _check_counts(cfg):
    _require(isinstance(cfg.target_points, int) and 100 <= cfg.target_points <= 10_000_000,
             f"target_points must be an int in [100, 10,000,000], got {cfg.target_points!r}")
    _require(isinstance(cfg.heads_per_tower, int) and 1 <= cfg.heads_per_tower <= 64,
             f"heads_per_tower must be an int in [1, 64], got {cfg.heads_per_tower!r}")
    _require(isinstance(cfg.density_terms, int) and 1 <= cfg.density_terms <= 32,
             f"density_terms must be an int in [1, 32], got {cfg.density_terms!r}")
    _require(isinstance(cfg.outlier_cluster_size, int) and cfg.outlier_cluster_size >= 1,
             f"outlier_cluster_size must be a positive int, got {cfg.outlier_cluster_size!r}")


def _check_geometry(cfg):
    _require(0.3 <= cfg.tower_radius_m <= 10.0, f"tower_radius_m must be in [0.3, 10] m, got {cfg.tower_radius_m}")
    _check_range(cfg, "head_height_range_m", 0.0, 3.0)  # no head below the floor
    _require(0.0 <= cfg.head_tilt_deg <= 45.0, f"head_tilt_deg must be in [0, 45], got {cfg.head_tilt_deg}")
    h, v = cfg.fov_deg
    _require(0 < h < 180 and 0 < v < 180, f"fov_deg must be two angles in (0, 180) degrees, got {cfg.fov_deg}")
    step = cfg.angular_step_deg
    _require(step is None or STEP_LIMITS_DEG[0] <= step <= STEP_LIMITS_DEG[1],
             f"angular_step_deg must be None (automatic) or in {STEP_LIMITS_DEG} degrees, got {step!r}")
    _require(1.0 <= cfg.oversample <= 10.0, f"oversample must be in [1, 10], got {cfg.oversample}")
    top = cfg.top_head_height_m
    _require(top is None or (isinstance(top, (int, float)) and 0.1 <= top <= 5.0),
             f"top_head_height_m must be None (no top head) or a height in [0.1, 5] m, got {top!r}")


def _check_effects(cfg):
    _check_range(cfg, "noise_mm", 0.0, 100.0)
    _require(0.0 <= cfg.incidence_full_deg < cfg.incidence_max_deg <= 90.0,
             "incidence angles must satisfy 0 <= incidence_full_deg < incidence_max_deg <= 90, got "
             f"{cfg.incidence_full_deg} and {cfg.incidence_max_deg}")
    _check_range(cfg, "head_gain_range", 1e-3, 1.0)
    _require(0.0 <= cfg.density_depth < 1.0, f"density_depth must be in [0, 1), got {cfg.density_depth}")
    _check_range(cfg, "density_wavelength_m", 0.01, 100.0)
    for name in ("outlier_uniform_fraction", "outlier_cluster_fraction"):
        _require(0.0 <= getattr(cfg, name) <= 0.1, f"{name} must be in [0, 0.1], got {getattr(cfg, name)}")
    _check_range(cfg, "outlier_offset_m", 0.0, 1.0)
    _require(0.0 <= cfg.outlier_cluster_spread_m <= 1.0,
             f"outlier_cluster_spread_m must be in [0, 1] m, got {cfg.outlier_cluster_spread_m}")
    _require(0.0 <= cfg.patch_rate <= 100.0, f"patch_rate must be in [0, 100], got {cfg.patch_rate}")
    _check_range(cfg, "patch_radius_m", 0.0, 1.0)
    _require(0.0 <= cfg.floor_cut_m <= 0.5, f"floor_cut_m must be in [0, 0.5] m, got {cfg.floor_cut_m}")


_CHECKS = (_check_counts, _check_geometry, _check_effects)

HEAD_SCANNER = ScannerConfig(
    # a head scan stands like a body scan: the neck's cut on the floor z=0, the chin ~7 cm above it, the eyes
    # ~15 cm, the crown ~27 cm. Eight sensors in a ring at face height, 0.5 m from the axis, and one 0.75 m
    # above the floor looking down at the crown. Nothing looks up: no returns under the chin; the ear canals,
    # behind the ears and the nostrils are occluded.
    target_points=30_000, tower_azimuths_deg=tuple(range(0, 360, 45)), tower_radius_m=0.5, heads_per_tower=1,
    head_height_range_m=(0.15, 0.15), head_tilt_deg=0.0, fov_deg=(50.0, 60.0), top_head_height_m=0.75,
    noise_mm=(1.0, 2.0), density_wavelength_m=(0.05, 0.2), outlier_uniform_fraction=0.001,
    outlier_cluster_fraction=0.001, outlier_cluster_size=10, outlier_offset_m=(0.005, 0.02),
    outlier_cluster_spread_m=0.005, patch_rate=1.0, patch_radius_m=(0.01, 0.025))
"""The head scanner: head and neck only, 1-2 mm noise, holes under the chin, in the ears and nostrils."""

SCANNER_PRESETS: dict[str, ScannerConfig] = {
    "tiny": ScannerConfig(target_points=20_000),
    "default": ScannerConfig(),
    "head": HEAD_SCANNER,
}
