"""The per-pair widened spaces of a round's calibration: one SVD per pair against `shape_space.Widening`.

    .venv/bin/python -m benchmarks.bm_widening [--collection data/benchmark-paper] [--deform 100 500] [--pairs 5]

Learning the calibration registers each R_DEFORM pair in the round's space widened by the other R_DEFORM
registrations (`calibration.cross_fitted_registrations`). Done as the definition says, that is one SVD of the
(N - 1, D) residuals per pair; `Widening` computes the residuals' Gram matrix once and drops the pair's row and
column. Bodies: the collection's true canonical bodies (a synthesized collection, `bliss synth`), the space
from 100 others (k = 11), 32 added components (`FinalFitConfig.residual_components`). Prints the median
seconds per pair of each way, their ratio, and how far the two spaces differ.
"""

import argparse
import time
from pathlib import Path

import numpy as np

from benchmarks.common import PROJECT, machine, median


def _svd_widening(space, verts, k):
    """Reference: the widened space's added stddevs by a full SVD of the residuals (what Widening replaces)."""
    from bliss_core.shape_space import project, reconstruct

    residuals = (verts - reconstruct(space, project(space, verts))).reshape(len(verts), -1)
    _, sing, comps = np.linalg.svd(residuals, full_matrices=False)
    return sing[:k] / np.sqrt(len(verts)), comps[:k]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--collection", type=Path, default=PROJECT / "data" / "benchmark-paper")
    p.add_argument("--deform", type=int, nargs="+", default=[100, 500], help="sizes of R_DEFORM to time")
    p.add_argument("--pairs", type=int, default=5, help="pairs timed per size")
    p.add_argument("--k", type=int, default=32, help="components added")
    args = p.parse_args()
    print("# machine:", machine())
    from bliss_core.shape_space import Widening, fit_shape_space
    from bliss_core.synth import load_truth

    paths = sorted((args.collection / "truth").glob("*.npz"))
    need = 100 + max(args.deform)
    if len(paths) < need:
        raise SystemExit(f"{args.collection} has {len(paths)} true bodies; this benchmark needs {need} "
                         f"(synthesize the paper preset: bliss synth data/benchmark-paper --preset paper)")
    bodies = np.array([load_truth(q)["canonical_verts"] for q in paths[:need]], np.float64)
    space = fit_shape_space(bodies[:100], k=11)
    print(f"# {bodies.shape[1]} vertices; space from 100 bodies, k = 11; {args.k} components added")
    for n in args.deform:
        deform = bodies[100:100 + n]
        t = time.perf_counter()
        widening = Widening(space, deform, args.k)
        setup = time.perf_counter() - t
        svd_s, fast_s, dev = [], [], 0.0
        for i in np.linspace(0, n - 1, args.pairs).astype(int):
            t = time.perf_counter()
            stddev, comps = _svd_widening(space, np.delete(deform, i, axis=0), args.k)
            svd_s.append(time.perf_counter() - t)
            t = time.perf_counter()
            fast = widening.space(without=int(i))
            fast_s.append(time.perf_counter() - t)
            added = fast.components[space.n_components:]
            dev = max(dev, float(np.abs(fast.stddev[space.n_components:] / stddev - 1).max()),
                      float(np.abs(np.abs((added * comps).sum(1)) - 1).max()))
        print(f"R_DEFORM {n}: SVD per pair median {median(svd_s):.3f} s, Widening per pair median "
              f"{median(fast_s):.3f} s (+ {setup:.2f} s once for the Gram matrix), ratio "
              f"{median(svd_s) / median(fast_s):.1f}x; a round of {n} pairs: {n * median(svd_s):.0f} s -> "
              f"{setup + n * median(fast_s):.0f} s; largest relative difference {dev:.1e}")


if __name__ == "__main__":
    main()
