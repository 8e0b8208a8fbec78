"""Benchmark: the NJF deformation network on the default template (6,890 vertices, 13,776 faces), one thread.

Run:  .venv/bin/python benchmarks/bm_njf.py [--workspace data/demo] [--epochs N] [--paper-scale] [--long 3]
      .venv/bin/python benchmarks/bm_njf.py --real [--eval-limit N]

Prints the machine, then
1. timing: seconds per training step (median over the steps of a short training) and inference seconds per
   scan (prepare_sample + network + Poisson solve, median over the eval scans); targets (issue): <= 0.3 s each.
2. accuracy (stand-in pairs until the projection fit g is wired in): a PCA (k = 11) of the registered_pca
   truth canonicals; X0 = reconstruct(project(truth canonical)), the PCA's orthogonal projection of the
   truth (an optimistic X0); the scan un-posed with the truth pose and the truth canonical's joints
   (`skinning.unpose_points(points, truth canonical, truth pose, ...)`); target = truth canonical.
   Trains on registered_deform (or, with --paper-scale, on the 100 unregistered scans, whose synthetic
   truth exists too, as a stand-in for the paper's |R_DEFORM| = 100) and reports v2v (cm) of X0 and of X'
   on eval, the training time, and the time a 100-pair retrain takes at these settings against the
   10-minute budget. --long F also trains F x epochs and compares.
3. --real: the round's own path instead of stand-ins. A PCA (k = 11) of the registered_pca manual
   registrations (as tasks/rounds.py rebuild_pca); pairs from g(S) exactly as tasks/scans.py prepare_pair
   (`register.deform_pair`, with the fitted pose for the pose correction), the pairs whose fit failed
   left out as retrain_deformer does; the eval scans
   registered and scored exactly as evaluate_scan (`register_points`, `evaluate_registration`). Prints eval
   v2v (cm) PCA only vs PCA + NJF, median and mean, and the training time.
OMP/OpenBLAS threads are set to 1 before any import and torch.set_num_threads(1).
"""

from __future__ import annotations

import os
import sys

os.environ["OMP_NUM_THREADS"] = "1"  # before numpy / scipy / CHOLMOD load their runtimes
os.environ["OPENBLAS_NUM_THREADS"] = "1"
os.environ["MKL_NUM_THREADS"] = "1"

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # repo root: reuse the tests' input builders

from benchmarks.common import machine  # noqa: E402
from bliss_core import njf, njf_config, njf_inputs, njf_network, scan_io, skinning, synth  # noqa: E402
from bliss_core import poisson as po  # noqa: E402
from bliss_core.metrics import v2v_cm  # noqa: E402
from bliss_core.shape_space import fit_shape_space, project, reconstruct  # noqa: E402
from bliss_core.template import load_template  # noqa: E402
from tests.core.test_njf import deformed, surface_points  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_TEMPLATE = ROOT / "data" / "templates" / "anny-7k" / "template.npz"
DEFAULT_WORKSPACE = ROOT / "data" / "demo"
TARGET_STEP_S = 0.3
TARGET_INFER_S = 0.3
BUDGET_S = 600.0
PAPER_PAIRS = 100


def stand_in_pairs(workspace: Path, template, space, split: str, limit: int | None = None):
    """[(scan_id, x0, scan_canonical, target)] of one split (see the module doc for what X0 and the scan are)."""
    import pandas as pd

    scans = pd.read_parquet(workspace / "tables" / "scans.parquet")
    rows = scans[(scans.split == split) & (scans.status == "ok")].sort_values("scan_id")
    out = []
    for row in rows.itertuples():
        truth = synth.load_truth(workspace / "truth" / f"{row.scan_id}.npz")
        target = truth["canonical_verts"].astype(np.float64)
        points = scan_io.read_points(workspace / row.path)
        scan = skinning.unpose_points(points, target, truth["pose"], template.weights, template.joint_regressor,
                                      template.parents)
        out.append((row.scan_id, reconstruct(space, project(space, target)), scan, target))
        if limit is not None and len(out) >= limit:
            break
    return out


def pca_of(workspace: Path, k: int = 11):
    import pandas as pd

    scans = pd.read_parquet(workspace / "tables" / "scans.parquet")
    ids = sorted(scans[scans.split == "registered_pca"].scan_id)
    verts = np.stack([synth.load_truth(workspace / "truth" / f"{s}.npz")["canonical_verts"] for s in ids])
    return fit_shape_space(verts.astype(np.float64), k=k)


def timing(system, config, pairs, n_steps: int = 30):
    """(median s per training step, median s per scan for prepare_sample, for network + solve)."""
    train = [njf_inputs.prepare_sample(system, x0, scan, target, config=config) for x0, scan, target in pairs[:2]]
    epochs = max(1, n_steps // len(train))
    _, history = njf.train_njf(system, train, dataclasses.replace(config, epochs=epochs), progress=False)
    model = njf_network.seeded_model(config, njf_inputs.topology_digest(system))  # untrained: same cost as a trained one
    prep, net = [], []
    for x0, scan, _ in pairs:
        t0 = time.perf_counter()
        sample = njf_inputs.prepare_sample(system, x0, scan, config=config)
        t1 = time.perf_counter()
        njf.predict(model, system, [sample])
        prep.append(t1 - t0)
        net.append(time.perf_counter() - t1)
    return history["seconds_per_step"], statistics.median(prep), statistics.median(net)


def accuracy(system, config, train_pairs, eval_pairs, label: str):
    t0 = time.perf_counter()
    train = [njf_inputs.prepare_sample(system, x0, scan, target, config=config) for _, x0, scan, target in train_pairs]
    prep_s = time.perf_counter() - t0
    model, history = njf.train_njf(system, train, config, progress=sys.stderr.isatty())
    evals = [njf_inputs.prepare_sample(system, x0, scan, config=config) for _, x0, scan, _ in eval_pairs]
    preds = njf.predict(model, system, evals)
    v2v_x0 = float(np.mean([v2v_cm(x0, target) for _, x0, _, target in eval_pairs]))
    v2v_njf = float(np.mean([v2v_cm(p, target) for p, (_, _, _, target) in zip(preds, eval_pairs)]))
    v2v_train = float(np.mean([v2v_cm(p, t) for p, (_, _, _, t) in
                               zip(njf.predict(model, system, train), train_pairs)]))
    print(f"  [{label}] {len(train)} pairs ({history['n_train']} trained on, {history['n_validation']} held out) x "
          f"{config.epochs} epochs: prepare {prep_s:.1f} s, train {history['seconds']:.1f} s "
          f"({history['seconds_per_step']:.3f} s/step), kept epoch {history['best_epoch']}, final loss "
          f"{history['loss'][-1]:.4g}")
    if history["validation_loss"]:
        every = max(1, len(history["validation_loss"]) // 12)
        print(f"  [{label}] validation loss every {every} epochs: "
              + " ".join(f"{v:.2f}" for v in history["validation_loss"][::every]))
    print(f"  [{label}] eval v2v (cm, {len(eval_pairs)} scans): X0 {v2v_x0:.3f} -> X' {v2v_njf:.3f} "
          f"({100 * (v2v_x0 - v2v_njf) / v2v_x0:.1f} % lower); train pairs X' {v2v_train:.3f}")
    return v2v_x0, v2v_njf, history, prep_s / len(train)


def real_loop(workspace: Path, template, system, config, eval_limit: int | None) -> None:
    """Section 3 of the module doc: the round's path (g, un-posed scan, NJF, evaluation)."""
    import pandas as pd

    from bliss_core import tables
    from bliss_core.config import BlissConfig
    from bliss_core.deformers import NJFDeformer
    from bliss_core.fit import FitModel
    from bliss_core.models import RoundModel
    from bliss_core.register import deform_pair, evaluate_registration, register_points
    from bliss_core.selection import pair_usable
    from bliss_core.workspace import Workspace, load_scan

    ws = Workspace.open(workspace)
    cfg = BlissConfig(njf=config)
    scans = pd.read_parquet(ws.table_path("scans"))
    regs = pd.read_parquet(ws.table_path("registrations"))
    manual = regs[regs.source == "manual"].set_index("scan_id")
    ids = lambda split: sorted(scans[(scans.split == split) & (scans.status == "ok")].scan_id)  # noqa: E731
    space = fit_shape_space(tables.stack_verts(manual.loc[ids("registered_pca"), "verts"]).astype(np.float64),
                            k=cfg.k)
    fit_model = FitModel(template, space, cfg.fit)
    t0 = time.perf_counter()
    samples, skipped = [], []
    for scan_id in ids("registered_deform"):
        x0, canonical, fit = deform_pair(fit_model, load_scan(ws, scan_id).points)
        if not pair_usable(fit.fit_chamfer_mm, cfg.fit.max_fit_chamfer_mm):
            skipped.append(f"{scan_id} ({fit.fit_chamfer_mm:.0f} mm)")
            continue
        target = tables.list_to_verts(manual.loc[scan_id, "verts"])
        samples.append(njf_inputs.prepare_sample(system, x0, canonical, target, pose=fit.pose, space=space,
                                                 config=config))
    prep_s = time.perf_counter() - t0
    model, history = njf.train_njf(system, samples, config, progress=sys.stderr.isatty())
    print(f"real loop: {len(samples)} pairs from g(S) in {prep_s:.0f} s (left out, fit failed: {skipped or 'none'}); "
          f"train {history['seconds']:.0f} s ({history['seconds_per_step']:.3f} s/step, {history['steps']} steps), "
          f"kept epoch {history['best_epoch']} of {config.epochs}")
    if history["validation_loss"]:
        print(f"  validation loss: before {history['initial_validation_loss']:.2f}, best "
              f"{min(history['validation_loss']):.2f}")
    if "x0_rmse_cm" in history:
        weight = history["correction_ridge_weight"]
        print(f"  pose correction: ridge weight {'none' if weight is None else f'{weight:g}'}; RMS vertex error "
              f"over the pairs {history['x0_rmse_cm']:.2f} cm for X0, {history['correction_loo_rmse_cm']:.2f} cm "
              "with the leave-one-out correction")
    # the network's own output: no final fit after it
    round_model = RoundModel(template, fit_model, NJFDeformer(system, model, None, space), None, cfg,
                             "bm_njf-real")
    rows, njf_s = [], []
    for scan_id in ids("eval")[:eval_limit]:
        scan = load_scan(ws, scan_id)
        reg = register_points(round_model, scan.points)
        rows.append(evaluate_registration(template, reg, scan, synth.load_truth(ws.truth_dir / f"{scan_id}.npz")))
        njf_s.append(reg.seconds_deform)
    pca, deformed = (np.array([r[k] for r in rows]) for k in ("v2v_pca_cm", "v2v_cm"))
    print(f"  eval v2v (cm, {len(rows)} scans): PCA only median {np.median(pca):.3f} mean {pca.mean():.3f}; "
          f"PCA + NJF median {np.median(deformed):.3f} mean {deformed.mean():.3f} "
          f"({100 * (pca.mean() - deformed.mean()) / pca.mean():+.1f} % lower mean); NJF better on "
          f"{int((deformed < pca).sum())} of {len(rows)}; NJF step of register_points {statistics.median(njf_s):.3f} s "
          "(median, un-posing included)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--template", type=Path, default=DEFAULT_TEMPLATE)
    parser.add_argument("--workspace", type=Path, default=DEFAULT_WORKSPACE)
    parser.add_argument("--epochs", type=int, default=njf_config.NJFConfig().epochs)
    parser.add_argument("--paper-scale", action="store_true",
                        help=f"train on {PAPER_PAIRS} unregistered scans (stand-in for |R_DEFORM| = 100)")
    parser.add_argument("--long", type=float, default=0.0, help="also train this many times the epochs")
    parser.add_argument("--timing-only", action="store_true")
    parser.add_argument("--real", action="store_true", help="pairs from g(S) and evaluation as in a round")
    parser.add_argument("--eval-limit", type=int, default=None, help="--real: at most this many eval scans")
    args = parser.parse_args()
    torch.set_num_threads(1)
    config = njf_config.NJFConfig(epochs=args.epochs, threads=1, device="cpu")

    template = load_template(args.template)
    system = po.poisson_system(template.verts, template.faces)
    print(machine(), f"; torch {torch.__version__} ({torch.get_num_threads()} thread)")
    print(f"mesh: {args.template.parent.name}, V = {system.n_verts}, F = {system.n_faces}; {config}")

    have_data = (args.workspace / "tables" / "scans.parquet").is_file()
    if args.real:
        if not have_data:
            raise SystemExit(f"--real needs a workspace with scans and registrations; {args.workspace} has none.")
        real_loop(args.workspace, template, system, config, args.eval_limit)
        return
    if have_data:
        space = pca_of(args.workspace)
        eval_pairs = stand_in_pairs(args.workspace, template, space, "eval")
        timing_pairs = [(x0, scan, target) for _, x0, scan, target in eval_pairs]
    else:  # no workspace: time on synthetic pairs of the same sizes
        timing_pairs = []
        for i in range(5):
            target = deformed(template.verts, i)
            timing_pairs.append((0.5 * (template.verts + target), surface_points(target, template.faces,
                                                                                  100_000, i), target))
    step_s, prep_s, net_s = timing(system, config, timing_pairs)
    infer_s = prep_s + net_s
    print(f"training step: {step_s:.3f} s (median; target {TARGET_STEP_S} s)  "
          f"{'meets' if step_s <= TARGET_STEP_S else 'MISSES'}")
    print(f"inference per scan: {infer_s:.3f} s = prepare_sample {prep_s:.3f} + network and solve {net_s:.3f} "
          f"(median; target {TARGET_INFER_S} s)  {'meets' if infer_s <= TARGET_INFER_S else 'MISSES'}")
    estimate = PAPER_PAIRS * (config.epochs * step_s + prep_s)
    print(f"estimate, {PAPER_PAIRS}-pair retrain at {config.epochs} epochs: {estimate:.0f} s "
          f"(budget {BUDGET_S:.0f} s)  {'fits' if estimate <= BUDGET_S else 'DOES NOT FIT'}")
    if args.timing_only or not have_data:
        return

    split = "unregistered" if args.paper_scale else "registered_deform"
    train_pairs = stand_in_pairs(args.workspace, template, space, split, PAPER_PAIRS if args.paper_scale else None)
    print(f"accuracy: train on {split} ({len(train_pairs)} pairs), evaluate on eval ({len(eval_pairs)} scans)")
    _, short, hist, _ = accuracy(system, config, train_pairs, eval_pairs, "default")
    print(f"  measured retrain time ({len(train_pairs)} pairs): {hist['seconds']:.0f} s; scaled to "
          f"{PAPER_PAIRS} pairs: {hist['seconds'] * PAPER_PAIRS / len(train_pairs):.0f} s (budget {BUDGET_S:.0f} s)")
    if args.long > 0:
        long_config = dataclasses.replace(config, epochs=int(round(args.long * config.epochs)))
        _, long, _, _ = accuracy(system, long_config, train_pairs, eval_pairs, f"long x{args.long:g}")
        print(f"  default vs long: v2v {short:.3f} vs {long:.3f} cm: the default is "
              f"{100 * (short - long) / long:+.1f} % ({'within' if short <= 1.05 * long else 'OUTSIDE'} 5 %)")


if __name__ == "__main__":
    main()
