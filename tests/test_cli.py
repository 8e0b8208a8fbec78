"""The `bliss` command as a user runs it (a real subprocess, real files)."""

import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest
import trimesh

from tests.conftest import PROJECT

BLISS = [sys.executable, str(PROJECT / "bliss_cli.py")]


def _body(rng, n=6000):
    """(n, 3) points of a crude person 1.7 m tall (z up, metres): two legs, a torso, a head."""
    parts = [((-0.1, 0, 0.4), (0.06, 0.06, 0.4)), ((0.1, 0, 0.4), (0.06, 0.06, 0.4)),
             ((0, 0, 1.12), (0.2, 0.12, 0.33)), ((0, 0, 1.58), (0.08, 0.1, 0.12))]
    out = [rng.uniform(-1, 1, (n // 4, 3)) * half + centre for centre, half in parts]
    return np.concatenate(out)


def run(*args, check=True, env_columns=None):
    env = None if env_columns is None else {**os.environ, "COLUMNS": str(env_columns)}
    return subprocess.run([*BLISS, *map(str, args)], capture_output=True, text=True, check=check, env=env)


COMMANDS = ("template", "init", "synth", "ingest", "scans", "check", "bootstrap", "run", "register", "evaluate",
            "demo", "status", "benchmark", "inbox", "serve", "server")


def _command_lines(help_text: str) -> dict[str, str]:
    """{command: its one-line help} from the COMMAND list of `bliss --help`."""
    lines = {}
    for line in help_text.splitlines():
        words = line.split(maxsplit=1)
        if line.startswith("    ") and not line.startswith("     ") and words:
            lines[words[0]] = words[1] if len(words) > 1 else ""
    return lines


def test_help_lists_every_command_by_name_with_one_line_each():
    listed = _command_lines(run("--help", env_columns=80).stdout)
    assert sorted(listed) == sorted(COMMANDS)
    assert all(listed[c] for c in COMMANDS), listed  # the help on the command's own line


def test_each_command_has_its_own_help():
    from bliss_cli import build_parser

    parser = build_parser()
    for command in COMMANDS:
        args = ["template", "build"] if command == "template" else [command]
        try:
            parser.parse_args([*args, "--help"])
        except SystemExit as exc:
            assert exc.code == 0, command
    assert "--preset" in run("synth", "--help").stdout
    assert "from_anny" in run("template", "export", "--help").stdout
    assert "--deformer" in run("bootstrap", "--help").stdout


def test_template_export_keeps_vertex_order(template, tmp_path):
    out = run("template", "export", tmp_path).stdout
    assert "from_anny" in out
    mesh = trimesh.load(tmp_path / "anny-7k.ply", process=False)
    np.testing.assert_allclose(mesh.vertices, template.verts, atol=1e-6)
    np.testing.assert_array_equal(mesh.faces, template.faces)
    with np.load(tmp_path / "anny-7k.npz") as z:
        assert tuple(z["from_anny_shape"]) == (template.n_verts, 13718)


def test_ingest_accepts_good_files_and_quarantines_bad_ones_with_reasons(tmp_path):
    ws = tmp_path / "ws"
    run("init", ws)
    rng = np.random.default_rng(0)
    body = _body(rng)  # 1.7 m tall
    np.savetxt(tmp_path / "good.xyz", body * 1000)  # millimetres
    (tmp_path / "broken.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 99\n")
    result = run("ingest", ws, tmp_path / "good.xyz", tmp_path / "broken.ply", check=False)
    assert result.returncode == 3  # some files were quarantined
    assert "ok" in result.stdout and "unreadable" in result.stdout
    assert (ws / "scans" / "good.xyz").exists()
    assert (ws / "quarantine" / "broken.ply").exists() and (ws / "quarantine" / "broken.ply.reason.txt").exists()
    summary = run("scans", ws).stdout
    assert "quarantined" in summary and "broken.ply" in summary


def test_errors_are_reported_without_a_traceback(tmp_path):
    result = run("scans", tmp_path / "not-a-workspace", check=False)
    assert result.returncode == 2
    assert "bliss: error:" in result.stderr and "Traceback" not in result.stderr


def _body_xyz(path, seed=0):
    np.savetxt(path, _body(np.random.default_rng(seed)))
    return path


def _unprivileged() -> list[str]:
    """argv prefix running a command as a user who cannot read this process's 0600 files (root reads
    everything: it drops to `nobody`)."""
    if os.geteuid() != 0:
        return []
    if not shutil.which("setpriv"):
        pytest.skip("running as root without setpriv: cannot make a file unreadable")
    return ["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups"]


@pytest.fixture
def shared_dir():
    """A world-writable folder outside pytest's private tmp tree (an unprivileged process can use it)."""
    d = Path(tempfile.mkdtemp(prefix="bliss-perm-"))
    d.chmod(0o777)
    yield d
    shutil.rmtree(d, ignore_errors=True)


def test_an_unreadable_scan_is_skipped_and_the_batch_goes_on(shared_dir):
    """Issue 16, item 2: a scan the process may not read is skipped with its reason; the rest is ingested."""
    prefix = _unprivileged()
    ws, src = shared_dir / "ws", shared_dir / "src"
    src.mkdir()
    src.chmod(0o777)
    subprocess.run([*prefix, *BLISS, "init", str(ws)], check=True, capture_output=True)
    first, second = _body_xyz(src / "first.xyz", 1), _body_xyz(src / "second.xyz", 2)
    secret = _body_xyz(src / "secret.xyz", 3)
    for p in (first, second):
        p.chmod(0o666)
    secret.chmod(0o600 if prefix else 0o000)
    result = subprocess.run([*prefix, *BLISS, "ingest", str(ws), first, secret, second], capture_output=True,
                            text=True)
    assert "Traceback" not in result.stderr, result.stderr
    assert result.returncode == 3  # something was not taken in
    assert sorted(p.name for p in (ws / "scans").iterdir()) == ["first.xyz", "second.xyz"]
    line = next(s for s in result.stdout.splitlines() if "secret.xyz" in s)
    assert line.startswith("skipped") and "[unreadable]" in line and "permission" in line.lower()
    assert secret.exists()  # left where it was, for the user to fix

    # the inbox flow's ingest task: the same file in the inbox is left there, the others are ingested
    inbox = ws / "inbox"
    shutil.move(secret, inbox / "secret.xyz")
    _body_xyz(inbox / "third.xyz", 4).chmod(0o666)
    home = shared_dir / "prefect-home"
    home.mkdir()
    home.chmod(0o777)
    code = ("import json, sys; from tasks.ingest import ingest_inbox_files; "
            "r = ingest_inbox_files.fn(sys.argv[1], 0); print(json.dumps([(x['source'], x['status'], x['reason']) "
            "for x in r['records']]))")
    result = subprocess.run([*prefix, sys.executable, "-c", code, str(ws)], capture_output=True, text=True,
                            env={**os.environ, "PREFECT_HOME": str(home), "PYTHONPATH": str(PROJECT)}, cwd=PROJECT)
    assert result.returncode == 0, result.stderr
    got = {Path(s).name: (status, reason) for s, status, reason in json.loads(result.stdout.splitlines()[-1])}
    assert got == {"secret.xyz": ("skipped", "unreadable"), "third.xyz": ("ok", "")}
    assert (inbox / "secret.xyz").exists() and (ws / "scans" / "third.xyz").exists()


def test_ingest_takes_flags_before_the_files(tmp_path):
    """Issue 16, item 8: `bliss ingest WS --copy FILE` (flags before the files) works like `WS FILE --copy`."""
    ws = tmp_path / "ws"
    run("init", ws)
    src = _body_xyz(tmp_path / "one.xyz")
    result = run("ingest", ws, "--copy", src, "--units", "m", check=False)
    assert result.returncode == 0, result.stderr
    assert src.exists() and (ws / "scans" / "one.xyz").exists()
