"""`bliss serve` against a real local Prefect server: a team drops a batch into the inbox (good files, bad
ones, one still being written, one uploaded under a .part name) and finds it ingested, quarantined with
reasons, registered, and a round started once enough scans are new; then the round's flow run and its artifacts
in the UI users get (Prefect's V2 UI), in headless Chromium; then a clean stop."""

from __future__ import annotations

import os
import shutil
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import httpx
import numpy as np
import pandas as pd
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


V1_BANNER = "The V1 UI will be removed"
CARDS = """[...document.querySelectorAll('[data-testid=flow-run-artifacts-grid] a')].map(a => ({
    type: a.querySelector('[data-slot=card-header]').innerText.trim(), key: a.querySelector('h3').innerText.trim(),
    description: a.querySelector('hr ~ *')?.innerText.trim() ?? '', href: a.getAttribute('href')}))"""
TABLE = """(() => { const t = document.querySelector('[data-testid=table-display] table'); return t && {
    columns: [...t.querySelectorAll('thead th')].map(h => h.innerText.trim()),
    rows: [...t.querySelectorAll('tbody tr')].map(r => [...r.querySelectorAll('td')].map(d => d.innerText.trim()))};
})()"""


def _open_card(b: Browser, key: str, ui: str) -> None:
    """Click the artifact card `key` of the flow run's Artifacts tab; wait for the artifact's own page."""
    b.click(f"[...document.querySelectorAll('[data-testid=flow-run-artifacts-grid] a')]"
            f".find(a => a.querySelector('h3').innerText.trim() === '{key}')",
            until=f"location.pathname.startsWith('{ui}/artifacts/artifact/')")
    b.wait_for(f"document.querySelector('[data-slot=breadcrumb-link]')?.innerText.trim() === '{key}'")


def _back_to_artifacts(b: Browser) -> None:
    b.evaluate("history.back()")
    b.wait_for("document.querySelector('[data-testid=flow-run-artifacts-grid] a') !== null")


@pytest.mark.skipif(chromium_path() is None, reason="needs Debian's chromium (apt-get install chromium; ./run.sh test "
                                                     "installs it)")
def test_ui_shows_the_round_with_its_artifacts(round_one, ops_server, served, tmp_path):
    """The round in the UI a user gets (Prefect's V2 UI), reached the way users reach it: the server's address,
    then the link that every flow run logs ("View at <ui>/runs/flow-run/<id>", a V1 path that `bliss server`
    sends to V2). On the flow run's page: its name and state, the Artifacts tab with the round's four cards;
    each artifact's own page with its content: the rounds and figures tables (cell by cell against the Parquet
    tables), the markdown summary with its histograms, the progress at 100 %."""
    settings = httpx.get(f"{ops_server.url}/ui-settings", timeout=30).json()
    assert settings["default_ui"] == "v2", settings
    ui = settings["v2_base_url"].rstrip("/")  # "/v2" in Prefect 3.9
    rounds = tables.read_table(served.ws / "tables" / "rounds.parquet", tables.ROUNDS)
    row = SimpleNamespace(**next(r for r in rounds.to_dict("records") if r["round"] == 1))  # each column's type
    seen = []
    with Browser(free_port()) as b:
        b.goto(ops_server.url)  # what a user types: the default UI, V2
        b.wait_for(f"location.pathname.startsWith('{ui}/') && "
                   "[...document.querySelectorAll('a')].some(a => a.innerText.trim() === 'Runs')")
        seen.append(b.text())
        b.goto(f"{ops_server.url}/runs/flow-run/{round_one}")  # Prefect's link to the run: V1's path
        b.wait_for(f"location.pathname === '{ui}/runs/flow-run/{round_one}'")
        name = b.wait_for("document.querySelector('[data-slot=breadcrumb-page]')?.innerText.trim()")
        state = b.evaluate("document.querySelector('nav[aria-label=breadcrumb]').parentElement"
                           ".querySelector('[data-slot=badge]').innerText.trim()")
        assert (name, state) == ("round-1", "Completed")
        b.click("[...document.querySelectorAll('[role=tab]')].find(t => t.innerText.trim() === 'Artifacts')",
                until="new URLSearchParams(location.search).get('tab') === 'Artifacts'")
        # the cards render one by one: wait for one card per artifact of the run (as the API counts them), each
        # with its description, the progress at 100 %
        done = f"round 1: scans registered: {ROUND_AT} of {ROUND_AT}"
        with ops_server.client() as api:
            n_artifacts = len(api.post("/artifacts/filter", json=dict(artifacts=dict(
                flow_run_id=dict(any_=[round_one])))).json())
        cards = b.wait_for(f"(() => {{ const c = {CARDS}; return c.length === {n_artifacts} && "
                           f"c.every(x => x.description) && c.some(x => x.description === '{done}') && c; }})()")
        time.sleep(1.0)  # let the cards finish rendering, for the screenshot
        shot = b.screenshot(tmp_path / "ui-round.png")
        seen.append(b.text())
        assert sorted((c["type"], c["key"]) for c in cards) == [
            ("MARKDOWN", f"{NAME}-round-1-summary"), ("PROGRESS", f"{NAME}-round-1-progress"),
            ("TABLE", f"{NAME}-round-1-figures"), ("TABLE", f"{NAME}-rounds")], cards
        assert all(c["href"].startswith(f"{ui}/artifacts/artifact/") for c in cards), cards
        described = {c["key"]: c["description"] for c in cards}
        assert described[f"{NAME}-round-1-summary"] == f"BLiSS round 1 of {served.ws}", described
        assert described[f"{NAME}-round-1-figures"] == f"BLiSS round 1 of {served.ws}: figures", described

        # the rounds table: every column of the Parquet table, the headline v2v among them, and round 1's row
        _open_card(b, f"{NAME}-rounds", ui)
        table = b.wait_for(TABLE)
        seen.append(b.text())
        assert table["columns"] == list(tables.ROUNDS.names) and "v2v_centred_cm" in table["columns"], table
        assert len(table["rows"]) == 1, table
        cells = dict(zip(table["columns"], table["rows"][0]))
        assert cells["round"] == "1" and int(cells["n_pending"]) == ROUND_AT == row.n_pending
        assert int(cells["n_pca"]) == row.n_pca and int(cells["n_accepted"]) == row.n_accepted
        assert float(cells["threshold_mm"]) == row.threshold_mm  # the shortest repr, in Python and JavaScript
        assert cells["v2v_centred_cm"] == "" and pd.isna(row.v2v_centred_cm)  # this round has no evaluation
        _back_to_artifacts(b)

        # the figures table: the threshold and the accepted count, on its first page
        _open_card(b, f"{NAME}-round-1-figures", ui)
        figures = b.wait_for(TABLE)
        assert figures["columns"] == ["figure", "value"], figures
        values = dict(map(tuple, figures["rows"]))
        assert float(values["acceptance threshold (mm)"]) == row.threshold_mm, values
        assert int(values["scans accepted into R_PCA"]) == row.n_accepted, values
        _back_to_artifacts(b)

        # the summary: the markdown rendered, its histograms drawn
        _open_card(b, f"{NAME}-round-1-summary", ui)
        summary = b.wait_for("document.querySelector('[data-testid=markdown-display]')?.innerText")
        assert "BLiSS round 1" in summary and "threshold" in summary, summary[:2000]
        assert f"{row.n_accepted} of {ROUND_AT} pending scans accepted" in summary, summary[:2000]
        b.wait_for("[...document.querySelectorAll('[data-testid=markdown-display] img')].some(i => "
                   "i.src.startsWith('data:image/png') && i.complete && i.naturalWidth > 0)")
        shot_summary = b.screenshot(tmp_path / "ui-round-summary.png")
        seen.append(b.text())
        _back_to_artifacts(b)

        # the progress: 100 %
        _open_card(b, f"{NAME}-round-1-progress", ui)
        progress = b.wait_for("document.querySelector('[data-testid=progress-display]')?.innerText.trim()")
        assert progress == "Progress: 100%", progress
        seen.append(b.text())
    assert not [t for t in seen if V1_BANNER in t]  # no page was V1's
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
