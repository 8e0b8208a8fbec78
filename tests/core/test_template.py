"""Invariants of the anny-7k template, its joint regressor, and LBS against Anny's own posing."""

import subprocess
import sys

import numpy as np
import open3d as o3d
import pytest
import torch
import trimesh

from bliss_core import skinning
from bliss_core.errors import TemplateError
from bliss_core.synth import global_transforms, sample_pose
from bliss_core.template import load_template, save_template
from bliss_core.template_build import TemplateBuildConfig, body_component, build_digest, template_path

from tests.conftest import DATA_ROOT


def surface_distance(points, verts, faces):
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(verts.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


def test_mesh_is_one_watertight_component_of_about_6900_vertices(template):
    mesh = trimesh.Trimesh(template.verts, template.faces, process=False)
    assert 6800 <= template.n_verts <= 7000
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert len(trimesh.graph.connected_components(mesh.face_adjacency)) == 1
    assert mesh.volume > 0  # outward normals
    assert len(np.unique(template.faces)) == template.n_verts  # no unreferenced vertex


def test_skinning_weights_are_a_partition_of_unity(template):
    assert template.weights.shape == (template.n_verts, template.n_joints)
    assert template.weights.min() >= 0
    np.testing.assert_allclose(template.weights.sum(1), 1.0, rtol=0, atol=1e-12)


def test_skeleton_is_a_tree_in_topological_order(template):
    parents = template.parents
    assert parents[0] == -1 and all(0 <= parents[c] < c for c in range(1, template.n_joints))
    assert len(set(template.bone_names)) == template.n_joints
    for bone in ("root", "spine01", "head", "upperarm01.L", "lowerarm01.R", "upperleg01.L", "lowerleg01.R"):
        assert bone in template.bone_names


def test_canonical_pose_is_a_t_pose_with_the_root_at_the_origin(template):
    joints = template.joints(template.verts)
    j = lambda name: joints[template.bone_index(name)]  # noqa: E731
    assert np.linalg.norm(j("root")) < 1e-3
    for side, sign in (("L", 1), ("R", -1)):
        shoulder, elbow, wrist = j(f"upperarm01.{side}"), j(f"lowerarm01.{side}"), j(f"wrist.{side}")
        assert sign * (wrist[0] - shoulder[0]) > 0.4  # the arm points along +-x...
        assert abs(wrist[2] - shoulder[2]) < 0.01 and abs(elbow[2] - shoulder[2]) < 0.01  # ...horizontally
    assert j("head")[2] > 0.5 > -0.5 > template.verts[:, 2].min()  # z up, metres
    head = template.verts[template.verts[:, 2] > j("neck01")[2]]
    assert head[:, 1].min() < j("head")[1] - 0.05  # the nose is in front (-y) of the head joint: facing -y


def test_from_anny_rows_are_barycentric_on_anny_body_faces(template, anny_bodies):
    m = template.from_anny.tocsr()
    assert m.shape == (template.n_verts, anny_bodies.n_verts)
    counts = np.diff(m.indptr)
    assert counts.min() >= 1 and counts.max() <= 3
    assert m.data.min() >= 0
    np.testing.assert_allclose(np.asarray(m.sum(1)).ravel(), 1.0, atol=1e-9)
    body_faces = body_component(anny_bodies.canonical(anny_bodies.mean_adult())["verts"][0], anny_bodies.faces)
    face_sets = {frozenset(f) for f in body_faces.tolist()}
    for row in range(0, template.n_verts, 97):
        cols = frozenset(m.indices[m.indptr[row]:m.indptr[row + 1]].tolist())
        assert any(cols <= f for f in face_sets if next(iter(cols)) in f)


def test_any_anny_body_in_any_pose_maps_onto_the_anny_surface(template, anny_bodies):
    shapes = anny_bodies.sample_shapes(3, seed=11)
    canon = anny_bodies.canonical(shapes)
    rng = np.random.default_rng(0)
    for k in range(3):
        pose = sample_pose(list(template.bone_names), rng)
        transforms = global_transforms(pose, canon["joints"][k], template.parents)
        posed = anny_bodies.posed(shapes.subset([k]), canon["bone_poses"][k:k + 1], transforms)[0]
        mapped = template.from_anny @ posed
        d = surface_distance(mapped, posed, anny_bodies.faces)
        assert d.max() < 1e-3  # within 1 mm of Anny's surface (exactly on it, up to float32)
        # and the template surface approximates Anny's: Anny's body vertices are near the template mesh
        body = np.unique(body_component(posed, anny_bodies.faces))
        approx = surface_distance(posed[body], mapped, template.faces)
        assert approx.mean() < 1e-3 and np.percentile(approx, 99) < 5e-3


def test_joint_regressor_is_accurate_on_unseen_bodies(template, built_template, anny_bodies):
    manifest = built_template[1]
    assert manifest["regressor_heldout_mean_mm"] < 1.0
    shapes = anny_bodies.sample_shapes(40, seed=12345)  # not the build's seed
    canon = anny_bodies.canonical(shapes)
    verts = np.stack([template.from_anny @ v for v in canon["verts"]])
    err = np.linalg.norm(template.joints(verts) - canon["joints"], axis=-1) * 1000
    print(f"joint regressor on 40 unseen bodies: mean {err.mean():.3f} mm, p99 {np.percentile(err, 99):.2f} mm")
    assert err.mean() < 1.0


def test_joint_regressor_does_not_amplify_vertex_noise(template):
    # joints of a registration must not jump when its vertices carry millimetre noise
    rng = np.random.default_rng(0)
    noise = rng.normal(0, 0.001, template.verts.shape)
    moved = np.linalg.norm(template.joints(template.verts + noise) - template.joints(template.verts), axis=1)
    assert moved.mean() < np.linalg.norm(noise, axis=1).mean()  # on average, joints move less than vertices
    assert moved.max() < 0.01


def test_joint_regressor_commutes_with_translation(template):
    shift = np.array([0.3, -1.2, 0.7])
    np.testing.assert_allclose(template.joints(template.verts + shift), template.joints(template.verts) + shift,
                               atol=1e-9)


def test_lbs_matches_anny_posing_through_from_anny(template, anny_bodies):
    shapes = anny_bodies.sample_shapes(4, seed=99)
    canon = anny_bodies.canonical(shapes)
    rng = np.random.default_rng(5)
    errors = []
    for k in range(4):
        pose = sample_pose(list(template.bone_names), rng)
        pose[-3:] = [0.2, -0.1, 0.95]
        transforms = global_transforms(pose, canon["joints"][k], template.parents)
        truth = template.from_anny @ anny_bodies.posed(shapes.subset([k]), canon["bone_poses"][k:k + 1], transforms)[0]
        ours = skinning.pose_verts(template.from_anny @ canon["verts"][k], pose, template.weights,
                                   template.joint_regressor, template.parents)
        errors.append(np.linalg.norm(ours - truth, axis=1) * 1000)
    err = np.concatenate(errors)
    print(f"LBS vs Anny posing: mean {err.mean():.2f} mm, p99 {np.percentile(err, 99):.1f} mm, max {err.max():.1f} mm")
    # Skinning blended template vertices is not identical to blending Anny's: a small difference remains,
    # concentrated at the shoulders where the A-pose rotates the arms 45 degrees from the T-pose.
    assert err.mean() < 2.0
    assert np.percentile(err, 99) < 25.0


def test_loading_does_not_import_anny_or_torch(built_template):
    """What keeps loading fast (its time: benchmarks/bm_foundation.py, a fresh process)."""
    code = ("import sys; from bliss_core.template import load_template; "
            f"t = load_template({str(template_path(DATA_ROOT))!r}); "
            "assert 'anny' not in sys.modules and 'torch' not in sys.modules, sorted(sys.modules); print(t.n_verts)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert int(out.stdout.strip()) == built_template[0].n_verts


def test_cached_template_is_reused_and_inputs_change_the_digest(built_template):
    from bliss_core.template_build import ensure_template, installed_anny_version

    again, manifest, built = ensure_template(DATA_ROOT, log=lambda *_: None)
    assert not built and manifest["digest"] == built_template[1]["digest"]
    np.testing.assert_array_equal(again.verts, built_template[0].verts)
    base = build_digest(TemplateBuildConfig(), installed_anny_version())
    assert build_digest(TemplateBuildConfig(target_verts=5000), installed_anny_version()) != base
    assert build_digest(TemplateBuildConfig(), "0.0.1") != base


def test_save_load_round_trip_and_corrupt_files(template, tmp_path):
    path = tmp_path / "t" / "template.npz"
    save_template(template, path, {"digest": template.digest})
    loaded = load_template(path)
    np.testing.assert_array_equal(loaded.verts, template.verts)
    assert (loaded.from_anny != template.from_anny).nnz == 0
    assert loaded.bone_names == template.bone_names
    path.write_bytes(b"not a zip file")
    with pytest.raises(TemplateError, match="unreadable.*bliss template build"):
        load_template(path)
    with pytest.raises(TemplateError, match="does not exist"):
        load_template(tmp_path / "missing.npz")


def test_a_pose_lowers_the_arms_and_spreads_the_legs(template):
    posed = skinning.pose_verts(template.verts, template.a_pose, template.weights, template.joint_regressor,
                                template.parents)
    aa, _ = skinning.unpack_pose(torch.as_tensor(template.a_pose[None]), template.n_joints)
    a = skinning.forward_kinematics(skinning.axis_angle_to_matrix(aa), torch.as_tensor(template.joints(template.verts)[None]),
                                    template.parents, torch.zeros(1, 3))[0].numpy()
    wrist = a[template.bone_index("wrist.L")] @ np.append(template.joints(template.verts)[template.bone_index("wrist.L")], 1)
    shoulder = template.joints(template.verts)[template.bone_index("upperarm01.L")]
    angle = np.degrees(np.arctan2(shoulder[2] - wrist[2], wrist[0] - shoulder[0]))
    assert 40 < angle < 50
    assert posed[:, 2].min() < template.verts[:, 2].min() + 0.02  # the feet stay on the ground
