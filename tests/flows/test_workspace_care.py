"""Issue 16 on a bootstrapped tiny workspace: `bliss check` (item 1), one round-running process per workspace
(item 5), the rounds' seconds over a resume (item 9, in test_bootstrap's killed-round test)."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from bliss_core import tables
from bliss_core.tables import REGISTER_OUTPUT
from tests.conftest import PROJECT
from tests.flows.conftest import TEST_CONFIG, assert_same_tables, copy_workspace, read_tables

pytestmark = pytest.mark.usefixtures("prefect_harness")
BLISS = [sys.executable, str(PROJECT / "bliss_cli.py")]
NAMES = ("scans", "scores", "registrations", "candidates", "rounds", "evaluations")


def bliss(*args, env=None):
    return subprocess.run([*BLISS, *map(str, args)], capture_output=True, text=True, env=env)


def _scans(ws):
    return tables.read_table(ws / "tables" / "scans.parquet", "scans").sort_values("scan_id").reset_index(drop=True)


def _scored(tabs):
    """The tables without the score rows of scans whose registration failed (nothing on disk recomputes them)."""
    out = dict(tabs)
    out["scores"] = tabs["scores"][np.isfinite(tabs["scores"]["chamfer_mm"])].reset_index(drop=True)
    return out


def test_check_repairs_every_damaged_table_from_the_files(bootstrapped, tmp_path):
    ws = copy_workspace(bootstrapped[0], tmp_path / "ws")
    healthy = bliss("check", ws)
    assert healthy.returncode == 0, healthy.stdout + healthy.stderr
    assert "all tables ok" in healthy.stdout
    assert (ws / "rounds" / "002" / "registrations.parquet").is_file()  # the round's snapshot
    before, scans_before = read_tables(ws), _scans(ws)

    for name in NAMES:  # every table damaged at once
        (ws / "tables" / f"{name}.parquet").write_bytes(b"PAR1 this is not a parquet file any more")
    found = bliss("check", ws)
    assert found.returncode == 3 and "Traceback" not in found.stderr
    for name in NAMES:
        assert f"{name}" in found.stdout and "damaged" in found.stdout
    assert "cannot be recomputed" in found.stdout and "--repair" in found.stdout

    repaired = bliss("check", ws, "--repair")
    assert repaired.returncode == 0, repaired.stdout + repaired.stderr
    assert "LOST" not in repaired.stdout and "bliss evaluate" in repaired.stdout
    assert len(list((ws / "tables").glob("*.parquet.damaged-*"))) == len(NAMES)  # kept aside, never deleted
    after = read_tables(ws, ("scores", "registrations", "candidates", "rounds"))
    assert_same_tables(after, _scored({k: before[k] for k in after}), rtol=1e-6)
    assert _scans(ws).equals(scans_before)
    assert bliss("check", ws).returncode == 0  # healthy again


def test_check_reports_what_it_cannot_bring_back(bootstrapped, tmp_path):
    """No snapshots (a workspace made before they existed) and one manual registration without its source."""
    ws = copy_workspace(bootstrapped[0], tmp_path / "ws")
    before = read_tables(ws, ("registrations",))
    for snap in ws.glob("rounds/*/registrations.parquet"):
        snap.unlink()
    manual = sorted(before["registrations"].scan_id[before["registrations"].source == "manual"])
    (ws / "truth" / f"{manual[0]}.npz").unlink()
    (ws / "tables" / "registrations.parquet").write_bytes(b"garbage")

    result = bliss("check", ws, "--repair")
    assert result.returncode == 3
    lost = [line for line in result.stdout.splitlines() if "LOST" in line]
    assert len(lost) == 1 and manual[0] in lost[0] and "manual registration" in lost[0]
    regs = read_tables(ws, ("registrations",))["registrations"]
    expected = before["registrations"][before["registrations"].scan_id != manual[0]].reset_index(drop=True)
    assert_same_tables({"registrations": regs}, {"registrations": expected}, rtol=1e-6)  # the rest came back


def test_a_second_round_process_on_a_workspace_is_refused_at_once(tiny_workspace, tmp_path, api_url):
    import json

    ws = copy_workspace(tiny_workspace[0], tmp_path / "ws")
    config = tmp_path / "config.json"
    config.write_text(json.dumps(TEST_CONFIG))
    env = dict(os.environ, PREFECT_API_URL=api_url)
    log = open(tmp_path / "first.log", "w")
    first = subprocess.Popen([*BLISS, "bootstrap", str(ws), "--rounds", "1", "--config", str(config)], env=env,
                             stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    lock = ws / ".round.lock"
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and first.poll() is None:
            if lock.is_file() and f"pid {first.pid}" in lock.read_text():
                break
            time.sleep(0.1)
        assert first.poll() is None, (tmp_path / "first.log").read_text()
        t = time.monotonic()
        second = bliss("bootstrap", ws, "--rounds", "1", "--config", config, env=env)
        assert time.monotonic() - t < 60  # refused at once, not after a round
        assert second.returncode == 2 and "Traceback" not in second.stderr
        assert "another round is running" in second.stderr and f"pid {first.pid}" in second.stderr
        assert "bliss bootstrap" in second.stderr
        assert first.poll() is None  # the first one goes on
    finally:
        os.killpg(first.pid, signal.SIGKILL)
        first.wait()


def _cone(n=20000, seed=0):
    """A cone 1.7 m tall on a 0.35 m radius base: narrow top, wide bottom, like a person to the ingest check,
    nothing like one to the fit."""
    rng = np.random.default_rng(seed)
    z = 1.7 * (1 - np.sqrt(rng.random(n)))  # uniform on the surface
    a = rng.uniform(0, 2 * np.pi, n)
    r = 0.35 * (1 - z / 1.7)
    return np.stack([r * np.cos(a), r * np.sin(a), z], axis=1)


def test_register_refuses_non_bodies_flags_failed_fits_and_explains_errors(bootstrapped, tmp_path, api_url):
    """Issue 16, items 4 and 8 at `bliss register`."""
    from tests.ops.scans import ply_bytes, scan_points, variant

    ws = copy_workspace(bootstrapped[0], tmp_path / "ws")
    env = dict(os.environ, PREFECT_API_URL=api_url)
    person = variant(scan_points(ws, "scan-00020"), seed=1)
    upside = person.copy()
    upside[:, 2], upside[:, 1] = upside[:, 2].max() - upside[:, 2], -upside[:, 1]
    rng = np.random.default_rng(0)
    sphere = rng.normal(size=(20000, 3))
    sphere = sphere / np.linalg.norm(sphere, axis=1, keepdims=True) * 0.85 + [0, 0, 0.85]
    files = {}
    for name, pts in dict(person=person, upside=upside, sphere=sphere, cone=_cone()).items():
        files[name] = tmp_path / f"{name}.ply"
        files[name].write_bytes(ply_bytes(pts))
    out = tmp_path / "out"
    result = bliss("register", ws, *files.values(), "--out", out, env=env)
    assert result.returncode == 3 and "Traceback" not in result.stderr, result.stderr[-3000:]
    assert "nanobind" not in result.stderr and "leaked" not in result.stderr  # item 10: the Poisson solver released
    rows = tables.read_table(out / "registrations.parquet", REGISTER_OUTPUT).set_index("stem")
    assert rows.loc["person", "status"] == "ok"
    assert tuple(rows.loc["upside", ["status", "reason"]]) == ("failed", "upside_down")
    assert tuple(rows.loc["sphere", ["status", "reason"]]) == ("failed", "not_a_body")
    assert tuple(rows.loc["cone", ["status", "reason"]]) == ("fit_failed", "fit_failed")
    assert "registered 1 of 4" in result.stdout and "the fit of 1 failed" in result.stdout
    assert "2 could not be registered" in result.stdout

    # --out naming a file
    afile = tmp_path / "afile.txt"
    afile.write_text("x")
    result = bliss("register", ws, files["person"], "--out", afile, env=env)
    assert result.returncode == 2 and "Traceback" not in result.stderr and "is a file" in result.stderr

    # a round's deformation model missing: a message naming bliss commands, not Python functions
    (ws / "rounds" / "002" / "njf.safetensors").unlink()
    result = bliss("register", ws, files["person"], "--out", tmp_path / "out2", env=env)
    assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr[-3000:]
    assert "njf.safetensors" in result.stderr and "--round" in result.stderr and "train_njf" not in result.stderr
