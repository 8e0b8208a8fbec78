"""Scan reading, validation and normalisation to the pipeline frame."""

import hashlib

import numpy as np
import pytest
import trimesh

from bliss_core import scan_io
from bliss_core.errors import ConfigError, ScanError
from bliss_core.scan_io import read_points, read_scan, sha256_file, write_point_cloud_ply

# ellipsoids (centre, radii) of a crude 1.70 m body in A-pose, z up, feet on z = 0
BODY_PARTS = [
    ((-0.10, 0.0, 0.42), (0.07, 0.07, 0.42)),  # legs
    ((0.10, 0.0, 0.42), (0.07, 0.07, 0.42)),
    ((0.0, 0.0, 1.12), (0.18, 0.12, 0.34)),  # torso
    ((0.0, 0.0, 1.58), (0.09, 0.10, 0.12)),  # head, top at 1.70
    ((-0.36, 0.0, 1.15), (0.20, 0.05, 0.05)),  # arms
    ((0.36, 0.0, 1.15), (0.20, 0.05, 0.05)),
]
HEIGHT = 1.70


def body_points(n=6000, seed=0):
    """(n, 3) float64 points on a stack of ellipsoids, 1.70 m tall, z up, floor at 0."""
    rng = np.random.default_rng(seed)
    parts = []
    for centre, radii in BODY_PARTS:
        d = rng.normal(size=(n // len(BODY_PARTS), 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        parts.append(d * radii + centre)
    return np.concatenate(parts)


def z_up_to_y_up(points):
    """Inverse of the reader's y-up -> z-up rotation: pipeline (x, y, z) -> file (x, z, -y)."""
    return np.stack([points[:, 0], points[:, 2], -points[:, 1]], axis=1)


def write_xyz(path, points, header=None, extra_cols=0):
    with open(path, "w") as f:
        if header is not None:
            f.write(f"{header}\n")
        for p in points:
            f.write(" ".join(f"{v:.6f}" for v in p) + " 0.5" * extra_cols + "\n")
    return path


def assert_rejected(path, reason, **kw):
    with pytest.raises(ScanError) as info:
        read_scan(path, **kw)
    assert info.value.reason == reason
    assert str(path) in str(info.value)
    assert info.value.path == path
    return info.value


# ---------------------------------------------------------------- formats


def body_mesh():
    """A capsule mesh standing 1.70 m tall on the floor (mesh formats use its vertices)."""
    mesh = trimesh.creation.capsule(height=HEIGHT - 0.4, radius=0.2, count=[64, 64])
    mesh.apply_translation([0.0, 0.0, HEIGHT / 2])
    return mesh


@pytest.mark.parametrize("ext", [".ply", ".obj", ".stl", ".off"])
def test_mesh_formats_use_vertices(tmp_path, ext):
    mesh = body_mesh()
    path = tmp_path / f"mesh{ext}"
    mesh.export(path)
    scan = read_scan(path)
    assert scan.n_points >= len(mesh.vertices)  # STL repeats vertices per face
    assert scan.units == "m" and scan.up_axis == "z"
    assert np.ptp(scan.points[:, 2]) == pytest.approx(HEIGHT, abs=2e-3)


def test_point_cloud_formats_agree(tmp_path):
    pts = body_points()
    paths = [
        write_point_cloud_ply(tmp_path / "binary.ply", pts),
        tmp_path / "ascii.ply",
        tmp_path / "cloud.obj",
        write_xyz(tmp_path / "cloud.xyz", pts, extra_cols=2),
        write_xyz(tmp_path / "cloud.pts", pts, header=len(pts)),
        tmp_path / "named.npz",
        tmp_path / "unnamed.npz",
    ]
    trimesh.PointCloud(pts).export(tmp_path / "ascii.ply", encoding="ascii")
    trimesh.PointCloud(pts).export(tmp_path / "cloud.obj")
    np.savez(tmp_path / "named.npz", colors=np.zeros((len(pts), 4)), points=pts)
    np.savez(tmp_path / "unnamed.npz", ids=np.arange(5), xyz=pts)
    for path in paths:
        scan = read_scan(path)
        assert scan.n_points == len(pts), path
        assert scan.points.dtype == np.float32
        np.testing.assert_allclose(scan.points, scan.into_pipeline(pts), atol=2e-6, err_msg=str(path))


def test_commas_and_comments_in_text_files(tmp_path):
    pts = body_points(3000)
    path = tmp_path / "c.xyz"
    path.write_text("# exported by scanner\n" + "".join(f"{a},{b},{c}\n" for a, b, c in pts))
    assert read_scan(path).n_points == len(pts)


def test_ply_with_extra_properties_and_doubles(tmp_path):
    pts = body_points(3000)
    path = tmp_path / "props.ply"
    header = ("ply\nformat ascii 1.0\ncomment from a scanner\nelement vertex %d\n"
              "property double x\nproperty double y\nproperty double z\n"
              "property float nx\nproperty float ny\nproperty float nz\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n" % len(pts))
    path.write_text(header + "".join(f"{a:.17g} {b:.17g} {c:.17g} 0 0 1 10 20 30\n" for a, b, c in pts))
    scan = read_scan(path)
    np.testing.assert_allclose(scan.points, scan.into_pipeline(pts), atol=1e-6)


def test_sha256_matches_hashlib(tmp_path):
    path = write_point_cloud_ply(tmp_path / "b.ply", body_points())
    assert sha256_file(path, chunk_size=1000) == hashlib.sha256(path.read_bytes()).hexdigest()
    assert read_scan(path).sha256 == hashlib.sha256(path.read_bytes()).hexdigest()


def test_write_point_cloud_ply_round_trips_float32_and_leaves_no_temp(tmp_path):
    pts = body_points(2000)
    path = write_point_cloud_ply(tmp_path / "sub" / "p.ply", pts)
    loaded = trimesh.load(path, process=False)
    np.testing.assert_array_equal(np.asarray(loaded.vertices), pts.astype(np.float32))
    assert [p.name for p in path.parent.iterdir()] == ["p.ply"]
    with pytest.raises(ValueError, match=r"\(P, 3\)"):
        write_point_cloud_ply(tmp_path / "bad.ply", np.zeros((4, 2)))


# ---------------------------------------------------------------- frame


def test_millimetres_are_detected_and_converted(tmp_path):
    pts = body_points()
    path = write_point_cloud_ply(tmp_path / "mm.ply", pts * 1000.0)
    scan = read_scan(path)
    assert scan.units == "mm"
    assert np.ptp(scan.points[:, 2]) == pytest.approx(HEIGHT, abs=1e-3)  # metres now
    np.testing.assert_allclose(np.diag(scan.to_pipeline)[:3], 1e-3)


def test_y_up_is_rotated_to_z_up(tmp_path):
    pts = body_points()
    path = write_point_cloud_ply(tmp_path / "yup.ply", z_up_to_y_up(pts))
    scan = read_scan(path)
    assert scan.up_axis == "y"
    floor = np.percentile(pts[:, 2], scan_io.FLOOR_PERCENTILE)
    np.testing.assert_allclose(scan.points, pts - [0, 0, floor], atol=1e-5)  # same body, same handedness
    assert np.linalg.det(scan.to_pipeline[:3, :3]) > 0


def test_floor_is_at_zero_despite_outliers_and_offset(tmp_path):
    pts = body_points() + [3.0, -2.0, 0.75]  # standing on a platform, off-centre
    pts[:3, 2] = 0.0  # three stray points far below the feet
    scan = read_scan(write_point_cloud_ply(tmp_path / "f.ply", pts))
    assert abs(np.percentile(scan.points[:, 2], scan_io.FLOOR_PERCENTILE)) < 1e-6
    assert np.median(scan.points[:, 2]) > 0.5  # the body, not the outliers, sets the floor
    assert scan.points[:, 2].min() < -0.5  # outliers kept, just below the floor
    np.testing.assert_allclose(scan.points[:, :2], pts[:, :2], atol=1e-5)  # x, y untouched


@pytest.mark.parametrize("scale, yup", [(1.0, False), (1000.0, False), (1000.0, True)])
def test_to_pipeline_and_from_pipeline_round_trip(tmp_path, scale, yup):
    pts = body_points() * scale + [10.0, 20.0, 30.0]
    raw = z_up_to_y_up(pts) if yup else pts
    path = write_point_cloud_ply(tmp_path / "r.ply", raw)
    scan = read_scan(path)
    file_pts = read_points(path)
    np.testing.assert_allclose(scan.from_pipeline(scan.points), file_pts, atol=1e-4 * scale)
    np.testing.assert_allclose(scan.into_pipeline(file_pts), scan.points, atol=1e-5)
    assert scan.to_pipeline.shape == (4, 4) and not scan.points.flags.writeable


def test_explicit_options_override_detection(tmp_path):
    pts = body_points()
    mm = write_point_cloud_ply(tmp_path / "mm.ply", pts * 1000)
    assert read_scan(mm, units="mm").units == "mm"
    err = assert_rejected(mm, "implausible_size", units="m")  # 1700 "metres"
    assert "m, outside 0.5-2.5 m" in str(err)
    metres = write_point_cloud_ply(tmp_path / "m.ply", pts)
    assert_rejected(metres, "implausible_size", units="mm")  # 1.7 mm
    yup = write_point_cloud_ply(tmp_path / "yup.ply", z_up_to_y_up(pts))
    assert_rejected(yup, "implausible_size", up_axis="z")  # body depth is not a height
    with pytest.raises(ConfigError, match="units"):
        read_scan(metres, units="cm")
    with pytest.raises(ConfigError, match="up_axis"):
        read_scan(metres, up_axis="x")


# ---------------------------------------------------------------- rejections


def test_unsupported_extension(tmp_path):
    path = tmp_path / "scan.foo"
    path.write_bytes(b"whatever")
    err = assert_rejected(path, "unreadable")
    assert ".ply" in str(err)  # says what would work


def test_missing_file(tmp_path):
    assert_rejected(tmp_path / "gone.ply", "unreadable")


def test_garbage_and_truncated_ply(tmp_path):
    garbage = tmp_path / "garbage.ply"
    garbage.write_bytes(np.random.default_rng(0).bytes(4000))
    assert_rejected(garbage, "unreadable")
    good = write_point_cloud_ply(tmp_path / "good.ply", body_points())
    truncated = tmp_path / "truncated.ply"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    err = assert_rejected(truncated, "unreadable")
    assert "re-export" in str(err)


def _ascii_ply(points, declared, faces=()):
    head = (f"ply\nformat ascii 1.0\ncomment made by hand\nelement vertex {declared}\nproperty float x\n"
            "property float y\nproperty float z\n")
    if faces:
        head += f"element face {len(faces)}\nproperty list uchar int vertex_indices\n"
    lines = [f"{x:.6f} {y:.6f} {z:.6f}" for x, y, z in points] + [f"3 {a} {b} {c}" for a, b, c in faces]
    return head + "end_header\n" + "\n".join(lines) + "\n"


def test_truncated_ascii_ply_is_unreadable(tmp_path):
    points = body_points(6000)
    whole = tmp_path / "whole.ply"
    whole.write_text(_ascii_ply(points, len(points)))
    assert read_scan(whole).n_points == len(points)  # a complete ASCII PLY is fine
    cut = tmp_path / "cut.ply"  # the header promises 100,000 vertices, 5,000 are there
    cut.write_text(_ascii_ply(points[:5000], 100_000))
    err = assert_rejected(cut, "unreadable")
    assert "truncated" in str(err) and "100000" in str(err) and "5000" in str(err)
    faces = tmp_path / "faces-cut.ply"  # every vertex there, the faces cut short
    faces.write_text(_ascii_ply(points, len(points), faces=[(0, 1, 2)] * 10).rsplit("3 0 1 2", 3)[0])
    assert "truncated" in str(assert_rejected(faces, "unreadable"))


def test_truncated_pts_and_off_are_unreadable(tmp_path):
    points = body_points(6000)
    pts = write_xyz(tmp_path / "cut.pts", points[:3000], header=len(points))
    assert "truncated" in str(assert_rejected(pts, "unreadable"))
    assert read_scan(write_xyz(tmp_path / "whole.pts", points, header=len(points))).n_points == len(points)
    off = tmp_path / "cut.off"
    off.write_text(f"OFF\n{len(points)} 0 0\n" + "\n".join(f"{x} {y} {z}" for x, y, z in points[:3000]) + "\n")
    assert_rejected(off, "unreadable")


def test_garbage_text_and_npz(tmp_path):
    xyz = tmp_path / "words.xyz"
    xyz.write_text("hello world again\nfoo bar baz\n")
    assert_rejected(xyz, "unreadable")
    binary = tmp_path / "binary.xyz"
    binary.write_bytes(b"\xff\xfe\x00" * 100)
    assert_rejected(binary, "unreadable")
    npz = tmp_path / "noarray.npz"
    np.savez(npz, a=np.zeros(10), b=np.zeros((4, 4)))
    err = assert_rejected(npz, "unreadable")
    assert "'points'" in str(err)


@pytest.mark.parametrize("name", ["empty.ply", "empty.xyz", "empty.npz"])
def test_zero_byte_file_is_empty(tmp_path, name):
    path = tmp_path / name
    path.write_bytes(b"")
    assert_rejected(path, "empty")


def test_ply_without_vertices_is_empty(tmp_path):
    path = write_point_cloud_ply(tmp_path / "novert.ply", np.zeros((0, 3)))
    assert_rejected(path, "empty")
    comments = tmp_path / "comments.xyz"
    comments.write_text("# nothing here\n\n")
    assert_rejected(comments, "empty")


def test_nan_rows(tmp_path):
    pts = body_points()
    pts[[5, 50]] = np.nan
    pts[7, 1] = np.inf
    err = assert_rejected(write_point_cloud_ply(tmp_path / "nan.ply", pts), "non_finite")
    assert "3 of" in str(err)
    assert_rejected(write_xyz(tmp_path / "nan.xyz", pts), "non_finite")


def test_too_few_points_with_configurable_minimum(tmp_path):
    path = write_point_cloud_ply(tmp_path / "few.ply", body_points(600)[:500])
    err = assert_rejected(path, "too_few_points")
    assert "500" in str(err) and "2000" in str(err)
    assert read_scan(path, min_points=100).n_points == 500


@pytest.mark.parametrize("scale", [10.0 / HEIGHT, 1.7e-3 / HEIGHT, 50.0])
def test_implausible_size(tmp_path, scale):
    path = write_point_cloud_ply(tmp_path / "odd.ply", body_points() * scale)  # 10 m, 1.7 mm, 85 m
    err = assert_rejected(path, "implausible_size")
    assert "metres" in str(err) and "millimetres" in str(err)


def test_registration_uses_a_bounded_deterministic_subsample():
    """Issue 16 (perf): whatever the scan size, registration sees at most MAX_REGISTRATION_POINTS points."""
    from bliss_core.subsample import MAX_REGISTRATION_POINTS, subsample_points

    small = body_points(6000)
    assert np.array_equal(subsample_points(small), small)  # a scan of the presets' size is used whole
    big = np.random.default_rng(1).normal(size=(MAX_REGISTRATION_POINTS * 3 + 7, 3)).astype(np.float32)
    a, b = subsample_points(big), subsample_points(big.copy())
    assert a.shape == (MAX_REGISTRATION_POINTS, 3) and np.array_equal(a, b)  # bounded and reproducible
    assert np.isin(a[:, 0], big[:, 0]).all()  # a subset of the scan's own points
