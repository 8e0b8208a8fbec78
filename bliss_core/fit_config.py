"""Settings of the projection g(S) (`FitConfig`), validated on construction; `bliss_core.fit` describes the
method they tune."""

from __future__ import annotations

from dataclasses import dataclass

from bliss_core.checks import is_number
from bliss_core.errors import ConfigError

__all__ = ["FitConfig"]


@dataclass(frozen=True)
class FitConfig:
    """Settings of the projection g(S). Lengths in metres, angles in degrees."""

    coarse_points: int = 3000  # scan points used in the first iterations (and the facing search)
    fine_points: int = 10000  # scan points used afterwards
    coarse_vertices: int | None = 2500  # model vertices in the coarse stage's energy (a deterministic subset);
    # None: all (as rounds recorded before it ran)
    facing_iterations: int = 6  # coarse iterations run from each facing candidate before one is chosen
    coarse_iterations: int = 16  # iterations on the coarse scan subset, the facing ones included
    fine_iterations: int = 8
    trust_radius: tuple[float, float] = (0.15, 0.02)  # model->scan inclusion radius, annealed start -> end
    robust_scale: float = 0.5  # Geman-McClure scale of the scan->model residuals, relative to the trust radius
    residual_scale: float = 0.005  # residuals are measured in units of this (typical scan noise)
    pose_prior_deg: float = 12.0  # spread of each limb bone's rotation around the A-pose
    trunk_prior_deg: float = 5.0  # spread for spine, neck, head and clavicles, which vary little
    pose_prior_weight: float = 0.5
    fine_prior_scale: float = 0.1  # the pose priors and the segment lengths' are scaled by this in the fine stage
    # (they guide, then let go)
    fine_shape_prior_scale: float | None = 1.0  # the betas' prior is scaled by this in the fine stage: held, the
    # space's coefficients are not traded for the pose, and a larger space gives a better X0 (docs/BENCHMARKS.md,
    # "A prior that holds"); None: by fine_prior_scale (as rounds recorded before it)
    rigid_iterations: int = 2  # first iterations move only the body as a whole (translation, root rotation)
    max_rotation_step: float = 0.25  # radians: a larger step is scaled down (a trust region on rotations)
    max_shape_step: float | None = 1.0  # whitened units: a longer step of the betas is scaled down (a trust
    # region); None: no cap (as rounds recorded before it ran)
    upright_prior_weight: float = 1.0
    shape_prior_weight: float = 0.02  # on whitened betas (units of each component's std)
    bone_length_sd: float | None = 0.01  # metres: spread of each of the template's length segments
    # (`TemplateProfile.length_segments`), fitted with the betas beside the space; None: the space alone (as
    # rounds recorded before it)
    damping: float = 1e-3  # initial Levenberg-Marquardt damping, relative to the diagonal
    tolerance: float = 0.05  # relative energy change in the last iteration that counts as converged
    max_fit_chamfer_mm: float = 25.0  # a fit whose Chamfer exceeds this is flagged as not converged
    retry_chamfer_mm: float | None = 15.0  # a fit whose Chamfer exceeds this is run again from other subsamples
    # (seed + 1) and the better kept (a typical body fits at 7-12 mm); None: never (as rounds recorded before it)
    seed: int = 0

    def __post_init__(self):
        for name in ("coarse_points", "fine_points", "facing_iterations", "coarse_iterations", "fine_iterations"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"fit config: {name} must be >= 1, got {getattr(self, name)}")
        for name in ("robust_scale", "residual_scale", "pose_prior_deg", "max_fit_chamfer_mm"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"fit config: {name} must be > 0, got {getattr(self, name)}")
        if self.coarse_vertices is not None and not (isinstance(self.coarse_vertices, int)
                                                     and self.coarse_vertices >= 1):
            raise ConfigError(f"fit config: coarse_vertices must be a positive integer or null (all), got "
                              f"{self.coarse_vertices!r}")
        if self.retry_chamfer_mm is not None and not (is_number(self.retry_chamfer_mm) and self.retry_chamfer_mm > 0):
            raise ConfigError(f"fit config: retry_chamfer_mm must be > 0 (mm) or null (never refit), got "
                              f"{self.retry_chamfer_mm!r}")
        if self.bone_length_sd is not None and not (is_number(self.bone_length_sd) and self.bone_length_sd > 0):
            raise ConfigError(f"fit config: bone_length_sd must be > 0 (metres) or null (the space alone), got "
                              f"{self.bone_length_sd!r}")
        if self.fine_shape_prior_scale is not None and not (is_number(self.fine_shape_prior_scale)
                                                             and self.fine_shape_prior_scale > 0):
            raise ConfigError(f"fit config: fine_shape_prior_scale must be > 0 or null (fine_prior_scale), got "
                              f"{self.fine_shape_prior_scale!r}")
        if self.max_shape_step is not None and not self.max_shape_step > 0:
            raise ConfigError(f"fit config: max_shape_step must be > 0 or null (no cap), got {self.max_shape_step}")
        if not (self.trust_radius[0] >= self.trust_radius[1] > 0):
            raise ConfigError(f"fit config: trust_radius must be (start >= end > 0), got {self.trust_radius}")
