"""bliss_core.calibration: it learns an error registrations make alike on alike bodies, and only such an error."""

import numpy as np
import pytest

from bliss_core.calibration import (CalibrationError, fit_calibration, load_calibration, save_calibration,
                                    transferred_scan)
from bliss_core.shape_space import fit_shape_space, project, reconstruct
from tests.core.test_shape_space import body_registrations


def _centred_error(a, b):
    """Mean per-vertex distance after removing each body's centroid (the paper's v2v), metres."""
    return np.linalg.norm((a - a.mean(1, keepdims=True)) - (b - b.mean(1, keepdims=True)), axis=2).mean()


def _shrunk(truths, space, factor, rng, noise_m=0.0005):
    """What a fit held by a shape prior returns: the truths' coordinates along the space's first components
    pulled towards its mean by `factor`, plus scan-specific noise."""
    coords = project(space, truths)
    coords[:, :3] *= factor
    shrunk = truths + reconstruct(space, coords) - reconstruct(space, project(space, truths))
    return shrunk + rng.normal(0.0, noise_m, truths.shape)


def test_calibration_learns_an_error_the_registrations_make_alike():
    rng = np.random.default_rng(0)
    truths = body_registrations(160, 40, rank=12, seed=1)
    space = fit_shape_space(truths[:60], k=6)
    registrations = _shrunk(truths, space, 0.5, rng)
    calibration = fit_calibration(registrations[:60], truths[:60], components=20)
    assert calibration.active and calibration.space.n_components == 20
    held_out = registrations[60:]
    calibrated = np.array([calibration.apply(x) for x in held_out])
    # on bodies it was not learned from, it takes back most of the shrinkage
    assert _centred_error(calibrated, truths[60:]) < 0.4 * _centred_error(held_out, truths[60:])


def test_calibration_of_errors_the_shape_does_not_predict_is_none():
    rng = np.random.default_rng(2)
    truths = body_registrations(40, 40, rank=12, seed=3)
    registrations = truths + rng.normal(0.0, 0.005, truths.shape)  # scan-specific noise only
    calibration = fit_calibration(registrations, truths, components=20)
    assert not calibration.active  # the outer leave-one-out finds nothing that beats no calibration
    np.testing.assert_array_equal(calibration.apply(registrations[0]), registrations[0])
    with pytest.raises(ValueError, match="shape"):
        fit_calibration(registrations[:, :10], truths, components=20)


def test_a_saved_calibration_reads_back_and_a_damaged_one_is_refused(tmp_path):
    rng = np.random.default_rng(0)
    truths = body_registrations(60, 40, rank=12, seed=1)
    space = fit_shape_space(truths, k=6)
    calibration = fit_calibration(_shrunk(truths, space, 0.5, rng), truths, components=20)
    path = save_calibration(calibration, tmp_path / "calibration.npz")
    again = load_calibration(path)
    assert again.version == calibration.version and again.active
    x = truths[0]
    np.testing.assert_allclose(again.apply(x), calibration.apply(x), atol=1e-12)
    with np.load(path) as z:
        data = {k: z[k] for k in z.files}
    data["correction_bias"] = data["correction_bias"] + 1e-3  # edited: no longer its content
    np.savez(path, **data)
    with pytest.raises(CalibrationError, match="content hash"):
        load_calibration(path)
    path.write_bytes(b"not a calibration")
    with pytest.raises(CalibrationError, match="readable"):
        load_calibration(path)


def test_a_scan_moved_onto_another_body_keeps_each_points_place_and_offset():
    """`transferred_scan`: a scan of a sphere moved onto the sphere grown by 1.2 lands where the barycentric
    coordinates of each point's closest point put it, at the same distance along the normal; onto the same
    mesh it is the scan itself."""
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.3)
    verts, faces = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    rng = np.random.default_rng(0)
    on_surface, face = trimesh.sample.sample_surface(sphere, 2000, seed=1)
    normal = np.asarray(sphere.face_normals)[face]
    along = rng.normal(0.0, 0.003, len(face))  # scanner noise along the normal
    points = on_surface + along[:, None] * normal
    np.testing.assert_allclose(transferred_scan(points, verts, verts, faces), points, atol=2e-6)
    moved = transferred_scan(points, verts, 1.2 * verts, faces)  # the sphere is centred on the origin
    err = np.linalg.norm(moved - (1.2 * on_surface + along[:, None] * normal), axis=1)
    # a point the noise put below an edge has its closest point on the next triangle: it lands a little apart
    assert np.quantile(err, 0.98) < 2e-6 and err.max() < 3e-4
    shifted = transferred_scan(points, verts, verts + [0.1, -0.2, 0.5], faces)
    np.testing.assert_allclose(shifted, points + [0.1, -0.2, 0.5], atol=2e-6)
