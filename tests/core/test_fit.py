"""Projection g(S): recovery of known shape and pose, robustness flags, determinism, input errors."""

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bliss_core import skinning
from bliss_core.chamfer import ScanIndex
from bliss_core.errors import ConfigError, ScanError, TemplateError
from bliss_core.fit import FitConfig, FitModel, project_scan
from bliss_core.fit_energy import _vertex_rows
from bliss_core.fit_model import FIT_BONES, _evaluate, _State, segment_length_fields, subtree_sums
from bliss_core.fit_start import facing_candidates
from bliss_core.metrics import v2v_cm
from bliss_core.scanner import scan_mesh
from bliss_core.scanner_config import ScannerConfig
from bliss_core.shape_space import fit_shape_space, reconstruct
from bliss_core.synth import sample_pose

NOISE_FREE = ScannerConfig(target_points=30_000, noise_mm=(0.0, 0.0), outlier_uniform_fraction=0.0,
                           outlier_cluster_fraction=0.0, patch_rate=0.0)
STANDARD = ScannerConfig(target_points=30_000)


@pytest.fixture(scope="module")
def space(template, anny_bodies):
    shapes = anny_bodies.sample_shapes(40, seed=2024)
    canon = anny_bodies.canonical(shapes)["verts"]
    return fit_shape_space(np.stack([template.from_anny @ v for v in canon]), k=11)


@pytest.fixture(scope="module")
def model(template, space):
    return FitModel(template, space)


def in_space_scan(template, space, seed, scanner):
    """A body inside the PCA space, in a perturbed A-pose, scanned: (scan points, canonical, pose, betas)."""
    rng = np.random.default_rng(seed)
    betas = rng.normal(0, 0.7, space.n_components)
    canonical = reconstruct(space, betas)
    pose = sample_pose(list(template.bone_names), rng)
    rotations = pose[:-3].reshape(-1, 3)
    rotations[[b not in FIT_BONES for b in template.bone_names]] = 0.0  # a pose the fit can represent
    posed = skinning.pose_verts(canonical, pose, template.weights, template.joint_regressor, template.parents)
    shift = np.array([0.02, -0.03, -posed[:, 2].min()])
    pose[-3:] += shift
    scan = scan_mesh(posed + shift, template.faces, scanner, rng)
    return scan.points, canonical, pose, betas


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_recovers_a_body_of_the_space_from_a_noise_free_scan(template, space, seed):
    """A body of the space, fitted with the space alone and the betas' prior let go in the fine stage (the
    segment lengths beside the space off, `fine_shape_prior_scale` null). With the defaults the same bodies come
    back at 0.39 / 0.80 / 0.37 cm (0.32 / 0.53 / 0.34 with the prior let go): the lengths trade with the torso's
    lean as well, and the betas' prior that holds (a better X0 on bodies outside a space, docs/BENCHMARKS.md)
    pulls a body of the space toward its mean."""
    points, canonical, pose, betas = in_space_scan(template, space, seed, NOISE_FREE)
    result = project_scan(FitModel(template, space, FitConfig(bone_length_sd=None, fine_shape_prior_scale=None)),
                          points)
    v2v = v2v_cm(result.x0, canonical)
    print(f"seed {seed}: noise-free canonical v2v {v2v:.3f} cm, fit {result.fit_chamfer_mm:.2f} mm, "
          f"{result.seconds:.2f} s")
    assert result.converged
    # The target is 0.3 cm; measured 0.28-0.45 cm: a 1-2 degree lean of the torso traded against
    # shape (the scan cannot tell them apart) is what remains. This bound guards against regressions.
    assert v2v < 0.5
    assert np.abs(result.betas - betas).max() < 0.5  # whitened units
    true_yaw = np.degrees(pose[2])
    assert abs((result.yaw_deg - true_yaw + 180) % 360 - 180) < 5


# Weaker trunk and fine-stage priors and a tighter final trust radius: what the 0.3 cm recovery target
# needs. Not the default: on out-of-space bodies (the small preset) these settings let the pose absorb what the
# shape space cannot express (median canonical v2v 2.58 -> 2.85 cm, one gross failure; `benchmarks.bm_fit --set`).
PRECISE = FitConfig(trunk_prior_deg=10.0, fine_prior_scale=0.03, fine_shape_prior_scale=None,
                    trust_radius=(0.15, 0.01))


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_weak_priors_recover_a_body_of_the_space_within_3_mm(template, space, seed):
    points, canonical, _, betas = in_space_scan(template, space, seed, NOISE_FREE)
    result = project_scan(FitModel(template, space, PRECISE), points)
    v2v = v2v_cm(result.x0, canonical)
    print(f"seed {seed}, weak priors: noise-free canonical v2v {v2v:.3f} cm, fit {result.fit_chamfer_mm:.2f} mm")
    assert result.converged and v2v < 0.3  # measured 0.135 / 0.267 / 0.205 cm


def test_standard_scanner_recovery_is_close(template, space, model):
    points, canonical, _, _ = in_space_scan(template, space, 4, STANDARD)
    result = project_scan(model, points)
    v2v = v2v_cm(result.x0, canonical)
    print(f"standard scanner: canonical v2v {v2v:.3f} cm, fit {result.fit_chamfer_mm:.2f} mm")
    assert result.converged and v2v < 1.0


def test_result_record_is_consistent(template, space, model):
    points, _, _, _ = in_space_scan(template, space, 5, STANDARD)
    r = project_scan(model, points)
    assert r.x0.shape == r.posed.shape == (template.n_verts, 3)
    assert r.pose.shape == (template.n_joints * 3 + 3,)
    np.testing.assert_allclose(r.pose[-3:], r.translation)
    # X0: the space's shape, its segments lengthened
    lengths = segment_length_fields(model)
    assert r.lengths_m.shape == (len(model.profile.length_segments),) and np.abs(r.lengths_m).max() > 0
    np.testing.assert_allclose(reconstruct(model.space, r.betas) + lengths @ r.lengths_m, r.x0, atol=1e-9)
    # the full-skeleton pose vector reproduces the fit's posed vertices through plain LBS
    posed = skinning.pose_verts(r.x0, r.pose, template.weights, template.joint_regressor, template.parents)
    np.testing.assert_allclose(posed, r.posed, atol=1e-6)
    again = project_scan(model, points, index=ScanIndex(points))
    np.testing.assert_array_equal(again.x0, r.x0)  # deterministic, and a shared scan index changes nothing
    np.testing.assert_array_equal(again.pose, r.pose)


LONGER_ARMS_NECK_AND_TORSO = {"measure-upperarm-length-incr": 1.0, "measure-lowerarm-length-incr": -1.0,
                              "measure-neck-height-incr": 1.0, "torso-scale-vert-incr": 1.0}


def test_segment_lengths_fit_proportions_the_space_lacks(template, anny_bodies):
    """A space of bodies without local changes, and a body with Anny's own length changes (upper arms longer,
    forearms shorter, a longer neck and torso) that none of them has: g with the segment lengths beside the
    space fits its canonical shape closer than the space alone."""
    from bliss_core.anny_body import BodyShapes
    from bliss_core.metrics import v2v_centred_cm
    from bliss_core.synth import global_transforms, place_on_floor
    from bliss_core.template_build import body_component

    shapes = anny_bodies.sample_shapes(30, seed=7, local_change_scale=0.0)
    space = fit_shape_space(np.stack([template.from_anny @ v for v in anny_bodies.canonical(shapes)["verts"]]), k=11)
    body = anny_bodies.sample_shapes(1, seed=8, local_change_scale=0.0)
    changes = body.local_changes.copy()
    for label, value in LONGER_ARMS_NECK_AND_TORSO.items():
        changes[0, anny_bodies.local_change_labels.index(label)] = value
    body = BodyShapes(body.phenotypes, changes)
    canon = anny_bodies.canonical(body)
    rng = np.random.default_rng(9)
    pose = sample_pose(list(template.bone_names), rng)
    posed = anny_bodies.posed(body, canon["bone_poses"], global_transforms(pose, canon["joints"][0], template.parents))[0]
    posed = posed + place_on_floor(posed, rng, 0.05)
    faces = body_component(anny_bodies.canonical(anny_bodies.mean_adult())["verts"][0], anny_bodies.faces)
    points = scan_mesh(posed, faces, STANDARD, rng).points
    truth = template.from_anny @ canon["verts"][0]
    errors = {}
    for name, sd in (("space alone", None), ("with lengths", FitConfig().bone_length_sd)):
        result = project_scan(FitModel(template, space, FitConfig(bone_length_sd=sd)), points)
        errors[name] = v2v_centred_cm(result.x0, truth)
        print(f"{name}: X0 centred v2v {errors[name]:.3f} cm, fit {result.fit_chamfer_mm:.2f} mm")
    assert errors["with lengths"] < 0.8 * errors["space alone"]  # measured 1.14 against 2.46 cm


def test_a_fit_above_the_retry_level_is_run_again_and_the_better_kept(template, space, model):
    """A fit whose Chamfer is above `retry_chamfer_mm` is fitted once more from the subsamples of seed + 1 and the
    fit with the lower Chamfer is the result (on the demo, scan-00112 in round 2: 18.0 -> 9.5 mm)."""
    points, _, _, _ = in_space_scan(template, space, 5, STANDARD)
    once = [project_scan(model, points, FitConfig(seed=seed, retry_chamfer_mm=None)) for seed in (0, 1)]
    assert [f.attempts for f in once] == [1, 1] and once[0].fit_chamfer_mm != once[1].fit_chamfer_mm
    refit = project_scan(model, points, FitConfig(retry_chamfer_mm=0.1))  # every fit is above 0.1 mm
    best = min(once, key=lambda f: f.fit_chamfer_mm)
    assert refit.attempts == 2 and refit.fit_chamfer_mm == best.fit_chamfer_mm
    np.testing.assert_array_equal(refit.x0, best.x0)
    default = project_scan(model, points)  # a good fit is well below the default level: fitted once
    assert default.attempts == 1 and default.fit_chamfer_mm < FitConfig().retry_chamfer_mm
    np.testing.assert_array_equal(default.x0, once[0].x0)


def test_subtree_sums_match_the_subtree_matrix(model):
    """The one-pass sums over each bone's subtree equal the (G x G) product with in_subtree (a naive oracle)."""
    per_group = np.random.default_rng(0).normal(size=(len(model.bones), 7, 3))
    np.testing.assert_allclose(subtree_sums(model.parent, per_group),
                               np.einsum("bg,gvi->bvi", model.in_subtree.astype(float), per_group), atol=1e-12)
    np.testing.assert_allclose(model.subtree_weights, model.in_subtree.astype(float) @ model.weights.T, atol=1e-12)


def test_a_scan_that_is_not_a_body_is_flagged(model):
    rng = np.random.default_rng(0)
    box = rng.uniform([-0.4, -0.4, 0.0], [0.4, 0.4, 1.7], (20_000, 3))
    result = project_scan(model, box)
    assert not result.converged and result.message


def test_facing_candidates_find_the_left_right_axis():
    rng = np.random.default_rng(0)
    wide = rng.normal(0, 1, (2000, 3)) * [0.5, 0.1, 0.6]  # widest along x
    for yaw in np.radians([0, 30, 100, -60]):
        c, s = np.cos(yaw), np.sin(yaw)
        pts = wide @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T
        found = facing_candidates(pts)
        assert min(abs((f - yaw + np.pi / 2) % np.pi - np.pi / 2) for f in found) < np.radians(3)


def test_bad_inputs_are_clear_errors(template, space, model):
    with pytest.raises(ScanError, match="at least 100"):
        project_scan(model, np.zeros((0, 3)))
    with pytest.raises(ScanError, match="NaN"):
        project_scan(model, np.full((500, 3), np.nan))
    with pytest.raises(ScanError, match="shape"):
        project_scan(model, np.zeros((500, 2)))
    small = dataclasses.replace(space, mean=space.mean[:100], components=space.components[:, :300], version="")
    with pytest.raises(TemplateError, match="topology"):
        FitModel(template, small)
    with pytest.raises(Exception, match="coarse_points"):
        FitConfig(coarse_points=0)


# A layout no preset uses: three towers of six heads at other azimuths, noisier sensors.
THREE_TOWERS = ScannerConfig(target_points=50_000, tower_azimuths_deg=(90.0, 210.0, 330.0), heads_per_tower=6,
                             noise_mm=(4.0, 8.0))


def limb_vertices(template):
    """(arms, legs) vertex masks: the heaviest bone of the vertex lies below an upper arm / upper leg."""
    names = list(template.bone_names)
    part = []
    for j in range(len(names)):
        a, tag = j, "other"
        while a > 0:
            tag = "arm" if names[a].startswith("upperarm01") else "leg" if names[a].startswith("upperleg01") else tag
            a = int(template.parents[a])
        part.append(tag)
    part = np.array(part)[np.asarray(template.weights).argmax(1)]
    return part == "arm", part == "leg"


@pytest.fixture(scope="module")
def tall_and_short(template, anny_bodies):
    """A thin 2.05 m man and a heavy 1.45 m woman (Anny, local changes as the collections draw them) in
    perturbed A-poses at random yaws, scanned by THREE_TOWERS: [(points, posed truth, height, yaw_deg)]."""
    from bliss_core.anny_body import BodyShapes
    from bliss_core.synth import global_transforms, place_on_floor
    from bliss_core.template_build import body_component

    base = anny_bodies.sample_shapes(2, seed=11)
    phen = base.phenotypes.copy()
    labels = anny_bodies.phenotype_labels
    phen[:, labels.index("gender")] = [0.0, 1.0]
    phen[:, labels.index("weight")] = [0.2, 0.9]
    phen[:, labels.index("age")] = 0.8
    shapes = anny_bodies.with_heights(BodyShapes(phen, base.local_changes), [2.05, 1.45])
    canon = anny_bodies.canonical(shapes)
    faces = body_component(anny_bodies.canonical(anny_bodies.mean_adult())["verts"][0], anny_bodies.faces)
    out = []
    for k in range(2):
        rng = np.random.default_rng([11, k])
        pose = sample_pose(list(template.bone_names), rng)
        transforms = global_transforms(pose, canon["joints"][k], template.parents)
        posed = anny_bodies.posed(shapes.subset([k]), canon["bone_poses"][k:k + 1], transforms)[0]
        posed = posed + place_on_floor(posed, rng, 0.05)
        scan = scan_mesh(posed, faces, THREE_TOWERS, rng)
        out.append((scan.points, template.from_anny @ posed, float(np.ptp(canon["verts"][k][:, 2])),
                    float(np.degrees(pose[2]))))
    return out


@pytest.mark.parametrize("which", [0, 1], ids=["2.05m", "1.45m"])
def test_tall_and_short_bodies_from_another_layout_are_fitted(template, model, tall_and_short, which):
    """The tails: the fit used to start from the mean body and stay near the mean height (a 2.05 m body fitted
    ~1.75 m tall, arms collapsed onto the torso, 40-60 mm fit Chamfer)."""
    points, truth, height, yaw = tall_and_short[which]
    result = project_scan(model, points)
    error = np.linalg.norm(result.posed - truth, axis=1) * 100  # cm
    arms, legs = limb_vertices(template)
    fitted_height = float(np.ptp(result.x0[:, 2]))
    print(f"{height:.3f} m body at yaw {yaw:.0f}: fitted {fitted_height:.3f} m, fit Chamfer "
          f"{result.fit_chamfer_mm:.1f} mm, posed v2v {error.mean():.2f} cm (arms {error[arms].mean():.2f}, "
          f"legs {error[legs].mean():.2f}), {result.seconds:.2f} s")
    assert abs(height - (2.05, 1.45)[which]) < 0.005  # the bodies are what they claim
    assert result.converged and result.fit_chamfer_mm < 15.0
    assert abs(fitted_height - height) < 0.03
    assert error.mean() < 3.0 and error[arms].mean() < 5.0 and error[legs].mean() < 5.0


def test_the_energy_at_a_subset_of_the_vertices_is_the_whole_models_at_them(model):
    """g's coarse stage linearizes at `coarse_vertices` of the model: its Jacobian rows must be the full model's
    rows of those vertices."""
    rng = np.random.default_rng(0)
    rot = model.a_pose_rot @ Rotation.from_rotvec(rng.normal(0, 0.1, (len(model.bones), 3))).as_matrix()
    state = _State(rot, np.array([0.01, 0.02, 0.9]), rng.normal(0, 0.5, model.n_shape))
    posed = _evaluate(model, state)
    index = np.sort(rng.choice(model.template.n_verts, 500, replace=False))
    np.testing.assert_allclose(_vertex_rows(model.of_vertices(index), posed.of_vertices(index)),
                               _vertex_rows(model, posed)[index], atol=1e-12)
    with pytest.raises(ConfigError, match="coarse_vertices"):
        FitConfig(coarse_vertices=0)


def test_the_fine_stage_lets_the_pose_and_the_lengths_go_and_holds_the_betas(model):
    """In g's fine stage the priors of the pose, of the root's uprightness and of the segment lengths are scaled
    by `fine_prior_scale`; the betas' by `fine_shape_prior_scale` (1: held; null: let go with the others)."""
    from bliss_core.fit_energy import _prior_terms

    rng = np.random.default_rng(1)
    rot = model.a_pose_rot @ Rotation.from_rotvec(rng.normal(0, 0.1, (len(model.bones), 3))).as_matrix()
    state = _State(rot, np.zeros(3), rng.normal(0, 0.5, model.n_shape))
    posed = _evaluate(model, state)
    k, n_pose = model.space.n_components, 3 * (len(model.bones) - 1) + 2
    assert model.n_shape > k  # the default model fits segment lengths beside the space
    coarse, _ = _prior_terms(model, state, posed, model.config, fine=False)
    for scale, betas_scale in ((1.0, 1.0), (None, model.config.fine_prior_scale)):
        cfg = dataclasses.replace(model.config, fine_shape_prior_scale=scale)
        fine, rows = _prior_terms(model, state, posed, cfg, fine=True)
        let_go = np.sqrt(cfg.fine_prior_scale)
        np.testing.assert_allclose(fine[:n_pose], let_go * coarse[:n_pose])
        np.testing.assert_allclose(fine[n_pose:n_pose + k], np.sqrt(betas_scale) * coarse[n_pose:n_pose + k])
        np.testing.assert_allclose(fine[n_pose + k:], let_go * coarse[n_pose + k:])
        # each residual's Jacobian row: its weight on its own coefficient
        np.testing.assert_allclose(np.diag(rows[n_pose:, -model.n_shape:]) * state.betas, fine[n_pose:])
    with pytest.raises(ConfigError, match="fine_shape_prior_scale"):
        FitConfig(fine_shape_prior_scale=0)
