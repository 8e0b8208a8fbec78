"""Forward kinematics and linear blend skinning (LBS) of the template, in torch.

A pose is J axis-angle rotations plus a root translation, flattened to a vector of J*3 + 3 numbers
(`pack_pose` / `unpack_pose`). Each rotation turns the joint's subtree about the joint, in the axes of the
canonical frame (z up, the body facing -y), applied after its parent's: with canonical joints j,

    A_root = [R_root | t + j_root - R_root j_root],    A_c = A_parent(c) [R_c | j_c - R_c j_c],

and a canonical vertex x is posed as  x' = sum_j W[x, j] A_j x  (LBS). The zero pose is the identity.
"""

from __future__ import annotations

import numpy as np
import torch


def pack_pose(rotations, translation) -> np.ndarray:
    """(…, J, 3) axis-angle and (…, 3) translation -> (…, J*3 + 3) pose vector."""
    rotations, translation = np.asarray(rotations), np.asarray(translation)
    return np.concatenate([rotations.reshape(*rotations.shape[:-2], -1), translation], axis=-1)


def unpack_pose(pose, n_joints: int):
    """(…, J*3 + 3) pose vector -> ((…, J, 3) axis-angle, (…, 3) translation); works on numpy and torch."""
    return pose[..., : n_joints * 3].reshape(*pose.shape[:-1], n_joints, 3), pose[..., n_joints * 3:]


def axis_angle_to_matrix(aa: torch.Tensor) -> torch.Tensor:
    """Rodrigues: (…, 3) axis-angle -> (…, 3, 3) rotation; smooth at zero (Taylor series below 1e-4 rad)."""
    theta2 = (aa * aa).sum(-1, keepdim=True)[..., None]  # (…, 1, 1)
    theta = theta2.clamp_min(1e-16).sqrt()
    small = theta2 < 1e-8
    # sin(t)/t and (1 - cos t)/t^2 with their series near 0
    a = torch.where(small, 1 - theta2 / 6, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(theta)) / theta2.clamp_min(1e-16))
    x, y, z = aa.unbind(-1)
    zero = torch.zeros_like(x)
    k = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).reshape(*aa.shape[:-1], 3, 3)
    eye = torch.eye(3, dtype=aa.dtype, device=aa.device)
    return eye + a * k + b * (k @ k)


def matrix_to_axis_angle(rot: np.ndarray) -> np.ndarray:
    """(…, 3, 3) rotation -> (…, 3) axis-angle (numpy, via scipy)."""
    from scipy.spatial.transform import Rotation

    shape = rot.shape[:-2]
    return Rotation.from_matrix(rot.reshape(-1, 3, 3)).as_rotvec().reshape(*shape, 3)


def forward_kinematics(rotations: torch.Tensor, joints: torch.Tensor, parents, translation: torch.Tensor) -> torch.Tensor:
    """Global rigid transforms of every bone.

    rotations (B, J, 3, 3), joints (B, J, 3) canonical joint positions, parents (J,) with parents[c] < c and
    parents[0] = -1, translation (B, 3). Returns A (B, J, 4, 4).
    """
    batch, n_joints = rotations.shape[:2]
    # local[c] = [R_c | j_c - R_c j_c]: rotation about the joint
    local_t = joints - (rotations @ joints[..., None])[..., 0]
    local = torch.zeros(batch, n_joints, 4, 4, dtype=rotations.dtype, device=rotations.device)
    local[..., :3, :3] = rotations
    local[..., :3, 3] = local_t
    local[..., 3, 3] = 1.0
    local[:, 0, :3, 3] = local[:, 0, :3, 3] + translation
    chain = [local[:, 0]]
    for c in range(1, n_joints):
        chain.append(chain[int(parents[c])] @ local[:, c])
    return torch.stack(chain, dim=1)


def lbs(verts: torch.Tensor, weights: torch.Tensor, transforms: torch.Tensor) -> torch.Tensor:
    """Linear blend skinning: verts (B, V, 3), weights (V, J), transforms (B, J, 4, 4) -> (B, V, 3)."""
    batch, n_joints = transforms.shape[:2]
    # blended[b, v] = sum_j W[v, j] A[b, j]   (the top 3x4 block)
    blended = torch.einsum("vj,bjk->bvk", weights, transforms[:, :, :3, :].reshape(batch, n_joints, 12))
    blended = blended.reshape(batch, -1, 3, 4)
    return (blended[..., :3] @ verts[..., None])[..., 0] + blended[..., 3]


def pose_verts(verts, pose, weights, joint_regressor, parents) -> np.ndarray:
    """Pose canonical vertex sets with pose vectors (numpy convenience; joints regressed from the vertices).

    verts (B, V, 3) or (V, 3), pose (B, J*3+3) or (J*3+3,), weights (V, J), joint_regressor (J, V) dense or
    scipy sparse. Returns posed vertices with the shape of `verts`.
    """
    single = np.ndim(verts) == 2
    verts = np.asarray(verts)[None] if single else np.asarray(verts)
    pose = np.asarray(pose)[None] if single else np.asarray(pose)
    joints = np.stack([joint_regressor @ v for v in verts])
    t = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float64)  # noqa: E731
    aa, transl = unpack_pose(t(pose), len(parents))
    transforms = forward_kinematics(axis_angle_to_matrix(aa), t(joints), parents, transl)
    out = lbs(t(verts), t(weights), transforms).numpy()
    return out[0] if single else out


def global_transforms(canonical_verts, pose, joint_regressor, parents) -> np.ndarray:
    """Bone transforms A (J, 4, 4) of a pose vector, joints regressed from canonical vertices (V, 3)."""
    joints = np.asarray(joint_regressor @ np.asarray(canonical_verts))
    t = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float64))  # noqa: E731
    aa, transl = unpack_pose(t(pose)[None], len(parents))
    return forward_kinematics(axis_angle_to_matrix(aa), t(joints)[None], parents, transl)[0].numpy()


def unpose_points(points, canonical_verts, pose, weights, joint_regressor, parents) -> np.ndarray:
    """Inverse skinning: scan points (P, 3) posed by `pose` back into the canonical frame.

    Each point takes the skinning weights of its nearest posed vertex; with T = sum_j W[v, j] A_j that
    vertex's blended transform, the canonical point is T^-1 p. Exact for points on the posed surface at a
    vertex; a good approximation elsewhere (weights vary slowly).
    """
    from pykdtree.kdtree import KDTree

    points = np.asarray(points, dtype=np.float64)
    transforms = global_transforms(canonical_verts, pose, joint_regressor, parents)
    # blended[v] = sum_j W[v, j] A_j (top 3x4 block)
    blended = np.einsum("vj,jk->vk", weights, transforms[:, :3, :].reshape(len(parents), 12)).reshape(-1, 3, 4)
    posed = (blended[..., :3] @ np.asarray(canonical_verts)[..., None])[..., 0] + blended[..., 3]
    _, nearest = KDTree(posed).query(points, k=1)
    t = blended[nearest]
    return np.linalg.solve(t[..., :3], (points - t[..., 3])[..., None])[..., 0]
