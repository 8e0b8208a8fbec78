"""Two-sided Chamfer distance between a model vertex set and a scan (metres in, millimetres out).

The scan is indexed once (`ScanIndex`: a pykdtree KD-tree over the scan points) and queried many times
(inside a fit, thousands of times). One call of `chamfer` then does:

1. model -> scan: each model vertex queries the static scan tree (V queries).
2. scan -> model: a small tree is built on the model vertices (cheap: V ~ 7k) and every scan point
   queries it (P queries). The scan points are stored in a space-filling-curve (Morton) order, computed
   once at index build, so consecutive queries touch the same tree nodes (faster than raw scan order:
   docs/BENCHMARKS.md, `benchmarks/bm_chamfer.py`). Per-point results are returned in the caller's original
   scan order.
3. chamfer = mean of the two directed means; the scan -> model mean can be trimmed (`trim_fraction`) to
   ignore the farthest scan points, which tolerates outliers (stray points, clutter, a scanner floor).

Threads: pykdtree parallelises queries with OpenMP and reads OMP_NUM_THREADS only once, when its
OpenMP runtime loads (setting the variable later has no effect; threadpoolctl is not a dependency). Pass
`threads=` (or use `kdtree_threads(n)`) to set the count for the calling thread for the duration of the
call; `None` keeps the runtime's setting (OMP_NUM_THREADS at start-up, else all cores). Inside a worker
that already runs one scan per core, use `threads=1`.

`chamfer_naive` is the slow, obviously-correct twin (chunked brute force), used as the test oracle.

Dimension letters: V model vertices, P scan points.
"""

from __future__ import annotations

import contextlib
import ctypes
import glob
import os
import threading
import warnings
from dataclasses import dataclass

import numpy as np
from pykdtree.kdtree import KDTree

from bliss_core.errors import ConfigError, ScanError

__all__ = [
    "ChamferResult",
    "ScanIndex",
    "chamfer",
    "chamfer_naive",
    "kdtree_threads",
]

_M_TO_MM = 1000.0


# ----------------------------------------------------------------------------------------------------
# Input checks (done once, at the public entry points)


def as_points(points, name: str, *, error=ConfigError, min_count: int = 1) -> np.ndarray:
    """Return `points` as a C-contiguous float64 (N, 3) array, or raise a readable error.

    Rejects: non-numeric input, a shape other than (N, 3), fewer than `min_count` rows, NaN or inf.
    `error` is the exception class to raise (`ConfigError` for arguments, `ScanError` for scans).
    Never modifies the input.
    """

    def fail(msg: str, reason: str):
        if error is ScanError:
            raise ScanError(msg, reason=reason)
        raise error(msg)

    try:
        arr = np.asarray(points)
    except Exception as exc:  # e.g. ragged lists
        fail(f"{name} must be an array of shape (N, 3); could not convert it: {exc}", "bad_shape")
    if arr.dtype == object or not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        fail(f"{name} must hold real numbers, got dtype {arr.dtype}; pass a float array of shape (N, 3).",
             "bad_dtype")
    if arr.ndim != 2 or arr.shape[1] != 3:
        fail(f"{name} must have shape (N, 3) (x, y, z in metres), got shape {arr.shape}; "
             "reshape it, e.g. points.reshape(-1, 3).", "bad_shape")
    if arr.shape[0] < min_count:
        fail(f"{name} is empty (0 points); at least {min_count} point(s) are needed." if arr.shape[0] == 0
             else f"{name} has {arr.shape[0]} points; at least {min_count} are needed.", "empty")
    arr = np.ascontiguousarray(arr, dtype=np.float64)
    if not np.isfinite(arr).all():
        bad = int((~np.isfinite(arr).all(axis=1)).sum())
        fail(f"{name} has {bad} row(s) with NaN or infinite coordinates; drop or repair them first "
             "(e.g. points[np.isfinite(points).all(axis=1)]).", "non_finite")
    return arr


def _check_trim(trim_fraction) -> float:
    try:
        f = float(trim_fraction)
    except (TypeError, ValueError):
        raise ConfigError(f"trim_fraction must be a number in [0, 1), got {trim_fraction!r}.") from None
    if not (0.0 <= f < 1.0):
        raise ConfigError(f"trim_fraction must be in [0, 1) (the share of farthest scan points to ignore), "
                          f"got {f}.")
    return f


def _check_threads(threads):
    if threads is None:
        return None
    if isinstance(threads, bool) or not isinstance(threads, (int, np.integer)) or threads < 1:
        raise ConfigError(f"threads must be a positive integer or None (runtime default), got {threads!r}.")
    return int(threads)


# ----------------------------------------------------------------------------------------------------
# OpenMP thread control for pykdtree


_omp_lock = threading.Lock()
_omp_state: dict = {}


def pykdtree_openmp():
    """The ctypes handle of the OpenMP runtime pykdtree is linked against, or None if not found."""
    with _omp_lock:
        if "lib" in _omp_state:
            return _omp_state["lib"]
        import pykdtree.kdtree as _kd  # noqa: F401  (make sure its runtime is loaded)

        candidates = []
        pkg_dir = os.path.dirname(os.path.dirname(os.path.abspath(_kd.__file__)))
        candidates += sorted(glob.glob(os.path.join(pkg_dir, "pykdtree.libs", "libgomp*")))
        candidates += sorted(glob.glob(os.path.join(pkg_dir, "pykdtree", ".dylibs", "libomp*")))
        try:  # a system runtime already mapped into the process (e.g. a distro build of pykdtree)
            with open("/proc/self/maps") as fh:
                mapped = {line.split()[-1] for line in fh if "libgomp" in line or "libomp" in line}
            candidates += sorted(mapped)
        except OSError:
            pass
        lib = None
        for path in candidates:
            try:
                cand = ctypes.CDLL(path)
                cand.omp_get_max_threads.restype = ctypes.c_int
                cand.omp_set_num_threads.argtypes = [ctypes.c_int]
                lib = cand
                break
            except (OSError, AttributeError):
                continue
        _omp_state["lib"] = lib
        return lib


@contextlib.contextmanager
def kdtree_threads(threads: int | None):
    """Context manager: run pykdtree queries of the calling thread on `threads` OpenMP threads.

    `None` leaves the current setting. The setting is per calling thread (OpenMP semantics) and is
    restored on exit. If pykdtree's OpenMP runtime cannot be found (a build without OpenMP), a warning
    is issued once and queries run as the build allows.
    """
    threads = _check_threads(threads)
    if threads is None:
        yield
        return
    lib = pykdtree_openmp()
    if lib is None:
        if not _omp_state.get("warned"):
            _omp_state["warned"] = True
            warnings.warn("pykdtree's OpenMP runtime was not found; `threads=` has no effect.",
                          RuntimeWarning, stacklevel=3)
        yield
        return
    old = lib.omp_get_max_threads()
    lib.omp_set_num_threads(threads)
    try:
        yield
    finally:
        lib.omp_set_num_threads(old)


# ----------------------------------------------------------------------------------------------------
# Morton (Z-order) sort: spatially coherent query order


def _spread_bits_16(v: np.ndarray) -> np.ndarray:
    """Insert two zero bits between each of the low 16 bits of v (uint64): b15..b0 -> b15 0 0 ... b0."""
    v = v & np.uint64(0xFFFF)
    for shift, mask in ((16, 0x0000FF0000FF), (8, 0x00F00F00F00F), (4, 0x0C30C30C30C3), (2, 0x249249249249)):
        v = (v | (v << np.uint64(shift))) & np.uint64(mask)
    return v


_SPREAD16 = _spread_bits_16(np.arange(1 << 16, dtype=np.uint64))  # lookup table, 512 KiB


def _morton_order(points: np.ndarray) -> np.ndarray:
    """Permutation (P,) that sorts points along a 3D Z-order curve (16 bits per axis)."""
    lo = points.min(axis=0)
    span = float((points.max(axis=0) - lo).max())
    scale = (2**16 - 1) / span if span > 0 else 0.0
    q = ((points - lo) * scale).astype(np.int64)  # (P, 3) integer cell coordinates in [0, 65535]
    code = _SPREAD16[q[:, 0]] | (_SPREAD16[q[:, 1]] << np.uint64(1)) | (_SPREAD16[q[:, 2]] << np.uint64(2))
    return np.argsort(code)


# ----------------------------------------------------------------------------------------------------
# Public API


class ScanIndex:
    """A scan's points (P, 3) in metres with a KD-tree over them, built once and queried many times.

    Args:
        points: (P, 3) scan points in metres (float32 or float64; copied, never modified).
        leafsize: pykdtree leaf size (points per leaf; the default suits 7k-100k points, docs/BENCHMARKS.md).

    Raises:
        ScanError: reason "bad_shape", "bad_dtype", "empty" or "non_finite".
    """

    def __init__(self, points, *, leafsize: int = 16):
        pts = as_points(points, "scan points", error=ScanError)
        if isinstance(leafsize, bool) or not isinstance(leafsize, (int, np.integer)) or leafsize < 1:
            raise ConfigError(f"leafsize must be a positive integer, got {leafsize!r}.")
        order = _morton_order(pts)  # (P,) sorted position -> original index
        self._setup(np.ascontiguousarray(pts[order]), order, int(leafsize))

    def _setup(self, points_sorted: np.ndarray, order: np.ndarray, leafsize: int) -> None:
        self._order = order
        self._points_sorted = points_sorted  # (P, 3) in Z-order
        self._points_sorted.setflags(write=False)
        self._leafsize = leafsize
        self._tree = KDTree(self._points_sorted, leafsize=leafsize)

    def __getstate__(self):
        # the pykdtree tree cannot be pickled: ship the sorted points and rebuild it (Dask / process pools)
        return {"points_sorted": self._points_sorted, "order": self._order, "leafsize": self._leafsize}

    def __setstate__(self, state):
        self._setup(np.array(state["points_sorted"]), np.array(state["order"]), int(state["leafsize"]))

    @property
    def points_sorted(self) -> np.ndarray:
        """(P, 3) the scan points in Z-order (read-only), the points `tree` indexes."""
        return self._points_sorted

    @property
    def tree(self) -> KDTree:
        """The KD-tree over `points_sorted`: its query indices are rows of `points_sorted`."""
        return self._tree

    @property
    def n_points(self) -> int:
        """P, the number of scan points."""
        return int(self._order.shape[0])

    @property
    def points(self) -> np.ndarray:
        """(P, 3) the scan points in the caller's original order (a new array)."""
        out = np.empty_like(self._points_sorted)
        out[self._order] = self._points_sorted
        return out

    def __repr__(self) -> str:
        return f"ScanIndex(n_points={self.n_points})"

    def query(self, verts, *, threads: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Nearest scan point of each vertex.

        Args:
            verts: (V, 3) query points in metres.
            threads: OpenMP threads for this query (None: runtime default).
        Returns:
            dist_m: (V,) float64 Euclidean distance in metres to the nearest scan point.
            index: (V,) int64 index of that point in the original scan order.
        """
        v = as_points(verts, "verts")
        threads = _check_threads(threads)
        with kdtree_threads(threads):
            d2, idx = self._tree.query(v, k=1, sqr_dists=True)
        return np.sqrt(d2), self._order[idx.astype(np.int64)]

    def _scan_to_model_sorted(self, v: np.ndarray) -> np.ndarray:
        """(P,) squared distance of each scan point (Z-order) to its nearest model vertex."""
        d2, _ = KDTree(v, leafsize=16).query(self._points_sorted, k=1, sqr_dists=True)
        return d2


@dataclass(frozen=True, eq=False)
class ChamferResult:
    """Two-sided Chamfer distance between model vertices (V) and a scan (P).

    Means are in millimetres; per-point arrays in metres, full (untrimmed), in input order.
    """

    model_to_scan_mm: float
    """Mean over model vertices of the distance to the nearest scan point."""
    scan_to_model_mm: float
    """Mean over scan points of the distance to the nearest model vertex; with `trim_fraction` > 0 the
    farthest floor(trim_fraction * P) scan points are left out of this mean."""
    chamfer_mm: float
    """(model_to_scan_mm + scan_to_model_mm) / 2."""
    model_to_scan_m: np.ndarray
    """(V,) per-vertex distance to the scan, metres."""
    scan_to_model_m: np.ndarray
    """(P,) per-scan-point distance to the model, metres (every point, trimmed ones included)."""
    trim_fraction: float = 0.0
    """The trim fraction used for scan_to_model_mm."""


def _trimmed_mean(d: np.ndarray, trim_fraction: float) -> float:
    """Mean of d without its floor(trim_fraction * n) largest values."""
    n_drop = int(np.floor(trim_fraction * d.shape[0]))
    if n_drop == 0:
        return float(d.mean())
    n_keep = d.shape[0] - n_drop
    return float(np.partition(d, n_keep - 1)[:n_keep].mean())


def chamfer(verts, index: ScanIndex, *, trim_fraction: float = 0.0, threads: int | None = None) -> ChamferResult:
    """Two-sided Chamfer distance between model vertices and an indexed scan.

    Args:
        verts: (V, 3) model vertices in metres (e.g. the posed registration).
        index: the scan, as a `ScanIndex` (build it once per scan).
        trim_fraction: in [0, 1); the share of scan points farthest from the model that the
            scan -> model mean ignores (robust to outliers). 0 uses every point.
        threads: OpenMP threads for the KD-tree queries (None: runtime default).
    Returns:
        ChamferResult (means in mm, per-point distances in m).
    Raises:
        ConfigError: verts not (V, 3), empty or non-finite; trim_fraction outside [0, 1); bad threads.
    """
    if not isinstance(index, ScanIndex):
        raise ConfigError(f"index must be a ScanIndex (build it once per scan with ScanIndex(points)), "
                          f"got {type(index).__name__}.")
    v = as_points(verts, "verts")
    trim = _check_trim(trim_fraction)
    threads = _check_threads(threads)
    with kdtree_threads(threads):
        # 1. model -> scan: V queries of the static scan tree
        m2s_d2, _ = index._tree.query(v, k=1, sqr_dists=True)
        # 2. scan -> model: small tree on the model, P queries in Z-order
        s2m_d2_sorted = index._scan_to_model_sorted(v)
    m2s = np.sqrt(m2s_d2)
    s2m = np.empty_like(s2m_d2_sorted)
    s2m[index._order] = np.sqrt(s2m_d2_sorted)  # back to the caller's scan order
    m2s_mm = float(m2s.mean()) * _M_TO_MM
    s2m_mm = _trimmed_mean(s2m, trim) * _M_TO_MM
    return ChamferResult(
        model_to_scan_mm=m2s_mm,
        scan_to_model_mm=s2m_mm,
        chamfer_mm=0.5 * (m2s_mm + s2m_mm),
        model_to_scan_m=m2s,
        scan_to_model_m=s2m,
        trim_fraction=trim,
    )


def _nearest_naive(a: np.ndarray, b: np.ndarray, chunk_bytes: int = 64 << 20) -> np.ndarray:
    """(len(a),) distance from each row of a to its nearest row of b, by brute force over chunks."""
    rows = max(1, chunk_bytes // (8 * 3 * b.shape[0]))
    out = np.empty(a.shape[0])
    for start in range(0, a.shape[0], rows):
        diff = a[start:start + rows, None, :] - b[None, :, :]  # (chunk, len(b), 3)
        out[start:start + rows] = np.sqrt((diff * diff).sum(axis=-1).min(axis=1))
    return out


def chamfer_naive(verts, points, *, trim_fraction: float = 0.0) -> ChamferResult:
    """Slow, obviously-correct twin of `chamfer` (all pairs, chunked), for tests. Same arguments and result,
    except that `points` is the raw (P, 3) scan array."""
    v = as_points(verts, "verts")
    p = as_points(points, "scan points", error=ScanError)
    trim = _check_trim(trim_fraction)
    m2s = _nearest_naive(v, p)
    s2m = _nearest_naive(p, v)
    n_keep = p.shape[0] - int(np.floor(trim * p.shape[0]))
    m2s_mm = float(np.mean(m2s)) * _M_TO_MM
    s2m_mm = float(np.mean(np.sort(s2m)[:n_keep])) * _M_TO_MM
    return ChamferResult(m2s_mm, s2m_mm, 0.5 * (m2s_mm + s2m_mm), m2s, s2m, trim)
