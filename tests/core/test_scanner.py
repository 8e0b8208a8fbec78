"""Tests of the virtual body scanner on simple watertight body-like meshes (no anny)."""

import dataclasses

import numpy as np
import open3d as o3d
import pytest
import trimesh

from bliss_core.errors import ConfigError
from bliss_core.report import render_scans_png
from bliss_core.scanner import head_poses, scan_mesh
from bliss_core.scanner_config import ScannerConfig

TINY = ScannerConfig.preset("tiny")


# ---------------------------------------------------------------------------------------------- test meshes


def capsule_body(count=(40, 48)):
    """A 1.7 m capsule, 0.35 m wide (x) and 0.25 m deep (y), standing on z=0."""
    m = trimesh.creation.capsule(height=1.35, radius=0.175, count=list(count))
    v = np.asarray(m.vertices).copy()
    v[:, 1] *= 0.25 / 0.35
    v[:, 2] -= v[:, 2].min()
    return v, np.asarray(m.faces)


def torso_and_arm(gap=0.02):
    """The capsule torso with a 5 cm-radius "arm" capsule hanging `gap` beside its left (+x) side."""
    tv, tf = capsule_body()
    arm = trimesh.creation.capsule(height=0.5, radius=0.05, count=[24, 24])
    av = np.asarray(arm.vertices) + [0.175 + gap + 0.05, 0.0, 1.1]
    return np.vstack([tv, av]), np.vstack([tf, np.asarray(arm.faces) + len(tv)]), len(tf)


def face_normals(v, f):
    return trimesh.Trimesh(v, f, process=False).face_normals


def true_points(scan, v, f):
    """(P,3) noise-free surface points of the non-outliers, from face ids and barycentrics."""
    ok = ~scan.is_outlier
    return np.einsum("pk,pkd->pd", scan.barycentrics[ok].astype(np.float64), v[f[scan.face_ids[ok]]])


def surface_distance(v, f, points):
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(f.astype(np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(np.asarray(points, dtype=np.float32))).numpy()


@pytest.fixture(scope="module")
def body():
    return capsule_body()


@pytest.fixture(scope="module")
def scan(body):
    return scan_mesh(*body, TINY, np.random.default_rng(0))


# ---------------------------------------------------------------------------------------------- behaviour


def test_same_seed_same_scan_other_seed_other_scan(body, scan):
    again = scan_mesh(*body, TINY, np.random.default_rng(0))
    for name in ("points", "face_ids", "barycentrics", "normals", "head_ids"):
        np.testing.assert_array_equal(getattr(again, name), getattr(scan, name))
    other = scan_mesh(*body, TINY, np.random.default_rng(1))
    assert other.points.shape != scan.points.shape or not np.array_equal(other.points, scan.points)
    assert other.noise_sigma_m != scan.noise_sigma_m


def test_thread_count_does_not_change_the_scan(body, scan):
    again = scan_mesh(*body, TINY, np.random.default_rng(0), threads=2)
    np.testing.assert_array_equal(again.points, scan.points)


def test_record_shapes_and_types(scan):
    p = len(scan.points)
    assert scan.points.shape == (p, 3) and scan.points.dtype == np.float32
    assert scan.face_ids.shape == (p,) and scan.face_ids.dtype == np.int32
    assert scan.barycentrics.shape == (p, 3) and scan.barycentrics.dtype == np.float32
    assert scan.normals.shape == (p, 3) and scan.head_ids.dtype == np.int8
    assert scan.config == TINY
    assert 0 <= scan.head_ids.min() and scan.head_ids.max() < TINY.n_heads
    surface = ~scan.is_outlier
    np.testing.assert_allclose(scan.barycentrics[surface].sum(axis=1), 1.0, atol=1e-5)
    assert (scan.barycentrics[surface] >= -1e-5).all()
    np.testing.assert_allclose(np.linalg.norm(scan.normals[surface], axis=1), 1.0, atol=1e-5)
    assert not scan.barycentrics[~surface].any() and not scan.normals[~surface].any()
    with pytest.raises(ValueError):
        scan.points[0, 0] = 1.0  # read-only


def test_point_count_near_target_and_raw_hits_2_to_3x(scan):
    assert abs(len(scan.points) - TINY.target_points) <= 0.15 * TINY.target_points
    assert 1.5 * TINY.target_points <= scan.n_raw_hits <= 3.5 * TINY.target_points


def test_depth_noise_along_the_ray_with_drawn_sigma(body, scan):
    v, f = body
    sigma = scan.noise_sigma_m
    assert TINY.noise_mm[0] <= sigma * 1000 <= TINY.noise_mm[1]
    true = true_points(scan, v, f)
    offset = scan.points[~scan.is_outlier] - true
    # |N(0, sigma)| has median 0.674 sigma
    assert 0.6 * sigma < np.median(np.linalg.norm(offset, axis=1)) < 0.75 * sigma
    # the offset is parallel to the ray from the head to the true point
    origins, _, _ = head_poses(TINY)
    ray = true - origins[scan.head_ids[~scan.is_outlier]]
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    assert np.percentile(np.linalg.norm(np.cross(offset, ray), axis=1), 99) < 2e-5
    # distance to the surface is at most the offset: median between 0.3 and 0.75 sigma
    d = surface_distance(v, f, scan.points[~scan.is_outlier])
    assert 0.3 * sigma < np.median(d) < 0.75 * sigma


def test_outlier_fraction_and_clusters_near_the_surface(body, scan):
    v, f = body
    fraction = TINY.outlier_uniform_fraction + TINY.outlier_cluster_fraction
    assert abs(scan.is_outlier.mean() - fraction) < 0.001
    d = surface_distance(v, f, scan.points[scan.is_outlier])
    n_cluster = round(TINY.outlier_cluster_fraction * TINY.target_points)
    assert ((d > 0.005) & (d < 0.08)).sum() >= 0.9 * n_cluster
    # outliers are spread through the scan order, not appended at the end
    where = np.flatnonzero(scan.is_outlier) / len(scan.points)
    assert where.min() < 0.2 and where.max() > 0.8


def test_floor_cut(scan):
    assert scan.points[:, 2].min() >= TINY.floor_cut_m


def test_no_return_past_80_degrees_incidence(body, scan):
    v, f = body

    def incidence_deg(s):
        true = true_points(s, v, f)
        ray = true - head_poses(s.config)[0][s.head_ids[~s.is_outlier]]
        n = face_normals(v, f)[s.face_ids[~s.is_outlier]]
        cos = np.abs(np.einsum("pi,pi->p", ray, n)) / np.linalg.norm(ray, axis=1)
        return np.degrees(np.arccos(np.clip(cos, 0, 1)))

    assert incidence_deg(scan).max() <= TINY.incidence_max_deg + 0.01
    no_dropout = dataclasses.replace(TINY, incidence_full_deg=89.9, incidence_max_deg=90.0)
    grazing = incidence_deg(scan_mesh(v, f, no_dropout, np.random.default_rng(0)))
    assert (grazing > TINY.incidence_max_deg).sum() > 30  # the check above is not vacuous


def test_sole_is_never_seen():
    # a flat-bottomed cylinder on the floor: no head is below the floor, so the bottom disc is occluded
    m = trimesh.creation.cylinder(radius=0.15, height=1.7, sections=48)
    v = np.asarray(m.vertices) + [0.0, 0.0, 0.85]
    f = np.asarray(m.faces)
    bottom = np.flatnonzero(face_normals(v, f)[:, 2] < -0.99)
    assert len(bottom) > 0
    s = scan_mesh(v, f, dataclasses.replace(TINY, floor_cut_m=0.0), np.random.default_rng(0))
    assert not np.isin(s.face_ids, bottom).any()
    # the top disc, seen at grazing angles (~78 degrees) from the 2 m heads, gets a few points
    assert (face_normals(v, f)[s.face_ids[~s.is_outlier], 2] > 0.99).sum() > 5


def test_inner_arm_is_in_shadow():
    v, f, n_torso = torso_and_arm()
    s = scan_mesh(v, f, TINY, np.random.default_rng(0))
    on_arm = s.face_ids >= n_torso
    nx = face_normals(v, f)[s.face_ids[on_arm], 0]
    inner, outer = (nx < -0.9).sum(), (nx > 0.9).sum()  # equal areas: facing the torso vs facing away
    assert outer > 100
    # the 2 cm gap is seen only at grazing angles past the torso's front and back (0 points over 25 seeds)
    assert inner < 0.1 * outer


def test_head_layout():
    origins, forward, pitch = head_poses(TINY)
    assert origins.shape == (32, 3)
    np.testing.assert_allclose(np.hypot(origins[:, 0], origins[:, 1]), 1.4)
    assert origins[:, 2].min() >= 0.0 and origins[:, 2].max() <= 2.0 + 1e-9
    np.testing.assert_allclose(forward[:, :2], -origins[:, :2] / 1.4, atol=1e-12)  # towards the axis
    assert pitch[0] > 0 > pitch[7] and np.abs(pitch).max() <= TINY.head_tilt_deg + 1e-9


def test_explicit_angular_step(body):
    s = scan_mesh(*body, dataclasses.replace(TINY, angular_step_deg=0.8), np.random.default_rng(0))
    assert s.angular_step_deg == 0.8 and len(s.points) < TINY.target_points  # too coarse to reach the target


# ---------------------------------------------------------------------------------------------- validation


@pytest.mark.parametrize("overrides", [
    dict(target_points=0),
    dict(target_points=2.5),
    dict(tower_radius_m=0.0),
    dict(heads_per_tower=0),
    dict(head_height_range_m=(-0.1, 2.0)),  # a head below the floor
    dict(head_height_range_m=(2.0, 0.05)),
    dict(head_height_range_m=(0.05,)),
    dict(fov_deg=(0.0, 30.0)),
    dict(angular_step_deg=0.0),
    dict(noise_mm=(5.0, 2.0)),
    dict(noise_mm=(-1.0, 2.0)),
    dict(noise_mm=(float("nan"), 2.0)),
    dict(noise_mm="abc"),
    dict(incidence_full_deg=80.0, incidence_max_deg=55.0),
    dict(incidence_max_deg=95.0),
    dict(head_gain_range=(0.0, 1.0)),
    dict(density_depth=1.0),
    dict(outlier_uniform_fraction=0.5),
    dict(patch_rate=-1.0),
    dict(floor_cut_m=-0.01),
    dict(oversample=0.5),
])
def test_invalid_config_raises(overrides):
    with pytest.raises(ConfigError, match="scanner config"):
        ScannerConfig(**overrides)


def test_config_normalises_sequences_and_presets():
    cfg = ScannerConfig(noise_mm=[2, 4], tower_azimuths_deg=[0, 180])
    assert cfg.noise_mm == (2.0, 4.0) and cfg.tower_azimuths_deg == (0.0, 180.0) and cfg.n_heads == 16
    assert ScannerConfig.preset("tiny").target_points == 20_000
    assert ScannerConfig.preset("default", target_points=5_000).target_points == 5_000
    with pytest.raises(ConfigError, match="unknown scanner preset"):
        ScannerConfig.preset("huge")
    with pytest.raises(ConfigError):
        ScannerConfig.preset("tiny", noise_mm=(3, 1))


def test_invalid_mesh_raises(body):
    v, f = body
    with pytest.raises(ValueError, match="verts"):
        scan_mesh(v[:, :2], f, TINY, np.random.default_rng(0))
    with pytest.raises(ValueError, match="face indices"):
        scan_mesh(v, f + len(v), TINY, np.random.default_rng(0))
    with pytest.raises(TypeError, match="Generator"):
        scan_mesh(v, f, TINY, 0)
    with pytest.raises(ValueError, match="not visible"):
        scan_mesh(v + [0.0, 0.0, 10.0], f, TINY, np.random.default_rng(0))


# ---------------------------------------------------------------------------------------------- picture


def test_render_scans_png(tmp_path, scan):
    path = render_scans_png([(scan.points, "depth"), (scan.points, "heads", scan.head_ids)], tmp_path / "a.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    render_scans_png([(scan.points, "heads", scan.head_ids)], tmp_path / "b.png", color_by="head")
    assert (tmp_path / "b.png").stat().st_size > 1000
    with pytest.raises(ConfigError):
        render_scans_png([(scan.points, "no heads")], tmp_path / "c.png", color_by="head")
