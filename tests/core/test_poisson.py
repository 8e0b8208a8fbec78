"""bliss_core.poisson: operators against naive oracles, solve invariants, gradients, mesh errors, factor reuse."""

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial.transform import Rotation

from bliss_core import poisson as po
from bliss_core.errors import MeshError

# ---- input builders (also used by benchmarks/bm_poisson.py) -------------------------------------------------


def icosphere(subdivisions: int = 1, offset=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """(verts (V, 3), faces (F, 3)) of a unit icosphere, slightly irregular so that cotangents differ."""
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions)
    rng = np.random.default_rng(subdivisions)
    verts = mesh.vertices * (1.0 + 0.1 * rng.random((len(mesh.vertices), 1))) + np.asarray(offset)
    return verts, np.asarray(mesh.faces, dtype=np.int64)


def random_jacobians(system: po.PoissonSystem, batch=(), seed: int = 0, scale: float = 0.3) -> np.ndarray:
    """Source Jacobians plus a random perturbation, (*batch, F, 3, 3) float64."""
    rng = np.random.default_rng(seed)
    J = po.jacobians(system, system.verts)
    return J + scale * rng.standard_normal((*batch, system.n_faces, 3, 3))


def centred(verts: np.ndarray) -> np.ndarray:
    return verts - verts.mean(axis=-2, keepdims=True)


def rel_err(got, want) -> float:
    got, want = np.asarray(got, dtype=np.float64), np.asarray(want, dtype=np.float64)
    return float(np.abs(got - want).max() / np.abs(want).max())


@pytest.fixture(scope="module")
def body(template):
    """The Poisson system of the default template (one component)."""
    return po.poisson_system(template.verts, template.faces)


@pytest.fixture(scope="module")
def sphere():
    return po.poisson_system(*icosphere(1))


# ---- operators against naive oracles -----------------------------------------------------------------------


def naive_jacobians(verts, faces, X):
    """Per face, solve J [e1 e2 n] = [d1 d2 0] (edges e, their images d, unit normal n)."""
    out = np.empty((len(faces), 3, 3))
    for t, (a, b, c) in enumerate(faces):
        e1, e2 = verts[b] - verts[a], verts[c] - verts[a]
        n = np.cross(e1, e2)
        n /= np.linalg.norm(n)
        out[t] = np.column_stack([X[b] - X[a], X[c] - X[a], np.zeros(3)]) @ np.linalg.inv(np.column_stack([e1, e2, n]))
    return out


def naive_cotangent_laplacian(verts, faces):
    """L_ij = -(cot alpha_ij + cot beta_ij) / 2 over edges, L_ii = -sum_j L_ij."""
    L = np.zeros((len(verts), len(verts)))
    for face in faces:
        for a in range(3):
            i, j, k = face[a], face[(a + 1) % 3], face[(a + 2) % 3]
            u, v = verts[i] - verts[k], verts[j] - verts[k]
            w = 0.5 * np.dot(u, v) / np.linalg.norm(np.cross(u, v))  # half the cotangent at corner k
            L[i, j] -= w
            L[j, i] -= w
            L[i, i] += w
            L[j, j] += w
    return L


def test_jacobians_match_naive_and_gradient_operator(sphere):
    X = np.random.default_rng(1).standard_normal((sphere.n_verts, 3))
    J = po.jacobians(sphere, X)
    np.testing.assert_allclose(J, naive_jacobians(sphere.verts, sphere.faces, X), atol=1e-10)
    # G's row 3t + k is component k of the gradient: (G X)[3t + k, i] = J_t[i, k]
    np.testing.assert_allclose((sphere.G @ X).reshape(-1, 3, 3).transpose(0, 2, 1), J, atol=1e-12)


def test_jacobians_of_tensors_match_numpy_and_are_differentiable(sphere):
    X = torch.randn(2, sphere.n_verts, 3, dtype=torch.float64, requires_grad=True)
    J = po.jacobians(sphere, X)
    assert J.shape == (2, sphere.n_faces, 3, 3)
    np.testing.assert_allclose(J.detach().numpy(), po.jacobians(sphere, X.detach().numpy()), atol=1e-12)
    assert torch.autograd.gradcheck(lambda x: po.jacobians(sphere, x), (X,))


def test_source_jacobians_are_tangent_projectors(sphere):
    J = po.jacobians(sphere, sphere.verts)
    n = np.cross(sphere.verts[sphere.faces[:, 1]] - sphere.verts[sphere.faces[:, 0]],
                 sphere.verts[sphere.faces[:, 2]] - sphere.verts[sphere.faces[:, 0]])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    np.testing.assert_allclose(J, np.eye(3) - n[:, :, None] * n[:, None, :], atol=1e-12)


def test_laplacian_is_cotangent_laplacian(sphere):
    L = sphere.L.toarray()
    np.testing.assert_allclose(L, naive_cotangent_laplacian(sphere.verts, sphere.faces), atol=1e-12)
    np.testing.assert_allclose((sphere.G.T @ sphere.M @ sphere.G).toarray(), L, atol=1e-12)
    np.testing.assert_allclose(sphere.R.toarray(), (sphere.G.T @ sphere.M).toarray(), atol=1e-15)
    np.testing.assert_allclose(sphere.areas.sum(), trimesh.Trimesh(sphere.verts, sphere.faces, process=False).area)


def test_frames_are_orthonormal_and_in_plane(body):
    B = body.frames
    np.testing.assert_allclose(np.einsum("tka,tkb->tab", B, B), np.broadcast_to(np.eye(2), (body.n_faces, 2, 2)),
                               atol=1e-12)
    # a projector's action on its own plane is the identity: (I - n n^T) B = B
    np.testing.assert_allclose(po.tangent_project(body, po.jacobians(body, body.verts)), B, atol=1e-9)


def test_tangent_project_ignores_normal_component_and_keeps_gradients(sphere):
    P = torch.tensor(random_jacobians(sphere), requires_grad=True)
    n = torch.from_numpy(np.cross(sphere.frames[:, :, 0], sphere.frames[:, :, 1]))
    u = torch.randn(sphere.n_faces, 3, dtype=torch.float64)
    PB = po.tangent_project(sphere, P)
    assert PB.shape == (sphere.n_faces, 3, 2)
    torch.testing.assert_close(po.tangent_project(sphere, P + u[:, :, None] * n[:, None, :]), PB)
    PB.square().sum().backward()
    assert P.grad is not None and P.grad.abs().max() > 0
    np.testing.assert_allclose(po.tangent_project(sphere, P.detach().numpy()), PB.detach().numpy())


# ---- the solve: invariants --------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_round_trip_reproduces_template(body, template, dtype):
    J = torch.tensor(po.jacobians(body, template.verts), dtype=dtype)
    X = po.solve_vertices(body, J)
    assert X.dtype == dtype and X.shape == template.verts.shape
    assert rel_err(X, centred(template.verts)) < 1e-5


def test_identity_jacobians_reproduce_source(body, template):
    X = po.solve_vertices(body, torch.eye(3, dtype=torch.float64).expand(body.n_faces, 3, 3))
    assert rel_err(X, centred(template.verts)) < 1e-5


def test_global_rotation_rotates_mesh(body, template):
    R = Rotation.from_euler("xyz", [0.3, -1.1, 2.0]).as_matrix()
    J = po.jacobians(body, template.verts)
    X = po.solve_vertices(body, R @ J)  # rows are points: x' = R x  <=>  X' = X R^T
    assert rel_err(X, centred(template.verts) @ R.T) < 1e-5
    assert rel_err(po.solve_vertices(body, np.broadcast_to(R, J.shape)), centred(template.verts) @ R.T) < 1e-5


@pytest.mark.parametrize("scale", [0.5, 2.0, np.diag([1.0, 1.2, 0.8])])
def test_global_scale_scales_mesh(body, template, scale):
    S = np.asarray(scale) * np.eye(3)
    X = po.solve_vertices(body, S @ po.jacobians(body, template.verts))
    assert rel_err(X, centred(template.verts) @ S.T) < 1e-5


def test_normal_component_drops_out_of_solve(sphere):
    P = random_jacobians(sphere)
    n = np.cross(sphere.frames[:, :, 0], sphere.frames[:, :, 1])
    u = np.random.default_rng(3).standard_normal((sphere.n_faces, 3))
    torch.testing.assert_close(po.solve_vertices(sphere, P + u[:, :, None] * n[:, None, :]),
                               po.solve_vertices(sphere, P))


def test_solution_is_least_squares_and_centred(sphere):
    P = random_jacobians(sphere)
    X = po.solve_vertices(sphere, P).numpy()
    np.testing.assert_allclose(X.mean(0), 0.0, atol=1e-12)
    # normal equations of argmin sum_t area_t |J_t(X) - P_t|^2 hold at every vertex, pinned one included
    rhs = sphere.R @ P.transpose(0, 2, 1).reshape(-1, 3)
    np.testing.assert_allclose(sphere.L @ X, rhs, atol=1e-10)
    # the oracle: dense least squares, centred
    w = np.sqrt(np.repeat(sphere.areas, 3))[:, None]
    want = np.linalg.lstsq(w * sphere.G.toarray(), w * P.transpose(0, 2, 1).reshape(-1, 3), rcond=None)[0]
    np.testing.assert_allclose(X, centred(want), atol=1e-10)


def test_centroid_argument(sphere):
    P = random_jacobians(sphere, batch=(2,))
    c = torch.tensor([[1.0, 2.0, 3.0], [-1.0, 0.0, 0.5]], dtype=torch.float64)
    X = po.solve_vertices(sphere, P, centroid=c)
    torch.testing.assert_close(X.mean(-2), c)
    torch.testing.assert_close(X - c[:, None], po.solve_vertices(sphere, P))


def test_batched_equals_looped(sphere):
    P = torch.tensor(random_jacobians(sphere, batch=(2, 3), seed=5))
    X = po.solve_vertices(sphere, P)
    assert X.shape == (2, 3, sphere.n_verts, 3)
    for i in range(2):
        for j in range(3):
            torch.testing.assert_close(X[i, j], po.solve_vertices(sphere, P[i, j]), rtol=0, atol=1e-12)


def test_splu_backend_matches_cholmod(sphere):
    lu = po.poisson_system(sphere.verts, sphere.faces, backend="splu")
    assert lu.backend == "splu" and sphere.backend == "cholmod"
    P = random_jacobians(sphere)
    torch.testing.assert_close(po.solve_vertices(lu, P), po.solve_vertices(sphere, P))


def test_two_components_when_allowed():
    a, fa = icosphere(1)
    b, fb = icosphere(1, offset=(3.0, 0.0, 0.0))
    verts, faces = np.vstack([a, b]), np.vstack([fa, fb + len(a)])
    system = po.poisson_system(verts, faces, expect_single_component=False)
    assert system.pins.tolist() == [0, len(a)]
    X = po.solve_vertices(system, po.jacobians(system, verts)).numpy()
    # each component comes back up to its own translation
    assert rel_err(centred(X[: len(a)]), centred(a)) < 1e-10
    assert rel_err(centred(X[len(a):]), centred(b)) < 1e-10


# ---- gradients --------------------------------------------------------------------------------------------


def test_gradcheck_small_mesh(sphere):
    P = torch.tensor(random_jacobians(sphere), requires_grad=True)
    assert torch.autograd.gradcheck(lambda p: po.solve_vertices(sphere, p), (P,), eps=1e-6, atol=1e-6)


def test_gradcheck_batched_with_centroid():
    system = po.poisson_system(*icosphere(0))
    P = torch.tensor(random_jacobians(system, batch=(2,)), requires_grad=True)
    c = torch.randn(2, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda p, c: po.solve_vertices(system, p, centroid=c), (P, c), eps=1e-6,
                                    atol=1e-6)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_template_gradient_spot_check(body, dtype):
    """<grad_P f, D> against a central difference of f(P) = sum W * X, along a random direction D."""
    rng = np.random.default_rng(2)
    P0 = random_jacobians(body, scale=0.05)
    W = torch.tensor(rng.standard_normal((body.n_verts, 3)))
    D = rng.standard_normal(P0.shape)
    P = torch.tensor(P0, dtype=dtype, requires_grad=True)
    (po.solve_vertices(body, P) * W.to(dtype)).sum().backward()
    assert P.grad.dtype == dtype
    f = lambda p: float((po.solve_vertices(body, torch.tensor(p)) * W).sum())  # noqa: E731
    h = 1e-3  # f is linear: the central difference is exact up to round-off
    fd = (f(P0 + h * D) - f(P0 - h * D)) / (2 * h)
    got = float((P.grad.double() * torch.tensor(D)).sum())
    assert abs(got - fd) <= 1e-5 * abs(fd)


# ---- the factor is built once and reused ------------------------------------------------------------------


def test_factor_built_once_and_reused(monkeypatch):
    built = []
    real = po.factorize
    monkeypatch.setattr(po, "factorize", lambda *a, **k: built.append(1) or real(*a, **k))
    system = po.poisson_system(*icosphere(1))
    factor = system.factor
    solves = []
    real_solve = factor.solve
    monkeypatch.setattr(factor, "solve", lambda b: solves.append(b.shape) or real_solve(b))
    P = torch.tensor(random_jacobians(system, batch=(4,)), requires_grad=True)
    for _ in range(3):
        po.solve_vertices(system, P).square().sum().backward()
    assert len(built) == 1 and system.factor is factor
    # one solve forward, one backward, per step; the batch goes into one solve (3 B right-hand sides)
    assert solves == [(system.n_verts - 1, 12)] * 6


# ---- errors -----------------------------------------------------------------------------------------------


def test_two_components_rejected():
    a, fa = icosphere(1)
    b, fb = icosphere(1, offset=(3.0, 0.0, 0.0))
    with pytest.raises(MeshError, match="2 connected components.*expect_single_component=False"):
        po.poisson_system(np.vstack([a, b]), np.vstack([fa, fb + len(a)]))


def test_degenerate_face_rejected():
    verts, faces = icosphere(1)
    verts = np.vstack([verts, 0.5 * (verts[faces[0, 0]] + verts[faces[0, 1]])])  # midpoint of an edge
    faces = np.vstack([faces, [faces[0, 0], faces[0, 1], len(verts) - 1]])  # collinear: zero area
    with pytest.raises(MeshError, match=f"zero area, first: face {len(faces) - 1}"):
        po.poisson_system(verts, faces, expect_single_component=False)


def test_face_repeating_a_vertex_rejected():
    verts, faces = icosphere(1)
    faces = faces.copy()
    faces[5, 2] = faces[5, 0]
    with pytest.raises(MeshError, match="use a vertex twice, first: face 5"):
        po.poisson_system(verts, faces)


def test_duplicate_face_rejected():
    verts, faces = icosphere(1)
    with pytest.raises(MeshError, match="duplicate faces.*faces 3 and 80"):
        po.poisson_system(verts, np.vstack([faces, faces[3, ::-1]]))  # same vertices, flipped


def test_nan_vertex_rejected():
    verts, faces = icosphere(1)
    verts = verts.copy()
    verts[7, 1] = np.nan
    with pytest.raises(MeshError, match="not finite.*vertex 7"):
        po.poisson_system(verts, faces)


def test_bad_indices_and_unreferenced_vertices_rejected():
    verts, faces = icosphere(1)
    with pytest.raises(MeshError, match="indexes outside"):
        po.poisson_system(verts, np.vstack([faces, [0, 1, len(verts)]]))
    with pytest.raises(MeshError, match="not used by any face.*vertex 42"):
        po.poisson_system(np.vstack([verts, [[9.0, 9.0, 9.0]]]), faces)
    with pytest.raises(MeshError, match="integer"):
        po.poisson_system(verts, faces.astype(float))
    with pytest.raises(ValueError):  # MeshError is a ValueError too
        po.poisson_system(verts[:, :2], faces)


def test_jacobian_shape_errors(sphere):
    with pytest.raises(ValueError, match="F = 80"):
        po.solve_vertices(sphere, torch.zeros(79, 3, 3))
    with pytest.raises(ValueError, match="float32 or float64"):
        po.solve_vertices(sphere, torch.zeros(80, 3, 3, dtype=torch.int64))
    with pytest.raises(ValueError, match="V = 42"):
        po.jacobians(sphere, np.zeros((41, 3)))
