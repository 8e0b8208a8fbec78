"""BLiSS flows end to end on the tiny preset, under the session's Prefect test harness."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from bliss_core import tables
from bliss_core.errors import ConfigError
from bliss_core.round_store import RoundPaths, read_json
from bliss_core.tables import REGISTER_OUTPUT
from tests.conftest import PROJECT
from tests.flows.conftest import TEST_CONFIG, assert_same_tables, copy_workspace, read_tables

pytestmark = pytest.mark.usefixtures("prefect_harness")


def _round(tabs: dict, number: int) -> dict:
    """The tables as they stand after round `number` (rows of later rounds left out)."""
    out = {}
    for name, df in tabs.items():
        df = df[df["round"] <= number] if name == "registrations" else df[df["round"] == number]
        out[name] = df.reset_index(drop=True)
    return out


def test_bootstrap_grows_the_shape_space_and_fills_every_table(bootstrapped, tiny_workspace):
    ws, result = bootstrapped
    assert result["n_rounds"] == 2 and len(result["rounds"]) == 2
    t = read_tables(ws)
    rounds = t["rounds"].set_index("round")
    first = rounds.loc[1]
    assert first.n_pca == 12 and first.n_deform == 4 and first.n_pending == 6 and first.n_accepted >= 1
    assert rounds.loc[2].n_pca == 12 + first.n_accepted  # R_PCA grows by what round 1 accepted
    assert rounds.loc[2].n_pending == 6 - first.n_accepted
    assert (rounds.threshold_mm <= 20.0).all()
    for column in ("v2v_centred_pca_cm", "v2v_centred_cm", "posed_v2v_cm", "v2v_pca_cm", "v2v_cm"):
        assert rounds[column].notna().all(), column
    assert (rounds.k == 8).all()
    for n, row in rounds.iterrows():  # each round's Spearman of its score with the true error, over the eval split
        e = t["evaluations"][t["evaluations"]["round"] == n]
        rho = e[["chamfer_mm", "v2v_centred_cm"]].rank().corr().iloc[0, 1]
        assert -1 <= row.score_spearman <= 1 and row.score_spearman == pytest.approx(rho)

    scores = t["scores"]
    assert (scores["round"] == 1).sum() == 6
    assert (scores.accepted == (scores.chamfer_mm < scores.threshold_mm)).all()
    assert len(t["candidates"]) == len(scores)
    assert len(t["evaluations"]) == 8  # 4 held-out scans, each round

    regs = t["registrations"]
    original = read_tables(tiny_workspace[0], ["registrations"])["registrations"]
    assert regs[regs.source == "manual"].reset_index(drop=True).equals(original)  # manual rows unchanged
    bliss = regs[regs.source == "bliss"]
    assert set(zip(bliss["round"], bliss.scan_id)) == set(zip(scores["round"][scores.accepted],
                                                                scores.scan_id[scores.accepted]))
    cands = t["candidates"].set_index(["round", "scan_id"])
    for row in bliss.itertuples():  # accepted registrations are the candidates X'
        assert row.verts == cands.loc[(row.round, row.scan_id), "verts"]

    for n in (1, 2):
        paths = RoundPaths(ws / "rounds", n)
        info = read_json(paths.info)
        assert info["status"] == "complete" and info["config"]["k"] == 8 and info["config"]["njf"]["epochs"] == 5
        assert paths.pca.is_file() and paths.njf.is_file() and paths.model.is_file()
        assert (ws / "reports" / f"round-{n:03d}.md").is_file() and (ws / "reports" / f"round-{n:03d}-v2v.png").is_file()
    report = (ws / "reports" / "round-001.md").read_text()  # it names the scans round 1 left pending, worst first
    left = scores[(scores["round"] == 1) & ~scores.accepted].sort_values("chamfer_mm", ascending=False)
    assert len(left) and "left pending for the next round: " + ", ".join(
        f"{r.scan_id} ({r.chamfer_mm:.2f} mm)" for r in left.itertuples()) in report


def test_each_round_publishes_its_artifacts(bootstrapped):  # noqa: ARG001 - needs the rounds to have run
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import ArtifactCollectionFilter, ArtifactCollectionFilterKey

    keys = ["ws-rounds", "ws-round-1-figures", "ws-round-1-summary", "ws-round-1-progress",
            "ws-round-2-summary"]  # of the workspace folder "ws"
    with get_client(sync_client=True) as client:
        found = {a.key: a for a in client.read_latest_artifacts(
            artifact_filter=ArtifactCollectionFilter(key=ArtifactCollectionFilterKey(any_=keys)))}
    assert set(keys) <= set(found), sorted(found)
    assert found["ws-rounds"].type == "table" and found["ws-round-1-figures"].type == "table"
    assert "acceptance threshold" in str(found["ws-round-1-figures"].data)
    summary = found["ws-round-1-summary"]
    assert summary.type == "markdown" and "data:image/png;base64," in summary.data and "threshold" in summary.data
    assert found["ws-round-1-progress"].type == "progress" and float(found["ws-round-1-progress"].data) == 100.0


def test_the_default_rule_accepts_all_but_the_outliers_and_the_bootstrap_ends(tiny_workspace, tmp_path):
    """The default acceptance rule ("outliers": median + 3 x 1.4826 MAD of the round's scores) accepts every
    pending scan of the tiny preset in round 1 (none of its 6 scores is an outlier), where the paper's rule of
    the `bootstrapped` run keeps fewer; with nothing pending the bootstrap ends after that round."""
    from flows import bootstrap

    ws = copy_workspace(tiny_workspace[0], tmp_path / "outliers")
    result = bootstrap(str(ws), rounds=2, config={k: v for k, v in TEST_CONFIG.items() if k != "acceptance"})
    assert result["n_rounds"] == 1 and "no scan is pending" in result["stopped"]
    scores = tables.read_table(ws / "tables" / "scores.parquet", "scores")
    info = read_json(RoundPaths(ws / "rounds", 1).info)
    d = scores.chamfer_mm.to_numpy()
    median = np.median(d)
    assert scores.threshold_mm.iloc[0] == pytest.approx(median + 3 * 1.4826 * np.median(np.abs(d - median)))
    assert scores.accepted.all() and len(scores) == 6
    assert info["config"]["acceptance"] == "outliers"


def test_a_finished_bootstrap_is_not_redone(bootstrapped, tmp_path):
    from flows import bootstrap

    ws = copy_workspace(bootstrapped[0], tmp_path / "done")
    before = read_tables(ws)
    result = bootstrap(str(ws), rounds=2, config=TEST_CONFIG)
    assert result["rounds"] == [] and result["n_rounds"] == 2
    assert_same_tables(read_tables(ws), before)


def test_a_round_rerun_after_losing_half_its_scores_gives_the_same_tables(bootstrapped, tmp_path):
    """Round 2 interrupted: its later scores, their candidates, its commit are gone; a rerun redoes only those."""
    from flows import bootstrap

    ws = copy_workspace(bootstrapped[0], tmp_path / "half")
    expected = read_tables(ws)
    scores = tables.read_table(ws / "tables" / "scores.parquet", "scores")
    mine = sorted(scores.scan_id[scores["round"] == 2])
    lost, kept = mine[len(mine) // 2:], mine[: len(mine) // 2]
    tables.write_table("scores", scores[~((scores["round"] == 2) & scores.scan_id.isin(lost))],
                       ws / "tables" / "scores.parquet")
    cand_dir = ws / "rounds" / "002" / "candidates"
    for s in lost:
        (cand_dir / f"{s}.npz").unlink()
    for name in ("candidates", "rounds"):
        df = tables.read_table(ws / "tables" / f"{name}.parquet", name)
        tables.write_table(name, df[df["round"] != 2], ws / "tables" / f"{name}.parquet")
    regs = tables.read_table(ws / "tables" / "registrations.parquet", "registrations")
    tables.write_table("registrations", regs[regs["round"] != 2], ws / "tables" / "registrations.parquet")
    info = RoundPaths(ws / "rounds", 2).info
    info.write_text(info.read_text().replace('"status": "complete"', '"status": "running"'))
    stamps = {s: (cand_dir / f"{s}.npz").stat().st_mtime_ns for s in kept}

    result = bootstrap(str(ws), rounds=2, config=TEST_CONFIG)
    assert [r["round"] for r in result["rounds"]] == [2]
    assert_same_tables(read_tables(ws), expected)
    assert {s: (cand_dir / f"{s}.npz").stat().st_mtime_ns for s in kept} == stamps  # not registered twice
    assert all((cand_dir / f"{s}.npz").is_file() for s in lost)


def test_a_killed_round_resumes_to_the_tables_of_an_uninterrupted_run(bootstrapped, tiny_workspace, tmp_path,
                                                                      api_url):
    """`bliss bootstrap` killed (SIGKILL) while round 1 registers scans; the rerun finishes it."""
    import json

    from flows import bootstrap

    ws = copy_workspace(tiny_workspace[0], tmp_path / "killed")
    config = tmp_path / "config.json"
    config.write_text(json.dumps(TEST_CONFIG))
    log = open(tmp_path / "bliss.log", "w")
    proc = subprocess.Popen([sys.executable, str(PROJECT / "bliss_cli.py"), "bootstrap", str(ws), "--rounds", "1",
                             "--config", str(config)], env=dict(os.environ, PREFECT_API_URL=api_url),
                            stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    cand_dir = ws / "rounds" / "001" / "candidates"
    deadline = time.monotonic() + 240
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            if cand_dir.is_dir() and len(list(cand_dir.glob("*.npz"))) >= 2:
                break
            time.sleep(0.2)
        assert proc.poll() is None, f"bliss bootstrap ended before it could be killed:\n{(tmp_path / 'bliss.log').read_text()}"
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    assert read_json(RoundPaths(ws / "rounds", 1).info)["status"] == "running"
    assert tables.read_table(ws / "tables" / "rounds.parquet", "rounds").empty
    done_before = {p.name: p.stat().st_mtime_ns for p in cand_dir.glob("*.npz")}
    assert 2 <= len(done_before) < 6

    result = bootstrap(str(ws), rounds=1, config=TEST_CONFIG)
    assert [r["round"] for r in result["rounds"]] == [1]
    assert_same_tables(read_tables(ws), _round(read_tables(bootstrapped[0]), 1))
    after = {p.name: p.stat().st_mtime_ns for p in cand_dir.glob("*.npz")}
    assert all(after[name] == stamp for name, stamp in done_before.items())  # no scan registered twice
    assert len(after) == 6

    # issue 16, item 9: seconds_total counts the killed attempt's work too, not only the rerun's
    from datetime import datetime

    started = datetime.fromisoformat(read_json(RoundPaths(ws / "rounds", 1).info)["started_at"]).timestamp()
    killed_lower = min(done_before.values()) / 1e9 - started - 1.0  # it had registered a scan by then
    rerun = [stamp for name, stamp in after.items() if name not in done_before]
    rerun_lower = (max(rerun) - min(rerun)) / 1e9  # the rerun registered the others
    attempts = json.loads((ws / "rounds" / "001" / "attempts.json").read_text())["attempts"]
    assert len(attempts) == 2
    total = float(tables.read_table(ws / "tables" / "rounds.parquet", "rounds")["seconds_total"].iloc[0])
    assert total >= killed_lower + rerun_lower, (total, killed_lower, rerun_lower, attempts)
    assert total == pytest.approx(sum(a["total"] for a in attempts.values()))


def test_bad_settings_fail_before_any_work(tiny_workspace, tmp_path):
    from flows import bootstrap

    ws = copy_workspace(tiny_workspace[0], tmp_path / "bad")
    with pytest.raises(ConfigError, match="threshold_ceiling_mm"):
        bootstrap(str(ws), rounds=1, config=dict(TEST_CONFIG, threshold_ceiling_mm=-3))
    with pytest.raises(ConfigError, match="k = 12"):
        bootstrap(str(ws), rounds=1, config=dict(TEST_CONFIG, k=12))  # 12 registrations support k <= 11
    assert not (ws / "rounds" / "001" / "pca.npz").exists()


def test_evaluate_reports_pca_only_and_pca_plus_njf(bootstrapped, tmp_path):
    from flows import evaluate

    ws = copy_workspace(bootstrapped[0], tmp_path / "evaluated")
    summary = evaluate(str(ws))
    rounds = tables.read_table(ws / "tables" / "rounds.parquet", "rounds").set_index("round")
    assert summary["round"] == 2 and summary["n_scans"] == 4
    for name in ("v2v_centred_pca_cm", "v2v_centred_cm", "posed_v2v_cm", "v2v_pca_cm", "v2v_cm"):
        assert summary[f"mean_{name}"] == pytest.approx(rounds.loc[2, name]), name
    assert 0 < summary["mean_v2p_cm"] < summary["mean_v2v_cm"]
    assert (ws / "reports" / "evaluation-round-002.md").is_file()


def test_bliss_register_writes_the_output_contract(bootstrapped, tmp_path, api_url, template):
    import trimesh

    from bliss_core.chamfer import chamfer_naive
    from bliss_core.scan_io import read_points

    ws = copy_workspace(bootstrapped[0], tmp_path / "reg")
    scan = ws / "scans" / "scan-00016.ply"  # a held-out scan
    points_m = read_points(scan)
    mm = tmp_path / "in" / "body_mm.xyz"
    mm.parent.mkdir()
    np.savetxt(mm, points_m * 1000.0)  # the same scan in millimetres
    broken = tmp_path / "in" / "broken.ply"
    broken.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 5\n")
    out = tmp_path / "out"
    result = subprocess.run([sys.executable, str(PROJECT / "bliss_cli.py"), "register", str(ws), str(scan), str(mm),
                             str(broken), "--out", str(out)], env=dict(os.environ, PREFECT_API_URL=api_url),
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 3, result.stdout + result.stderr  # one scan could not be registered
    table = tables.read_table(out / "registrations.parquet", REGISTER_OUTPUT)
    assert table.stem.tolist() == ["scan-00016", "body_mm", "broken"]
    assert table.status.tolist() == ["ok", "ok", "failed"] and table.reason.iloc[2] == "unreadable"
    assert (table["round"] == 2).all() and len(table.betas.iloc[0]) == 8
    for stem in ("scan-00016", "body_mm"):
        for kind in ("canonical", "posed"):
            mesh = trimesh.load(out / f"{stem}.{kind}.ply", process=False)
            assert len(mesh.vertices) == template.n_verts
            np.testing.assert_array_equal(mesh.faces, template.faces)
    posed = trimesh.load(out / "scan-00016.posed.ply", process=False).vertices
    assert chamfer_naive(posed, points_m[::10]).chamfer_mm < 25  # overlays the scan in its own frame
    posed_mm = trimesh.load(out / "body_mm.posed.ply", process=False).vertices
    np.testing.assert_allclose(posed_mm, posed, atol=1e-3)  # the millimetre file's registration is in metres too
    assert not (out / "broken.canonical.ply").exists()


def test_a_round_in_plain_python_gives_the_tables_of_the_flow(bootstrapped, tiny_workspace, tmp_path):
    """run_round (no Prefect, a thread pool as its map) and the round flow: the same round 1, to the bit."""
    from concurrent.futures import ThreadPoolExecutor

    from bliss_core.models import ModelCache
    from bliss_core.round import run_round

    ws = copy_workspace(tiny_workspace[0], tmp_path / "plain")
    with ThreadPoolExecutor(max_workers=2) as pool:
        row = run_round(ws, 1, TEST_CONFIG, map_fn=pool.map, models=ModelCache())
    assert row["round"] == 1 and (ws / "reports" / "round-001.md").is_file()
    assert_same_tables(read_tables(ws), _round(read_tables(bootstrapped[0]), 1))


def test_dask_runner_gives_the_same_tables_as_the_thread_pool(bootstrapped, tiny_workspace, tmp_path):
    from flows import bootstrap

    ws = copy_workspace(tiny_workspace[0], tmp_path / "dask")
    bootstrap(str(ws), rounds=1, config=dict(TEST_CONFIG, task_runner="dask"))
    # Dask runs the tasks in worker processes, whose BLAS and torch kernels may sum in another order:
    # values agree to round-off (seen: 1e-7 relative in an eval v2v), every decision and count exactly.
    assert_same_tables(read_tables(ws), _round(read_tables(bootstrapped[0]), 1), rtol=1e-5)


def test_bliss_demo_and_status(tiny_workspace, tmp_path, api_url):
    """`bliss demo` on an already synthesized collection (the tiny one, so synthesis is skipped), one round."""
    import json

    ws = copy_workspace(tiny_workspace[0], tmp_path / "demo")
    config = tmp_path / "config.json"
    config.write_text(json.dumps(TEST_CONFIG))
    env = dict(os.environ, PREFECT_API_URL=api_url)
    demo = subprocess.run([sys.executable, str(PROJECT / "bliss_cli.py"), "demo", "--preset", "tiny", "--seed", "7",
                           "--workspace", str(ws), "--rounds", "1", "--config", str(config), "--quiet"],
                          env=env, capture_output=True, text=True, timeout=400)
    assert demo.returncode == 0, demo.stdout[-3000:] + demo.stderr[-3000:]
    assert "results: tables in" in demo.stdout and "round-001.md" in demo.stdout
    status = subprocess.run([sys.executable, str(PROJECT / "bliss_cli.py"), "status", str(ws)],
                            capture_output=True, text=True, timeout=120)
    assert status.returncode == 0 and "threshold_mm" in status.stdout and "16 manual" in status.stdout
