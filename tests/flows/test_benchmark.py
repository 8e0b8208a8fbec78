"""`benchmark` on the tiny preset: every arm runs, the report and its figures and tables are produced, and a
rerun skips the finished arms. Structure and numbers present, not their values (tiny is far too small)."""

import math
import shutil

import pandas as pd
import pytest

from bliss_core.errors import ConfigError
from bliss_core.round_store import read_json

pytestmark = pytest.mark.usefixtures("prefect_harness")

FIGURES = ("fig3_histograms.png", "fig3_heatmaps.png", "fig5_shape_modes.png", "label_efficiency.png", "scaling.png")
TABLES = ("table2.parquet", "rounds.parquet", "evaluations.parquet", "table4_diversity.parquet", "peer.parquet",
          "speed.parquet", "scaling.parquet", "label_efficiency.parquet", "heatmaps.parquet", "targets.parquet",
          "table3_generic.parquet", "table3_generic_scans.parquet")
ARMS = ("pca_njf", "full_annotation", "pca_only", "pca_njf_k_grows", "baseline_displacement", "baseline_edge",
        "label_50")


@pytest.fixture(scope="module")
def benchmarked(tiny_workspace, tmp_path_factory):
    from flows.benchmark import benchmark

    ws = tmp_path_factory.mktemp("bench") / "ws"
    shutil.copytree(tiny_workspace[0], ws)
    return ws, benchmark(str(ws), scale="tiny")


def test_every_arm_runs_and_the_report_has_its_sections(benchmarked):
    ws, result = benchmarked
    bench = ws / "reports" / "benchmark"
    assert sorted(result["arms_finished"]) == sorted(ARMS)
    for name in FIGURES:
        assert (bench / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    for name in TABLES:
        assert len(pd.read_parquet(bench / name)) > 0, name
    rounds = pd.read_parquet(bench / "rounds.parquet")
    k = int(rounds.loc[rounds.arm == "pca_njf", "k"].iloc[0])  # fixed, in every round of the paper's arm
    assert (rounds.loc[rounds.arm == "pca_njf", "k"] == k).all()
    grows = rounds[rounds.arm == "pca_njf_k_grows"]
    assert len(grows) and (grows.k == [max(k, n // 2) for n in grows.n_pca]).all()
    grown = read_json(bench / "arms" / "pca_njf_k_grows" / "rounds" / "001" / "round.json")["config"]
    assert grown["bliss_weight"] == 0.1 and grown["k_max"] == 60  # BLiSS's registrations weigh less in it
    text = (bench / "report.md").read_text()
    for heading in ("Table 2 analogue", "Figure 3 analogue", "Table 3 analogue", "Table 4 analogue", "Shape modes",
                    "Peer: trimesh", "Label efficiency", "Speed", "The paper's targets"):
        assert f"## {heading}" in text, heading
    assert "## Table 2 analogue: v2v and v2p (cm)" in text  # a body collection: centimetres
    assert "prefect_overhead.json" in text  # quoted, or said to be missing


def test_table2_has_every_method_with_set_sizes_and_finite_errors(benchmarked):
    ws, _ = benchmarked
    t2 = pd.read_parquet(ws / "reports" / "benchmark" / "table2.parquet").set_index("arm")
    assert set(t2.index) == set(ARMS) | {"pca_njf_x0"}  # and the paper's PCA only: X0 of the pca_njf arm's space
    same_round = ["rounds", "n_pca_start", "n_eval"]
    assert t2.loc["pca_njf_x0", same_round].tolist() == t2.loc["pca_njf", same_round].tolist()
    assert (t2["n_eval"] == 4).all()  # the tiny preset's eval split, for every arm
    assert t2.loc["pca_njf", "n_pca_start"] == 12 and t2.loc["pca_njf", "n_deform"] == 4
    assert t2.loc["pca_njf", "n_u"] == 6
    # FULL ANNOTATION: the 6 unregistered scans registered by hand, split between R_PCA and R_DEFORM
    assert t2.loc["full_annotation", "n_pca_start"] == 15 and t2.loc["full_annotation", "n_deform"] == 7
    assert t2.loc["full_annotation", "n_u"] == 0
    # 50 %: 6 + 2 manual registrations, the other 8 join U
    assert t2.loc["label_50", "n_pca_start"] == 6 and t2.loc["label_50", "n_u"] == 14
    # the outlier rule accepts every pending scan of the main arm in round 1 (none of its 6 scores is an
    # outlier), so its bootstrap stops there with nothing pending, one round short of the tiny scale's two
    rounds = pd.read_parquet(ws / "reports" / "benchmark" / "rounds.parquet").set_index("arm")
    assert rounds.loc["pca_njf", "n_pending"] == rounds.loc["pca_njf", "n_accepted"] == 6
    assert t2.loc["pca_njf", "rounds"] == 1 and t2.loc["baseline_edge", "rounds"] == 1
    for col in ("v2v_cm", "v2v_median_cm", "v2p_cm"):
        assert t2[col].map(math.isfinite).all() and (t2[col] > 0).all(), col


def test_baseline_arms_train_no_njf_and_record_their_deformer(benchmarked):
    ws, _ = benchmarked
    arms = ws / "reports" / "benchmark" / "arms"
    for name, deformer in (("baseline_displacement", "displacement"), ("baseline_edge", "edge")):
        info = read_json(arms / name / "rounds" / "001" / "round.json")
        assert info["config"]["deformer"] == deformer
        assert not (arms / name / "rounds" / "001" / "njf.safetensors").exists()
        assert read_json(arms / name / "rounds" / "001" / "model.json")["njf_version"] is None
    assert (arms / "pca_njf" / "rounds" / "001" / "njf.safetensors").is_file()
    # the baselines move X' off X0: their eval X' differs from the PCA fit
    evals = pd.read_parquet(ws / "reports" / "benchmark" / "evaluations.parquet")
    base = evals[evals["arm"] == "baseline_edge"]
    assert (base["v2v_centred_deformer_cm"] != base["v2v_centred_pca_cm"]).all()


def test_peer_speed_diversity_and_targets_have_numbers(benchmarked):
    ws, _ = benchmarked
    bench = ws / "reports" / "benchmark"
    peer = pd.read_parquet(bench / "peer.parquet")
    for col in ("bliss_v2v_centred_cm", "bliss_posed_v2v_cm", "peer_v2v_centred_cm", "peer_v2p_cm", "seconds_bliss",
                "seconds_peer", "seconds_projection", "seconds_final_fit"):
        assert peer[col].map(math.isfinite).all() and (peer[col] > 0).all(), col
    div = pd.read_parquet(bench / "table4_diversity.parquet").set_index("space")
    assert div.shape == (3, 3) and (div.to_numpy() > 0).all()
    speed = pd.read_parquet(bench / "speed.parquet")
    assert {"projection g (pose + shape fit)", "deformer inference", "PCA rebuild per round"} <= set(speed["stage"])
    assert speed["median_s"].map(math.isfinite).all()
    assert pd.read_parquet(bench / "scaling.parquet")["n_scans"].nunique() >= 3
    targets = pd.read_parquet(bench / "targets.parquet")
    assert len(targets) == 7 and targets["target"].str.contains("FULL ANNOTATION").any()
    assert targets["target"].str.contains("generic Anny space").any()


def test_table3_fits_generic_spaces_beside_blisss_final_one(benchmarked):
    ws, _ = benchmarked
    bench = ws / "reports" / "benchmark"
    t3 = pd.read_parquet(bench / "table3_generic.parquet")
    assert list(t3["kind"]) == ["bliss_space", "bliss_registration"] + ["generic"] * 4
    generic = t3[t3["kind"] == "generic"]
    assert sorted(generic["k"]) == [8, 8, 16, 16] and (generic["n_train"] == 40).all()  # the tiny scale's
    assert generic["space"].str.contains("local changes").sum() == 2
    assert (t3["n_scans"] == 2).all()
    for col in ("v2v_cm", "v2v_raw_cm", "v2p_cm", "posed_v2v_cm", "v2v_g_cm"):
        assert t3[col].map(math.isfinite).all() and (t3[col] > 0).all(), col
    per_scan = pd.read_parquet(bench / "table3_generic_scans.parquet")
    assert len(per_scan) == 5 * 2 and per_scan["scan_id"].nunique() == 2  # 5 spaces fitted, 2 eval scans each
    # the registration row is the arm's own evaluation of the same scans in its last round
    evals = pd.read_parquet(bench / "evaluations.parquet")
    own = evals[(evals["arm"] == "pca_njf") & (evals["round"] == evals.loc[evals["arm"] == "pca_njf", "round"].max())
                & evals["scan_id"].isin(per_scan["scan_id"])]
    assert t3.loc[t3["kind"] == "bliss_registration", "v2v_cm"].item() == pytest.approx(own["v2v_centred_cm"].mean())


def test_a_rerun_skips_the_finished_arms(benchmarked):
    from flows.benchmark import benchmark

    ws, _ = benchmarked
    again = benchmark(str(ws), scale="tiny", arms=["pca_only", "baseline_edge"])
    assert [r["arm"] for r in again["ran"]] == ["pca_only", "baseline_edge"]
    assert all(r["skipped"] for r in again["ran"])


def test_report_only_runs_no_arm_and_no_peer_scan(benchmarked):
    from flows.benchmark import benchmark

    ws, _ = benchmarked
    bench = ws / "reports" / "benchmark"
    peer, kept = bench / "peer.parquet", bench / "peer.kept"
    peer.rename(kept)  # as if the peer had not reached any scan yet
    try:
        (bench / "report.md").unlink()
        again = benchmark(str(ws), scale="tiny", report_only=True)
        assert again["ran"] == [] and sorted(again["arms_finished"]) == sorted(ARMS)
        assert not peer.exists()  # the peer is left to a run with arms
        assert "## Table 2 analogue" in (bench / "report.md").read_text()
    finally:
        kept.replace(peer)


def test_bad_requests_are_refused(benchmarked):
    from flows.benchmark import benchmark

    ws, _ = benchmarked
    with pytest.raises(ConfigError, match="unknown benchmark arm"):
        benchmark(str(ws), scale="tiny", arms=["nope"])
    with pytest.raises(ConfigError, match="unknown benchmark scale"):
        benchmark(str(ws), scale="huge")


def test_report_unit_follows_the_template(tmp_path):
    """A head collection's report prints millimetres (its errors are a few mm), a body's centimetres; the tables
    keep centimetres, only the displayed copies change."""
    from bliss_core.report import in_unit, workspace_unit
    from bliss_core.workspace import Workspace

    body, head = Workspace.create(tmp_path / "body"), Workspace.create(tmp_path / "head", template="anny-head")
    assert (workspace_unit(body), workspace_unit(head)) == ("cm", "mm")
    row = dict(method="PCA only", rounds=3, v2v_cm=0.37, vs_full=1.1, n_eval=30)
    shown = in_unit([row], "mm")[0]
    assert shown == dict(method="PCA only", rounds=3, v2v_cm=pytest.approx(3.7), vs_full=1.1, n_eval=30)
    assert row["v2v_cm"] == 0.37 and in_unit([row], "cm") == [row]


def test_table2s_pca_only_is_x0_of_the_pca_njf_arms_space_as_in_the_paper():
    """The paper's "BLiSS (PCA only)" evaluates only the learned PCA space of BLiSS (PCA + NJF): its row is X0 of
    that arm's last round, and the PCA only target follows that arm's X0 round by round; the arm without a
    deformer keeps its own row (scored on X0) and is named for what it is."""
    from flows.benchmark import ARM_TITLES, Arm, table2_rows, targets

    arms = [Arm("pca_njf", "as_is", {}, 2), Arm("pca_only", "as_is", {"deformer": "none"}, 2)]
    rounds = pd.DataFrame([dict(arm=a, round=n, n_pca=20 * n, n_deform=20, n_pending=100, n_accepted=5,
                                v2v_centred_pca_cm=x0) for a, n, x0 in
                           [("pca_njf", 1, 1.9), ("pca_njf", 2, 1.8), ("pca_only", 1, 1.9), ("pca_only", 2, 1.95)]])
    evals = pd.DataFrame([dict(arm=a, round=n, scan_id=f"s{i}", v2v_centred_pca_cm=x0 + 0.1 * i,
                               v2v_centred_cm=reg + 0.1 * i, v2v_pca_cm=2.0, v2v_cm=1.9, posed_v2v_pca_cm=1.4,
                               posed_v2v_cm=1.1, v2p_pca_cm=0.6, v2p_cm=0.5)
                          for a, n, x0, reg in [("pca_njf", 1, 1.9, 1.6), ("pca_njf", 2, 1.8, 1.5),
                                                ("pca_only", 1, 1.9, 1.7), ("pca_only", 2, 1.95, 1.75)]
                          for i in range(3)])
    rows = {r["arm"]: r for r in table2_rows(arms, rounds, evals)}
    assert list(rows) == ["pca_njf", "pca_njf_x0", "pca_only"]
    assert rows["pca_njf"]["v2v_cm"] == pytest.approx(1.6)  # the registration, last round
    assert rows["pca_njf_x0"]["v2v_cm"] == pytest.approx(1.9)  # X0 of the same round
    assert rows["pca_only"]["v2v_cm"] == pytest.approx(2.05)  # the loop without a deformer, on X0
    assert "paper's PCA only" in rows["pca_njf_x0"]["method"] and "without a deformer" in ARM_TITLES["pca_only"]
    improving = next(t for t in targets(rows, rounds, pd.DataFrame()) if "improving" in t["target"])
    assert improving["met"] is True and improving["measured"] == "1.900 -> 1.800"
    assert "1.900 -> 1.950" in improving["note"]  # the other arm's X0, shown beside


def test_an_arm_resumes_with_the_settings_it_was_prepared_with(tiny_workspace, tmp_path):
    """An arm prepared before the acceptance rules (no `acceptance` in its arm.json) resumes under the paper's
    rule, as it ran; a new arm takes the default, and the settings it is given."""
    import json

    from bliss_core.config import BlissConfig
    from flows.benchmark import prepare_arm

    src = str(tiny_workspace[0])
    arm = tmp_path / "arm"
    config = prepare_arm.fn(src, str(arm), "pca_njf", "as_is", 1.0, BlissConfig().to_dict())
    assert config["acceptance"] == "outliers"
    info = json.loads((arm / "arm.json").read_text())
    del info["config"]["acceptance"]  # as session 20's arms were written
    (arm / "arm.json").write_text(json.dumps(info))
    assert prepare_arm.fn(src, str(arm), "pca_njf", "as_is", 1.0, BlissConfig().to_dict())["acceptance"] == "paper"
    other = prepare_arm.fn(src, str(tmp_path / "other"), "pca_njf", "as_is", 1.0,
                           BlissConfig(acceptance="paper", k=8).to_dict())
    assert other["acceptance"] == "paper" and other["k"] == 8
