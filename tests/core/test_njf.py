"""bliss_core.njf: identity start, features against naive oracles, determinism, training, inference, checkpoints."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from bliss_core import njf, njf_checkpoint, njf_config, njf_inputs, njf_network, pose_correction
from bliss_core import poisson as po
from bliss_core.errors import BlissError, ConfigError
from tests.core.test_poisson import icosphere, naive_jacobians

# ---- input builders (also used by benchmarks/bm_njf.py) -----------------------------------------------------

def tiny_config(**changes) -> njf_config.NJFConfig:
    """Small, fast settings for tests."""
    base = dict(width=16, depth=2, code_width=8, n_scan_points=64, n_shape_points=32, n_neighbours=4,
                smoothing_steps=2, epochs=3, lr=3e-3, validation_fraction=0.0, threads=1, device="cpu")
    base.update(changes)
    return njf_config.NJFConfig(**base)


def deformed(verts: np.ndarray, seed: int) -> np.ndarray:
    """A smooth, seed-dependent deformation of a vertex set (V, 3): anisotropic scale plus a bump."""
    rng = np.random.default_rng(seed)
    scale = 1.0 + 0.15 * rng.standard_normal(3)
    bump = 0.1 * np.exp(-((verts - rng.standard_normal(3)) ** 2).sum(1, keepdims=True))
    return verts * scale + bump * verts


def surface_points(verts: np.ndarray, faces: np.ndarray, n: int, seed: int, noise: float = 0.005) -> np.ndarray:
    """n noisy points (n, 3) sampled uniformly in barycentric coordinates over random faces of a mesh."""
    rng = np.random.default_rng(seed)
    t = rng.integers(0, len(faces), n)
    w = rng.dirichlet(np.ones(3), n)
    return np.einsum("pa,pai->pi", w, verts[faces[t]]) + noise * rng.standard_normal((n, 3))


def make_pairs(system: po.PoissonSystem, n: int, seed: int = 0, n_points: int = 500):
    """n stand-in pairs (x0, scan_canonical, target): x0 a mild deformation, target a stronger one."""
    pairs = []
    for i in range(n):
        target = deformed(system.verts, seed + i)
        x0 = 0.5 * (system.verts + target) + 0.02 * system.verts  # halfway: the "PCA fit" misses detail
        pairs.append((x0, surface_points(target, system.faces, n_points, seed + 100 + i), target))
    return pairs


def scaled_pairs(system: po.PoissonSystem, n: int):
    """n pairs (x0, scan_canonical, target) that share one learnable relation: the target is X0 scaled by 1.1."""
    pairs = []
    for i in range(n):
        x0 = deformed(system.verts, i)
        pairs.append((x0, surface_points(1.1 * x0, system.faces, 500, 100 + i), 1.1 * x0))
    return pairs


@pytest.fixture(scope="module")
def sphere():
    return po.poisson_system(*icosphere(2))


@pytest.fixture(scope="module")
def samples(sphere):
    cfg = tiny_config()
    return [njf_inputs.prepare_sample(sphere, x0, scan, target, config=cfg) for x0, scan, target in make_pairs(sphere, 3)]


@pytest.fixture(scope="module")
def trained(sphere, samples):
    return njf.train_njf(sphere, samples, tiny_config(), progress=False)


def state_equal(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


# ---- identity start and the parameterization --------------------------------------------------------------


def test_untrained_model_reproduces_x0(sphere, samples):
    model = njf_network.NJFModel(tiny_config())
    pairs = make_pairs(sphere, 3)
    for pred, (x0, _, _) in zip(njf.predict(model, sphere, samples), pairs):
        np.testing.assert_allclose(pred, x0, atol=1e-12)


def test_untrained_model_reproduces_x0_on_template(template):
    system = po.poisson_system(template.verts, template.faces)
    cfg = tiny_config()
    x0 = deformed(template.verts, 3)
    scan = surface_points(x0, template.faces, 2000, 4)
    sample = njf_inputs.prepare_sample(system, x0, scan, config=cfg)
    (pred,) = njf.predict(njf_network.NJFModel(cfg), system, [sample])
    np.testing.assert_allclose(pred, x0, atol=1e-10)


def test_perfect_deltas_reach_target(sphere, samples):
    """A = (J(X) - J(X0)) B integrates to the target exactly: zero loss is reachable."""
    s = samples[0]
    deltas = (s.target_tangent - s.base_tangent).float()[None]
    P = njf_network.jacobians_of(sphere, s.base_jacobians[None], deltas.double())
    verts = po.PoissonSolve.apply(P, sphere)
    np.testing.assert_allclose(verts[0].numpy(), s.target.numpy(), atol=1e-10)
    _, vertex, jacobian = njf_network.losses(tiny_config(), [s], deltas.double(), verts, "cpu")
    assert vertex.item() < 1e-12 and jacobian.item() < 1e-12


# ---- features against naive oracles -----------------------------------------------------------------------


def naive_vertex_normals(verts, faces):
    out = np.zeros_like(verts)
    for a, b, c in faces:
        n = np.cross(verts[b] - verts[a], verts[c] - verts[a])  # length 2 * area: area weighting
        for v in (a, b, c):
            out[v] += n
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def test_vertex_normals_match_naive(sphere):
    x = deformed(sphere.verts, 5)
    np.testing.assert_allclose(njf_inputs.vertex_normals(sphere, x), naive_vertex_normals(x, sphere.faces), atol=1e-12)


def test_face_features_match_naive(sphere):
    cfg = tiny_config(n_neighbours=3, smoothing_steps=0)
    x0, scan, _ = make_pairs(sphere, 1, seed=9)[0]
    feats = njf_inputs.face_features(sphere, x0, scan, cfg)
    assert feats.shape == (sphere.n_faces, njf_inputs.FACE_FEATURES)
    faces = sphere.faces
    n = naive_vertex_normals(x0, faces)
    # per vertex: mean of the 3 nearest scan points (brute force), offset, along-normal, nearest distance
    d = np.linalg.norm(scan[None] - x0[:, None], axis=2)
    near = np.argsort(d, axis=1)[:, :3]
    offsets = scan[near].mean(1) - x0
    offsets *= np.minimum(1, cfg.max_offset_m / np.linalg.norm(offsets, axis=1, keepdims=True))
    along = (offsets * n).sum(1)
    nearest = np.minimum(d.min(1), cfg.max_offset_m)
    c = x0[faces].mean(1) - x0.mean(0)
    fn = np.cross(x0[faces[:, 1]] - x0[faces[:, 0]], x0[faces[:, 2]] - x0[faces[:, 0]])
    fn /= np.linalg.norm(fn, axis=1, keepdims=True)
    J0 = naive_jacobians(sphere.verts, faces, x0) @ sphere.frames
    Je = (naive_jacobians(sphere.verts, faces, along[:, None] * n) @ sphere.frames).reshape(-1, 6)
    want = np.concatenate([c, fn, J0.reshape(-1, 6), offsets[faces].mean(1), along[faces],
                           nearest[faces].max(1, keepdims=True), Je, along[faces], Je], axis=1)
    np.testing.assert_allclose(feats, want, atol=1e-9)


def test_smoothing_averages_one_ring(sphere):
    S = njf_inputs.smoothing_matrix(sphere)
    v = 7
    ring = np.unique(sphere.faces[(sphere.faces == v).any(1)])
    x = np.random.default_rng(0).standard_normal(sphere.n_verts)
    assert (S @ x)[v] == pytest.approx(x[ring].mean())


# ---- training ----------------------------------------------------------------------------------------------


def test_training_lowers_loss_on_one_pair(sphere, samples):
    model, history = njf.train_njf(sphere, samples[:1], tiny_config(epochs=25), progress=False)
    assert history["loss"][-1] < 0.5 * history["loss"][0]
    assert len(history["loss"]) == 25 and history["steps"] == 25
    assert history["seconds"] > 0 and history["seconds_per_step"] > 0
    pair = make_pairs(sphere, 1)[0]
    (pred,) = njf.predict(model, sphere, samples[:1])
    assert np.linalg.norm(pred - pair[2], axis=1).mean() < np.linalg.norm(pair[0] - pair[2], axis=1).mean()


def test_training_is_deterministic(sphere, samples, trained):
    model_a, hist_a = trained
    model_b, hist_b = njf.train_njf(sphere, samples, tiny_config(), progress=False)
    assert state_equal(model_a.state_dict(), model_b.state_dict())
    assert hist_a["loss"] == hist_b["loss"]
    model_c, _ = njf.train_njf(sphere, samples, tiny_config(seed=1), progress=False)
    assert not state_equal(model_a.state_dict(), model_c.state_dict())


def test_training_leaves_global_rng_and_threads_alone(sphere, samples):
    torch.manual_seed(123)
    threads = torch.get_num_threads()
    njf.train_njf(sphere, samples[:1], tiny_config(epochs=1, threads=1), progress=False)
    assert torch.get_num_threads() == threads
    after = torch.rand(1)
    torch.manual_seed(123)
    assert torch.equal(after, torch.rand(1))


def test_warm_start(sphere, samples, trained):
    model, hist = trained
    warm, warm_hist = njf.train_njf(sphere, samples, tiny_config(epochs=1), init_state=model, progress=False)
    assert warm_hist["loss"][0] < hist["loss"][0]
    assert torch.equal(warm.feature_mean, model.feature_mean)
    with pytest.raises(ValueError, match="init_state"):
        njf.train_njf(sphere, samples, tiny_config(width=32), init_state=model.state_dict(), progress=False)


def test_training_with_regularization_and_batches_runs(sphere, samples):
    cfg = tiny_config(epochs=2, batch_size=2, weight_decay=0.01, feature_noise=0.1)
    _, history = njf.train_njf(sphere, samples, cfg, progress=False)
    assert history["steps"] == 4 and np.isfinite(history["loss"]).all()


def test_validation_keeps_best_epoch(sphere):
    cfg = tiny_config(epochs=6, validation_fraction=0.25)
    samples = [njf_inputs.prepare_sample(sphere, x0, scan, target, config=cfg) for x0, scan, target in scaled_pairs(sphere, 4)]
    model, history = njf.train_njf(sphere, samples, cfg, progress=False)
    assert history["n_train"] == 3 and history["n_validation"] == 1 and history["steps"] == 18
    val = history["validation_loss"]
    assert min(val) < history["initial_validation_loss"]  # training helped the held-out pair here
    assert len(val) == 6 and history["best_epoch"] == int(np.argmin(val)) + 1
    held_out = [s for s in samples if njf.validation_loss(model, sphere, [s], cfg, "cpu") == pytest.approx(min(val))]
    assert len(held_out) == 1  # the returned weights are those of the best epoch


def test_validation_keeps_starting_weights_when_no_epoch_helps(sphere):
    """A held-out pair whose target is X0 itself: every trained epoch moves away from it, so the fresh model
    (X' = X0) is returned with best_epoch 0."""
    cfg = tiny_config(epochs=4, validation_fraction=0.25)
    pairs = scaled_pairs(sphere, 4)
    held = njf.split_validation(list(range(4)), 0.25, np.random.default_rng(cfg.seed))[1]
    assert len(held) == 1
    pairs[held[0]] = (pairs[held[0]][0], pairs[held[0]][1], pairs[held[0]][0])  # target = X0
    samples = [njf_inputs.prepare_sample(sphere, x0, scan, target, config=cfg) for x0, scan, target in pairs]
    model, history = njf.train_njf(sphere, samples, cfg, progress=False)
    assert history["best_epoch"] == 0 and history["steps"] == 12
    assert min(history["validation_loss"]) > history["initial_validation_loss"]
    for pred, (x0, _, _) in zip(njf.predict(model, sphere, samples), pairs):
        np.testing.assert_allclose(pred, x0, atol=1e-12)


def test_training_stops_patience_epochs_after_the_last_best(sphere):
    """The held-out pair of the test above: no epoch beats the starting weights, so with patience 2 training
    ends after epoch 2 with the same model that all 6 epochs give."""
    pairs = scaled_pairs(sphere, 4)
    held = njf.split_validation(list(range(4)), 0.25, np.random.default_rng(0))[1]
    pairs[held[0]] = (pairs[held[0]][0], pairs[held[0]][1], pairs[held[0]][0])  # target = X0
    runs = {}
    for patience in (2, None):
        cfg = tiny_config(epochs=6, validation_fraction=0.25, patience=patience)
        samples = [njf_inputs.prepare_sample(sphere, x0, scan, target, config=cfg) for x0, scan, target in pairs]
        runs[patience] = (samples, *njf.train_njf(sphere, samples, cfg, progress=False))
    (samples, early, h2), (_, full, h_all) = runs[2], runs[None]
    assert h2["epochs"] == 2 and h2["steps"] == 6 and len(h2["validation_loss"]) == 2 and h2["best_epoch"] == 0
    assert h_all["epochs"] == 6 and h_all["steps"] == 18 and h_all["best_epoch"] == 0
    for a, b in zip(njf.predict(early, sphere, samples), njf.predict(full, sphere, samples)):
        np.testing.assert_array_equal(a, b)


class Crash(Exception):
    pass


def test_a_stopped_training_resumes_to_the_same_model(sphere, tmp_path, monkeypatch):
    """A training killed after its third epoch and started again with the same key goes on from there: the
    same weights, losses and held-out losses as a training never stopped (every random stream in play: the
    held-out split, the batch order and the feature noise). Another key starts from the beginning."""
    cfg = tiny_config(epochs=6, validation_fraction=0.25, batch_size=2, feature_noise=0.1, patience=None)
    samples = [njf_inputs.prepare_sample(sphere, x0, scan, target, config=cfg) for x0, scan, target in scaled_pairs(sphere, 5)]
    whole, h_whole = njf.train_njf(sphere, samples, cfg, progress=False)
    path = tmp_path / "njf.training.pt"
    write, written = njf._write_training_state, []

    def write_then_crash(resume, state):
        write(resume, state)
        written.append(len(state["history"]["loss"]))
        if len(written) == 3:
            raise Crash

    monkeypatch.setattr(njf, "_write_training_state", write_then_crash)
    with pytest.raises(Crash):
        njf.train_njf(sphere, samples, cfg, progress=False, resume=(path, "key-a"))
    monkeypatch.setattr(njf, "_write_training_state", write)
    assert written == [1, 2, 3] and path.is_file()
    resumed, h_resumed = njf.train_njf(sphere, samples, cfg, progress=False, resume=(path, "key-a"))
    assert state_equal(resumed.state_dict(), whole.state_dict())
    for key in ("loss", "vertex_loss", "jacobian_loss", "validation_loss", "initial_validation_loss", "best_epoch",
                "epochs", "steps"):
        assert h_resumed[key] == h_whole[key], key
    assert h_resumed["epochs"] == 6 and h_resumed["steps"] == 12

    # the state now holds all six epochs: the same key gives the same model at once, another key retrains
    again, h_again = njf.train_njf(sphere, samples, cfg, progress=False, resume=(path, "key-a"))
    assert state_equal(again.state_dict(), whole.state_dict()) and h_again["loss"] == h_whole["loss"]
    other, h_other = njf.train_njf(sphere, samples, dataclasses.replace(cfg, seed=1),
                                   progress=False, resume=(path, "key-b"))
    assert h_other["epochs"] == 6 and not state_equal(other.state_dict(), whole.state_dict())


def test_a_torn_training_state_is_ignored(sphere, samples, trained, tmp_path):
    path = tmp_path / "njf.training.pt"
    path.write_bytes(b"not a torch file")
    model, history = njf.train_njf(sphere, samples, tiny_config(), progress=False, resume=(path, "k"))
    assert state_equal(model.state_dict(), trained[0].state_dict()) and history["loss"] == trained[1]["loss"]
    assert torch.load(path, weights_only=True)["key"] == "k"  # overwritten by the training's own state


def test_training_needs_targets(sphere):
    x0, scan, _ = make_pairs(sphere, 1)[0]
    sample = njf_inputs.prepare_sample(sphere, x0, scan, config=tiny_config())
    with pytest.raises(ValueError, match="no target"):
        njf.train_njf(sphere, [sample], tiny_config(), progress=False)
    with pytest.raises(ValueError, match="no samples"):
        njf.train_njf(sphere, [], tiny_config(), progress=False)


# ---- inference ---------------------------------------------------------------------------------------------


def test_predict_batch_equals_single(sphere, samples, trained):
    model, _ = trained
    batched = njf.predict(model, sphere, samples, batch_size=3)
    single = [njf.predict(model, sphere, [s])[0] for s in samples]
    for a, b in zip(batched, single):
        assert a.shape == (sphere.n_verts, 3)
        np.testing.assert_allclose(a, b, atol=1e-6)


def test_predict_keeps_x0_centroid_and_tracks_no_gradient(sphere, samples, trained):
    model, _ = trained
    preds = njf.predict(model, sphere, samples)
    for pred, (x0, _, _) in zip(preds, make_pairs(sphere, 3)):
        np.testing.assert_allclose(pred.mean(0), x0.mean(0), atol=1e-9)
    assert all(p.grad is None for p in model.parameters())


def test_predict_rejects_mismatched_samples(sphere, samples, trained):
    model, _ = trained
    x0, scan, _ = make_pairs(sphere, 1)[0]
    other = njf_inputs.prepare_sample(sphere, x0, scan, config=tiny_config(n_neighbours=2))
    with pytest.raises(ValueError, match="n_neighbours"):
        njf.predict(model, sphere, [other])
    bigger = po.poisson_system(*icosphere(3))
    with pytest.raises(ValueError, match="another template"):
        njf.predict(model, bigger, samples)


def test_prepare_sample_checks_inputs(sphere):
    x0, scan, target = make_pairs(sphere, 1)[0]
    cfg = tiny_config()
    with pytest.raises(ValueError, match=r"x0 must have shape"):
        njf_inputs.prepare_sample(sphere, x0[:-1], scan, config=cfg)
    with pytest.raises(ValueError, match=r"scan_canonical must have shape"):
        njf_inputs.prepare_sample(sphere, x0, scan[:, :2], config=cfg)
    with pytest.raises(ValueError, match="fewer than n_neighbours"):
        njf_inputs.prepare_sample(sphere, x0, scan[:2], config=cfg)
    bad = scan.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        njf_inputs.prepare_sample(sphere, x0, bad, config=cfg)
    with pytest.raises(ValueError, match="target must have shape"):
        njf_inputs.prepare_sample(sphere, x0, scan, target[:5], config=cfg)


def test_prepare_sample_is_deterministic_and_does_not_mutate(sphere):
    x0, scan, target = make_pairs(sphere, 1)[0]
    copies = [a.copy() for a in (x0, scan, target)]
    a = njf_inputs.prepare_sample(sphere, x0, scan, target, config=tiny_config())
    b = njf_inputs.prepare_sample(sphere, x0, scan, target, config=tiny_config())
    for f in dataclasses.fields(njf_inputs.Sample):
        va, vb = getattr(a, f.name), getattr(b, f.name)
        assert torch.equal(va, vb) if isinstance(va, torch.Tensor) else va == vb
    for arr, copy in zip((x0, scan, target), copies):
        np.testing.assert_array_equal(arr, copy)


# ---- config ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("change", [dict(width=0), dict(depth=-1), dict(epochs=1.5), dict(lr=0.0),
                                    dict(lr_final_ratio=0.0), dict(threads=0), dict(device="tpu"),
                                    dict(vertex_loss_weight=-1.0), dict(vertex_loss_weight=0, jacobian_loss_weight=0),
                                    dict(max_offset_m=float("nan")), dict(n_neighbours=True), dict(patience=0),
                                    dict(patience=True)])
def test_config_validation(change):
    with pytest.raises(ConfigError):
        njf_config.NJFConfig(**change)


def test_config_json_round_trip():
    cfg = tiny_config(seed=5, threads=None)
    assert njf_config.NJFConfig.from_json(cfg.to_json()) == cfg
    with pytest.raises(ConfigError, match="unknown"):
        njf_config.NJFConfig.from_json(json.dumps({"wdith": 3}))


# ---- checkpoints -------------------------------------------------------------------------------------------


def test_checkpoint_round_trip_gives_identical_outputs(sphere, samples, trained, tmp_path):
    model, _ = trained
    path = njf_checkpoint.save_checkpoint(model, model.config, tmp_path / "njf.safetensors")
    loaded = njf_checkpoint.load_checkpoint(path, sphere)
    assert loaded.config == model.config and not loaded.training
    assert state_equal(loaded.state_dict(), model.state_dict())
    for a, b in zip(njf.predict(model, sphere, samples), njf.predict(loaded, sphere, samples)):
        np.testing.assert_array_equal(a, b)


def test_tampered_checkpoint_fails(sphere, trained, tmp_path):
    model, _ = trained
    path = njf_checkpoint.save_checkpoint(model, model.config, tmp_path / "njf.safetensors")
    data = bytearray(path.read_bytes())
    data[-5] ^= 0x01  # one bit of the last tensor
    path.write_bytes(bytes(data))
    with pytest.raises(njf_checkpoint.NJFCheckpointError, match="content hash"):
        njf_checkpoint.load_checkpoint(path, sphere)


def test_checkpoint_with_edited_metadata_fails(sphere, trained, tmp_path):
    from safetensors.torch import load_file, save_file
    from safetensors import safe_open

    model, _ = trained
    path = njf_checkpoint.save_checkpoint(model, model.config, tmp_path / "njf.safetensors")
    with safe_open(str(path), framework="pt") as fh:
        meta = fh.metadata()
    meta["config"] = meta["config"].replace('"lr": 0.003', '"lr": 0.1')
    save_file(load_file(path), path, metadata=meta)
    with pytest.raises(njf_checkpoint.NJFCheckpointError, match="content hash"):
        njf_checkpoint.load_checkpoint(path, sphere)


def test_truncated_or_foreign_checkpoint_fails(sphere, trained, tmp_path):
    model, _ = trained
    path = njf_checkpoint.save_checkpoint(model, model.config, tmp_path / "njf.safetensors")
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(njf_checkpoint.NJFCheckpointError, match="not a readable"):
        njf_checkpoint.load_checkpoint(path, sphere)
    torch.save(model.state_dict(), path)  # a pickle, not safetensors
    with pytest.raises(njf_checkpoint.NJFCheckpointError):
        njf_checkpoint.load_checkpoint(path, sphere)
    with pytest.raises(FileNotFoundError):
        njf_checkpoint.load_checkpoint(tmp_path / "missing.safetensors", sphere)


def test_wrong_shape_checkpoint_fails(sphere, trained, tmp_path):
    """A checkpoint with a valid hash whose tensors do not fit the network of its config."""
    from safetensors.torch import save_file

    model, _ = trained
    tensors = {k: v.clone() for k, v in model.state_dict().items()}
    tensors["head.weight"] = torch.zeros(6, 99)
    meta = {"format": njf_checkpoint.FORMAT_NAME, "format_version": str(njf_checkpoint.FORMAT_VERSION), "config": model.config.to_json(),
            "topology": model.topology, "face_features": str(njf_inputs.FACE_FEATURES)}
    meta["content_sha256"] = njf_checkpoint.content_hash(tensors, meta)
    path = tmp_path / "wrong.safetensors"
    save_file(tensors, path, metadata=meta)
    with pytest.raises(njf_checkpoint.NJFCheckpointError, match="wrong shapes.*head.weight"):
        njf_checkpoint.load_checkpoint(path, sphere)


def test_checkpoint_for_another_template_fails(trained, tmp_path):
    model, _ = trained
    path = njf_checkpoint.save_checkpoint(model, model.config, tmp_path / "njf.safetensors")
    with pytest.raises(njf_checkpoint.NJFCheckpointError, match="another template") as info:
        njf_checkpoint.load_checkpoint(path, po.poisson_system(*icosphere(3)))
    assert isinstance(info.value, BlissError) and isinstance(info.value, ValueError)


def test_save_checks_config(trained, tmp_path):
    model, _ = trained
    with pytest.raises(ConfigError, match="do not match"):
        njf_checkpoint.save_checkpoint(model, tiny_config(width=64), tmp_path / "x.safetensors")


# ---- the pose correction (ridge regression from the fitted pose to X - X0) ----------------------------------

def test_pose_correction_recovers_a_linear_relation():
    rng = np.random.default_rng(0)
    features = rng.standard_normal((40, 6))
    features[:, 5] = 0.3  # a constant column (a joint the fit never moves) gets no weight
    true_w, true_b = 0.01 * rng.standard_normal((6, 12, 3)), 0.003 * rng.standard_normal((12, 3))
    true_w[5] = 0.0
    residuals = np.einsum("nd,dvk->nvk", features, true_w) + true_b + 1e-4 * rng.standard_normal((40, 12, 3))
    fit = pose_correction.fit_pose_correction(features, residuals)
    assert fit.ridge_weight is not None and fit.loo_rmse_m < 0.1 * fit.zero_rmse_m
    assert np.isinf(fit.scale[5]) and fit.loo.shape == (40, 12, 3)
    new = rng.standard_normal((10, 6))
    new[:, 5] = 0.3
    model = njf_network.NJFModel(tiny_config(), "", *njf_network.correction_shape(
        {"pose_mean": fit.mean, "correction_coefficients": fit.coefficients, "correction_bias": fit.bias}))
    model.set_pose_correction(fit)
    predicted = model.pose_correction(torch.from_numpy(new)).numpy()
    expected = np.einsum("nd,dvk->nvk", new, true_w) + true_b
    assert np.abs(predicted - expected).max() < 0.05 * np.abs(expected).max()


def test_pose_correction_is_zero_without_evidence():
    rng = np.random.default_rng(1)
    few = pose_correction.fit_pose_correction(rng.standard_normal((2, 4)), rng.standard_normal((2, 5, 3)))
    assert few.ridge_weight is None and few.basis.shape == (0, 4) and not few.bias.any() and few.loo is None
    # zero-mean noise unrelated to the features: no ridge weight beats a zero correction in leave-one-out error
    noise = pose_correction.fit_pose_correction(rng.standard_normal((12, 30)), 0.01 * rng.standard_normal((12, 5, 3)))
    assert noise.ridge_weight is None and noise.loo is None and not noise.bias.any()
    assert noise.loo_rmse_m == noise.zero_rmse_m


def test_pose_correction_keeps_the_shape_it_can_predict_and_drops_a_shift_it_cannot():
    # a head's case: the residual's shape follows the pose, its mean (the neck's unobservable length) is a large
    # shift unrelated to it; one ridge weight for both would be chosen for the shift
    rng = np.random.default_rng(3)
    features = rng.standard_normal((20, 6))
    true_w = 0.002 * rng.standard_normal((6, 12, 3))
    true_w -= true_w.mean(axis=1, keepdims=True)  # a change of shape only
    shape = np.einsum("nd,dvk->nvk", features, true_w)
    shift = 0.02 * rng.standard_normal((20, 1, 3))
    fit = pose_correction.fit_pose_correction(features, shape + shift + 1e-5 * rng.standard_normal((20, 12, 3)))
    assert fit.ridge_weight is not None and fit.translation_ridge_weight is None
    new = rng.standard_normal((50, 6))
    z = (new - fit.mean) / fit.scale
    predicted = ((z @ fit.basis.T) @ fit.coefficients + fit.bias).reshape(50, 12, 3)
    expected = np.einsum("nd,dvk->nvk", new, true_w)
    # the shape is recovered, and no shift beyond the pairs' mean one is added
    centred = predicted - predicted.mean(axis=1, keepdims=True)
    assert np.abs(centred - expected).mean() < 0.1 * np.abs(expected).mean()
    assert np.abs(predicted.mean(axis=1) - shift.mean(axis=0)).max() < 0.1 * np.abs(shift).max()


def _refitted_nested_mse(features, targets, weights):
    """The nested check by brute force: every fold and every inner fold refitted (a ridge with an unpenalized
    intercept on the features standardized on all pairs)."""
    keep = features.std(0) > 1e-9
    a = (features[:, keep] - features[:, keep].mean(0)) / features[:, keep].std(0)

    def predict(train, row, lam):
        x, y = a[train], targets[train]
        xc, yc = x - x.mean(0), y - y.mean(0)
        beta = np.linalg.solve(xc.T @ xc + lam * np.eye(x.shape[1]), xc.T @ yc)
        return y.mean(0) + (a[row] - x.mean(0)) @ beta

    n, errors = len(targets), []
    for i in range(n):
        rest = [j for j in range(n) if j != i]
        best, choice = np.mean([(targets[j] ** 2).sum() for j in rest]), None  # zero correction
        for lam in weights:
            inner = np.mean([((targets[j] - predict([k for k in rest if k != j], j, lam)) ** 2).sum() for j in rest])
            if inner < best:
                best, choice = inner, lam
        predicted = 0.0 if choice is None else predict(rest, i, choice)
        errors.append(((targets[i] - predicted) ** 2).sum())
    return float(np.mean(errors))


@pytest.mark.parametrize("signal", [0.0, 0.3, 3.0])
def test_the_nested_check_is_every_fold_refitted(signal):
    """`_nested_mse`'s leave-two-out form (one hat matrix a weight) gives what refitting every fold gives."""
    rng = np.random.default_rng(5)
    features = rng.standard_normal((14, 5)) * np.array([0.1, 1.0, 3.0, 1.0, 10.0])
    features[:, 3] = 0.7  # constant: no weight
    targets = signal * features @ rng.standard_normal((5, 8)) + rng.standard_normal((14, 8))
    expected = _refitted_nested_mse(features, targets, pose_correction.RIDGE_WEIGHTS)
    ridge = pose_correction._Ridge.of(features)
    assert pose_correction._nested_mse(ridge, targets, pose_correction.RIDGE_WEIGHTS) == pytest.approx(expected,
                                                                                                   rel=1e-9)


def posed_pairs(system: po.PoissonSystem, n: int, n_joints: int = 3):
    """n pairs (x0, scan, target, pose): the target is X0 scaled along x by 1 + 0.3 x (the second joint's
    first angle), a shape error that follows the pose."""
    rng = np.random.default_rng(7)
    out = []
    for x0, _, _ in make_pairs(system, n):
        pose = np.concatenate([0.1 * rng.standard_normal(3 * n_joints), rng.standard_normal(3)])
        target = x0 * np.array([1.0 + 0.3 * pose[3], 1.0, 1.0])
        out.append((x0, surface_points(target, system.faces, 500, n), target, pose))
    return out


def test_training_fits_the_pose_correction_and_predict_applies_it(sphere, tmp_path):
    cfg = tiny_config(epochs=1, correction_shape=False)  # the pose alone (the shape: the next test)
    samples = [njf_inputs.prepare_sample(sphere, x0, scan, target, pose=pose, config=cfg)
               for x0, scan, target, pose in posed_pairs(sphere, 20)]
    model, history = njf.train_njf(sphere, samples, cfg, progress=False)
    assert model.n_pose_features == 3 * 3 - 3 and history["correction_ridge_weight"] is not None
    assert history["correction_loo_rmse_cm"] < 0.5 * history["x0_rmse_cm"]
    x0, _, _, pose = posed_pairs(sphere, 21)[-1]
    pose[3] = 0.5  # a new scan whose X0 is 15 % short along x
    target = x0 * np.array([1.15, 1.0, 1.0])
    scan = surface_points(target, sphere.faces, 500, 21)
    new = njf_inputs.prepare_sample(sphere, x0, scan, pose=pose, config=cfg)
    (pred,) = njf.predict(model, sphere, [new])
    assert np.abs(pred - target).mean() < 0.2 * np.abs(x0 - target).mean()
    # the correction is part of the checkpoint
    loaded = njf_checkpoint.load_checkpoint(njf_checkpoint.save_checkpoint(model, model.config, tmp_path / "njf.safetensors"), sphere)
    np.testing.assert_array_equal(njf.predict(loaded, sphere, [new])[0], pred)
    # a model with a correction needs the pose of each sample
    with pytest.raises(ValueError, match="pose"):
        njf.predict(model, sphere, [njf_inputs.prepare_sample(sphere, x0, scan, config=cfg)])


def test_the_correction_reads_x0s_coordinates_in_the_space(sphere):
    """With `correction_shape` the correction's inputs are the pose and X0's coordinates in the round's space: an
    error of X0 that follows its shape (here a stretch along z, 3 % of the sphere's radius per unit of X0's
    first coordinate) is learned, where the pose alone cannot tell it."""
    from bliss_core.shape_space import fit_shape_space, project

    space = fit_shape_space(np.stack([deformed(sphere.verts, i) for i in range(30)]), k=3)
    rng = np.random.default_rng(3)

    def pair(i):
        x0 = deformed(sphere.verts, i)
        target = x0 + 0.03 * project(space, x0)[0] * sphere.verts * np.array([0.0, 0.0, 1.0])
        pose = np.concatenate([0.1 * rng.standard_normal(9), rng.standard_normal(3)])
        return x0, surface_points(target, sphere.faces, 500, i), target, pose

    pairs, (x0, scan, target, pose) = [pair(i) for i in range(20)], pair(40)
    errors = {}
    for with_shape in (True, False):
        cfg = tiny_config(epochs=1, correction_shape=with_shape)
        model, _ = njf.train_njf(sphere, [njf_inputs.prepare_sample(sphere, *p[:3], pose=p[3], space=space, config=cfg)
                                          for p in pairs], cfg, progress=False)
        assert model.n_pose_features == 6 + (3 if with_shape else 0)
        (pred,) = njf.predict(model, sphere, [njf_inputs.prepare_sample(sphere, x0, scan, pose=pose, space=space,
                                                                        config=cfg)])
        errors[with_shape] = np.abs(pred - target).mean() / np.abs(x0 - target).mean()
    assert errors[True] < 0.3 < 0.7 < errors[False]
    with pytest.raises(ValueError, match="space"):
        njf_inputs.prepare_sample(sphere, x0, scan, pose=pose, config=tiny_config())


def test_pose_features_drop_root_rotation_and_translation():
    pose = np.arange(15.0)
    np.testing.assert_array_equal(njf_inputs.pose_features(pose), np.arange(3.0, 12.0))
    with pytest.raises(ValueError, match="pose vector"):
        njf_inputs.pose_features(np.zeros(7))


def test_a_version_1_checkpoint_loads_without_a_centroid_offset(sphere, samples, trained, tmp_path):
    """Rounds trained before the pose correction keep working: their checkpoints load without one."""
    from safetensors.torch import save_file

    model, _ = trained
    tensors = {k: v.contiguous() for k, v in model.state_dict().items() if k not in pose_correction.CORRECTION_BUFFERS}
    meta = {"format": njf_checkpoint.FORMAT_NAME, "format_version": "1", "config": model.config.to_json(),
            "topology": model.topology, "face_features": str(njf_inputs.FACE_FEATURES)}
    meta["content_sha256"] = njf_checkpoint.content_hash(tensors, meta)
    save_file(tensors, tmp_path / "v1.safetensors", metadata=meta)
    loaded = njf_checkpoint.load_checkpoint(tmp_path / "v1.safetensors", sphere)
    assert loaded.n_pose_features == 0
    for a, b in zip(njf.predict(model, sphere, samples), njf.predict(loaded, sphere, samples)):
        np.testing.assert_array_equal(a, b)
    meta["format_version"] = "3"
    meta["content_sha256"] = njf_checkpoint.content_hash(tensors, meta)
    save_file(tensors, tmp_path / "v3.safetensors", metadata=meta)
    with pytest.raises(njf_checkpoint.NJFCheckpointError, match="format '3'"):
        njf_checkpoint.load_checkpoint(tmp_path / "v3.safetensors", sphere)
