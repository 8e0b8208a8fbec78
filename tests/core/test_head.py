"""The second built-in template, `anny-head`: its build, its head scans, and a workspace bound to it."""

import json
import shutil

import numpy as np
import open3d as o3d
import pytest
import trimesh
from scipy.spatial import cKDTree

from bliss_core import skinning, tables
from bliss_core.errors import TemplateError, WorkspaceError
from bliss_core.synth import HeadPoseSampling, global_transforms, sample_head_pose
from bliss_core.template_build import (HeadTemplateBuildConfig, TemplateBuildConfig, build_digest, ensure_template,
                                       installed_anny_version, template_path)
from bliss_core.template_profile import HEAD, profile_of
from bliss_core.workspace import MARKER, Workspace, workspace_template

from tests.conftest import DATA_ROOT


# ---------------------------------------------------------------- the template


def test_head_template_is_anny_heads_surface_open_only_at_the_neck(head_template, anny_heads):
    t = head_template
    assert t.name == "anny-head" and t.n_verts == 4200 and t.n_joints == 64
    mesh = trimesh.Trimesh(t.verts, t.faces, process=False)
    assert len(trimesh.graph.connected_components(mesh.face_adjacency)) == 1  # no eyeballs, no tongue
    assert len(np.unique(t.faces)) == t.n_verts
    boundary = mesh.edges_sorted[trimesh.grouping.group_rows(mesh.edges_sorted, require_count=1)]
    # the only hole is the neck's cut, at the bottom of the mesh
    assert t.verts[np.unique(boundary), 2].max() < t.verts[:, 2].min() + 0.06
    np.testing.assert_allclose(t.weights.sum(1), 1.0, atol=1e-12)
    assert t.from_anny.shape == (t.n_verts, anny_heads.n_verts)
    assert np.all(np.diff(t.from_anny.tocsr().indptr) == 1)  # each template vertex is one Anny vertex


def test_head_canonical_frame_has_the_root_at_the_origin_facing_minus_y(head_template):
    t = head_template
    joints = t.joints(t.verts)
    assert np.linalg.norm(joints[t.bone_index("root")]) < 2e-3
    head = joints[t.bone_index("head")]
    assert 0.05 < head[2] < 0.15 and abs(head[0]) < 2e-3  # z up, metres, on the midline
    assert t.verts[:, 1].min() < head[1] - 0.08  # the nose is in front (-y) of the head joint
    assert np.array_equal(t.a_pose, np.zeros(t.n_joints * 3 + 3))  # fits start from the canonical pose
    assert all(b in t.bone_names for b in HEAD.fit_bones) and profile_of(t.name) is HEAD


def test_head_joint_regressor_is_accurate_on_unseen_heads(head_template, built_head_template, anny_heads):
    assert built_head_template[1]["regressor_heldout_mean_mm"] < 1.0
    shapes = anny_heads.sample_shapes(30, seed=4321)  # not the build's seed
    canon = anny_heads.canonical(shapes)
    verts = np.stack([head_template.from_anny @ v for v in canon["verts"]])
    fitted = [head_template.bone_index(b) for b in HEAD.fit_bones]
    err = np.linalg.norm(head_template.joints(verts) - canon["joints"], axis=-1) * 1000
    assert err.mean() < 1.0  # over the 64 joints
    # of the fitted ones, neck03 is the hardest (5-8 mm: MakeHuman places it from geometry the mesh lacks, not
    # linearly in the surface; the body's neck is its worst joint too)
    assert err[:, fitted].mean() < 3.0 and err[:, fitted].mean(0).max() < 10.0


def test_lbs_of_the_head_template_matches_anny_posing_a_head(head_template, anny_heads):
    shapes = anny_heads.sample_shapes(3, seed=98)
    canon = anny_heads.canonical(shapes)
    rng = np.random.default_rng(6)
    err = []
    for k in range(3):
        pose = sample_head_pose(list(head_template.bone_names), rng, HeadPoseSampling(head_sd=10.0))
        pose[-3:] = [0.01, -0.02, 0.3]
        transforms = global_transforms(pose, canon["joints"][k], head_template.parents)
        truth = head_template.from_anny @ anny_heads.posed(shapes.subset([k]), canon["bone_poses"][k:k + 1],
                                                           transforms)[0]
        ours = skinning.pose_verts(head_template.from_anny @ canon["verts"][k], pose, head_template.weights,
                                   head_template.joint_regressor, head_template.parents)
        moved = np.linalg.norm(truth - (head_template.from_anny @ canon["verts"][k]), axis=1)
        assert moved.mean() > 0.01  # the pose did move the head
        err.append(np.linalg.norm(ours - truth, axis=1) * 1000)
    assert np.concatenate(err).mean() < 1.0  # the same vertices, the same weights: regressed joints only


def test_head_template_is_cached_under_its_name_with_its_own_digest(built_head_template, built_template):
    again, manifest, built = ensure_template(DATA_ROOT, name="anny-head", log=lambda *_: None)
    assert not built and manifest["digest"] == built_head_template[1]["digest"]
    assert template_path(DATA_ROOT, "anny-head").is_file()
    version = installed_anny_version()
    head_digest = build_digest(HeadTemplateBuildConfig(), version)
    assert head_digest == again.digest != built_template[0].digest
    assert build_digest(TemplateBuildConfig(), version) == built_template[0].digest  # the body's is unchanged
    assert build_digest(HeadTemplateBuildConfig(seed=1), version) != head_digest
    with pytest.raises(TemplateError, match="unknown template 'anny-hand'.*anny-7k, anny-head"):
        ensure_template(DATA_ROOT, name="anny-hand")
    with pytest.raises(TemplateError, match="HeadTemplateBuildConfig"):
        ensure_template(DATA_ROOT, TemplateBuildConfig(), name="anny-head")


# ---------------------------------------------------------------- head scans


def test_head_collection_is_head_scans_with_holes_under_the_chin(tiny_head_workspace, head_template):
    root, summary = tiny_head_workspace
    ws = Workspace.open(root)
    assert workspace_template(ws) == "anny-head" and summary["n_scans"] == 26
    scans = tables.read_table(ws.table_path("scans"), tables.SCANS)
    assert (scans["status"] == "ok").all() and (scans["units"] == "m").all()
    assert (scans["up_axis"] == "z").all()  # never taken for y-up: a head can be deeper than it is tall
    from bliss_core.synth import load_truth
    from bliss_core.workspace import load_scan

    chin_gap, face_gap = [], []
    normals_of = trimesh.Trimesh(head_template.verts, head_template.faces, process=False).vertex_normals
    for scan_id in scans["scan_id"][:6]:
        scan = load_scan(ws, scan_id)
        points = scan.points
        posed = scan.into_pipeline(load_truth(ws.truth_dir / f"{scan_id}.npz")["posed_verts"])  # file -> ingested
        assert 0.2 < np.ptp(points[:, 2]) < 0.4 and len(points) > 7_000  # head and neck, ~8k points
        d, _ = cKDTree(points).query(posed)
        # canonical normals are close to posed ones (small head poses): downward-facing skin under the jaw
        # has no sensor below it; the face, seen by the ring, is covered
        down = (normals_of[:, 2] < -0.7) & (head_template.verts[:, 2] > 0.03)
        front = (normals_of[:, 1] < -0.7)
        chin_gap.append((d[down] > 0.006).mean())  # points are ~3 mm apart: 6 mm is a hole
        face_gap.append((d[front] > 0.006).mean())
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(posed.astype(np.float32)),
                            o3d.core.Tensor(head_template.faces.astype(np.uint32)))
        off_surface = scene.compute_distance(o3d.core.Tensor(points)).numpy()
        assert 0.0005 < np.median(off_surface) < 0.0015  # depth noise of 1-2 mm: median |N(0, s)| = 0.67 s
    print(f"no scan point within 6 mm: {np.mean(chin_gap):.0%} of the downward skin, {np.mean(face_gap):.0%} of the face")
    assert np.mean(chin_gap) > 0.3 and np.mean(chin_gap) > 3 * np.mean(face_gap)


# ---------------------------------------------------------------- the workspace's template


def test_a_workspace_records_its_template_and_an_old_one_means_anny_7k(tmp_path):
    head = Workspace.create(tmp_path / "head", template="anny-head")
    assert json.loads((head.root / MARKER).read_text())["template"] == "anny-head"
    assert workspace_template(Workspace.open(head.root)) == "anny-head"
    old = Workspace.create(tmp_path / "old")
    marker = json.loads((old.root / MARKER).read_text())
    del marker["template"]  # a workspace made before there was a choice
    (old.root / MARKER).write_text(json.dumps(marker))
    assert workspace_template(Workspace.open(old.root)) == "anny-7k"
    Workspace.create(old.root, template="anny-7k")  # idempotent
    with pytest.raises(WorkspaceError, match=r"template 'anny-head'.*registers to 'anny-7k'.*workspace\.json.*bliss init"):
        Workspace.create(old.root, template="anny-head")


def test_a_head_scan_is_refused_by_a_body_workspace_and_taken_by_a_head_one(tiny_head_workspace, tmp_path):
    from bliss_core.ingest import ingest_files

    src = next((tiny_head_workspace[0] / "scans").glob("*.ply"))
    body = Workspace.create(tmp_path / "body")
    [record] = ingest_files(body, [src], move=False)
    assert record["status"] == "quarantined" and record["reason"] == "implausible_size"
    head = Workspace.create(tmp_path / "head", template="anny-head")
    [record] = ingest_files(head, [src], move=False)
    assert record["status"] == "ok", record


def _copy(src, dst):
    shutil.copytree(src, dst)
    return Workspace.open(dst)


def test_a_round_refuses_a_registration_made_with_another_template(tiny_head_workspace, tmp_path, template):
    from bliss_core.config import BlissConfig
    from bliss_core.round_steps import start_round

    ws = _copy(tiny_head_workspace[0], tmp_path / "ws")
    path = ws.table_path("registrations")
    regs = tables.read_table(path, tables.REGISTRATIONS)
    body_row = regs.iloc[0].to_dict()
    body_row["verts"] = tables.verts_to_list(template.verts)  # an anny-7k registration of a head scan
    tables.upsert_rows(path, tables.REGISTRATIONS, [body_row])
    head_file = str(template_path(DATA_ROOT, "anny-head"))
    with pytest.raises(WorkspaceError, match=rf"tables/registrations\.parquet \(scan\(s\) {body_row['scan_id']}\) have "
                                             r"6890 vertices.*'anny-head' has 4200.*remove those rows"):
        start_round(ws, 1, BlissConfig(), head_file)
    with pytest.raises(WorkspaceError, match=r"template file .*anny-7k.*is for template 'anny-7k'.*registers to "
                                             r"'anny-head'.*leave --template out"):
        start_round(ws, 1, BlissConfig(), str(template_path(DATA_ROOT)))


def test_a_head_workspace_starts_from_its_templates_settings_and_the_users_override_them():
    from bliss_core.config import BlissConfig

    assert BlissConfig.coerce(None, template="anny-7k") == BlissConfig()  # the body's are the defaults
    head = BlissConfig.coerce({"k": 9, "final_fit": {"radius": 0.01}}, template="anny-head")
    assert (head.k, head.final_fit.radius, head.final_fit.laplacian_weight) == (9, 0.01, 10000.0)  # merged
    assert head.final_fit.enabled and not head.final_fit.fit_betas
    assert head.njf.patience is None and BlissConfig().njf.patience == 12  # f trains every epoch on heads
    assert head.acceptance == "paper" and BlissConfig().acceptance == "outliers"  # and heads accept by the paper
    assert not BlissConfig.coerce({"final_fit": {"enabled": False}}, template="anny-head").final_fit.enabled
    given = BlissConfig()
    assert BlissConfig.coerce(given, template="anny-head") is given  # a whole config is taken as it is


# ---------------------------------------------------------------- a round on heads

HEAD_TEST_CONFIG = dict(k=8, max_workers=1,
                        njf=dict(width=32, depth=2, code_width=32, n_scan_points=256, n_shape_points=256, epochs=5))
"""Small enough for the tiny head preset (12 registered_pca scans) on two cores."""


def test_a_tiny_head_round_registers_head_scans_in_head_topology(tiny_head_workspace, head_template, tmp_path,
                                                                capsys):
    from bliss_core.metrics import v2v_centred_cm
    from bliss_core.round import run_round
    from bliss_core.round_store import RoundPaths, read_json
    from bliss_core.scan_io import write_point_cloud_ply
    from bliss_core.scan_steps import register_file
    from bliss_core.synth import load_truth

    ws = _copy(tiny_head_workspace[0], tmp_path / "ws")
    row = run_round(ws.root, 1, HEAD_TEST_CONFIG)
    assert (row["n_pca"], row["n_pending"]) == (12, 6) and 0 < row["n_accepted"] <= 6
    info = read_json(RoundPaths.of(ws, 1).info)
    assert info["template"]["name"] == "anny-head"
    assert info["config"]["final_fit"]["radius"] == 0.003  # the head's default, under the test's settings
    from bliss_cli import _print_rounds

    _print_rounds(ws)  # `bliss status` prints a head's lengths in mm, the table keeps cm
    header, line = capsys.readouterr().out.splitlines()[:2]
    mm = float(line.split()[header.split().index("v2v_centred_mm")])
    assert mm == pytest.approx(10 * row["v2v_centred_cm"], abs=0.01) and "v2v_centred_cm" not in header
    report = (ws.reports_dir / "round-001.md").read_text()  # and so does the round's report
    assert f"PCA only {10 * row['v2v_centred_pca_cm']:.2f} mm" in report and " cm" not in report
    candidates = tables.read_table(ws.table_path("candidates"), tables.CANDIDATES)
    assert len(candidates) == 6 and all(len(v) == 3 * head_template.n_verts for v in candidates["verts"])
    evaluations = tables.read_table(ws.table_path("evaluations"), tables.EVALUATIONS)
    assert len(evaluations) == 4 and (evaluations["chamfer_mm"] < 10).all()
    # g fits the heads: its X0 is nearer the truth than the space's mean head (k = 8 from 12 heads leaves
    # most of the face to the deformer: 6.3 mm against 6.9 mm)
    from bliss_core.shape_space import load_shape_space

    space_mean = load_shape_space(RoundPaths.of(ws, 1).pca).mean
    mean_error = np.mean([v2v_centred_cm(space_mean, load_truth(ws.truth_dir / f"{s}.npz")["canonical_verts"])
                          for s in evaluations["scan_id"]])
    assert evaluations["v2v_centred_pca_cm"].mean() < 0.95 * mean_error
    assert evaluations["posed_v2v_cm"].mean() < 1.5  # the posed registration overlays the head, in cm

    # register a head scan file with the round; a body-sized file is refused for this workspace's template
    scan_file = next(ws.scans_dir.glob("*.ply"))
    out = tmp_path / "out"
    ok = register_file(ws, 1, str(scan_file), str(out), "head")
    assert ok["status"] == "ok", ok
    canonical = trimesh.load(out / "head.canonical.ply", process=False)
    assert len(canonical.vertices) == head_template.n_verts
    from bliss_core.workspace import load_scan

    points = load_scan(ws, scan_file.stem).points
    body_sized = write_point_cloud_ply(tmp_path / "body.ply", points * 6.0)  # 1.6 m tall
    refused = register_file(ws, 1, str(body_sized), str(out), "body")
    assert refused["status"] == "failed" and refused["reason"] == "implausible_size"
    assert "0.12-0.6" in refused["message"] and "body.ply" in refused["message"]
