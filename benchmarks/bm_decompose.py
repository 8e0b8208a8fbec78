"""Error decomposition of the per-scan path, stage by stage, against the synthetic ground truth (one thread).

    .venv/bin/python -m benchmarks.bm_decompose [--workspace data/demo] [--scans N] [--split eval] [--no-oracles]
                                                [--final-from g,f] [--final NAME=VALUE ...] [--fit NAME=VALUE ...]
                                                [--njf NAME=VALUE ...]
                                                [--k K] [--pca-truths N] [--f-truths N] [--no-f] [--no-pca-pairs]
                                                [--json OUT]

Round 1 conditions: the shape space is a PCA (k = 11) of the `registered_pca` manual registrations, f (pose
correction + network) is trained exactly as a round does, on the `registered_deform` pairs from g(S) and on the
space's own scans, each one's X0 from a space of the others (`BlissConfig.pca_pairs`; `--no-pca-pairs`: the
registered_deform pairs alone), cached under data/benchmarks/decompose/, keyed by its inputs; then the `eval`
scans are registered. `--k` and `--pca-truths N` (a space of N truths: the registered_pca ones, then
unregistered ones) measure larger spaces, `--f-truths N` an f with N more pairs (unregistered scans, their
synthetic truths the targets); `--no-f` skips f (and its training). The template and g's and f's
settings are the workspace's template's (`--workspace` a head collection: anny-head), and so are the final
fit's, which runs even where the template turns it off. Per stage:

- floor: the true canonical body projected orthogonally onto the space (what no fit in the space can beat);
- g: X0, posed with g's pose; f: X', posed with the registration's pose (what the round wrote before the final
  fit existed); final(g) / final(f): the final fit (`final_fit`) after g alone / after f; calibrated: final(f)
  calibrated and its pose fitted anew (`register.calibrate`), the registration a round writes, the calibration
  learned as a round's `calibrate_registrations` learns it, from cross-fitted registrations of f's pairs;
- oracles: a pose-only fit given the true canonical shape, and given the floor shape (same optimizer).

Columns (medians over the scans, cm): canonical v2v raw and centred (the paper's v2v), the centred error along the
true normals and across them (tangential: sliding, invisible to distance-to-surface terms), the centred error
left after the best rotation of the whole canonical body onto the truth and that rotation's angle in degrees
(a lean the scan cannot show: `metrics.rotation_to_truth`), posed v2v in the pipeline frame (the truth's posed
vertices brought in with the scan's `to_pipeline`), the share of scans where the stage's posed v2v is worse
than posed X0's, and the worst posed v2v. Then per body region the centred
per-vertex error (median over scans of the region's mean), the Spearman rank correlation of each score (Chamfer,
mm) with the true error (centred v2v of what was scored), and the stages' seconds per scan (medians).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse  # noqa: E402
import ast  # noqa: E402
import dataclasses  # noqa: E402
import hashlib  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from benchmarks.common import PROJECT, machine  # noqa: E402
from bliss_core import metrics, tables  # noqa: E402
from bliss_core.final_fit import FinalFitConfig, OffsetSolver, final_fit  # noqa: E402
from bliss_core.shape_space import fit_shape_space, project, reconstruct, widen_shape_space  # noqa: E402
from bliss_core.synth import load_truth  # noqa: E402
from bliss_core.template import load_template  # noqa: E402
from bliss_core.template_build import template_path  # noqa: E402
from bliss_core.workspace import Workspace, load_scan, workspace_template  # noqa: E402

STAGES = ("floor", "g", "f", "final(g)", "final(f)", "calibrated", "pose | true shape", "pose | floor shape")


def train_f(ws, system, fit_model, cfg, cache_dir: Path, loo_pca=None, truth_ids=()):
    """The round's f from the registered_deform pairs (as a round's retrain_deformer), cached by its inputs;
    loo_pca (ids, shapes): also a pair from each of these manual registrations, X0 fitted with the space of
    the others (leave-one-out); truth_ids: also a pair from each of these scans with its synthetic truth as the
    target (what more manual registrations would give f). Returns (f, how, the targets of those pairs (N, V, 3)
    whose fit is usable: what the final fit's space is widened by, as a round's R_DEFORM pairs; every usable pair's
    X0, g's pose and fit Chamfer, target, scan id and whether it is an R_DEFORM pair: the calibration's inputs)."""
    import pandas as pd
    import torch

    from bliss_core import njf, njf_checkpoint
    from bliss_core.njf_inputs import prepare_sample
    from bliss_core.register import deform_pair
    from bliss_core.selection import pair_usable

    scans = pd.read_parquet(ws.table_path("scans"))
    regs = pd.read_parquet(ws.table_path("registrations"))
    manual = regs[regs.source == "manual"].set_index("scan_id")
    ids = sorted(scans[(scans.split == "registered_deform") & (scans.status == "ok")].scan_id)
    targets = {i: tables.list_to_verts(manual.loc[i, "verts"]) for i in ids}
    targets.update({i: load_truth(ws.truth_dir / f"{i}.npz")["canonical_verts"] for i in truth_ids})
    ids = ids + list(truth_ids)
    code = [hashlib.sha256((PROJECT / "bliss_core" / f"{m}.py").read_bytes()).hexdigest()
            for m in ("njf", "njf_inputs", "njf_network", "pose_correction")]  # f's code changes the model too
    key = hashlib.sha256(json.dumps([fit_model.space.version, cfg.digest(), ids, code]
                                    + ([list(loo_pca[0])] if loo_pca else [])).encode()).hexdigest()[:16]
    path = cache_dir / f"njf-{key}.safetensors"
    usable_path = path.with_suffix(".json")  # the registered_deform pairs whose fit g(S) is usable
    pairs_path = cache_dir / f"pairs-{key}.npz"  # every usable pair's X0, pose, target and g's fit Chamfer
    if path.is_file() and usable_path.is_file() and pairs_path.is_file():
        usable = json.loads(usable_path.read_text())
        with np.load(pairs_path) as z:
            pairs = {k: z[k] for k in z.files}
        return (njf_checkpoint.load_checkpoint(path, system), f"cached {path.name}",
                np.array([targets[i] for i in usable]).reshape(-1, *fit_model.mean.shape), pairs)
    samples, usable, pairs = [], [], dict(ids=[], x0=[], pose=[], target=[], chamfer=[], deform=[])

    def add(scan_id, x0, canonical, fit, target, deform):
        samples.append(prepare_sample(system, x0, canonical, target, pose=fit.pose, space=fit_model.space,
                                      config=cfg.njf))
        for name, value in (("ids", scan_id), ("x0", x0), ("pose", fit.pose), ("target", target),
                            ("chamfer", fit.fit_chamfer_mm), ("deform", deform)):
            pairs[name].append(value)

    for scan_id in ids:
        x0, canonical, fit = deform_pair(fit_model, load_scan(ws, scan_id).points)
        if pair_usable(fit.fit_chamfer_mm, cfg.fit.max_fit_chamfer_mm):
            add(scan_id, x0, canonical, fit, targets[scan_id], True)
            usable.append(scan_id)
    if loo_pca:
        from bliss_core.fit import FitModel
        from bliss_core.shape_space import fit_shape_space_without
        pca_ids, shapes = loo_pca
        for i, scan_id in enumerate(pca_ids):
            loo_space = fit_shape_space_without(shapes, i, k=fit_model.space.n_components)
            loo_model = FitModel(fit_model.template, loo_space, cfg.fit)
            x0, canonical, fit = deform_pair(loo_model, load_scan(ws, scan_id).points)
            if pair_usable(fit.fit_chamfer_mm, cfg.fit.max_fit_chamfer_mm):
                add(scan_id, x0, canonical, fit, shapes[i], False)
    torch.set_num_threads(1)
    model, _ = njf.train_njf(system, samples, cfg.njf, progress=False)
    njf_checkpoint.save_checkpoint(model, model.config, path)
    usable_path.write_text(json.dumps(usable))
    pairs = {k: np.array(v) for k, v in pairs.items()}
    np.savez(pairs_path, **pairs)
    return (njf_checkpoint.load_checkpoint(path, system), f"trained on {len(samples)} pairs, saved {path.name}",
            np.array([targets[i] for i in usable]).reshape(-1, *fit_model.mean.shape), pairs)


def measure(stage_rows: dict, name: str, canonical, posed, truth, scan, truth_posed, faces, regions):
    err = metrics.per_vertex_error_cm(canonical - canonical.mean(0), truth - truth.mean(0))
    normal, tangential = metrics.normal_tangential_cm(canonical, truth, faces)
    rotated, lean = metrics.rotation_to_truth(canonical, truth)
    stage_rows[name] = dict(
        raw=metrics.v2v_cm(canonical, truth), centred=float(err.mean()), normal=normal, tangential=tangential,
        rotated=rotated, lean=lean,
        posed=metrics.posed_v2v_cm(posed, scan, truth_posed) if posed is not None else np.nan,
        regions=[float(err[regions == r].mean()) for r in range(len(metrics.REGIONS))])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--workspace", default=str(PROJECT / "data" / "demo"))
    p.add_argument("--scans", type=int, default=30, help="eval scans (the first N by id)")
    p.add_argument("--split", default="eval", choices=("eval", "unregistered"),
                   help="the scans measured: the eval split, or (to check settings chosen on eval elsewhere) the "
                   "unregistered one (synthetic collections have the truth of every scan; the first --pca-truths "
                   "of them are left out)")
    p.add_argument("--no-oracles", action="store_true", help="skip the two pose-only oracle fits")
    p.add_argument("--final", action="append", default=[], metavar="NAME=VALUE",
                   help="override a FinalFitConfig setting (a Python literal), e.g. --final laplacian_weight=10")
    p.add_argument("--fit", action="append", default=[], metavar="NAME=VALUE",
                   help="override a FitConfig setting of g (a Python literal), e.g. --fit tangential_weight=0.1")
    p.add_argument("--njf", action="append", default=[], metavar="NAME=VALUE",
                   help="override an NJFConfig setting of f (a Python literal), e.g. --njf epochs=80")
    p.add_argument("--final-from", default="g,f", help="inputs of the final fit: g (X0), f (X'), or both")
    p.add_argument("--k", type=int, help="components of the space (default: the config's k)")
    p.add_argument("--pca-truths", type=int, help="build the space from this many non-eval truths (registered_pca "
                   "first, then unregistered ones) instead of the registered_pca registrations")
    p.add_argument("--no-f", action="store_true", help="skip f (no training); the final fit runs after g")
    p.add_argument("--no-pca-pairs", action="store_true", help="train f on the registered_deform pairs alone "
                   "(not also on the registered_pca scans, each with X0 from a space of the others)")
    p.add_argument("--f-truths", type=int, default=0, help="also train f on this many unregistered scans (after "
                   "those --pca-truths takes) with their synthetic truths as targets: what more pairs would give")
    p.add_argument("--json", type=Path, help="also write the per-scan figures here")
    args = p.parse_args()
    import torch

    from bliss_core import poisson
    from bliss_core.chamfer import ScanIndex, chamfer
    from bliss_core.config import BlissConfig
    from bliss_core.deformers import NJFDeformer, NoDeformer
    from bliss_core.fit import FitModel
    from bliss_core.models import RoundModel
    from bliss_core.register import calibrate, pose_registration, refine, register_points
    from scipy.stats import spearmanr

    torch.set_num_threads(1)
    overrides = {k: ast.literal_eval(v) for k, v in (item.split("=", 1) for item in args.final)}
    ws = Workspace.open(args.workspace)
    template = load_template(template_path(PROJECT / "data", workspace_template(ws)))
    scans = tables.read_table(ws.table_path("scans"), tables.SCANS)
    regs = tables.read_table(ws.table_path("registrations"), tables.REGISTRATIONS)
    manual = regs[regs.source == "manual"].set_index("scan_id")
    pca_ids = sorted(scans.scan_id[(scans.split == "registered_pca") & (scans.status == "ok")])
    cfg = BlissConfig.coerce(None if args.k is None else {"k": args.k}, template=template.name)
    fit_overrides = {k: ast.literal_eval(v) for k, v in (item.split("=", 1) for item in args.fit)}
    njf_overrides = {k: ast.literal_eval(v) for k, v in (item.split("=", 1) for item in args.njf)}
    cfg = cfg.replace(fit=dataclasses.replace(cfg.fit, **fit_overrides),
                      njf=dataclasses.replace(cfg.njf, **njf_overrides))
    final_cfg = dataclasses.replace(cfg.final_fit, enabled=True, **overrides)  # measured even where it is off
    shapes = tables.stack_verts(manual.loc[pca_ids, "verts"]).astype(np.float64)
    more = sorted(scans.scan_id[(scans.split == "unregistered") & (scans.status == "ok")])
    if args.pca_truths:
        extra = [load_truth(ws.truth_dir / f"{i}.npz")["canonical_verts"]
                 for i in more[: args.pca_truths - len(shapes)]]
        shapes = np.concatenate([shapes, np.asarray(extra, np.float64)])[: args.pca_truths]
        pca_ids = list(pca_ids) + more[: len(shapes) - len(pca_ids)]
    f_ids = [i for i in more if i not in set(pca_ids)][: args.f_truths]
    space = fit_shape_space(shapes, k=cfg.k)
    fit_model = FitModel(template, space, cfg.fit)
    system = poisson.poisson_system(template.verts, template.faces)
    cache = PROJECT / "data" / "benchmarks" / "decompose"
    cache.mkdir(parents=True, exist_ok=True)
    if args.no_f:
        cfg = dataclasses.replace(cfg, deformer="none")
        njf_model, how, deform_targets, f_pairs = None, "skipped (--no-f)", np.zeros((0, *space.mean.shape)), None
    else:
        njf_model, how, deform_targets, f_pairs = train_f(
            ws, system, fit_model, cfg, cache, (pca_ids, shapes) if cfg.pca_pairs and not args.no_pca_pairs
            else None, f_ids)
    # g and f as a round runs them; the final fit is run here, from either, with the round's final space
    deformer = NoDeformer() if args.no_f else NJFDeformer(system, njf_model, None, space)
    round_model = RoundModel(template, fit_model, deformer, None, cfg, "bm_decompose")
    n_residual = cfg.replace(final_fit=final_cfg).residual_components
    final_model = FitModel(template, widen_shape_space(space, deform_targets, n_residual), cfg.fit)
    regions = metrics.body_regions(template.bone_names, template.weights)
    solver = OffsetSolver(template.faces, template.n_verts, final_cfg)
    calibration = None
    n_calibration = cfg.replace(final_fit=final_cfg).calibration_components
    if f_pairs is not None and n_calibration:  # as a round's calibrate_registrations, from f's pairs
        from bliss_core.calibration import CalibrationPair, cross_fitted_registrations, fit_calibration
        from bliss_core.shape_space import fit_shape_space_without
        from bliss_core.subsample import subsample_points

        p, index = f_pairs, {s: i for i, s in enumerate(pca_ids)}
        cal_pairs = [CalibrationPair(p["ids"][i], p["x0"][i], p["pose"][i], p["target"][i], float(p["chamfer"][i]),
                                     np.asarray(subsample_points(load_scan(ws, p["ids"][i]).points), np.float64),
                                     None if p["deform"][i] else fit_shape_space_without(shapes, index[p["ids"][i]],
                                                                                         k=cfg.k))
                     for i in range(len(p["ids"]))]
        t = time.perf_counter()
        cal_model = RoundModel(template, fit_model, deformer, solver, cfg.replace(final_fit=final_cfg), "cal")
        crossed = cross_fitted_registrations(cal_model, cal_pairs)
        calibration = fit_calibration(crossed, p["target"], n_calibration)
        c = calibration.correction
        print(f"# calibration: {len(cal_pairs)} cross-fitted registrations (centred "
              f"{np.mean([metrics.v2v_centred_cm(x, y) for x, y in zip(crossed, p['target'])]):.3f} cm mean) "
              f"in {calibration.space.n_components} directions of their manual ones: ridge {c.ridge_weight}, "
              f"RMS {100 * c.zero_rmse_m:.3f} -> {100 * c.loo_rmse_m:.3f} cm (leave-one-out); "
              f"{'kept' if calibration.active else 'none kept'}; {time.perf_counter() - t:.0f} s")
        calibration = calibration if calibration.active else None  # none: a round writes the final fit's
    print("# machine:", machine(), "; threads: 1")
    print(f"# {args.workspace}: PCA k = {cfg.k} of {len(pca_ids)} shapes; f {how}; "
          f"final fit {final_cfg}, its space {final_model.space.n_components} components "
          f"({len(deform_targets)} registered_deform registrations)")

    rows = []
    eval_ids = sorted(set(scans.scan_id[(scans.split == args.split) & (scans.status == "ok")])
                      - set(pca_ids) - set(f_ids))
    eval_ids = eval_ids[: args.scans]
    for scan_id in eval_ids:
        scan, gt = load_scan(ws, scan_id), load_truth(ws.truth_dir / f"{scan_id}.npz")
        truth = gt["canonical_verts"].astype(np.float64)
        truth_posed = gt["posed_verts"]  # in the scan file's frame: `metrics.posed_v2v_cm` brings it in
        index = ScanIndex(scan.points)
        st, seconds, scores = {}, {}, {}
        floor = reconstruct(space, project(space, truth))
        measure(st, "floor", floor, None, truth, scan, truth_posed, template.faces, regions)
        reg = register_points(round_model, scan.points)
        seconds["g"], seconds["f"] = reg.seconds_fit, reg.seconds_deform
        g_posed = pose_registration(template, reg.x0, reg.fit_pose)
        measure(st, "g", reg.x0, g_posed, truth, scan, truth_posed, template.faces, regions)
        measure(st, "f", reg.verts, reg.posed, truth, scan, truth_posed, template.faces, regions)
        t = time.perf_counter()
        scores["g"] = chamfer(g_posed, index).chamfer_mm
        scores["f"] = chamfer(reg.posed, index).chamfer_mm
        seconds["score"] = (time.perf_counter() - t) / 2
        inputs = {"final(g)": (reg.x0, reg.fit_pose), "final(f)": (reg.verts, reg.pose)}
        finals = {}
        for name, (verts, pose) in inputs.items():
            if name[6:-1] not in args.final_from.split(","):
                continue
            if name == "final(f)":  # from X', and from X0 where that ends farther from the scan, as a round does
                out = refine(final_model, verts, pose, scan.points, final_cfg, solver, index,
                             fallback=(reg.x0, reg.fit_pose, reg.fit_chamfer_mm))
            else:
                out = final_fit(final_model, verts, pose, scan.points, final_cfg, solver=solver, index=index)
            seconds[name] = out.seconds
            posed = pose_registration(template, out.verts, out.pose)
            measure(st, name, out.verts, posed, truth, scan, truth_posed, template.faces, regions)
            scores[name] = chamfer(posed, index).chamfer_mm
            scores[f"{name} offsets"] = 1000 * float(np.sqrt((out.offsets ** 2).sum(axis=1).mean()))
            scores[f"{name} from X0"] = metrics.v2v_centred_cm(out.verts, reg.x0)  # how far the path moved X0
            finals[name] = out.verts
            if name == "final(f)" and calibration is not None:  # the registration as a round writes it
                cal = calibrate(calibration, final_model, out, scan.points, final_cfg, solver, index)
                seconds["calibrated"] = cal.seconds
                cal_posed = pose_registration(template, cal.verts, cal.pose)
                measure(st, "calibrated", cal.verts, cal_posed, truth, scan, truth_posed, template.faces, regions)
                scores["calibrated"] = chamfer(cal_posed, index).chamfer_mm
        if len(finals) == 2:  # two fits of one scan that disagree: the scan leaves the shape open
            scores["final(f) from final(g)"] = metrics.v2v_centred_cm(finals["final(f)"], finals["final(g)"])
        if not args.no_oracles:
            pose_only = FinalFitConfig(alternations=0, pose_iterations=8, first_pose_iterations=None,
                                       fit_betas=False)
            for name, shape in (("pose | true shape", truth), ("pose | floor shape", floor)):
                out = final_fit(fit_model, shape, reg.fit_pose, scan.points, pose_only)
                measure(st, name, shape, pose_registration(template, shape, out.pose), truth, scan, truth_posed,
                        template.faces, regions)
        rows.append(dict(scan_id=scan_id, stages=st, seconds=seconds, scores=scores))
        print(f"  {scan_id}: posed g {st['g']['posed']:.2f} f {st['f']['posed']:.2f} final "
              f"{st.get('final(f)', st.get('final(g)'))['posed']:.2f}; centred g {st['g']['centred']:.2f} "
              f"f {st['f']['centred']:.2f} final {st.get('final(f)', st.get('final(g)'))['centred']:.2f}"
              + (f" calibrated {st['calibrated']['centred']:.2f}" if "calibrated" in st else "") + " cm",
              flush=True)

    stages = [s for s in STAGES if s in rows[0]["stages"]]
    med = lambda stage, key: float(np.median([r["stages"][stage][key] for r in rows]))  # noqa: E731
    print(f"\n# {len(rows)} {args.split} scans; medians, cm")
    print(f"{'stage':20s} {'raw':>6s} {'centred':>8s} {'normal':>7s} {'tangent':>8s} {'rotated':>8s} {'lean':>5s} "
          f"{'posed':>6s} {'>posed g':>9s} {'worst posed':>11s}")
    for s in stages:
        posed = np.array([r["stages"][s]["posed"] for r in rows])
        g_posed = np.array([r["stages"]["g"]["posed"] for r in rows])
        worse = f"{100 * np.mean(posed > g_posed):8.0f}%" if np.isfinite(posed).all() and s != "g" else f"{'':9s}"
        print(f"{s:20s} {med(s, 'raw'):6.2f} {med(s, 'centred'):8.2f} {med(s, 'normal'):7.2f} "
              f"{med(s, 'tangential'):8.2f} {med(s, 'rotated'):8.2f} {med(s, 'lean'):5.2f} {med(s, 'posed'):6.2f} "
              f"{worse} {np.nanmax(posed):11.2f}")
    print("# rotated: centred v2v after the one rotation of the whole canonical body that best aligns it with the "
          "truth (unobservable from a scan); lean: that rotation's angle, degrees")
    print("\n# centred per-vertex error by body region (median over scans of the region's mean), cm")
    print(f"{'stage':20s} " + " ".join(f"{r:>6s}" for r in metrics.REGIONS))
    for s in stages:
        per = np.median([r["stages"][s]["regions"] for r in rows], axis=0)
        print(f"{s:20s} " + " ".join(f"{v:6.2f}" for v in per))
    print("\n# Spearman of the score (Chamfer of the posed result to the scan) with the true error (centred v2v)")
    for s in ("g", "f", "final(g)", "final(f)", "calibrated"):
        if s not in rows[0]["scores"]:
            continue
        rho = spearmanr([r["scores"][s] for r in rows], [r["stages"][s]["centred"] for r in rows]).statistic
        rho_p = spearmanr([r["scores"][s] for r in rows], [r["stages"][s]["posed"] for r in rows]).statistic
        print(f"  {s:10s} vs centred v2v {rho:+.2f}, vs posed v2v {rho_p:+.2f}; median score "
              f"{np.median([r['scores'][s] for r in rows]):.2f} mm")
    print("# other scores of the final registration: Spearman with its true error (centred v2v)")
    for s in ("final(g)", "final(f)"):
        if s not in rows[0]["scores"]:
            continue
        truth_err = [r["stages"][s]["centred"] for r in rows]
        for label, key in (("g's fit Chamfer (mm)", "g"), ("RMS of the offsets D (mm)", f"{s} offsets"),
                           ("its distance from X0 (cm)", f"{s} from X0"),
                           ("its distance from final(g) (cm)", f"{s} from final(g)")):
            if key not in rows[0]["scores"]:  # the last: final(f) alone, when both fits ran
                continue
            rho = spearmanr([r["scores"][key] for r in rows], truth_err).statistic
            print(f"  {s:10s} {label:32s} {rho:+.2f}")
    print("\n# seconds per scan (median, one thread)")
    for k in rows[0]["seconds"]:
        print(f"  {k:10s} {np.median([r['seconds'][k] for r in rows]):.3f}")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
