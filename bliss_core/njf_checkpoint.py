"""NJF checkpoints: safetensors files (tensors only) whose metadata holds the format, the config, the topology
of the template (vertex/face counts and a digest of the faces) and a sha256 over tensors and metadata, so a
tampered, truncated, wrong-shape or wrong-template checkpoint fails to load with `NJFCheckpointError`.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import torch

from bliss_core import poisson
from bliss_core.errors import BlissError, ConfigError
from bliss_core.njf_config import NJFConfig
from bliss_core.njf_inputs import FACE_FEATURES, topology_digest
from bliss_core.njf_network import NJFModel, correction_shape
from bliss_core.pose_correction import CORRECTION_BUFFERS

__all__ = ["FORMAT_NAME", "FORMAT_VERSION", "NJFCheckpointError", "content_hash", "load_checkpoint",
           "save_checkpoint"]

FORMAT_NAME = "bliss-njf"
FORMAT_VERSION = 2  # 2: the pose correction (pose_* / correction_* buffers)
_READABLE_VERSIONS = ("1", "2")  # a version-1 checkpoint loads as a model without a pose correction


class NJFCheckpointError(BlissError, ValueError):
    """An NJF checkpoint is unreadable, of another format, tampered with, or does not fit the template."""


def content_hash(tensors: dict[str, torch.Tensor], metadata: dict[str, str]) -> str:
    """sha256 (hex) over the metadata (but content_sha256 itself) and every tensor's name, dtype, shape and bytes."""
    h = hashlib.sha256()
    for key in sorted(metadata):
        if key != "content_sha256":
            h.update(f"{key}={metadata[key]};".encode())
    for name in sorted(tensors):
        t = tensors[name].detach().cpu().contiguous()
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)};".encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def save_checkpoint(model: NJFModel, config: NJFConfig, path) -> Path:
    """Write the model's weights and buffers, its config and template digest to `path` (safetensors),
    atomically. `config` must describe the model's network (normally model.config). Returns path."""

    if not isinstance(model, NJFModel):
        raise ConfigError(f"model must be an NJFModel, got {type(model).__name__}.")
    arch = ("width", "depth", "code_width")
    if any(getattr(config, a) != getattr(model.config, a) for a in arch):
        raise ConfigError(f"config's {arch} = {tuple(getattr(config, a) for a in arch)} do not match the model's "
                          f"{tuple(getattr(model.config, a) for a in arch)}; pass model.config.")
    tensors = {k: v.detach().cpu().contiguous().clone() for k, v in model.state_dict().items()}
    metadata = {"format": FORMAT_NAME, "format_version": str(FORMAT_VERSION), "config": config.to_json(),
                "topology": model.topology, "face_features": str(FACE_FEATURES)}
    metadata["content_sha256"] = content_hash(tensors, metadata)
    from safetensors.torch import save

    from bliss_core.tables import atomic_open

    path = Path(path)
    with atomic_open(path) as f:
        f.write(save(tensors, metadata=metadata))
    return path


def load_checkpoint(path, system: poisson.PoissonSystem) -> NJFModel:
    """Read a checkpoint written by `save_checkpoint` for the template of `system`; returns the model (eval
    mode, CPU; its config is model.config).

    Raises FileNotFoundError when there is no file, NJFCheckpointError when it is not a readable NJF
    checkpoint, has another format version, fails its content hash (tampered or corrupted), holds tensors
    of the wrong shapes, or was trained for another template.
    """
    from safetensors import safe_open

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no NJF checkpoint at {path}; train one (train_njf + save_checkpoint).")
    try:
        with safe_open(str(path), framework="pt") as fh:
            metadata = dict(fh.metadata() or {})
            tensors = {name: fh.get_tensor(name) for name in fh.keys()}
    except Exception as exc:  # safetensors raises its own error types for truncated / garbled headers
        raise NJFCheckpointError(f"{path} is not a readable safetensors checkpoint ({type(exc).__name__}: "
                                 f"{exc}); re-create it with save_checkpoint.") from None
    if metadata.get("format") != FORMAT_NAME:
        raise NJFCheckpointError(f"{path} is not an NJF checkpoint (format {metadata.get('format')!r}, expected "
                                 f"{FORMAT_NAME!r}).")
    if metadata.get("format_version") not in _READABLE_VERSIONS:
        raise NJFCheckpointError(f"{path} has NJF checkpoint format {metadata.get('format_version')!r}; this code "
                                 f"reads {', '.join(_READABLE_VERSIONS)}. Retrain, or use a matching release.")
    stored = metadata.get("content_sha256", "")
    if stored != content_hash(tensors, metadata):
        raise NJFCheckpointError(f"{path} fails its content hash: its weights or metadata were modified or "
                                 "corrupted after saving. Restore it or retrain.")
    try:
        config = NJFConfig.from_json(metadata["config"])
    except (KeyError, ValueError, TypeError) as exc:
        raise NJFCheckpointError(f"{path} holds no valid NJF config ({exc}).") from None
    digest = topology_digest(system)
    if metadata.get("topology") != digest:
        raise NJFCheckpointError(f"{path} was trained for another template (faces digest "
                                 f"{metadata.get('topology')!r}; this system, {system.n_verts} vertices and "
                                 f"{system.n_faces} faces, has {digest!r}). Retrain for this template.")
    if metadata.get("face_features") != str(FACE_FEATURES):
        raise NJFCheckpointError(f"{path} uses {metadata.get('face_features')} face features; this code computes "
                                 f"{FACE_FEATURES}. Retrain with this release.")
    try:
        model = NJFModel(config, digest, *correction_shape(tensors))
    except (ValueError, IndexError, RuntimeError) as exc:
        raise NJFCheckpointError(f"{path} holds a malformed pose correction ({exc}).") from None
    if metadata["format_version"] == "1":  # written before the pose correction: none
        tensors.update({k: v for k, v in model.state_dict().items() if k in CORRECTION_BUFFERS and k not in tensors})
    expected = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    got = {k: tuple(v.shape) for k, v in tensors.items()}
    if expected != got:
        wrong = sorted(k for k in expected.keys() & got.keys() if expected[k] != got[k])
        raise NJFCheckpointError(
            f"{path} does not fit the network of its config: missing {sorted(expected.keys() - got.keys())}, "
            f"unexpected {sorted(got.keys() - expected.keys())}, wrong shapes "
            f"{[(k, got[k], expected[k]) for k in wrong]}.")
    model.load_state_dict(tensors, strict=True)
    return model.eval()
