"""Forward kinematics and LBS: identities, rotations, and locality."""

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from bliss_core import skinning


def test_axis_angle_matches_scipy_including_near_zero():
    rng = np.random.default_rng(0)
    aa = np.concatenate([rng.normal(0, 1.0, (50, 3)), rng.normal(0, 1e-6, (5, 3)), np.zeros((1, 3))])
    ours = skinning.axis_angle_to_matrix(torch.as_tensor(aa)).numpy()
    np.testing.assert_allclose(ours, Rotation.from_rotvec(aa).as_matrix(), atol=1e-12)
    inside = np.linalg.norm(aa, axis=1) < np.pi  # axis-angle is unique below pi
    np.testing.assert_allclose(skinning.matrix_to_axis_angle(ours[inside]), aa[inside], atol=1e-9)


def test_axis_angle_gradient_is_finite_at_zero():
    aa = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    skinning.axis_angle_to_matrix(aa).sum().backward()
    assert torch.isfinite(aa.grad).all()


def test_pose_vector_round_trip():
    rot, tr = np.arange(12.0).reshape(4, 3), np.array([1.0, 2.0, 3.0])
    r2, t2 = skinning.unpack_pose(skinning.pack_pose(rot, tr), 4)
    np.testing.assert_array_equal(r2, rot) and np.testing.assert_array_equal(t2, tr)


def test_zero_pose_is_the_identity(template):
    posed = skinning.pose_verts(template.verts, np.zeros(template.n_joints * 3 + 3), template.weights,
                                template.joint_regressor, template.parents)
    np.testing.assert_allclose(posed, template.verts, rtol=0, atol=1e-12)


def test_root_translation_and_rotation_move_the_body_rigidly(template):
    pose = np.zeros(template.n_joints * 3 + 3)
    pose[2] = 0.7  # root yaw
    pose[-3:] = [0.1, -0.2, 0.3]
    posed = skinning.pose_verts(template.verts, pose, template.weights, template.joint_regressor, template.parents)
    root = template.joints(template.verts)[0]
    expected = (template.verts - root) @ Rotation.from_rotvec([0, 0, 0.7]).as_matrix().T + root + pose[-3:]
    np.testing.assert_allclose(posed, expected, rtol=0, atol=1e-9)


def test_a_joint_rotation_moves_only_skin_attached_to_its_subtree(template):
    elbow = template.bone_index("lowerarm01.L")
    subtree = {elbow}
    for c in range(template.n_joints):
        if template.parents[c] in subtree:
            subtree.add(c)
    pose = np.zeros(template.n_joints * 3 + 3)
    pose[elbow * 3 + 2] = -0.8  # bend the left elbow
    posed = skinning.pose_verts(template.verts, pose, template.weights, template.joint_regressor, template.parents)
    moved = np.linalg.norm(posed - template.verts, axis=1) > 1e-9
    attached = template.weights[:, sorted(subtree)].sum(1) > 0
    assert moved.any()
    np.testing.assert_array_equal(moved, attached)
    # the hand swings forward (-y) about the elbow, keeping its distance to it
    hand = template.bone_index("wrist.L")
    hand_verts = template.weights[:, hand] > 0.99
    assert (posed[hand_verts, 1] < template.verts[hand_verts, 1] - 0.1).all()


def test_batched_and_single_posing_agree(template):
    rng = np.random.default_rng(1)
    poses = rng.normal(0, 0.1, (3, template.n_joints * 3 + 3))
    verts = template.verts[None] + rng.normal(0, 0.002, (3, template.n_verts, 3))
    batched = skinning.pose_verts(verts, poses, template.weights, template.joint_regressor, template.parents)
    for k in range(3):
        single = skinning.pose_verts(verts[k], poses[k], template.weights, template.joint_regressor, template.parents)
        np.testing.assert_allclose(batched[k], single, rtol=0, atol=1e-12)


def test_pose_then_unpose_returns_the_input(template):
    rng = np.random.default_rng(2)
    from bliss_core.synth import sample_pose

    pose = sample_pose(list(template.bone_names), rng)
    pose[-3:] = [0.3, 0.1, 0.9]
    posed = skinning.pose_verts(template.verts, pose, template.weights, template.joint_regressor, template.parents)
    back = skinning.unpose_points(posed, template.verts, pose, template.weights, template.joint_regressor,
                                  template.parents)
    np.testing.assert_allclose(back, template.verts, rtol=0, atol=1e-9)
    # points slightly off the surface come back close to where they started
    offset = rng.normal(0, 0.002, posed.shape)
    near = skinning.unpose_points(posed + offset, template.verts, pose, template.weights,
                                  template.joint_regressor, template.parents)
    assert np.median(np.linalg.norm(near - template.verts, axis=1)) < 0.004
