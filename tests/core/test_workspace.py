"""Workspace folder contract, scan ids and ingest."""

import errno
import hashlib
import json
import os
import re
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import pytest

from bliss_core import ingest, tables, workspace
from bliss_core.errors import ConfigError, ScanError, WorkspaceError
from bliss_core.ingest import ingest_files, sanitize_name
from bliss_core.scan_io import read_scan, write_point_cloud_ply
from bliss_core.workspace import Workspace, load_scan

NOW = datetime(2024, 5, 1, 9, 0, tzinfo=timezone.utc)
SAFE = re.compile(r"[A-Za-z0-9_-]{1,64}")


def body_points(n=3000, seed=0, height=1.7):
    """(n, 3) points on a stack of ellipsoids `height` tall (z up, floor at 0); seed varies it."""
    rng = np.random.default_rng(seed)
    centres = np.array([[-0.1, 0, 0.42], [0.1, 0, 0.42], [0, 0, 1.12], [0, 0, 1.58]]) / 1.7
    radii = np.array([[0.07, 0.07, 0.42], [0.07, 0.07, 0.42], [0.18, 0.12, 0.34], [0.09, 0.1, 0.12]]) / 1.7
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    part = np.arange(n) % 4
    return (d * radii[part] + centres[part]) * height


def digest(path):
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


@pytest.fixture
def ws(tmp_path):
    return Workspace.create(tmp_path / "ws")


@pytest.fixture
def inbox(ws):
    """Good and bad files in the inbox: name -> expected (status, reason)."""
    d = ws.inbox_dir
    write_point_cloud_ply(d / "alice.ply", body_points(seed=1))
    write_point_cloud_ply(d / "Bob Smith.PLY", body_points(seed=2) * 1000)  # millimetres
    (d / "broken.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 9000\n")
    (d / "empty.xyz").write_bytes(b"")
    write_point_cloud_ply(d / "few.ply", body_points(500))
    write_point_cloud_ply(d / "giant.ply", body_points(seed=3, height=10.0))
    (d / "notes.docx").write_bytes(b"PK\x03\x04 not a scan")
    nan = body_points(seed=4)
    nan[10] = np.nan
    write_point_cloud_ply(d / "nan.ply", nan)
    return {
        "alice.ply": ("ok", ""),
        "Bob Smith.PLY": ("ok", ""),
        "broken.ply": ("quarantined", "unreadable"),
        "empty.xyz": ("quarantined", "empty"),
        "few.ply": ("quarantined", "too_few_points"),
        "giant.ply": ("quarantined", "implausible_size"),
        "notes.docx": ("quarantined", "unreadable"),
        "nan.ply": ("quarantined", "non_finite"),
    }


# ---------------------------------------------------------------- folder contract


def test_create_is_idempotent_and_open_finds_it(tmp_path):
    ws = Workspace.create(tmp_path / "w")
    marker = json.loads((ws.root / "workspace.json").read_text())
    assert marker["version"] == workspace.FORMAT_VERSION and marker["format"] == "bliss-workspace"
    (ws.scans_dir / "keep.ply").write_bytes(b"x")
    created = (ws.root / "workspace.json").read_bytes()
    Workspace.create(ws.root)
    assert (ws.root / "workspace.json").read_bytes() == created and (ws.scans_dir / "keep.ply").exists()
    for d in ws.dirs:
        assert d.is_dir() and d.parent == ws.root
    assert Workspace.open(ws.root) == ws
    assert ws.table_path("scans") == ws.tables_dir / "scans.parquet"


def test_open_refuses_a_plain_folder_and_says_what_to_do(tmp_path):
    with pytest.raises(WorkspaceError, match="not a BLiSS workspace.*bliss synth"):
        Workspace.open(tmp_path)


def test_open_refuses_a_newer_or_corrupt_marker(tmp_path):
    ws = Workspace.create(tmp_path / "w")
    (ws.root / "workspace.json").write_text(json.dumps({"format": "bliss-workspace", "version": 99}))
    with pytest.raises(WorkspaceError, match="upgrade bliss"):
        Workspace.open(ws.root)
    (ws.root / "workspace.json").write_text("{not json")
    with pytest.raises(WorkspaceError, match="unreadable"):
        Workspace.open(ws.root)
    (tmp_path / "file").write_text("x")
    with pytest.raises(WorkspaceError, match="is a file"):
        Workspace.create(tmp_path / "file")


def test_open_restores_missing_folders(tmp_path):
    ws = Workspace.create(tmp_path / "w")
    ws.inbox_dir.rmdir()
    Workspace.open(ws.root)
    assert ws.inbox_dir.is_dir()


@pytest.mark.parametrize("name", ["../x", "a/b", "", "Scans", "x.y"])
def test_table_path_rejects_non_identifiers(ws, name):
    with pytest.raises(ConfigError, match="table name"):
        ws.table_path(name)


# ---------------------------------------------------------------- ids


@pytest.mark.parametrize(
    "name, expected",
    [
        ("../../etc/passwd", "etc_passwd"),
        ("a b/c", "a_b_c"),
        ("", "scan"),
        ("..", "scan"),
        ("ÿ", "y"),
        ("Zoë-01_b", "Zoe-01_b"),
        ("CSR0001A", "CSR0001A"),
        ("/abs/path.ply", "abs_path_ply"),
        ("-rf", "rf"),
        ("con", "scan_con"),
        ("日本", "scan"),
        ("C:\\Users\\x", "C_Users_x"),
    ],
)
def test_sanitize_name(name, expected):
    assert sanitize_name(name) == expected


def test_sanitize_name_bounds_length_and_keeps_long_names_distinct():
    a, b = "x" * 300 + "a", "x" * 300 + "b"
    assert len(sanitize_name(a)) <= 64 and SAFE.fullmatch(sanitize_name(a))
    assert sanitize_name(a) != sanitize_name(b)
    for hostile in ["../" * 50, "\x00\n\t", "a" * 10_000, ". .", "\ud800bad"]:
        out = sanitize_name(hostile)
        assert SAFE.fullmatch(out), hostile
        assert (Path("/ws") / out).parent == Path("/ws")


# ---------------------------------------------------------------- ingest


def test_ingest_sorts_every_file_and_deletes_nothing(ws, inbox):
    before = {digest(p) for p in ws.inbox_dir.iterdir()}
    records = ingest_files(ws, workspace.inbox_files(ws), now=NOW)
    by_source = {Path(r["source"]).name: r for r in records}
    assert {k: (r["status"], r["reason"]) for k, r in by_source.items()} == inbox
    for name, r in by_source.items():
        assert name in r["message"] or r["status"] == "ok"  # rejection messages name the file
        stored = ws.root / r["path"]
        assert stored.is_file() and digest(stored) == r["sha256"]
        if r["status"] == "quarantined":
            assert stored.parent == ws.quarantine_dir
            reason = Path(f"{stored}.reason.txt").read_text()
            assert f"reason: {r['reason']}" in reason and name in reason
        else:
            assert stored.parent == ws.scans_dir
    assert not any(ws.inbox_dir.iterdir())
    after = {digest(p) for d in (ws.scans_dir, ws.quarantine_dir) for p in d.iterdir()
             if not p.name.endswith(".reason.txt")}
    assert after == before  # every byte accounted for

    df = tables.read_table(ws.table_path("scans"), "scans").set_index("scan_id")
    assert len(df) == len(inbox)
    assert df.loc["Bob_Smith", "units"] == "mm" and df.loc["Bob_Smith", "path"] == "scans/Bob_Smith.ply"
    assert df.loc["Bob_Smith", "source_name"] == "Bob Smith.PLY"
    assert df.loc["alice", "n_points"] == 3000 and df.loc["alice", "up_axis"] == "z"
    assert (df["split"] == "unregistered").all() and (df["ingested_at"] == NOW).all()
    assert df.loc["few", "status"] == "quarantined" and df.loc["few", "reason"] == "too_few_points"
    assert df.loc["notes", "path"] == "quarantine/notes.docx"


def test_same_content_is_not_processed_twice(ws, tmp_path, monkeypatch):
    first = write_point_cloud_ply(tmp_path / "in" / "alice.ply", body_points(seed=1))
    data = first.read_bytes()
    ingest_files(ws, [first], now=NOW)
    calls = []
    read = ingest.read_workspace_scan  # the validation ingest runs (read_scan with the workspace template's checks)
    monkeypatch.setattr(ingest, "read_workspace_scan", lambda *a, **k: calls.append(a) or read(*a, **k))

    again = tmp_path / "in" / "alice_copy.ply"
    again.write_bytes(data)
    kept = ingest_files(ws, [again], move=False)
    assert kept[0]["status"] == "skipped" and kept[0]["reason"] == "duplicate"
    assert again.read_bytes() == data  # move=False: left in place

    (rec,) = ingest_files(ws, [again], now=NOW)
    assert calls == []  # never re-validated
    assert rec["status"] == "quarantined" and rec["reason"] == "duplicate" and "'alice'" in rec["message"]
    assert (ws.root / rec["path"]).read_bytes() == data and not again.exists()
    assert Path(f"{ws.root / rec['path']}.reason.txt").exists()
    df = tables.read_table(ws.table_path("scans"), "scans")
    assert sorted(df["scan_id"]) == ["alice", "alice_copy"]
    assert (ws.scans_dir / "alice.ply").read_bytes() == data  # the original is untouched


def test_same_name_different_content_gets_a_suffixed_id(ws, tmp_path):
    a = write_point_cloud_ply(tmp_path / "a" / "scan 1.ply", body_points(seed=1))
    b = write_point_cloud_ply(tmp_path / "b" / "scan 1.ply", body_points(seed=2))
    c = write_point_cloud_ply(tmp_path / "c" / "SCAN_1.ply", body_points(seed=3))
    ids = [r["scan_id"] for r in ingest_files(ws, [a, b, c])]
    assert ids[0] == "scan_1"
    assert ids[1] == f"scan_1-{digest(ws.scans_dir / (ids[1] + '.ply'))[:8]}"
    assert ids[2].startswith("SCAN_1-") and len(set(i.lower() for i in ids)) == 3  # case-insensitive unique


def test_copy_mode_keeps_the_original(ws, tmp_path):
    src = write_point_cloud_ply(tmp_path / "keep.ply", body_points())
    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"garbage")
    recs = ingest_files(ws, [src, bad], move=False)
    assert src.exists() and bad.exists()
    assert digest(ws.scans_dir / "keep.ply") == digest(src)
    assert recs[1]["status"] == "quarantined" and (ws.quarantine_dir / "bad.ply").read_bytes() == b"garbage"


def test_move_across_filesystems_copies_then_unlinks(ws, tmp_path, monkeypatch):
    src = write_point_cloud_ply(tmp_path / "far.ply", body_points())
    data = src.read_bytes()
    real_replace = os.replace

    def cross_device(a, b):  # the source lives on another filesystem; temp files do not
        if Path(a) == src:
            raise OSError(errno.EXDEV, "Invalid cross-device link")
        return real_replace(a, b)

    monkeypatch.setattr(os, "replace", cross_device)
    (rec,) = ingest_files(ws, [src])
    assert rec["status"] == "ok" and not src.exists()
    assert (ws.scans_dir / "far.ply").read_bytes() == data
    assert sorted(p.name for p in ws.scans_dir.iterdir()) == ["far.ply"]  # no temp left


def test_missing_and_in_workspace_paths_are_skipped(ws, tmp_path):
    good = write_point_cloud_ply(tmp_path / "g.ply", body_points())
    ingest_files(ws, [good])
    recs = ingest_files(ws, [tmp_path / "nope.ply", ws.scans_dir / "g.ply", tmp_path])
    assert [r["reason"] for r in recs] == ["missing", "inside_workspace", "missing"]
    assert (ws.scans_dir / "g.ply").exists()  # an accepted scan is never moved to quarantine
    assert len(tables.read_table(ws.table_path("scans"), "scans")) == 1


def test_bad_options_fail_before_any_file_moves(ws, tmp_path):
    src = write_point_cloud_ply(tmp_path / "g.ply", body_points())
    with pytest.raises(ConfigError, match="units"):
        ingest_files(ws, [src], units="inch")
    with pytest.raises(ConfigError, match="split"):
        ingest_files(ws, [src], split="")
    assert src.exists() and not any(ws.scans_dir.iterdir())


def test_inbox_files_skip_hidden_and_partial_uploads(ws):
    for name in ["b.ply", "a.xyz", ".hidden.ply", "c.ply.part", "d.tmp"]:
        (ws.inbox_dir / name).write_bytes(b"x")
    (ws.inbox_dir / "folder").mkdir()
    assert [p.name for p in workspace.inbox_files(ws)] == ["a.xyz", "b.ply"]


# ---------------------------------------------------------------- loading and retrying


def test_load_scan_uses_recorded_units_and_checks_content(ws, tmp_path):
    src = write_point_cloud_ply(tmp_path / "mm.ply", z_up_to_y_up(body_points()) * 1000)
    expected = read_scan(src)
    ingest_files(ws, [src])
    scan = load_scan(ws, "mm")
    assert scan.units == "mm" and scan.up_axis == "y"
    np.testing.assert_array_equal(scan.points, expected.points)
    np.testing.assert_array_equal(scan.to_pipeline, expected.to_pipeline)
    with pytest.raises(WorkspaceError, match="no scan 'ghost'"):
        load_scan(ws, "ghost")
    write_point_cloud_ply(ws.scans_dir / "mm.ply", z_up_to_y_up(body_points(seed=9)) * 1000)  # edited
    with pytest.raises(WorkspaceError, match="changed since it was ingested"):
        load_scan(ws, "mm")
    (ws.scans_dir / "mm.ply").write_bytes(b"overwritten")  # edited into something unreadable
    with pytest.raises(WorkspaceError, match="changed since it was ingested"):
        load_scan(ws, "mm")
    (ws.scans_dir / "mm.ply").unlink()
    with pytest.raises(WorkspaceError, match="missing"):
        load_scan(ws, "mm")


def test_load_quarantined_scan_raises_with_its_reason(ws, tmp_path):
    src = write_point_cloud_ply(tmp_path / "few.ply", body_points(100))
    ingest_files(ws, [src])
    with pytest.raises(ScanError) as info:
        load_scan(ws, "few")
    assert info.value.reason == "too_few_points" and "reason.txt" in str(info.value)


def test_reingest_quarantined_with_better_options(ws, tmp_path):
    src = write_point_cloud_ply(tmp_path / "yup.ply", z_up_to_y_up(body_points()))
    (rec,) = ingest_files(ws, [src], up_axis="z")  # wrong up axis: depth is not a height
    assert rec["reason"] == "implausible_size"
    again = ingest.reingest_quarantined(ws, "yup", up_axis="z")
    assert again["status"] == "quarantined" and (ws.quarantine_dir / "yup.ply").exists()
    fixed = ingest.reingest_quarantined(ws, "yup")
    assert fixed["status"] == "ok" and fixed["path"] == "scans/yup.ply"
    assert not any(ws.quarantine_dir.iterdir())  # file moved, our reason note removed
    assert load_scan(ws, "yup").up_axis == "y"
    row = tables.read_table(ws.table_path("scans"), "scans").iloc[0]
    assert (row["status"], row["reason"], row["n_points"]) == ("ok", "", 3000)
    with pytest.raises(ConfigError, match="nothing to retry"):
        ingest.reingest_quarantined(ws, "yup")


def z_up_to_y_up(points):
    return np.stack([points[:, 0], points[:, 2], -points[:, 1]], axis=1)


# ---------------------------------------------------------------- permissions and links (issue 16, item 6)


@pytest.mark.parametrize("move", [False, True])
def test_ingest_keeps_the_source_permissions(ws, tmp_path, move):
    private = write_point_cloud_ply(tmp_path / "private.ply", body_points(seed=1))
    os.chmod(private, 0o600)
    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"garbage")
    os.chmod(bad, 0o600)
    recs = ingest_files(ws, [private, bad], move=move)
    assert [r["status"] for r in recs] == ["ok", "quarantined"]
    assert (ws.scans_dir / "private.ply").stat().st_mode & 0o777 == 0o600  # not widened to 0644
    assert (ws.quarantine_dir / "bad.ply").stat().st_mode & 0o777 == 0o600


@pytest.mark.parametrize("move", [False, True])
def test_a_symlink_out_of_the_source_folder_is_refused(ws, tmp_path, move):
    outside = write_point_cloud_ply(tmp_path / "elsewhere" / "secret.ply", body_points(seed=2))
    os.chmod(outside, 0o600)
    src = tmp_path / "upload"
    src.mkdir()
    (src / "link.ply").symlink_to(outside)
    (src / "etc.xyz").symlink_to("/etc/hostname")
    recs = ingest_files(ws, [src / "link.ply", src / "etc.xyz"], move=move)
    assert [(r["status"], r["reason"]) for r in recs] == [("skipped", "symlink")] * 2
    assert "outside its folder" in recs[0]["message"] and str(outside) in recs[0]["message"]
    assert not any(ws.scans_dir.iterdir()) and not any(ws.quarantine_dir.iterdir())  # nothing copied or moved
    assert (src / "link.ply").is_symlink() and outside.exists()
    assert tables.read_table(ws.table_path("scans"), "scans").empty


def test_a_symlink_within_its_folder_stores_the_file_not_the_link(ws, tmp_path):
    real = write_point_cloud_ply(tmp_path / "real.ply", body_points(seed=3))
    (tmp_path / "alias.ply").symlink_to("real.ply")
    (rec,) = ingest_files(ws, [tmp_path / "alias.ply"])
    assert rec["status"] == "ok"
    stored = ws.scans_dir / "alias.ply"
    assert not stored.is_symlink() and digest(stored) == digest(real)
    assert real.exists() and not (tmp_path / "alias.ply").exists()  # the link went, its target stays


# ---------------------------------------------------------------- one person standing (issue 16, item 4)


def _sphere(n=20000, seed=0):
    d = np.random.default_rng(seed).normal(size=(n, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True) * 0.85 + [0, 0, 0.85]


def _box(size=(0.6, 0.4, 1.7), n=20000, seed=0):
    rng = np.random.default_rng(seed)
    q = rng.uniform(-1, 1, (n, 3))
    face = rng.integers(0, 3, n)
    q[np.arange(n), face] = np.sign(q[np.arange(n), face])  # on the box's surface
    return q * np.array(size) / 2 + [0, 0, size[2] / 2]


def _upside_down(points):
    out = points.copy()
    out[:, 2], out[:, 1] = out[:, 2].max() - out[:, 2], -out[:, 1]  # 180 degrees about x
    return out


def test_ingest_refuses_what_is_not_one_standing_person(ws, tmp_path):
    files = {
        "person.ply": (body_points(seed=1), ("ok", "")),
        "sphere.ply": (_sphere(), ("quarantined", "not_a_body")),
        "box.ply": (_box(), ("quarantined", "not_a_body")),
        "column.ply": (_box((0.3, 0.25, 1.7)), ("quarantined", "not_a_body")),
        "two.ply": (np.concatenate([body_points(seed=2), body_points(seed=3) + [0.6, 0, 0]]),
                    ("quarantined", "not_a_body")),
        "upside.ply": (_upside_down(body_points(seed=4)), ("quarantined", "upside_down")),
    }
    paths = [write_point_cloud_ply(tmp_path / name, pts) for name, (pts, _) in files.items()]
    recs = ingest_files(ws, paths)
    assert {Path(r["source"]).name: (r["status"], r["reason"]) for r in recs} == {n: e for n, (_, e) in files.items()}
    upside = next(r for r in recs if r["reason"] == "upside_down")
    assert "turn it over" in upside["message"] and "upside.ply" in upside["message"]
    assert "upside_down" in (ws.quarantine_dir / "upside.ply.reason.txt").read_text()
