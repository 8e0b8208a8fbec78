"""Generic shape spaces: the bodies are made as the truths are, the builder is deterministic and cached by its
inputs, local changes make a real difference, and fitting spaces to scans resumes from its rows."""

import dataclasses

import numpy as np
import pandas as pd
import pytest

from bliss_core import tables
from bliss_core.anny_body import ADULT_AGES, ANNY_AGES, BodyShapes
from bliss_core.config import BlissConfig
from bliss_core.errors import ConfigError
from bliss_core.generic_space import (GENERIC_SEED, GenericSpaceSpec, fit_spaces_to_scans, generic_spaces,
                                      sample_generic_bodies, space_key, summarize_fits, template_bodies)
from bliss_core.metrics import v2v_centred_cm
from bliss_core.shape_space import fit_shape_space, project, reconstruct
from bliss_core.synth import PRESETS, SynthGenerator
from bliss_core.workspace import Workspace


@pytest.fixture(scope="module")
def collection_body(template):
    """One body of a synthetic collection, as `synth` makes it (its truth and shape parameters)."""
    return SynthGenerator(template, PRESETS["tiny"], seed=3).generate([1])[0]


@pytest.fixture(scope="module")
def generic_bodies(anny_bodies, template):
    """120 generic bodies with local changes and the same 120 without (same seed: the same phenotypes)."""
    with_lc, without = (GenericSpaceSpec(n_bodies=120, local_change_scale=s) for s in (0.5, 0.0))
    return (sample_generic_bodies(anny_bodies, template, with_lc),
            sample_generic_bodies(anny_bodies, template, without))


def test_generic_bodies_are_made_exactly_as_the_collections_truths(anny_bodies, template, collection_body):
    shapes = BodyShapes(collection_body.phenotypes[None], collection_body.local_changes[None])
    verts = template_bodies(anny_bodies, template, shapes)
    assert verts.shape == (1, template.n_verts, 3) and verts.dtype == np.float32
    # the same canonical frame and topology: not only the same shape up to a shift
    np.testing.assert_allclose(verts[0], collection_body.canonical_verts, rtol=0, atol=1e-6)


def test_a_truth_projects_onto_the_generic_space_with_a_small_error(generic_bodies, collection_body):
    with_lc, without = generic_bodies
    truth = collection_body.canonical_verts
    space = fit_shape_space(with_lc, k=30)
    floor = reconstruct(space, project(space, truth))
    raw = np.linalg.norm(floor - truth, axis=1).mean() * 100  # cm, no centring: the frames agree
    to_mean = np.linalg.norm(space.mean - truth, axis=1).mean() * 100
    assert raw < 1.0 and raw < 0.3 * to_mean, (raw, to_mean)


def test_local_changes_are_what_a_phenotype_only_space_cannot_express(generic_bodies, anny_bodies):
    with_lc, without = generic_bodies
    a = anny_bodies.sample_shapes(120, GENERIC_SEED, 0.5, ages=ANNY_AGES)
    b = anny_bodies.sample_shapes(120, GENERIC_SEED, 0.0, ages=ANNY_AGES)
    np.testing.assert_array_equal(a.phenotypes, b.phenotypes)  # the same people, with and without local changes
    assert not b.local_changes.any() and np.abs(a.local_changes).max() > 0.4
    assert v2v_centred_cm(with_lc[0], without[0]) > 1.0  # cm (2.7): the local changes move the surface
    train, held_out = slice(0, 100), slice(100, 120)
    spaces = {name: fit_shape_space(x[train], k=11) for name, x in (("lc", with_lc), ("phen", without))}

    def error(space, x):  # mean over held-out bodies of the centred v2v of their projection, cm
        return np.mean([v2v_centred_cm(reconstruct(space, project(space, v)), v) for v in x[held_out]])

    assert error(spaces["phen"], without) < 0.3  # phenotypes alone are nearly linear (0.19 cm; notes/anny.md)
    assert error(spaces["lc"], with_lc) < 0.75 * error(spaces["phen"], with_lc)  # 1.14 vs 1.91 cm
    # Anny's own ages reach children: a wider spread of heights than the collections' adults
    adults = anny_bodies.sample_shapes(120, GENERIC_SEED, 0.0, ages=ADULT_AGES)
    assert a.phenotypes[:, anny_bodies.phenotype_labels.index("age")].min() < \
        adults.phenotypes[:, anny_bodies.phenotype_labels.index("age")].min()


def test_the_builder_is_deterministic_and_cached_by_its_inputs(tmp_path, template, anny_bodies):
    spec = GenericSpaceSpec(n_bodies=24, local_change_scale=0.5)
    first = generic_spaces(template, spec, (5, 10), tmp_path / "a", bodies=anny_bodies)
    files = sorted((tmp_path / "a").glob("*.npz"))
    assert len(files) == 2 and {s.n_components for s in first.values()} == {5, 10}
    stamps = [f.stat().st_mtime_ns for f in files]
    again = generic_spaces(template, spec, (5, 10), tmp_path / "a")  # from the cache: anny is not loaded
    assert [f.stat().st_mtime_ns for f in files] == stamps
    assert {k: s.version for k, s in again.items()} == {k: s.version for k, s in first.items()}
    elsewhere = generic_spaces(template, spec, (5,), tmp_path / "b", bodies=anny_bodies)  # built again
    assert elsewhere[5].version == first[5].version
    versions = {first[5].version}
    for other in (GenericSpaceSpec(n_bodies=24, local_change_scale=0.5, seed=GENERIC_SEED + 1),
                  GenericSpaceSpec(n_bodies=24, local_change_scale=0.0),
                  GenericSpaceSpec(n_bodies=25, local_change_scale=0.5),
                  GenericSpaceSpec(n_bodies=24, local_change_scale=0.5, ages=ADULT_AGES)):
        key = space_key(template, other, 5, "0.6.2")
        assert key != space_key(template, spec, 5, "0.6.2")
        versions.add(generic_spaces(template, other, (5,), tmp_path / "c", bodies=anny_bodies)[5].version)
    assert len(versions) == 5  # each input changes the space
    assert space_key(template, spec, 5, "0.6.2") != space_key(template, spec, 5, "0.7.0")  # anny's version
    assert len(list((tmp_path / "c").glob("*.npz"))) == 4


def test_bad_specs_are_refused(template, tmp_path):
    with pytest.raises(ConfigError, match="local_change_scale"):
        GenericSpaceSpec(local_change_scale=1.5)
    with pytest.raises(ConfigError, match="ages"):
        GenericSpaceSpec(ages=(30, 20))
    with pytest.raises(ConfigError, match="support 1 to 9 components"):
        generic_spaces(template, GenericSpaceSpec(n_bodies=10), (11,), tmp_path)
    assert not any(tmp_path.iterdir())


def test_fitting_spaces_to_scans_resumes_from_its_rows(tiny_workspace, template, generic_bodies, tmp_path):
    root, _ = tiny_workspace
    ws = Workspace.open(root)
    scans = tables.read_table(ws.table_path("scans"), tables.SCANS)
    regs = tables.read_table(ws.table_path("registrations"), tables.REGISTRATIONS).set_index("scan_id")
    pca_ids = sorted(scans.scan_id[scans.split == "registered_pca"])
    eval_ids = sorted(scans.scan_id[scans.split == "eval"])[:2]
    manual = fit_shape_space(tables.stack_verts(regs.loc[pca_ids, "verts"]).astype(np.float64), k=8)
    generic = fit_shape_space(generic_bodies[0], k=8)
    # g with the space alone (no segment lengths beside it): then no fit can beat the space's projection
    cfg = BlissConfig.coerce(dict(k=8, fit=dict(coarse_iterations=10, fine_iterations=4, bone_length_sd=None)))
    path = tmp_path / "fits.parquet"

    rows = fit_spaces_to_scans(template, {"manual": manual}, cfg, ws, eval_ids, path)
    assert list(rows["space"]) == ["manual", "manual"] and list(rows["scan_id"]) == eval_ids
    for col in ("v2v_centred_cm", "v2v_centred_pca_cm", "v2p_cm", "posed_v2v_cm", "floor_v2v_centred_cm"):
        assert rows[col].between(0.01, 20).all(), col
    assert (rows["floor_v2v_centred_cm"] < rows["v2v_centred_pca_cm"]).all()
    stamp = path.stat().st_mtime_ns

    # the same request: the stored rows, nothing recomputed or rewritten
    again = fit_spaces_to_scans(template, {"manual again": manual}, cfg, ws, eval_ids, path)
    assert path.stat().st_mtime_ns == stamp
    assert list(again["space"]) == ["manual again"] * 2  # under the label asked for
    np.testing.assert_array_equal(again["seconds"], rows["seconds"])

    # one more space: only its rows are computed; other settings: computed anew
    both = fit_spaces_to_scans(template, {"manual": manual, "generic": generic}, cfg, ws, eval_ids, path)
    np.testing.assert_array_equal(both.loc[both.space == "manual", "seconds"], rows["seconds"])
    assert len(pd.read_parquet(path)) == 4
    other = cfg.replace(final_fit=dataclasses.replace(cfg.final_fit, laplacian_weight=100.0))
    fit_spaces_to_scans(template, {"manual": manual}, other, ws, eval_ids[:1], path)
    assert len(pd.read_parquet(path)) == 5

    table = summarize_fits(both, ["generic", "manual"])
    assert [r["space"] for r in table] == ["generic", "manual"] and table[1]["n_scans"] == 2
    assert table[1]["v2v_cm"] == pytest.approx(rows["v2v_centred_cm"].mean())
    assert table[0]["n_train"] == 120 and table[0]["k"] == 8
