"""bliss_core.metrics against naive twins, hand-computed cases, and input errors."""

import numpy as np
import pytest
import trimesh

from bliss_core.errors import ConfigError
from bliss_core.metrics import (
    per_vertex_error_cm,
    per_vertex_surface_error_cm,
    per_vertex_surface_error_cm_naive,
    v2p_cm,
    v2p_cm_naive,
    v2v_area_weighted_cm,
    v2v_area_weighted_cm_naive,
    v2v_cm,
    v2v_cm_naive,
    vertex_areas,
)

# open3d computes point-to-surface distances in float32: ~1e-7 m (1e-5 cm) absolute on body-sized meshes
V2P_ATOL_CM = 1e-5


def body_mesh(subdivisions: int, seed: int = 0):
    """A body-sized ellipsoid mesh (metres) with a slightly irregular surface: (verts (V, 3), faces (F, 3))."""
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions)
    rng = np.random.default_rng(seed)
    v = np.asarray(sphere.vertices) * (1 + 0.05 * rng.standard_normal((len(sphere.vertices), 1)))
    return v * np.array([0.2, 0.15, 0.9]) + np.array([0.1, -0.2, 0.9]), np.asarray(sphere.faces, dtype=np.int64)


def perturbed(verts, scale_m: float, seed: int = 1):
    return verts + np.random.default_rng(seed).normal(scale=scale_m, size=verts.shape)


# ---- v2v ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("subdivisions", [0, 1, 2])
def test_v2v_matches_naive(subdivisions):
    truth, faces = body_mesh(subdivisions, seed=subdivisions)
    pred = perturbed(truth, 0.01, seed=subdivisions)
    assert v2v_cm(pred, truth) == pytest.approx(v2v_cm_naive(pred, truth), rel=1e-12)
    assert v2v_area_weighted_cm(pred, truth, faces) == pytest.approx(
        v2v_area_weighted_cm_naive(pred, truth, faces), rel=1e-9)
    per_vertex = per_vertex_error_cm(pred, truth)
    assert per_vertex.shape == (len(truth),)
    assert per_vertex.mean() == pytest.approx(v2v_cm(pred, truth), rel=1e-12)


def test_v2v_known_values_in_cm():
    truth, faces = body_mesh(1)
    shifted = truth + np.array([0.03, 0.04, 0.0])  # 5 cm everywhere
    assert v2v_cm(shifted, truth) == pytest.approx(5.0, rel=1e-12)
    assert v2v_area_weighted_cm(shifted, truth, faces) == pytest.approx(5.0, rel=1e-12)
    np.testing.assert_allclose(per_vertex_error_cm(shifted, truth), 5.0, rtol=1e-12)
    assert v2v_cm(truth, truth) == 0.0


def test_area_weighting_follows_the_truth_mesh():
    truth, faces = body_mesh(2, seed=4)
    areas = vertex_areas(truth, faces)
    mesh = trimesh.Trimesh(truth, faces, process=False)
    assert areas.sum() == pytest.approx(mesh.area, rel=1e-12)
    # error only on the vertex with the largest area vs. only on the one with the smallest
    big, small = int(areas.argmax()), int(areas.argmin())
    pred_big, pred_small = truth.copy(), truth.copy()
    pred_big[big] += [0.01, 0.0, 0.0]
    pred_small[small] += [0.01, 0.0, 0.0]
    assert v2v_cm(pred_big, truth) == pytest.approx(v2v_cm(pred_small, truth), rel=1e-12)
    assert v2v_area_weighted_cm(pred_big, truth, faces) > v2v_area_weighted_cm(pred_small, truth, faces)
    assert v2v_area_weighted_cm(pred_big, truth, faces) == pytest.approx(areas[big] / areas.sum(), rel=1e-9)


# ---- v2p ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("subdivisions,n_pred,scale", [(0, 5, 0.05), (1, 200, 0.01), (2, 300, 0.003)])
def test_v2p_matches_naive(subdivisions, n_pred, scale):
    truth, faces = body_mesh(subdivisions, seed=10 + subdivisions)
    rng = np.random.default_rng(subdivisions)
    pred = perturbed(truth[rng.integers(0, len(truth), n_pred)], scale, seed=n_pred)
    got = per_vertex_surface_error_cm(pred, truth, faces)
    want = per_vertex_surface_error_cm_naive(pred, truth, faces)
    assert got.shape == (n_pred,)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=V2P_ATOL_CM)
    assert v2p_cm(pred, truth, faces) == pytest.approx(v2p_cm_naive(pred, truth, faces), rel=1e-5, abs=V2P_ATOL_CM)


def test_v2p_is_zero_on_the_surface_and_at_most_v2v():
    truth, faces = body_mesh(2, seed=3)
    # points inside faces (barycentric mixtures) lie on the surface
    rng = np.random.default_rng(0)
    w = rng.dirichlet(np.ones(3), size=len(faces))
    on_surface = np.einsum("fk,fkc->fc", w, truth[faces])  # (F, 3)
    assert v2p_cm(on_surface, truth, faces) < V2P_ATOL_CM
    assert v2p_cm(truth, truth, faces) < V2P_ATOL_CM
    pred = perturbed(truth, 0.01)
    assert v2p_cm(pred, truth, faces) <= v2v_cm(pred, truth) + V2P_ATOL_CM
    assert v2p_cm(pred, truth, faces) > 0.1  # 1 cm noise: well above zero


def test_naive_point_triangle_distance_hand_cases():
    tri_v = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    tri_f = np.array([[0, 1, 2]])
    pts = np.array([
        [0.2, 0.2, 0.3],   # above the interior: plane distance 0.3
        [-0.3, -0.4, 0.0],  # beyond vertex 0: 0.5
        [0.5, -0.2, 0.0],  # beyond edge 0-1: 0.2
        [1.0, 1.0, 0.0],   # beyond the hypotenuse: sqrt(2)/2
        [2.0, 0.0, 1.0],   # beyond vertex 1, off plane: sqrt(2)
    ])
    want_m = np.array([0.3, 0.5, 0.2, np.sqrt(2) / 2, np.sqrt(2)])
    np.testing.assert_allclose(per_vertex_surface_error_cm_naive(pts, tri_v, tri_f), want_m * 100, rtol=1e-12)
    np.testing.assert_allclose(per_vertex_surface_error_cm(pts, tri_v, tri_f), want_m * 100, rtol=1e-6,
                               atol=V2P_ATOL_CM)


def test_naive_handles_degenerate_faces():
    v = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]])  # collinear: a zero-area face
    d = per_vertex_surface_error_cm_naive(np.array([[1.0, 1.0, 0.0]]), v, np.array([[0, 1, 2]]))
    assert d == pytest.approx([100.0], rel=1e-12)


# ---- errors ---------------------------------------------------------------------------------------------


def test_shape_mismatch_is_rejected():
    truth, faces = body_mesh(1)
    with pytest.raises(ConfigError, match="same shape"):
        v2v_cm(truth[:-1], truth)
    with pytest.raises(ConfigError, match="same shape"):
        v2v_area_weighted_cm(truth, truth[:-1], faces)


@pytest.mark.parametrize("bad", [np.zeros((0, 3)), np.full((4, 3), np.nan), np.zeros((4, 2))])
def test_bad_vertices_are_rejected(bad):
    truth, faces = body_mesh(0)
    with pytest.raises(ConfigError):
        v2v_cm(bad, bad)
    with pytest.raises(ConfigError):
        v2p_cm(bad, truth, faces)


@pytest.mark.parametrize("faces,match", [
    (np.array([[0, 1, 99]]), "index vertices"),
    (np.array([[0, -1, 2]]), "index vertices"),
    (np.array([[0, 1]]), r"shape \(F, 3\)"),
    (np.zeros((0, 3), dtype=int), r"shape \(F, 3\)"),
    (np.array([[0.0, 1.5, 2.0]]), "integer"),
])
def test_bad_faces_are_rejected(faces, match):
    truth, _ = body_mesh(0)
    with pytest.raises(ConfigError, match=match):
        v2p_cm(truth, truth, faces)
    with pytest.raises(ConfigError, match=match):
        v2v_area_weighted_cm(truth, truth, faces)


def test_zero_area_truth_is_rejected_for_area_weighting():
    v = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
    with pytest.raises(ConfigError, match="zero surface area"):
        v2v_area_weighted_cm(v, v, np.array([[0, 1, 2]]))


# ----------------------------------------------------------------------------------------------------
# The paper's metric (centred), the error's split along and across the surface, the posed frame, regions


def test_centred_v2v_ignores_a_shift_of_the_whole_body_and_nothing_else():
    from bliss_core.metrics import v2v_centred_cm

    v, _ = body_mesh(2)
    rng = np.random.default_rng(4)
    pred = v + 0.01 * rng.standard_normal(v.shape)
    centred = v2v_centred_cm(pred, v)
    assert v2v_centred_cm(pred + [0.3, -0.2, 0.05], v) == pytest.approx(centred, abs=1e-9)
    assert centred == pytest.approx(v2v_cm_naive(pred - pred.mean(0), v - v.mean(0)), rel=1e-9)
    assert v2v_cm(pred + [0.3, -0.2, 0.05], v) > 35  # the raw v2v counts the shift (36.4 cm long)


def test_rotation_to_truth_finds_a_lean_of_the_whole_body_and_only_that():
    from scipy.spatial.transform import Rotation

    from bliss_core.metrics import rotation_to_truth, v2v_centred_cm

    v, _ = body_mesh(2)
    lean = Rotation.from_rotvec(np.radians([2.0, -1.0, 0.0])).as_matrix()
    leaning = (v - v.mean(0)) @ lean.T + [0.1, 0.0, 0.2]
    assert v2v_centred_cm(leaning, v) > 0.5  # a lean counts in the paper's v2v
    rotated, angle = rotation_to_truth(leaning, v)
    assert rotated == pytest.approx(0.0, abs=1e-6)
    assert angle == pytest.approx(np.sqrt(5.0), abs=1e-6)
    noisy = perturbed(v, 0.01)  # no rotation: little to explain (noise fits a fraction of a degree)
    rotated, angle = rotation_to_truth(noisy, v)
    assert angle < 1.0 and rotated == pytest.approx(v2v_centred_cm(noisy, v), rel=0.03)
    mirrored = v * [-1.0, 1.0, 1.0]  # a reflection is not a rotation
    assert rotation_to_truth(mirrored, v)[0] > 1.0


def test_error_along_the_normals_and_across_them():
    from bliss_core.metrics import normal_tangential_cm

    sphere = trimesh.creation.icosphere(subdivisions=4)
    v, f = 0.3 * np.asarray(sphere.vertices), np.asarray(sphere.faces)
    normals = v / np.linalg.norm(v, axis=1, keepdims=True)  # a sphere's exact normals
    bump = 0.01 * np.cos(5 * v[:, 2])[:, None]  # symmetric: centring moves nothing
    normal, tangential = normal_tangential_cm(v + bump * normals, v, f)
    assert tangential < 0.05 * normal
    slide = np.cross(normals, [0.0, 0.0, 1.0])  # across the normals
    slide *= (0.01 * np.sin(5 * v[:, 2]) / np.linalg.norm(slide, axis=1).clip(1e-9))[:, None]
    normal, tangential = normal_tangential_cm(v + slide, v, f)
    assert normal < 0.05 * tangential


def test_posed_v2v_compares_in_the_pipeline_frame():
    """The synthetic truth's posed vertices are in the scan file's frame (here millimetres, y up, shifted);
    the registration is in the pipeline frame: the exact registration scores 0, whatever the frame."""
    from pathlib import Path

    from bliss_core.metrics import posed_v2v_cm
    from bliss_core.scan_io import Scan

    v, _ = body_mesh(2)
    to_pipeline = np.array([[1e-3, 0, 0, 0.01], [0, 0, -1e-3, 0.02], [0, 1e-3, 0, -0.02], [0, 0, 0, 1.0]])
    scan = Scan(points=v.astype(np.float32), to_pipeline=to_pipeline, units="mm", up_axis="y", sha256="",
                path=Path("scan.ply"))
    truth_file = scan.from_pipeline(v)  # the truth as a synthetic collection stores it
    assert posed_v2v_cm(v, scan, truth_file) == pytest.approx(0.0, abs=1e-9)
    assert posed_v2v_cm(v + [0.0, 0.0, 0.01], scan, truth_file) == pytest.approx(1.0, rel=1e-9)
    assert v2v_cm(v, truth_file) > 10  # comparing across frames, the mistake the helper prevents


def test_body_regions_label_every_vertex_by_its_strongest_bone(template):
    from bliss_core.metrics import REGIONS, body_regions

    regions = body_regions(template.bone_names, template.weights)
    assert regions.shape == (template.n_verts,)
    assert set(np.unique(regions)) == set(range(len(REGIONS)))
    z = template.verts[:, 2]
    x = np.abs(template.verts[:, 0])
    assert np.median(z[regions == REGIONS.index("head")]) > np.median(z[regions == REGIONS.index("torso")])
    assert np.median(z[regions == REGIONS.index("feet")]) < np.median(z[regions == REGIONS.index("legs")])
    assert np.median(x[regions == REGIONS.index("hands")]) > np.median(x[regions == REGIONS.index("arms")])
