"""Prefect tasks of the BLiSS pipeline: thin wrappers over bliss_core that take and return ids, paths and
small records (arrays stay in files and tables).

Per scan (`tasks.scans`): prepare_pair, register_scan, score_scan, prune_scan, evaluate_scan, register_file.
Per round (`tasks.rounds`): start_round, rebuild_pca, retrain_deformer, compute_threshold, commit_round.
`run_logger()`: Prefect's run logger in a flow or task run, the `bliss` logger outside of one.
`MODELS`: the process's model cache (`bliss_core.models.ModelCache`) the tasks share; `MODELS.clear()` empties it.
Unit-test a task's logic with `task.fn(...)`.
"""

from tasks._common import MODELS
from tasks._common import logger as run_logger
from tasks.rounds import commit_round, compute_threshold, rebuild_pca, retrain_deformer, start_round
from tasks.scans import evaluate_scan, prepare_pair, prune_scan, register_file, register_scan, score_scan

__all__ = [
    "MODELS",
    "commit_round",
    "compute_threshold",
    "evaluate_scan",
    "prepare_pair",
    "prune_scan",
    "rebuild_pca",
    "register_file",
    "register_scan",
    "retrain_deformer",
    "run_logger",
    "score_scan",
    "start_round",
]
