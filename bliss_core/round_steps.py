"""The per-round steps of a round on a workspace: plan it, rebuild the shape space, train the deformer, and
commit the round's results to the tables (the per-scan steps are in `scan_steps`).

Each takes the workspace (a `Workspace`) and the round number and returns a small record; arrays stay in the
round's files (`round_store`). A step whose output already exists for the same inputs (content digests) reuses
it, so a rerun of an interrupted round skips the work that is done. `log` is where a step reports (a logger).
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from pathlib import Path
from typing import Sequence

import numpy as np
import pandas as pd

from bliss_core import tables
from bliss_core.config import BlissConfig
from bliss_core.errors import ConfigError, WorkspaceError
from bliss_core.models import model_version, njf_checkpoint_version, template_content_digest
from bliss_core.plan import RoundPlan, plan_round
from bliss_core.round_store import (RoundPaths, load_candidate, load_npz, read_json, round_config, round_info,
                                    save_npz, sha256_arrays, utc_now, write_json)
from bliss_core.selection import usable_pairs
from bliss_core.threads import done_in_threads
from bliss_core.workspace import check_workspace_template, workspace_template
from bliss_core.workspace_repair import snapshot_round

__all__ = ["calibrate_registrations", "check_plan", "check_registrations", "commit_round", "merge_round_rows",
           "new_registrations", "rebuild_pca", "retrain_deformer", "start_round", "widen_final_space"]

_LOG = logging.getLogger("bliss")


def check_plan(plan: RoundPlan, cfg: BlissConfig, number: int) -> None:
    """Raise ConfigError when the round's sets cannot support its settings (too few registrations for k
    components, or an NJF without training pairs)."""
    if len(plan.r_pca) < cfg.k + 1:
        raise ConfigError(f"round {number}: a shape space of k = {cfg.k} components needs at least {cfg.k + 1} "
                          f"registrations, R_PCA has {len(plan.r_pca)} (manual registered_pca + accepted); "
                          f"lower k or add manual registrations")
    if cfg.trains and not plan.r_deform:
        raise ConfigError(f"round {number}: the deformation model needs manual registrations of the "
                          "registered_deform split, the workspace has none; add some or set deformer to \"none\"")


def start_round(ws, number: int, cfg: BlissConfig, template_path: str, *, log=None) -> dict:
    """Plan round `number` (its R_PCA, R_DEFORM, pending U and eval sets), check the settings against the
    workspace, and record the round's config in rounds/<n>/round.json. Returns the plan (ids) and counts."""
    from bliss_core.template import load_template

    scans = tables.read_table(ws.table_path("scans"), "scans")
    regs = tables.read_table(ws.table_path("registrations"), "registrations")
    truth = {p.stem for p in ws.truth_dir.glob("*.npz")}
    plan = plan_round(scans, regs, number, truth_ids=truth)
    check_plan(plan, cfg, number)
    template = load_template(Path(template_path))
    check_workspace_template(ws, template.name, what=f"template file {template_path}",
                        todo=f"leave --template out (the workspace's own template is used), or pass a template file "
                             f"of {workspace_template(ws)!r}")
    check_registrations(ws, regs, template)
    paths = RoundPaths.of(ws, number)
    old = read_json(paths.info)
    if old and old.get("template", {}).get("name", template.name) != template.name:
        raise WorkspaceError(f"round {number} of {ws.root} was started with template {old['template']['name']!r} "
                             f"({paths.info}), now {template.name!r}; a round keeps its template: finish it with "
                             f"{old['template']['name']!r} or use another workspace")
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
                started_at=(old or {}).get("started_at", utc_now()))
    write_json(paths.info, info)
    also = f" and {len(plan.pca_pairs)} of R_PCA" if cfg.trains and cfg.pca_pairs else ""
    (log or _LOG).info(
        f"round {number}: shape space from {len(plan.r_pca)} registrations, deformation model from "
        f"{len(plan.r_deform)} pairs{also}, {len(plan.pending)} scans waiting to be registered, "
        f"{len(plan.eval)} held-out scans with ground truth" + (" (resuming)" if old else ""))
    return dict(round=number, **plan.to_dict(), config_digest=cfg.digest(), resumed=old is not None,
                complete=info["status"] == "complete")


def check_registrations(ws, regs: pd.DataFrame, template) -> None:
    """Raise WorkspaceError when a registration in the `registrations` table is not in `template`'s topology
    (registered with another template: its vertex count differs)."""
    n_values = regs["verts"].map(len) if len(regs) else pd.Series([], dtype=int)
    wrong = regs[n_values != 3 * template.n_verts]
    if len(wrong):
        sizes = " or ".join(str(n) for n in sorted({len(v) // 3 for v in wrong["verts"]}))
        raise WorkspaceError(
            f"{len(wrong)} registration(s) in {ws.table_path('registrations')} (scan(s) "
            f"{', '.join(wrong['scan_id'].head(5))}{'...' if len(wrong) > 5 else ''}) have {sizes} vertices, but the "
            f"workspace's template {template.name!r} has {template.n_verts}: they were registered with another "
            f"template; remove those rows (or register those scans again with {template.name!r}) and run again")


def pca_training_set(ws, number: int, r_pca: Sequence[str]) -> tuple[np.ndarray, np.ndarray | None, int]:
    """What round `number`'s shape space is built from: the canonical registrations of `r_pca` (N, V, 3)
    (manual rows first, accepted bliss rows otherwise), their weights in the PCA (None: all 1; a bliss row
    weighs `bliss_weight` against a manual one) and the number of components k."""
    cfg = round_config(ws, number)
    regs = tables.read_table(ws.table_path("registrations"), "registrations")
    regs = regs.assign(_manual=regs["source"] == "manual").sort_values("_manual", ascending=False, kind="stable")
    by_id = regs.drop_duplicates("scan_id").set_index("scan_id")
    missing = [s for s in r_pca if s not in by_id.index]
    if missing:
        raise WorkspaceError(f"round {number}: no registration for {missing[:5]} in {ws.table_path('registrations')}")
    verts = tables.stack_verts(by_id.loc[list(r_pca), "verts"])  # (N, V, 3)
    weights = None  # the plain PCA
    if cfg.bliss_weight != 1:
        weights = np.where(by_id.loc[list(r_pca), "_manual"].to_numpy(), 1.0, cfg.bliss_weight)
    return verts, weights, cfg.components_for(len(r_pca))


def rebuild_pca(ws, number: int, r_pca: Sequence[str], *, log=None) -> dict:
    """B_PCA = PCA(R_PCA): mean + k components of `pca_training_set`, saved as rounds/<n>/pca.npz with its
    version (content hash)."""
    from bliss_core.shape_space import fit_shape_space, load_shape_space, save_shape_space

    t0 = time.perf_counter()
    cfg = round_config(ws, number)
    paths = RoundPaths.of(ws, number)
    verts, weights, k = pca_training_set(ws, number, r_pca)
    inputs = dict(ids=sha256_arrays(np.array(list(r_pca))), verts=sha256_arrays(verts), k=k)
    if weights is not None:
        inputs["bliss_weight"] = cfg.bliss_weight
    old = _saved(paths.pca, paths.pca_info, inputs, load_shape_space)
    if old:
        return dict(old, reused=True, seconds=time.perf_counter() - t0)
    space = fit_shape_space(verts.astype(np.float64), k=k, weights=weights)
    save_shape_space(space, paths.pca)
    info = dict(version=space.version, n_train=space.n_train, k=space.n_components, path=str(paths.pca),
                explained=float(space.explained_variance_ratio.sum()), inputs=inputs)
    write_json(paths.pca_info, info)
    (log or _LOG).info(f"round {number}: shape space rebuilt from {space.n_train} registrations, {space.n_components} "
                       f"components explain {100 * info['explained']:.1f} % of the shape variance "
                       f"(version {space.version})")
    return dict(info, reused=False, seconds=time.perf_counter() - t0)


def retrain_deformer(ws, number: int, pairs: Sequence[dict], *, log=None) -> dict:
    """Train the round's deformer where it trains (NJF: f on the usable pairs, X0 = g(S_X).x0 and the
    un-posed scan -> X, the manual registration; saved as rounds/<n>/njf.safetensors, the final fit's shape
    space from the same pairs, `widen_final_space`, and the calibration of the registrations,
    `calibrate_registrations`), then record the round's model version in rounds/<n>/model.json. A deformer
    that trains nothing records only the version."""
    t0 = time.perf_counter()
    log = log or _LOG
    cfg = round_config(ws, number)
    paths = RoundPaths.of(ws, number)
    pca = read_json(paths.pca_info)
    if pca is None:
        raise WorkspaceError(f"round {number} has no shape space ({paths.pca_info}); rebuild it first")
    used, failed_fits = usable_pairs(pairs, cfg.fit.max_fit_chamfer_mm)
    njf_version, history, reused = None, {}, True
    if cfg.trains:  # only the NJF deformer trains
        if failed_fits:
            log.warning(f"round {number}: {len(failed_fits)} training pair(s) left out, their fit g(S) failed "
                        f"(Chamfer above {cfg.fit.max_fit_chamfer_mm} mm): {failed_fits}")
        if not used:
            raise WorkspaceError(f"round {number}: none of the {len(pairs)} registered_deform scans could be "
                                 "fitted, so there is nothing to train the deformation model on; see the log")
        njf_version, history, reused = _train_njf(ws, number, cfg, paths, pca["version"], used, log)
    final_version = widen_final_space(ws, number, used, log=log) if cfg.residual_components else None
    version = model_version(pca["version"], njf_version, cfg.digest(), final_version)
    calibration_version = calibrate_registrations(ws, number, used, version, log=log) \
        if cfg.calibration_components else None
    version = model_version(pca["version"], njf_version, cfg.digest(), final_version, calibration_version)
    write_json(paths.model, dict(round=number, pca_version=pca["version"], njf_version=njf_version,
                                 final_space_version=final_version, calibration_version=calibration_version,
                                 config_digest=cfg.digest(), model_version=version))
    return dict(model_version=version, njf_version=njf_version, n_pairs=len(used), reused=reused,
                history=history, seconds=time.perf_counter() - t0)


def widen_final_space(ws, number: int, pairs: Sequence[dict], *, log=None) -> str:
    """The final fit's shape space of round `number`: the round's, widened by the principal directions of what
    it misses of the manual registrations of R_DEFORM among the usable `pairs` (the leave-one-out pairs of
    R_PCA are in the space already), `config.final_fit.residual_components` at most; saved as
    rounds/<n>/final_space.npz (reused when its inputs are unchanged). Returns its version."""
    from bliss_core.shape_space import load_shape_space, save_shape_space, widen_shape_space

    cfg = round_config(ws, number)
    paths = RoundPaths.of(ws, number)
    # each pair's key hashes its target: decided without reading the pairs' files
    inputs = dict(pca=read_json(paths.pca_info)["version"], pairs=sorted([p["scan_id"], p["key"]] for p in pairs),
                  components=cfg.residual_components)
    old = _saved(paths.final_space, paths.final_space_info, inputs, load_shape_space)
    if old:
        return old["version"]
    space = load_shape_space(paths.pca)
    targets = {}
    for p in pairs:
        meta, arrays = load_npz(Path(p["path"]))
        if not meta.get("leave_one_out"):
            targets[p["scan_id"]] = arrays["target"]
    ids = sorted(targets)
    widened = widen_shape_space(space, np.array([targets[i] for i in ids]).reshape(-1, space.n_verts, 3),
                                cfg.residual_components)
    save_shape_space(widened, paths.final_space)
    write_json(paths.final_space_info, dict(version=widened.version, k=widened.n_components, inputs=inputs,
                                            path=str(paths.final_space)))
    (log or _LOG).info(f"round {number}: the final fit's shape space: the round's {space.n_components} components "
                       f"and {widened.n_components - space.n_components} directions of what they miss of "
                       f"{len(ids)} R_DEFORM registrations (version {widened.version})")
    return widened.version


MIN_CALIBRATION_PAIRS = 3
"""Fewer training pairs than this and a round learns no calibration (the ridge's leave-one-out needs three)."""


def calibrate_registrations(ws, number: int, pairs: Sequence[dict], model_version_: str, *, log=None) -> str | None:
    """The calibration of round `number`'s registrations (`calibration` module doc), learned from cross-fitted
    registrations of the usable `pairs` (f's training pairs; `model_version_`: the round's model without a
    calibration) and from the pairs made from earlier rounds' registrations (`made_pair_bodies`), in the
    principal directions of their bodies; saved as rounds/<n>/calibration.npz (reused when its inputs are
    unchanged). Returns its version, or None when the ridge kept nothing (too few pairs to learn from: the
    round's registrations are not calibrated)."""
    from bliss_core.calibration import (CalibrationPair, cross_fitted_registrations, fit_calibration,
                                        load_calibration, save_calibration)
    from bliss_core.models import ModelCache, load_round_model
    from bliss_core.scan_steps import fit_model_without
    from bliss_core.subsample import subsample_points
    from bliss_core.template import load_template
    from bliss_core.workspace import load_scan

    t0 = time.perf_counter()
    cfg = round_config(ws, number)
    paths = RoundPaths.of(ws, number)
    made = made_pair_bodies(ws, number, cfg.final_fit.calibration_made_pairs)
    inputs = dict(model=model_version_, pairs=sorted([p["scan_id"], p["key"]] for p in pairs),
                  components=cfg.calibration_components)
    if made:  # rounds without made pairs keep the inputs (and so the calibration) they had
        inputs["made"] = [[m["scan_id"], m["donor"]] for m in made]
    old = read_json(paths.calibration_info)
    if old and old.get("inputs") == inputs and old["version"] is None:
        return None  # learned from these pairs before, and none kept
    old = _saved(paths.calibration, paths.calibration_info, inputs, load_calibration)
    if old:
        return old["version"]
    if len(pairs) < MIN_CALIBRATION_PAIRS:  # nothing to learn from
        write_json(paths.calibration_info, dict(version=None, inputs=inputs, n_registrations=len(pairs)))
        return None
    template = load_template(Path(round_info(ws, number)["template"]["path"]))
    model = load_round_model(template, paths.pca, paths.njf, cfg)
    pca_version, models = read_json(paths.pca_info)["version"], ModelCache()
    calibration_pairs = []
    for p in pairs:  # f's pairs, in its order
        meta, a = load_npz(Path(p["path"]))
        space = fit_model_without(ws, number, p["scan_id"], model.fit_model, pca_version, models).space \
            if meta.get("leave_one_out") else None
        points = np.asarray(subsample_points(load_scan(ws, p["scan_id"]).points), np.float64)
        calibration_pairs.append(CalibrationPair(p["scan_id"], a["x0"], a["pose"], a["target"],
                                                 float(p["fit_chamfer_mm"]), points, space))
    # each cross-fitted registration is kept as it is done, keyed by all the inputs but the made pairs: a crash
    # resumes here
    key = _inputs_key({name: value for name, value in inputs.items() if name != "made"})
    known = {}
    for p in calibration_pairs:
        found = load_candidate(paths.cross_fitted(p.scan_id), dict(scan_id=p.scan_id, inputs=key))
        if found:
            known[p.scan_id] = found[1]["verts"]
    registrations = cross_fitted_registrations(
        model, calibration_pairs, known,
        lambda scan_id, verts: save_npz(paths.cross_fitted(scan_id), dict(scan_id=scan_id, inputs=key), verts=verts),
        workers=cfg.workers)
    bodies = [p.target for p in calibration_pairs]
    if made:
        made_registrations = _register_made_pairs(ws, number, template, cfg, made, model_version_, log or _LOG)
        registrations = np.concatenate([registrations, made_registrations])
        bodies += [m["body"] for m in made]
    # each made body adds its own direction (200 made pairs at paper scale: in 399 directions 1.00 cm on the eval
    # scans; in the manual pairs' 200, 1.09, worse than those pairs alone: docs/BENCHMARKS.md)
    calibration = fit_calibration(registrations, np.array(bodies, np.float64),
                                  cfg.calibration_components + len(made))
    version = calibration.version if calibration.active else None
    if version:
        save_calibration(calibration, paths.calibration)
    c = calibration.correction
    write_json(paths.calibration_info, dict(version=version, inputs=inputs, path=str(paths.calibration),
                                            n_registrations=len(calibration_pairs), n_made=len(made),
                                            k=calibration.space.n_components,
                                            ridge_weight=c.ridge_weight, loo_rmse_cm=100 * c.loo_rmse_m,
                                            zero_rmse_cm=100 * c.zero_rmse_m))
    (log or _LOG).info(
        f"round {number}: calibration of the registrations from {len(calibration_pairs)} cross-fitted "
        f"registrations" + (f" ({len(known)} of them kept from before)" if known else "")
        + (f" and {len(made)} made from earlier rounds' registrations" if made else "")
        + f", in {calibration.space.n_components} directions of their bodies: "
        + (f"RMS error {100 * c.zero_rmse_m:.2f} -> {100 * c.loo_rmse_m:.2f} cm (leave-one-out), version {version}"
           if version else "none kept (it did not beat no calibration under leave-one-out)")
        + f" ({time.perf_counter() - t0:.0f} s)")
    return version


def made_pair_bodies(ws, number: int, limit: int) -> list[dict]:
    """The bodies of round `number`'s made calibration pairs (`calibration` module doc): registrations that
    earlier rounds accepted (source bliss), at most `limit`, each with the manual registration whose pose and scan
    it is given (`donor`, with that registration's canonical vertices and pose). The choice and the donors are
    fixed by the scan ids (a hash), not by the table's order. [] in round 1, with `limit` 0, or without a manual
    registration that has a pose."""
    if limit <= 0 or number <= 1:
        return []
    regs = tables.read_table(ws.table_path("registrations"), "registrations")
    scans = tables.read_table(ws.table_path("scans"), "scans")
    ok = set(scans.scan_id[scans.status == "ok"])
    rank = lambda text: hashlib.sha256(text.encode()).hexdigest()  # noqa: E731
    donors = regs[(regs.source == "manual") & regs.scan_id.isin(ok)
                  & regs.pose.map(lambda pose: pose is not None and len(pose) > 0)]
    donors = donors.sort_values("scan_id")
    bodies = regs[(regs.source == "bliss") & (regs["round"] < number)]
    if donors.empty or bodies.empty:
        return []
    chosen = sorted(bodies.itertuples(index=False), key=lambda r: rank(r.scan_id))[:limit]
    out = []
    for r in chosen:
        d = donors.iloc[int(rank(f"{r.scan_id}:donor")[:12], 16) % len(donors)]
        out.append(dict(scan_id=r.scan_id, body=tables.list_to_verts(r.verts), donor=d.scan_id,
                        donor_verts=tables.list_to_verts(d.verts), donor_pose=np.asarray(d.pose, np.float64)))
    return out


MADE_PAIRS_LOGGED = 50
"""The made pairs' progress is logged every this many registrations."""


def _register_made_pairs(ws, number: int, template, cfg, made: list[dict], model_version_: str, log) -> np.ndarray:
    """(M, V, 3): each made pair's scan (`calibration.made_scan`) registered by round `number`'s model without
    its calibration (version `model_version_`), as a new scan is, on the round's workers (threads). Each is kept
    as it is done (rounds/<n>/calibration_made/, under that version and its donor): a crash resumes here."""
    from bliss_core.calibration import made_scan
    from bliss_core.models import load_round_model
    from bliss_core.register import register_points
    from bliss_core.workspace import load_scan

    paths = RoundPaths.of(ws, number)
    model = load_round_model(template, paths.pca, paths.njf, cfg,
                             paths.final_space if cfg.residual_components else None)
    expected = [dict(scan_id=m["scan_id"], donor=m["donor"], model=model_version_) for m in made]
    out = {}
    for i, expect in enumerate(expected):
        found = load_candidate(paths.made_pair(expect["scan_id"]), expect)
        if found:
            out[i] = found[1]["verts"]
    todo = [i for i in range(len(made)) if i not in out]

    def registered(i: int) -> np.ndarray:
        m = made[i]
        points = made_scan(template, m["body"], m["donor_verts"], m["donor_pose"], load_scan(ws, m["donor"]))
        verts = register_points(model, points).verts
        save_npz(paths.made_pair(m["scan_id"]), expected[i], verts=verts)
        return verts

    t0 = time.perf_counter()
    for fitted, (i, verts) in enumerate(done_in_threads(registered, todo, cfg.workers), start=1):
        out[i] = verts
        if fitted % MADE_PAIRS_LOGGED == 0:
            log.info(f"round {number}: calibration pairs made from earlier rounds' registrations: {len(out)} of "
                     f"{len(made)} ({time.perf_counter() - t0:.0f} s)")
    return np.array([out[i] for i in range(len(made))], np.float64).reshape(len(made), -1, 3)


def _inputs_key(inputs: dict) -> str:
    """16 hex digits of the sha256 of a step's inputs (JSON): the key of what it keeps while it works."""
    return hashlib.sha256(json.dumps(inputs, sort_keys=True).encode()).hexdigest()[:16]


def _saved(path: Path, info_path: Path, inputs: dict, load) -> dict | None:
    """The info (rounds/<n>/*.json) of the round's model file saved at `path` (a shape space or a calibration,
    read back by `load`) when it was built from `inputs` and still reads back as that version; None: build it
    (again)."""
    old = read_json(info_path)
    if old and old.get("inputs") == inputs and path.is_file():
        try:
            if load(path).version == old["version"]:
                return old
        except (OSError, ValueError):
            pass  # unreadable: built again
    return None


def _train_njf(ws, number: int, cfg: BlissConfig, paths: RoundPaths, pca_version: str, used: list, log):
    """(checkpoint version, training history, reused) of the round's NJF, trained unless the checkpoint for the
    same inputs (shape space, settings, pairs, warm start) is already there."""
    from bliss_core import njf, njf_checkpoint, njf_inputs, poisson
    from bliss_core.template import load_template

    warm = _warm_start_source(ws, number) if cfg.njf_warm_start else None
    njf_settings = {k: v for k, v in cfg.to_dict()["njf"].items() if k not in ("threads", "device")}
    if njf_settings["patience"] is None:
        del njf_settings["patience"]  # every epoch: as rounds trained before the setting keyed their f
    inputs = dict(pca=pca_version, njf=njf_settings, pairs=[[p["scan_id"], p["key"]] for p in used],
                  warm_start=warm[1] if warm else None)
    old = read_json(paths.njf_info)
    if old and old.get("inputs") == inputs and paths.njf.is_file():
        try:
            if njf_checkpoint_version(paths.njf) == old.get("version"):
                return old["version"], old.get("history", {}), True
        except Exception:  # noqa: BLE001 - an unreadable checkpoint is retrained
            pass
    from bliss_core.shape_space import load_shape_space

    template = load_template(Path(round_info(ws, number)["template"]["path"]))
    system = poisson.poisson_system(template.verts, template.faces)
    space = load_shape_space(paths.pca)  # every pair's X0 read in the round's space, the leave-one-out ones too
    samples = []
    for p in used:
        _, arrays = load_npz(Path(p["path"]))
        samples.append(njf_inputs.prepare_sample(system, arrays["x0"], arrays["scan_canonical"],
                                                 target=arrays["target"], pose=arrays["pose"], space=space,
                                                 config=cfg.njf))
    init = njf_checkpoint.load_checkpoint(warm[0], system) if warm else None
    # the training's state is kept after every epoch, keyed by its inputs: a crash resumes it there
    model, hist = njf.train_njf(system, samples, cfg.njf, init_state=init, progress=False,
                                resume=(paths.njf_training, _inputs_key(inputs)))
    njf_checkpoint.save_checkpoint(model, model.config, paths.njf)
    version = njf_checkpoint_version(paths.njf)
    history = dict(loss_first=hist["loss"][0], loss_last=hist["loss"][-1], steps=hist["steps"],
                   seconds=hist["seconds"], seconds_per_step=hist["seconds_per_step"],
                   best_epoch=hist.get("best_epoch"), epochs=hist.get("epochs"),
                   resumed_after_epoch=hist["resumed_after_epoch"],
                   validation_loss=(hist.get("validation_loss") or [None])[-1],
                   initial_validation_loss=hist.get("initial_validation_loss"),
                   validation_losses=hist.get("validation_loss") or [],
                   **{k: hist[k] for k in ("correction_ridge_weight", "correction_translation_ridge_weight",
                                           "correction_loo_rmse_cm", "x0_rmse_cm") if k in hist})
    write_json(paths.njf_info, dict(version=version, inputs=inputs, history=history, path=str(paths.njf)))
    paths.njf_training.unlink(missing_ok=True)
    log.info(f"round {number}: deformation model trained on {len(samples)} pairs in {hist['seconds']:.0f} s, "
             f"loss {hist['loss'][0]:.3g} -> {hist['loss'][-1]:.3g}, {hist['epochs']} epochs, the weights of epoch "
             f"{hist['best_epoch']} kept" + (f" (warm start from round {warm[2]})" if warm else "")
             + (f" (resumed after epoch {hist['resumed_after_epoch']})" if hist["resumed_after_epoch"] else ""))
    return version, history, False


def _warm_start_source(ws, number: int):
    """(checkpoint path, version, round) of the latest earlier round with a trained NJF, or None."""
    for r in range(number - 1, 0, -1):
        p = RoundPaths.of(ws, r)
        info = read_json(p.njf_info)
        if info and p.njf.is_file():
            return p.njf, info["version"], r
    return None


# ---- merging the round's rows into the tables (pure) ----------------------------------------------------------


def merge_round_rows(old: pd.DataFrame, schema, number: int, rows: Sequence[dict]) -> pd.DataFrame:
    """`old` (a table with a round column) with its rows of round `number` replaced by `rows` (sorted by
    scan_id); other rounds' rows are kept as they are, in their order."""
    keep = old[old["round"] != number]
    new = tables.to_arrow(schema, sorted(rows, key=lambda r: r["scan_id"])).to_pandas()
    return pd.concat([keep, new], ignore_index=True) if len(keep) else new


def new_registrations(regs: pd.DataFrame, number: int, accepted: set, verts_of: dict) -> list[dict]:
    """Rows of the registrations table for round `number`'s accepted candidates (X', never X0), sorted by
    scan id: a scan that already has a row (manual, or accepted earlier) gets none, so no row is rewritten."""
    present = set(regs["scan_id"])
    return [dict(scan_id=s, source="bliss", round=number, verts=tables.verts_to_list(verts_of[s]["verts"]),
                 pose=verts_of[s]["pose"].astype(np.float32))
            for s in sorted(accepted) if s not in present and s in verts_of]


def _replace_round_rows(path: Path, schema, number: int, rows: list[dict]) -> None:
    """merge_round_rows on the table at `path`, under its lock, written atomically."""
    with tables.file_lock(path):
        tables.write_table(schema, merge_round_rows(tables.read_table(path, schema), schema, number, rows), path)


def _mean_or_none(values) -> float | None:
    values = values.dropna()
    return float(values.mean()) if len(values) else None


def score_spearman(evals, score: str, error: str = "v2v_centred_cm") -> float | None:
    """Spearman rank correlation of column `score` with the true error `error` over evaluation rows (None
    with fewer than 3 rows that have both, or when either is constant)."""
    both = evals[[score, error]].dropna()
    if len(both) < 3 or both[score].nunique() < 2 or both[error].nunique() < 2:
        return None
    return float(both[score].corr(both[error], method="spearman"))


def accepted_scores(ws, number: int) -> list[float]:
    """The scores (mm) at which the rounds before `number` accepted their registrations: the collection an
    "outliers" threshold judges round `number`'s scores against (`selection.threshold`'s reference)."""
    scores = tables.read_table(ws.table_path("scores"), "scores")
    return scores.loc[(scores["round"] < number) & scores["accepted"].astype(bool), "chamfer_mm"].tolist()


def commit_round(ws, number: int, plan: dict, decisions: Sequence[dict], threshold_info: dict, timings: dict,
                 *, log=None) -> dict:
    """Write the round's results: scores (threshold, accepted), candidates (every registered scan), the
    accepted registrations (source bliss; manual rows and earlier rounds' rows are never touched), the
    round's evaluation summary and its `rounds` row; mark the round complete. Idempotent. Returns the row."""
    log = log or _LOG
    paths = RoundPaths.of(ws, number)
    model = read_json(paths.model) or {}
    version = model.get("model_version")
    th = float(threshold_info["threshold_mm"])
    accepted = {d["scan_id"] for d in decisions if d["accepted"]}
    decided = {d["scan_id"] for d in decisions}

    # scores: every scan of the round gets the threshold and its decision
    scores = tables.read_table(ws.table_path("scores"), "scores")
    mine = scores[(scores["round"] == number) & scores["scan_id"].isin(decided)].to_dict("records")
    for row in mine:
        row.update(threshold_mm=th, accepted=row["scan_id"] in accepted)
    _replace_round_rows(ws.table_path("scores"), tables.SCORES, number, mine)

    # candidates: X' of every registered scan, from its per-scan file
    cands, verts_of = [], {}
    for row in mine:
        found = load_candidate(paths.candidate(row["scan_id"]), {"model_version": version} if version else None)
        if found is None:
            continue
        arrays = verts_of[row["scan_id"]] = found[1]
        cands.append(dict(round=number, scan_id=row["scan_id"], verts=tables.verts_to_list(arrays["verts"]),
                          pose=arrays["pose"].astype(np.float32), betas=arrays["betas"].astype(np.float32),
                          chamfer_mm=float(row["chamfer_mm"])))
    _replace_round_rows(ws.table_path("candidates"), tables.CANDIDATES, number, cands)

    # registrations: accepted X' appended; an existing row (manual, or accepted earlier) is never rewritten
    regs = tables.read_table(ws.table_path("registrations"), "registrations")
    stale = set(regs.loc[(regs["source"] == "bliss") & (regs["round"] == number), "scan_id"]) - accepted
    if stale:  # accepted by an earlier attempt of this round with other settings: kept, never lost
        log.warning(f"round {number}: {len(stale)} registration(s) accepted by an earlier attempt of this round "
                    f"are kept although this attempt did not accept them: {sorted(stale)[:5]}")
    new_rows = new_registrations(regs, number, accepted, verts_of)
    if new_rows:
        tables.upsert_rows(ws.table_path("registrations"), tables.REGISTRATIONS, new_rows, key=("scan_id",))

    # evaluation summary, in scan order: the rows arrive in the order the scans finished, and a float sum
    # depends on its order
    evals = tables.read_table(ws.table_path("evaluations"), tables.EVALUATIONS)
    evals = evals[(evals["round"] == number) & (evals["model_version"] == version)]
    evals = evals[evals["scan_id"].isin(plan.get("eval", []))].sort_values("scan_id")
    figures = {name: _mean_or_none(evals[name]) for name in tables.EVAL_SUMMARY}
    figures.update(score_spearman=score_spearman(evals, "chamfer_mm"),
                   fit_score_spearman=score_spearman(evals, "fit_chamfer_mm"))
    pca = read_json(paths.pca_info) or {}
    row = dict(round=number, n_pca=len(plan["r_pca"]), k=pca.get("k"), n_deform=len(plan["r_deform"]),
               n_pending=len(plan["pending"]), threshold_mm=th, n_accepted=len(accepted), **figures,
               seconds_pca=float(timings.get("pca", 0.0)), seconds_deform=float(timings.get("deform", 0.0)),
               seconds_register=float(timings.get("register", 0.0)), seconds_total=float(timings.get("total", 0.0)))
    tables.upsert_rows(ws.table_path("rounds"), tables.ROUNDS, [row], key=("round",))

    info = round_info(ws, number)
    info.update(status="complete", completed_at=utc_now(), model_version=version,
                threshold=threshold_info, n_accepted=len(accepted), n_candidates=len(cands),
                **figures, n_eval=int(len(evals)), seconds={k: float(v) for k, v in timings.items()})
    snapshot_round(ws, number)  # registrations and scans beside the round's models: `bliss check --repair`
    write_json(paths.info, info)
    cfg = round_config(ws, number)
    log.info(f"round {number} complete: {len(accepted)} of {len(decisions)} scans accepted into the shape space "
             f"(threshold {th:.2f} mm)"
             + (f"; held-out v2v (centred) {figures['v2v_centred_pca_cm']:.2f} cm with PCA only, "
                f"{figures['v2v_centred_cm']:.2f} cm registered (PCA + {cfg.deformer}"
                f"{' + final fit' if cfg.final_fit.enabled else ''}), posed {figures['posed_v2v_cm']:.2f} cm"
                if figures["v2v_centred_cm"] is not None else ""))
    return row
