"""Final fit of a registration to its scan: it recovers detail the shape space lacks, keeps a registration
that already overlays the scan, leaves unseen regions where they were, and its offset solve matches a dense
solve of the same equations."""

import dataclasses

import numpy as np
import pytest
import scipy.sparse as sp

from bliss_core import skinning
from bliss_core.errors import ConfigError
from bliss_core.final_fit import FinalFitConfig, OffsetSolver, final_fit, uniform_laplacian
from bliss_core.fit import FitModel
from bliss_core.fit_model import FIT_BONES, vertex_normals
from bliss_core.metrics import v2v_centred_cm, v2v_cm
from bliss_core.scanner import ScannerConfig, scan_mesh
from bliss_core.shape_space import fit_shape_space, project, reconstruct, widen_shape_space
from bliss_core.synth import sample_pose

SCANNER = ScannerConfig(target_points=30_000, noise_mm=(1.0, 1.0), outlier_uniform_fraction=0.0,
                        outlier_cluster_fraction=0.0, patch_rate=0.0)


@pytest.fixture(scope="module")
def space(template, anny_bodies):
    shapes = anny_bodies.sample_shapes(30, seed=77)
    canon = anny_bodies.canonical(shapes)["verts"]
    return fit_shape_space(np.stack([template.from_anny @ v for v in canon]), k=11)


@pytest.fixture(scope="module")
def model(template, space):
    return FitModel(template, space)


def posed_body(template, canonical, seed):
    """(posed vertices, pose) of a canonical body in a perturbed A-pose the fit can represent, on the floor."""
    rng = np.random.default_rng(seed)
    pose = sample_pose(list(template.bone_names), rng)
    pose[:-3].reshape(-1, 3)[[b not in FIT_BONES for b in template.bone_names]] = 0.0
    posed = skinning.pose_verts(canonical, pose, template.weights, template.joint_regressor, template.parents)
    shift = np.array([0.01, -0.02, -posed[:, 2].min()])
    pose[-3:] += shift  # the root translation moves every posed vertex
    return posed + shift, pose


def bulge(template, verts, centre_bone: str, amplitude: float, width: float) -> np.ndarray:
    """Smooth outward offsets (V, 3) along the vertex normals around a bone's joint: detail outside the space."""
    joint = template.joints(verts)[template.bone_index(centre_bone)]
    d = np.linalg.norm(verts - joint, axis=1)
    return amplitude * np.exp(-(d / width) ** 2)[:, None] * vertex_normals(verts, template.faces)


def scan_of(template, posed, seed):
    return scan_mesh(posed, template.faces, SCANNER, np.random.default_rng(seed)).points


def test_recovers_a_bulge_outside_the_space(template, space, model):
    """Started from the body without its bulge, in the true pose (whose root joint, regressed from the
    vertices, the bulge moves: the posed start is off by millimetres everywhere), the fit puts the posed
    registration on the scan and grows most of the bulge."""
    start = reconstruct(space, np.random.default_rng(3).normal(0, 0.7, space.n_components))
    detail = bulge(template, start, "spine03", 0.025, 0.12)  # a belly the space cannot express
    truth = start + detail
    posed, pose = posed_body(template, truth, 3)
    start_posed = skinning.pose_verts(start, pose, template.weights, template.joint_regressor, template.parents)
    result = final_fit(model, start, pose, scan_of(template, posed, 3))
    region = np.linalg.norm(detail, axis=1) > 0.005
    before, after = (v2v_cm(v[region] - v.mean(0), truth[region] - truth.mean(0)) for v in (start, result.verts))
    print(f"bulge region, centred: {before:.3f} -> {after:.3f} cm; posed v2v {v2v_cm(start_posed, posed):.3f} -> "
          f"{v2v_cm(result.posed, posed):.3f} cm, {result.seconds:.2f} s")
    assert after < 0.6 * before
    assert v2v_cm(result.posed, posed) < 0.6 * v2v_cm(start_posed, posed)
    assert np.allclose(result.verts, start + result.offsets + model.basis @ result.betas)


def test_keeps_a_registration_that_overlays_its_scan(template, space, model):
    shape = reconstruct(space, np.random.default_rng(5).normal(0, 0.7, space.n_components))
    posed, pose = posed_body(template, shape, 5)
    result = final_fit(model, shape, pose, scan_of(template, posed, 5))
    # a shift of the canonical body is cancelled by the root translation (a gauge the scan cannot fix): centred.
    # From the exact start the fit drifts by what it fits of the noise and of nearest-neighbour matching on a
    # partial scan: the pose steps alone 0.15 cm centred, with the offsets 0.42 cm (0.25 cm with a 30x stronger
    # offset-size term, which costs 0.25 cm median on real starts: bm_decompose). The bound guards against more.
    drift = v2v_centred_cm(result.verts, shape)
    print(f"canonical drift {drift:.3f} cm centred, posed {v2v_cm(result.posed, posed):.3f} cm")
    assert drift < 0.5
    assert v2v_cm(result.posed, posed) < 0.45


def test_a_start_the_fit_cannot_recover_from_falls_back_to_x0(template, space, model):
    """`register.refine`: from an X' that f moved far off the body (here 25 % too tall) the fit ends farther from
    the scan than g's fit of X0 did, so it runs from X0 too and keeps the closer; from a good X' it is the plain
    final fit."""
    from bliss_core.chamfer import ScanIndex, chamfer
    from bliss_core.register import refine

    shape = reconstruct(space, np.random.default_rng(6).normal(0, 0.7, space.n_components))
    posed, pose = posed_body(template, shape, 6)
    points = scan_of(template, posed, 6)
    index = ScanIndex(points)
    x0_posed = skinning.pose_verts(shape, pose, template.weights, template.joint_regressor, template.parents)
    fallback = (shape, pose, chamfer(x0_posed, index).chamfer_mm)  # g's X0, its pose and its fit Chamfer
    config, solver = FinalFitConfig(), OffsetSolver(template.faces, template.n_verts, FinalFitConfig())
    bad = shape.mean(0) + 1.25 * (shape - shape.mean(0))
    alone = final_fit(model, bad, pose, points, config, solver, index)
    assert chamfer(alone.posed, index).chamfer_mm > fallback[2]  # the fit from the bad start ends off the scan
    kept = refine(model, bad, pose, points, config, solver, index, fallback)
    assert chamfer(kept.posed, index).chamfer_mm <= fallback[2] and v2v_centred_cm(kept.verts, shape) < 0.5
    good = refine(model, shape, pose, points, config, solver, index, fallback)
    assert np.array_equal(good.verts, final_fit(model, shape, pose, points, config, solver, index).verts)


def test_a_start_far_from_the_scan_is_fitted_from_x0_too(template, space, model):
    """`register.refine`: an X' whose posed body is far off the scan (here 10 % too large), from which the fit
    ends closer to the scan than g's rough X0 was (so the first test of `refine` passes it), is also fitted from
    X0, and the fit that ends closer to the scan is kept: here the one from X0, nearer the true body."""
    from bliss_core.chamfer import ScanIndex, chamfer
    from bliss_core.register import FAR_START_RATIO, refine

    rng = np.random.default_rng(7)
    betas = rng.normal(0, 0.7, space.n_components)
    shape = reconstruct(space, betas)
    posed, pose = posed_body(template, shape, 7)
    points = scan_of(template, posed, 7)
    index = ScanIndex(points)
    x0 = reconstruct(space, betas + np.random.default_rng(107).normal(0, 0.4, space.n_components))  # g's X0
    x0_mm = chamfer(skinning.pose_verts(x0, pose, template.weights, template.joint_regressor, template.parents),
                    index).chamfer_mm
    far = shape.mean(0) + 1.1 * (shape - shape.mean(0))
    far_mm = chamfer(skinning.pose_verts(far, pose, template.weights, template.joint_regressor, template.parents),
                     index).chamfer_mm
    config, solver = FinalFitConfig(), OffsetSolver(template.faces, template.n_verts, FinalFitConfig())
    alone = final_fit(model, far, pose, points, config, solver, index)
    from_x0 = final_fit(model, x0, pose, points, config, solver, index)
    print(f"g's X0 {x0_mm:.1f} mm, X' {far_mm:.1f} mm; fitted from X' {chamfer(alone.posed, index).chamfer_mm:.2f} "
          f"mm, {v2v_centred_cm(alone.verts, shape):.2f} cm; from X0 {chamfer(from_x0.posed, index).chamfer_mm:.2f}"
          f" mm, {v2v_centred_cm(from_x0.verts, shape):.2f} cm")
    assert far_mm > FAR_START_RATIO * x0_mm and chamfer(alone.posed, index).chamfer_mm <= x0_mm
    kept = refine(model, far, pose, points, config, solver, index, (x0, pose, x0_mm))
    assert np.array_equal(kept.verts, from_x0.verts)
    assert v2v_centred_cm(kept.verts, shape) < v2v_centred_cm(alone.verts, shape)


def test_leaves_an_unseen_region_near_where_it_was(template, space, model):
    """A hole (the scan points of the head removed) carries no penalty: the head follows the neck smoothly
    but is not pulled onto the shoulders."""
    start = reconstruct(space, np.zeros(space.n_components))
    truth = start + bulge(template, start, "spine03", 0.02, 0.12)
    posed, pose = posed_body(template, truth, 4)
    points = scan_of(template, posed, 4)
    head_height = posed[:, 2].max() - 0.22
    result = final_fit(model, start, pose, points[points[:, 2] < head_height])
    head = posed[:, 2] > head_height + 0.03
    start_posed = skinning.pose_verts(start, pose, template.weights, template.joint_regressor, template.parents)
    before = np.linalg.norm(start_posed[head] - posed[head], axis=1)
    after = np.linalg.norm(result.posed[head] - posed[head], axis=1)
    print(f"unseen head, distance to the truth: median {100 * np.median(before):.2f} -> {100 * np.median(after):.2f} "
          f"cm, max {100 * before.max():.2f} -> {100 * after.max():.2f} cm")
    assert np.median(after) < np.median(before) + 0.002 and after.max() < 0.02


def test_offset_solver_matches_a_dense_solve():
    """The factorized solve of (I + w_lap L^T L + w_off I) D = Delta against numpy's dense solve, on a small
    mesh (an octahedron), with the uniform Laplacian checked against its definition."""
    verts = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
    faces = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]])
    lap = uniform_laplacian(faces, 6).toarray()
    # every vertex of an octahedron has the 4 vertices other than itself and its opposite as neighbours
    assert np.allclose(lap.sum(axis=1), 0) and np.allclose(np.diag(lap), 1)
    assert np.allclose(lap @ verts, verts)  # the mean of a vertex's neighbours is the origin
    cfg = FinalFitConfig(laplacian_weight=3.0, offset_weight=0.5)
    delta = np.random.default_rng(0).normal(size=(6, 3))
    dense = np.eye(6) * 1.5 + 3.0 * lap.T @ lap
    assert np.allclose(OffsetSolver(faces, 6, cfg).solve(delta), np.linalg.solve(dense, delta))
    assert sp.issparse(uniform_laplacian(faces, 6))


def test_deterministic(template, space, model):
    shape = reconstruct(space, np.zeros(space.n_components))
    posed, pose = posed_body(template, shape + bulge(template, shape, "head", 0.01, 0.08), 6)
    points = scan_of(template, posed, 6)
    a, b = final_fit(model, shape, pose, points), final_fit(model, shape, pose, points)
    assert np.array_equal(a.verts, b.verts) and np.array_equal(a.pose, b.pose)


def test_a_second_pass_drops_detail_the_scan_does_not_support(template, space, model):
    """A start X' with detail the scan cannot see (per-vertex sliding along the surface, as a deformer may add):
    one pass keeps it (its offsets are smooth relative to X'); a second pass measures the offsets from the
    space's projection of the first pass's shape, so they drop it. X = X' + B beta + D holds either way."""
    rng = np.random.default_rng(8)
    truth = reconstruct(space, rng.normal(0, 0.7, space.n_components))
    posed, pose = posed_body(template, truth, 8)
    normals = vertex_normals(truth, template.faces)
    sliding = rng.normal(0, 0.006, truth.shape)
    start = truth + sliding - np.einsum("vi,vi->v", sliding, normals)[:, None] * normals  # tangential only
    points = scan_of(template, posed, 8)
    one = final_fit(model, start, pose, points, FinalFitConfig(passes=1, alternations=4))
    two = final_fit(model, start, pose, points, FinalFitConfig(passes=2, alternations=2))
    print(f"centred v2v: start {v2v_centred_cm(start, truth):.3f}, one pass {v2v_centred_cm(one.verts, truth):.3f}, "
          f"two {v2v_centred_cm(two.verts, truth):.3f} cm; posed {v2v_cm(one.posed, posed):.3f} / "
          f"{v2v_cm(two.posed, posed):.3f} cm")
    assert v2v_centred_cm(two.verts, truth) < 0.7 * v2v_centred_cm(one.verts, truth)
    assert v2v_cm(two.posed, posed) < v2v_cm(one.posed, posed)
    for result in (one, two):
        assert np.allclose(result.verts, start + result.offsets + model.basis @ result.betas)


def test_the_first_pose_step_runs_its_own_iterations(template, space, model):
    """The first pose step (the only one without alternations) runs `first_pose_iterations`, or
    `pose_iterations` when that is None; 0 leaves the start's pose as it was."""
    shape = reconstruct(space, np.random.default_rng(9).normal(0, 0.7, space.n_components))
    posed, pose = posed_body(template, shape, 9)
    start_pose = pose.copy()
    start_pose[:-3].reshape(-1, 3)[template.bone_index("upperleg01.L")] += [0.1, 0.0, 0.0]  # a bent hip to fix
    points = scan_of(template, posed, 9)

    def fit(**settings):
        return final_fit(model, shape, start_pose, points, FinalFitConfig(alternations=0, **settings))

    three = fit(pose_iterations=1, first_pose_iterations=3)
    assert np.array_equal(three.pose, fit(pose_iterations=3, first_pose_iterations=None).pose)
    assert np.allclose(fit(pose_iterations=2, first_pose_iterations=0).pose, start_pose)
    one = fit(pose_iterations=3, first_pose_iterations=1)
    assert v2v_cm(three.posed, posed) < v2v_cm(one.posed, posed)


@pytest.mark.parametrize("change", [dict(alternations=-1), dict(pose_iterations=1.5), dict(laplacian_weight=0),
                                    dict(radius=-0.01), dict(offset_weight=float("nan")), dict(passes=0),
                                    dict(restart_shape_prior=0.0), dict(first_pose_iterations=-1)])
def test_bad_settings_are_refused(change):
    with pytest.raises(ConfigError):
        FinalFitConfig(**change)


def test_a_space_widened_by_other_bodies_lets_the_fit_find_what_the_space_misses(template, space, model,
                                                                                anny_bodies):
    """What a round gives the final fit (`round_steps.widen_final_space`): its space widened by the principal
    directions of what it misses of other bodies (R_DEFORM's). A body that the widened space holds and the
    space does not, fitted from its projection on the space: with the widened space the fit comes closer to
    its canonical shape than it started (centred v2v: along the surface as across it) and than the fit with the
    space alone (here 0.74 -> 0.63 cm, against 0.92), from the same scan."""
    canon = anny_bodies.canonical(anny_bodies.sample_shapes(21, seed=78))["verts"]
    bodies = np.stack([template.from_anny @ v for v in canon])
    wide = FitModel(template, widen_shape_space(space, bodies[1:], 32))
    assert wide.space.n_components == space.n_components + 20
    truth = reconstruct(wide.space, project(wide.space, bodies[0]))  # a new body, as far as 20 others say
    start = reconstruct(space, project(space, truth))
    posed, pose = posed_body(template, truth, 11)
    points = scan_of(template, posed, 11)
    narrow_fit, wide_fit = (final_fit(m, start, pose, points) for m in (model, wide))
    errors = [v2v_centred_cm(r.verts, truth) for r in (narrow_fit, wide_fit)]
    print(f"centred v2v: start {v2v_centred_cm(start, truth):.3f}, the space {errors[0]:.3f}, widened "
          f"{errors[1]:.3f} cm; posed {v2v_cm(narrow_fit.posed, posed):.3f} / {v2v_cm(wide_fit.posed, posed):.3f}")
    assert errors[1] < 0.8 * errors[0] and errors[1] < 0.9 * v2v_centred_cm(start, truth)
    assert v2v_cm(wide_fit.posed, posed) < v2v_cm(narrow_fit.posed, posed)


def test_a_calibrated_registration_keeps_its_shape_and_gets_its_own_pose(template, space, model):
    """`register.calibrate`: the calibrated shape is the registration's shape moved by the calibration, exactly,
    and its pose is fitted anew to the scan: with the final fit's pose it sits off the scan where the
    calibration moved it, with its own it is back on it."""
    from bliss_core.calibration import Calibration
    from bliss_core.chamfer import ScanIndex, chamfer
    from bliss_core.pose_correction import PoseCorrection
    from bliss_core.register import calibrate, pose_registration

    rng = np.random.default_rng(11)
    truth = reconstruct(space, rng.normal(0, 0.7, space.n_components))
    posed, pose = posed_body(template, truth, 11)
    points = scan_of(template, posed, 11)
    index = ScanIndex(points)
    config, solver = FinalFitConfig(), OffsetSolver(template.faces, template.n_verts, FinalFitConfig())
    wrong = truth + bulge(template, truth, "spine03", -0.02, 0.15)  # what a registration got wrong, alike
    refined = final_fit(model, wrong, pose, points, FinalFitConfig(alternations=0, fit_betas=False), solver, index)
    # a calibration that knows this error: it adds it back whatever the registration's coordinates
    correction = dataclasses.replace(PoseCorrection.empty(space.n_components, 0, template.n_verts),
                                     bias=(truth - wrong).ravel(), ridge_weight=1.0)
    calibration = Calibration(space, correction)
    out = calibrate(calibration, model, refined, points, config, solver, index)
    np.testing.assert_allclose(out.verts, calibration.apply(refined.verts), atol=1e-12)
    old_pose_mm = chamfer(pose_registration(template, out.verts, refined.pose), index).chamfer_mm
    own_pose_mm = chamfer(out.posed, index).chamfer_mm
    print(f"calibrated shape with the final fit's pose {old_pose_mm:.2f} mm from the scan, with its own "
          f"{own_pose_mm:.2f} mm; {v2v_centred_cm(out.verts, truth):.3f} cm from the truth")
    assert own_pose_mm < old_pose_mm and v2v_centred_cm(out.verts, truth) < 0.05
