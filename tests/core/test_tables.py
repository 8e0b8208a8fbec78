"""Parquet tables: schemas, validation, atomic writes, upserts."""

import os
import threading
from datetime import datetime, timezone

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from bliss_core import tables
from bliss_core.errors import ConfigError, WorkspaceError

NOW = datetime(2024, 5, 1, 12, 30, tzinfo=timezone.utc)


def score_row(scan_id="a", round_=1, chamfer=3.5, **kw):
    row = dict(round=round_, scan_id=scan_id, chamfer_mm=chamfer, fit_chamfer_mm=5.0, threshold_mm=4.0,
               accepted=True, model_version="v1", seconds=0.25)
    row.update(kw)
    return row


def scan_row(scan_id="a", **kw):
    row = dict(scan_id=scan_id, path=f"scans/{scan_id}.ply", sha256="0" * 64, n_points=5000, units="mm",
               up_axis="z", status="ok", reason="", split="unregistered", ingested_at=NOW,
               source_name=f"{scan_id}.PLY")
    row.update(kw)
    return row


def round_row(round_=1, **kw):
    row = dict(round=round_, n_pca=100, n_deform=100, n_pending=800, threshold_mm=4.2, n_accepted=120,
               v2v_centred_pca_cm=1.2, v2v_centred_cm=0.9, posed_v2v_cm=1.0,
               v2v_pca_cm=1.31, v2v_cm=None, seconds_pca=1.0, seconds_deform=2.0,
               seconds_register=3.0, seconds_total=6.0)
    row.update(kw)
    return row


def test_every_schema_names_itself_and_has_units_in_float_columns():
    for name, schema in tables.SCHEMAS.items():
        assert tables.table_name(schema) == name
        assert tables.schema_for(name) is schema
    assert "chamfer_mm" in tables.SCORES.names and "v2v_centred_cm" in tables.ROUNDS.names
    assert tables.ROUNDS.field("v2v_cm").nullable
    assert not tables.SCORES.field("chamfer_mm").nullable


def test_unknown_table_name_is_a_config_error():
    with pytest.raises(ConfigError, match="unknown table 'scorez'"):
        tables.schema_for("scorez")


def test_verts_helpers_round_trip_and_check_shapes():
    verts = np.random.default_rng(0).normal(size=(7, 3))
    flat = tables.verts_to_list(verts)
    assert flat.shape == (21,) and flat.dtype == np.float32
    np.testing.assert_array_equal(tables.list_to_verts(flat), verts.astype(np.float32))
    assert tables.stack_verts([flat, flat]).shape == (2, 7, 3)
    with pytest.raises(ValueError, match=r"\(V, 3\)"):
        tables.verts_to_list(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="3V"):
        tables.list_to_verts(np.zeros(5))


def test_write_read_round_trip_scans_and_candidates(tmp_path):
    path = tmp_path / "scans.parquet"
    tables.write_table("scans", [scan_row("a"), scan_row("b", status="quarantined", reason="empty")], path)
    df = tables.read_table(path, "scans")
    assert list(df.columns) == tables.SCANS.names
    assert df["scan_id"].tolist() == ["a", "b"]
    assert df["reason"].tolist() == ["", "empty"]
    assert df["ingested_at"].iloc[0] == pd.Timestamp(NOW)
    assert df["n_points"].dtype == np.int64

    verts = np.random.default_rng(1).normal(size=(50, 3)).astype(np.float32)
    cand = dict(round=2, scan_id="a", verts=tables.verts_to_list(verts), pose=np.zeros(9), betas=[0.5] * 11,
                chamfer_mm=2.0)
    cpath = tables.write_table("candidates", [cand], tmp_path / "candidates.parquet")
    back = tables.read_table(cpath, tables.CANDIDATES)
    np.testing.assert_array_equal(tables.list_to_verts(back["verts"].iloc[0]), verts)
    assert len(back["betas"].iloc[0]) == 11
    assert pq.read_schema(cpath).field("round").type == tables.CANDIDATES.field("round").type


def test_missing_file_reads_as_empty_frame_with_columns(tmp_path):
    df = tables.read_table(tmp_path / "nope.parquet", "registrations")
    assert df.empty and list(df.columns) == tables.REGISTRATIONS.names


def test_no_rows_write_an_empty_table(tmp_path):
    path = tables.write_table("scores", [], tmp_path / "s.parquet")
    assert pq.read_schema(path).names == tables.SCORES.names
    assert tables.read_table(path, "scores").empty


@pytest.mark.parametrize(
    "row, match",
    [
        ({k: v for k, v in score_row().items() if k != "seconds"}, r"'scores'.*lacks column\(s\) \['seconds'\]"),
        (score_row(extra=1), r"'scores'.*unexpected column\(s\) \['extra'\]"),
        (score_row(round_="one"), r"'scores'.*column 'round' must be int32"),
        (score_row(round_=1.5), r"'scores'.*column 'round' must be int32"),
        (score_row(round_=2**40), r"'scores'.*column 'round' must be int32"),
        (score_row(accepted=1), r"'scores'.*column 'accepted' must be bool"),
        (score_row(model_version=None), r"'scores'.*column 'model_version' has 1 null"),
        (score_row(chamfer=None), r"'scores'.*column 'chamfer_mm' has 1 null"),
    ],
)
def test_schema_mismatch_names_table_and_column(tmp_path, row, match):
    with pytest.raises(ConfigError, match=match):
        tables.write_table("scores", [row], tmp_path / "scores.parquet")
    assert not any(tmp_path.iterdir())  # nothing written, not even a temp file


@pytest.mark.parametrize("old_name", ["v2v_njf_cm", "v2v_deformer_cm"])
def test_tables_of_older_versions_read_with_their_columns_renamed(tmp_path, old_name):
    """A rounds table as versions before the final fit wrote it: the registration's raw v2v under its old
    name (then the deformer's X' was the registration), and no centred or posed columns: they read as null."""
    old = pa.table({"round": pa.array([1], pa.int32()), "n_pca": [100], "n_deform": [100], "n_pending": [800],
                    "threshold_mm": [4.2], "n_accepted": [120], "v2v_pca_cm": [1.31], old_name: [0.9],
                    "seconds_pca": [1.0], "seconds_deform": [2.0], "seconds_register": [3.0], "seconds_total": [6.0]})
    pq.write_table(old, tmp_path / "rounds.parquet")
    df = tables.read_table(tmp_path / "rounds.parquet", "rounds")
    assert df["v2v_cm"].iloc[0] == 0.9 and old_name not in df.columns
    assert df["v2v_centred_cm"].isna().all() and df["posed_v2v_cm"].isna().all()


def test_a_table_missing_a_required_column_is_refused(tmp_path):
    pq.write_table(tables.to_arrow("scores", [score_row()]).drop(["threshold_mm"]), tmp_path / "scores.parquet")
    with pytest.raises(WorkspaceError, match="threshold_mm"):
        tables.read_table(tmp_path / "scores.parquet", "scores")


def test_dataframe_missing_column_is_rejected(tmp_path):
    df = pd.DataFrame([score_row()]).drop(columns=["threshold_mm"])
    with pytest.raises(ConfigError, match="missing column 'threshold_mm'"):
        tables.write_table("scores", df, tmp_path / "s.parquet")


def test_nullable_column_survives_dataframe_round_trip(tmp_path):
    path = tables.write_table("rounds", [round_row(1), round_row(2, v2v_cm=0.9)], tmp_path / "rounds.parquet")
    df = tables.read_table(path, "rounds")
    assert np.isnan(df["v2v_cm"].iloc[0]) and df["v2v_cm"].iloc[1] == 0.9
    tables.write_table("rounds", df, path)  # NaN read back -> null again, not a NaN value
    assert pq.read_table(path).column("v2v_cm").null_count == 1
    # a nullable column may be left out of rows entirely
    row = round_row(3)
    del row["v2v_pca_cm"]
    tables.write_table("rounds", [row], tmp_path / "r2.parquet")
    assert tables.read_table(tmp_path / "r2.parquet", "rounds")["v2v_pca_cm"].isna().all()


def test_nan_in_non_nullable_float_is_kept_as_nan(tmp_path):
    path = tables.write_table("scores", [score_row(chamfer=float("nan"))], tmp_path / "s.parquet")
    df = tables.read_table(path, "scores")
    tables.write_table("scores", df, path)  # DataFrame round trip must not turn NaN into a null error
    assert np.isnan(tables.read_table(path, "scores")["chamfer_mm"].iloc[0])


def test_failed_write_keeps_old_table_and_leaves_no_temp_files(tmp_path, monkeypatch):
    path = tables.write_table("scores", [score_row("old")], tmp_path / "scores.parquet")
    with pytest.raises(ConfigError):
        tables.write_table("scores", [score_row("new", accepted="yes")], path)

    def broken_write(table, where, **kw):  # dies after writing part of the file
        where.write(b"PAR1 partial")
        raise OSError("disk full")

    monkeypatch.setattr(tables.pq, "write_table", broken_write)
    with pytest.raises(OSError, match="disk full"):
        tables.write_table("scores", [score_row("new")], path)
    monkeypatch.undo()
    assert tables.read_table(path, "scores")["scan_id"].tolist() == ["old"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scores.parquet"]


def test_write_creates_folder_and_leaves_only_the_table(tmp_path):
    path = tables.write_table("scores", [score_row()], tmp_path / "deep" / "scores.parquet")
    assert [p.name for p in path.parent.iterdir()] == ["scores.parquet"]
    assert oct(path.stat().st_mode & 0o777) == oct(0o644)


def test_read_rejects_a_file_of_another_schema(tmp_path):
    path = tables.write_table("scores", [score_row()], tmp_path / "x.parquet")
    with pytest.raises(WorkspaceError, match=r"lacks column\(s\)"):
        tables.read_table(path, "scans")
    (tmp_path / "bad.parquet").write_bytes(b"not parquet")
    with pytest.raises(WorkspaceError, match="cannot read table 'scores'"):
        tables.read_table(tmp_path / "bad.parquet", "scores")


def test_upsert_replaces_same_key_and_appends_others(tmp_path):
    path = tmp_path / "scans.parquet"
    tables.upsert_rows(path, "scans", [scan_row("a"), scan_row("b")])  # creates the file
    tables.upsert_rows(path, "scans", [scan_row("b", status="quarantined", reason="empty"), scan_row("c")])
    df = tables.read_table(path, "scans")
    assert df["scan_id"].tolist() == ["a", "b", "c"]
    assert df.set_index("scan_id").loc["b", "status"] == "quarantined"
    # last row of a key wins within one batch
    tables.upsert_rows(path, "scans", [scan_row("a", n_points=1), scan_row("a", n_points=2)])
    df = tables.read_table(path, "scans")
    assert len(df) == 3 and df.set_index("scan_id").loc["a", "n_points"] == 2


def test_upsert_with_composite_key(tmp_path):
    path = tmp_path / "scores.parquet"
    tables.upsert_rows(path, "scores", [score_row("a", 1), score_row("a", 2)], key=("round", "scan_id"))
    tables.upsert_rows(path, "scores", [score_row("a", 2, chamfer=9.0)], key=("round", "scan_id"))
    df = tables.read_table(path, "scores").sort_values("round")
    assert df["chamfer_mm"].tolist() == [3.5, 9.0]
    with pytest.raises(ConfigError, match="key column"):
        tables.upsert_rows(path, "scores", [score_row()], key=("nope",))


def test_upsert_invalid_rows_leave_table_untouched(tmp_path):
    path = tables.write_table("scans", [scan_row("a")], tmp_path / "scans.parquet")
    before = path.read_bytes()
    with pytest.raises(ConfigError, match="'n_points'"):
        tables.upsert_rows(path, "scans", [scan_row("a", n_points="many")])
    assert path.read_bytes() == before


def test_concurrent_upserts_lose_no_rows(tmp_path):
    path = tmp_path / "scores.parquet"

    def work(t):
        for i in range(4):
            tables.upsert_rows(path, "scores", [score_row(f"s{t}-{i}")])

    threads = [threading.Thread(target=work, args=(t,)) for t in range(6)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert len(tables.read_table(path, "scores")) == 24
    assert not [n for n in os.listdir(tmp_path) if n.endswith(".tmp")]


@pytest.mark.parametrize("name, recomputable", [("registrations", False), ("scores", True), ("scans", True)])
def test_a_damaged_table_says_what_it_holds_and_points_at_bliss_check(tmp_path, name, recomputable):
    """Issue 16, item 1: no 'delete it to recompute' for a table whose rows nothing recomputes."""
    path = tmp_path / "ws" / "tables" / f"{name}.parquet"
    path.parent.mkdir(parents=True)
    path.write_bytes(b"not parquet")
    with pytest.raises(WorkspaceError) as info:
        tables.read_table(path, name)
    message = str(info.value)
    assert "delete it to recompute" not in message and "do not delete it" in message
    assert f"bliss check {tmp_path / 'ws'} --repair" in message
    assert ("NOT recomputable" in message) == (not recomputable)


def test_score_spearman_ranks_a_score_against_the_true_error():
    import pandas as pd

    from bliss_core.round_steps import score_spearman

    evals = pd.DataFrame(dict(chamfer_mm=[1.0, 2.0, 3.0, 4.0], v2v_centred_cm=[0.5, 0.7, 0.6, 2.0]))
    assert score_spearman(evals, "chamfer_mm") == pytest.approx(0.8)
    assert score_spearman(evals.assign(chamfer_mm=-evals.chamfer_mm), "chamfer_mm") == pytest.approx(-0.8)
    assert score_spearman(evals.head(2), "chamfer_mm") is None  # too few to rank
    assert score_spearman(evals.assign(v2v_centred_cm=None), "chamfer_mm") is None  # no truth
