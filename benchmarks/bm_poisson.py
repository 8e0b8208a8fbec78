"""Benchmark: the Poisson layer of NJF on the default template (6,890 vertices, 13,776 faces), one thread.

Run:  .venv/bin/python benchmarks/bm_poisson.py [--runs 7] [--template PATH]

Prints the machine, then medians (ms) over --runs runs after one warm-up: the mesh checks and operators
(G, M, L, R, frames), the factorization of the pinned Laplacian (CHOLMOD; SuperLU for comparison), the whole
`poisson_system`, one solve with 3 right-hand sides, and the layer's forward + backward (solve_vertices, a
linear loss, .backward()) for one mesh and a batch of 4. Target (issue): forward + backward <= 20 ms.
OMP/OpenBLAS threads are set to 1 before any import and torch.set_num_threads(1).
"""

from __future__ import annotations

import os
import sys

os.environ["OMP_NUM_THREADS"] = "1"  # before numpy / scipy / CHOLMOD load their runtimes
os.environ["OPENBLAS_NUM_THREADS"] = "1"
os.environ["MKL_NUM_THREADS"] = "1"

import argparse  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import scipy  # noqa: E402
import scipy.sparse as sp  # noqa: E402
import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # repo root: reuse the tests' input builders

from benchmarks.common import machine  # noqa: E402
from bliss_core import poisson as po  # noqa: E402
from bliss_core.template import load_template  # noqa: E402
from tests.core.test_poisson import random_jacobians  # noqa: E402

DEFAULT_TEMPLATE = Path(__file__).resolve().parents[1] / "data" / "templates" / "anny-7k" / "template.npz"
TARGET_MS = 20.0


def libraries() -> str:
    return (f"numpy {np.__version__}; scipy {scipy.__version__}; torch {torch.__version__} "
            f"({torch.get_num_threads()} thread); cholespy {getattr(po.cholespy, '__version__', 'unavailable')}")


def timed(fn, runs: int):
    """(median wall ms, last result) over `runs` runs after one warm-up run."""
    result = fn()
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        result = fn()
        times.append(1e3 * (time.perf_counter() - t0))
    return statistics.median(times), result


def operators(verts, faces):
    """The part of poisson_system before the factorization: checks, G, M, L, R, frames, components."""
    verts, faces = po._check_mesh(verts, faces)
    po.connected_components(faces, len(verts))
    areas, normals = po.face_areas_normals(verts, faces)
    G = po.gradient_operator(po.hat_gradients(verts, faces), faces, len(verts))
    mass = np.repeat(areas, 3)
    R = sp.csr_matrix(G.T.multiply(mass[None, :]))
    po.tangent_frames(normals, verts, faces)
    return sp.csr_matrix(R @ G)


def forward_backward(system, P, W):
    P = P.detach().requires_grad_(True)
    (po.solve_vertices(system, P) * W).sum().backward()
    return P.grad


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=7)
    parser.add_argument("--template", type=Path, default=DEFAULT_TEMPLATE)
    args = parser.parse_args()
    torch.set_num_threads(1)

    template = load_template(args.template)
    verts, faces = template.verts, template.faces
    print(machine(libraries()))
    print(f"mesh: {args.template.parent.name}, V = {len(verts)}, F = {len(faces)}; median of {args.runs} runs (ms)")

    rows = []
    ms, L = timed(lambda: operators(verts, faces), args.runs)
    rows.append(("checks + operators G, M, L, R, frames", ms))
    Lff = sp.csr_matrix(L[1:][:, 1:])
    ms, _ = timed(lambda: po.factorize(Lff, "cholmod"), args.runs)
    rows.append(("factorize pinned L, CHOLMOD (cholespy)", ms))
    ms, _ = timed(lambda: po.factorize(Lff, "splu"), args.runs)
    rows.append(("factorize pinned L, SuperLU COLAMD (fallback)", ms))
    ms, system = timed(lambda: po.poisson_system(verts, faces), args.runs)
    rows.append(("poisson_system (all of the above, CHOLMOD)", ms))

    rhs = np.random.default_rng(0).standard_normal((len(system.free), 3))
    ms, _ = timed(lambda: system.factor.solve(rhs), args.runs)
    rows.append(("one solve, 3 right-hand sides, CHOLMOD", ms))

    W = torch.randn(system.n_verts, 3)
    P1 = torch.tensor(random_jacobians(system, scale=0.05), dtype=torch.float32)
    ms_fb, grad = timed(lambda: forward_backward(system, P1, W), args.runs)
    rows.append(("layer forward + backward, 1 mesh, float32", ms_fb))
    ms, _ = timed(lambda: po.solve_vertices(system, P1), args.runs)
    rows.append(("layer forward only, 1 mesh, float32", ms))
    P4 = torch.tensor(random_jacobians(system, batch=(4,), scale=0.05), dtype=torch.float32)
    ms, _ = timed(lambda: forward_backward(system, P4, W), args.runs)
    rows.append(("layer forward + backward, batch of 4, float32", ms))

    width = max(len(name) for name, _ in rows)
    for name, ms in rows:
        print(f"  {name:<{width}}  {ms:8.2f}")
    assert torch.isfinite(grad).all()
    verdict = "meets" if ms_fb <= TARGET_MS else "MISSES"
    print(f"forward + backward {ms_fb:.2f} ms {verdict} the {TARGET_MS:.0f} ms target "
          f"({TARGET_MS / ms_fb:.1f}x headroom)")


if __name__ == "__main__":
    main()
