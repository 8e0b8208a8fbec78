"""What the tasks share: the run logger, the process's model cache, and the task options."""

from __future__ import annotations

import logging

from prefect.cache_policies import NO_CACHE

from bliss_core.models import ModelCache
from bliss_core.workspace import Workspace

MODELS = ModelCache()
"""The models of the rounds this process runs tasks of, loaded once and shared by its tasks (keyed by content;
`MODELS.clear()` empties it). Public as `tasks.MODELS`."""

NO_CACHE_OPTIONS = dict(cache_policy=NO_CACHE, persist_result=False)
"""Task options: no Prefect result cache or persisted results (the workspace tables are the record)."""
IO_RETRIES = dict(retries=2, retry_delay_seconds=2)
"""Task options for tasks whose work is reading and writing files."""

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


def read(ws: Workspace, name: str, schema=None):
    """A workspace table (tables.read_table reads through one open handle, so a concurrent atomic upsert
    cannot corrupt the read)."""
    from bliss_core import tables

    return tables.read_table(ws.table_path(name), schema if schema is not None else name)
