"""The Poisson system of a source mesh, for Neural Jacobian Fields (NJF).

A network predicts one 3x3 matrix P_t per face t of a source mesh; the vertices are the least-squares
integration of these "Jacobians":

    X = argmin_X  sum_t area_t * || J_t(X) - P_t ||^2    <=>    L X = R vec(P),

with G the per-face gradient operator (3F x V), M the face areas repeated per gradient component (3F x 3F),
L = G^T M G the cotangent Laplacian and R = G^T M. L depends only on the source mesh, so `poisson_system`
builds the operators and one sparse Cholesky factorization once; `PoissonSolve` reuses that factor for the
forward solve and for the backward pass (L is symmetric: grad_P = R^T L^-1 grad_X). There is no gradient
into L.

Translation: L is singular (constants per connected component). One vertex per component is pinned to the
origin, the rest is solved for, and the result is centred (mean of the vertices = 0) or moved to a given
centroid. Translation is never learned; the relative offset of separate components cannot be encoded by
Jacobians at all, hence `expect_single_component=True` by default.

Conventions (used everywhere in this module):
- Jacobian of a vertex field X (V, 3) on face t: J_t[i, j] = dX_i / dx_j, i.e. row i is the gradient of
  coordinate i, in world coordinates. Rows lie in the face plane (the hat-function gradients do), so
  J_t of the source vertices is the tangent projector I - n_t n_t^T, and the normal component of a
  prediction (P_t n_t) drops out of the solve: identity matrices reproduce the source, R @ J rotates it.
- G's row 3t + k is component k of the gradient on face t: (G X).reshape(F, 3, 3)[t, k, i] = J_t[i, k].
- Tangent frame B_t (3, 2): orthonormal columns spanning face t's plane (b1 along the edge p0 -> p1,
  b2 = n x b1). The Jacobian loss compares P_t B_t with J_t B_t (`tangent_project`).

Dimension letters: V vertices, F faces, B batch (any leading dimensions written `...`).
"""

from __future__ import annotations

import atexit
import gc
import weakref

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.csgraph as csgraph
import scipy.sparse.linalg as spla
import torch
from torch.autograd.function import once_differentiable

from bliss_core.errors import ConfigError, MeshError

try:  # CHOLMOD through cholespy; SciPy's SuperLU (COLAMD ordering) when it is not installed
    import cholespy
except ImportError:  # pragma: no cover - cholespy is a dependency; the fallback is for odd installs
    cholespy = None

DEGENERATE_AREA = 1e-12
"""A face whose area is below DEGENERATE_AREA * (bounding-box diagonal)^2 counts as degenerate."""

BACKENDS = ("auto", "cholmod", "splu")


# --------------------------------------------------------------------------------------------------------
# Operators (array functions, NumPy / SciPy)


def face_areas_normals(verts: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Face areas (F,) and unnormalized normals N_t = (p1 - p0) x (p2 - p0), (F, 3), |N_t| = 2 area_t."""
    p = verts[faces]  # (F, 3 corners, 3)
    normals = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    return 0.5 * np.linalg.norm(normals, axis=1), normals


def hat_gradients(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Gradients of the hat functions on each face, (F, 3 corners, 3): row a = grad phi_a on face t.

    grad phi_a = N x e_a / |N|^2, with e_a the edge opposite corner a in counter-clockwise order
    (e_0 = p2 - p1, e_1 = p0 - p2, e_2 = p1 - p0); it lies in the face plane and grad phi_a . (p_a - p_b) = 1.
    """
    p = verts[faces]
    normals = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    edges = np.stack([p[:, 2] - p[:, 1], p[:, 0] - p[:, 2], p[:, 1] - p[:, 0]], axis=1)  # (F, 3, 3)
    return np.cross(normals[:, None, :], edges) / (normals * normals).sum(1)[:, None, None]


def gradient_operator(hat_grads: np.ndarray, faces: np.ndarray, n_verts: int) -> sp.csr_matrix:
    """G (3F, V): G[3t + k, faces[t, a]] = hat_grads[t, a, k]."""
    n_faces = len(faces)
    rows = np.broadcast_to(3 * np.arange(n_faces)[:, None, None] + np.arange(3), (n_faces, 3, 3))  # [t, a, k]
    cols = np.broadcast_to(faces[:, :, None], (n_faces, 3, 3))
    return sp.csr_matrix((hat_grads.ravel(), (rows.ravel(), cols.ravel())), shape=(3 * n_faces, n_verts))


def tangent_frames(normals: np.ndarray, verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Orthonormal tangent frames (F, 3, 2): columns b1 = unit(p1 - p0), b2 = unit normal x b1."""
    b1 = verts[faces[:, 1]] - verts[faces[:, 0]]
    b1 /= np.linalg.norm(b1, axis=1, keepdims=True)
    n = normals / np.linalg.norm(normals, axis=1, keepdims=True)
    return np.stack([b1, np.cross(n, b1)], axis=2)


# --------------------------------------------------------------------------------------------------------
# Mesh checks (what makes L singular or the factorization fail)


def _check_mesh(verts, faces) -> tuple[np.ndarray, np.ndarray]:
    verts = np.asarray(verts)
    faces = np.asarray(faces)
    if verts.ndim != 2 or verts.shape[1] != 3 or len(verts) < 3:
        raise MeshError(f"verts must have shape (V, 3) with V >= 3, got {verts.shape}; pass the mesh's vertex array.")
    if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
        raise MeshError(f"faces must have shape (F, 3) with F >= 1, got {faces.shape}; pass a triangle mesh.")
    if not np.issubdtype(faces.dtype, np.integer):
        raise MeshError(f"faces must hold integer vertex indices, got dtype {faces.dtype}; cast with .astype(int).")
    verts = verts.astype(np.float64)
    faces = faces.astype(np.int64)
    bad = ~np.isfinite(verts).all(axis=1)
    if bad.any():
        raise MeshError(f"{bad.sum()} vertices are not finite (NaN or inf), first: vertex {np.flatnonzero(bad)[0]}; "
                        "fix or remove them before building the Poisson system.")
    out = (faces < 0) | (faces >= len(verts))
    if out.any():
        t = np.flatnonzero(out.any(axis=1))[0]
        raise MeshError(f"face {t} = {faces[t].tolist()} indexes outside 0..{len(verts) - 1} ({len(verts)} vertices); "
                        "the faces do not belong to these vertices.")
    repeated = (faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 0] == faces[:, 2])
    if repeated.any():
        t = np.flatnonzero(repeated)[0]
        raise MeshError(f"{repeated.sum()} faces use a vertex twice, first: face {t} = {faces[t].tolist()}; "
                        "remove degenerate faces (trimesh: mesh.update_faces(mesh.nondegenerate_faces())).")
    _, first, counts = np.unique(np.sort(faces, axis=1), axis=0, return_index=True, return_counts=True)
    if (counts > 1).any():
        dup = np.sort(faces, axis=1)
        t0 = first[np.flatnonzero(counts > 1)[0]]
        t1 = np.flatnonzero((dup == dup[t0]).all(axis=1))[1]
        raise MeshError(f"{(counts - 1).sum()} duplicate faces (same three vertices), first: faces {t0} and {t1} = "
                        f"{faces[t0].tolist()}; remove duplicates (trimesh: mesh.update_faces(mesh.unique_faces())).")
    used = np.zeros(len(verts), dtype=bool)
    used[faces.ravel()] = True
    if not used.all():
        raise MeshError(f"{(~used).sum()} vertices are not used by any face, first: vertex {np.flatnonzero(~used)[0]}; "
                        "remove them (trimesh: mesh.remove_unreferenced_vertices()) or the Laplacian is singular.")
    areas, _ = face_areas_normals(verts, faces)
    diag2 = float(((verts.max(0) - verts.min(0)) ** 2).sum())
    flat = areas <= DEGENERATE_AREA * diag2
    if flat.any():
        t = np.flatnonzero(flat)[0]
        raise MeshError(f"{flat.sum()} faces have (near) zero area, first: face {t} = {faces[t].tolist()} "
                        f"(area {areas[t]:.3g}); remove or repair degenerate faces (collinear or coincident vertices).")
    return verts, faces


def connected_components(faces: np.ndarray, n_verts: int) -> tuple[int, np.ndarray]:
    """(number of components, per-vertex component labels (V,)) of the graph of face edges."""
    i = faces.ravel()
    j = np.roll(faces, 1, axis=1).ravel()
    adjacency = sp.coo_matrix((np.ones(len(i)), (i, j)), shape=(n_verts, n_verts))
    return csgraph.connected_components(adjacency, directed=False)


# --------------------------------------------------------------------------------------------------------
# Factorization of the pinned Laplacian


class _CholmodFactor:
    """Sparse Cholesky factor of a symmetric positive definite matrix (cholespy / CHOLMOD).

    Every factor is released at interpreter exit (`_release_native_solvers`): a cholespy solver still alive when
    its extension module is torn down makes nanobind print eight lines of "leaked instances" warnings at the end
    of every command (the factors live on in per-process model caches until then)."""

    backend = "cholmod"

    def __init__(self, A: sp.csr_matrix):
        self._solver = cholespy.CholeskySolverD(A.shape[0], A.indptr.astype(np.int32), A.indices.astype(np.int32),
                                                A.data.astype(np.float64), cholespy.MatrixType.CSR)
        _LIVE_FACTORS.add(self)

    def solve(self, b: np.ndarray) -> np.ndarray:
        """A^-1 b for b (n,) or (n, k), float64."""
        if self._solver is None:
            raise RuntimeError("this Poisson factor was released at interpreter exit")
        b = np.ascontiguousarray(b, dtype=np.float64)
        x = np.empty_like(b)
        self._solver.solve(b, x)
        return x


_LIVE_FACTORS: "weakref.WeakSet[_CholmodFactor]" = weakref.WeakSet()


@atexit.register
def _release_native_solvers() -> None:
    """Drop every live cholespy solver before the interpreter tears its module down (see _CholmodFactor)."""
    for factor in list(_LIVE_FACTORS):
        factor._solver = None
    gc.collect()


class _LUFactor:
    """Sparse LU factor (SciPy SuperLU, COLAMD ordering: MMD orderings are far slower on body meshes)."""

    backend = "splu"

    def __init__(self, A: sp.csr_matrix):
        self._lu = spla.splu(A.tocsc(), permc_spec="COLAMD")

    def solve(self, b: np.ndarray) -> np.ndarray:
        return self._lu.solve(np.asarray(b, dtype=np.float64))


def factorize(A: sp.csr_matrix, backend: str = "auto"):
    """Factor of the (pinned, positive definite) Laplacian; `.solve(b)` returns A^-1 b, `.backend` names it."""
    if backend not in BACKENDS:
        raise ConfigError(f"backend must be one of {BACKENDS}, got {backend!r}.")
    if backend == "cholmod" and cholespy is None:
        raise ConfigError("backend='cholmod' needs the cholespy package (pip install cholespy); or use 'splu'.")
    use_cholmod = backend == "cholmod" or (backend == "auto" and cholespy is not None)
    try:
        return _CholmodFactor(A) if use_cholmod else _LUFactor(A)
    except (ValueError, RuntimeError) as exc:
        raise MeshError(f"factorizing the mesh Laplacian failed ({exc}); the mesh is numerically degenerate "
                        "(slivers, folded or near-coincident faces): repair or remesh it.") from exc


# --------------------------------------------------------------------------------------------------------
# The system of one source mesh


@dataclass(frozen=True, eq=False)
class PoissonSystem:
    """Operators and the Laplacian factor of one source mesh. Build with `poisson_system`; read-only.

    verts (V, 3), faces (F, 3): the source mesh (float64 / int64 copies).
    hat_grads (F, 3, 3): hat_grads[t, a] = gradient of the hat function of corner a on face t.
    areas (F,): face areas. frames (F, 3, 2): orthonormal tangent frames B_t.
    G (3F, V) CSR: gradient operator. M (3F, 3F): diagonal, areas repeated per gradient component.
    L (V, V) CSR: cotangent Laplacian G^T M G. R (V, 3F) CSR: right-hand-side operator G^T M.
    labels (V,): connected component of each vertex. pins (C,): the pinned vertex of each component
    (its lowest index). free (V - C,): the other vertices.
    factor: one factorization of L[free][:, free], reused by every solve, forward and backward.
    """

    verts: np.ndarray = field(repr=False)
    faces: np.ndarray = field(repr=False)
    hat_grads: np.ndarray = field(repr=False)
    areas: np.ndarray = field(repr=False)
    frames: np.ndarray = field(repr=False)
    G: sp.csr_matrix = field(repr=False)
    M: sp.dia_matrix = field(repr=False)
    L: sp.csr_matrix = field(repr=False)
    R: sp.csr_matrix = field(repr=False)
    labels: np.ndarray = field(repr=False)
    pins: np.ndarray
    free: np.ndarray = field(repr=False)
    factor: object = field(repr=False)
    R_free: sp.csr_matrix = field(repr=False)  # R[free]: (V - C, 3F)
    R_free_T: sp.csr_matrix = field(repr=False)  # R[free]^T = M G[:, free]: (3F, V - C)

    @property
    def n_verts(self) -> int:
        return len(self.verts)

    @property
    def n_faces(self) -> int:
        return len(self.faces)

    @property
    def backend(self) -> str:
        return self.factor.backend


def poisson_system(verts, faces, *, expect_single_component: bool = True, backend: str = "auto") -> PoissonSystem:
    """Build G, M, L, R, tangent frames and the pinned-Laplacian factor of a source mesh (once per mesh).

    verts (V, 3) float, faces (F, 3) int. Raises MeshError (saying what is wrong and what to do) for
    non-finite vertices, out-of-range indices, faces that repeat a vertex, duplicate faces, unreferenced
    vertices, (near) zero-area faces, and several connected components when `expect_single_component`
    (pass False to pin one vertex per component; their relative offsets are then arbitrary).
    backend: "auto" (CHOLMOD via cholespy if installed, else SuperLU), "cholmod" or "splu".
    """
    verts, faces = _check_mesh(verts, faces)
    n_comp, labels = connected_components(faces, len(verts))
    if expect_single_component and n_comp > 1:
        sizes = sorted(np.bincount(labels).tolist(), reverse=True)[:8]
        raise MeshError(f"the mesh has {n_comp} connected components (vertex counts {sizes}) "
                        "where one is expected: Jacobians cannot encode the offsets between components. Use a "
                        "single-component template (drop eyes, tongue...: trimesh mesh.split(only_watertight=False)), "
                        "or pass expect_single_component=False to pin each component separately.")
    areas, normals = face_areas_normals(verts, faces)
    hat_grads = hat_gradients(verts, faces)
    G = gradient_operator(hat_grads, faces, len(verts))
    mass = np.repeat(areas, 3)  # M's diagonal: row 3t + k -> area_t
    M = sp.diags(mass)
    R = sp.csr_matrix(G.T.multiply(mass[None, :]))  # G^T M
    L = sp.csr_matrix(R @ G)
    pins = np.unique(labels, return_index=True)[1]  # lowest vertex index of each component
    free = np.setdiff1d(np.arange(len(verts)), pins)
    R_free = R[free]
    factor = factorize(sp.csr_matrix(L[free][:, free]), backend)
    return PoissonSystem(verts=verts, faces=faces, hat_grads=hat_grads, areas=areas,
                         frames=tangent_frames(normals, verts, faces), G=G, M=M, L=L, R=R, labels=labels,
                         pins=pins, free=free, factor=factor, R_free=R_free, R_free_T=sp.csr_matrix(R_free.T))


# --------------------------------------------------------------------------------------------------------
# Jacobians and the tangent restriction


def jacobians(system: PoissonSystem, verts):
    """Per-face Jacobians (..., F, 3, 3) of vertex fields (..., V, 3): J_t[i, j] = dX_i / dx_j.

    NumPy in, NumPy out; a torch tensor in gives a tensor out, differentiable with respect to `verts`.
    """
    _check_field(system, verts)
    # J[t, i, j] = sum_a X[faces[t, a], i] * hat_grads[t, a, j]
    if isinstance(verts, torch.Tensor):
        grads = torch.from_numpy(system.hat_grads).to(verts)
        return torch.einsum("...tai,taj->...tij", verts[..., torch.from_numpy(system.faces), :], grads)
    verts = np.asarray(verts)
    return np.einsum("...tai,taj->...tij", verts[..., system.faces, :], system.hat_grads)


def tangent_project(system: PoissonSystem, P):
    """P_t B_t (..., F, 3, 2) of Jacobians P (..., F, 3, 3): their action on each face's tangent plane.

    Compare tangent_project(system, P) with tangent_project(system, jacobians(system, X)) for the Jacobian
    loss. NumPy in, NumPy out; a tensor in gives a (differentiable) tensor out.
    """
    _check_jacobians(system, P)
    # (P B)[t, i, c] = sum_k P[t, i, k] B[t, k, c]: derivative of coordinate i along frame direction c
    if isinstance(P, torch.Tensor):
        return P @ torch.from_numpy(system.frames).to(P)
    return np.asarray(P) @ system.frames


# --------------------------------------------------------------------------------------------------------
# The solve and its adjoint (NumPy, float64)


def integrate(system: PoissonSystem, P: np.ndarray) -> np.ndarray:
    """Centred vertices (B, V, 3) solving L X = R vec(P) for Jacobians P (B, F, 3, 3), pins at 0 then centred."""
    n_batch, n_faces, n_verts = P.shape[0], system.n_faces, system.n_verts
    # q[3t + k, 3b + i] = P[b, t, i, k]: G's rows (face, gradient component) x (batch, coordinate)
    q = P.transpose(1, 3, 0, 2).reshape(3 * n_faces, 3 * n_batch)
    X = np.zeros((n_verts, 3 * n_batch))
    X[system.free] = system.factor.solve(system.R_free @ q)
    X -= X.mean(axis=0)
    return X.reshape(n_verts, n_batch, 3).transpose(1, 0, 2)  # (V, B, 3) -> (B, V, 3)


def integrate_adjoint(system: PoissonSystem, grad_X: np.ndarray) -> np.ndarray:
    """Gradient (B, F, 3, 3) with respect to P of a loss with gradient grad_X (B, V, 3) at integrate's output.

    integrate is X = C E L_ff^-1 R_free q (E: embed the free vertices, C: centring), so its adjoint is
    R_free^T L_ff^-1 E^T C grad_X: one more solve with the same factor.
    """
    n_batch, n_faces, n_verts = grad_X.shape[0], system.n_faces, system.n_verts
    g = grad_X.transpose(1, 0, 2).reshape(n_verts, 3 * n_batch)  # columns (batch, coordinate)
    g = g - g.mean(axis=0)  # C is symmetric
    q = system.R_free_T @ system.factor.solve(g[system.free])  # (3F, 3B)
    return q.reshape(n_faces, 3, n_batch, 3).transpose(2, 0, 3, 1)  # [t, k, b, i] -> [b, t, i, k]


class PoissonSolve(torch.autograd.Function):
    """Vertices (..., V, 3), centred, of predicted Jacobians P (..., F, 3, 3), float32 or float64.

    `PoissonSolve.apply(P, system)`. Solves in float64 with the system's cached factor and returns P's dtype
    and device. Backward: one more solve with the same factor; no gradient into the system.
    """

    @staticmethod
    def forward(ctx, P: torch.Tensor, system: PoissonSystem) -> torch.Tensor:
        ctx.system = system
        batch = P.shape[:-3]
        p = P.detach().to("cpu", torch.float64).reshape(-1, system.n_faces, 3, 3).numpy()
        X = integrate(system, p)
        return torch.from_numpy(X).to(P.device, P.dtype).reshape(*batch, system.n_verts, 3)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_X: torch.Tensor):
        system = ctx.system
        batch = grad_X.shape[:-2]
        g = grad_X.detach().to("cpu", torch.float64).reshape(-1, system.n_verts, 3).numpy()
        grad_P = integrate_adjoint(system, g)
        return torch.from_numpy(grad_P).to(grad_X.device, grad_X.dtype).reshape(*batch, system.n_faces, 3, 3), None


def solve_vertices(system: PoissonSystem, P, centroid=None) -> torch.Tensor:
    """Vertices (..., V, 3) integrating Jacobians P (..., F, 3, 3) (tensor or array; float32 or float64).

    The result is centred (mean of the vertices = 0), or has mean `centroid` ((3,) or (..., 3), broadcast
    over the batch; differentiable too). Differentiable with respect to P.
    """
    if not isinstance(P, torch.Tensor):
        P = torch.tensor(np.asarray(P))  # a copy: the caller's array may be read-only or shared
    _check_jacobians(system, P)
    X = PoissonSolve.apply(P, system)
    if centroid is not None:
        centroid = torch.as_tensor(centroid, dtype=X.dtype, device=X.device)
        if centroid.shape[-1:] != (3,):
            raise ValueError(f"centroid must have shape (3,) or (..., 3), got {tuple(centroid.shape)}.")
        X = X + centroid[..., None, :]
    return X


def _check_jacobians(system: PoissonSystem, P) -> None:
    shape = tuple(P.shape)
    if len(shape) < 3 or shape[-3:] != (system.n_faces, 3, 3):
        raise ValueError(f"Jacobians must have shape (..., F, 3, 3) with F = {system.n_faces} faces of the source "
                         f"mesh, got {shape}.")
    if isinstance(P, torch.Tensor) and not P.is_floating_point():
        raise ValueError(f"Jacobians must be float32 or float64, got {P.dtype}.")


def _check_field(system: PoissonSystem, verts) -> None:
    shape = tuple(verts.shape)
    if len(shape) < 2 or shape[-2:] != (system.n_verts, 3):
        raise ValueError(f"vertex fields must have shape (..., V, 3) with V = {system.n_verts} vertices of the "
                         f"source mesh, got {shape}.")
