"""One BLiSS round's numerics, per scan and per round (no Prefect here; `tasks/` and `flows/` wrap it).

Per scan (paper Algorithm 1, lines 14-20), `register_points`:
1. projection g(S) = (betas, theta) (`fit.project_scan`), X0 = mean + B betas (canonical);
2. the scan un-posed with theta (`skinning.unpose_points`), so that X0 and the scan share one frame;
3. X' = f(X0, S) (`njf.prepare_sample` + `njf.predict`); with no deformation model (round 0, "PCA only")
   X' = X0;
4. X' posed with theta (LBS, joints regressed from X'), in the scan's pipeline frame;
5. D(S) = two-sided Chamfer of the posed X' to the scan (`score_registration`, millimetres).

Per round: the threshold th = min(D) + std(D) over the round's candidates, capped by an absolute ceiling
(`threshold`), so that a scan that is not a body never enters the space just because it is the best of
what is left; a candidate is accepted when D < th (`accept`).

One `BlissConfig` holds every setting of a run; it is validated on construction and recorded with every
round. Its `digest()` covers the settings that change results (not the number of rounds or workers).

Files of a round, under `rounds/<n>/` of the workspace (`RoundPaths`): round.json (config, plan, status),
pca.npz (the shape space, with its version), njf.safetensors (the deformation model), model.json (the
model version), pairs/<scan_id>.npz (training pairs), candidates/<scan_id>.npz (per-scan results).

Dimension letters: V vertices, F faces, P scan points, J joints, K components.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import io
import json
import math
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np
import pyarrow as pa

from bliss_core import skinning, tables
from bliss_core.chamfer import ScanIndex, chamfer, kdtree_threads
from bliss_core.errors import BlissError, ConfigError, WorkspaceError
from bliss_core.fit import FitConfig, FitModel, project_scan
from bliss_core.njf import NJFConfig

__all__ = [
    "BlissConfig",
    "EVALUATIONS",
    "REGISTER_OUTPUT",
    "RoundModel",
    "RoundPaths",
    "RoundPlan",
    "ScanRegistration",
    "Threshold",
    "accept",
    "default_data_root",
    "deform_pair",
    "evaluate_registration",
    "load_candidate",
    "load_round_model",
    "model_version",
    "njf_checkpoint_version",
    "njf_pair_usable",
    "plan_round",
    "register_points",
    "render_histogram_png",
    "save_npz",
    "score_registration",
    "threshold",
    "worker_threads",
    "write_mesh_ply",
]

RUN_CONTROL_FIELDS = ("rounds", "max_workers", "torch_threads", "task_runner", "dask_address")
"""BlissConfig fields that change how a run executes, not what it computes (left out of the digest)."""
TASK_RUNNERS = ("threads", "processes", "dask")
DEFORMERS = ("njf", "displacement", "edge")


def _is_int(x) -> bool:
    return isinstance(x, (int, np.integer)) and not isinstance(x, bool)


def _is_number(x) -> bool:
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, bool) and math.isfinite(x)


@dataclass(frozen=True)
class BlissConfig:
    """Every setting of a BLiSS run. Validated on construction (ConfigError); JSON round trip with
    `to_dict` / `from_dict`; `digest()` keys what the settings compute."""

    k: int = 11
    """Number of PCA components of the shape space B_PCA (the paper: 11). Needs k + 1 registrations."""
    fit: FitConfig = field(default_factory=FitConfig)
    """Settings of the projection g(S) (pose + shape fit)."""
    njf: NJFConfig = field(default_factory=NJFConfig)
    """Settings of the deformation network f and its training."""
    use_njf: bool = True
    """False: "PCA only" (X' = X0, no deformation model is trained)."""
    deformer: str = "njf"
    """The deformation model f when use_njf is true: "njf" (Neural Jacobian Fields, trained each round) or one
    of the paper's non-rigid baselines, "displacement" (BASELINE 1) or "edge" (BASELINE 2), from
    `baselines.register_nonrigid` with its default settings (nothing is trained)."""
    threshold_ceiling_mm: float = 20.0
    """Absolute cap of the acceptance threshold (Chamfer, mm): th = min(min(D) + std(D), ceiling)."""
    chamfer_trim_fraction: float = 0.0
    """Share of the scan points farthest from the registration left out of the score (outliers), [0, 1)."""
    njf_warm_start: bool = False
    """Start each round's training from the previous round's weights (the paper re-initializes)."""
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
        if not _is_int(self.k) or self.k < 1:
            raise ConfigError(f"k (PCA components) must be a positive integer, got {self.k!r}")
        if not isinstance(self.fit, FitConfig):
            raise ConfigError(f"fit must be a FitConfig, got {type(self.fit).__name__}")
        if not isinstance(self.njf, NJFConfig):
            raise ConfigError(f"njf must be an NJFConfig, got {type(self.njf).__name__}")
        for name in ("use_njf", "njf_warm_start", "evaluate_rounds"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"{name} must be true or false, got {getattr(self, name)!r}")
        if self.deformer not in DEFORMERS:
            raise ConfigError(f"deformer must be one of {DEFORMERS}, got {self.deformer!r}")
        if not _is_number(self.threshold_ceiling_mm) or self.threshold_ceiling_mm <= 0:
            raise ConfigError(f"threshold_ceiling_mm must be a positive number of millimetres, got "
                              f"{self.threshold_ceiling_mm!r}")
        if not _is_number(self.chamfer_trim_fraction) or not 0 <= self.chamfer_trim_fraction < 1:
            raise ConfigError(f"chamfer_trim_fraction must be in [0, 1), got {self.chamfer_trim_fraction!r}")
        if not _is_int(self.rounds) or self.rounds < 1:
            raise ConfigError(f"rounds must be a positive integer, got {self.rounds!r}")
        if not _is_int(self.max_workers) or self.max_workers < 0:
            raise ConfigError(f"max_workers must be a non-negative integer (0: one per core), got {self.max_workers!r}")
        if not _is_int(self.torch_threads) or self.torch_threads < 1:
            raise ConfigError(f"torch_threads must be a positive integer, got {self.torch_threads!r}")
        if self.task_runner not in TASK_RUNNERS:
            raise ConfigError(f"task_runner must be one of {TASK_RUNNERS}, got {self.task_runner!r}")
        if self.dask_address is not None and (not isinstance(self.dask_address, str) or not self.dask_address):
            raise ConfigError(f"dask_address must be a scheduler address such as 'tcp://host:8786' or null, "
                              f"got {self.dask_address!r}")

    @property
    def trains_njf(self) -> bool:
        """True when rounds train an NJF (use_njf with the "njf" deformer)."""
        return self.use_njf and self.deformer == "njf"

    @property
    def workers(self) -> int:
        """Resolved number of parallel workers (max_workers, or the CPU cores)."""
        return self.max_workers or max(1, os.cpu_count() or 1)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict (nested dicts for fit and njf)."""
        return json.loads(json.dumps(dataclasses.asdict(self)))

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any] | None) -> "BlissConfig":
        """A config from a (possibly partial) dict; unknown keys or bad values raise ConfigError."""
        data = dict(data or {})
        _check_keys("config", data, cls)
        for name, sub in (("fit", FitConfig), ("njf", NJFConfig)):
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
    def coerce(cls, config) -> "BlissConfig":
        """None (defaults), a dict, a JSON string or a BlissConfig -> BlissConfig."""
        if isinstance(config, cls):
            return config
        if config is None:
            return cls()
        if isinstance(config, str):
            try:
                config = json.loads(config)
            except json.JSONDecodeError as exc:
                raise ConfigError(f"configuration is not valid JSON: {exc}") from None
        if not isinstance(config, Mapping):
            raise ConfigError(f"configuration must be a mapping of settings, got {type(config).__name__}")
        return cls.from_dict(config)

    def replace(self, **changes) -> "BlissConfig":
        return dataclasses.replace(self, **changes)

    def digest(self) -> str:
        """16 hex digits of the sha256 of the settings that change results (run control left out)."""
        data = {k: v for k, v in self.to_dict().items() if k not in RUN_CONTROL_FIELDS}
        data["njf"].pop("threads", None)  # speed only
        data["njf"].pop("device", None)
        if data["deformer"] == "njf":
            del data["deformer"]  # the default: digests of workspaces from before the field stay valid
        return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:16]


def _check_keys(what: str, data: Mapping, cls) -> None:
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"unknown {what} setting(s) {unknown}; known: {sorted(names)}")


def default_data_root() -> Path:
    """Where templates live: $BLISS_DATA_DIR, or the project's data/ folder."""
    return Path(os.environ.get("BLISS_DATA_DIR", Path(__file__).resolve().parents[1] / "data"))


# ----------------------------------------------------------------------------------------------------
# Threads


_blas_limit: dict = {}
_blas_lock = threading.Lock()


@contextlib.contextmanager
def worker_threads(n: int):
    """Run the body with n torch threads (process-wide), at most n BLAS threads (process-wide, kept) and n
    KD-tree (OpenMP) threads for the calling thread. With W parallel workers, n = 1 keeps W threads busy."""
    import torch

    with _blas_lock:
        if _blas_limit.get("n") != n:
            try:
                from threadpoolctl import threadpool_limits

                threadpool_limits(limits=n, user_api="blas")  # kept for the process (no context)
            except ImportError:  # pragma: no cover - threadpoolctl is a dependency
                pass
            _blas_limit["n"] = n
    if torch.get_num_threads() != n:
        torch.set_num_threads(n)
    with kdtree_threads(n):
        yield


# ----------------------------------------------------------------------------------------------------
# Files of a round


@dataclass(frozen=True)
class RoundPaths:
    """Paths of round `number` under a workspace's rounds/ folder."""

    rounds_dir: Path
    number: int

    @property
    def dir(self) -> Path:
        return Path(self.rounds_dir) / f"{self.number:03d}"

    @property
    def info(self) -> Path:
        return self.dir / "round.json"

    @property
    def pca(self) -> Path:
        return self.dir / "pca.npz"

    @property
    def pca_info(self) -> Path:
        return self.dir / "pca.json"

    @property
    def njf(self) -> Path:
        return self.dir / "njf.safetensors"

    @property
    def njf_info(self) -> Path:
        return self.dir / "njf.json"

    @property
    def model(self) -> Path:
        return self.dir / "model.json"

    def pair(self, scan_id: str) -> Path:
        return self.dir / "pairs" / f"{scan_id}.npz"

    def candidate(self, scan_id: str) -> Path:
        return self.dir / "candidates" / f"{scan_id}.npz"


def write_json(path: Path, data: Mapping) -> Path:
    """Write `data` as indented JSON, atomically."""
    with tables.atomic_open(path) as f:
        f.write((json.dumps(data, indent=2, sort_keys=True, default=_json_default) + "\n").encode())
    return Path(path)


def read_json(path: Path) -> dict | None:
    """The JSON object at `path`, or None when the file does not exist."""
    path = Path(path)
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise WorkspaceError(f"{path} is unreadable ({exc}); delete it to recompute") from None


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON-serializable: {type(o).__name__}")


def save_npz(path: Path, meta: Mapping[str, Any], **arrays) -> Path:
    """Arrays plus a JSON `meta` record in one .npz, written atomically."""
    with tables.atomic_open(path) as f:
        np.savez(f, meta=np.array(json.dumps(dict(meta), sort_keys=True, default=_json_default)), **arrays)
    return Path(path)


def load_npz(path: Path) -> tuple[dict, dict[str, np.ndarray]]:
    """(meta, arrays) of a file written by `save_npz`."""
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files if k != "meta"}
        meta = json.loads(str(z["meta"])) if "meta" in z.files else {}
    return meta, arrays


def load_candidate(path: Path, expect: Mapping[str, Any] | None = None) -> tuple[dict, dict] | None:
    """(meta, arrays) of a stored per-scan result, or None when it is missing, unreadable or its meta does
    not match `expect` (e.g. another model version): a result that must be recomputed."""
    path = Path(path)
    if not path.is_file():
        return None
    try:
        meta, arrays = load_npz(path)
    except (OSError, ValueError, EOFError):
        return None
    if expect and any(meta.get(k) != v for k, v in expect.items()):
        return None
    return meta, arrays


# ----------------------------------------------------------------------------------------------------
# Tables of this stage that DESIGN.md leaves to us (validated by bliss_core.tables like the others)


def _field(name: str, type_: pa.DataType, nullable: bool = False, doc: str = "") -> pa.Field:
    return pa.field(name, type_, nullable=nullable, metadata={"doc": doc} if doc else None)


_FLOATS = pa.list_(pa.float32())

EVALUATIONS = pa.schema([
    _field("round", pa.int32()),
    _field("scan_id", pa.string()),
    _field("v2v_pca_cm", pa.float64(), doc="canonical X0 (PCA only) vs truth, mean vertex distance"),
    _field("v2v_njf_cm", pa.float64(), doc="canonical X' (PCA + NJF) vs truth"),
    _field("v2p_pca_cm", pa.float64(), doc="X0 vertices to the true surface"),
    _field("v2p_njf_cm", pa.float64(), doc="X' vertices to the true surface"),
    _field("fit_chamfer_mm", pa.float64()),
    _field("chamfer_mm", pa.float64()),
    _field("model_version", pa.string()),
    _field("seconds", pa.float64()),
], metadata={"bliss_table": "evaluations"})

REGISTER_OUTPUT = pa.schema([
    _field("scan", pa.string(), doc="the scan file as given"),
    _field("stem", pa.string(), doc="output name: DIR/<stem>.canonical.ply, DIR/<stem>.posed.ply"),
    _field("sha256", pa.string(), doc="'' when the file could not be read"),
    _field("status", pa.string(), doc="'ok' or 'failed'"),
    _field("reason", pa.string(), doc="failure code ('' when ok), e.g. unreadable, implausible_size"),
    _field("message", pa.string()),
    _field("chamfer_mm", pa.float64(), doc="posed registration vs scan (NaN when failed)"),
    _field("fit_chamfer_mm", pa.float64(), doc="posed PCA fit vs scan"),
    _field("converged", pa.bool_()),
    _field("betas", _FLOATS, doc="whitened shape coefficients (K)"),
    _field("pose", _FLOATS, doc="pose theta (J*3 + 3), in the pipeline frame (metres, z up, floor z=0)"),
    _field("to_pipeline", _FLOATS, doc="4x4 row-major map from the file's frame and units to the pipeline frame"),
    _field("units", pa.string()),
    _field("canonical_path", pa.string()),
    _field("posed_path", pa.string()),
    _field("round", pa.int32()),
    _field("model_version", pa.string()),
    _field("seconds", pa.float64()),
], metadata={"bliss_table": "registrations_out"})


# ----------------------------------------------------------------------------------------------------
# The round's sets


@dataclass(frozen=True)
class RoundPlan:
    """Scan ids of the sets of one round, from the tables as they stood before it (sorted)."""

    r_pca: tuple[str, ...]
    """Registrations the shape space is built from: manual registered_pca + bliss accepted earlier."""
    r_deform: tuple[str, ...]
    """Manual registered_deform registrations (training pairs of f)."""
    pending: tuple[str, ...]
    """Unregistered scans not yet accepted in an earlier round."""
    eval: tuple[str, ...]
    """Eval scans with ground truth."""

    def to_dict(self) -> dict[str, list[str]]:
        return {k: list(v) for k, v in dataclasses.asdict(self).items()}


def plan_round(scans, registrations, number: int, *, truth_ids: Iterable[str] = ()) -> RoundPlan:
    """The sets of round `number` from the `scans` and `registrations` tables (DataFrames).

    Only bliss registrations of rounds before `number` count, so re-running an interrupted round (whose
    accepted rows may already be written) plans it exactly as the first time.
    """
    ok = scans[scans["status"] == "ok"]
    split = dict(zip(ok["scan_id"], ok["split"]))
    manual = set(registrations.loc[registrations["source"] == "manual", "scan_id"])
    earlier = registrations[(registrations["source"] == "bliss") & (registrations["round"] < number)]
    earlier = set(earlier["scan_id"])
    r_pca = sorted(s for s in manual if split.get(s) == "registered_pca") + sorted(earlier - manual)
    r_deform = sorted(s for s in manual if split.get(s) == "registered_deform")
    pending = sorted(s for s, sp in split.items() if sp == "unregistered" and s not in manual and s not in earlier)
    truth = set(truth_ids)
    evals = sorted(s for s, sp in split.items() if sp == "eval" and s in truth)
    return RoundPlan(tuple(r_pca), tuple(r_deform), tuple(pending), tuple(evals))


# ----------------------------------------------------------------------------------------------------
# Models of a round


def njf_checkpoint_version(path: Path) -> str:
    """16 hex digits of an NJF checkpoint's content hash (from its metadata; the loader verifies it)."""
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as fh:
        digest = (fh.metadata() or {}).get("content_sha256", "")
    if not digest:
        raise WorkspaceError(f"{path} holds no content hash; retrain the round's deformation model")
    return digest[:16]


def model_version(pca_version: str, njf_version: str | None, config_digest: str) -> str:
    """The version of a round's registration model: its shape space, deformation model and settings."""
    return f"pca-{pca_version[:12]}.njf-{(njf_version or 'none')[:12]}.cfg-{config_digest[:12]}"


@dataclass(eq=False)
class RoundModel:
    """What registering a scan needs: template, fit model (template + shape space), the Poisson system and
    NJF model (None for PCA only), the config and the model version."""

    template: Any
    fit_model: FitModel
    system: Any
    njf: Any
    config: BlissConfig
    version: str


def load_round_model(template, pca_path: Path, njf_path: Path | None, config: BlissConfig) -> RoundModel:
    """Load a round's shape space (and deformation model, when `njf_path` is given) for `template`."""
    from bliss_core.shape_space import load_shape_space

    space = load_shape_space(pca_path)
    fit_model = FitModel(template, space, config.fit)
    system = njf_model = None
    njf_version = None
    if njf_path is not None:
        from bliss_core import njf, poisson

        system = poisson.poisson_system(template.verts, template.faces)
        njf_model = njf.load_checkpoint(njf_path, system)
        njf_version = njf_checkpoint_version(njf_path)
    return RoundModel(template, fit_model, system, njf_model, config,
                      model_version(space.version, njf_version, config.digest()))


# ----------------------------------------------------------------------------------------------------
# Per scan


@dataclass(frozen=True, eq=False)
class ScanRegistration:
    """One scan registered by a round's model. Arrays in metres; the posed ones in the pipeline frame."""

    betas: np.ndarray  # (K,) whitened
    pose: np.ndarray  # (J*3 + 3,) the registration's pose: LBS(X', pose) overlays the scan
    fit_pose: np.ndarray  # (J*3 + 3,) g's pose, for X0: the same but for the root translation (f's shift)
    x0: np.ndarray  # (V, 3) canonical PCA fit
    verts: np.ndarray  # (V, 3) canonical registration X' (X0 without a deformation model)
    posed: np.ndarray  # (V, 3) X' posed with `pose`
    fit_chamfer_mm: float  # posed X0 vs the scan
    converged: bool
    message: str
    seconds_fit: float
    seconds_njf: float


def _translated_pose(pose: np.ndarray, shift: np.ndarray) -> np.ndarray:
    """A copy of a pose vector (J*3 + 3) with `shift` (3,) added to its root translation."""
    out = np.array(pose, dtype=np.float64)
    out[-3:] += shift
    return out


def _pose(template, verts: np.ndarray, pose: np.ndarray) -> np.ndarray:
    return skinning.pose_verts(verts, pose, template.weights, template.joint_regressor, template.parents)


def unpose_scan(template, points: np.ndarray, x0: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """(P, 3) scan points brought into the canonical frame of X0 (inverse skinning with the fitted pose)."""
    return skinning.unpose_points(points, x0, pose, template.weights, template.joint_regressor, template.parents)


def deform_pair(fit_model: FitModel, points) -> tuple[np.ndarray, np.ndarray, Any]:
    """Inputs of a training pair of f for scan points (P, 3): (X0 (V, 3), the un-posed scan (P, 3), the fit)."""
    fit = project_scan(fit_model, points)
    canonical = unpose_scan(fit_model.template, np.asarray(points, np.float64), fit.x0, fit.pose)
    return fit.x0, canonical, fit


def njf_pair_usable(fit_chamfer_mm: float, config: BlissConfig) -> bool:
    """A training pair of f is used only when its fit g(S_X) succeeded (Chamfer within the fit's ceiling): a
    failed fit's X0 (measured on data/demo: one of 20, 11 cm v2v) dominates the squared vertex loss."""
    return bool(math.isfinite(fit_chamfer_mm) and fit_chamfer_mm <= config.fit.max_fit_chamfer_mm)


def register_points(model: RoundModel, points) -> ScanRegistration:
    """Register scan points (P, 3; pipeline frame: metres, z up, floor z=0) with a round's model: g, then f,
    then posing (module doc, steps 1-4). Raises ScanError for unusable points."""
    from bliss_core import njf

    t0 = time.perf_counter()
    points = np.asarray(points, dtype=np.float64)
    fit = project_scan(model.fit_model, points)
    t1 = time.perf_counter()
    fit_pose = np.asarray(fit.pose, dtype=np.float64)
    verts, pose = fit.x0, fit_pose
    posed = None
    if model.njf is not None:
        canonical = unpose_scan(model.template, points, fit.x0, fit_pose)
        sample = njf.prepare_sample(model.system, fit.x0, canonical, pose=fit_pose, config=model.njf.config)
        verts = njf.predict(model.njf, model.system, [sample])[0]
        # f's pose correction reshapes X0 and moves its centroid by t; the root translation moves back by t, so
        # the body stays where g placed it (a pure shift of X' with it poses to the same mesh: the joints move
        # with the vertices)
        pose = _translated_pose(pose, -(verts.mean(axis=0) - fit.x0.mean(axis=0)))
    elif model.config.use_njf and model.config.deformer != "njf":  # a non-rigid baseline in place of f
        from bliss_core.baselines import NonRigidConfig, register_nonrigid

        result = register_nonrigid(model.template, fit.x0, fit.pose, points,
                                   NonRigidConfig(kind=model.config.deformer))
        verts, posed = result.canonical, result.posed  # posed with X0's joints (see baselines' module doc)
    if posed is None:
        posed = _pose(model.template, verts, pose)
    return ScanRegistration(betas=np.asarray(fit.betas), pose=pose, fit_pose=fit_pose, x0=np.asarray(fit.x0),
                            verts=np.asarray(verts), posed=posed, fit_chamfer_mm=float(fit.fit_chamfer_mm),
                            converged=bool(fit.converged), message=fit.message, seconds_fit=t1 - t0,
                            seconds_njf=time.perf_counter() - t1)


def score_registration(posed, points, *, trim_fraction: float = 0.0, threads: int | None = None) -> float:
    """D(S): two-sided Chamfer (mm) of a posed registration (V, 3) to the scan points (P, 3), both metres."""
    return float(chamfer(posed, ScanIndex(points), trim_fraction=trim_fraction, threads=threads).chamfer_mm)


@dataclass(frozen=True)
class Threshold:
    """The acceptance threshold of a round: min(min(D) + std(D), ceiling_mm), NaN without any score."""

    threshold_mm: float
    min_mm: float
    std_mm: float
    ceiling_mm: float
    capped: bool
    n_scores: int

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def threshold(scores: Iterable[float], ceiling_mm: float) -> Threshold:
    """th = min(D) + std(D) (population std) over the finite scores, capped at `ceiling_mm` (paper Algorithm 1,
    line 21, plus the cap). NaN when there is no finite score: nothing is accepted."""
    if not _is_number(ceiling_mm) or ceiling_mm <= 0:
        raise ConfigError(f"ceiling_mm must be a positive number, got {ceiling_mm!r}")
    d = np.asarray([s for s in scores if s is not None], dtype=np.float64)
    d = d[np.isfinite(d)]
    if d.size == 0:
        return Threshold(math.nan, math.nan, math.nan, float(ceiling_mm), False, 0)
    lo, sd = float(d.min()), float(d.std())
    th = lo + sd
    return Threshold(min(th, float(ceiling_mm)), lo, sd, float(ceiling_mm), th > ceiling_mm, int(d.size))


def accept(chamfer_mm: float, threshold_mm: float) -> bool:
    """A candidate enters R_PCA when its score is finite and strictly below the threshold."""
    return bool(math.isfinite(chamfer_mm) and math.isfinite(threshold_mm) and chamfer_mm < threshold_mm)


def evaluate_registration(x0, verts, truth, faces) -> dict[str, float]:
    """v2v and v2p (cm) of the PCA fit X0 and the registration X' (both (V, 3) canonical) against the true
    canonical registration (V, 3) with the template's faces (F, 3)."""
    from bliss_core.metrics import v2p_cm, v2v_cm

    return dict(v2v_pca_cm=v2v_cm(x0, truth), v2v_njf_cm=v2v_cm(verts, truth),
                v2p_pca_cm=v2p_cm(x0, truth, faces), v2p_njf_cm=v2p_cm(verts, truth, faces))


# ----------------------------------------------------------------------------------------------------
# Output files


def write_mesh_ply(path: Path, verts, faces) -> Path:
    """A mesh in template vertex order (trimesh, process=False), as binary PLY, written atomically."""
    import trimesh

    data = trimesh.Trimesh(np.asarray(verts, np.float64), np.asarray(faces), process=False).export(file_type="ply")
    with tables.atomic_open(path) as f:
        f.write(data)
    return Path(path)


def render_histogram_png(series: Mapping[str, Iterable[float]], *, xlabel: str, title: str,
                         vline: float | None = None, vline_label: str = "") -> bytes:
    """A PNG (bytes) of overlaid histograms, one per named series (e.g. v2v of PCA only and PCA + NJF)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5.0, 3.0), dpi=100)
    ax = fig.subplots()
    values = {k: np.asarray([v for v in vs if v is not None and math.isfinite(v)]) for k, vs in series.items()}
    finite = [v for v in values.values() if v.size]
    if finite:
        allv = np.concatenate(finite)
        bins = np.linspace(float(allv.min()), float(allv.max()) + 1e-9, 16)
        for label, v in values.items():
            if v.size:
                ax.hist(v, bins=bins, alpha=0.55, label=f"{label} (median {np.median(v):.2f})")
    if vline is not None and math.isfinite(vline):
        ax.axvline(vline, color="k", linestyle="--", label=vline_label or f"{vline:.2f}")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("scans")
    ax.set_title(title, fontsize=10)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()


def sha256_arrays(*arrays) -> str:
    """16 hex digits of the sha256 of arrays (shapes, dtypes and bytes)."""
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}{a.shape};".encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


def template_content_digest(template) -> str:
    """16 hex digits over what registrations depend on: canonical vertices, faces, skinning weights, skeleton
    and joint regressor (a rebuilt template with the same content keeps it)."""
    reg = template.joint_regressor.tocsr()
    return sha256_arrays(np.asarray(template.verts, np.float64), np.asarray(template.faces, np.int64),
                         np.asarray(template.weights, np.float32), np.asarray(template.parents, np.int64),
                         reg.data.astype(np.float32), reg.indices.astype(np.int64), reg.indptr.astype(np.int64))


def is_expected_error(exc: BaseException) -> bool:
    """True for the errors a scan's data can cause (recorded as a failed scan, not a crash)."""
    return isinstance(exc, BlissError)
