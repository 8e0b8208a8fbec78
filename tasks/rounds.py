"""Per-round tasks of a BLiSS round, thin wrappers over `bliss_core.round_steps` and `bliss_core.round`: plan
it, rebuild the shape space, retrain the deformer, compute the acceptance threshold, commit the results.

Each opens the workspace, calls one core step and returns its small record (ids, paths, numbers).
"""

from __future__ import annotations

from prefect import task

from bliss_core import round as core_round
from bliss_core import round_steps
from bliss_core.config import BlissConfig
from bliss_core.round_store import round_config
from bliss_core.threads import set_compute_threads
from tasks._common import IO_RETRIES, NO_CACHE_OPTIONS, logger, open_workspace


@task(name="start_round", task_run_name="start-round-{number}", **IO_RETRIES, **NO_CACHE_OPTIONS)
def start_round(workspace: str, number: int, config: dict, template_path: str) -> dict:
    """Plan round `number`, check the settings against the workspace, record round.json (`round_steps.start_round`)."""
    return round_steps.start_round(open_workspace(workspace), number, BlissConfig.coerce(config), template_path,
                                   log=logger())


@task(name="rebuild_pca", task_run_name="rebuild-pca-{number}", **NO_CACHE_OPTIONS)
def rebuild_pca(workspace: str, number: int, r_pca: list[str]) -> dict:
    """B_PCA = PCA(R_PCA), saved as rounds/<n>/pca.npz (`round_steps.rebuild_pca`)."""
    ws = open_workspace(workspace)
    set_compute_threads(round_config(ws, number).torch_threads)
    return round_steps.rebuild_pca(ws, number, r_pca, log=logger())


@task(name="retrain_deformer", task_run_name="retrain-deformer-{number}", **NO_CACHE_OPTIONS)
def retrain_deformer(workspace: str, number: int, pairs: list[dict]) -> dict:
    """Train the round's deformer where it trains (NJF) and record the model version
    (`round_steps.retrain_deformer`)."""
    ws = open_workspace(workspace)
    set_compute_threads(round_config(ws, number).torch_threads)
    return round_steps.retrain_deformer(ws, number, pairs, log=logger())


@task(name="compute_threshold", task_run_name="compute-threshold", **NO_CACHE_OPTIONS)
def compute_threshold(workspace: str, number: int, scores: list[dict], ceiling_mm: float, rule: str) -> dict:
    """The acceptance threshold of `rule` over round `number`'s scores, capped at `ceiling_mm`, judged with the
    scores earlier rounds accepted (`round.round_threshold`, `round_steps.accepted_scores`)."""
    ws = open_workspace(workspace)
    return core_round.round_threshold(scores, ceiling_mm, rule, round_steps.accepted_scores(ws, number),
                                      log=logger())


@task(name="commit_round", task_run_name="commit-round-{number}", **IO_RETRIES, **NO_CACHE_OPTIONS)
def commit_round(workspace: str, number: int, plan: dict, decisions: list[dict], threshold_info: dict,
                 timings: dict) -> dict:
    """Write the round's results to the tables and mark it complete (`round_steps.commit_round`)."""
    return round_steps.commit_round(open_workspace(workspace), number, plan, decisions, threshold_info, timings,
                                    log=logger())
