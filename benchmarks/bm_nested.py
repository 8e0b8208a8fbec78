"""The pose correction's nested check (`pose_correction._nested_mse`): every fold refitted against one hat matrix
a weight (leave-two-out).

    .venv/bin/python -m benchmarks.bm_nested [--sizes 100 300] [--repeats 3]

`fit_pose_correction` (f's pose correction, and the calibration of the registrations) keeps a ridge only where
an outer leave-one-out of the whole procedure, the weight chosen by an inner leave-one-out, beats zero. Done as
the definition says, each of the N folds standardizes its N - 1 pairs, takes their SVD and selects a weight:
O(N^3) a fold. `_nested_mse` standardizes once and reads every fold's inner leave-one-out off one hat matrix a
weight. The problems are shaped like a calibration's: N pairs, N - 1 coordinates, targets of N values (a
target's coordinates in its own row space, as both ways use them) that a ridge partly predicts. Prints the
median seconds of each way, their ratio, and the relative difference of the two MSEs (the per-fold
standardization that the fast way drops).
"""

import argparse
import time

import numpy as np

from benchmarks.common import machine, median


def refitted_nested_mse(F, Y, ridge_weights) -> float:
    """Reference: each fold standardized, decomposed and its weight selected on its own N - 1 pairs."""
    from bliss_core.pose_correction import _Ridge

    errors = []
    for i in range(len(Y)):
        rest = np.arange(len(Y)) != i
        ridge = _Ridge.of(F[rest])
        lam, _ = ridge.select(Y[rest], ridge_weights)
        if lam is None:
            predicted = 0.0
        else:
            z = np.where(np.isfinite(ridge.scale), (F[i] - ridge.mean) / np.where(np.isfinite(ridge.scale),
                                                                               ridge.scale, 1.0), 0.0)
            predicted = (z @ ridge.Vt.T) @ ridge.coefficients(Y[rest], lam) + Y[rest].mean(0)
        errors.append(float(((Y[i] - predicted) ** 2).sum()))
    return float(np.mean(errors))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[100, 300], help="numbers of pairs N")
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args()
    print("# machine:", machine())
    from bliss_core.pose_correction import RIDGE_WEIGHTS, _nested_mse, _Ridge
    from bliss_core.threads import set_compute_threads

    set_compute_threads(1)  # as a round's worker runs it
    print("# one thread (torch and BLAS), as in a round")
    rng = np.random.default_rng(0)
    for n in args.sizes:
        F = rng.standard_normal((n, n - 1)) * rng.uniform(0.1, 10.0, n - 1)
        Y = 0.01 * F @ rng.standard_normal((n - 1, n)) + rng.standard_normal((n, n))
        slow_s, fast_s = [], []
        for _ in range(args.repeats):
            t = time.perf_counter()
            slow = refitted_nested_mse(F, Y, RIDGE_WEIGHTS)
            slow_s.append(time.perf_counter() - t)
            t = time.perf_counter()
            fast = _nested_mse(_Ridge.of(F), Y, RIDGE_WEIGHTS)
            fast_s.append(time.perf_counter() - t)
        zero = float((Y ** 2).sum(1).mean())
        print(f"N {n}: every fold refitted median {median(slow_s):.3f} s, one hat matrix a weight median "
              f"{median(fast_s):.4f} s, ratio {median(slow_s) / median(fast_s):.0f}x; MSE {slow:.4f} and "
              f"{fast:.4f} (relative difference {abs(fast - slow) / slow:.1e}; zero correction {zero:.4f})")


if __name__ == "__main__":
    main()
