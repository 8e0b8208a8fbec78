"""bliss_core.baselines: the non-rigid baselines (Table 2, ii-iii) on the template and synthetic scans.

The synthetic case: the template's canonical mesh is X0, posed in the A-pose; a known smooth offset field
(1 cm scale, along the posed normals) is added, and the deformed surface is sampled (30k points, 1 mm noise)
as the scan. The ground truth is the deformed posed mesh and its un-posed canonical twin.
"""

import dataclasses

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import torch

from bliss_core import baselines, skinning
from bliss_core.baselines import (
    NonRigidConfig,
    NonRigidResult,
    blended_transforms,
    edge_length_error,
    mesh_edges,
    register_nonrigid,
)
from bliss_core.chamfer import ScanIndex, chamfer
from bliss_core.errors import ConfigError, ScanError, TemplateError
from bliss_core.fit_model import vertex_normals

# ---- input builders (reusable by a benchmark) -----------------------------------------------------------------


def posed_template(template):
    """(x0, pose, y0): the template's canonical vertices, its A-pose, and the posed vertices."""
    x0 = np.array(template.verts, dtype=np.float64)
    pose = np.array(template.a_pose, dtype=np.float64)
    y0 = skinning.pose_verts(x0, pose, template.weights, template.joint_regressor, template.parents)
    return x0, pose, y0


def sample_surface(verts, faces, n, rng, noise_m=0.0):
    """(n, 3) area-uniform random points on a triangle mesh, with Gaussian noise."""
    tri = verts[faces]
    area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    face = rng.choice(len(faces), n, p=area / area.sum())
    bary = rng.dirichlet([1.0, 1.0, 1.0], n)
    return np.einsum("pk,pki->pi", bary, tri[face]) + rng.normal(scale=noise_m, size=(n, 3))


def deformed_scan(template, amplitude_m=0.01, n_points=30000, seed=0):
    """(x0, pose, y0, target_posed, target_canonical, scan): a smooth offset field added to the posed template
    and sampled as a scan."""
    x0, pose, y0 = posed_template(template)
    normals = vertex_normals(y0, template.faces)
    field = amplitude_m * (np.sin(5 * y0[:, 2]) + 0.5 * np.cos(4 * y0[:, 0]))[:, None] * normals
    target = y0 + field
    blended = blended_transforms(template, x0, pose)
    target_canonical = x0 + np.linalg.solve(blended[..., :3], field[..., None])[..., 0]
    scan = sample_surface(target, template.faces, n_points, np.random.default_rng(seed), noise_m=0.001)
    return x0, pose, y0, target, target_canonical, scan


@pytest.fixture(scope="module")
def case(template):
    return deformed_scan(template)


def mean_dist(a, b):
    return float(np.linalg.norm(a - b, axis=1).mean())


# ---- array functions against oracles ----------------------------------------------------------------------------


def test_mesh_edges_match_a_set_of_face_sides(template):
    edges = mesh_edges(template.faces)
    want = {tuple(sorted((int(f[a]), int(f[b])))) for f in template.faces for a, b in ((0, 1), (1, 2), (2, 0))}
    assert set(map(tuple, edges.tolist())) == want
    assert len(edges) == len(want)
    # closed genus-0 surface: V - E + F = 2
    assert template.n_verts - len(edges) + len(template.faces) == 2


def test_blended_transforms_reproduce_pose_verts(template):
    x0, pose, y0 = posed_template(template)
    pose = pose.copy()
    pose[-3:] = [0.1, -0.2, 0.9]
    y0 = skinning.pose_verts(x0, pose, template.weights, template.joint_regressor, template.parents)
    blended = blended_transforms(template, x0, pose)
    assert blended.shape == (template.n_verts, 3, 4)
    np.testing.assert_allclose((blended[..., :3] @ x0[..., None])[..., 0] + blended[..., 3], y0, atol=1e-12)


def test_edge_solver_matches_a_direct_solve(template):
    # the warm-started, preconditioned CG of the edge kind against scipy's direct sparse solve
    edges = mesh_edges(template.faces)
    n_verts, n_edges = template.n_verts, len(edges)
    incidence = sp.csr_matrix((np.tile([1.0, -1.0], n_edges), (np.repeat(np.arange(n_edges), 2), edges.ravel())),
                              shape=(n_edges, n_verts))
    laplacian = (incidence.T @ incidence).tocsr()
    rng = np.random.default_rng(3)
    solver = baselines._EdgeSolver(laplacian, 30.0)
    first = rng.uniform(0.5, 3.0, n_verts)
    rhs = rng.normal(size=(n_verts, 3))
    x = solver.solve(first, rhs, np.zeros((n_verts, 3)))  # factors `first` and solves exactly
    np.testing.assert_allclose(x, spla.spsolve((30.0 * laplacian + sp.diags(first)).tocsc(), rhs), atol=1e-9)
    for trial in range(3):  # later matrices: CG preconditioned by an earlier factor
        diag = first * rng.uniform(0.0, 2.0, n_verts)
        diag[rng.random(n_verts) < 0.1] = 1e-9  # vertices without data
        want = spla.spsolve((30.0 * laplacian + sp.diags(diag)).tocsc(), rhs)
        got = solver.solve(diag, rhs, x)
        np.testing.assert_allclose(got, want, atol=1e-6 * np.abs(want).max())
        x = got


# ---- identities ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", baselines.KINDS)
def test_zero_iterations_return_x0(template, case, kind):
    x0, pose, y0, _, _, scan = case
    res = register_nonrigid(template, x0, pose, scan, NonRigidConfig(kind=kind, iterations=0))
    assert isinstance(res, NonRigidResult)
    np.testing.assert_array_equal(res.canonical, x0)
    np.testing.assert_allclose(res.posed, y0, atol=1e-12)
    assert res.iterations == 0 and not res.converged and res.kind == kind
    assert res.chamfer_mm == res.initial_chamfer_mm == pytest.approx(chamfer(y0, ScanIndex(scan)).chamfer_mm)


@pytest.mark.parametrize("kind", baselines.KINDS)
def test_scan_that_x0_already_fits_is_left_unchanged(template, kind):
    x0, pose, y0 = posed_template(template)
    res = register_nonrigid(template, x0, pose, y0, NonRigidConfig(kind=kind, trim_fraction=0.0))
    np.testing.assert_allclose(res.canonical, x0, atol=1e-9)
    np.testing.assert_allclose(res.posed, y0, atol=1e-9)
    assert res.chamfer_mm == pytest.approx(0.0, abs=1e-6)
    assert res.converged and res.iterations == 1


@pytest.mark.parametrize("kind", baselines.KINDS)
def test_scan_beyond_every_match_distance_leaves_x0(template, case, kind):
    # every match is longer than max_distance_m: no data term remains, and the regularizer keeps X0
    x0, pose, _, _, _, scan = case
    far = scan + np.array([0.0, 0.0, 3.0])
    res = register_nonrigid(template, x0, pose, far, NonRigidConfig(kind=kind, max_distance_m=0.05))
    np.testing.assert_allclose(res.canonical, x0, atol=1e-6)  # a near-singular solve: micrometre rounding
    assert res.converged


@pytest.mark.parametrize("kind", baselines.KINDS)
def test_unposing_uses_each_vertex_blended_transform(template, case, kind):
    x0, pose, _, _, _, scan = case
    res = register_nonrigid(template, x0, pose, scan, NonRigidConfig(kind=kind, iterations=5))
    blended = blended_transforms(template, x0, pose)
    reposed = (blended[..., :3] @ res.canonical[..., None])[..., 0] + blended[..., 3]
    np.testing.assert_allclose(reposed, res.posed, atol=1e-10)
    # the joints reported are X0's: LBS of the canonical result with them gives `posed`
    np.testing.assert_allclose(res.joints, template.joints(x0), atol=1e-12)
    transforms = skinning.forward_kinematics(
        skinning.axis_angle_to_matrix(torch.as_tensor(pose[:-3].reshape(-1, 3))[None]),
        torch.as_tensor(res.joints)[None], template.parents, torch.as_tensor(pose[-3:])[None])
    lbs = skinning.lbs(torch.as_tensor(res.canonical)[None], torch.as_tensor(template.weights), transforms)[0]
    np.testing.assert_allclose(lbs.numpy(), res.posed, atol=1e-10)


def test_inputs_are_not_modified_and_results_are_deterministic(template, case):
    x0, pose, _, _, _, scan = case
    copies = [a.copy() for a in (x0, pose, scan)]
    first = register_nonrigid(template, x0, pose, scan, NonRigidConfig(kind="edge", iterations=4))
    again = register_nonrigid(template, x0, pose, scan, NonRigidConfig(kind="edge", iterations=4, threads=1))
    for a, b in zip((x0, pose, scan), copies):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(first.canonical, again.canonical)


# ---- registration quality on the synthetic case ------------------------------------------------------------------


@pytest.fixture(scope="module")
def defaults(template, case):
    x0, pose, _, _, _, scan = case
    return {kind: register_nonrigid(template, x0, pose, scan, NonRigidConfig(kind=kind)) for kind in baselines.KINDS}


@pytest.mark.parametrize("kind", baselines.KINDS)
def test_baselines_fit_the_scan_and_move_towards_the_target(case, defaults, kind):
    x0, _, y0, target, target_canonical, scan = case
    res = defaults[kind]
    assert res.chamfer_mm < 0.8 * res.initial_chamfer_mm
    assert res.chamfer_mm == pytest.approx(chamfer(res.posed, ScanIndex(scan)).chamfer_mm)
    assert mean_dist(res.posed, target) < 0.8 * mean_dist(y0, target)
    assert mean_dist(res.canonical, target_canonical) < 0.8 * mean_dist(x0, target_canonical)
    assert 0 < res.iterations <= NonRigidConfig().iterations
    assert res.seconds > 0


@pytest.mark.parametrize("displacement_weight,edge_weight", [(1.0, 1.0), (5.0, 10.0)])
def test_edge_baseline_preserves_edges_better_at_equal_fit(template, case, displacement_weight, edge_weight):
    x0, pose, y0, _, _, scan = case
    edges = mesh_edges(template.faces)
    disp = register_nonrigid(template, x0, pose, scan, NonRigidConfig(kind="displacement", weight=displacement_weight))
    edge = register_nonrigid(template, x0, pose, scan, NonRigidConfig(kind="edge", weight=edge_weight))
    # the edge result fits the scan at least as well, and stretches the posed X0's edges less
    assert edge.chamfer_mm <= disp.chamfer_mm
    assert edge_length_error(edge.posed, y0, edges).mean() < 0.95 * edge_length_error(disp.posed, y0, edges).mean()


def test_larger_weight_stays_closer_to_x0(template, case):
    x0, pose, y0, _, _, scan = case
    moves = []
    for weight in (0.5, 5.0, 50.0):
        res = register_nonrigid(template, x0, pose, scan, NonRigidConfig(kind="displacement", weight=weight))
        moves.append(mean_dist(res.posed, y0))
    assert moves[0] > moves[1] > moves[2] > 0


@pytest.mark.parametrize("kind", baselines.KINDS)
def test_outliers_do_not_blow_up_the_result(template, case, defaults, kind):
    x0, pose, y0, target, _, scan = case
    rng = np.random.default_rng(11)
    lo, hi = scan.min(axis=0) - 0.1, scan.max(axis=0) + 0.1
    outliers = rng.uniform(lo, hi, size=(int(0.005 * len(scan)), 3))  # 0.5 %, uniform in the box
    noisy = np.concatenate([scan, outliers])
    res = register_nonrigid(template, x0, pose, noisy, NonRigidConfig(kind=kind))
    clean = defaults[kind]
    assert mean_dist(res.posed, target) < mean_dist(clean.posed, target) + 5e-4
    assert np.linalg.norm(res.posed - y0, axis=1).max() < 0.05
    if kind == "displacement":  # without the robust terms the same outliers drag vertices far away
        naive = register_nonrigid(template, x0, pose, noisy,
                                  NonRigidConfig(kind=kind, trim_fraction=0.0, max_distance_m=None))
        assert np.linalg.norm(naive.posed - y0, axis=1).max() > 0.1


def test_scan_subsample_and_full_scan_agree_roughly(template, case):
    x0, pose, _, target, _, scan = case
    sub = register_nonrigid(template, x0, pose, scan, NonRigidConfig(kind="displacement", scan_points=10000))
    full = register_nonrigid(template, x0, pose, scan, NonRigidConfig(kind="displacement", scan_points=None))
    assert abs(mean_dist(sub.posed, target) - mean_dist(full.posed, target)) < 1e-3


# ---- errors ------------------------------------------------------------------------------------------------------


def test_bad_inputs_raise_readable_errors(template, case):
    x0, pose, _, _, _, scan = case
    with pytest.raises(TemplateError, match="vertices"):
        register_nonrigid(template, x0[:-1], pose, scan)
    with pytest.raises(ScanError, match="empty") as err:
        register_nonrigid(template, x0, pose, np.zeros((0, 3)))
    assert err.value.reason == "empty"
    nan_scan = scan.copy()
    nan_scan[5, 1] = np.nan
    with pytest.raises(ScanError, match="NaN") as err:
        register_nonrigid(template, x0, pose, nan_scan)
    assert err.value.reason == "non_finite"
    with pytest.raises(ScanError, match=r"shape \(N, 3\)"):
        register_nonrigid(template, x0, pose, scan[:, :2])
    nan_x0 = x0.copy()
    nan_x0[0, 0] = np.nan
    with pytest.raises(ConfigError, match="NaN"):
        register_nonrigid(template, nan_x0, pose, scan)
    with pytest.raises(ConfigError, match="pose must have shape"):
        register_nonrigid(template, x0, pose[:-1], scan)
    bad_pose = pose.copy()
    bad_pose[3] = np.inf
    with pytest.raises(ConfigError, match="pose has NaN"):
        register_nonrigid(template, x0, bad_pose, scan)
    with pytest.raises(ConfigError, match="NonRigidConfig"):
        register_nonrigid(template, x0, pose, scan, {"kind": "edge"})
    with pytest.raises(ConfigError, match="Template"):
        register_nonrigid(None, x0, pose, scan)


@pytest.mark.parametrize("field,value", [
    ("kind", "laplacian"), ("weight", 0.0), ("weight", -1.0), ("weight", float("nan")), ("weight", "1"),
    ("model_to_scan_weight", -0.1), ("iterations", -1), ("iterations", 2.5), ("iterations", True),
    ("tolerance_m", 0.0), ("trim_fraction", 1.0), ("trim_fraction", -0.1), ("max_distance_m", 0.0),
    ("scan_points", 0), ("threads", 0), ("seed", 1.5),
])
def test_config_validation(field, value):
    with pytest.raises(ConfigError, match=field):
        NonRigidConfig(**{field: value})


def test_config_defaults_and_no_data_terms():
    cfg = NonRigidConfig()
    assert cfg.penalty_weight == 1.0
    assert NonRigidConfig(kind="edge").penalty_weight == 100.0
    assert NonRigidConfig(kind="edge", weight=3).penalty_weight == 3.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.kind = "edge"
    with pytest.raises(ConfigError, match="both 0"):
        NonRigidConfig(model_to_scan_weight=0, scan_to_model_weight=0)
