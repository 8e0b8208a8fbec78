"""bliss_core.shape_space: PCA against a numpy SVD oracle, invariants, files, and input errors."""

import numpy as np
import pytest

import bliss_core.shape_space as ss
from bliss_core.errors import ConfigError
from bliss_core.shape_space import (
    ShapeSpace,
    ShapeSpaceError,
    Widening,
    fit_shape_space,
    load_shape_space,
    project,
    reconstruct,
    save_shape_space,
    widen_shape_space,
)

# ---- input builders (also used by benchmarks/bm_chamfer.py) -------------------------------------------------


def body_registrations(n: int, n_verts: int, rank: int = 40, seed: int = 0, noise_m: float = 1e-4,
                       dtype=np.float64):
    """(n, n_verts, 3) registrations: a body-like mean + `rank` directions with decaying scales + noise."""
    rng = np.random.default_rng(seed)
    d = 3 * n_verts
    rank = min(rank, d)
    basis = np.linalg.qr(rng.standard_normal((d, rank)))[0].T  # (rank, D) orthonormal rows
    scales = 0.05 * np.exp(-np.arange(rank) / 6.0)  # metres
    coeffs = rng.standard_normal((n, rank)) * scales
    mean = np.tile([0.1, 0.0, 0.9], n_verts)
    x = mean + coeffs @ basis + noise_m * rng.standard_normal((n, d))
    return x.reshape(n, n_verts, 3).astype(dtype)


def svd_oracle(verts, k):
    """Plain numpy thin SVD of the centred data, with the same sign convention."""
    n = verts.shape[0]
    flat = verts.reshape(n, -1).astype(np.float64)
    xc = flat - flat.mean(axis=0)
    _, s, vt = np.linalg.svd(xc, full_matrices=False)
    vt = vt[:k]
    pivot = vt[np.arange(k), np.abs(vt).argmax(axis=1)]
    vt = vt * np.sign(pivot)[:, None]
    return flat.mean(axis=0), vt, s[:k] / np.sqrt(n - 1), s[:k] ** 2 / (s**2).sum()


# ---- against the oracle ---------------------------------------------------------------------------------


@pytest.mark.parametrize("n,n_verts,k,f32_gram", [
    (2, 1, 1, False),       # smallest possible
    (12, 20, 11, False),    # full rank, dense eigh
    (50, 8, 11, False),     # D = 24 < N
    (60, 200, 11, True),    # float32 Gram path, forced
    (520, 40, 11, False),   # ARPACK path (N > 500, M << N)
    (520, 40, 11, True),    # ARPACK + float32 Gram
])
def test_fit_matches_svd_oracle(monkeypatch, n, n_verts, k, f32_gram):
    monkeypatch.setattr(ss, "_F32_GRAM_MIN_N", 1 if f32_gram else 10**9)
    verts = body_registrations(n, n_verts, seed=n + n_verts)
    space = fit_shape_space(verts, k=k)
    mean, comps, std, evr = svd_oracle(verts, k)
    assert space.n_components == k and space.n_verts == n_verts and space.n_train == n
    np.testing.assert_allclose(space.mean.reshape(-1), mean, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(space.stddev, std, rtol=1e-6)
    np.testing.assert_allclose(space.explained_variance_ratio, evr, rtol=1e-6)
    np.testing.assert_allclose(space.components, comps, atol=1e-6)


def test_full_rank_round_trip_reproduces_training_data():
    verts = body_registrations(12, 30, seed=1)
    space = fit_shape_space(verts, k=11)  # k = N - 1: the space spans the centred data exactly
    betas = project(space, verts)
    assert betas.shape == (12, 11)
    np.testing.assert_allclose(reconstruct(space, betas), verts, rtol=0, atol=1e-12)
    assert space.explained_variance_ratio.sum() == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize("f32_gram", [False, True])
def test_components_orthonormal_and_variances_descending(monkeypatch, f32_gram):
    monkeypatch.setattr(ss, "_F32_GRAM_MIN_N", 1 if f32_gram else 10**9)
    verts = body_registrations(80, 150, seed=2, dtype=np.float32)
    space = fit_shape_space(verts, k=11)
    np.testing.assert_allclose(space.components @ space.components.T, np.eye(11), atol=1e-12)
    assert np.all(np.diff(space.stddev) <= 0)
    assert np.all(np.diff(space.explained_variance_ratio) <= 0)
    assert 0 < space.explained_variance_ratio.sum() <= 1.0 + 1e-12
    # sign convention: the largest-magnitude entry of every component is positive
    assert np.all(space.components[np.arange(11), np.abs(space.components).argmax(axis=1)] > 0)


def test_betas_are_whitened():
    verts = body_registrations(200, 50, seed=3)
    space = fit_shape_space(verts, k=5)
    betas = project(space, verts)
    np.testing.assert_allclose(betas.mean(axis=0), 0.0, atol=1e-10)
    np.testing.assert_allclose(betas.std(axis=0, ddof=1), 1.0, rtol=1e-9)
    # one unit of beta_0 moves the shape by one standard deviation along component 0
    e0 = np.zeros(5)
    e0[0] = 1.0
    step = reconstruct(space, e0) - reconstruct(space, np.zeros(5))
    assert np.linalg.norm(step) == pytest.approx(space.stddev[0], rel=1e-12)
    np.testing.assert_allclose(reconstruct(space, np.zeros(5)), space.mean, atol=0)


def test_project_and_reconstruct_batch_like_single():
    verts = body_registrations(30, 40, seed=4)
    space = fit_shape_space(verts, k=6)
    batch = project(space, verts[:4])
    for i in range(4):
        np.testing.assert_allclose(project(space, verts[i]), batch[i], rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(reconstruct(space, batch[i]), reconstruct(space, batch)[i], atol=1e-15)
    assert reconstruct(space, batch[0]).shape == (40, 3)
    # projection is orthogonal: reconstruct(project(x)) is the closest point of the space, residual _|_ space
    resid = (verts[0] - reconstruct(space, project(space, verts[0]))).reshape(-1)
    np.testing.assert_allclose(space.components @ resid, 0.0, atol=1e-12)


def test_fit_is_deterministic_and_does_not_modify_input():
    verts = body_registrations(40, 60, seed=5, dtype=np.float32)
    before = verts.copy()
    a = fit_shape_space(verts, k=4)
    b = fit_shape_space(verts, k=4)
    np.testing.assert_array_equal(verts, before)
    assert a.version == b.version
    np.testing.assert_array_equal(a.components, b.components)
    assert fit_shape_space(verts[:-1], k=4).version != a.version


def test_paper_scale_rebuild_runs():
    # 4,000 registrations of 6,900 vertices with a planted 30-dimensional shape space (float32, like the
    # candidates table). Oracle: PCA of the 30 planted coefficients, mapped through the planted basis.
    n, n_verts, rank = 4000, 6900, 30
    rng = np.random.default_rng(6)
    basis = np.linalg.qr(rng.standard_normal((3 * n_verts, rank)))[0].T.astype(np.float32)  # (30, D)
    coeffs = (rng.standard_normal((n, rank)) * (0.05 * np.exp(-np.arange(rank) / 6.0))).astype(np.float32)
    verts = (coeffs @ basis).reshape(n, n_verts, 3)
    space = fit_shape_space(verts, k=11)
    cc = coeffs.astype(np.float64) - coeffs.mean(axis=0, dtype=np.float64)
    _, s, vt = np.linalg.svd(cc, full_matrices=False)
    np.testing.assert_allclose(space.stddev, s[:11] / np.sqrt(n - 1), rtol=1e-4)
    # each component lies in the planted span and matches the oracle direction up to sign
    overlap = np.abs(space.components @ (vt[:11] @ basis.astype(np.float64)).T).diagonal()
    np.testing.assert_allclose(overlap, 1.0, atol=1e-4)
    np.testing.assert_allclose(space.components @ space.components.T, np.eye(11), atol=1e-10)


# ---- errors ---------------------------------------------------------------------------------------------


def test_k_larger_than_n_minus_one_is_rejected():
    verts = body_registrations(5, 10)
    with pytest.raises(ConfigError, match=r"k <= 4"):
        fit_shape_space(verts, k=5)
    fit_shape_space(verts, k=4)  # the boundary is fine


@pytest.mark.parametrize("k", [0, -3, 2.5, True])
def test_bad_k_is_rejected(k):
    with pytest.raises(ConfigError, match="k must"):
        fit_shape_space(body_registrations(10, 10), k=k)


@pytest.mark.parametrize("verts,match", [
    (np.zeros((10, 5, 2)), r"\(N, V, 3\)"),
    (np.zeros((10, 15)), r"\(N, V, 3\)"),
    (np.zeros((1, 5, 3)), "at least 2"),
    (np.zeros((0, 5, 3)), "at least 2"),
])
def test_bad_training_shapes_are_rejected(verts, match):
    with pytest.raises(ConfigError, match=match):
        fit_shape_space(verts, k=1)


def test_nan_and_degenerate_training_data_are_rejected():
    verts = body_registrations(10, 10)
    verts[3, 2, 1] = np.nan
    with pytest.raises(ConfigError, match=r"registrations \[3\]"):
        fit_shape_space(verts, k=2)
    with pytest.raises(ConfigError, match="identical"):
        fit_shape_space(np.ones((6, 4, 3)), k=2)
    low_rank = body_registrations(20, 10, rank=3, noise_m=0.0)  # centred data spans 3 directions
    with pytest.raises(ConfigError, match="span only 3"):
        fit_shape_space(low_rank, k=5)


def test_project_and_reconstruct_reject_mismatched_shapes():
    space = fit_shape_space(body_registrations(10, 10), k=3)
    with pytest.raises(ConfigError, match="match the shape space"):
        project(space, np.zeros((11, 3)))
    with pytest.raises(ConfigError, match="NaN"):
        project(space, np.full((10, 3), np.nan))
    with pytest.raises(ConfigError, match=r"betas must have shape \(3,\)"):
        reconstruct(space, np.zeros(4))
    with pytest.raises(ConfigError, match=r"betas must have shape"):
        reconstruct(space, np.zeros((2, 2, 3)))


# ---- immutability, version, files -----------------------------------------------------------------------


def _tiny_space() -> ShapeSpace:
    return ShapeSpace(
        mean=np.arange(6, dtype=float).reshape(2, 3),
        components=np.eye(6)[:2],
        stddev=np.array([0.02, 0.01]),
        explained_variance_ratio=np.array([0.6, 0.3]),
        n_train=5,
    )


def test_version_is_a_stable_content_hash():
    space = _tiny_space()
    # pinned: changing the hash recipe invalidates every cached model version in every workspace
    assert space.version == _tiny_space().version == "9925c0c2788938ac"
    other = ShapeSpace(space.mean, space.components, np.array([0.02, 0.011]), space.explained_variance_ratio, 5)
    assert other.version != space.version


def test_space_is_immutable_and_checks_its_version():
    space = _tiny_space()
    with pytest.raises(ValueError):
        space.components[0, 0] = 5.0
    with pytest.raises(AttributeError):
        space.n_train = 7
    with pytest.raises(ShapeSpaceError, match="does not match its version"):
        ShapeSpace(space.mean, space.components, space.stddev, space.explained_variance_ratio, 5,
                   version="0123456789abcdef")


def test_save_load_round_trip(tmp_path):
    space = fit_shape_space(body_registrations(20, 30, seed=8), k=7)
    path = save_shape_space(space, tmp_path / "models" / "round_0" / "shape_space.npz")
    loaded = load_shape_space(path)
    assert loaded.version == space.version and loaded.n_train == space.n_train
    for name in ("mean", "components", "stddev", "explained_variance_ratio"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(space, name))
    # saving again gives the same version; no temp files left behind
    save_shape_space(loaded, path)
    assert load_shape_space(path).version == space.version
    assert sorted(p.name for p in path.parent.iterdir()) == ["shape_space.npz"]


def _rewrite(path, **changes):
    with np.load(path, allow_pickle=False) as z:
        data = {name: z[name] for name in z.files}
    data.update(changes)
    data = {k: v for k, v in data.items() if v is not None}
    with open(path, "wb") as fh:
        np.savez(fh, **data)


def test_tampered_file_is_rejected(tmp_path):
    space = fit_shape_space(body_registrations(20, 30, seed=9), k=5)
    path = save_shape_space(space, tmp_path / "s.npz")
    comps = space.components.copy()
    comps[2, 17] += 1e-9
    _rewrite(path, components=comps)
    with pytest.raises(ShapeSpaceError, match="does not match its version") as err:
        load_shape_space(path)
    assert str(path) in str(err.value)


@pytest.mark.parametrize("changes,match", [
    ({"format": np.array("something-else")}, "not a shape-space file"),
    ({"format": None}, "not a shape-space file"),
    ({"format_version": np.array(99)}, "format version 99"),
    ({"stddev": None}, "lacks"),
    ({"version": np.array("")}, "empty version"),
])
def test_wrong_format_is_rejected(tmp_path, changes, match):
    path = save_shape_space(_tiny_space(), tmp_path / "s.npz")
    _rewrite(path, **changes)
    with pytest.raises(ShapeSpaceError, match=match):
        load_shape_space(path)


def test_unreadable_and_missing_files(tmp_path):
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"this is not a zip file")
    with pytest.raises(ShapeSpaceError, match="not a readable"):
        load_shape_space(junk)
    with pytest.raises(FileNotFoundError, match="no shape-space file"):
        load_shape_space(tmp_path / "absent.npz")


def test_a_weight_of_two_counts_a_registration_twice():
    rng = np.random.default_rng(3)
    verts = rng.normal(size=(12, 40, 3))
    weighted = fit_shape_space(verts, k=5, weights=np.r_[2.0, np.ones(11)])
    doubled = fit_shape_space(np.concatenate([verts[:1], verts]), k=5)
    np.testing.assert_allclose(weighted.mean, doubled.mean, atol=1e-12)
    np.testing.assert_allclose(weighted.stddev, doubled.stddev, rtol=1e-10)
    np.testing.assert_allclose(np.abs(weighted.components), np.abs(doubled.components), atol=1e-9)
    light = fit_shape_space(verts, k=5, weights=np.r_[0.01, np.ones(11)])  # the first barely counts
    np.testing.assert_allclose(light.mean, np.concatenate([verts[:1] * 0.01, verts[1:]]).sum(0) / 11.01, atol=1e-12)


@pytest.mark.parametrize("weights, match", [
    (np.ones(11), "12 finite non-negative"), (np.r_[-1.0, np.ones(11)], "non-negative"),
    (np.r_[np.nan, np.ones(11)], "finite"), (np.zeros(12), "sum to more than 1"),
])
def test_bad_weights_are_rejected(weights, match):
    with pytest.raises(ConfigError, match=match):
        fit_shape_space(np.random.default_rng(0).normal(size=(12, 10, 3)), k=3, weights=weights)


# ---- widening by what a space misses ----------------------------------------------------------------------


def test_widening_adds_what_the_space_misses_of_other_registrations():
    verts = body_registrations(60, 30, rank=40, seed=4)
    space = fit_shape_space(verts[:20], k=5)
    others = verts[20:40]
    wide = widen_shape_space(space, others, 8)
    assert wide.n_components == 13 and wide.n_train == 40
    np.testing.assert_array_equal(wide.components[:5], space.components)  # the space's own come first
    np.testing.assert_allclose(wide.components @ wide.components.T, np.eye(13), atol=1e-10)
    # the new directions hold the others' residuals: none of them is farther from the wider space
    def residual(sp, x):
        return np.linalg.norm(x - reconstruct(sp, project(sp, x)), axis=(1, 2))

    assert (residual(wide, others) < residual(space, others) - 1e-6).all()
    # and carry their spread: the others' whitened coefficients along them have RMS 1 (not centred)
    betas = project(wide, others)[:, 5:]
    np.testing.assert_allclose(np.sqrt((betas ** 2).mean(axis=0)), 1.0, rtol=1e-8)
    # held-out bodies of the same kind are closer to the wider space too (what the final fit relies on)
    held_out = verts[40:]
    assert residual(wide, held_out).mean() < residual(space, held_out).mean()
    # at most one direction per registration; none asked, or none given: the space itself
    assert widen_shape_space(space, others[:3], 8).n_components == 8
    assert widen_shape_space(space, others, 0) is space
    assert widen_shape_space(space, others[:0], 8) is space
    with pytest.raises(ConfigError, match="shape"):
        widen_shape_space(space, others[:, :10], 8)


def test_widening_without_one_is_the_widening_of_the_others():
    verts = body_registrations(60, 30, rank=40, seed=5)
    space = fit_shape_space(verts[:20], k=5)
    others = verts[20:45]
    widening = Widening(space, others, 8)
    for i in (0, 7, 24):
        fast = widening.space(without=i)
        direct = _svd_widening(space, np.delete(others, i, axis=0), 8)
        assert fast.n_components == 13 and fast.n_train == 44
        np.testing.assert_allclose(fast.stddev, direct.stddev, rtol=1e-9)
        np.testing.assert_allclose(fast.explained_variance_ratio, direct.explained_variance_ratio, rtol=1e-9)
        # the same directions, up to each one's sign
        np.testing.assert_allclose(np.abs((fast.components * direct.components).sum(1)), 1.0, atol=1e-9)
    # with none left out it is widen_shape_space
    np.testing.assert_allclose(widening.space().stddev, widen_shape_space(space, others, 8).stddev, rtol=1e-12)
    np.testing.assert_allclose(widening.space().stddev, _svd_widening(space, others, 8).stddev, rtol=1e-9)
    # one registration, left out: nothing to widen by
    assert Widening(space, others[:1], 8).space(without=0) is space
    with pytest.raises(ConfigError, match="index one of the 25"):
        widening.space(without=25)


def _svd_widening(space, verts, k):
    """The widening by a full SVD of the residuals, the definition `Widening` computes faster."""
    residuals = (verts - reconstruct(space, project(space, verts))).reshape(len(verts), -1)
    _, sing, comps = np.linalg.svd(residuals, full_matrices=False)
    total = ((verts.reshape(len(verts), -1) - space.mean.reshape(-1)) ** 2).sum()
    return ShapeSpace(mean=space.mean, components=np.concatenate([space.components, comps[:k]]),
                      stddev=np.concatenate([space.stddev, sing[:k] / np.sqrt(len(verts))]),
                      explained_variance_ratio=np.concatenate([space.explained_variance_ratio, sing[:k] ** 2 / total]),
                      n_train=space.n_train + len(verts))
