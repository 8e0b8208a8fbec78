"""Reading, validating and normalising body scans.

A scan file (PLY, OBJ, STL, OFF: mesh or point cloud, a mesh's vertices are its points; XYZ/PTS
text; NPZ) becomes a `Scan`: P x 3 float32 points in metres in the pipeline frame (z up, the floor
at z = 0), plus the 4 x 4 matrix that maps file coordinates into that frame, so results can be
mapped back into the scan's own frame (`Scan.from_pipeline`).

Every rejection raises one `ScanError` whose `reason` is one of REASONS:
  unreadable        corrupt or truncated file (fewer points than its header or count line declares),
                    a file the process may not read, unknown format or unsupported extension
  empty             no points
  non_finite        NaN or infinite coordinates
  too_few_points    fewer than `min_points` points
  implausible_size  height not 0.5-2.5 m (or 500-2500 mm) for a body, 0.12-0.6 m for a head (the workspace
                    template's `scan_height_range_m`), in the given or detected units
Ingest and `bliss register` also refuse what is not one person standing upright (bliss_core.plausibility):
  not_a_body        two people, an object, a sphere, a box
  upside_down       the narrow end (a head) on the floor, the wide one (feet) at the top

Units and up axis are detected unless given: the height (robust extent along the up axis) decides
metres (0.5-2.5 for a body) or millimetres (500-2500); the up axis is whichever of y and z has the larger
extent, positive direction up. A y-up scan is rotated +90 degrees about x, so file y becomes z.
The floor is the FLOOR_PERCENTILE of z (robust to a few stray points below the feet); x and y are
only scaled and rotated, not re-centred.
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import ConfigError, ScanError
from .tables import atomic_open

MESH_EXTENSIONS = (".ply", ".obj", ".stl", ".off")
TEXT_EXTENSIONS = (".xyz", ".pts")
SUPPORTED_EXTENSIONS = MESH_EXTENSIONS + TEXT_EXTENSIONS + (".npz",)
REASONS = ("unreadable", "empty", "non_finite", "too_few_points", "implausible_size")
UNITS = {"m": 1.0, "mm": 1e-3}  # metres per file unit
UP_AXES = ("z", "y")

DEFAULT_MIN_POINTS = 2_000
HEIGHT_RANGE_M = (0.5, 2.5)
FLOOR_PERCENTILE = 0.1  # percent of points allowed below the floor (outliers)
EXTENT_PERCENTILES = (0.1, 99.9)  # robust extent, ignores a few outliers

_AXIS = {"x": 0, "y": 1, "z": 2}
# y-up -> z-up: rotation by +90 degrees about x, (x, y, z) -> (x, -z, y); det = +1
_Y_UP_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


@dataclass(frozen=True, eq=False)
class Scan:
    """A validated scan in the pipeline frame.

    points: (P, 3) float32, metres, z up, floor at z = 0 (read-only array).
    to_pipeline: (4, 4) float64, homogeneous map from file coordinates (file units) to `points`.
    units: "m" or "mm", the units of the file (detected or given).
    up_axis: "z" or "y", the file's up axis (detected or given).
    sha256: hex digest of the file bytes.
    path: the file it was read from.
    """

    points: np.ndarray
    to_pipeline: np.ndarray
    units: str
    up_axis: str
    sha256: str
    path: Path

    @property
    def n_points(self) -> int:
        return int(self.points.shape[0])

    def from_pipeline(self, points) -> np.ndarray:
        """(N, 3) pipeline-frame points (metres) -> (N, 3) float64 in the file's frame and units."""
        return transform_points(np.linalg.inv(self.to_pipeline), points)

    def into_pipeline(self, points) -> np.ndarray:
        """(N, 3) points in the file's frame and units -> (N, 3) float64 in the pipeline frame."""
        return transform_points(self.to_pipeline, points)


def transform_points(matrix, points) -> np.ndarray:
    """Apply a (4, 4) homogeneous transform to (N, 3) points; returns (N, 3) float64."""
    matrix = np.asarray(matrix, dtype=np.float64)
    points = np.asarray(points, dtype=np.float64)
    if matrix.shape != (4, 4) or points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"expected a (4, 4) matrix and (N, 3) points, got {matrix.shape} and {points.shape}")
    return points @ matrix[:3, :3].T + matrix[:3, 3]


def sha256_file(path, chunk_size: int = 1 << 20) -> str:
    """Hex sha256 of a file's bytes, read in chunks."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk_size):
            digest.update(block)
    return digest.hexdigest()


def read_scan(path, units: str | None = None, up_axis: str | None = None, *,
              min_points: int = DEFAULT_MIN_POINTS, height_range_m: tuple[float, float] = HEIGHT_RANGE_M) -> Scan:
    """Read, validate and normalise one scan file.

    units: "m" or "mm" to override detection (the height must still be plausible in them).
    up_axis: "z" or "y" to override detection.
    min_points: fewer points than this is a `too_few_points` rejection.
    height_range_m: the plausible height in metres (a body's by default; a workspace passes its template's,
        `workspace.read_workspace_scan`).
    Raises ScanError (see REASONS) or ConfigError for an invalid argument.
    """
    check_options(units, up_axis)
    path = Path(path)
    raw = read_points(path)  # (P, 3) float64, file frame
    sha = sha256_file(path)
    _validate(raw, path, min_points)
    matrix, units, up_axis = _pipeline_transform(raw, path, units, up_axis, height_range_m)
    points = transform_points(matrix, raw).astype(np.float32)
    points.setflags(write=False)
    matrix.setflags(write=False)
    return Scan(points=points, to_pipeline=matrix, units=units, up_axis=up_axis, sha256=sha, path=path)


def check_options(units: str | None, up_axis: str | None) -> None:
    """Raise ConfigError unless units is None/"m"/"mm" and up_axis is None/"z"/"y"."""
    if units is not None and units not in UNITS:
        raise ConfigError(f"units must be one of {sorted(UNITS)}, got {units!r}")
    if up_axis is not None and up_axis not in UP_AXES:
        raise ConfigError(f"up_axis must be one of {list(UP_AXES)}, got {up_axis!r}")


def read_points(path) -> np.ndarray:
    """The raw (P, 3) float64 points of a scan file, in its own frame and units (no validation
    beyond readability; P may be 0). Raises ScanError(reason="unreadable" or "empty")."""
    path = Path(path)
    ext = path.suffix.lower()
    if ext not in SUPPORTED_EXTENSIONS:
        raise _error(path, "unreadable", f"unsupported file type {ext or '(no extension)'!r}",
                     f"convert it to one of {', '.join(SUPPORTED_EXTENSIONS)}")
    if not path.is_file():
        raise _error(path, "unreadable", "the file does not exist or is not a regular file",
                     "check the path")
    if path.stat().st_size == 0:
        raise _error(path, "empty", "the file is empty (0 bytes)",
                     "the upload or export probably failed; copy the scan again")
    try:
        if ext in MESH_EXTENSIONS:
            points = _read_mesh_points(path, ext)
        elif ext in TEXT_EXTENSIONS:
            points = _read_text_points(path)
        else:
            points = _read_npz_points(path)
        declared = declared_count(path, ext)
    except MemoryError:
        raise
    except PermissionError as exc:
        raise _error(path, "unreadable", f"this process may not read it ({exc.strerror})",
                     "give the pipeline's user read permission (chmod/chown) and ingest it again") from None
    except Exception as exc:  # readers raise anything on corrupt input
        raise _error(path, "unreadable", f"cannot read it as {ext[1:].upper()} ({type(exc).__name__}: {exc})",
                     "the file is corrupt, truncated or not in that format; re-export it") from None
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if declared is not None and declared[0] > declared[1]:
        raise _error(path, "unreadable", f"the file is truncated: it declares {declared[0]} {declared[2]} but "
                     f"holds only {declared[1]}",
                     "the upload or export was cut short; copy or export the scan again")
    return points


def declared_count(path: Path, ext: str) -> tuple[int, int, str] | None:
    """(declared, present, what) for a text file that declares how many records it holds (ASCII PLY: the
    sum of its elements' counts against its data lines; OFF: vertices + faces; PTS: the count line), or
    None when the file declares nothing (binary PLY is checked by its reader, XYZ and OBJ declare no count).
    Present counts non-blank data lines, so a file cut short has fewer than it declares."""
    if ext == ".ply":
        with open(path, "rb") as f:
            head = f.read(1 << 16)
            end = head.find(b"end_header")
            if not head.startswith(b"ply") or end < 0 or b"format ascii" not in head[:end]:
                return None
            declared = sum(int(m) for m in re.findall(rb"^element\s+\S+\s+(\d+)", head[:end], re.M))
            f.seek(head.index(b"\n", end) + 1)
            present = sum(1 for line in f if line.strip())
        return declared, present, "records (vertices, faces...) in its header"
    if ext == ".off":
        with open(path, encoding="utf-8", errors="replace") as f:
            lines = (s for s in (line.split("#", 1)[0].strip() for line in f) if s)
            first = next(lines, "")
            words = first[3:].split() if first.upper().startswith("OFF") else None
            if words is None:
                return None
            if not words:
                words = next(lines, "").split()
            if len(words) < 2 or not all(w.isdigit() for w in words[:2]):
                return None
            return int(words[0]) + int(words[1]), sum(1 for _ in lines), "vertices and faces in its header"
    if ext == ".pts":
        with open(path, encoding="utf-8", errors="replace") as f:
            lines = (s for s in (line.strip() for line in f) if s and not s.startswith("#"))
            first = next(lines, "").split()
            if len(first) != 1 or not first[0].isdigit():
                return None
            return int(first[0]), sum(1 for _ in lines), "points in its count line"
    return None


def _read_mesh_points(path: Path, ext: str) -> np.ndarray:
    import trimesh

    # trimesh reads point-cloud PLY too. open3d is not a fallback: on a truncated file it returns
    # the declared number of points, partly garbage, without raising.
    loaded = trimesh.load(path, file_type=ext[1:], process=False)
    if isinstance(loaded, trimesh.Scene):
        parts = []
        for node in loaded.graph.nodes_geometry:
            transform, geom_name = loaded.graph[node]
            verts = getattr(loaded.geometry[geom_name], "vertices", None)
            if verts is not None and len(verts):
                parts.append(trimesh.transform_points(np.asarray(verts, np.float64), transform))
        return np.concatenate(parts) if parts else np.zeros((0, 3))
    return np.asarray(loaded.vertices, dtype=np.float64)


def _read_text_points(path: Path) -> np.ndarray:
    # whitespace or comma separated, first 3 columns; '#' comments; PTS may start with a count line
    with open(path, encoding="utf-8") as f:
        lines = [s.replace(",", " ") for s in (line.strip() for line in f) if s and not s.startswith("#")]
    if lines and len(lines[0].split()) == 1:
        lines = lines[1:]
    if not lines:
        return np.zeros((0, 3))
    return np.loadtxt(lines, usecols=(0, 1, 2), ndmin=2, dtype=np.float64)


def _read_npz_points(path: Path) -> np.ndarray:
    with np.load(path, allow_pickle=False) as data:
        if "points" in data.files:
            points = data["points"]
            if points.ndim != 2 or points.shape[1] < 3:
                raise ValueError(f"array 'points' has shape {points.shape}, expected (P, 3)")
            return points[:, :3]
        for name in data.files:
            if data[name].ndim == 2 and data[name].shape[1] == 3:
                return data[name]
        raise ValueError(f"no (P, 3) array among {data.files}; save the points under the name 'points'")


def _validate(points: np.ndarray, path: Path, min_points: int) -> None:
    n = len(points)
    if n == 0:
        raise _error(path, "empty", "the file contains no points (or is not a valid file of its type)",
                     "check the export from the scanner software")
    bad = int((~np.isfinite(points).all(axis=1)).sum())
    if bad:
        raise _error(path, "non_finite", f"{bad} of {n} points have NaN or infinite coordinates",
                     "remove those points (or re-export without invalid pixels) and ingest it again")
    if n < min_points:
        raise _error(path, "too_few_points", f"it has {n} points, fewer than the minimum {min_points}",
                     "re-export the scan at full resolution, or lower the minimum if the scan is usable")


def robust_extent(values: np.ndarray) -> float:
    """Extent of 1-D values between the EXTENT_PERCENTILES (ignores a few outliers)."""
    lo, hi = np.percentile(_bounded(values), EXTENT_PERCENTILES)
    return float(hi - lo)


def _bounded(values: np.ndarray) -> np.ndarray:
    """`values`, or for a scan of more than MAX_REGISTRATION_POINTS points the fixed subsample of them
    (bliss_core.subsample): the percentiles of units, up axis and floor cost the same whatever the size."""
    from .subsample import subsample_points

    return subsample_points(values)


def _pipeline_transform(points: np.ndarray, path: Path, units: str | None, up_axis: str | None,
                        height_range_m: tuple[float, float]):
    if up_axis is None:
        up_axis = max(UP_AXES, key=lambda a: robust_extent(points[:, _AXIS[a]]))
    height = robust_extent(points[:, _AXIS[up_axis]])  # file units
    lo, hi = height_range_m
    if units is None:
        units = next((u for u, s in UNITS.items() if lo <= height * s <= hi), None)
        if units is None:
            raise _error(path, "implausible_size",
                         f"the body height along {up_axis} is {height:.4g} file units, neither "
                         f"{lo}-{hi} (metres) nor {lo * 1000:g}-{hi * 1000:g} (millimetres)",
                         "convert the scan to metres or millimetres, or give the up axis if it is wrong")
    elif not lo <= height * UNITS[units] <= hi:
        raise _error(path, "implausible_size",
                     f"the body height along {up_axis} is {height:.4g} {units}, outside "
                     f"{lo / UNITS[units]:g}-{hi / UNITS[units]:g} {units}",
                     "check the units and up axis you gave, or leave them out to detect them")
    rotation = np.eye(3) if up_axis == "z" else _Y_UP_TO_Z_UP
    linear = UNITS[units] * rotation
    z = points @ linear[2]  # pipeline z of every point
    matrix = np.eye(4)
    matrix[:3, :3] = linear
    matrix[2, 3] = -np.percentile(_bounded(z), FLOOR_PERCENTILE)  # floor at z = 0
    return matrix, units, up_axis


def _error(path: Path, reason: str, what: str, todo: str) -> ScanError:
    return ScanError(f"scan {path}: {what}; {todo}", reason=reason, path=path)


def write_point_cloud_ply(path, points) -> Path:
    """Write (P, 3) points as a binary little-endian float32 PLY, atomically. Returns the path."""
    points = np.ascontiguousarray(points, dtype="<f4")
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"expected (P, 3) points, got shape {points.shape}")
    path = Path(path)
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(points)}\n"
        "property float x\nproperty float y\nproperty float z\nend_header\n"
    ).encode("ascii")
    with atomic_open(path) as f:
        f.write(header)
        f.write(points.tobytes())
    return path
