"""One BLiSS round as a Prefect flow: the steps of `bliss_core.round.run_round` (paper Algorithm 1, read it
there), each per-scan step mapped as a task over the scans.

1. B_PCA = PCA(R_PCA)                                    rebuild_pca
2. for (X, S_X) in R_DEFORM: X0 = g(S_X); train f        prepare_pair (per scan), retrain_deformer
   (and R_PCA's manual ones, X0 from a space without X)
3. for S_U pending: g, X' = f(X0, S_U), pose, D(S_U)     register_scan -> score_scan (per scan)
   (and, where ground truth exists, the eval split)      evaluate_scan (per scan)
4. th = median(D) + 3 MAD, or min(D) + std(D) (capped);  compute_threshold, prune_scan (per scan)
   (the median and MAD with the scores earlier rounds
   accepted); accept D < th
   -> scores, candidates, registrations, rounds tables   commit_round

Per-scan tasks run on the flow's task runner (a bounded thread pool by default). Every result is keyed by
the scan's sha256 and the round's model version, so a rerun of an interrupted round redoes only what is
missing and ends with the same tables. The process's runtime setup (server priority, log filter) is the
caller's (`flows._runtime.prepare_flow_process`, once per process: bootstrap does it).
"""

from __future__ import annotations

import time

from prefect import flow, unmapped
from prefect.artifacts import create_markdown_artifact, create_table_artifact
from prefect.futures import as_completed
from prefect.logging import get_run_logger
from prefect.task_runners import ThreadPoolTaskRunner

from bliss_core import tables
from bliss_core.config import BlissConfig
from bliss_core.errors import BlissError
from bliss_core.report import length_in, workspace_unit, write_round_report
from bliss_core.round_clock import RoundClock
from bliss_core.round_store import RoundPaths
from bliss_core.workspace import Workspace, workspace_template
from flows._runtime import Progress, artifact_key, cpu_count, plain, png_data_url, resolve_template
from tasks import (commit_round, compute_threshold, evaluate_scan, prepare_pair, prune_scan, rebuild_pca,
                   register_scan, retrain_deformer, score_scan, start_round)


class RoundFailed(BlissError, RuntimeError):
    """Some per-scan tasks of a round crashed; the round is left incomplete (rerun it to retry them)."""


@flow(name="round", flow_run_name="round-{number}", task_runner=ThreadPoolTaskRunner(max_workers=cpu_count()))
def round_flow(workspace: str, number: int, config: dict | None = None, template: str | None = None) -> dict:
    """Run (or finish) round `number` of the workspace; returns its `rounds` row.

    config: BlissConfig settings as a dict (missing ones take their defaults); template: path of the
    template .npz (default: the workspace's template, workspace.json, under the data root).
    """
    t_start = time.perf_counter()
    ws = Workspace.open(workspace)
    # bad settings fail here, before any work; the workspace template's defaults under them
    cfg = BlissConfig.coerce(config, template=workspace_template(ws))
    log = get_run_logger()
    workspace = str(ws.root)
    plan = start_round(workspace, number, cfg.to_dict(), resolve_template(template, workspace))
    timings = {}
    clock = RoundClock(RoundPaths.of(ws, number).dir / "attempts.json", t_start)  # seconds over all attempts

    t = time.perf_counter()  # 1. the shape space
    rebuild_pca(workspace, number, plan["r_pca"])
    timings["pca"] = time.perf_counter() - t
    clock.record(timings)

    t = time.perf_counter()  # 2. the deformation model, trained on R_DEFORM (and R_PCA's manual registrations)
    pairs = []
    if cfg.trains:
        loo = plan["pca_pairs"] if cfg.pca_pairs else []
        log.info(f"round {number}: fitting the shape space to the {len(plan['r_deform']) + len(loo)} training scans"
                 + (f" ({len(loo)} of R_PCA, each with a space without it)" if loo else ""))
        futures = list(prepare_pair.map(unmapped(workspace), unmapped(number), plan["r_deform"]))
        if loo:
            futures += prepare_pair.map(unmapped(workspace), unmapped(number), loo, leave_one_out=unmapped(True))
        pairs = _results(futures)
    model = retrain_deformer(workspace, number, pairs)
    timings["deform"] = time.perf_counter() - t
    clock.record(timings)

    t = time.perf_counter()  # 3. register every pending scan (and the eval split), scoring each when registered
    evals = plan["eval"] if cfg.evaluate_rounds else []
    log.info(f"round {number}: registering {len(plan['pending'])} scans with model {model['model_version']}"
             + (f", and {len(evals)} held-out scans for evaluation" if evals else ""))
    progress = Progress(artifact_key(ws, "round", number, "progress"), len(plan["pending"]) + len(evals),
                        f"round {number}: scans registered")
    registered = register_scan.map(unmapped(workspace), unmapped(number), plan["pending"])
    scored = score_scan.map(unmapped(workspace), unmapped(number), registered)
    evaluated = evaluate_scan.map(unmapped(workspace), unmapped(number), evals) if evals else []
    crashed = []
    for future in as_completed([*registered, *evaluated]):  # progress as scans finish registering
        future.wait()  # sets the final state (future.state alone would ask the API, which lags)
        if not future.state.is_completed():
            crashed.append(_describe(future))
        progress.step()
        clock.record(timings, register=time.perf_counter() - t)
    scores, more = _collect(scored)
    _, more_eval = _collect(evaluated)
    crashed = sorted(set(crashed + more + more_eval))
    timings["register"] = time.perf_counter() - t
    if crashed:
        raise RoundFailed(f"round {number}: {len(crashed)} per-scan task(s) crashed, the round is left incomplete "
                          f"(rerun to retry them; finished scans are kept): {crashed[:3]}")

    scores.sort(key=lambda s: s["scan_id"])  # 4. threshold, prune, commit
    th = compute_threshold(workspace, number, scores, cfg.threshold_ceiling_mm, cfg.acceptance)
    decisions = _results(prune_scan.map(scores, unmapped(th["threshold_mm"])))
    timings = clock.record(timings)  # this attempt's and the earlier ones' (a resumed round did work before)
    if clock.n_attempts > 1:
        log.info(f"round {number}: {clock.n_attempts} attempts, {timings['total']:.0f} s of work in all")
    row = commit_round(workspace, number, plan, decisions, th, timings)
    _publish(ws, number, row, th, scores, model)
    return plain(row)


def _results(futures) -> list:
    """Results of futures; a crashed task fails the flow with its own error (which names the scan)."""
    return [f.result() for f in futures]


def _describe(future) -> str:
    state = future.state
    return f"{state.name} task run {future.task_run_id}: {state.message}"


def _collect(futures) -> tuple[list, list[str]]:
    """(results of the completed futures, descriptions of the others), waiting for all of them."""
    results, crashed = [], []
    for f in futures:
        f.wait()
        if f.state.is_completed():
            results.append(f.result())
        else:
            crashed.append(_describe(f))
    return results, crashed


def _publish(ws, number: int, row: dict, th: dict, scores: list[dict], model: dict):
    """The round's artifacts (figures table, rounds table, markdown summary with histograms) and its report."""
    body, images = write_round_report(ws, number, row, th, scores, model)
    unit = workspace_unit(ws)  # the rounds table keeps cm; a head's figures are shown in mm
    length = lambda cm: length_in(cm, unit)  # noqa: E731
    figures = [  # the UI shows 10 rows a page: the first page ends with the accepted count
        ("R_PCA size (registrations in the shape space)", row["n_pca"]),
        ("components of the shape space (k)", row.get("k")),
        ("R_DEFORM size", row["n_deform"]),
        ("pending scans at the start of the round", row["n_pending"]),
        ("scans scored", len(scores)),
        ("acceptance threshold (mm)", th["threshold_mm"]),
        ("best score (mm)", th["min_mm"]),
        ("spread of the scores, std (mm)", th["std_mm"]),
        ("threshold capped by the ceiling", th["capped"]),
        ("scans accepted into R_PCA", row["n_accepted"]),
        (f"held-out v2v (the paper's, centred), PCA only ({unit})", length(row["v2v_centred_pca_cm"])),
        (f"held-out v2v (the paper's, centred), registration ({unit})", length(row["v2v_centred_cm"])),
        (f"held-out posed v2v of the registration, scan frame ({unit})", length(row["posed_v2v_cm"])),
        (f"held-out raw canonical v2v, PCA only ({unit})", length(row["v2v_pca_cm"])),
        (f"held-out raw canonical v2v, registration ({unit})", length(row["v2v_cm"])),
        ("training pairs of the deformation model (R_DEFORM and R_PCA's manual ones)", model.get("n_pairs")),
        ("seconds: shape space", row["seconds_pca"]),
        ("seconds: deformation model (pairs + training)", row["seconds_deform"]),
        ("seconds: registering and scoring", row["seconds_register"]),
        ("seconds: whole round", row["seconds_total"]),
    ]
    create_table_artifact(table=[plain({"figure": f, "value": v}) for f, v in figures],
                          key=artifact_key(ws, "round", number, "figures"),
                          description=f"BLiSS round {number} of {ws.root}: figures")
    history = tables.read_table(ws.table_path("rounds"), tables.ROUNDS).sort_values("round")
    create_table_artifact(
        table=[plain(r) for r in history.to_dict("records")], key=artifact_key(ws, "rounds"),
        description=f"BLiSS rounds of {ws.root}: |R_PCA|, pending, threshold, accepted, eval v2v, seconds")
    create_markdown_artifact(
        markdown=body + "\n" + "\n\n".join(f"![{name}]({png_data_url(png)})" for name, png in images),
        key=artifact_key(ws, "round", number, "summary"), description=f"BLiSS round {number} of {ws.root}")
