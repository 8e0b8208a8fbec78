"""Parquet tables of a workspace: schemas, validated atomic writes, reads and upserts.

One schema per table of DESIGN.md section 4; units are in column names (`chamfer_mm`, `v2v_pca_cm`,
`seconds_*`). A table written by an older version reads with the columns renamed since (RENAMED_COLUMNS) and
the nullable columns added since as nulls. Vertex arrays (V x 3, metres, template vertex order) are stored flattened as
list<float32> of length 3V: `verts_to_list` / `list_to_verts` convert.

Writes go to a temporary file in the table's folder, are fsynced and then `os.replace`d over the
old file, so a reader sees either the old table or the new one, never a partial file. `upsert_rows`
holds an advisory lock (`.<name>.lock` beside the table) for its read-modify-write, so concurrent
tasks writing the same table do not lose each other's rows.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from .errors import ConfigError, WorkspaceError

try:  # advisory locks exist on POSIX only; elsewhere upserts are not protected between processes
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None


def _field(name: str, type_: pa.DataType, nullable: bool = False, doc: str = "") -> pa.Field:
    return pa.field(name, type_, nullable=nullable, metadata={"doc": doc} if doc else None)


def _schema(name: str, *fields: pa.Field) -> pa.Schema:
    # the table name travels in the schema so errors can name it
    return pa.schema(fields, metadata={"bliss_table": name})


_FLOATS = pa.list_(pa.float32())
_UTC_US = pa.timestamp("us", tz="UTC")

SCANS = _schema(
    "scans",
    _field("scan_id", pa.string(), doc="safe id, unique in the workspace"),
    _field("path", pa.string(), doc="stored file, relative to the workspace root"),
    _field("sha256", pa.string(), doc="hex digest of the file bytes"),
    _field("n_points", pa.int64(), doc="points read (0 when unreadable)"),
    _field("units", pa.string(), doc="'m' or 'mm' as detected or given; '' when unknown"),
    _field("up_axis", pa.string(), doc="'z' or 'y' as detected or given; '' when unknown"),
    _field("status", pa.string(), doc="'ok' or 'quarantined'"),
    _field("reason", pa.string(), doc="rejection code; '' when ok"),
    _field("split", pa.string(), doc="e.g. 'unregistered'"),
    _field("ingested_at", _UTC_US),
    _field("source_name", pa.string(), doc="original file name"),
)

SCORES = _schema(
    "scores",
    _field("round", pa.int32()),
    _field("scan_id", pa.string()),
    _field("chamfer_mm", pa.float64(), doc="Chamfer of the posed NJF registration to the scan"),
    _field("fit_chamfer_mm", pa.float64(), doc="Chamfer of the PCA fit (X0) to the scan"),
    _field("threshold_mm", pa.float64()),
    _field("accepted", pa.bool_()),
    _field("model_version", pa.string()),
    _field("seconds", pa.float64()),
)

CANDIDATES = _schema(
    "candidates",
    _field("round", pa.int32()),
    _field("scan_id", pa.string()),
    _field("verts", _FLOATS, doc="canonical vertices X', V*3 flattened, metres"),
    _field("pose", _FLOATS, doc="pose theta, flattened"),
    _field("betas", _FLOATS, doc="shape coefficients (K)"),
    _field("chamfer_mm", pa.float64()),
)

REGISTRATIONS = _schema(
    "registrations",
    _field("scan_id", pa.string()),
    _field("source", pa.string(), doc="'manual' or 'bliss'"),
    _field("round", pa.int32(), doc="round that accepted it"),
    _field("verts", _FLOATS, doc="canonical vertices, V*3 flattened, metres"),
    _field("pose", _FLOATS, doc="pose theta, flattened"),
)

ROUNDS = _schema(
    "rounds",
    _field("round", pa.int32()),
    _field("n_pca", pa.int64(), doc="|R_PCA| used to build this round's PCA"),
    _field("k", pa.int64(), nullable=True, doc="components of this round's PCA (null: written before it was recorded)"),
    _field("n_deform", pa.int64(), doc="|R_DEFORM|"),
    _field("n_pending", pa.int64(), doc="|U| still pending at the start of the round"),
    _field("threshold_mm", pa.float64()),
    _field("n_accepted", pa.int64()),
    _field("v2v_centred_pca_cm", pa.float64(), nullable=True,
           doc="eval mean of the paper's v2v (centred canonical) of X0, PCA only; null without truth"),
    _field("v2v_centred_cm", pa.float64(), nullable=True,
           doc="eval mean of the paper's v2v (centred canonical) of the registration; null without truth"),
    _field("posed_v2v_cm", pa.float64(), nullable=True,
           doc="eval mean v2v of the posed registration in the scan's frame; null without truth"),
    _field("v2v_pca_cm", pa.float64(), nullable=True, doc="eval mean raw canonical v2v, PCA only; null without truth"),
    _field("v2v_cm", pa.float64(), nullable=True,
           doc="eval mean raw canonical v2v of the registration (deformer + final fit); null without truth"),
    _field("score_spearman", pa.float64(), nullable=True,
           doc="Spearman rank correlation, over the eval split, of the score chamfer_mm with the registration's "
               "v2v_centred_cm: how well the score ranks registrations by their true error; null without truth"),
    _field("fit_score_spearman", pa.float64(), nullable=True,
           doc="the same for fit_chamfer_mm (g's fit of X0 to the scan)"),
    _field("seconds_pca", pa.float64()),
    _field("seconds_deform", pa.float64()),
    _field("seconds_register", pa.float64()),
    _field("seconds_total", pa.float64()),
)

EVALUATIONS = _schema(
    "evaluations",
    _field("round", pa.int32()),
    _field("scan_id", pa.string()),
    _field("v2v_centred_pca_cm", pa.float64(), nullable=True,
           doc="the paper's v2v: X0 (PCA only) and the truth each centred, mean vertex distance"),
    _field("v2v_centred_deformer_cm", pa.float64(), nullable=True,
           doc="the paper's v2v of the deformer's X', before the final fit"),
    _field("v2v_centred_cm", pa.float64(), nullable=True,
           doc="the paper's v2v of the registration X (deformer + final fit): the headline figure"),
    _field("v2v_pca_cm", pa.float64(), doc="raw canonical X0 vs truth, mean vertex distance"),
    _field("v2v_cm", pa.float64(), doc="raw canonical registration X vs truth"),
    _field("posed_v2v_pca_cm", pa.float64(), nullable=True,
           doc="X0 posed with g's pose vs the true posed body, in the scan's frame"),
    _field("posed_v2v_cm", pa.float64(), nullable=True,
           doc="the posed registration (what `bliss register` writes) vs the true posed body, in the scan's frame"),
    _field("v2p_pca_cm", pa.float64(), doc="X0 vertices to the true surface"),
    _field("v2p_cm", pa.float64(), doc="registration vertices to the true surface"),
    _field("fit_chamfer_mm", pa.float64()),
    _field("chamfer_mm", pa.float64()),
    _field("model_version", pa.string()),
    _field("seconds", pa.float64()),
)
"""Per-round evaluation of the eval split against its ground truth (rows of `bliss_core.register.evaluate_registration`)."""

EVAL_SUMMARY = ("v2v_centred_pca_cm", "v2v_centred_cm", "posed_v2v_cm", "v2v_pca_cm", "v2v_cm")
"""Columns of the `rounds` table that are means of the same columns of the round's `evaluations`."""

REGISTER_OUTPUT = _schema(
    "registrations_out",
    _field("scan", pa.string(), doc="the scan file as given"),
    _field("stem", pa.string(), doc="output name: DIR/<stem>.canonical.ply, DIR/<stem>.posed.ply"),
    _field("sha256", pa.string(), doc="'' when the file could not be read"),
    _field("status", pa.string(), doc="'ok', 'fit_failed' (registered, but the fit failed: not to be used) or "
                                      "'failed' (not registered)"),
    _field("reason", pa.string(), doc="failure code ('' when ok), e.g. unreadable, implausible_size"),
    _field("message", pa.string()),
    _field("chamfer_mm", pa.float64(), doc="posed registration vs scan (NaN when failed)"),
    _field("fit_chamfer_mm", pa.float64(), doc="posed PCA fit vs scan"),
    _field("converged", pa.bool_()),
    _field("betas", _FLOATS, doc="whitened shape coefficients (K)"),
    _field("pose", _FLOATS, doc="pose theta (J*3 + 3), in the pipeline frame (metres, z up, floor z=0)"),
    _field("to_pipeline", _FLOATS, doc="4x4 row-major map from the file's frame and units to the pipeline frame"),
    _field("units", pa.string()),
    _field("canonical_path", pa.string()),
    _field("posed_path", pa.string()),
    _field("round", pa.int32()),
    _field("model_version", pa.string()),
    _field("seconds", pa.float64()),
)
"""`bliss register`'s DIR/registrations.parquet: one row per scan file (DESIGN.md section 4)."""

SCHEMAS: dict[str, pa.Schema] = {
    "scans": SCANS,
    "scores": SCORES,
    "candidates": CANDIDATES,
    "registrations": REGISTRATIONS,
    "rounds": ROUNDS,
    "evaluations": EVALUATIONS,
}

RENAMED_COLUMNS = {"v2v_njf_cm": "v2v_cm", "v2p_njf_cm": "v2p_cm", "v2v_deformer_cm": "v2v_cm",
                   "v2p_deformer_cm": "v2p_cm"}
"""Columns of older versions (old name -> name now), renamed when a table is read. Before the final fit, the
registration was the deformer's X', so its figures are the registration's."""


RECOVERY: dict[str, tuple[str, bool, str]] = {
    "scans": ("one row per file brought in (id, sha256, units, up axis, split, status)", True,
              "rebuilt from the files in scans/ and quarantine/ (split, units and up axis from the latest round's "
              "snapshot rounds/NNN/scans.parquet or the ground truth)"),
    "registrations": ("the manual registrations and those the rounds accepted", False,
                      "NOT recomputable: restored from the latest round's snapshot rounds/NNN/registrations.parquet, "
                      "the accepted candidates of later rounds and, for manual rows, the ground truth in truth/"),
    "scores": ("every round's Chamfer score and decision per scan", True,
               "recomputed from the rounds' candidate files rounds/NNN/candidates/"),
    "candidates": ("every round's registration of each pending scan", True,
                   "rebuilt from the rounds' candidate files rounds/NNN/candidates/"),
    "rounds": ("one row of figures per completed round", True, "rebuilt from rounds/NNN/round.json"),
    "evaluations": ("held-out errors per scan and round", True, "recomputed by `bliss evaluate WORKSPACE`"),
}
"""Per table: (what it holds, whether it can be recomputed from the files on disk, how `bliss check --repair`
brings it back). Error messages name it, so that nobody deletes a table that cannot be recomputed."""


def recovery_hint(name: str, path: Path) -> str:
    """What a damaged table file held and what to do: `bliss check` (never a bare 'delete it')."""
    what, _, how = RECOVERY.get(name, ("", True, ""))
    root = Path(path).parent.parent
    return (f"it holds {what}; {how}. Run `bliss check {root} --repair`: it keeps the damaged file beside the "
            "table and rebuilds what the workspace's files allow, reporting what it could not; do not delete it"
            if what else "restore it from a backup")


def schema_for(name_or_schema: str | pa.Schema) -> pa.Schema:
    """The schema of a table given its name ('scans', ...) or the schema itself."""
    if isinstance(name_or_schema, pa.Schema):
        return name_or_schema
    try:
        return SCHEMAS[name_or_schema]
    except KeyError:
        raise ConfigError(
            f"unknown table {name_or_schema!r}; known tables: {', '.join(SCHEMAS)}"
        ) from None


def table_name(schema: pa.Schema) -> str:
    meta = schema.metadata or {}
    return meta.get(b"bliss_table", b"<unnamed>").decode()


# ---------------------------------------------------------------- vertex helpers


def verts_to_list(verts) -> np.ndarray:
    """(V, 3) array -> (3V,) float32, the stored form of a vertex column."""
    verts = np.asarray(verts, dtype=np.float32)
    if verts.ndim != 2 or verts.shape[1] != 3:
        raise ValueError(f"expected a (V, 3) vertex array, got shape {verts.shape}")
    return verts.reshape(-1)  # row-major: x0 y0 z0 x1 ...


def list_to_verts(values) -> np.ndarray:
    """(3V,) stored values -> (V, 3) float32."""
    values = np.asarray(values, dtype=np.float32)
    if values.ndim != 1 or values.size % 3:
        raise ValueError(f"expected a flat list of 3V values, got shape {values.shape}")
    return values.reshape(-1, 3)


def stack_verts(column: Sequence) -> np.ndarray:
    """A vertex column (e.g. `df["verts"]`) -> (B, V, 3) float32; all rows must share V."""
    return np.stack([list_to_verts(v) for v in column]) if len(column) else np.zeros((0, 0, 3), np.float32)


# ---------------------------------------------------------------- validation


def to_arrow(name_or_schema: str | pa.Schema, rows: Sequence[Mapping] | pd.DataFrame) -> pa.Table:
    """Rows (list of dicts) or a DataFrame -> a pa.Table with exactly `schema`.

    Raises ConfigError naming the table and column when a column is missing, unexpected, of the
    wrong type, or null where the schema does not allow it. NaN counts as null in nullable float
    columns only.
    """
    schema = schema_for(name_or_schema)
    name = table_name(schema)
    if isinstance(rows, pd.DataFrame):
        columns = {c: rows[c] for c in rows.columns}
    else:
        rows = list(rows)
        if not rows:
            return schema.empty_table()
        keys = set().union(*(r.keys() for r in rows))
        for i, r in enumerate(rows):
            missing = [f.name for f in schema if f.name not in r and not f.nullable]
            if missing:
                raise ConfigError(f"table {name!r}: row {i} lacks column(s) {missing}")
        columns = {k: [r.get(k) for r in rows] for k in keys}
    extra = sorted(set(columns) - set(schema.names))
    if extra:
        raise ConfigError(f"table {name!r}: unexpected column(s) {extra}; columns are {schema.names}")
    n = len(rows)
    arrays = []
    for field in schema:
        if field.name not in columns:
            if not field.nullable:
                raise ConfigError(f"table {name!r}: missing column {field.name!r} ({field.type})")
            arrays.append(pa.nulls(n, field.type))
            continue
        arrays.append(_column(name, field, columns[field.name]))
    return pa.Table.from_arrays(arrays, schema=schema)


def _column(table: str, field: pa.Field, values) -> pa.Array:
    try:
        if pa.types.is_integer(field.type):
            # infer then cast safely: pa.array(type=int) would silently truncate 1.5 to 1
            arr = pa.array(values, from_pandas=field.nullable)
            if not (pa.types.is_integer(arr.type) or pa.types.is_floating(arr.type) or pa.types.is_null(arr.type)):
                raise TypeError(f"got {arr.type}")
            arr = arr.cast(field.type, safe=True)
        else:
            arr = pa.array(values, type=field.type, from_pandas=field.nullable)
    except (pa.ArrowException, TypeError, ValueError) as exc:
        raise ConfigError(f"table {table!r}: column {field.name!r} must be {field.type}: {exc}") from None
    if not field.nullable and arr.null_count:
        raise ConfigError(f"table {table!r}: column {field.name!r} has {arr.null_count} null value(s)")
    return arr


# ---------------------------------------------------------------- file I/O


def write_table(name_or_schema: str | pa.Schema, rows: Sequence[Mapping] | pd.DataFrame, path) -> Path:
    """Validate `rows` against the schema and write them to `path` atomically. Returns the path."""
    table = to_arrow(name_or_schema, rows)  # validate before touching the disk
    return _write_atomic(table, Path(path))


def _write_atomic(table: pa.Table, path: Path) -> Path:
    with atomic_open(path) as f:
        pq.write_table(table, f)
    return path


@contextlib.contextmanager
def atomic_open(path, mode: int = 0o644):
    """Open a temporary file beside `path` for binary writing; on success fsync it and
    `os.replace` it over `path` (with permission bits `mode`), on error remove it. Readers never see a
    partial file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, mode)  # mkstemp makes 0600 files
        with os.fdopen(fd, "wb") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    fsync_dir(path.parent)


def fsync_dir(folder) -> None:
    """Make a rename inside `folder` durable (best effort)."""
    with contextlib.suppress(OSError):  # not supported on every platform / filesystem
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def read_arrow(path, name_or_schema: str | pa.Schema) -> pa.Table:
    """The table at `path` as a pa.Table with exactly `schema` (empty when the file does not exist)."""
    schema = schema_for(name_or_schema)
    path = Path(path)
    try:
        # One open file handle: a concurrent atomic replace cannot swap the file between reading its size
        # and its pages (pq.read_table(path) does both by name).
        with open(path, "rb") as f:
            table = pq.read_table(f)
    except FileNotFoundError:
        return schema.empty_table()
    except (pa.ArrowException, OSError) as exc:
        raise WorkspaceError(
            f"cannot read table {table_name(schema)!r} from {path}: {exc}; "
            + recovery_hint(table_name(schema), path)
        ) from None
    table = _renamed(table, schema)
    for name in [n for n in schema.names if n not in table.schema.names and schema.field(n).nullable]:
        table = table.append_column(schema.field(name), pa.nulls(len(table), schema.field(name).type))
    missing = [n for n in schema.names if n not in table.schema.names]  # columns added since: null above
    if missing:
        raise WorkspaceError(
            f"table file {path} lacks column(s) {missing} of table {table_name(schema)!r} (written by another "
            "version?); " + recovery_hint(table_name(schema), path)
        )
    try:
        return table.select(schema.names).cast(schema)
    except (pa.ArrowException, ValueError) as exc:
        raise WorkspaceError(f"table file {path} does not match table {table_name(schema)!r}: {exc}; "
                             + recovery_hint(table_name(schema), path)) from None


def _renamed(table: pa.Table, schema: pa.Schema) -> pa.Table:
    """`table` with the columns of older versions (RENAMED_COLUMNS) under their names in `schema`."""
    names = [RENAMED_COLUMNS.get(n, n) if RENAMED_COLUMNS.get(n) in schema.names
             and RENAMED_COLUMNS[n] not in table.schema.names else n for n in table.schema.names]
    return table if names == table.schema.names else table.rename_columns(names)


def read_table(path, name_or_schema: str | pa.Schema) -> pd.DataFrame:
    """The table at `path` as a DataFrame with the schema's columns (empty if the file is absent).

    List columns come back as numpy float32 arrays per row; timestamps as UTC datetimes.
    """
    return read_arrow(path, name_or_schema).to_pandas()


@contextlib.contextmanager
def file_lock(path):
    """Hold an exclusive advisory lock on `.<name>.lock` beside `path` (POSIX; no-op elsewhere)."""
    path = Path(path)
    if fcntl is None:  # pragma: no cover
        yield
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.parent / f".{path.name}.lock", "a") as f:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)


def upsert_rows(
    path,
    name_or_schema: str | pa.Schema,
    rows: Sequence[Mapping] | pd.DataFrame,
    key: Sequence[str] = ("scan_id",),
) -> Path:
    """Replace the rows of `path` whose `key` matches a new row, append the others; atomic.

    Replaced rows move to the end (in the order of `rows`). Within `rows`, the last row of a
    key wins. Returns the path.
    """
    schema = schema_for(name_or_schema)
    key = list(key)
    unknown = [k for k in key if k not in schema.names]
    if unknown:
        raise ConfigError(f"table {table_name(schema)!r}: key column(s) {unknown} not in {schema.names}")
    new = to_arrow(schema, rows)
    path = Path(path)
    with file_lock(path):
        old = read_arrow(path, schema)
        new_keys = _keys(new, key)
        last = {k: i for i, k in enumerate(new_keys)}  # last occurrence of each key
        new = new.take(pa.array([i for i, k in enumerate(new_keys) if last[k] == i], pa.int64()))
        keep = pa.array([i for i, k in enumerate(_keys(old, key)) if k not in last], pa.int64())
        merged = pa.concat_tables([old.take(keep), new])
        return _write_atomic(merged, path)


def _keys(table: pa.Table, key: list[str]) -> list[tuple]:
    return list(zip(*(table.column(k).to_pylist() for k in key))) if table.num_rows else []
