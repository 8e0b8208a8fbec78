"""The body template: canonical mesh, skeleton, skinning weights, joint regressor, and its map from Anny.

A built template is one `.npz` file plus a `manifest.json` beside it; loading reads only numpy/scipy (no
anny, no torch) so that a registration process starts fast. `template_build` makes the built-in ones: the
default `anny-7k` (the body) and `anny-head` (head and neck; `template_profile` says what else differs).

Shapes: V vertices, F faces, J joints, A = Anny's vertices (13,718 for the body, 4,538 for the head topology).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from bliss_core.errors import TemplateError

FORMAT_VERSION = 1
DEFAULT_TEMPLATE = "anny-7k"


@dataclass(frozen=True)
class Template:
    """A template mesh with skeleton and skinning. Read-only after loading.

    verts: (V, 3) canonical pose (the body: a T-pose, arms horizontal, elbows straight; a head: neck straight),
        root joint at the origin, z up, metres, facing -y. faces: (F, 3). weights: (V, J) skinning weights, rows summing to 1.
    joint_regressor: (J, V) sparse, rows summing to 1 (joints = joint_regressor @ verts, in the canonical pose).
    bone_names: J names; parents: (J,) with parents[0] = -1 and parents[c] < c.
    a_pose: (J*3 + 3,) pose vector fits start from: the body's A-pose (arms 45 degrees down, legs 6 degrees
        out); zeros (the canonical pose) for a head.
    from_anny: (V, A) sparse barycentric map: template verts = from_anny @ Anny verts, in any shape and pose.
    """

    name: str
    verts: np.ndarray
    faces: np.ndarray
    weights: np.ndarray
    joint_regressor: sp.csr_matrix
    bone_names: tuple[str, ...]
    parents: np.ndarray
    a_pose: np.ndarray
    from_anny: sp.csr_matrix
    digest: str

    @property
    def n_verts(self) -> int:
        return len(self.verts)

    @property
    def n_joints(self) -> int:
        return len(self.bone_names)

    def joints(self, verts: np.ndarray) -> np.ndarray:
        """Regressed joints (…, J, 3) of canonical vertex sets (…, V, 3)."""
        verts = np.asarray(verts)
        if verts.shape[-2:] != (self.n_verts, 3):
            raise TemplateError(f"expected vertices of shape (..., {self.n_verts}, 3) for template "
                                f"{self.name!r}, got {verts.shape}")
        if verts.ndim == 2:
            return np.asarray(self.joint_regressor @ verts)
        return np.stack([self.joint_regressor @ v for v in verts])

    def bone_index(self, name: str) -> int:
        return self.bone_names.index(name)


def _csr_arrays(prefix: str, m: sp.spmatrix) -> dict[str, np.ndarray]:
    m = sp.csr_matrix(m)
    return {f"{prefix}_data": m.data.astype(np.float64), f"{prefix}_indices": m.indices.astype(np.int32),
            f"{prefix}_indptr": m.indptr.astype(np.int64), f"{prefix}_shape": np.array(m.shape, dtype=np.int64)}


def _csr_from(npz, prefix: str) -> sp.csr_matrix:
    return sp.csr_matrix((npz[f"{prefix}_data"], npz[f"{prefix}_indices"], npz[f"{prefix}_indptr"]),
                         shape=tuple(npz[f"{prefix}_shape"]))


def template_arrays(t: Template) -> dict[str, np.ndarray]:
    """Everything in a template as plain arrays (what `save_template` writes and `bliss template export` exports)."""
    return dict(
        format_version=np.array(FORMAT_VERSION), name=np.array(t.name), digest=np.array(t.digest),
        verts=t.verts.astype(np.float64), faces=t.faces.astype(np.int32), weights=t.weights.astype(np.float32),
        bone_names=np.array(t.bone_names), parents=t.parents.astype(np.int64), a_pose=t.a_pose.astype(np.float64),
        **_csr_arrays("joint_regressor", t.joint_regressor), **_csr_arrays("from_anny", t.from_anny))


def save_template(t: Template, path: Path, manifest: dict) -> None:
    """Write `path` (.npz) and `path.parent/manifest.json` atomically (temp file, then rename)."""
    from bliss_core.tables import atomic_open  # not at module level: loading a template stays light

    path = Path(path)
    with atomic_open(path) as f:
        np.savez_compressed(f, **template_arrays(t))
    with atomic_open(path.parent / "manifest.json") as f:
        f.write(json.dumps(manifest, indent=2).encode())


def load_template(path: Path) -> Template:
    """Load a template file written by `save_template` (fast: numpy and scipy only)."""
    path = Path(path)
    if not path.exists():
        raise TemplateError(f"template file {path} does not exist; build it with `bliss template build`")
    try:
        with np.load(path, allow_pickle=False) as z:
            if int(z["format_version"]) != FORMAT_VERSION:
                raise TemplateError(f"template {path} has format {int(z['format_version'])}, this code reads "
                                    f"{FORMAT_VERSION}; rebuild it with `bliss template build`")
            weights = z["weights"].astype(np.float64)
            weights /= weights.sum(1, keepdims=True)  # stored as float32: restore an exact partition of unity
            t = Template(
                name=str(z["name"]), verts=z["verts"], faces=z["faces"].astype(np.int64), weights=weights,
                joint_regressor=_csr_from(z, "joint_regressor"), bone_names=tuple(str(b) for b in z["bone_names"]),
                parents=z["parents"], a_pose=z["a_pose"], from_anny=_csr_from(z, "from_anny"),
                digest=str(z["digest"]))
    except TemplateError:
        raise
    except Exception as exc:  # corrupt zip, missing key...
        raise TemplateError(f"template file {path} is unreadable ({exc}); delete it and run "
                            "`bliss template build`") from exc
    return t
