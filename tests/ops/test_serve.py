"""`bliss serve` against a real local Prefect server: a team drops a batch into the inbox (good files, bad
ones, one still being written, one uploaded under a .part name) and finds it ingested, quarantined with
reasons, registered, and a round started once enough scans are new; then the round's flow run in the UI,
in headless Chromium; then a clean stop."""

from __future__ import annotations

import os
import shutil
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from bliss_core import tables
from bliss_core.plan import plan_round
from bliss_core.round_store import RoundPaths, load_candidate, read_json
from bliss_core.workspace import Workspace, workspace_lock
from tests.conftest import PROJECT
from tests.ops.browser import Browser, chromium_path
from tests.ops.conftest import BLISS, free_port, stop_process, wait_until
from tests.ops.scans import crude_body, ply_bytes, scan_points, variant, xyz_bytes

SETTLE_S, INTERVAL_S = 2.0, 5.0
ROUND_AT = 10  # the tiny preset has 6 pending scans; batch one brings 4 more good ones
NAME = "team-scans"
REPORT_PNG = PROJECT / "data" / "reports" / "ui-round.png"


@dataclass
class Served:
    ws: Path
    proc: subprocess.Popen
    log: Path

    def scans(self):
        return tables.read_table(self.ws / "tables" / "scans.parquet", tables.SCANS)

    def recorded(self, *names: str) -> bool:
        return set(names) <= set(self.scans()["source_name"])


@pytest.fixture(scope="module")
def served(ops_server, tiny_workspace, tmp_path_factory, ops_config_file):
    ws = tmp_path_factory.mktemp("served") / NAME
    shutil.copytree(tiny_workspace[0], ws)
    log = ws.parent / "serve.log"
    proc = subprocess.Popen(
        [*BLISS, "serve", str(ws), "--interval", str(INTERVAL_S), "--settle", str(SETTLE_S), "--round-at",
         str(ROUND_AT), "--round-cron", "none", "--config", str(ops_config_file)],
        env=ops_server.client_env(PREFECT_RUNNER_POLL_FREQUENCY=2),  # scheduled runs start within 2 s
        cwd=PROJECT, stdout=open(log, "w"), stderr=subprocess.STDOUT)

    def deployed():
        assert proc.poll() is None, f"bliss serve exited: {log.read_text()[-3000:]}"
        with ops_server.client() as c:
            return all(c.get(f"/deployments/name/{d}/{NAME}").status_code == 200 for d in ("ingest", "next-round"))

    wait_until(deployed, 120, "the deployments of bliss serve")
    yield Served(ws, proc, log)
    stop_process(proc)


@pytest.fixture(scope="module")
def batch_one(served, ops_server):
    """Drops batch one and drives its two slow uploads; returns what was seen on the way."""
    ws, inbox = served.ws, served.ws / "inbox"
    scans = served.scans()
    bodies = sorted(scans.loc[scans.split == "unregistered", "scan_id"])[:4]
    points = [variant(scan_points(ws, s), seed=i) for i, s in enumerate(bodies)]
    existing = next((ws / "scans").glob(f"{bodies[0]}.*"))
    growing = ply_bytes(points[2])
    (inbox / "good-a.ply").write_bytes(ply_bytes(points[0]))
    (inbox / "good-b.xyz").write_bytes(xyz_bytes(points[1], scale=1000.0))  # millimetres, as text
    (inbox / "junk.ply").write_bytes(b"this is not a scan\n")
    (inbox / "few.xyz").write_bytes(xyz_bytes(points[0][:50]))
    shutil.copyfile(existing, inbox / "copy-of-existing.ply")
    part = inbox / "upload.ply.part"  # an uploader that renames its file when it is complete
    part.write_bytes(ply_bytes(points[3]))
    os.utime(part, (time.time() - 3600,) * 2)  # long quiet: only its name keeps it waiting
    written = len(growing) * 2 // 5
    (inbox / "growing.ply").write_bytes(growing[:written])  # a file written in place, slowly

    def append(n=400):
        nonlocal written
        n = min(n, len(growing) - 1 - written)  # never the last byte, until we say so
        with open(inbox / "growing.ply", "ab") as f:
            f.write(growing[written:written + n])
        written += n

    others = ("good-a.ply", "good-b.xyz", "junk.ply", "few.xyz", "copy-of-existing.ply")
    wait_until(lambda: served.recorded(*others), 120, "the complete files of batch one", on_wait=append)
    n_done = len(_ingest_runs(ops_server, "COMPLETED"))
    wait_until(lambda: len(_ingest_runs(ops_server, "COMPLETED")) >= n_done + 2, 60,
               "two more ingest runs while the file is still being written", on_wait=append)
    seen = dict(growing_waited=(inbox / "growing.ply").is_file() and not served.recorded("growing.ply"),
                part_waited=part.is_file() and not served.recorded("upload.ply.part", "upload.ply"))
    with open(inbox / "growing.ply", "ab") as f:
        f.write(growing[written:])
    part.rename(inbox / "upload.ply")
    wait_until(lambda: served.recorded("growing.ply", "upload.ply"), 60, "the two slow uploads")
    return dict(seen, growing_points=len(points[2]), upload_points=len(points[3]), bodies=bodies)


@pytest.fixture(scope="module")
def round_one(batch_one, served, ops_server):
    """Waits for the round that batch one triggers; returns the id of its `round-1` flow run."""
    wait_until(lambda: (read_json(RoundPaths(served.ws / "rounds", 1).info) or {}).get("status") == "complete",
               600, "round 1, triggered by the ingest", interval=2.0)
    runs = wait_until(lambda: [r for r in ops_server.flow_runs(name=dict(any_=["round-1"]))
                               if r["state_type"] == "COMPLETED"], 60, "the round-1 flow run to be completed")
    return runs[0]["id"]


def _ingest_runs(server, state_type: str | None = None) -> list[dict]:
    runs = server.flow_runs(deployment_id=dict(any_=[_deployment_id(server, "ingest")]))
    return [r for r in runs if state_type is None or r["state_type"] == state_type]


def _deployment_id(server, flow: str) -> str:
    with server.client() as c:
        return c.get(f"/deployments/name/{flow}/{NAME}").json()["id"]


def test_served_ingest_takes_complete_files_and_quarantines_bad_ones(batch_one, served):
    assert batch_one["growing_waited"], "a file still being written was ingested"
    assert batch_one["part_waited"], "a .part upload was ingested before it was renamed"
    scans = served.scans().set_index("source_name")
    for name in ("good-a.ply", "good-b.xyz", "growing.ply", "upload.ply"):
        row = scans.loc[name]
        assert row.status == "ok" and row.split == "unregistered", (name, row.reason)
        assert (served.ws / row.path).is_file()
    assert scans.loc["good-b.xyz"].units == "mm"
    assert scans.loc["growing.ply"].n_points == batch_one["growing_points"]  # read once complete, whole
    assert scans.loc["upload.ply"].n_points == batch_one["upload_points"]
    expected = {"junk.ply": "unreadable", "few.xyz": "too_few_points", "copy-of-existing.ply": "duplicate"}
    for name, reason in expected.items():
        row = scans.loc[name]
        assert row.status == "quarantined" and row.reason == reason, (name, row.status, row.reason)
        stored = served.ws / row.path
        assert stored.is_file() and f"reason: {reason}" in Path(f"{stored}.reason.txt").read_text()
    assert list((served.ws / "inbox").iterdir()) == []


def test_enough_new_scans_trigger_one_round(round_one, served, ops_server):
    rounds = tables.read_table(served.ws / "tables" / "rounds.parquet", tables.ROUNDS)
    assert rounds["round"].tolist() == [1]
    assert int(rounds["n_pending"].iloc[0]) == ROUND_AT  # 6 of the preset + the 4 good files of batch one
    scores = tables.read_table(served.ws / "tables" / "scores.parquet", tables.SCORES)
    new_ids = set(served.scans().set_index("source_name").loc[["good-a.ply", "growing.ply"], "scan_id"])
    assert new_ids <= set(scores.scan_id)
    runs = ops_server.flow_runs(deployment_id=dict(any_=[_deployment_id(ops_server, "next-round")]))
    assert len(runs) == 1, [(r["name"], r["state_type"]) for r in runs]  # later ingests did not queue more


def test_new_scans_are_registered_with_the_latest_round(round_one, served, batch_one):
    inbox = served.ws / "inbox"
    points = variant(scan_points(served.ws, batch_one["bodies"][0]), seed=11)
    (inbox / "good-c.ply").write_bytes(ply_bytes(points))
    wait_until(lambda: served.recorded("good-c.ply"), 60, "batch two")
    scan_id = served.scans().set_index("source_name").loc["good-c.ply", "scan_id"]
    paths = RoundPaths(served.ws / "rounds", 1)
    version = read_json(paths.model)["model_version"]
    found = wait_until(lambda: load_candidate(paths.candidate(scan_id), dict(model_version=version)), 180,
                       "the registration of the new scan with round 1's model")
    meta, arrays = found
    assert np.isfinite(meta["fit_chamfer_mm"]) and arrays["verts"].shape[1] == 3
    ws = Workspace.open(served.ws)
    plan = plan_round(served.scans(), tables.read_table(ws.table_path("registrations"), tables.REGISTRATIONS), 2)
    assert scan_id in plan.pending  # pending for the next round
    time.sleep(2 * INTERVAL_S)  # more ingest runs: one new scan is below --round-at, so no round starts
    assert not RoundPaths(served.ws / "rounds", 2).info.exists()


def test_nothing_is_processed_twice(round_one, served, ops_server):
    scans = served.scans()
    ok = scans[scans.status == "ok"]
    assert ok.sha256.is_unique and scans.scan_id.is_unique  # a content is stored once, and so is an id
    dups = scans[scans.reason == "duplicate"]
    assert set(dups.sha256) <= set(ok.sha256) and len(dups) == 1  # its copy was quarantined, once
    assert scans.source_name.value_counts().max() == 1
    quarantined = sorted(p.name for p in (served.ws / "quarantine").iterdir() if not p.name.endswith(".reason.txt"))
    assert quarantined == ["copy-of-existing.ply", "few.xyz", "junk.ply"]
    states = {r["state_type"] for r in _ingest_runs(ops_server)}
    assert states <= {"COMPLETED", "CANCELLED", "SCHEDULED", "PENDING", "RUNNING"}, states  # none failed


@pytest.mark.skipif(chromium_path() is None, reason="needs Debian's chromium (apt-get install chromium; ./run.sh test "
                                                     "installs it)")
def test_ui_shows_the_round_with_its_artifacts(round_one, ops_server, tmp_path):
    with Browser(free_port()) as b:
        b.goto(f"{ops_server.url}/runs/flow-run/{round_one}")
        b.wait_for("document.getElementById('artifacts') !== null")
        b.evaluate("document.getElementById('artifacts').click()")
        # the cards render one by one: wait until the last of them (the progress at 100 %) is on the page
        done = f"scans registered: {ROUND_AT} of {ROUND_AT}"
        text = b.wait_for(f"document.body.innerText.includes('{NAME}-round-1-summary') && "
                          f"document.body.innerText.includes('{done}') && document.body.innerText")
        time.sleep(1.0)  # let the cards finish rendering
        shot = b.screenshot(tmp_path / "ui-round.png")
        for kind, key in (("TABLE", "round-1-figures"), ("MARKDOWN", "round-1-summary"),
                          ("PROGRESS", "round-1-progress")):
            assert f"{kind}\n{NAME}-{key}" in text, text[:3000]
        assert "round-1" in text and "Completed" in text
        assert done in text  # the progress artifact at 100 %
        # the summary artifact's own page: the markdown rendered, histograms included
        b.evaluate(f"[...document.querySelectorAll('a')].find(a => a.innerText.includes('{NAME}-round-1-summary'))"
                   ".click()")
        summary = b.wait_for("document.body.innerText.includes('threshold') && document.body.innerText")
        assert "BLiSS round 1" in summary and "accepted" in summary
        b.wait_for("[...document.images].some(i => i.src.startsWith('data:image/png') && i.naturalWidth > 0)")
        shot_summary = b.screenshot(tmp_path / "ui-round-summary.png")
    assert shot.stat().st_size > 20_000
    REPORT_PNG.parent.mkdir(parents=True, exist_ok=True)
    for src, name in ((shot, "ui-round.png"), (shot_summary, "ui-round-summary.png")):
        shutil.copyfile(src, REPORT_PNG.parent / name)
        shutil.copyfile(src, Path("/tmp") / name)


def test_two_ingests_cannot_run_at_once(ops_server, tmp_path):
    """`bliss inbox` (the ingest flow once) refuses to run while another ingest holds the workspace, and
    leaves the inbox alone; once the lock is free it ingests."""
    ws = Workspace.create(tmp_path / "locked")
    body = crude_body(0)
    (ws.inbox_dir / "body.xyz").write_bytes(xyz_bytes(body))
    os.utime(ws.inbox_dir / "body.xyz", (time.time() - 60,) * 2)
    inbox = [*BLISS, "inbox", str(ws.root), "--settle", "1"]
    with workspace_lock(ws, "ingest-flow"):
        run = subprocess.run(inbox, env=ops_server.client_env(), cwd=PROJECT, capture_output=True, text=True,
                             timeout=300)
    assert run.returncode == 2, run.stdout[-2000:] + run.stderr[-2000:]
    assert "another ingest-flow is running on workspace" in run.stderr
    assert (ws.inbox_dir / "body.xyz").is_file() and not ws.table_path("scans").exists()
    run = subprocess.run(inbox, env=ops_server.client_env(), cwd=PROJECT, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    assert "1 scan(s) ingested, 0 quarantined" in run.stdout
    assert tables.read_table(ws.table_path("scans"), tables.SCANS).scan_id.tolist() == ["body"]


def test_sigterm_stops_serving_cleanly(served, ops_server, round_one):
    started = time.monotonic()
    assert stop_process(served.proc) == 0, served.log.read_text()[-3000:]
    assert time.monotonic() - started < 60
    assert "stopped serving; schedules paused" in served.log.read_text()
    with ops_server.client() as c:
        for flow in ("ingest", "next-round"):
            assert c.get(f"/deployments/name/{flow}/{NAME}").json()["paused"] is True, flow
