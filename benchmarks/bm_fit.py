"""Projection g(S) on a synthetic workspace: accuracy and speed, one thread.

    .venv/bin/python -m benchmarks.bm_fit [WORKSPACE] [--scans N] [--baselines] [--set NAME=VALUE ...]

PCA (k=11) from the `registered_pca` split's ground truth, projection of the `eval` split: canonical v2v of
X0 (the paper's "PCA only"), posed v2v, fit Chamfer, seconds per scan (medians and 90th percentiles), and
the PCA floor (orthogonal projection of the true canonical body). With --baselines, the paper's two non-rigid
baselines (small-displacement and edge-preserving offsets) run from each fit, with their v2v and seconds.
"""

import argparse
import ast
import dataclasses
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from benchmarks.common import PROJECT, machine  # noqa: E402
from bliss_core import tables  # noqa: E402
from bliss_core.baselines import NonRigidConfig, register_nonrigid  # noqa: E402
from bliss_core.fit import FitConfig, FitModel, project_scan  # noqa: E402
from bliss_core.metrics import posed_v2v_cm, v2v_cm  # noqa: E402
from bliss_core.shape_space import fit_shape_space, project, reconstruct  # noqa: E402
from bliss_core.synth import load_truth  # noqa: E402
from bliss_core.template import load_template  # noqa: E402
from bliss_core.template_build import template_path  # noqa: E402
from bliss_core.workspace import Workspace, load_scan  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("workspace", nargs="?", default=str(PROJECT / "data" / "demo"))
    p.add_argument("--scans", type=int, default=30)
    p.add_argument("--baselines", action="store_true", help="also run the two non-rigid baselines from each fit")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="override a FitConfig setting (a Python literal), e.g. --set fine_iterations=12")
    args = p.parse_args()
    overrides = {k: ast.literal_eval(v) for k, v in (item.split("=", 1) for item in args.set)}
    print("# machine:", machine(), "; threads: 1")
    template = load_template(template_path(PROJECT / "data"))
    ws = Workspace.open(args.workspace)
    scans = tables.read_table(ws.table_path("scans"), tables.SCANS)
    truth = lambda sid: load_truth(ws.truth_dir / f"{sid}.npz")  # noqa: E731
    train = np.stack([truth(s)["canonical_verts"] for s in scans.scan_id[scans.split == "registered_pca"]])
    space = fit_shape_space(train.astype(np.float64), k=11)
    model = FitModel(template, space, dataclasses.replace(FitConfig(), **overrides))
    if overrides:
        print("# FitConfig overrides:", overrides)
    rows = []
    for sid in list(scans.scan_id[scans.split == "eval"])[: args.scans]:
        scan, gt = load_scan(ws, sid), truth(sid)
        r = project_scan(model, scan.points)
        rows.append(dict(
            v2v=v2v_cm(r.x0, gt["canonical_verts"]), posed=posed_v2v_cm(r.posed, scan, gt["posed_verts"]),
            floor=v2v_cm(reconstruct(space, project(space, gt["canonical_verts"].astype(np.float64))),
                         gt["canonical_verts"]),
            chamfer=r.fit_chamfer_mm, seconds=r.seconds, converged=r.converged))
        if args.baselines:
            for kind in ("displacement", "edge"):
                b = register_nonrigid(template, r.x0, r.pose, scan.points, NonRigidConfig(kind=kind, threads=1))
                rows[-1][f"{kind}_v2v"] = v2v_cm(b.canonical, gt["canonical_verts"])
                rows[-1][f"{kind}_seconds"] = b.seconds
    print(f"# PCA from {len(train)} registered_pca truths (k=11), {len(rows)} eval scans of {args.workspace}")
    print(f"{'figure':34s} {'median':>8s} {'p90':>8s} {'max':>8s}")
    for key, label in (("v2v", "canonical v2v of X0 (cm)"), ("posed", "posed v2v (cm)"),
                       ("floor", "PCA floor: projected truth (cm)"), ("chamfer", "fit Chamfer (mm)"),
                       ("seconds", "seconds per scan (1 thread)"),
                       *((("displacement_v2v", "BASELINE 1 (displacement) v2v (cm)"),
                          ("displacement_seconds", "BASELINE 1 seconds per scan"),
                          ("edge_v2v", "BASELINE 2 (edge) v2v (cm)"), ("edge_seconds", "BASELINE 2 seconds per scan"))
                         if args.baselines else ())):
        v = np.array([r[key] for r in rows])
        print(f"{label:34s} {np.median(v):8.3f} {np.percentile(v, 90):8.3f} {v.max():8.3f}")
    print(f"converged (flagged good): {sum(r['converged'] for r in rows)}/{len(rows)}")


if __name__ == "__main__":
    main()
