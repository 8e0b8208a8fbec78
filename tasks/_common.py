"""Helpers shared by the tasks: workspace and round files, the per-process model cache, logging."""

from __future__ import annotations

import logging
import threading
from collections import OrderedDict
from pathlib import Path

from bliss_core import tables
from bliss_core.errors import WorkspaceError
from bliss_core.registration import BlissConfig, RoundPaths, load_round_model, read_json, template_content_digest
from bliss_core.workspace import Workspace

_fallback = logging.getLogger("bliss")


def logger():
    """Prefect's run logger inside a flow or task run; a plain `bliss` logger otherwise (e.g. `task.fn`)."""
    from prefect.exceptions import MissingContextError
    from prefect.logging import get_run_logger

    try:
        return get_run_logger()
    except MissingContextError:
        return _fallback


def open_workspace(workspace) -> Workspace:
    return Workspace.open(workspace)


def round_paths(ws: Workspace, number: int) -> RoundPaths:
    return RoundPaths(ws.rounds_dir, int(number))


def round_info(ws: Workspace, number: int) -> dict:
    """round.json of a started round (raises WorkspaceError when the round was never started)."""
    paths = round_paths(ws, number)
    info = read_json(paths.info)
    if info is None:
        raise WorkspaceError(f"round {number} of {ws.root} was never started (no {paths.info}); "
                             "run the round (bliss bootstrap) first")
    return info


def round_config(ws: Workspace, number: int) -> BlissConfig:
    return BlissConfig.from_dict(round_info(ws, number)["config"])


def model_info(ws: Workspace, number: int) -> dict:
    """model.json of a round whose models are trained (raises WorkspaceError otherwise)."""
    paths = round_paths(ws, number)
    info = read_json(paths.model)
    if info is None:
        raise WorkspaceError(f"round {number} of {ws.root} has no trained model yet (no {paths.model}); "
                             "run or finish the round first")
    return info


def read(ws: Workspace, name: str, schema=None):
    """A workspace table (tables.read_table reads through one open handle, so a concurrent atomic upsert
    cannot corrupt the read)."""
    return tables.read_table(ws.table_path(name), schema if schema is not None else name)


# ---- models, loaded once per process and round (tasks of a round share them) ------------------------------

_cache: "OrderedDict[tuple, object]" = OrderedDict()
_cache_lock = threading.Lock()
_CACHE_SIZE = 3


def _cached(key: tuple, load):
    with _cache_lock:  # loads take a fraction of a second; one at a time keeps it simple
        if key in _cache:
            _cache.move_to_end(key)
            return _cache[key]
        value = load()
        _cache[key] = value
        while len(_cache) > _CACHE_SIZE:
            _cache.popitem(last=False)
        return value


def template_of(ws: Workspace, number: int):
    """The template a round was started with (checked against its recorded digest)."""
    from bliss_core.template import load_template

    info = round_info(ws, number)["template"]

    def load():
        t = load_template(Path(info["path"]))
        content = template_content_digest(t)
        if content != info.get("content", content):
            raise WorkspaceError(f"template {info['path']} changed since round {number} started (content "
                                 f"{info['content']} -> {content}): the round's models and registrations belong to "
                                 "the old one; restore it or start a new workspace")
        return t

    path = Path(info["path"])
    stamp = path.stat().st_mtime_ns if path.exists() else 0
    return _cached(("template", info["path"], stamp, info.get("content")), load)


def fit_model_of(ws: Workspace, number: int):
    """(FitModel of the round's shape space, PCA version): enough for the projection g."""
    from bliss_core.fit import FitModel
    from bliss_core.shape_space import load_shape_space

    paths = round_paths(ws, number)
    pca = read_json(paths.pca_info)
    if pca is None or not paths.pca.is_file():
        raise WorkspaceError(f"round {number} has no shape space yet ({paths.pca}); rebuild it first")
    config = round_config(ws, number)
    template = template_of(ws, number)
    key = ("fit", str(ws.root), number, pca["version"], config.digest())
    return _cached(key, lambda: FitModel(template, load_shape_space(paths.pca), config.fit)), pca["version"]


def round_model_of(ws: Workspace, number: int):
    """The round's full registration model (RoundModel), as recorded in model.json."""
    info = model_info(ws, number)
    paths = round_paths(ws, number)
    config = round_config(ws, number)
    template = template_of(ws, number)

    def load():
        model = load_round_model(template, paths.pca, paths.njf if info["njf_version"] else None, config)
        if model.version != info["model_version"]:
            raise WorkspaceError(f"the models of round {number} in {paths.dir} do not match its model.json "
                                 f"({model.version} vs {info['model_version']}); delete the round folder to redo it")
        return model

    return _cached(("model", str(ws.root), number, info["model_version"]), load)


def clear_model_cache() -> None:
    with _cache_lock:
        _cache.clear()
