"""The deformation network f of BLiSS: Neural Jacobian Fields conditioned on a scan (paper sections 3.3-3.4).

f maps the PCA fit X0 (V, 3, canonical pose) and the scan S to a registration X' in template topology:

    P_t = J_t(X0) + A_t B_t^T,      A = MLP(per-face features, global codes),      X' = Poisson(P) + mean(X0),

with J_t(X0) the Jacobian of X0 on face t of the source mesh of a `PoissonSystem` (the template), B_t that
face's tangent frame (3, 2) and A_t (3, 2) the predicted change of the Jacobian's in-plane part (its normal
part would drop out of the solve anyway). The MLP's last layer starts at zero, so an untrained model returns
X0 exactly (to float64 rounding of the solve). The solve fixes X' up to a translation and the losses are centred;
X' gets the centroid of X0, moved by the pose correction:

Pose correction (`fit_pose_correction`): the projection g trades shape for pose (a bent knee for a shorter shin,
the centroid off by about 1 cm per axis), and that error of X0 follows the fitted pose, and the shape g found.
A ridge regression from the pose's joint rotations (root excluded: it only places the scan) and X0's
coordinates in the round's shape space (`NJFConfig.correction_shape`; `njf_inputs.correction_features`) to the
per-vertex residual X - X0 is fitted in closed form on the training pairs, the residual's shape and its mean
(the centroid's shift) each with its own ridge weight picked by exact leave-one-out error and kept only where an
outer leave-one-out of the whole fit beats a zero correction (`fit_pose_correction`), and added to the output:
X' = Poisson(P) + mean(X0) + C(pose, X0). The network is trained on what the correction leaves, X - C_loo (each
pair's leave-one-out correction, so it sees the error a new scan will have). Their effect is measured in
docs/BENCHMARKS.md (benchmarks/bm_njf.py --real; "What f learns": at round 1 the correction carries f's gain).

Inputs are plain arrays (no dependency on the projection fit g):
- x0 (V, 3): the canonical PCA fit, metres.
- scan_canonical (P, 3): the scan's points un-posed into the canonical frame by the caller
  (`skinning.unpose_points` with the fitted pose), so that the scan and X0 live in one frame.

Per face t (`prepare_sample`, once per (scan, X0); an epoch does no KD-tree work), with every vertex v of X0,
its unit normal n_v and its k = n_neighbours nearest un-posed scan points q_1..k:
- geometry of X0 (12): face centroid (relative to the centroid of X0), unit normal, J_t(X0) B_t (stretch and
  rotation of the face against the template).
- scan evidence per vertex: o_v = mean(q) - x_v (clipped to max_offset_m), s_v = n_v . o_v (signed
  distance along the normal), r_v = distance to the nearest scan point (large over holes). Per face (22):
  mean of o over the corners (3), s at the 3 corners (3), max r over the corners (1), and the Jacobian of
  the normal displacement field s n, J_t(s n) B_t (6: the change of the face's Jacobian the scan asks
  for), the same two (3 + 6) for s smoothed over the mesh (`smoothing_steps` passes of 1-ring averaging:
  the 1-ring evidence is noisy).
- global codes (PointNet: shared 3 -> 64 -> 128 -> code_width layers, max-pooled) of n_shape_points fixed
  vertices of X0 and of n_scan_points scan points (fixed-seed subsample), both relative to the centroid of
  X0; their concatenation is projected once to the MLP's width and broadcast over the faces (cheaper than
  concatenating the codes to each of the F rows).
The per-point features of a PointNet before pooling are functions of one point's coordinates, so the
nearest scan points enter the face features as offsets, not through the scan encoder.

Loss (paper eq. 3): vertex_loss_weight * mean_v |X'_v - X_v|^2 (both centred, in vertex_unit_m^2: cm) +
jacobian_loss_weight * mean_t |P_t B_t - J_t(X) B_t|_F^2 (tangent-restricted Jacobians, unitless).

Training (`train_njf`): AdamW, one pair per step, cosine decay of the learning rate, and early stopping: a
seeded validation_fraction of the pairs is held out and the weights of the epoch with the lowest validation
loss are returned (the starting weights when no epoch beats them), and training ends `patience` epochs after
the last new best; why, measured: docs/BENCHMARKS.md.

Modules: `njf_config` (NJFConfig), `njf_inputs` (prepare_sample: the features above), `pose_correction`,
`njf_network` (the network, forward pass and loss), this one (train_njf, predict), `njf_checkpoint` (save and
load: safetensors with a content hash).

Dimension letters: V vertices, F faces, P scan points, C face features, B batch.
"""

from __future__ import annotations

import contextlib
import statistics
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from bliss_core import poisson
from bliss_core.errors import ConfigError
from bliss_core.njf_config import NJFConfig
from bliss_core.njf_inputs import Sample, sample_settings, topology_digest
from bliss_core.njf_network import NJFModel, correction_shape, forward_batch, losses, seeded_model, stack_field
from bliss_core.pose_correction import fit_correction_into

__all__ = ["predict", "split_validation", "train_njf", "validation_loss"]


def _device(config: NJFConfig) -> torch.device:
    if config.device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if config.device == "cuda" and not torch.cuda.is_available():
        raise ConfigError("NJFConfig.device='cuda' but torch sees no CUDA device; use 'auto' or 'cpu'.")
    return torch.device(config.device)


@contextlib.contextmanager
def _threads(n: int | None):
    before = torch.get_num_threads()
    if n is not None:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _check_samples(system, samples, config: NJFConfig, need_target: bool) -> list:
    samples = list(samples)
    if not samples:
        raise ValueError("no samples given; build them with prepare_sample.")
    digest = topology_digest(system)
    for i, s in enumerate(samples):
        if not isinstance(s, Sample):
            raise ValueError(f"samples[{i}] is a {type(s).__name__}, not a Sample; build it with prepare_sample.")
        if s.topology != digest:
            raise ValueError(f"samples[{i}] was prepared for another template (faces digest {s.topology}, this "
                             f"system's is {digest}); prepare it with this system.")
        have = (s.n_neighbours, s.n_scan_points, s.n_shape_points, s.smoothing_steps, s.max_offset_m)
        if have != sample_settings(config):
            raise ValueError(f"samples[{i}] was prepared with (n_neighbours, n_scan_points, n_shape_points, "
                             f"smoothing_steps, max_offset_m) = {have}, the model uses {sample_settings(config)}; "
                             "prepare it with config=model.config.")
        if need_target and not s.has_target:
            raise ValueError(f"samples[{i}] has no target; training needs prepare_sample(..., target=X).")
    return samples


def train_njf(system: poisson.PoissonSystem, samples, config: NJFConfig | None = None, init_state=None,
              progress: bool = True, resume: tuple[Path, str] | None = None):
    """Train f on pairs (X0, S_X) -> X. Returns (model in eval mode on the CPU, history).

    samples: Samples with targets (`prepare_sample(..., target=X, config=config)`); a seeded
    config.validation_fraction of them is held out to pick the best epoch (early stopping; epoch 0, the
    starting weights, counts too: when no epoch lowers the held-out loss, the fresh model (X' = X0) or the
    warm start is returned; training stops after config.patience epochs without a new best). init_state: None
    (fresh weights from config.seed; feature statistics from these samples), or a previous NJFModel or its
    state_dict to warm start from (its feature statistics are kept). history: loss, vertex_loss,
    jacobian_loss (per-epoch means over the training pairs), validation_loss (per epoch, empty without
    held-out pairs), initial_validation_loss (before the first epoch, with held-out pairs), best_epoch
    (1-based; 0: the starting weights were kept), epochs (run), resumed_after_epoch (0: not resumed), seconds
    (wall, since this call began), seconds_per_step (median), steps, n_train, n_validation, device, threads.
    Deterministic for a seed on the CPU with a fixed thread count.

    resume: None, or (path, key) with `key` a digest of everything the training depends on (its samples,
    config and warm start): the training's whole state (weights, optimizer, learning rate, random streams, the
    best epoch so far, history) is written to `path` after every epoch, and a training that finds a state of
    the same key there goes on after its epoch, to the same result as a training never stopped. A state of
    another key, or one that does not read back, is ignored (and overwritten). The caller removes the file once
    it has kept the model.
    """
    from tqdm.auto import tqdm

    config = NJFConfig() if config is None else config
    samples = _check_samples(system, samples, config, need_target=True)
    device = _device(config)
    t_start = time.perf_counter()
    with _threads(config.threads):
        state = None
        if init_state is not None:
            state = init_state.state_dict() if isinstance(init_state, nn.Module) else init_state
        model = seeded_model(config, topology_digest(system), *correction_shape(state or {}))
        if state is not None:
            try:
                model.load_state_dict(state, strict=True)
            except RuntimeError as exc:
                raise ValueError(f"init_state does not fit this config's network ({exc}).") from None
        else:
            feats = torch.cat([s.face_features for s in samples]).double()
            model.feature_mean.copy_(feats.mean(0).float())
            model.feature_std.copy_(feats.std(0).clamp_min(1e-8).float())
        samples, correction_info = fit_correction_into(model, system, samples)  # closed form, every training
        model.to(device)
        rng = np.random.default_rng(config.seed)
        train, held_out = split_validation(samples, config.validation_fraction, rng)
        optimizer = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
        steps_per_epoch = -(-len(train) // config.batch_size)
        total_steps = config.epochs * steps_per_epoch
        schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=max(total_steps, 1),
                                                              eta_min=config.lr * config.lr_final_ratio)
        generator = torch.Generator().manual_seed(config.seed)
        history = {"loss": [], "vertex_loss": [], "jacobian_loss": [], "validation_loss": []}
        step_times = []
        best = (np.inf, 0, None)  # (validation loss, epoch, state)
        saved = _read_training_state(resume)
        if saved is not None:  # go on after the epoch the state was written at
            model.load_state_dict(saved["model"])
            optimizer.load_state_dict(saved["optimizer"])
            schedule.load_state_dict(saved["schedule"])
            rng.bit_generator.state = saved["rng"]
            generator.set_state(saved["generator"])
            history, step_times = saved["history"], saved["step_times"]
            best = (saved["best_loss"], saved["best_epoch"], saved["best_state"])
        elif held_out:  # epoch 0: the starting weights (X' = X0 when fresh) stay unless an epoch beats them
            best = (validation_loss(model, system, held_out, config, device), 0,
                    {k: v.detach().clone() for k, v in model.state_dict().items()})
            history["initial_validation_loss"] = best[0]
        first = len(history["loss"])
        bar = tqdm(range(first, config.epochs), desc="njf", unit="epoch", disable=not progress, leave=False)
        for epoch in bar:
            if held_out and config.patience is not None and epoch - best[1] >= config.patience:
                break  # `patience` epochs without a new best: the rest would most likely not find one
            model.train()
            order = rng.permutation(len(train))
            sums = np.zeros(3)
            for start in range(0, len(order), config.batch_size):
                t0 = time.perf_counter()
                batch = [train[i] for i in order[start:start + config.batch_size]]
                deltas, _, verts = forward_batch(model, system, batch, device, generator, config.feature_noise)
                total, vertex, jacobian = losses(config, batch, deltas, verts, device)
                optimizer.zero_grad(set_to_none=True)
                total.backward()
                optimizer.step()
                schedule.step()
                step_times.append(time.perf_counter() - t0)
                sums += len(batch) * np.array([total.item(), vertex.item(), jacobian.item()])
            for key, value in zip(("loss", "vertex_loss", "jacobian_loss"), sums / len(train)):
                history[key].append(float(value))
            postfix = {"loss": f"{history['loss'][-1]:.4g}"}
            if held_out:
                val = validation_loss(model, system, held_out, config, device)
                history["validation_loss"].append(val)
                postfix["val"] = f"{val:.4g}"
                if val < best[0]:
                    best = (val, epoch + 1, {k: v.detach().clone() for k, v in model.state_dict().items()})
            bar.set_postfix(postfix)
            _write_training_state(resume, dict(
                model=model.state_dict(), optimizer=optimizer.state_dict(), schedule=schedule.state_dict(),
                rng=rng.bit_generator.state, generator=generator.get_state(), history=history,
                step_times=step_times, best_loss=best[0], best_epoch=best[1], best_state=best[2]))
        bar.close()
        optimizer.zero_grad(set_to_none=True)  # the returned model holds no stale gradients
        if best[2] is not None:
            model.load_state_dict(best[2])
    model.to("cpu").eval()
    history.update(seconds=time.perf_counter() - t_start, seconds_per_step=float(statistics.median(step_times)),
                   steps=len(step_times), best_epoch=best[1] if held_out else config.epochs,
                   epochs=len(history["loss"]), resumed_after_epoch=first if saved is not None else 0,
                   n_train=len(train), n_validation=len(held_out), device=str(device), threads=config.threads,
                   **correction_info)
    return model, history


def _read_training_state(resume: tuple[Path, str] | None) -> dict | None:
    """The training state saved at resume = (path, key) under the same key, or None (none, another key, or a
    file that does not read back: the training starts from its beginning)."""
    if resume is None or not Path(resume[0]).is_file():
        return None
    try:
        state = torch.load(resume[0], map_location="cpu", weights_only=True)
    except Exception:  # noqa: BLE001 - a torn or foreign file: train from the start, and overwrite it
        return None
    return state if isinstance(state, dict) and state.get("key") == resume[1] else None


def _write_training_state(resume: tuple[Path, str] | None, state: dict) -> None:
    """Write the training state to resume = (path, key), atomically (read back onto the CPU)."""
    if resume is None:
        return
    from bliss_core.tables import atomic_open

    with atomic_open(resume[0]) as f:
        torch.save(dict(state, key=resume[1]), f)


def split_validation(samples: list, fraction: float, rng: np.random.Generator) -> tuple[list, list]:
    """(training, held-out) samples: round(fraction * N) held out (>= 1 when fraction > 0 and N >= 2)."""
    n_val = int(round(fraction * len(samples)))
    if fraction > 0 and len(samples) >= 2:
        n_val = min(max(n_val, 1), len(samples) - 1)
    else:
        n_val = 0
    held = set(rng.permutation(len(samples))[:n_val].tolist())
    return ([s for i, s in enumerate(samples) if i not in held], [s for i, s in enumerate(samples) if i in held])


def validation_loss(model: NJFModel, system, samples: list, config: NJFConfig, device) -> float:
    """Mean loss (paper eq. 3) of the model over held-out samples, without gradients."""
    model.eval()
    total = 0.0
    with torch.no_grad():
        for s in samples:
            deltas, _, verts = forward_batch(model, system, [s], device)
            total += losses(config, [s], deltas, verts, device)[0].item()
    return total / len(samples)


def predict(model: NJFModel, system: poisson.PoissonSystem, samples, batch_size: int = 8) -> list[np.ndarray]:
    """X' = f(X0, S) for each sample: a list of (V, 3) float64 arrays, canonical, with X0's centroid, plus the
    model's pose correction (none for a model without one; a model with one needs samples prepared with pose=).

    No gradient tracking; samples are processed `batch_size` at a time (same results as one by one, to
    float32 rounding).
    """
    if not isinstance(model, NJFModel):
        raise ValueError(f"model must be an NJFModel, got {type(model).__name__}.")
    if model.topology and model.topology != topology_digest(system):
        raise ValueError(f"the model was trained for another template (faces digest {model.topology}, this "
                         f"system's is {topology_digest(system)}).")
    if batch_size < 1:
        raise ValueError(f"batch_size must be positive, got {batch_size}.")
    samples = _check_samples(system, samples, model.config, need_target=False)
    if model.n_pose_features:
        bad = [i for i, s in enumerate(samples) if s.pose_features.shape[0] != model.n_pose_features]
        if bad:
            raise ValueError(f"samples {bad[:5]} have {samples[bad[0]].pose_features.shape[0]} pose features, the "
                             f"model's pose correction takes {model.n_pose_features}; prepare them with "
                             "pose=<the fitted pose>.")
    device = next(model.parameters()).device
    out = []
    with _threads(model.config.threads), torch.inference_mode():
        was_training = model.training
        model.eval()
        for start in range(0, len(samples), batch_size):
            batch = samples[start:start + batch_size]
            _, _, verts = forward_batch(model, system, batch, device)
            verts = verts + stack_field(batch, "centroid", verts.device)[:, None, :]
            if model.n_pose_features:
                verts = verts + model.pose_correction(stack_field(batch, "pose_features", verts.device))
            out.extend(verts.cpu().numpy())
        model.train(was_training)
    return out
