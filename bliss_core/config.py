"""The settings of a BLiSS run (`BlissConfig`) and where the project's data lives (`data_root`).

One `BlissConfig` holds every setting of a run; it is validated on construction (ConfigError) and recorded
with every round (rounds/<n>/round.json). Its `digest()` covers the settings that change results (not the
number of rounds, workers or threads), so results are keyed by it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from bliss_core.checks import is_int, is_number
from bliss_core.errors import ConfigError
from bliss_core.final_fit import FinalFitConfig
from bliss_core.fit_config import FitConfig
from bliss_core.njf_config import NJFConfig
from bliss_core.selection import ACCEPTANCE_RULES

__all__ = ["BlissConfig", "DEFORMERS", "RUN_CONTROL_FIELDS", "TASK_RUNNERS", "data_root"]

RUN_CONTROL_FIELDS = ("rounds", "max_workers", "torch_threads", "task_runner", "dask_address")
"""BlissConfig fields that change how a run executes, not what it computes (left out of the digest)."""
TASK_RUNNERS = ("threads", "processes", "dask")
DEFORMERS = ("none", "njf", "displacement", "edge")
"""The deformation model f of a round (`deformers.make_deformer`): "none" (PCA only, X' = X0), "njf"
(Neural Jacobian Fields, trained each round), or a non-rigid baseline of the paper, "displacement"
(BASELINE 1) or "edge" (BASELINE 2)."""


def data_root() -> Path:
    """Where templates and caches live: $BLISS_DATA_DIR, or the project's data/ folder."""
    return Path(os.environ.get("BLISS_DATA_DIR", Path(__file__).resolve().parents[1] / "data"))


@dataclass(frozen=True)
class BlissConfig:
    """Every setting of a BLiSS run. Validated on construction (ConfigError); JSON round trip with
    `to_dict` / `from_dict` (which also reads the settings of older versions); `digest()` keys what the
    settings compute."""

    k: int = 11
    """Number of PCA components of the shape space B_PCA (the paper: 11). Needs k + 1 registrations."""
    k_max: int | None = None
    """None: every round's space has k components (the paper). A number: the space grows with R_PCA, a round
    with n registrations using min(k_max, max(k, n // 2)) components (`components_for`): a larger space is only
    worth having with components to express it (docs/BENCHMARKS.md, "A space that grows")."""
    bliss_weight: float = 1.0
    """Weight in the PCA of a registration BLiSS accepted, relative to a manual one (1: the paper's plain PCA).
    Below 1 its errors weigh less in the components while it still adds the body's shape: with a growing space
    (k_max) the components otherwise model those errors (docs/BENCHMARKS.md, "which registrations enter R_PCA")."""
    pca_pairs: bool = True
    """Whether f (the NJF deformer) also learns from the manual registrations of R_PCA, each scan's X0 fitted
    with the space of the other R_PCA registrations (leave-one-out, so that X0 errs as on a new scan), besides
    the R_DEFORM pairs (the paper's only ones). False: R_DEFORM only. Measured: docs/BENCHMARKS.md, "f from
    every manual registration"."""
    fit: FitConfig = field(default_factory=FitConfig)
    """Settings of the projection g(S) (pose + shape fit)."""
    njf: NJFConfig = field(default_factory=NJFConfig)
    """Settings of the deformation network f and its training (used when deformer is "njf")."""
    final_fit: FinalFitConfig = field(default_factory=FinalFitConfig)
    """Settings of the final fit of the registration to the scan, after the deformer (`final_fit`)."""
    deformer: str = "njf"
    """The deformation model f, one of DEFORMERS: "none" (PCA only: X' = X0, nothing trained), "njf" (trained
    each round on R_DEFORM), "displacement" or "edge" (`baselines.register_nonrigid` with its default settings;
    nothing trained)."""
    acceptance: str = "outliers"
    """How a round's threshold on the scores D is set, one of `selection.ACCEPTANCE_RULES`: "outliers" (every
    registration but the outliers of the round's scores, th = median(D) + 3 * 1.4826 MAD(D)) or "paper" (the
    paper's th = min(D) + std(D)); anny-head workspaces start from "paper" (`template_profile`). Measured:
    docs/BENCHMARKS.md, "Which registrations the space learns from"."""
    threshold_ceiling_mm: float = 20.0
    """Absolute cap of the acceptance threshold (Chamfer, mm): th = min(the rule's threshold, ceiling)."""
    chamfer_trim_fraction: float = 0.0
    """Share of the scan points farthest from the registration left out of the score (outliers), [0, 1)."""
    njf_warm_start: bool = False
    """Start each round's NJF training from the previous round's weights (the paper re-initializes)."""
    evaluate_rounds: bool = True
    """Register the eval split every round and record v2v against the ground truth, where it exists."""
    rounds: int = 3
    """Number of rounds a bootstrap runs to (the workspace's total)."""
    max_workers: int = 0
    """Scans registered in parallel (0: one per CPU core)."""
    torch_threads: int = 1
    """torch / BLAS / KD-tree threads per worker (1 keeps workers x threads within the cores)."""
    task_runner: str = "threads"
    """"threads" (a bounded thread pool), "processes" (Prefect's process pool: the fit is Python-heavy and holds
    the GIL, so threads barely overlap; processes use every core) or "dask" (prefect-dask: a LocalCluster of
    processes, or the scheduler at `dask_address`)."""
    dask_address: str | None = None
    """Address of an existing Dask scheduler (tcp://host:8786); None starts a LocalCluster."""

    def __post_init__(self):
        if not is_int(self.k) or self.k < 1:
            raise ConfigError(f"k (PCA components) must be a positive integer, got {self.k!r}")
        if self.k_max is not None and (not is_int(self.k_max) or self.k_max < self.k):
            raise ConfigError(f"k_max must be null (k fixed) or an integer >= k = {self.k}, got {self.k_max!r}")
        if isinstance(self.bliss_weight, bool) or not isinstance(self.bliss_weight, (int, float)) \
                or not 0 < self.bliss_weight <= 1:
            raise ConfigError(f"bliss_weight must be a number in (0, 1] (a BLiSS registration's weight in the PCA "
                              f"relative to a manual one), got {self.bliss_weight!r}")
        if not isinstance(self.fit, FitConfig):
            raise ConfigError(f"fit must be a FitConfig, got {type(self.fit).__name__}")
        if not isinstance(self.njf, NJFConfig):
            raise ConfigError(f"njf must be an NJFConfig, got {type(self.njf).__name__}")
        if not isinstance(self.final_fit, FinalFitConfig):
            raise ConfigError(f"final_fit must be a FinalFitConfig, got {type(self.final_fit).__name__}")
        for name in ("njf_warm_start", "evaluate_rounds", "pca_pairs"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"{name} must be true or false, got {getattr(self, name)!r}")
        if self.deformer not in DEFORMERS:
            raise ConfigError(f"deformer must be one of {DEFORMERS}, got {self.deformer!r}")
        if self.acceptance not in ACCEPTANCE_RULES:
            raise ConfigError(f"acceptance must be one of {ACCEPTANCE_RULES}, got {self.acceptance!r}")
        if not is_number(self.threshold_ceiling_mm) or self.threshold_ceiling_mm <= 0:
            raise ConfigError(f"threshold_ceiling_mm must be a positive number of millimetres, got "
                              f"{self.threshold_ceiling_mm!r}")
        if not is_number(self.chamfer_trim_fraction) or not 0 <= self.chamfer_trim_fraction < 1:
            raise ConfigError(f"chamfer_trim_fraction must be in [0, 1), got {self.chamfer_trim_fraction!r}")
        if not is_int(self.rounds) or self.rounds < 1:
            raise ConfigError(f"rounds must be a positive integer, got {self.rounds!r}")
        if not is_int(self.max_workers) or self.max_workers < 0:
            raise ConfigError(f"max_workers must be a non-negative integer (0: one per core), got {self.max_workers!r}")
        if not is_int(self.torch_threads) or self.torch_threads < 1:
            raise ConfigError(f"torch_threads must be a positive integer, got {self.torch_threads!r}")
        if self.task_runner not in TASK_RUNNERS:
            raise ConfigError(f"task_runner must be one of {TASK_RUNNERS}, got {self.task_runner!r}")
        if self.dask_address is not None and (not isinstance(self.dask_address, str) or not self.dask_address):
            raise ConfigError(f"dask_address must be a scheduler address such as 'tcp://host:8786' or null, "
                              f"got {self.dask_address!r}")

    @property
    def trains(self) -> bool:
        """True when a round trains its deformer (only NJF does)."""
        return self.deformer == "njf"

    @property
    def residual_components(self) -> int:
        """Directions of R_DEFORM the round's final fit gets beside the space (`FinalFitConfig.residual_components`):
        only where the final fit runs and moves the shape coefficients, and the round trains a deformer."""
        ff = self.final_fit
        return ff.residual_components if ff.enabled and ff.fit_betas and self.trains else 0

    @property
    def calibration_components(self) -> int:
        """Components the round's calibration reads (`FinalFitConfig.calibration_components`): only where the
        final fit runs and the round trains a deformer (its training pairs are the calibration's)."""
        ff = self.final_fit
        return ff.calibration_components if ff.enabled and self.trains else 0

    @property
    def workers(self) -> int:
        """Resolved number of parallel workers (max_workers, or the CPU cores)."""
        return self.max_workers or max(1, os.cpu_count() or 1)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict (nested dicts for fit, njf and final_fit)."""
        return json.loads(json.dumps(dataclasses.asdict(self)))

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any] | None) -> "BlissConfig":
        """A config from a (possibly partial) dict; unknown keys or bad values raise ConfigError. The settings
        of older versions load too: `use_njf` false means deformer "none" (true: the `deformer` given)."""
        data = _upgrade(dict(data or {}))
        _check_keys("config", data, cls)
        for name, sub in (("fit", FitConfig), ("njf", NJFConfig), ("final_fit", FinalFitConfig)):
            value = data.get(name)
            if isinstance(value, Mapping):
                value = dict(value)
                _check_keys(name, value, sub)
                if "trust_radius" in value and isinstance(value["trust_radius"], list):
                    value["trust_radius"] = tuple(value["trust_radius"])
                try:
                    data[name] = sub(**value)
                except ConfigError:
                    raise
                except (TypeError, ValueError) as exc:
                    raise ConfigError(f"invalid {name} settings {value}: {exc}") from None
        try:
            return cls(**data)
        except ConfigError:
            raise
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"invalid configuration: {exc}") from None

    @classmethod
    def recorded(cls, data: Mapping[str, Any]) -> "BlissConfig":
        """The config a round recorded (round.json), read as the version that wrote it ran: without a `final_fit` entry,
        no final fit; without `final_fit.passes`, one pass; without `final_fit.first_pose_iterations`, a first pose
        step like the others; without `final_fit.residual_components`, the space alone in its pose steps; without
        `final_fit.calibration_components`, no calibration of the registrations; without
        `final_fit.calibration_made_pairs`, a calibration from the manual pairs alone; without
        `fit.max_shape_step`, no cap on g's shape steps; without `fit.coarse_vertices`, g's coarse stage at every
        vertex; without `fit.retry_chamfer_mm`, no second fit of a bad one; without `fit.bone_length_sd`, the
        space alone; without `fit.fine_shape_prior_scale`, the betas let go in the fine stage like the pose;
        without `pca_pairs`, f from R_DEFORM alone; without `njf.correction_shape`, f's pose correction from the
        pose alone; without `njf.patience`, f trained every epoch; without `acceptance`, the paper's threshold."""
        data = dict(data)
        data.setdefault("pca_pairs", False)  # f learned from R_DEFORM alone before the setting
        data.setdefault("acceptance", "paper")  # and a round accepted by the paper's threshold
        data.setdefault("final_fit", {"enabled": False})
        if isinstance(data["final_fit"], Mapping):
            data["final_fit"] = dict(data["final_fit"])
            data["final_fit"].setdefault("passes", 1)  # the final fit ran one pass before it had more
            data["final_fit"].setdefault("first_pose_iterations", None)  # and a first pose step like the others
            data["final_fit"].setdefault("residual_components", 0)  # and the space alone in its pose steps
            data["final_fit"].setdefault("calibration_components", 0)  # and no calibration after it
            data["final_fit"].setdefault("calibration_made_pairs", 0)  # and one from the manual pairs alone
        if isinstance(data.get("fit"), Mapping):
            data["fit"] = dict(data["fit"])
            data["fit"].setdefault("max_shape_step", None)  # nor had g a cap on its shape steps
            data["fit"].setdefault("coarse_vertices", None)  # nor a coarse stage at a subset of the vertices
            data["fit"].setdefault("retry_chamfer_mm", None)  # nor a second fit of a bad one
            data["fit"].setdefault("bone_length_sd", None)  # nor segment lengths beside the space
            data["fit"].setdefault("fine_shape_prior_scale", None)  # and its fine stage let the betas go too
        if isinstance(data.get("njf"), Mapping):
            data["njf"] = dict(data["njf"])
            data["njf"].setdefault("correction_shape", False)  # f's correction read the pose alone
            data["njf"].setdefault("patience", None)  # and f trained every epoch
        return cls.from_dict(data)

    @classmethod
    def coerce(cls, config, template: str | None = None) -> "BlissConfig":
        """None (defaults), a dict, a JSON string or a BlissConfig -> BlissConfig. With `template` (a template
        name), None, a dict or a string start from that template's defaults (`TemplateProfile.config_defaults`:
        none for anny-7k) and override them; a BlissConfig is taken as it is."""
        if isinstance(config, cls):
            return config
        if config is None:
            config = {}
        if isinstance(config, str):
            try:
                config = json.loads(config)
            except json.JSONDecodeError as exc:
                raise ConfigError(f"configuration is not valid JSON: {exc}") from None
        if not isinstance(config, Mapping):
            raise ConfigError(f"configuration must be a mapping of settings, got {type(config).__name__}")
        if template is not None:
            from bliss_core.template_profile import profile_of

            config = _merged(profile_of(template).config_defaults, config)
        return cls.from_dict(config)

    def components_for(self, n_registrations: int) -> int:
        """Components of the shape space of a round whose R_PCA has `n_registrations` (see `k_max`)."""
        if self.k_max is None:
            return self.k
        return min(self.k_max, max(self.k, n_registrations // 2))

    def replace(self, **changes) -> "BlissConfig":
        return dataclasses.replace(self, **changes)

    def digest(self) -> str:
        """16 hex digits of the sha256 of the settings that change results (run control left out). It hashes
        the settings as versions before the single `deformer` setting wrote them (use_njf, and deformer only
        when not "njf"), so the digests of existing workspaces stay valid."""
        data = {k: v for k, v in self.to_dict().items() if k not in RUN_CONTROL_FIELDS}
        data["njf"].pop("threads", None)  # speed only
        data["njf"].pop("device", None)
        if data["njf"]["patience"] is None or not self.trains:
            del data["njf"]["patience"]  # every epoch, or no f: as versions before training stopped early hashed it
        if not data["njf"]["correction_shape"] or not self.trains:
            del data["njf"]["correction_shape"]  # the pose alone, or no f: as versions before the setting hashed it
        if not data["final_fit"]["enabled"]:
            del data["final_fit"]  # as versions before the final fit hashed it
        else:
            if data["final_fit"]["passes"] == 1:  # one pass: as versions before `passes` hashed it
                del data["final_fit"]["passes"], data["final_fit"]["restart_shape_prior"]
            if data["final_fit"]["first_pose_iterations"] is None:  # as versions before the setting hashed it
                del data["final_fit"]["first_pose_iterations"]
            if not self.residual_components:  # none used: as versions before the setting hashed it
                del data["final_fit"]["residual_components"]
            if not self.calibration_components:  # likewise
                del data["final_fit"]["calibration_components"]
            # the pairs made from earlier rounds' registrations change the calibration, whose version keys the
            # round's model; the setting itself leaves round 1 and every other step as they were
            del data["final_fit"]["calibration_made_pairs"]
        if data["k_max"] is None:
            del data["k_max"]  # k fixed: as versions before a growing space hashed it
        if data["bliss_weight"] == 1:
            del data["bliss_weight"]  # the plain PCA: as versions before the weights hashed it
        # the acceptance rule decides which registrations the next round's space learns from, and that space's
        # version keys it there; this round's model and results do not depend on it
        del data["acceptance"]
        if not data["pca_pairs"] or not self.trains:
            del data["pca_pairs"]  # f from R_DEFORM alone, or no f to train: as versions before the setting
        if data["fit"]["max_shape_step"] is None:
            del data["fit"]["max_shape_step"]  # likewise before the cap on g's shape steps
        if data["fit"]["retry_chamfer_mm"] is None:
            del data["fit"]["retry_chamfer_mm"]  # likewise before a bad fit was run again
        if data["fit"]["coarse_vertices"] is None:
            del data["fit"]["coarse_vertices"]  # and before the coarse stage used a subset of the vertices
        if data["fit"]["bone_length_sd"] is None:
            del data["fit"]["bone_length_sd"]  # and before g fitted segment lengths
        if data["fit"]["fine_shape_prior_scale"] is None:
            del data["fit"]["fine_shape_prior_scale"]  # and before the betas' prior held in the fine stage
        data["use_njf"] = data["deformer"] != "none"
        if data["deformer"] in ("none", "njf"):
            del data["deformer"]
        return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:16]


def _merged(base: Mapping, over: Mapping) -> dict:
    """`over` on top of `base`, nested mappings merged key by key (neither is modified)."""
    out = dict(base)
    for key, value in over.items():
        out[key] = _merged(out[key], value) if isinstance(value, Mapping) and isinstance(out.get(key), Mapping) else value
    return out


def _upgrade(data: dict) -> dict:
    """Settings written before `deformer` named every choice: use_njf false -> deformer "none"."""
    if "use_njf" in data:
        use = data.pop("use_njf")
        if not isinstance(use, bool):
            raise ConfigError(f"use_njf must be true or false, got {use!r} (it is now deformer: one of {DEFORMERS})")
        if not use:
            data["deformer"] = "none"
    return data


def _check_keys(what: str, data: Mapping, cls) -> None:
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"unknown {what} setting(s) {unknown}; known: {sorted(names)}")
