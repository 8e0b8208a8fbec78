"""A round's registration model: its parts, their versions, and loading them (`RoundModel`, `ModelCache`).

A round's model is the template, the fit model of the projection g (template + shape space B_PCA) and the
deformer f (`deformers`); its version `model_version` names the shape space, the trained deformer weights (if
any) and the config digest, and keys every per-scan result of the round.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import numpy as np

from bliss_core.config import BlissConfig
from bliss_core.deformers import Deformer, NJFDeformer, NoDeformer, NonRigidDeformer
from bliss_core.errors import BlissError, WorkspaceError
from bliss_core.final_fit import OffsetSolver
from bliss_core.fit import FitModel
from bliss_core.round_store import RoundPaths, read_json, round_config, round_info, sha256_arrays, stored_model
from bliss_core.template import Template

if TYPE_CHECKING:
    from bliss_core.calibration import Calibration

__all__ = ["ModelCache", "RoundModel", "load_round_model", "make_deformer", "model_files_hint", "model_version",
           "njf_checkpoint_version", "template_content_digest"]


def njf_checkpoint_version(path: Path) -> str:
    """16 hex digits of an NJF checkpoint's content hash (from its metadata; the loader verifies it)."""
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as fh:
        digest = (fh.metadata() or {}).get("content_sha256", "")
    if not digest:
        raise WorkspaceError(f"{path} holds no content hash; retrain the round's deformation model")
    return digest[:16]


def model_version(pca_version: str, deformer_version: str | None, config_digest: str,
                  final_space_version: str | None = None, calibration_version: str | None = None) -> str:
    """The version of a round's registration model: its shape space, trained deformer weights and settings
    (the "njf-" part names the trained weights, "none" when the deformer has none), the final fit's shape space
    where it has its own (a ".fin-" part) and the calibration where it has one (".cal-"); rounds without them
    keep their versions."""
    version = f"pca-{pca_version[:12]}.njf-{(deformer_version or 'none')[:12]}.cfg-{config_digest[:12]}"
    version += f".fin-{final_space_version[:12]}" if final_space_version else ""
    return version + (f".cal-{calibration_version[:12]}" if calibration_version else "")


def template_content_digest(template: Template) -> str:
    """16 hex digits over what registrations depend on: canonical vertices, faces, skinning weights, skeleton
    and joint regressor (a rebuilt template with the same content keeps it)."""
    reg = template.joint_regressor.tocsr()
    return sha256_arrays(np.asarray(template.verts, np.float64), np.asarray(template.faces, np.int64),
                         np.asarray(template.weights, np.float32), np.asarray(template.parents, np.int64),
                         reg.data.astype(np.float32), reg.indices.astype(np.int64), reg.indptr.astype(np.int64))


@dataclass(frozen=True, eq=False)
class RoundModel:
    """What registering a scan needs: the template, the fit model of g, the deformer f, the final fit's
    factorized offset solve (None when the config turns the final fit off), the config, the model version,
    the fit model of the final fit where its shape space is not g's (`round_steps.widen_final_space`), and the
    calibration of the registrations where the round has one (`calibration`)."""

    template: Template
    fit_model: FitModel
    deformer: Deformer
    offset_solver: OffsetSolver | None
    config: BlissConfig
    version: str
    final_model: FitModel | None = None
    calibration: "Calibration | None" = None

    @property
    def final_fit_model(self) -> FitModel:
        """The fit model the final fit refines with: its own, else g's."""
        return self.final_model or self.fit_model


def make_deformer(config: BlissConfig, template: Template, njf_path: Path | None, space=None) -> Deformer:
    """The deformer `config.deformer` names; "njf" loads its weights from `njf_path` (required) and works with
    the round's shape space `space`."""
    if config.deformer == "none":
        return NoDeformer()
    if config.deformer == "njf":
        from bliss_core import njf_checkpoint, poisson

        if njf_path is None:
            raise WorkspaceError("the njf deformer needs its trained weights (njf.safetensors); train them first")
        system = poisson.poisson_system(template.verts, template.faces)
        return NJFDeformer(system, njf_checkpoint.load_checkpoint(njf_path, system), njf_checkpoint_version(njf_path),
                           space)
    return NonRigidDeformer(config.deformer)


def load_round_model(template: Template, pca_path: Path, njf_path: Path | None, config: BlissConfig,
                     final_space_path: Path | None = None, calibration_path: Path | None = None) -> RoundModel:
    """Load a round's shape space (and NJF weights, for the "njf" deformer; the final fit's shape space and the
    calibration, where the round has them) for `template`."""
    from bliss_core.calibration import load_calibration
    from bliss_core.shape_space import load_shape_space

    space = load_shape_space(pca_path)
    deformer = make_deformer(config, template, njf_path, space)
    solver = OffsetSolver(template.faces, template.n_verts, config.final_fit) if config.final_fit.enabled else None
    final_space = load_shape_space(final_space_path) if final_space_path is not None else None
    calibration = load_calibration(calibration_path) if calibration_path is not None else None
    return RoundModel(template, FitModel(template, space, config.fit), deformer, solver, config,
                      model_version(space.version, deformer.version, config.digest(),
                                    final_space.version if final_space else None,
                                    calibration.version if calibration else None),
                      FitModel(template, final_space, config.fit) if final_space else None, calibration)


class ModelCache:
    """Models of a workspace's rounds, loaded once and shared by the round's per-scan steps (thread-safe).

    Keys are contents (template content digest, shape-space version, model version), never file times, so a
    rebuilt file with the same content is a hit and a changed one a miss. Holds the `size` most recent models;
    `clear()` empties it. Pass one instance to the steps of a round; a process-wide one is explicit
    (tasks.MODELS), never hidden. A copy sent to another process starts empty.
    """

    def __init__(self, size: int = 3):
        self.size = size
        self._items: "OrderedDict[tuple, object]" = OrderedDict()
        self._lock = threading.Lock()

    def __getstate__(self) -> dict:
        """Pickled (sent to a worker process by a process pool's map) without its models: it arrives empty."""
        return dict(size=self.size)

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["size"])

    def get(self, key: tuple, load: Callable[[], object]):
        """The value under `key`, loaded with `load()` on a miss."""
        with self._lock:  # loads take a fraction of a second; one at a time keeps it simple
            if key in self._items:
                self._items.move_to_end(key)
                return self._items[key]
            value = load()
            self._items[key] = value
            while len(self._items) > self.size:
                self._items.popitem(last=False)
            return value

    def clear(self) -> None:
        with self._lock:
            self._items.clear()

    def template(self, ws, number: int) -> Template:
        """The template round `number` of workspace `ws` was started with (checked against its content)."""
        from bliss_core.template import load_template

        info = round_info(ws, number)["template"]

        def load():
            t = load_template(Path(info["path"]))
            content = template_content_digest(t)
            if content != info.get("content", content):
                raise WorkspaceError(f"template {info['path']} changed since round {number} started (content "
                                     f"{info['content']} -> {content}): the round's models and registrations "
                                     "belong to the old one; restore it or start a new workspace")
            return t

        return self.get(("template", _template_key(ws, number)), load)

    def fit_model(self, ws, number: int) -> tuple[FitModel, str]:
        """(FitModel of the round's shape space, PCA version): enough for the projection g."""
        from bliss_core.shape_space import load_shape_space

        paths = RoundPaths.of(ws, number)
        pca = read_json(paths.pca_info)
        if pca is None or not paths.pca.is_file():
            raise WorkspaceError(f"round {number} has no shape space yet ({paths.pca}); rebuild it first")
        config = round_config(ws, number)
        template = self.template(ws, number)
        key = ("fit", _template_key(ws, number), pca["version"], config.digest())
        return self.get(key, lambda: FitModel(template, load_shape_space(paths.pca), config.fit)), pca["version"]

    def round_model(self, ws, number: int) -> RoundModel:
        """The round's full registration model, as recorded in its model.json."""
        info = stored_model(ws, number)
        paths = RoundPaths.of(ws, number)
        config = round_config(ws, number)
        template = self.template(ws, number)

        def load():
            try:
                model = load_round_model(template, paths.pca, paths.njf if info["njf_version"] else None, config,
                                         paths.final_space if info.get("final_space_version") else None,
                                         paths.calibration if info.get("calibration_version") else None)
            except (OSError, BlissError) as exc:  # a model file of the round missing or damaged
                raise WorkspaceError(model_files_hint(ws, number, exc)) from None
            if model.version != info["model_version"]:
                raise WorkspaceError(f"the models of round {number} in {paths.dir} do not match its model.json "
                                     f"({model.version} vs {info['model_version']}); delete the round folder to "
                                     "redo it")
            return model

        return self.get(("model", _template_key(ws, number), info["model_version"]), load)


def model_files_hint(ws, number: int, exc: BaseException) -> str:
    """What to do when a completed round's model files (pca.npz, njf.safetensors) cannot be loaded: `bliss`
    commands, not Python functions (the models of a completed round are not retrained: its accepted
    registrations belong to them)."""
    what = str(exc).split(";")[0].rstrip(".")
    return (f"the model of round {number} of {ws.root} cannot be loaded ({what}): restore the round's folder "
            f"{RoundPaths.of(ws, number).dir} from a backup, or use another round (`bliss register {ws.root} SCAN... "
            f"--out DIR --round N`; `bliss status {ws.root}` lists the rounds)")


def _template_key(ws, number: int) -> str:
    """The content digest of round `number`'s template as recorded (its path for rounds that record none)."""
    info = round_info(ws, number)["template"]
    return info.get("content") or f"path:{info['path']}"
