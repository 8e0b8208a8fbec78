"""The body model that g fits (`FitModel`), its state, its evaluation and the parameter update.

The model: X0(beta) = mean + sum_k beta_k sigma_k c_k (whitened betas) + sum_e l_e s L_e, posed by LBS with
the template's skeleton. L_e (`segment_length_fields`) lengthens segment e of the profile's `length_segments`
by one metre, s = `FitConfig.bone_length_sd` and l_e its whitened length change: proportions that a space of a
few registrations does not span (g on the demo's eval scans: 1.89 -> 1.64 cm centred, docs/BENCHMARKS.md).
Only the bones that matter for a scan are optimized (the template profile's `fit_bones`: `FIT_BONES` for the
body, neck, head and jaw for `anny-head`); every other bone keeps a zero local rotation, so it moves rigidly with
its nearest optimized ancestor, and its skinning weight is summed into that ancestor's group: skinning becomes a
(V x G) weight matrix over G groups (20 for the body, 6 for the head).

A state (`_State`) holds the G bones' local rotations, the root translation and the betas; `_evaluate` poses it.
Parameter updates of a bone are rotations delta (axis-angle, world axes) about its current posed joint,
applied to its whole subtree (`_apply_step`): d v / d delta_b = -[u_b]_x with
u_b = sum_{g in subtree(b)} w_g(v) (A_g v - p_b) (the Jacobian rows of `fit_energy`).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from bliss_core.errors import TemplateError
from bliss_core.fit_config import FitConfig
from bliss_core.shape_space import ShapeSpace
from bliss_core.template import Template
from bliss_core.template_profile import BODY, profile_of

FIT_BONES = BODY.fit_bones  # the body's (anny-7k); a template's own are `profile_of(template.name).fit_bones`


@dataclass
class FitModel:
    """Everything about (template, shape space) that the fit needs, precomputed once per round."""

    template: Template
    space: ShapeSpace
    config: FitConfig = field(default_factory=FitConfig)

    def __post_init__(self):
        t, s = self.template, self.space
        if s.mean.shape != (t.n_verts, 3):
            raise TemplateError(f"shape space has {s.mean.shape[0]} vertices, template {t.name!r} has {t.n_verts}: "
                                "they must share the template's topology")
        names = list(t.bone_names)
        self.profile = profile_of(t.name)
        self.fit_bones = self.profile.fit_bones
        missing = [b for b in self.fit_bones if b not in names]
        if missing:
            raise TemplateError(f"template {t.name!r} has no bone(s) {missing} that g fits ({self.profile.subject} "
                                f"profile); name the template after a built-in one whose skeleton it has")
        self.bones = np.array([names.index(b) for b in self.fit_bones])
        # group of each of the J bones: its nearest optimized ancestor (or itself)
        is_fit = {int(b): g for g, b in enumerate(self.bones)}
        group = np.empty(t.n_joints, dtype=np.int64)
        for j in range(t.n_joints):
            a = j
            while a not in is_fit:
                a = int(t.parents[a])
            group[j] = is_fit[a]
        self.parent = np.array([-1] + [int(group[t.parents[b]]) for b in self.bones[1:]])
        n_groups = len(self.bones)
        self.weights = np.zeros((t.n_verts, n_groups))
        for j in range(t.n_joints):
            self.weights[:, group[j]] += t.weights[:, j]
        if any(self.parent[g] >= g for g in range(1, n_groups)):
            raise TemplateError(f"the fitted bones must list every bone after its parent (template {t.name!r})")
        # in_subtree[b, g]: group g moves with bone b
        self.in_subtree = np.eye(n_groups, dtype=bool)
        for g in range(n_groups):
            a = self.parent[g]
            while a >= 0:
                self.in_subtree[a, g] = True
                a = self.parent[a]
        self.subtree_weights = subtree_sums(self.parent, self.weights.T)  # (G, V): sum of w_g over b's subtree
        # shape: X0 = mean + basis @ betas, joints likewise (the regressor is linear); the betas are the space's
        # K whitened coefficients, then the profile's segment lengths in units of `bone_length_sd`
        k = s.n_components
        self.basis = (s.components * s.stddev[:, None]).T.reshape(t.n_verts, 3, k)  # (V, 3, K)
        if self.config.bone_length_sd is not None and self.profile.length_segments:
            self.basis = np.concatenate([self.basis, self.config.bone_length_sd * segment_length_fields(self)],
                                        axis=2)
        regressor = t.joint_regressor[self.bones]
        self.mean = s.mean  # (V, 3) the shape at betas = 0
        self.joint_mean = np.asarray(regressor @ s.mean)  # (G, 3)
        self.joint_basis = np.stack([regressor @ self.basis[:, :, i] for i in range(self.n_shape)], axis=-1)
        a_pose = t.a_pose[: t.n_joints * 3].reshape(t.n_joints, 3)[self.bones]
        self.a_pose_rot = Rotation.from_rotvec(a_pose).as_matrix()  # (G, 3, 3)
        self.a_pose_aa = a_pose
        self.is_trunk = np.array([b.startswith(self.profile.trunk_prefixes) for b in self.fit_bones])
        self.faces = t.faces
        self.vertex_faces = incidence(t.faces, t.n_verts)

    @property
    def n_shape(self) -> int:
        """Shape parameters (betas): the space's K components, then the profile's segment lengths, if fitted."""
        return self.basis.shape[-1]

    def of_vertices(self, index: np.ndarray) -> "FitModel":
        """A shallow copy whose per-vertex arrays hold the vertices `index` only: the energy and its Jacobian
        at a subset of the model (`_Posed.of_vertices`). It cannot be evaluated (normals need the whole mesh)."""
        m = copy.copy(self)
        m.mean, m.basis, m.weights = self.mean[index], self.basis[index], self.weights[index]
        m.subtree_weights = self.subtree_weights[:, index]
        m.faces = m.vertex_faces = None
        return m


def segment_length_fields(m: FitModel) -> np.ndarray:
    """(V, 3, E) canonical displacement per metre of lengthening of each segment (bone b, far joint c) of the
    profile's `length_segments`, on the space's mean shape: along the unit axis a from b's joint p to c, a vertex
    of b's group moves by its position along the segment, clip((x - p) . a / |c - p|, 0, 1), blended by its
    weight w_b, and a vertex beyond (b's subtree) by the whole metre. Needs the model's grouped skinning weights
    and their subtree sums (set before its shape basis)."""
    mean = m.space.mean
    joints = np.asarray(m.template.joint_regressor @ mean)  # (J, 3) every joint of the template
    names = list(m.template.bone_names)
    fields = []
    for bone, far in m.profile.length_segments:
        g = list(m.fit_bones).index(bone)
        p, c = joints[names.index(bone)], joints[names.index(far)]
        length = float(np.linalg.norm(c - p))
        axis = (c - p) / length
        along = np.clip((mean - p) @ axis / length, 0.0, 1.0)
        moved = m.weights[:, g] * along + (m.subtree_weights[g] - m.weights[:, g])  # (V,)
        fields.append(moved[:, None] * axis)
    return np.stack(fields, axis=-1)


def subtree_sums(parent: np.ndarray, per_group: np.ndarray) -> np.ndarray:
    """(G, ...) -> (G, ...): for each bone b, the sum of `per_group` over the groups that move with it (b and its
    descendants). `parent[g] < g`: one pass from the leaves up (cheaper than a (G x G) product with in_subtree)."""
    out = np.array(per_group, dtype=np.float64, copy=True)
    for g in range(len(out) - 1, 0, -1):
        out[parent[g]] += out[g]
    return out


# ---- model evaluation --------------------------------------------------------------------------------------


def _chain(m: FitModel, rot: np.ndarray, joints: np.ndarray, transl: np.ndarray):
    """Global rotations (G,3,3) and translations (G,3) of the optimized bones (see `skinning`)."""
    glob_r = np.empty_like(rot)
    glob_t = np.empty((len(rot), 3))
    for g in range(len(rot)):
        local_t = joints[g] - rot[g] @ joints[g]
        p = m.parent[g]
        if p < 0:
            glob_r[g], glob_t[g] = rot[g], local_t + transl
        else:
            glob_r[g] = glob_r[p] @ rot[g]
            glob_t[g] = glob_r[p] @ local_t + glob_t[p]
    return glob_r, glob_t


def vertex_normals(verts: np.ndarray, faces: np.ndarray, vertex_faces=None) -> np.ndarray:
    """Area-weighted unit vertex normals (V, 3); `vertex_faces` (V x F incidence, sparse) speeds it up."""
    fn = np.cross(verts[faces[:, 1]] - verts[faces[:, 0]], verts[faces[:, 2]] - verts[faces[:, 0]])
    if vertex_faces is None:
        vertex_faces = incidence(faces, len(verts))
    n = vertex_faces @ fn
    return n / np.linalg.norm(n, axis=1, keepdims=True).clip(1e-12)


def incidence(faces: np.ndarray, n_verts: int):
    """Sparse (V, F) matrix with a 1 where vertex v is a corner of face f."""
    import scipy.sparse as sp

    cols = np.repeat(np.arange(len(faces)), 3)
    return sp.csr_matrix((np.ones(faces.size), (faces.ravel(), cols)), shape=(n_verts, len(faces)))


@dataclass
class _State:
    rot: np.ndarray  # (G, 3, 3) local rotations of the optimized bones
    transl: np.ndarray  # (3,)
    betas: np.ndarray  # (FitModel.n_shape,): the space's K, then the segment lengths'

    def copy(self) -> "_State":
        return _State(self.rot.copy(), self.transl.copy(), self.betas.copy())


@dataclass
class _Posed:
    verts: np.ndarray  # (V, 3)
    x0: np.ndarray  # (V, 3) the canonical vertices that were posed
    blended: np.ndarray  # (V, 3, 3) sum_g w_g(v) R_g
    glob_r: np.ndarray
    glob_t: np.ndarray
    joints_posed: np.ndarray  # (G, 3)
    joints: np.ndarray  # (G, 3) canonical
    normals: np.ndarray

    def of_vertices(self, index: np.ndarray) -> "_Posed":
        """The same posed model at the vertices `index` only (see `FitModel.of_vertices`)."""
        return _Posed(self.verts[index], self.x0[index], self.blended[index], self.glob_r, self.glob_t,
                      self.joints_posed, self.joints, self.normals[index])


def _evaluate(m: FitModel, s: _State) -> _Posed:
    x0 = m.mean + m.basis @ s.betas
    joints = m.joint_mean + m.joint_basis @ s.betas
    glob_r, glob_t = _chain(m, s.rot, joints, s.transl)
    # LBS: v = sum_g w_g(v) (R_g x0_v + t_g) = (sum_g w_g(v) R_g) x0_v + sum_g w_g(v) t_g
    blended = (m.weights @ glob_r.reshape(len(glob_r), 9)).reshape(-1, 3, 3)
    verts = np.einsum("vij,vj->vi", blended, x0) + m.weights @ glob_t
    joints_posed = np.einsum("gij,gj->gi", glob_r, joints) + glob_t
    return _Posed(verts, x0, blended, glob_r, glob_t, joints_posed, joints,
                  vertex_normals(verts, m.faces, m.vertex_faces))


def _posed_subset(m: FitModel, s: _State, index: np.ndarray) -> np.ndarray:
    """Posed positions of the model vertices `index` (no normals: a cheap `_evaluate` for scoring)."""
    x0 = m.mean[index] + m.basis[index] @ s.betas
    glob_r, glob_t = _chain(m, s.rot, m.joint_mean + m.joint_basis @ s.betas, s.transl)
    return np.einsum("vg,gvi->vi", m.weights[index], x0 @ glob_r.transpose(0, 2, 1) + glob_t[:, None])


# ---- derivatives and the parameter update ------------------------------------------------------------------


def _translation_shape_derivative(m: FitModel, posed: _Posed) -> np.ndarray:
    """d t_g / d beta (G, 3, K): t_g = t + sum_{c on the path to g} (R_parent(c) - R_c) j_c, joints linear in beta."""
    return _translation_shape_derivative_of(m, posed.glob_r)


def _translation_shape_derivative_of(m: FitModel, glob_r: np.ndarray) -> np.ndarray:
    n_groups = len(m.bones)
    eye = np.eye(3)
    contrib = np.empty((n_groups, 3, m.joint_basis.shape[-1]))
    for c in range(n_groups):
        parent_r = eye if m.parent[c] < 0 else glob_r[m.parent[c]]
        contrib[c] = (parent_r - glob_r[c]) @ m.joint_basis[c]
    # sum over ancestors-or-self of g
    return np.einsum("cg,cik->gik", m.in_subtree.astype(float), contrib)


def _rotation_log(r: np.ndarray) -> np.ndarray:
    return Rotation.from_matrix(r).as_rotvec()


def _apply_step(m: FitModel, s: _State, posed: _Posed, step: np.ndarray) -> _State:
    """New state after translation and world-axis rotation increments about the posed joints."""
    n_groups = len(m.bones)
    out = s.copy()
    out.transl = s.transl + step[:3]
    deltas = Rotation.from_rotvec(step[3:3 + 3 * n_groups].reshape(n_groups, 3)).as_matrix()
    for b in range(n_groups):
        parent_r = np.eye(3) if m.parent[b] < 0 else posed.glob_r[m.parent[b]]
        # R_b <- G_parent^T R(delta) G_parent R_b: a world rotation about the posed joint (see module doc)
        out.rot[b] = parent_r.T @ deltas[b] @ parent_r @ s.rot[b]
    # a root rotation about the posed root joint p0 = t + j0 keeps t unchanged (the joint is the pivot)
    out.betas = s.betas + step[3 + 3 * n_groups:]
    return out
