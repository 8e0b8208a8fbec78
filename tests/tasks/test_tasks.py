"""Each task's logic through `task.fn(...)` on a copy of the tiny workspace (no Prefect server)."""

import math

import numpy as np
import pandas as pd
import pytest
import trimesh

from bliss_core import tables
from bliss_core.errors import ConfigError
from bliss_core.config import BlissConfig
from bliss_core.round_store import RoundPaths, load_candidate, read_json
from bliss_core.tables import EVALUATIONS, REGISTER_OUTPUT
from tasks import (commit_round, compute_threshold, evaluate_scan, prepare_pair, prune_scan, rebuild_pca,
                   register_file, register_scan, retrain_deformer, score_scan, start_round)
from tests.tasks.conftest import SMALL_NJF, copy_workspace

PCA_ONLY = BlissConfig(k=8, deformer="none", max_workers=1).to_dict()


def _table(ws, name, schema=None):
    return tables.read_table(ws / "tables" / f"{name}.parquet", schema or name)


@pytest.fixture(scope="module")
def pca_round(tiny_workspace, tmp_path_factory, template_file):
    """Round 1 of a copy of the tiny workspace, PCA only, two pending scans registered, then committed."""
    ws = copy_workspace(tiny_workspace[0], tmp_path_factory.mktemp("tasks") / "ws")
    manual_before = _table(ws, "registrations")
    plan = start_round.fn(str(ws), 1, PCA_ONLY, template_file)
    plan["pending"] = plan["pending"][:2]  # keep the test short: two scans are enough
    pca = rebuild_pca.fn(str(ws), 1, plan["r_pca"])
    model = retrain_deformer.fn(str(ws), 1, [])
    regs = [register_scan.fn(str(ws), 1, s) for s in plan["pending"]]
    scores = [score_scan.fn(str(ws), 1, r) for r in regs]
    th = compute_threshold.fn(str(ws), 1, scores, 20.0, "paper")
    decisions = [prune_scan.fn(s, th["threshold_mm"]) for s in scores]
    row = commit_round.fn(str(ws), 1, plan, decisions, th, {"total": 1.0})
    return dict(ws=ws, plan=plan, pca=pca, model=model, regs=regs, scores=scores, th=th, decisions=decisions,
                row=row, manual_before=manual_before)


def test_start_round_plans_the_sets_and_records_the_config(pca_round):
    plan, ws = pca_round["plan"], pca_round["ws"]
    assert len(plan["r_pca"]) == 12 and len(plan["r_deform"]) == 4 and len(plan["eval"]) == 4
    info = RoundPaths(ws / "rounds", 1).info.read_text()
    assert BlissConfig.from_dict(PCA_ONLY).digest() in info and '"status": "complete"' in info


def test_start_round_refuses_a_k_the_registrations_cannot_support(tiny_workspace, tmp_path, template_file):
    ws = copy_workspace(tiny_workspace[0], tmp_path / "ws")
    with pytest.raises(ConfigError, match="k = 12"):
        start_round.fn(str(ws), 1, dict(PCA_ONLY, k=12), template_file)
    assert not (ws / "rounds" / "001").exists()  # refused before any work


def test_start_round_needs_deformation_pairs_for_njf(tiny_workspace, tmp_path, template_file):
    ws = copy_workspace(tiny_workspace[0], tmp_path / "ws")
    regs = _table(ws, "registrations")
    scans = _table(ws, "scans")
    deform = set(scans.scan_id[scans.split == "registered_deform"])
    tables.write_table("registrations", regs[~regs.scan_id.isin(deform)], ws / "tables" / "registrations.parquet")
    with pytest.raises(ConfigError, match="registered_deform"):
        start_round.fn(str(ws), 1, dict(PCA_ONLY, deformer="njf"), template_file)


def test_rebuild_pca_saves_a_versioned_space_and_reuses_it(pca_round):
    from bliss_core.shape_space import load_shape_space

    pca, ws = pca_round["pca"], pca_round["ws"]
    space = load_shape_space(pca["path"])
    assert space.version == pca["version"] and space.n_components == 8 and space.n_train == 12
    again = rebuild_pca.fn(str(ws), 1, pca_round["plan"]["r_pca"])
    assert again["reused"] and again["version"] == pca["version"]


def test_a_growing_space_gets_its_components_from_the_size_of_r_pca(tiny_workspace, tmp_path, template_file):
    from bliss_core.shape_space import load_shape_space

    ws = copy_workspace(tiny_workspace[0], tmp_path / "ws")
    plan = start_round.fn(str(ws), 1, dict(PCA_ONLY, k=4, k_max=9), template_file)
    pca = rebuild_pca.fn(str(ws), 1, plan["r_pca"])  # 12 registrations: 12 // 2 = 6 components, within 4..9
    assert pca["k"] == 6 and load_shape_space(pca["path"]).n_components == 6


def test_a_bliss_registration_weighs_bliss_weight_in_the_space(tiny_workspace, tmp_path, template_file):
    """R_PCA with one registration BLiSS accepted: at bliss_weight w the space is the weighted PCA (that row at
    weight w, the manual ones at 1), not the plain one."""
    from bliss_core.shape_space import fit_shape_space, load_shape_space

    ws = copy_workspace(tiny_workspace[0], tmp_path / "ws")
    regs = _table(ws, "registrations", tables.REGISTRATIONS)
    scans = _table(ws, "scans")
    extra = sorted(scans.scan_id[scans.split == "unregistered"])[0]
    odd = tables.list_to_verts(regs.verts.iloc[0]) * np.array([1.3, 1.0, 0.8])  # far from every manual shape
    bliss_row = regs.iloc[[0]].assign(scan_id=extra, source="bliss", round=1, verts=[odd.ravel().tolist()])
    tables.write_table("registrations", pd.concat([regs, bliss_row], ignore_index=True),
                       ws / "tables" / "registrations.parquet")
    plan = start_round.fn(str(ws), 2, dict(PCA_ONLY, k=4, bliss_weight=0.25), template_file)
    r_pca = list(plan["r_pca"])
    assert extra in r_pca  # an accepted registration of an earlier round
    space = load_shape_space(rebuild_pca.fn(str(ws), 2, r_pca)["path"])
    manual = regs[regs.source == "manual"].set_index("scan_id")
    verts = np.stack([tables.list_to_verts(manual.loc[i, "verts"]) if i != extra else odd for i in r_pca])
    weights = np.where(np.array(r_pca) == extra, 0.25, 1.0)
    expected, plain = fit_shape_space(verts, k=4, weights=weights), fit_shape_space(verts, k=4)
    np.testing.assert_allclose(space.mean, expected.mean, atol=1e-9)
    np.testing.assert_allclose(space.stddev, expected.stddev, rtol=1e-6)
    assert not np.allclose(space.stddev, plain.stddev, rtol=1e-3)


def test_register_scan_stores_the_candidate_and_reuses_it(pca_round):
    ws = pca_round["ws"]
    reg = pca_round["regs"][0]
    assert reg["status"] == "ok" and not reg["reused"]
    meta, arrays = load_candidate(reg["path"])
    assert arrays["verts"].shape == arrays["x0"].shape == (len(arrays["posed"]), 3)
    np.testing.assert_array_equal(arrays["deformed"], arrays["x0"])  # PCA only: X' = X0
    assert not np.array_equal(arrays["verts"], arrays["x0"])  # then the final fit refines it
    assert meta["model_version"] == pca_round["model"]["model_version"]
    again = register_scan.fn(str(ws), 1, reg["scan_id"])
    assert again["reused"] and again["path"] == reg["path"]


def test_score_scan_writes_a_finite_score_row(pca_round):
    scores = _table(pca_round["ws"], "scores")
    assert len(scores) == 2 and scores["chamfer_mm"].between(1, 40).all()
    for s in pca_round["scores"]:
        row = scores[scores.scan_id == s["scan_id"]].iloc[0]
        assert row.chamfer_mm == pytest.approx(s["chamfer_mm"]) and row.model_version == pca_round["model"]["model_version"]


def test_a_scan_whose_file_changed_fails_with_its_reason(pca_round, tmp_path):
    ws = copy_workspace(pca_round["ws"], tmp_path / "ws")
    scan_id = pca_round["plan"]["pending"][1]
    (ws / "scans" / f"{scan_id}.ply").write_bytes(b"garbage")
    (ws / "rounds" / "001" / "candidates" / f"{scan_id}.npz").unlink()
    reg = register_scan.fn(str(ws), 1, scan_id)
    assert reg["status"] == "failed" and reg["reason"]
    score = score_scan.fn(str(ws), 1, reg)
    assert math.isnan(score["chamfer_mm"])
    assert not prune_scan.fn(score, 100.0)["accepted"]


def test_threshold_and_prune(pca_round):
    th, scores, decisions = pca_round["th"], pca_round["scores"], pca_round["decisions"]
    d = [s["chamfer_mm"] for s in scores]
    assert th["threshold_mm"] == pytest.approx(min(min(d) + np.std(d), 20.0))
    assert [x["accepted"] for x in decisions] == [v < th["threshold_mm"] for v in d]


def test_a_later_rounds_outlier_threshold_counts_the_scores_accepted_before(pca_round):
    """Round 2's "outliers" threshold takes its median and MAD over its own scores and the scores at which
    round 1 accepted its registrations (read back from the committed scores table)."""
    ws, decisions = pca_round["ws"], pca_round["decisions"]
    accepted = [d["chamfer_mm"] for d in decisions if d["accepted"]]
    assert accepted  # min + std of two different scores accepts the better one
    left = [dict(scan_id="later", status="ok", chamfer_mm=3.0 * max(accepted))]
    th = compute_threshold.fn(str(ws), 2, left, 20.0, "outliers")
    assert th["n_reference"] == len(accepted) and th["n_scores"] == 1
    assert th["median_mm"] == pytest.approx(np.median(accepted + [left[0]["chamfer_mm"]]))
    assert compute_threshold.fn(str(ws), 1, left, 20.0, "outliers")["n_reference"] == 0  # round 1's own do not


def test_commit_adds_accepted_candidates_and_never_touches_manual_rows(pca_round):
    ws, before = pca_round["ws"], pca_round["manual_before"]
    regs = _table(ws, "registrations")
    manual = regs[regs.source == "manual"].reset_index(drop=True)
    assert manual.scan_id.tolist() == before.scan_id.tolist()
    for a, b in zip(manual.verts, before.verts):
        np.testing.assert_array_equal(a, b)
    accepted = {d["scan_id"] for d in pca_round["decisions"] if d["accepted"]}
    bliss = regs[regs.source == "bliss"]
    assert set(bliss.scan_id) == accepted and (bliss["round"] == 1).all()
    cands = _table(ws, "candidates").set_index("scan_id")
    for row in bliss.itertuples():
        np.testing.assert_array_equal(row.verts, cands.loc[row.scan_id, "verts"])
    scores = _table(ws, "scores").set_index("scan_id")
    assert (scores.threshold_mm == pca_round["th"]["threshold_mm"]).all()
    assert set(scores.index[scores.accepted]) == accepted
    rounds = _table(ws, "rounds")
    assert rounds["round"].tolist() == [1] and rounds.n_accepted.iloc[0] == len(accepted)
    assert rounds.k.iloc[0] == 8  # the components of the round's space


def test_commit_is_idempotent(pca_round):
    ws = pca_round["ws"]
    before = {n: _table(ws, n) for n in ("scores", "candidates", "registrations", "rounds")}
    p = pca_round
    commit_round.fn(str(ws), 1, p["plan"], p["decisions"], p["th"], {"total": 1.0})
    for name, df in before.items():
        after = _table(ws, name)
        assert after.drop(columns=["verts", "pose", "betas"], errors="ignore").equals(
            df.drop(columns=["verts", "pose", "betas"], errors="ignore")), name
        assert len(after) == len(df)


def test_evaluate_scan_compares_with_the_truth(pca_round):
    ws = pca_round["ws"]
    row = evaluate_scan.fn(str(ws), 1, pca_round["plan"]["eval"][0])
    assert row["status"] == "ok" and 0 < row["v2v_pca_cm"] < 20
    assert row["v2v_centred_deformer_cm"] == row["v2v_centred_pca_cm"]  # PCA only: X' = X0, then the final fit
    assert 0 < row["v2v_centred_cm"] < 20 and 0 < row["posed_v2v_cm"] < 20 and 0 < row["posed_v2v_pca_cm"] < 20
    assert row["v2v_centred_pca_cm"] <= row["v2v_pca_cm"] + 1e-9  # centring removes the shift, at best
    assert 0 < row["v2p_pca_cm"] <= row["v2v_pca_cm"]
    assert len(tables.read_table(ws / "tables" / "evaluations.parquet", EVALUATIONS)) == 1
    assert evaluate_scan.fn(str(ws), 1, pca_round["plan"]["eval"][0])["reused"]


def test_register_file_writes_meshes_in_template_order_and_reports_bad_files(pca_round, tmp_path, template):
    ws = pca_round["ws"]
    scan = ws / "scans" / f"{pca_round['plan']['pending'][0]}.ply"
    row = register_file.fn(str(ws), 1, str(scan), str(tmp_path), "body")
    assert row["status"] == "ok" and len(row["betas"]) == 8
    canonical = trimesh.load(tmp_path / "body.canonical.ply", process=False)
    posed = trimesh.load(tmp_path / "body.posed.ply", process=False)
    np.testing.assert_array_equal(canonical.faces, template.faces)
    assert len(posed.vertices) == template.n_verts
    bad = tmp_path / "broken.ply"
    bad.write_bytes(b"ply\nnot really")
    row_bad = register_file.fn(str(ws), 1, str(bad), str(tmp_path), "broken")
    assert row_bad["status"] == "failed" and row_bad["reason"] == "unreadable"
    tables.to_arrow(REGISTER_OUTPUT, [row, row_bad])  # both rows fit the output schema


def test_an_f_trained_before_the_patience_setting_is_reused(tiny_workspace, tmp_path, template_file):
    """A round trained for every epoch by a version before `NJFConfig.patience` recorded no patience in its
    f's inputs; resumed now with patience None (its recorded settings), it keeps that f: retraining it would
    change the model's version and redo every registration of the round."""
    import json

    ws = copy_workspace(tiny_workspace[0], tmp_path / "ws")
    cfg = BlissConfig.from_dict(dict(k=8, njf=dict(SMALL_NJF, patience=None))).to_dict()
    plan = start_round.fn(str(ws), 1, cfg, template_file)
    rebuild_pca.fn(str(ws), 1, plan["r_pca"])
    pairs = [prepare_pair.fn(str(ws), 1, s) for s in plan["r_deform"][:2]]
    model = retrain_deformer.fn(str(ws), 1, pairs)
    info_path = ws / "rounds" / "001" / "njf.json"
    assert "patience" not in json.loads(info_path.read_text())["inputs"]["njf"]  # keyed as those versions did
    again = retrain_deformer.fn(str(ws), 1, pairs)
    assert again["reused"] and again["model_version"] == model["model_version"]


def test_prepare_pair_and_retrain_deformer(tiny_workspace, tmp_path, template_file):
    ws = copy_workspace(tiny_workspace[0], tmp_path / "ws")
    cfg = BlissConfig.from_dict(dict(k=8, njf=SMALL_NJF)).to_dict()
    plan = start_round.fn(str(ws), 1, cfg, template_file)
    rebuild_pca.fn(str(ws), 1, plan["r_pca"])
    pairs = [prepare_pair.fn(str(ws), 1, s) for s in plan["r_deform"][:2]]
    assert all(p["status"] == "ok" and not p["reused"] for p in pairs)
    assert prepare_pair.fn(str(ws), 1, plan["r_deform"][0])["reused"]
    model = retrain_deformer.fn(str(ws), 1, pairs)
    assert model["njf_version"] and not model["reused"] and (ws / "rounds" / "001" / "njf.safetensors").is_file()
    assert model["model_version"].startswith("pca-") and "njf-none" not in model["model_version"]
    again = retrain_deformer.fn(str(ws), 1, pairs)
    assert again["reused"] and again["model_version"] == model["model_version"]
    # the final fit's space: the round's 8 components and one direction per pair of what they miss of its target
    from bliss_core.models import ModelCache
    from bliss_core.shape_space import load_shape_space
    from bliss_core.workspace import Workspace

    paths = RoundPaths.of(Workspace.open(ws), 1)
    info = read_json(paths.final_space_info)
    assert info["k"] == 10 and model["model_version"].endswith(f".fin-{info['version'][:12]}")
    stamp = paths.final_space.stat().st_mtime_ns
    assert retrain_deformer.fn(str(ws), 1, pairs)["model_version"] == model["model_version"]
    assert paths.final_space.stat().st_mtime_ns == stamp  # reused, not rebuilt
    paths.final_space.write_bytes(b"not a shape space")  # damaged: rebuilt from the same inputs
    assert retrain_deformer.fn(str(ws), 1, pairs)["model_version"] == model["model_version"]
    assert load_shape_space(paths.final_space).version == info["version"]
    round_model = ModelCache().round_model(Workspace.open(ws), 1)
    assert round_model.final_fit_model.space.n_components == 10 and round_model.fit_model.space.n_components == 8
    # the calibration: two pairs are too few to learn one from, and the round records that it has none
    calibration = read_json(paths.calibration_info)
    assert calibration["version"] is None and calibration["n_registrations"] == 2
    assert ".cal-" not in model["model_version"] and round_model.calibration is None
    reg = register_scan.fn(str(ws), 1, plan["pending"][0])
    _, arrays = load_candidate(reg["path"])
    assert not np.array_equal(arrays["verts"], arrays["x0"])  # X' = f(X0, S), not X0


def test_a_pair_from_r_pca_is_fitted_with_a_space_that_has_not_seen_it(tiny_workspace, tmp_path, template_file):
    from bliss_core.models import ModelCache
    from bliss_core.scan_steps import fit_model_without
    from bliss_core.shape_space import project, reconstruct
    from bliss_core.workspace import Workspace

    ws = copy_workspace(tiny_workspace[0], tmp_path / "ws")
    cfg = BlissConfig.from_dict(dict(k=8, njf=SMALL_NJF)).to_dict()
    plan = start_round.fn(str(ws), 1, cfg, template_file)
    assert plan["pca_pairs"] == plan["r_pca"]  # round 1: R_PCA is the manual registered_pca registrations
    rebuild_pca.fn(str(ws), 1, plan["r_pca"])
    scan_id = plan["pca_pairs"][0]
    pair = prepare_pair.fn(str(ws), 1, scan_id, leave_one_out=True)
    assert pair["status"] == "ok" and prepare_pair.fn(str(ws), 1, scan_id, leave_one_out=True)["reused"]
    meta, arrays = load_candidate(pair["path"])
    assert meta["leave_one_out"]
    # the space it was fitted with lacks the scan's registration: the registration lies farther off it (here
    # 7.4 mm a vertex against 3.9 mm for the round's space, which holds it in its 8 components)
    models = ModelCache()
    full, version = models.fit_model(Workspace.open(ws), 1)
    without = fit_model_without(Workspace.open(ws), 1, scan_id, full, version, models)
    assert without.space.n_train == full.space.n_train - 1
    target = arrays["target"].astype(np.float64)
    off = lambda space: np.abs(reconstruct(space, project(space, target)) - target).mean()  # noqa: E731
    assert 1.5 * off(full.space) < off(without.space)
    # f trains on the R_DEFORM pairs and these
    model = retrain_deformer.fn(str(ws), 1, [prepare_pair.fn(str(ws), 1, plan["r_deform"][0]), pair])
    assert model["n_pairs"] == 2
    # and the final fit's space is widened by the R_DEFORM one alone: the space holds the other already
    assert read_json(RoundPaths.of(Workspace.open(ws), 1).final_space_info)["k"] == 9


def test_learning_the_calibration_resumes_from_the_registrations_it_kept(tiny_workspace, tmp_path, template_file):
    """Each cross-fitted registration is kept as it is done: after a crash only the missing ones are fitted. They
    are fitted on the round's workers (two threads here), alike to one fitted alone."""
    from bliss_core.workspace import Workspace

    ws = copy_workspace(tiny_workspace[0], tmp_path / "ws")
    cfg = BlissConfig.from_dict(dict(k=8, njf=SMALL_NJF, max_workers=2)).to_dict()
    plan = start_round.fn(str(ws), 1, cfg, template_file)
    rebuild_pca.fn(str(ws), 1, plan["r_pca"])
    pairs = [prepare_pair.fn(str(ws), 1, s) for s in plan["r_deform"][:2]]
    pairs.append(prepare_pair.fn(str(ws), 1, plan["pca_pairs"][0], leave_one_out=True))
    model = retrain_deformer.fn(str(ws), 1, pairs)
    paths = RoundPaths.of(Workspace.open(ws), 1)
    info = read_json(paths.calibration_info)
    assert info["n_registrations"] == 3
    kept = [paths.cross_fitted(p["scan_id"]) for p in pairs]
    assert all(k.is_file() for k in kept)
    # a crash after two of the three: the calibration and the third registration were never written
    paths.calibration_info.unlink()
    paths.calibration.unlink(missing_ok=True)
    lost = load_candidate(kept[2])[1]["verts"]
    kept[2].unlink()
    stamps = [k.stat().st_mtime_ns for k in kept[:2]]
    again = retrain_deformer.fn(str(ws), 1, pairs)
    assert again["model_version"] == model["model_version"] and read_json(paths.calibration_info) == info
    assert [k.stat().st_mtime_ns for k in kept[:2]] == stamps  # read back, not fitted again
    np.testing.assert_array_equal(load_candidate(kept[2])[1]["verts"], lost)  # fitted again, alone, alike
    # registrations of other inputs (another model, other pairs) are not taken for these
    np.savez(kept[0], meta=np.array('{"scan_id": "x", "inputs": "other"}'), verts=np.zeros_like(lost))
    paths.calibration_info.unlink()
    paths.calibration.unlink(missing_ok=True)
    assert retrain_deformer.fn(str(ws), 1, pairs)["model_version"] == model["model_version"]


def test_a_crash_in_fs_training_resumes_after_the_last_epoch_it_kept(tiny_workspace, tmp_path, template_file,
                                                                      monkeypatch):
    """f's training keeps its state after every epoch (rounds/NNN/njf.training.pt): a round killed after epoch 2
    goes on from epoch 3, to the model that a training never stopped gives, and the state is then removed."""
    from bliss_core import njf
    from bliss_core.workspace import Workspace

    class Killed(Exception):
        pass

    cfg = BlissConfig.from_dict(dict(k=8, njf=dict(SMALL_NJF, epochs=4, validation_fraction=0.25,
                                                   patience=None))).to_dict()
    results = {}
    for name in ("whole", "killed"):
        ws = copy_workspace(tiny_workspace[0], tmp_path / name)
        plan = start_round.fn(str(ws), 1, cfg, template_file)
        rebuild_pca.fn(str(ws), 1, plan["r_pca"])
        pairs = [prepare_pair.fn(str(ws), 1, s) for s in plan["r_deform"][:3]]
        pairs.append(prepare_pair.fn(str(ws), 1, plan["pca_pairs"][0], leave_one_out=True))
        paths = RoundPaths.of(Workspace.open(ws), 1)
        if name == "killed":
            write = njf._write_training_state

            def write_then_kill(resume, state):
                write(resume, state)
                if len(state["history"]["loss"]) == 2:
                    raise Killed

            monkeypatch.setattr(njf, "_write_training_state", write_then_kill)
            with pytest.raises(Killed):
                retrain_deformer.fn(str(ws), 1, pairs)
            monkeypatch.setattr(njf, "_write_training_state", write)
            assert paths.njf_training.is_file() and not paths.njf.exists()
        results[name] = (retrain_deformer.fn(str(ws), 1, pairs), read_json(paths.njf_info)["history"])
        assert not paths.njf_training.exists()
    (whole, h_whole), (killed, h_killed) = results["whole"], results["killed"]
    assert killed["njf_version"] == whole["njf_version"] and killed["model_version"] == whole["model_version"]
    assert h_killed["validation_losses"] == h_whole["validation_losses"] and h_killed["epochs"] == 4
    assert h_killed["resumed_after_epoch"] == 2 and h_whole["resumed_after_epoch"] == 0


def test_a_failed_fit_is_never_accepted():
    """Issue 16, item 4: a registration whose fit failed is not accepted, whatever its score."""
    from tasks import prune_scan

    good = prune_scan.fn(dict(scan_id="a", status="ok", chamfer_mm=3.0), 5.0)
    failed = prune_scan.fn(dict(scan_id="b", status="fit_failed", chamfer_mm=3.0), 5.0)
    assert good["accepted"] and not failed["accepted"]


def test_round_2_calibrates_with_pairs_made_from_round_1s_registrations(tiny_workspace, tmp_path, template_file):
    """Round 2's calibration learns from the cross-fitted manual pairs and from a pair made of each registration
    round 1 accepted (posed as a manual pair, with its scan moved onto it); each made pair's registration is kept
    as it is done and read back on resume. They are registered on the round's workers (two threads here), alike to
    one registered alone. Round 1 has none to make."""
    from bliss_core.round_steps import made_pair_bodies
    from bliss_core.workspace import Workspace

    ws = copy_workspace(tiny_workspace[0], tmp_path / "ws")
    cfg = BlissConfig.from_dict(dict(k=8, njf=SMALL_NJF, max_workers=2)).to_dict()

    def learn(number, plan):
        rebuild_pca.fn(str(ws), number, plan["r_pca"])
        pairs = [prepare_pair.fn(str(ws), number, s) for s in plan["r_deform"][:2]]
        pairs.append(prepare_pair.fn(str(ws), number, plan["pca_pairs"][0], leave_one_out=True))
        return retrain_deformer.fn(str(ws), number, pairs), pairs

    plan = start_round.fn(str(ws), 1, cfg, template_file)
    assert made_pair_bodies(Workspace.open(ws), 1, 400) == []
    learn(1, plan)
    paths1 = RoundPaths.of(Workspace.open(ws), 1)
    assert read_json(paths1.calibration_info)["n_made"] == 0
    scores = [score_scan.fn(str(ws), 1, register_scan.fn(str(ws), 1, s)) for s in plan["pending"][:2]]
    th = compute_threshold.fn(str(ws), 1, scores, 20.0, "outliers")
    decisions = [prune_scan.fn(s, th["threshold_mm"]) for s in scores]
    commit_round.fn(str(ws), 1, plan, decisions, th, {"total": 1.0})
    accepted = sorted(d["scan_id"] for d in decisions if d["accepted"])
    assert len(accepted) == 2  # both: two made pairs, registered side by side

    plan2 = start_round.fn(str(ws), 2, cfg, template_file)
    made = made_pair_bodies(Workspace.open(ws), 2, 400)
    manual = set(_table(ws, "registrations").query("source == 'manual'").scan_id)
    assert sorted(m["scan_id"] for m in made) == accepted and all(m["donor"] in manual for m in made)
    assert [m["scan_id"] for m in made_pair_bodies(Workspace.open(ws), 2, 0)] == []
    # a donor's own body in its own pose gives back its scan: the manual registration and the scan share a frame
    from bliss_core.calibration import made_scan
    from bliss_core.template import load_template
    from bliss_core.workspace import load_scan

    donor = load_scan(Workspace.open(ws), made[0]["donor"])
    own = made_scan(load_template(template_file), made[0]["donor_verts"], made[0]["donor_verts"],
                    made[0]["donor_pose"], donor)
    np.testing.assert_allclose(own, donor.points, atol=1e-5)
    model, pairs = learn(2, plan2)
    paths = RoundPaths.of(Workspace.open(ws), 2)
    info = read_json(paths.calibration_info)
    assert info["n_registrations"] == 3 and info["n_made"] == len(accepted)
    assert info["inputs"]["made"] == [[m["scan_id"], m["donor"]] for m in made]
    kept = paths.made_pair(made[0]["scan_id"])
    meta, arrays = load_candidate(kept)
    assert meta["donor"] == made[0]["donor"] and arrays["verts"].shape == made[0]["body"].shape
    assert np.isfinite(arrays["verts"]).all() and not np.array_equal(arrays["verts"], made[0]["body"])
    # a crash before the calibration was written: the made pair's registration is read back, not fitted again
    stamp = kept.stat().st_mtime_ns
    paths.calibration_info.unlink()
    paths.calibration.unlink(missing_ok=True)
    again = retrain_deformer.fn(str(ws), 2, pairs)
    assert again["model_version"] == model["model_version"] and read_json(paths.calibration_info) == info
    assert kept.stat().st_mtime_ns == stamp
    # one lost: registered again, alone, alike to the one registered beside the other
    lost = paths.made_pair(made[-1]["scan_id"])
    verts = load_candidate(lost)[1]["verts"]
    lost.unlink()
    paths.calibration_info.unlink()
    paths.calibration.unlink(missing_ok=True)
    assert retrain_deformer.fn(str(ws), 2, pairs)["model_version"] == model["model_version"]
    np.testing.assert_array_equal(load_candidate(lost)[1]["verts"], verts)
