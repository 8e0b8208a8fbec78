"""The `bliss` command as a user runs it (a real subprocess, real files)."""

import os
import subprocess
import sys

import numpy as np
import trimesh

from tests.conftest import PROJECT

BLISS = [sys.executable, str(PROJECT / "bliss_cli.py")]


def run(*args, check=True, env_columns=None):
    env = None if env_columns is None else {**os.environ, "COLUMNS": str(env_columns)}
    return subprocess.run([*BLISS, *map(str, args)], capture_output=True, text=True, check=check, env=env)


COMMANDS = ("template", "init", "synth", "ingest", "scans", "bootstrap", "run", "register", "evaluate", "demo",
            "status", "benchmark", "inbox", "serve", "server")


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
    body = rng.uniform(-1, 1, (5000, 3)) * [0.2, 0.12, 0.85] + [0, 0, 0.85]  # a 1.7 m box of points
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
