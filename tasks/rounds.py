"""Per-round tasks of a BLiSS round: plan it, rebuild the shape space, retrain the deformation model,
compute the acceptance threshold, and commit the round's results to the tables.

Each takes and returns ids, paths and small records; arrays stay in files. A task whose output file
already exists for the same inputs (content digests) reuses it, so a rerun of an interrupted round skips
the work that is done.
"""

from __future__ import annotations

import math
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
from prefect import task
from prefect.cache_policies import NO_CACHE

from bliss_core import tables
from bliss_core.errors import ConfigError, WorkspaceError
from bliss_core.registration import (EVALUATIONS, BlissConfig, load_npz, model_version,
                                     njf_checkpoint_version, njf_pair_usable,
                                     plan_round, read_json, sha256_arrays, template_content_digest, threshold,
                                     worker_threads, write_json)
from tasks._common import logger, open_workspace, read, round_config, round_info, round_paths

_IO_RETRIES = dict(retries=2, retry_delay_seconds=2)  # for tasks whose work is reading and writing files
_NO_CACHE = dict(cache_policy=NO_CACHE, persist_result=False)  # the workspace tables are the record


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


@task(name="start_round", task_run_name="start-round-{number}", **_IO_RETRIES, **_NO_CACHE)
def start_round(workspace: str, number: int, config: dict, template_path: str) -> dict:
    """Plan round `number` (its R_PCA, R_DEFORM, pending U and eval sets), check the settings against the
    workspace, and record the round's config in rounds/<n>/round.json. Returns the plan (ids) and counts."""
    from bliss_core.template import load_template

    cfg = BlissConfig.coerce(config)
    ws = open_workspace(workspace)
    scans, regs = read(ws, "scans"), read(ws, "registrations")
    truth = {p.stem for p in ws.truth_dir.glob("*.npz")}
    plan = plan_round(scans, regs, number, truth_ids=truth)
    if len(plan.r_pca) < cfg.k + 1:
        raise ConfigError(f"round {number}: a shape space of k = {cfg.k} components needs at least {cfg.k + 1} "
                          f"registrations, R_PCA has {len(plan.r_pca)} (manual registered_pca + accepted); "
                          f"lower k or add manual registrations")
    if cfg.trains_njf and not plan.r_deform:
        raise ConfigError(f"round {number}: the deformation model needs manual registrations of the "
                          "registered_deform split, the workspace has none; add some or set use_njf to false")
    template = load_template(Path(template_path))
    paths = round_paths(ws, number)
    old = read_json(paths.info)
    if old and old.get("status") == "complete" and old.get("config_digest") != cfg.digest():
        raise ConfigError(f"round {number} of {ws.root} is complete with other settings (config digest "
                          f"{old.get('config_digest')}, now {cfg.digest()}); a completed round is never redone "
                          "with new settings: run a new round or use another workspace")
    info = dict(round=number, status=old["status"] if old and old.get("status") == "complete" else "running",
                config=cfg.to_dict(), config_digest=cfg.digest(),
                template=dict(path=str(Path(template_path).resolve()), name=template.name, digest=template.digest,
                              content=template_content_digest(template)),
                plan=dict(n_pca=len(plan.r_pca), n_deform=len(plan.r_deform), n_pending=len(plan.pending),
                          n_eval=len(plan.eval)),
                started_at=(old or {}).get("started_at", _now()))
    write_json(paths.info, info)
    logger().info(
        f"round {number}: shape space from {len(plan.r_pca)} registrations, deformation model from "
        f"{len(plan.r_deform)} pairs, {len(plan.pending)} scans waiting to be registered, "
        f"{len(plan.eval)} held-out scans with ground truth" + (" (resuming)" if old else ""))
    return dict(round=number, **plan.to_dict(), config_digest=cfg.digest(), resumed=old is not None,
                complete=info["status"] == "complete")


@task(name="rebuild_pca", task_run_name="rebuild-pca-{number}", **_NO_CACHE)
def rebuild_pca(workspace: str, number: int, r_pca: list[str]) -> dict:
    """B_PCA = PCA(R_PCA): mean + k components of the canonical registrations of `r_pca` (manual rows first,
    accepted bliss rows otherwise), saved as rounds/<n>/pca.npz with its version (content hash)."""
    from bliss_core.shape_space import fit_shape_space, load_shape_space, save_shape_space

    t0 = time.perf_counter()
    ws = open_workspace(workspace)
    cfg = round_config(ws, number)
    paths = round_paths(ws, number)
    regs = read(ws, "registrations")
    regs = regs.assign(_manual=regs["source"] == "manual").sort_values("_manual", ascending=False, kind="stable")
    by_id = regs.drop_duplicates("scan_id").set_index("scan_id")
    missing = [s for s in r_pca if s not in by_id.index]
    if missing:
        raise WorkspaceError(f"round {number}: no registration for {missing[:5]} in {ws.table_path('registrations')}")
    verts = tables.stack_verts(by_id.loc[list(r_pca), "verts"])  # (N, V, 3)
    inputs = dict(ids=sha256_arrays(np.array(list(r_pca))), verts=sha256_arrays(verts), k=cfg.k)
    old = read_json(paths.pca_info)
    if old and old.get("inputs") == inputs and paths.pca.is_file():
        try:
            space = load_shape_space(paths.pca)
            if space.version == old["version"]:
                return dict(old, reused=True, seconds=time.perf_counter() - t0)
        except (OSError, ValueError):
            pass  # unreadable: rebuild below
    with worker_threads(cfg.torch_threads):
        space = fit_shape_space(verts.astype(np.float64), k=cfg.k)
    save_shape_space(space, paths.pca)
    info = dict(version=space.version, n_train=space.n_train, k=space.n_components, path=str(paths.pca),
                explained=float(space.explained_variance_ratio.sum()), inputs=inputs)
    write_json(paths.pca_info, info)
    logger().info(f"round {number}: shape space rebuilt from {space.n_train} registrations, {space.n_components} "
                  f"components explain {100 * info['explained']:.1f} % of the shape variance (version {space.version})")
    return dict(info, reused=False, seconds=time.perf_counter() - t0)


@task(name="retrain_njf", task_run_name="retrain-njf-{number}", **_NO_CACHE)
def retrain_njf(workspace: str, number: int, pairs: list[dict]) -> dict:
    """Train f on the round's pairs (X0 = g(S_X).x0, the un-posed scan) -> X (the manual registration),
    saved as rounds/<n>/njf.safetensors; then record the round's model version in rounds/<n>/model.json.
    With use_njf false only the model version is recorded (X' = X0)."""
    from bliss_core import njf, poisson

    t0 = time.perf_counter()
    ws = open_workspace(workspace)
    cfg = round_config(ws, number)
    paths = round_paths(ws, number)
    pca = read_json(paths.pca_info)
    if pca is None:
        raise WorkspaceError(f"round {number} has no shape space ({paths.pca_info}); rebuild it first")
    njf_version = None
    history = {}
    reused = True
    used = sorted((p for p in pairs if p.get("status") == "ok"), key=lambda p: p["scan_id"])
    failed_fits = [p["scan_id"] for p in used if not njf_pair_usable(float(p["fit_chamfer_mm"]), cfg)]
    if failed_fits and cfg.trains_njf:
        logger().warning(f"round {number}: {len(failed_fits)} training pair(s) left out, their fit g(S) failed "
                         f"(Chamfer above {cfg.fit.max_fit_chamfer_mm} mm): {failed_fits}")
    used = [p for p in used if p["scan_id"] not in failed_fits]
    if cfg.trains_njf:  # a baseline deformer (cfg.deformer) trains nothing
        if not used:
            raise WorkspaceError(f"round {number}: none of the {len(pairs)} registered_deform scans could be "
                                 "fitted, so there is nothing to train the deformation model on; see the log")
        warm = _warm_start_source(ws, number) if cfg.njf_warm_start else None
        njf_settings = {k: v for k, v in cfg.to_dict()["njf"].items() if k not in ("threads", "device")}
        inputs = dict(pca=pca["version"], njf=njf_settings, pairs=[[p["scan_id"], p["key"]] for p in used],
                      warm_start=warm[1] if warm else None)
        old = read_json(paths.njf_info)
        if old and old.get("inputs") == inputs and paths.njf.is_file():
            try:
                njf_version = njf_checkpoint_version(paths.njf)
                njf_version = njf_version if njf_version == old.get("version") else None
                history = old.get("history", {})
            except Exception:  # noqa: BLE001 - an unreadable checkpoint is retrained
                njf_version = None
        if njf_version is None:
            reused = False
            from bliss_core.template import load_template

            template = load_template(Path(round_info(ws, number)["template"]["path"]))
            system = poisson.poisson_system(template.verts, template.faces)
            samples = []
            for p in used:
                _, arrays = load_npz(Path(p["path"]))
                samples.append(njf.prepare_sample(system, arrays["x0"], arrays["scan_canonical"],
                                                  target=arrays["target"], pose=arrays["pose"], config=cfg.njf))
            init = njf.load_checkpoint(warm[0], system) if warm else None
            with worker_threads(cfg.torch_threads):
                model, hist = njf.train_njf(system, samples, cfg.njf, init_state=init, progress=False)
            njf.save_checkpoint(model, model.config, paths.njf)
            njf_version = njf_checkpoint_version(paths.njf)
            history = dict(loss_first=hist["loss"][0], loss_last=hist["loss"][-1], steps=hist["steps"],
                           seconds=hist["seconds"], seconds_per_step=hist["seconds_per_step"],
                           best_epoch=hist.get("best_epoch"), validation_loss=(hist.get("validation_loss") or [None])[-1],
                           **{k: hist[k] for k in ("correction_ridge_weight", "correction_loo_rmse_cm",
                                                   "x0_rmse_cm") if k in hist})
            write_json(paths.njf_info, dict(version=njf_version, inputs=inputs, history=history,
                                            path=str(paths.njf)))
            logger().info(f"round {number}: deformation model trained on {len(samples)} pairs in "
                          f"{hist['seconds']:.0f} s, loss {hist['loss'][0]:.3g} -> {hist['loss'][-1]:.3g}"
                          + (f" (warm start from round {warm[2]})" if warm else ""))
    version = model_version(pca["version"], njf_version, cfg.digest())
    write_json(paths.model, dict(round=number, pca_version=pca["version"], njf_version=njf_version,
                                 config_digest=cfg.digest(), model_version=version))
    return dict(model_version=version, njf_version=njf_version, n_pairs=len(used), reused=reused,
                history=history, seconds=time.perf_counter() - t0)


def _warm_start_source(ws, number: int):
    """(checkpoint path, version, round) of the latest earlier round with a deformation model, or None."""
    for r in range(number - 1, 0, -1):
        p = round_paths(ws, r)
        info = read_json(p.njf_info)
        if info and p.njf.is_file():
            return p.njf, info["version"], r
    return None


@task(name="compute_threshold", task_run_name="compute-threshold", **_NO_CACHE)
def compute_threshold(scores: list[dict], ceiling_mm: float) -> dict:
    """th = min(D) + std(D) over the round's scores (finite ones), capped at `ceiling_mm`."""
    th = threshold([s.get("chamfer_mm", math.nan) for s in scores], ceiling_mm)
    log = logger()
    if th.n_scores == 0:
        log.warning("no scan could be scored this round: nothing will be accepted")
    else:
        log.info(f"acceptance threshold {th.threshold_mm:.2f} mm: best score {th.min_mm:.2f} mm + spread "
                 f"{th.std_mm:.2f} mm over {th.n_scores} scans"
                 + (f", capped at the ceiling of {th.ceiling_mm:g} mm" if th.capped else ""))
    return th.to_dict()


def _replace_round_rows(path: Path, schema, number: int, rows: list[dict]) -> None:
    """Replace the rows of round `number` in a table by `rows` (sorted by scan_id), atomically; other rounds'
    rows are kept as they are, in their order."""
    with tables.file_lock(path):
        old = tables.read_table(path, schema)
        keep = old[old["round"] != number]
        new = tables.to_arrow(schema, sorted(rows, key=lambda r: r["scan_id"])).to_pandas()
        import pandas as pd

        merged = pd.concat([keep, new], ignore_index=True) if len(keep) else new
        tables.write_table(schema, merged, path)


@task(name="commit_round", task_run_name="commit-round-{number}", **_IO_RETRIES, **_NO_CACHE)
def commit_round(workspace: str, number: int, plan: dict, decisions: list[dict], threshold_info: dict,
                 timings: dict) -> dict:
    """Write the round's results: scores (threshold, accepted), candidates (every registered scan), the
    accepted registrations (source bliss; manual rows and earlier rounds' rows are never touched), the
    round's evaluation summary and its `rounds` row; mark the round complete. Idempotent."""
    ws = open_workspace(workspace)
    log = logger()
    paths = round_paths(ws, number)
    model = read_json(paths.model) or {}
    th = float(threshold_info["threshold_mm"])
    accepted = {d["scan_id"] for d in decisions if d["accepted"]}
    decided = {d["scan_id"] for d in decisions}

    # scores: every scan of the round gets the threshold and its decision
    scores = read(ws, "scores")
    mine = scores[(scores["round"] == number) & scores["scan_id"].isin(decided)].to_dict("records")
    for row in mine:
        row.update(threshold_mm=th, accepted=row["scan_id"] in accepted)
    _replace_round_rows(ws.table_path("scores"), tables.SCORES, number, mine)

    # candidates: X' of every registered scan, from its per-scan file
    cands, verts_of = [], {}
    for row in mine:
        found = _candidate_arrays(paths, row["scan_id"], model.get("model_version"))
        if found is None:
            continue
        arrays = found
        verts_of[row["scan_id"]] = arrays
        cands.append(dict(round=number, scan_id=row["scan_id"], verts=tables.verts_to_list(arrays["verts"]),
                          pose=arrays["pose"].astype(np.float32), betas=arrays["betas"].astype(np.float32),
                          chamfer_mm=float(row["chamfer_mm"])))
    _replace_round_rows(ws.table_path("candidates"), tables.CANDIDATES, number, cands)

    # registrations: accepted X' (never X0), appended; an existing row (manual, or accepted earlier) is never rewritten
    regs_path = ws.table_path("registrations")
    regs = read(ws, "registrations")
    present = set(regs["scan_id"])  # manual rows, earlier rounds' rows, and this round's from an earlier commit
    new_rows = [dict(scan_id=s, source="bliss", round=number, verts=tables.verts_to_list(verts_of[s]["verts"]),
                     pose=verts_of[s]["pose"].astype(np.float32))
                for s in sorted(accepted) if s not in present and s in verts_of]
    stale = set(regs.loc[(regs["source"] == "bliss") & (regs["round"] == number), "scan_id"]) - accepted
    if stale:  # accepted by an earlier attempt of this round with other settings: kept, never lost
        log.warning(f"round {number}: {len(stale)} registration(s) accepted by an earlier attempt of this round "
                    f"are kept although this attempt did not accept them: {sorted(stale)[:5]}")
    if new_rows:
        tables.upsert_rows(regs_path, tables.REGISTRATIONS, new_rows, key=("scan_id",))

    # evaluation summary
    evals = read(ws, "evaluations", EVALUATIONS)
    evals = evals[(evals["round"] == number) & (evals["model_version"] == model.get("model_version"))]
    # in scan order: the rows arrive in the order the tasks finished, and a float sum depends on its order
    evals = evals[evals["scan_id"].isin(plan.get("eval", []))].sort_values("scan_id")
    v2v_pca = float(evals["v2v_pca_cm"].mean()) if len(evals) else None
    v2v_njf = float(evals["v2v_njf_cm"].mean()) if len(evals) else None
    row = dict(round=number, n_pca=len(plan["r_pca"]), n_deform=len(plan["r_deform"]),
               n_pending=len(plan["pending"]), threshold_mm=th, n_accepted=len(accepted),
               v2v_pca_cm=v2v_pca, v2v_njf_cm=v2v_njf,
               seconds_pca=float(timings.get("pca", 0.0)), seconds_deform=float(timings.get("deform", 0.0)),
               seconds_register=float(timings.get("register", 0.0)), seconds_total=float(timings.get("total", 0.0)))
    tables.upsert_rows(ws.table_path("rounds"), tables.ROUNDS, [row], key=("round",))

    info = round_info(ws, number)
    info.update(status="complete", completed_at=_now(), model_version=model.get("model_version"),
                threshold=threshold_info, n_accepted=len(accepted), n_candidates=len(cands),
                v2v_pca_cm=v2v_pca, v2v_njf_cm=v2v_njf, n_eval=int(len(evals)))
    write_json(paths.info, info)
    log.info(f"round {number} complete: {len(accepted)} of {len(decisions)} scans accepted into the shape space "
             f"(threshold {th:.2f} mm)"
             + (f"; held-out v2v {v2v_pca:.2f} cm with PCA only, {v2v_njf:.2f} cm with PCA + NJF"
                if v2v_pca is not None else ""))
    return row


def _candidate_arrays(paths, scan_id: str, version: str | None):
    from bliss_core.registration import load_candidate

    found = load_candidate(paths.candidate(scan_id), {"model_version": version} if version else None)
    return None if found is None else found[1]
