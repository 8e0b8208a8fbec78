"""The files of a round under `rounds/<nnn>/` of a workspace, and their JSON / npz I/O.

`RoundPaths` names them: round.json (config, plan, status), pca.npz / pca.json (the shape space and its
inputs), njf.safetensors / njf.json (the trained NJF, the one deformer that trains), model.json (the round's model
version), pairs/<scan_id>.npz (training pairs of f), calibration_pairs/<scan_id>.npz (their cross-fitted
registrations), calibration_made/<scan_id>.npz (registrations of the calibration's pairs made from earlier rounds'
registrations), candidates/<scan_id>.npz (per-scan results). Every file is
written atomically; a stored result is found again by its meta record (`load_candidate`).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from bliss_core import tables
from bliss_core.errors import WorkspaceError

__all__ = ["RoundPaths", "load_candidate", "load_npz", "read_json", "round_config", "round_info", "save_npz",
           "sha256_arrays", "stored_model", "utc_now", "write_json"]


@dataclass(frozen=True)
class RoundPaths:
    """Paths of round `number` under a workspace's rounds/ folder."""

    rounds_dir: Path
    number: int

    @classmethod
    def of(cls, ws, number: int) -> "RoundPaths":
        """The round's paths in workspace `ws` (a bliss_core.workspace.Workspace)."""
        return cls(ws.rounds_dir, int(number))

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
        """The NJF weights (only the "njf" deformer trains any)."""
        return self.dir / "njf.safetensors"

    @property
    def njf_info(self) -> Path:
        return self.dir / "njf.json"

    @property
    def njf_training(self) -> Path:
        """The NJF training's state after its latest epoch, while it trains (so that a crash resumes it)."""
        return self.dir / "njf.training.pt"

    @property
    def final_space(self) -> Path:
        """The final fit's shape space: the round's widened by what it misses of R_DEFORM (rounds that train f)."""
        return self.dir / "final_space.npz"

    @property
    def final_space_info(self) -> Path:
        return self.dir / "final_space.json"

    @property
    def calibration(self) -> Path:
        """The calibration of the round's registrations (`calibration`; rounds that train f)."""
        return self.dir / "calibration.npz"

    @property
    def calibration_info(self) -> Path:
        return self.dir / "calibration.json"

    @property
    def model(self) -> Path:
        return self.dir / "model.json"

    def pair(self, scan_id: str) -> Path:
        return self.dir / "pairs" / f"{scan_id}.npz"

    def candidate(self, scan_id: str) -> Path:
        return self.dir / "candidates" / f"{scan_id}.npz"

    def cross_fitted(self, scan_id: str) -> Path:
        """A training pair's cross-fitted registration, the calibration's input (kept so that learning the
        calibration resumes after a crash)."""
        return self.dir / "calibration_pairs" / f"{scan_id}.npz"

    def made_pair(self, scan_id: str) -> Path:
        """The registration of a calibration pair made from an earlier round's registration of `scan_id`
        (kept, as `cross_fitted`, so that learning the calibration resumes after a crash)."""
        return self.dir / "calibration_made" / f"{scan_id}.npz"


def utc_now() -> str:
    """The current UTC time, ISO 8601 to the second (the time stamps of round.json and of reports)."""
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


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


def sha256_arrays(*arrays) -> str:
    """16 hex digits of the sha256 of arrays (shapes, dtypes and bytes)."""
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}{a.shape};".encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


def _required_json(path: Path, missing: str) -> dict:
    """The JSON object at `path`; WorkspaceError(`missing`) when the file does not exist."""
    info = read_json(path)
    if info is None:
        raise WorkspaceError(missing)
    return info


def round_info(ws, number: int) -> dict:
    """round.json of a started round (raises WorkspaceError when the round was never started)."""
    path = RoundPaths.of(ws, number).info
    return _required_json(path, f"round {number} of {ws.root} was never started (no {path}); run the round "
                                "(bliss bootstrap) first")


def round_config(ws, number: int):
    """The BlissConfig a started round records."""
    from bliss_core.config import BlissConfig

    return BlissConfig.recorded(round_info(ws, number)["config"])


def stored_model(ws, number: int) -> dict:
    """model.json of a round whose models are trained (raises WorkspaceError otherwise): round, pca_version,
    njf_version (None when the round's deformer trains nothing), config_digest, model_version."""
    path = RoundPaths.of(ws, number).model
    return _required_json(path, f"round {number} of {ws.root} has no trained model yet (no {path}); run or "
                                "finish the round first")
