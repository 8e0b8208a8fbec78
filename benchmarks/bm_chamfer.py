"""Benchmark: two-sided Chamfer (6,900 model vertices vs 100,000 scan points, one thread) and PCA rebuilds.

Run:  .venv/bin/python benchmarks/bm_chamfer.py [--runs 7] [--skip-pca]

Prints the machine, then per-method medians (ms) over --runs runs after one warm-up, the Chamfer value each
method computed (they must agree), the CPU/wall ratio (about 1.0 confirms one thread), and ours / fastest
library. Every library does the whole two-sided job from numpy arrays (tree builds included) unless the row
says otherwise. The Chamfer rows run on one thread: OMP_NUM_THREADS=1 is set before any import (pykdtree and
open3d read it at load), scipy gets workers=1, ours gets threads=1. The PCA rows use every core (BLAS).
"""

from __future__ import annotations

import os
import sys

_NPROC = os.cpu_count() or 1
os.environ["OMP_NUM_THREADS"] = "1"  # before numpy / pykdtree / open3d load their runtimes
os.environ.setdefault("OPENBLAS_NUM_THREADS", str(_NPROC))  # OpenBLAS would otherwise follow OMP_NUM_THREADS

import argparse  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # repo root: reuse the tests' input builders

from benchmarks.common import machine  # noqa: E402
from bliss_core.chamfer import ScanIndex, _morton_order, chamfer  # noqa: E402
from bliss_core.shape_space import fit_shape_space  # noqa: E402
from tests.core.test_chamfer import model_and_scan  # noqa: E402
from tests.core.test_shape_space import body_registrations  # noqa: E402

N_VERTS, N_POINTS = 6900, 100_000


def libraries() -> str:
    from importlib.metadata import version

    import scipy

    try:
        import open3d

        o3d_version = open3d.__version__
    except Exception:  # pragma: no cover - open3d needs libusb-1.0
        o3d_version = "unavailable"
    return (f"numpy {np.__version__}; scipy {scipy.__version__}; pykdtree {version('pykdtree')}; "
            f"open3d {o3d_version}")


def timed(fn, runs: int, warmup: bool = True):
    """(median wall ms, median cpu/wall, last result) over `runs` runs (after one warm-up run)."""
    if warmup:
        fn()
    walls, ratios, out = [], [], None
    for _ in range(runs):
        c0, t0 = time.process_time(), time.perf_counter()
        out = fn()
        wall = time.perf_counter() - t0
        walls.append(wall * 1e3)
        ratios.append((time.process_time() - c0) / wall)
    return statistics.median(walls), statistics.median(ratios), out


def two_sided_mm(d_model_to_scan, d_scan_to_model) -> float:
    return 0.5 * (float(np.mean(d_model_to_scan)) + float(np.mean(d_scan_to_model))) * 1e3


def chamfer_rows(verts: np.ndarray, scan: np.ndarray, runs: int):
    from pykdtree.kdtree import KDTree
    from scipy.spatial import cKDTree

    rows = {}  # name -> (ms, cpu/wall, chamfer_mm, is_library)
    index = ScanIndex(scan)

    def ours_incl():
        return chamfer(verts, ScanIndex(scan), threads=1).chamfer_mm

    def ours_excl():
        return chamfer(verts, index, threads=1).chamfer_mm

    def pykdtree_raw():
        d1, _ = KDTree(scan).query(verts)
        d2, _ = KDTree(verts).query(scan)
        return two_sided_mm(d1, d2)

    scan_tree = KDTree(scan)

    def pykdtree_prebuilt():
        d1, _ = scan_tree.query(verts)
        d2, _ = KDTree(verts).query(scan)
        return two_sided_mm(d1, d2)

    scan_z = np.ascontiguousarray(scan[_morton_order(scan)])

    def pykdtree_zorder():
        d1, _ = KDTree(scan_z).query(verts)
        d2, _ = KDTree(verts).query(scan_z)
        return two_sided_mm(d1, d2)

    def scipy_ckdtree():
        d1, _ = cKDTree(scan).query(verts, workers=1)
        d2, _ = cKDTree(verts).query(scan, workers=1)
        return two_sided_mm(d1, d2)

    methods = [
        ("ours chamfer, index build included", ours_incl, False),
        ("ours chamfer, index prebuilt", ours_excl, False),
        ("pykdtree raw", pykdtree_raw, True),
        ("pykdtree raw, scan tree prebuilt", pykdtree_prebuilt, False),
        ("pykdtree raw, scan given in Z-order", pykdtree_zorder, False),
        ("scipy cKDTree(workers=1)", scipy_ckdtree, True),
    ]
    try:
        import open3d as o3d

        def open3d_pcd():
            pv = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(verts))
            ps = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scan))
            return two_sided_mm(np.asarray(pv.compute_point_cloud_distance(ps)),
                                np.asarray(ps.compute_point_cloud_distance(pv)))

        methods.append(("open3d compute_point_cloud_distance", open3d_pcd, True))
    except Exception as exc:  # pragma: no cover
        print(f"open3d unavailable ({exc}); skipped")
    for name, fn, is_lib in methods:
        ms, ratio, value = timed(fn, runs)
        rows[name] = (ms, ratio, value, is_lib)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=7, help="timed runs per method (median reported)")
    ap.add_argument("--pca-runs", type=int, default=3, help="timed runs per PCA size")
    ap.add_argument("--skip-pca", action="store_true", help="only the Chamfer part")
    args = ap.parse_args(argv)

    print(f"# bm_chamfer  {time.strftime('%Y-%m-%d %H:%M:%S')}")
    print(f"# {machine(libraries())}  (other work on the machine inflates times)")
    verts, scan = model_and_scan(N_VERTS, N_POINTS, seed=0)
    print(f"\n## two-sided Chamfer, {N_VERTS:,} model vertices vs {N_POINTS:,} scan points (body-sized, "
          f"shuffled), 1 thread, median of {args.runs} (ms)")
    rows = chamfer_rows(verts, scan, args.runs)
    width = max(len(k) for k in rows)
    print(f"{'method':<{width}}  {'ms':>8}  {'cpu/wall':>8}  {'chamfer_mm':>12}")
    for name, (ms, ratio, value, _) in rows.items():
        print(f"{name:<{width}}  {ms:8.2f}  {ratio:8.2f}  {value:12.6f}")
    libs = {k: v for k, v in rows.items() if v[3]}
    fastest = min(libs, key=lambda k: libs[k][0])
    ours_in = rows["ours chamfer, index build included"][0]
    ours_ex = rows["ours chamfer, index prebuilt"][0]
    print(f"fastest library (whole job): {fastest} {libs[fastest][0]:.2f} ms")
    print(f"ratio ours (build included) / fastest library: {ours_in / libs[fastest][0]:.3f}  (target <= 1.2)")
    print(f"ratio ours (index prebuilt) / pykdtree raw with scan tree prebuilt: "
          f"{ours_ex / rows['pykdtree raw, scan tree prebuilt'][0]:.3f}")
    values = np.array([v[2] for v in rows.values()])
    print("cpu/wall > 1 means the method used more than one core despite OMP_NUM_THREADS=1.")
    print(f"max relative spread of the Chamfer values across methods: "
          f"{(values.max() - values.min()) / values.mean():.2e}")

    if not args.skip_pca:
        print(f"\n## fit_shape_space(k=11), {N_VERTS:,} vertices, float32 input, "
              f"BLAS threads {os.environ['OPENBLAS_NUM_THREADS']}, median of {args.pca_runs} (s)")
        for n in (100, 4000):
            data = body_registrations(n, N_VERTS, rank=60, seed=n, dtype=np.float32)
            ms, ratio, space = timed(lambda: fit_shape_space(data, k=11), args.pca_runs, warmup=False)
            print(f"N = {n:>5}: {ms / 1e3:7.3f} s  (cpu/wall {ratio:.2f}; explained "
                  f"{space.explained_variance_ratio.sum():.3f})")
            del data
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
