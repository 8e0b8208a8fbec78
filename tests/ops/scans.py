"""New scan files for inbox tests, made from a workspace's own scans (so they are bodies the round can
register) with other content (a random 90 % of the points, so another sha256)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh


def scan_points(workspace: Path, scan_id: str) -> np.ndarray:
    """(P, 3) points of a stored scan file, as written in the file."""
    path = next((workspace / "scans").glob(f"{scan_id}.*"))
    return np.asarray(trimesh.load(path, process=False).vertices)


def variant(points: np.ndarray, seed: int, keep: float = 0.9) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return points[rng.random(len(points)) < keep]


def ply_bytes(points: np.ndarray) -> bytes:
    """A binary PLY point cloud."""
    header = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(points)}\n"
              "property float x\nproperty float y\nproperty float z\nend_header\n").encode()
    return header + np.ascontiguousarray(points, dtype="<f4").tobytes()


def xyz_bytes(points: np.ndarray, scale: float = 1.0) -> bytes:
    return "\n".join(f"{x:.2f} {y:.2f} {z:.2f}" for x, y, z in points * scale).encode() + b"\n"


def crude_body(seed: int, n: int = 3000) -> np.ndarray:
    """(n, 3) points of a crude person 1.7 m tall (metres, z up): two legs, a torso, a head: it passes the ingest
    rules, including the one-standing-person check (a plain box does not)."""
    rng = np.random.default_rng(seed)
    parts = [((-0.1, 0, 0.4), (0.06, 0.06, 0.4)), ((0.1, 0, 0.4), (0.06, 0.06, 0.4)),
             ((0, 0, 1.12), (0.2, 0.12, 0.33)), ((0, 0, 1.58), (0.08, 0.1, 0.12))]
    return np.concatenate([rng.uniform(-1, 1, (n // 4, 3)) * half + centre for centre, half in parts])
