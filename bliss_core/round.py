"""One BLiSS round in plain Python: `run_round` is paper Algorithm 1 (DESIGN.md section 1, steps 1-4), one
call per step. The Prefect flow `flows.round.round_flow` runs the same steps as tasks; `map_fn` is the only
thing a scheduler changes here (builtin `map`, a thread pool's `map`, ...).

1. B_PCA = PCA(R_PCA)                                        round_steps.rebuild_pca
2. for (X, S_X) in R_DEFORM: X0 = g(S_X); train f            scan_steps.prepare_pair (per scan), retrain_deformer
   (and R_PCA's manual ones, X0 from a space without X)
3. for S_U pending: g, X' = f(X0, S_U), pose, D(S_U)         register_and_score (per scan)
   (and, where ground truth exists, the eval split)          scan_steps.evaluate_scan (per scan)
4. th = median(D) + 3 MAD, or min(D) + std(D) (capped);      round_threshold, decide (per scan)
   (the median and MAD with the scores earlier rounds        round_steps.accepted_scores
   accepted); accept D < th
   -> scores, candidates, registrations, rounds tables       round_steps.commit_round, report.write_round_report
"""

from __future__ import annotations

import logging
import math
import time
from functools import partial
from typing import Callable, Iterable

from bliss_core.config import BlissConfig, data_root
from bliss_core.models import ModelCache
from bliss_core.report import write_round_report
from bliss_core.round_clock import RoundClock
from bliss_core.round_store import RoundPaths
from bliss_core.round_steps import accepted_scores, commit_round, rebuild_pca, retrain_deformer, start_round
from bliss_core.scan_steps import evaluate_scan, prepare_pair, register_scan, score_scan
from bliss_core.selection import score_accepted, threshold
from bliss_core.template_build import resolve_template_file
from bliss_core.threads import set_compute_threads
from bliss_core.workspace import Workspace, workspace_template

__all__ = ["decide", "register_and_score", "round_threshold", "run_round"]

_LOG = logging.getLogger("bliss")


def run_round(workspace, number: int, config=None, map_fn: Callable = map, *, template: str | None = None,
              models: ModelCache | None = None, log=None) -> dict:
    """Run (or finish) round `number` of the workspace (a folder); returns its `rounds` row.

    config: a BlissConfig (or its dict); map_fn(f, items) applies a per-scan step to every scan (default: one
    after the other); template: path of the template .npz (default: the workspace's template under the data root).
    """
    t_start = time.perf_counter()
    ws = Workspace.open(workspace)
    cfg = BlissConfig.coerce(config, template=workspace_template(ws))  # the template's defaults under it
    log = log or _LOG
    set_compute_threads(cfg.torch_threads)
    per_scan = dict(models=models or ModelCache(), log=log)
    plan = start_round(ws, number, cfg, resolve_template_file(template, data_root(), workspace_template(ws)), log=log)
    timings = {}
    clock = RoundClock(RoundPaths.of(ws, number).dir / "attempts.json", t_start)  # seconds over all attempts

    t = time.perf_counter()  # 1. the shape space
    rebuild_pca(ws, number, plan["r_pca"], log=log)
    timings["pca"] = time.perf_counter() - t
    clock.record(timings)

    t = time.perf_counter()  # 2. the deformation model, trained on R_DEFORM (and R_PCA's manual registrations)
    pairs = list(map_fn(partial(prepare_pair, ws, number, **per_scan), plan["r_deform"])) if cfg.trains else []
    if cfg.trains and cfg.pca_pairs:  # R_PCA's manual registrations, each X0 from a space without it
        pairs += list(map_fn(partial(prepare_pair, ws, number, leave_one_out=True, **per_scan), plan["pca_pairs"]))
    model = retrain_deformer(ws, number, pairs, log=log)
    timings["deform"] = time.perf_counter() - t
    clock.record(timings)

    t = time.perf_counter()  # 3. register and score every pending scan; evaluate the eval split
    scores = list(map_fn(partial(register_and_score, ws, number, **per_scan), plan["pending"]))
    list(map_fn(partial(evaluate_scan, ws, number, **per_scan), plan["eval"] if cfg.evaluate_rounds else []))
    timings["register"] = time.perf_counter() - t
    clock.record(timings)

    scores.sort(key=lambda s: s["scan_id"])  # 4. threshold, accept, commit
    th = round_threshold(scores, cfg.threshold_ceiling_mm, cfg.acceptance, accepted_scores(ws, number), log=log)
    decisions = [decide(s, th["threshold_mm"]) for s in scores]
    timings = clock.record(timings)  # this attempt's and the earlier ones' (a resumed round did work before)
    row = commit_round(ws, number, plan, decisions, th, timings, log=log)
    write_round_report(ws, number, row, th, scores, model)
    return row


def register_and_score(ws, number: int, scan_id: str, *, models: ModelCache | None = None, log=None) -> dict:
    """Register a pending scan and score it (`scan_steps.register_scan` then `score_scan`): its score record."""
    return score_scan(ws, number, register_scan(ws, number, scan_id, models=models, log=log), log=log)


def round_threshold(scores: Iterable[dict], ceiling_mm: float, rule: str, reference: Iterable[float] = (), *,
                    log=None) -> dict:
    """The round's threshold (`selection.threshold` under `rule`) over the scores' chamfer_mm, with the
    `reference` scores of earlier rounds' accepted registrations (`round_steps.accepted_scores`), as a dict; logs
    it, and the scans that could not be registered (they stay pending)."""
    scores = list(scores)
    log = log or _LOG
    failed = [s["scan_id"] for s in scores if s.get("status", "ok") not in ("ok", "fit_failed")]
    if failed:
        log.warning(f"{len(failed)} scan(s) could not be registered and stay pending: {failed[:10]}")
    fit_failed = [s["scan_id"] for s in scores if s.get("status") == "fit_failed"]
    if fit_failed:
        log.warning(f"the fit of {len(fit_failed)} scan(s) failed (not one standing person in A-pose?): never "
                    f"accepted, they stay pending: {fit_failed[:10]}")
    th = threshold([s.get("chamfer_mm", math.nan) for s in scores], ceiling_mm, rule, reference)
    if th.n_scores == 0:
        log.warning("no scan could be scored this round: nothing will be accepted")
    else:
        log.info(f"acceptance threshold {th.threshold_mm:.2f} mm: {th.describe()}, over {th.n_scores} scans"
                 + (f", capped at the ceiling of {th.ceiling_mm:g} mm" if th.capped else ""))
    return th.to_dict()


def decide(score: dict, threshold_mm: float) -> dict:
    """A scan's decision: accepted into R_PCA when it was registered (status ok: not a failed fit) and its
    score is below the round's threshold."""
    return dict(scan_id=score["scan_id"], chamfer_mm=score.get("chamfer_mm", math.nan),
                accepted=score_accepted(score, threshold_mm))
