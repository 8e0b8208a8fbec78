"""bliss_core.deformers and bliss_core.register: the deformers' contract and the per-scan path's posing."""

import numpy as np

from bliss_core.deformers import NoDeformer
from bliss_core.register import pose_registration


def test_a_canonical_shift_with_the_opposite_root_translation_poses_the_same(template):
    """The NJF deformer moves the pose's root translation back by the shift of X' that its pose correction makes:
    a pure shift of X' with the opposite root translation poses to the same mesh (the joints move with X')."""
    rng = np.random.default_rng(3)
    pose = np.concatenate([0.2 * rng.standard_normal(3 * template.n_joints), [0.1, -0.2, 0.9]])
    shift = np.array([0.012, -0.008, 0.015])
    moved = pose.copy()
    moved[-3:] -= shift
    before = pose_registration(template, template.verts, pose)
    after = pose_registration(template, template.verts + shift, moved)
    np.testing.assert_allclose(after, before, atol=1e-9)
    assert np.abs(pose_registration(template, template.verts + shift, pose) - before).max() > 0.01  # without it


def test_no_deformer_returns_x0_and_the_pose_unchanged(template):
    pose = np.zeros(3 * template.n_joints + 3)
    out = NoDeformer().deform(template, template.verts, pose, template.verts)
    assert out.verts is template.verts and out.pose is pose and out.posed is None
    assert NoDeformer().name == "none" and NoDeformer().version is None
