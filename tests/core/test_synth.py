"""Synthetic collections: sizes, determinism, resume, plausibility of the scans, and their ground truth."""

import shutil

import numpy as np
import open3d as o3d
import pytest
import trimesh
from scipy.spatial import cKDTree

from bliss_core import tables
from bliss_core.errors import ConfigError
from bliss_core.synth import (PRESETS, SynthGenerator, load_truth, scan_id_of, synthesis_interrupted,
                               synthesize_collection)
from bliss_core.workspace import Workspace, load_scan


def test_splits_tables_and_truth_match_the_preset(tiny_workspace):
    root, summary = tiny_workspace
    ws = Workspace.open(root)
    scans = tables.read_table(ws.table_path("scans"), tables.SCANS)
    sizes = PRESETS["tiny"].split_sizes()
    assert summary["n_scans"] == len(scans) == sum(sizes.values())
    assert (scans.status == "ok").all()
    assert scans.groupby("split").size().to_dict() == sizes
    assert scans.sha256.is_unique
    regs = tables.read_table(ws.table_path("registrations"), tables.REGISTRATIONS)
    registered = set(scans.scan_id[scans.split.str.startswith("registered")])
    assert set(regs.scan_id) == registered and (regs.source == "manual").all()
    for row in scans.itertuples():
        truth = load_truth(ws.truth_dir / f"{row.scan_id}.npz")
        assert str(truth["split"]) == row.split
        assert truth["canonical_verts"].shape == truth["posed_verts"].shape == (6890, 3)
    reg = regs.iloc[0]
    np.testing.assert_array_equal(tables.list_to_verts(reg.verts),
                                  load_truth(ws.truth_dir / f"{reg.scan_id}.npz")["canonical_verts"])
    assert (ws.reports_dir / "synth_scans.png").stat().st_size > 10_000


def test_scans_are_plausible_body_scans(tiny_workspace, template):
    root, _ = tiny_workspace
    ws = Workspace.open(root)
    target = PRESETS["tiny"].target_points
    for i in (0, 13, 25):
        scan = load_scan(ws, scan_id_of(i))
        truth = load_truth(ws.truth_dir / f"{scan_id_of(i)}.npz")
        assert abs(scan.n_points - target) < 0.15 * target
        posed = truth["posed_verts"]
        height = posed[:, 2].max() - posed[:, 2].min()
        assert 1.45 < height < 2.1
        # the file is in the generation frame: points lie on the true surface, within the scanner's noise
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(posed), o3d.core.Tensor(template.faces.astype(np.uint32)))
        points = scan.from_pipeline(scan.points).astype(np.float32)
        d = scene.compute_distance(o3d.core.Tensor(points)).numpy()
        assert 0.001 < np.median(d) < 0.005  # 2-5 mm noise along rays
        assert 0.002 < np.mean(d > 0.02) < 0.02  # outliers and clusters, ~0.5 %
        # occlusion: soles are not seen, most of the body is
        dist = cKDTree(points).query(posed)[0]
        normals = trimesh.Trimesh(posed, template.faces, process=False).vertex_normals
        soles = (posed[:, 2] < posed[:, 2].min() + 0.02) & (normals[:, 2] < -0.9)
        print(f"{scan_id_of(i)}: vertices with a scan point within 1.5 cm: {np.mean(dist < 0.015):.2f}, "
              f"within 1 cm: {np.mean(dist < 0.01):.2f}, soles {np.mean(dist[soles] < 0.01):.2f}")
        assert soles.sum() > 20
        assert np.mean(dist < 0.015) > 0.85
        assert np.mean(dist[soles] < 0.01) < 0.2


def test_generation_is_deterministic_per_seed_and_index(template):
    a = SynthGenerator(template, PRESETS["tiny"], seed=3).generate([5])[0]
    b = SynthGenerator(template, PRESETS["tiny"], seed=3).generate([2, 5])[1]
    c = SynthGenerator(template, PRESETS["tiny"], seed=4).generate([5])[0]
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_allclose(a.canonical_verts, b.canonical_verts, rtol=0, atol=1e-12)  # batched float64 maths
    assert a.points.shape != c.points.shape or not np.array_equal(a.points, c.points)
    assert not np.allclose(a.canonical_verts, c.canonical_verts)


def test_an_interrupted_collection_resumes_and_keeps_what_was_written(tiny_workspace, template, tmp_path):
    root, _ = tiny_workspace
    copy = tmp_path / "ws"
    shutil.copytree(root, copy)
    ws = Workspace.open(copy)
    scans = tables.read_table(ws.table_path("scans"), tables.SCANS)
    lost = scans.scan_id.iloc[-3:].tolist()
    kept = scans.iloc[:-3]
    tables.write_table("scans", kept, ws.table_path("scans"))  # as if the run died before these three
    (ws.scans_dir / f"{lost[0]}.ply").unlink()
    mtimes = {p.name: p.stat().st_mtime_ns for p in ws.scans_dir.iterdir()}
    summary = synthesize_collection(copy, template, "tiny", seed=7, progress=False, log=lambda *_: None)
    assert summary["n_generated"] == 3
    again = tables.read_table(ws.table_path("scans"), tables.SCANS).set_index("scan_id")
    original = scans.set_index("scan_id")
    assert set(again.index) == set(original.index)
    assert (again.loc[lost, "sha256"] == original.loc[lost, "sha256"]).all()  # the same scans, regenerated
    for name, mtime in mtimes.items():
        if name.split(".")[0] not in lost:
            assert (ws.scans_dir / name).stat().st_mtime_ns == mtime  # untouched
    assert synthesize_collection(copy, template, "tiny", seed=7, progress=False, log=lambda *_: None)[
        "n_generated"] == 0


def test_a_run_killed_mid_collection_is_known_as_unfinished_until_resumed(tiny_workspace, template, tmp_path,
                                                                         monkeypatch):
    from bliss_core import scan_io

    assert not synthesis_interrupted(tiny_workspace[0])
    write, calls = scan_io.write_point_cloud_ply, []

    def crash_on_the_third_scan(*args, **kwargs):  # the process dies while writing a scan
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return write(*args, **kwargs)

    monkeypatch.setattr(scan_io, "write_point_cloud_ply", crash_on_the_third_scan)
    root = tmp_path / "ws"
    with pytest.raises(KeyboardInterrupt):
        synthesize_collection(root, template, "tiny", seed=7, progress=False, log=lambda *_: None)
    assert (root / "workspace.json").is_file() and synthesis_interrupted(root)  # `bliss benchmark` resumes it
    monkeypatch.setattr(scan_io, "write_point_cloud_ply", write)
    summary = synthesize_collection(root, template, "tiny", seed=7, progress=False, log=lambda *_: None)
    assert summary["n_generated"] == summary["n_scans"] - 2 and not synthesis_interrupted(root)


def test_unknown_preset_is_a_clear_error(template, tmp_path):
    with pytest.raises(ConfigError, match="unknown synthetic preset 'huge'"):
        synthesize_collection(tmp_path / "w", template, "huge", seed=0, progress=False)
