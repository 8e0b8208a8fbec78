"""bliss_core.chamfer against its brute-force oracle, plus invariants and input errors."""

import numpy as np
import pytest

from bliss_core import chamfer as ch
from bliss_core.chamfer import ChamferResult, ScanIndex, chamfer, chamfer_naive, kdtree_threads
from bliss_core.errors import ConfigError, ScanError


# ---- input builders (also used by benchmarks/bm_chamfer.py) -------------------------------------------------


def body_like_points(n: int, seed: int = 0) -> np.ndarray:
    """(n, 3) float64 points on a body-sized ellipsoid surface (0.4 x 0.3 x 1.8 m, feet at z = 0), shuffled."""
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((n, 3))
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    return x * np.array([0.2, 0.15, 0.9]) + np.array([0.0, 0.0, 0.9])


def model_and_scan(n_verts: int, n_points: int, seed: int = 0, noise_m: float = 0.003):
    """A model vertex set and a noisy scan of the same surface, in metres."""
    rng = np.random.default_rng(seed + 1000)
    verts = body_like_points(n_verts, seed)
    scan = body_like_points(n_points, seed + 1) + rng.normal(scale=noise_m, size=(n_points, 3))
    return verts, scan


# ---- values against the oracle ------------------------------------------------------------------------------


@pytest.mark.parametrize("n_verts,n_points", [(1, 1), (1, 40), (40, 1), (37, 5), (200, 1000), (700, 3000)])
@pytest.mark.parametrize("trim", [0.0, 0.1, 0.5])
def test_chamfer_matches_naive(n_verts, n_points, trim):
    verts, scan = model_and_scan(n_verts, n_points, seed=n_verts + n_points)
    got = chamfer(verts, ScanIndex(scan), trim_fraction=trim)
    want = chamfer_naive(verts, scan, trim_fraction=trim)
    assert isinstance(got, ChamferResult)
    for field in ("model_to_scan_mm", "scan_to_model_mm", "chamfer_mm"):
        assert getattr(got, field) == pytest.approx(getattr(want, field), rel=1e-6, abs=1e-12), field
    assert got.model_to_scan_m.shape == (n_verts,)
    assert got.scan_to_model_m.shape == (n_points,)
    np.testing.assert_allclose(got.model_to_scan_m, want.model_to_scan_m, rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(got.scan_to_model_m, want.scan_to_model_m, rtol=1e-6, atol=1e-12)
    assert got.chamfer_mm == pytest.approx(0.5 * (got.model_to_scan_mm + got.scan_to_model_mm), rel=1e-12)
    assert got.trim_fraction == trim


def test_mm_units_on_known_offset():
    # every scan point sits exactly 5 mm above one model vertex, and the sets are far apart otherwise
    verts = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    scan = verts + np.array([0.0, 0.0, 0.005])
    res = chamfer(verts, ScanIndex(scan))
    assert res.model_to_scan_mm == pytest.approx(5.0, rel=1e-9)
    assert res.scan_to_model_mm == pytest.approx(5.0, rel=1e-9)
    assert res.chamfer_mm == pytest.approx(5.0, rel=1e-9)


@pytest.mark.parametrize("n", [1, 17, 2500])
def test_query_matches_naive_and_returns_original_indices(n):
    verts, scan = model_and_scan(300, n, seed=n)
    index = ScanIndex(scan)
    dist, idx = index.query(verts)
    want = chamfer_naive(verts, scan).model_to_scan_m
    np.testing.assert_allclose(dist, want, rtol=1e-6, atol=1e-12)
    # the index refers to the caller's scan order
    np.testing.assert_allclose(np.linalg.norm(verts - scan[idx], axis=1), dist, rtol=1e-12, atol=1e-15)
    assert idx.dtype == np.int64 and idx.min() >= 0 and idx.max() < n


# ---- invariants -----------------------------------------------------------------------------------------


@pytest.mark.parametrize("sizes", [(50, 400), (400, 50), (123, 123)])
def test_swapping_roles_is_symmetric(sizes):
    a, b = model_and_scan(*sizes, seed=7)
    ab = chamfer(a, ScanIndex(b))
    ba = chamfer(b, ScanIndex(a))
    assert ab.chamfer_mm == pytest.approx(ba.chamfer_mm, rel=1e-12)
    assert ab.model_to_scan_mm == pytest.approx(ba.scan_to_model_mm, rel=1e-12)
    np.testing.assert_array_equal(ab.model_to_scan_m, ba.scan_to_model_m)
    assert ab.chamfer_mm > 0


def test_identical_sets_give_zero():
    pts = body_like_points(2000, seed=3)
    res = chamfer(pts, ScanIndex(pts))
    assert res.chamfer_mm == 0.0
    assert not res.model_to_scan_m.any() and not res.scan_to_model_m.any()


def test_trimming_ignores_planted_outliers():
    rng = np.random.default_rng(5)
    verts = body_like_points(1500, seed=5)
    clean = body_like_points(4000, seed=6) + rng.normal(scale=0.002, size=(4000, 3))
    outliers = rng.uniform(-1.0, 1.0, size=(80, 3)) + np.array([3.0, 0.0, 0.0])  # >= 2 m off the body
    scan = np.concatenate([clean[:2000], outliers, clean[2000:]])  # outliers in the middle of the array
    n = scan.shape[0]
    clean_only = chamfer(verts, ScanIndex(clean))
    raw = chamfer(verts, ScanIndex(scan))
    trimmed = chamfer(verts, ScanIndex(scan), trim_fraction=80 / n + 1e-9)
    # the outliers dominate the untrimmed mean but are exactly the trimmed points
    assert raw.scan_to_model_mm > 4 * clean_only.scan_to_model_mm
    assert trimmed.scan_to_model_mm == pytest.approx(clean_only.scan_to_model_mm, rel=1e-12)
    # model -> scan is unaffected by far outliers, and the per-point array keeps every point
    assert trimmed.model_to_scan_mm == pytest.approx(clean_only.model_to_scan_mm, rel=1e-12)
    assert trimmed.scan_to_model_m.shape == (n,)
    assert trimmed.scan_to_model_m[2000:2080].min() > 1.0


def test_inputs_not_modified_and_float32_accepted():
    verts, scan = model_and_scan(100, 500, seed=9)
    v32, s32 = verts.astype(np.float32), scan.astype(np.float32)
    v_copy, s_copy = v32.copy(), s32.copy()
    index = ScanIndex(s32)
    res = chamfer(v32, index)
    np.testing.assert_array_equal(v32, v_copy)
    np.testing.assert_array_equal(s32, s_copy)
    np.testing.assert_array_equal(index.points, s32.astype(np.float64))
    assert index.n_points == 500
    want = chamfer_naive(v32.astype(np.float64), s32.astype(np.float64))
    assert res.chamfer_mm == pytest.approx(want.chamfer_mm, rel=1e-6)


def test_index_is_reusable_across_queries():
    _, scan = model_and_scan(10, 3000, seed=11)
    index = ScanIndex(scan)
    for seed in range(3):
        verts = body_like_points(250, seed=100 + seed) * 1.01
        assert chamfer(verts, index).chamfer_mm == pytest.approx(chamfer_naive(verts, scan).chamfer_mm, rel=1e-6)


def test_index_survives_pickling():
    import pickle

    verts, scan = model_and_scan(100, 800, seed=13)
    index = ScanIndex(scan)
    clone = pickle.loads(pickle.dumps(index))
    np.testing.assert_array_equal(clone.points, index.points)
    np.testing.assert_array_equal(chamfer(verts, clone).scan_to_model_m, chamfer(verts, index).scan_to_model_m)


# ---- threads --------------------------------------------------------------------------------------------


def test_thread_count_does_not_change_results():
    verts, scan = model_and_scan(800, 5000, seed=12)
    index = ScanIndex(scan)
    one = chamfer(verts, index, threads=1)
    two = chamfer(verts, index, threads=2)
    default = chamfer(verts, index)
    np.testing.assert_array_equal(one.scan_to_model_m, two.scan_to_model_m)
    np.testing.assert_array_equal(one.model_to_scan_m, default.model_to_scan_m)


def test_kdtree_threads_sets_and_restores_openmp():
    lib = ch.pykdtree_openmp()
    if lib is None:
        pytest.skip("this pykdtree build has no OpenMP runtime")
    before = lib.omp_get_max_threads()
    target = 1 if before != 1 else 2
    with kdtree_threads(target):
        assert lib.omp_get_max_threads() == target
    assert lib.omp_get_max_threads() == before
    with kdtree_threads(None):
        assert lib.omp_get_max_threads() == before


# ---- errors ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "points,reason",
    [
        (np.zeros((0, 3)), "empty"),
        (np.zeros((10, 2)), "bad_shape"),
        (np.zeros(30), "bad_shape"),
        (np.array([[0.0, 0.0, np.nan], [1.0, 1.0, 1.0]]), "non_finite"),
        (np.array([[0.0, 0.0, np.inf]]), "non_finite"),
        (np.array([["a", "b", "c"]]), "bad_dtype"),
    ],
)
def test_bad_scan_raises_scan_error(points, reason):
    with pytest.raises(ScanError) as err:
        ScanIndex(points)
    assert err.value.reason == reason
    assert "scan points" in str(err.value)
    with pytest.raises(ScanError):
        chamfer_naive(np.zeros((3, 3)), points)


@pytest.mark.parametrize(
    "verts,match",
    [
        (np.zeros((0, 3)), "empty"),
        (np.zeros((5, 4)), r"shape \(N, 3\)"),
        (np.array([[np.nan, 0.0, 0.0]]), "NaN"),
    ],
)
def test_bad_verts_raise_config_error(verts, match):
    index = ScanIndex(body_like_points(50))
    with pytest.raises(ConfigError, match=match):
        chamfer(verts, index)
    with pytest.raises(ConfigError, match=match):
        index.query(verts)


@pytest.mark.parametrize("trim", [-0.1, 1.0, 1.5, "half", None])
def test_bad_trim_fraction(trim):
    index = ScanIndex(body_like_points(50))
    with pytest.raises(ConfigError, match="trim_fraction"):
        chamfer(body_like_points(10), index, trim_fraction=trim)


@pytest.mark.parametrize("threads", [0, -1, 1.5, True])
def test_bad_threads(threads):
    index = ScanIndex(body_like_points(50))
    with pytest.raises(ConfigError, match="threads"):
        chamfer(body_like_points(10), index, threads=threads)


def test_index_argument_must_be_scan_index():
    with pytest.raises(ConfigError, match="ScanIndex"):
        chamfer(body_like_points(10), body_like_points(10))
