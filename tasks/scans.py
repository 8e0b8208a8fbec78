"""Per-scan tasks of a BLiSS round, thin wrappers over `bliss_core.scan_steps` and `bliss_core.round`: training
pairs of f, register (g + f + pose), score (Chamfer), prune (threshold), evaluate (against ground truth), and
registering a scan file outside of a round.

Each opens the workspace, sets the process's compute threads (a worker process's first task sets them), calls
one core step with the process's model cache (`tasks.MODELS`, looked up at call time: a task sent by value to a
worker process uses that process's cache) and returns its small record.
"""

from __future__ import annotations

from prefect import task

from bliss_core import round as core_round
from bliss_core import scan_steps
from bliss_core.round_store import round_config
from bliss_core.threads import set_compute_threads
from tasks import _common
from tasks._common import NO_CACHE_OPTIONS, logger, open_workspace


def _open(workspace: str, number: int):
    ws = open_workspace(workspace)
    set_compute_threads(round_config(ws, number).torch_threads)
    return ws


@task(name="prepare_pair", task_run_name="prepare-pair-{scan_id}", **NO_CACHE_OPTIONS)
def prepare_pair(workspace: str, number: int, scan_id: str, leave_one_out: bool = False) -> dict:
    """A training pair of f for a manually registered scan; `leave_one_out` for one of R_PCA
    (`scan_steps.prepare_pair`)."""
    return scan_steps.prepare_pair(_open(workspace, number), number, scan_id, leave_one_out=leave_one_out,
                                   models=_common.MODELS, log=logger())


@task(name="register_scan", task_run_name="register-{scan_id}", **NO_CACHE_OPTIONS)
def register_scan(workspace: str, number: int, scan_id: str) -> dict:
    """Register a pending scan with the round's model (`scan_steps.register_scan`)."""
    return scan_steps.register_scan(_open(workspace, number), number, scan_id, models=_common.MODELS, log=logger())


@task(name="score_scan", task_run_name="score-{registration[scan_id]}", **NO_CACHE_OPTIONS)
def score_scan(workspace: str, number: int, registration: dict) -> dict:
    """D(S) of a registered scan, recorded in the `scores` table (`scan_steps.score_scan`)."""
    return scan_steps.score_scan(_open(workspace, number), number, registration, log=logger())


@task(name="prune_scan", task_run_name="prune-{score[scan_id]}", **NO_CACHE_OPTIONS)
def prune_scan(score: dict, threshold_mm: float) -> dict:
    """Accept the candidate into R_PCA when it was registered (not a failed fit) and its score is below the
    round's threshold (`round.decide`)."""
    return core_round.decide(score, threshold_mm)


@task(name="evaluate_scan", task_run_name="evaluate-{scan_id}", **NO_CACHE_OPTIONS)
def evaluate_scan(workspace: str, number: int, scan_id: str) -> dict:
    """v2v and v2p of a held-out scan against its ground truth (`scan_steps.evaluate_scan`)."""
    return scan_steps.evaluate_scan(_open(workspace, number), number, scan_id, models=_common.MODELS, log=logger())


@task(name="register_file", task_run_name="register-file-{stem}", **NO_CACHE_OPTIONS)
def register_file(workspace: str, number: int, scan_path: str, out_dir: str, stem: str,
                  units: str | None = None, up_axis: str | None = None) -> dict:
    """Register one scan file with a round's model and write its PLY meshes (`scan_steps.register_file`)."""
    return scan_steps.register_file(_open(workspace, number), number, scan_path, out_dir, stem, units, up_axis,
                                    models=_common.MODELS, log=logger())
