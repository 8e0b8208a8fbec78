"""Farthest-point sampling and nearest-sample distances against their naive twins; the diversity table."""

import numpy as np
import pytest

from bliss_core.diversity import (diversity_table, farthest_point_sampling, farthest_point_sampling_naive,
                                  nearest_distances, nearest_distances_naive, shared_basis)
from bliss_core.errors import ConfigError
from bliss_core.shape_space import fit_shape_space, reconstruct


@pytest.mark.parametrize("n_points,dim,n", [(1, 3, 1), (20, 2, 7), (60, 5, 20), (40, 30, 40)])
def test_fps_matches_the_naive_twin(n_points, dim, n):
    x = np.random.default_rng(n_points + dim).normal(size=(n_points, dim))
    for start in (0, n_points - 1):
        np.testing.assert_array_equal(farthest_point_sampling(x, n, start), farthest_point_sampling_naive(x, n, start))


def test_fps_picks_distinct_points_and_covers_the_clusters():
    rng = np.random.default_rng(0)
    centres = np.array([[0, 0], [10, 0], [0, 10], [10, 10]], float)
    x = np.concatenate([c + 0.1 * rng.normal(size=(25, 2)) for c in centres])
    idx = farthest_point_sampling(x, 4)
    assert len(set(idx.tolist())) == 4
    assert sorted(set(i // 25 for i in idx)) == [0, 1, 2, 3]  # one sample per cluster


def test_nearest_distances_match_the_naive_twin():
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(30, 4)), rng.normal(size=(17, 4))
    np.testing.assert_allclose(nearest_distances(a, b), nearest_distances_naive(a, b), rtol=1e-12)
    np.testing.assert_allclose(nearest_distances(a, a, exclude_self=True),
                               nearest_distances_naive(a, a, exclude_self=True), rtol=1e-12)
    assert (nearest_distances(a, a) == 0).all()


def test_bad_inputs_are_refused():
    x = np.zeros((5, 2))
    with pytest.raises(ConfigError, match="n must be"):
        farthest_point_sampling(x, 6)
    with pytest.raises(ConfigError, match="finite"):
        farthest_point_sampling(np.full((3, 2), np.nan), 1)
    with pytest.raises(ConfigError, match="same number of columns"):
        nearest_distances(x, np.zeros((3, 3)))


def _spaces(seed=0, n_verts=40):
    """Two PCA spaces of random 'meshes': a wide one, and a narrow one (the wide data scaled down)."""
    rng = np.random.default_rng(seed)
    base = rng.normal(size=(n_verts, 3))
    wide = base + rng.normal(scale=0.05, size=(30, n_verts, 3))
    narrow = base + 0.2 * (wide - base)
    return fit_shape_space(wide, k=4), fit_shape_space(narrow, k=4)


def test_shared_basis_reproduces_every_shape_distance():
    wide, narrow = _spaces()
    q = shared_basis({"wide": wide, "narrow": narrow})
    np.testing.assert_allclose(q.T @ q, np.eye(q.shape[1]), atol=1e-10)
    x = reconstruct(wide, np.array([1.0, -0.5, 0.3, 2.0])).reshape(-1)
    y = reconstruct(narrow, np.array([-1.0, 0.5, 0.0, 0.7])).reshape(-1)
    assert np.linalg.norm(q.T @ x - q.T @ y) == pytest.approx(np.linalg.norm(x - y), rel=1e-9)


def test_a_narrow_space_is_close_to_a_wide_one_but_not_the_reverse():
    wide, narrow = _spaces()
    t = diversity_table({"wide": wide, "narrow": narrow}, n_pool=400, n_samples=60, seed=3)["distance_cm"]
    assert t["wide"]["wide"] > t["narrow"]["narrow"]  # wider spread: sparser samples
    assert t["wide"]["narrow"] > t["narrow"]["wide"]  # the wide space covers the narrow one, not conversely
    again = diversity_table({"wide": wide, "narrow": narrow}, n_pool=400, n_samples=60, seed=3)["distance_cm"]
    assert again == t  # seeded
