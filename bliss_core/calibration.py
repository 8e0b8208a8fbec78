"""The calibration of a round's registrations: the error the per-scan path makes alike on alike bodies, learned
from registrations of the manual scans and taken off every registration of the round.

The final fit puts the registration on the scan. What the scan does not show (where the body's parts sit along
the surface; the canonical lean that a posed scan cannot tell from the hips' flexion: docs/BENCHMARKS.md, "What is
left: a lean of the whole canonical body") is left to the shape priors, and there the registration errs in ways
its own shape predicts. The calibration is a ridge regression from a registration X's whitened coordinates in the
principal directions of the round's manual registrations to its error T - X (T the manual registration):

    X_calibrated = X + C(project(B_manual, X)),

fitted by `pose_correction.fit_pose_correction` (f's pose correction: the same two-part ridge, its weights chosen
by exact leave-one-out, kept only where an outer leave-one-out beats no correction, so a round with too few pairs
to learn from gets none). That leave-one-out holds out the pair's registration, not its manual registration's
share of the principal directions, so it is a little optimistic: at paper scale it reports RMS 1.80 -> 1.70 cm
where rebuilding the directions without the held-out pair gives 1.73 (docs/BENCHMARKS.md, "What is left after
the calibration").

Its training registrations must err as a new scan's do (`cross_fitted_registrations`): each of f's training
pairs is registered from its X0 (fitted with a space that has not seen it: the round's for R_DEFORM, the round's
rebuilt without it for R_PCA), by f with the pair's leave-one-out pose correction in place of f's own (which has
seen the pair), and by a final fit in that space widened by the other R_DEFORM registrations. (f's network has
seen the pair; at round-1 conditions it keeps its starting weights.)

Pairs made from the round's own registrations (`made_scan`): a manual pair teaches the calibration one body, and
there are few. A registration that an earlier round accepted is a body too, though not the scan's own. Posed in a
manual pair's pose, with that pair's scan moved onto it (`transferred_scan`: its holes, density, noise and outliers
kept, so no scanner model is needed), it is a scan whose body is known exactly. The round's model registers it as
it registers any new scan, and the pair (registration, body) errs as the per-scan path errs on a body it has not
seen. At paper scale, round-1 conditions, 60 eval scans: the calibration from the 200 manual pairs gives 1.076 cm
centred; with 400 made pairs as well, 0.969 (docs/BENCHMARKS.md, "Pairs made from the round's registrations").

Dimension letters: N registrations, V vertices, K components, D features, P scan points.
"""

from __future__ import annotations

import dataclasses
import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bliss_core.chamfer import ScanIndex
from bliss_core.errors import BlissError, ConfigError
from bliss_core.fit import FitModel
from bliss_core.njf_inputs import correction_features
from bliss_core.poisson import face_areas_normals
from bliss_core.pose_correction import PoseCorrection, fit_pose_correction
from bliss_core.register import pose_registration, refine
from bliss_core.shape_space import ShapeSpace, Widening, fit_shape_space, project, widen_shape_space
from bliss_core.threads import done_in_threads

__all__ = ["Calibration", "CalibrationError", "CalibrationPair", "cross_fitted_registrations", "fit_calibration",
           "load_calibration", "made_scan", "save_calibration", "transferred_scan"]

FORMAT_NAME = "bliss-calibration"
_SPACE = ("mean", "components", "stddev", "explained_variance_ratio")
_CORRECTION = ("mean", "scale", "basis", "coefficients", "bias")


class CalibrationError(BlissError, ValueError):
    """A calibration file is malformed or fails its content hash."""


@dataclass(frozen=True, eq=False)
class Calibration:
    """X -> X + C(project(space, X)) (module doc). `space`: principal directions of the manual registrations;
    `correction`: the ridge from a registration's whitened coordinates there to its error (zero when none beat
    no correction). `version`: content hash."""

    space: ShapeSpace
    correction: PoseCorrection
    version: str = ""

    def __post_init__(self):
        if not self.version:
            object.__setattr__(self, "version", _content_version(self.space, self.correction))

    @property
    def active(self) -> bool:
        """Whether it changes a registration (a part of the ridge was kept)."""
        return self.correction.ridge_weight is not None or self.correction.translation_ridge_weight is not None

    def apply(self, verts) -> np.ndarray:
        """The calibrated registration (V, 3) of a canonical registration `verts` (V, 3), metres."""
        verts = np.asarray(verts, np.float64)
        if not self.active:
            return verts
        return verts + self.correction.evaluate(project(self.space, verts)).reshape(verts.shape)


def _content_version(space: ShapeSpace, correction: PoseCorrection) -> str:
    h = hashlib.sha256(f"{FORMAT_NAME};space={space.version}".encode())
    for name in _CORRECTION:
        a = np.ascontiguousarray(getattr(correction, name), dtype="<f8")
        h.update(f";{name}:{a.shape}".encode())
        h.update(a.tobytes())
    h.update(repr((correction.ridge_weight, correction.translation_ridge_weight)).encode())
    return h.hexdigest()[:16]


def fit_calibration(registrations, truths, components: int) -> Calibration:
    """The calibration learned from `registrations` (N, V, 3) of scans whose manual registrations are `truths`
    (N, V, 3), in the principal directions of those manual registrations (`components` of them at most, and at
    most N - 1)."""
    x = np.asarray(registrations, np.float64)
    t = np.asarray(truths, np.float64)
    if x.shape != t.shape or x.ndim != 3:
        raise ConfigError(f"registrations and truths must both have shape (N, V, 3), got {x.shape} and {t.shape}")
    if components < 1 or len(t) < 2:
        raise ConfigError(f"a calibration needs at least 2 registrations and 1 component, got {len(t)} and "
                          f"{components}")
    space = fit_shape_space(t, k=min(int(components), len(t) - 1))
    correction = fit_pose_correction(project(space, x).reshape(len(x), -1), t - x)
    return Calibration(space, dataclasses.replace(correction, loo=None))


@dataclass(frozen=True)
class CalibrationPair:
    """A training pair of the round's f (`scan_steps.prepare_pair`): X0 and g's pose, the manual registration
    (target), g's fit Chamfer (mm), the scan's points (P, 3), and, for a pair of R_PCA, the leave-one-out space
    its X0 was fitted with (None for a pair of R_DEFORM, fitted with the round's space)."""

    scan_id: str
    x0: np.ndarray
    pose: np.ndarray
    target: np.ndarray
    fit_chamfer_mm: float
    points: np.ndarray
    space: ShapeSpace | None = None


def cross_fitted_registrations(model, pairs: list[CalibrationPair], known=None, on_registration=None,
                               workers: int = 1) -> np.ndarray:
    """(N, V, 3): each pair's scan registered as a new scan would be by the round's `model` (`models.RoundModel`,
    its deformer the NJF trained on exactly these pairs): from its X0, by f with the pair's leave-one-out pose
    correction in place of f's own, and by the final fit in the space its X0 was fitted with, widened by the
    R_DEFORM registrations but its own (module doc). `known`: {scan_id: (V, 3)} registrations of these same
    pairs and model computed before (not fitted again); `on_registration(scan_id, verts)` is called with each
    one fitted here, as it is done (so that a caller can keep them; from a worker thread when `workers` > 1:
    the pairs are registered on up to that many threads)."""
    known = known or {}
    fit_model, cfg = model.fit_model, model.config
    features = np.array([correction_features(p.pose, p.x0, fit_model.space, cfg.njf) for p in pairs])
    residuals = np.array([p.target - p.x0 for p in pairs], np.float64)
    refit = fit_pose_correction(features, residuals)  # f's own pose correction, and each pair's without it
    loo = refit.loo if refit.loo is not None else np.zeros_like(residuals)
    deform_rows = {i: j for j, i in enumerate(i for i, p in enumerate(pairs) if p.space is None)}  # R_DEFORM's
    deform_verts = np.array([pairs[i].target for i in deform_rows], np.float64).reshape(-1, *fit_model.mean.shape)
    widening = Widening(fit_model.space, deform_verts, cfg.residual_components)

    def registered(i: int) -> np.ndarray:
        pair = pairs[i]
        deformed = model.deformer.deform(model.template, pair.x0, pair.pose, pair.points)
        verts = deformed.verts - refit.evaluate(features[i]).reshape(-1, 3) + loo[i]
        if pair.space is None:  # the round's space, widened by the other R_DEFORM registrations
            space = widening.space(without=deform_rows[i])
        else:  # its leave-one-out space, widened by all of R_DEFORM's
            space = widen_shape_space(pair.space, deform_verts, cfg.residual_components)
        final_model = fit_model if space is fit_model.space else FitModel(model.template, space, cfg.fit)
        refined = refine(final_model, verts, deformed.pose, pair.points, cfg.final_fit, model.offset_solver,
                         ScanIndex(pair.points), fallback=(pair.x0, pair.pose, pair.fit_chamfer_mm))
        if on_registration is not None:
            on_registration(pair.scan_id, refined.verts)
        return refined.verts

    out = {i: np.asarray(known[p.scan_id], np.float64) for i, p in enumerate(pairs) if p.scan_id in known}
    todo = [i for i in range(len(pairs)) if i not in out]
    for i, verts in done_in_threads(registered, todo, workers):
        out[i] = verts
    return np.array([out[i] for i in range(len(pairs))]).reshape(len(pairs), *fit_model.mean.shape)


def transferred_scan(points, donor_posed, body_posed, faces) -> np.ndarray:
    """(P, 3): the scan `points` (P, 3) of the mesh `donor_posed` (V, 3) moved onto `body_posed` (V, 3), the same
    topology `faces` (F, 3). Each point is written as its closest point on the donor's surface (triangle,
    barycentric coordinates) plus its offset, the offset's part along the triangle's normal turned with the normal
    and the rest kept as it was (an outlier stays an outlier), then placed on the body's triangle. Metres."""
    import open3d as o3d  # lazy: heavy import (as in `metrics`)

    points = np.asarray(points, np.float64)
    donor_posed, body_posed = np.asarray(donor_posed, np.float64), np.asarray(body_posed, np.float64)
    faces = np.asarray(faces, np.int64)
    centre = donor_posed.mean(axis=0)  # centring keeps float32 rounding at ~1e-7 m
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(donor_posed - centre, np.float32)),
                        o3d.core.Tensor(np.ascontiguousarray(faces, np.uint32)))
    hit = scene.compute_closest_points(o3d.core.Tensor(np.ascontiguousarray(points - centre, np.float32)))
    tri = hit["primitive_ids"].numpy().astype(np.int64)
    uv = hit["primitive_uvs"].numpy().astype(np.float64)
    bary = np.stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], axis=1)
    on_donor = np.einsum("pk,pki->pi", bary, donor_posed[faces[tri]])  # in float64, from the barycentrics
    offset = points - on_donor

    def normals(verts):  # unit face normals
        areas, n = face_areas_normals(verts, faces)
        return n / np.maximum(2.0 * areas, 1e-20)[:, None]

    n_donor, n_body = normals(donor_posed)[tri], normals(body_posed)[tri]
    along = np.einsum("pi,pi->p", offset, n_donor)
    on_body = np.einsum("pk,pki->pi", bary, body_posed[faces[tri]])
    return on_body + along[:, None] * n_body + (offset - along[:, None] * n_donor)


def made_scan(template, body, donor_verts, donor_pose, donor_scan) -> np.ndarray:
    """(P, 3) pipeline frame: a scan of the canonical `body` (V, 3) in a manual registration's pose, made from
    that registration's scan by `transferred_scan` (`donor_verts` canonical (V, 3) and `donor_pose` (J*3 + 3) in
    the frame of the scan's file, as manual registrations are; `donor_scan` the `scan_io.Scan`), the body
    standing on the donor's floor. The pair (its registration, `body`) is a calibration pair (module doc)."""
    donor_posed = donor_scan.into_pipeline(pose_registration(template, np.asarray(donor_verts, np.float64),
                                                             donor_pose))
    body_posed = donor_scan.into_pipeline(pose_registration(template, np.asarray(body, np.float64), donor_pose))
    body_posed[:, 2] += donor_posed[:, 2].min() - body_posed[:, 2].min()
    return transferred_scan(donor_scan.points, donor_posed, body_posed, template.faces)


def save_calibration(calibration: Calibration, path) -> Path:
    """Write a calibration to `path` (.npz), atomically."""
    from bliss_core.tables import atomic_open

    s, c = calibration.space, calibration.correction
    weights = np.array([np.nan if w is None else w for w in (c.ridge_weight, c.translation_ridge_weight)])
    with atomic_open(Path(path)) as fh:
        np.savez(fh, format=np.array(FORMAT_NAME), version=np.array(calibration.version),
                 space_version=np.array(s.version), n_train=np.array(s.n_train), ridge_weights=weights,
                 **{f"space_{n}": getattr(s, n) for n in _SPACE},
                 **{f"correction_{n}": getattr(c, n) for n in _CORRECTION})
    return Path(path)


def load_calibration(path) -> Calibration:
    """Read a calibration written by `save_calibration`, verifying its content hash."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {name: z[name] for name in z.files}
    except (OSError, ValueError, EOFError) as exc:
        raise CalibrationError(f"{path} is not a readable calibration file ({exc})") from None
    if str(data.get("format", "")) != FORMAT_NAME:
        raise CalibrationError(f"{path} is not a calibration file")
    try:
        space = ShapeSpace(*(data[f"space_{n}"] for n in _SPACE), n_train=int(data["n_train"]),
                           version=str(data["space_version"]))
        weights = [None if np.isnan(w) else float(w) for w in data["ridge_weights"]]
        correction = PoseCorrection(*(data[f"correction_{n}"] for n in _CORRECTION), ridge_weight=weights[0],
                                    translation_ridge_weight=weights[1])
        calibration = Calibration(space, correction)
    except (KeyError, ValueError) as exc:
        raise CalibrationError(f"{path} is a damaged calibration file ({exc})") from None
    if calibration.version != str(data["version"]):
        raise CalibrationError(f"{path} does not match its content hash (damaged or edited)")
    return calibration
