"""Evaluation metrics against ground truth (metres in, centimetres out).

- `v2v_cm`: mean vertex-to-vertex distance between a predicted registration and the ground truth, both in
  template topology, as they stand ("raw": a shift of the whole body counts).
- `v2v_centred_cm`: the same after centring each on its vertex centroid: the paper's v2v (the public BLiSS
  evaluation mean-centres prediction and truth). The headline figure of every evaluation.
- `posed_v2v_cm`: v2v between a posed registration (pipeline frame) and the true posed body as the synthetic
  truth stores it (the scan file's frame and units), compared in the pipeline frame: every posed comparison
  goes through it, so none forgets the ingest's change of frame (a floor shift of ~2 cm on synthetic scans).
- `normal_tangential_cm`: the centred per-vertex error split along the true vertex normals (what a
  distance-to-surface term can see) and across them (sliding along the surface, which it cannot).
- `body_regions`: a body-part label per template vertex (head, torso, arms, hands, legs, feet) from the
  skinning weights, for per-region errors.
- `v2v_area_weighted_cm`: the same, each vertex weighted by its share of the ground-truth surface (one third
  of the area of each adjacent face), so that densely meshed regions (face, hands) do not dominate.
- `v2p_cm`: mean distance from each predicted vertex to the ground-truth surface (the paper's v2p); it
  ignores sliding along the surface, so v2p <= v2v.
- `per_vertex_error_cm`, `per_vertex_surface_error_cm`: the per-vertex values behind them (heat maps).

Point-to-surface distances use open3d's `RaycastingScene.compute_distance` (float32; the coordinates are
centred on the ground truth first so the float32 rounding is ~1e-7 m for body-sized meshes). The `_naive`
twins are slow, obviously-correct references for tests.

Dimension letters: V vertices, F faces.
"""

from __future__ import annotations

import numpy as np

from bliss_core.chamfer import as_points
from bliss_core.errors import ConfigError

__all__ = [
    "REGIONS",
    "body_regions",
    "normal_tangential_cm",
    "per_vertex_error_cm",
    "posed_v2v_cm",
    "rotation_to_truth",
    "per_vertex_surface_error_cm",
    "per_vertex_surface_error_cm_naive",
    "v2p_cm",
    "v2p_cm_naive",
    "v2v_area_weighted_cm",
    "v2v_area_weighted_cm_naive",
    "v2v_centred_cm",
    "v2v_cm",
    "v2v_cm_naive",
    "vertex_areas",
]

_M_TO_CM = 100.0


def _check_pair(pred, truth) -> tuple[np.ndarray, np.ndarray]:
    p = as_points(pred, "pred")
    t = as_points(truth, "truth")
    if p.shape != t.shape:
        raise ConfigError(f"pred and truth must have the same shape (same template topology), got {p.shape} "
                          f"and {t.shape}; register both to the same template first.")
    return p, t


def _check_faces(faces, n_verts: int) -> np.ndarray:
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] == 0:
        raise ConfigError(f"faces must have shape (F, 3) with F >= 1 (triangles), got shape {f.shape}.")
    if not np.issubdtype(f.dtype, np.integer):
        if not (np.issubdtype(f.dtype, np.floating) and np.all(np.isfinite(f)) and np.all(f == np.round(f))):
            raise ConfigError(f"faces must hold integer vertex indices, got dtype {f.dtype}.")
    f = f.astype(np.int64)
    if f.min() < 0 or f.max() >= n_verts:
        raise ConfigError(f"faces index vertices in [{f.min()}, {f.max()}] but the mesh has {n_verts} vertices; "
                          "faces and vertices must come from the same mesh.")
    return f


def per_vertex_error_cm(pred, truth) -> np.ndarray:
    """(V,) distance in cm between corresponding vertices of `pred` (V, 3) and `truth` (V, 3), metres."""
    p, t = _check_pair(pred, truth)
    return np.linalg.norm(p - t, axis=1) * _M_TO_CM


def v2v_cm(pred, truth) -> float:
    """Mean vertex-to-vertex distance in cm between `pred` (V, 3) and `truth` (V, 3), both in metres and in
    the same vertex order."""
    return float(per_vertex_error_cm(pred, truth).mean())


def v2v_centred_cm(pred, truth) -> float:
    """The paper's v2v: mean vertex-to-vertex distance in cm after centring `pred` (V, 3) and `truth` (V, 3)
    (metres, same vertex order) on their own vertex centroids, so a shift of the whole body does not count."""
    p, t = _check_pair(pred, truth)
    return v2v_cm(p - p.mean(axis=0), t - t.mean(axis=0))


def rotation_to_truth(pred, truth) -> tuple[float, float]:
    """(the paper's v2v in cm after the rotation about the centroid that best aligns `pred` with `truth`, that
    rotation's angle in degrees); pred, truth (V, 3) metres, same vertex order. What one rotation of the whole
    canonical body explains of its centred error: a rotation the scan cannot show, since rotating a canonical
    body and conjugating every joint rotation by it poses to the same body (least squares, Kabsch)."""
    p, t = _check_pair(pred, truth)
    p, t = p - p.mean(axis=0), t - t.mean(axis=0)
    u, _, vt = np.linalg.svd(p.T @ t)
    flip = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])  # a rotation, never a reflection
    rotation = u @ flip @ vt  # p @ rotation is closest to t
    angle = np.degrees(np.arccos(np.clip((np.trace(rotation) - 1.0) / 2.0, -1.0, 1.0)))
    return v2v_cm(p @ rotation, t), float(angle)


def posed_v2v_cm(posed, scan, truth_posed) -> float:
    """v2v in cm of a posed registration `posed` (V, 3; pipeline frame, metres: what `register_points`
    returns) against `truth_posed` (V, 3) in the frame and units of the scan's file (as synthetic truth is
    stored); `scan` is the `scan_io.Scan` the registration came from (its `to_pipeline` maps file to
    pipeline)."""
    return v2v_cm(posed, scan.into_pipeline(np.asarray(truth_posed, np.float64)))


def normal_tangential_cm(pred, truth, faces) -> tuple[float, float]:
    """(normal, tangential) mean centred error in cm: each vertex's error e = (pred - its centroid) - (truth -
    its centroid) split into |e . n| along the true unit vertex normal n and |e - (e . n) n| across it.
    pred, truth (V, 3) metres; faces (F, 3) of the truth mesh."""
    p, t = _check_pair(pred, truth)
    f = _check_faces(faces, t.shape[0])
    from bliss_core.fit_model import vertex_normals

    e = (p - p.mean(axis=0)) - (t - t.mean(axis=0))  # (V, 3)
    n = vertex_normals(t, f)  # (V, 3) unit, area-weighted
    along = np.einsum("vi,vi->v", e, n)  # (V,)
    return (float(np.abs(along).mean() * _M_TO_CM),
            float(np.linalg.norm(e - along[:, None] * n, axis=1).mean() * _M_TO_CM))


REGIONS = ("head", "torso", "arms", "hands", "legs", "feet")
"""Body-part names of `body_regions`, in label order."""

_REGION_OF_BONE = (  # the first prefix a bone name starts with decides its region
    (("neck", "head", "eye", "jaw", "tongue"), "head"),
    (("wrist", "finger", "metacarpal", "thumb"), "hands"),
    (("shoulder", "upperarm", "lowerarm"), "arms"),
    (("foot", "toe"), "feet"),
    (("upperleg", "lowerleg"), "legs"),
    (("root", "pelvis", "spine", "clavicle", "breast"), "torso"),
)


def body_regions(bone_names, weights) -> np.ndarray:
    """(V,) index into `REGIONS` of each vertex: the region of the bone with its largest skinning weight.
    bone_names: J names of the template's skeleton; weights (V, J). Unknown bone names count as torso."""
    region = []
    for name in bone_names:
        region.append(next((REGIONS.index(r) for prefixes, r in _REGION_OF_BONE if name.startswith(prefixes)),
                           REGIONS.index("torso")))
    return np.asarray(region)[np.asarray(weights).argmax(axis=1)]


def vertex_areas(verts, faces) -> np.ndarray:
    """(V,) area per vertex in m^2: one third of the area of each face around it (0 for unused vertices).

    Args: verts (V, 3) metres; faces (F, 3) vertex indices.
    """
    v = as_points(verts, "verts")
    f = _check_faces(faces, v.shape[0])
    return _vertex_areas(v, f)


def _vertex_areas(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    tri = v[f]  # (F, 3 corners, 3 xyz)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)  # (F,)
    # each corner of face f receives area[f] / 3: flatten (F, 3) corner indices, repeat areas per corner
    return np.bincount(f.ravel(), weights=np.repeat(area / 3.0, 3), minlength=v.shape[0])


def v2v_area_weighted_cm(pred, truth, faces) -> float:
    """Area-weighted mean vertex-to-vertex distance in cm: sum_i a_i |pred_i - truth_i| / sum_i a_i, with a_i
    the vertex area of the ground-truth mesh (`truth` (V, 3) metres, `faces` (F, 3))."""
    p, t = _check_pair(pred, truth)
    f = _check_faces(faces, t.shape[0])
    w = _vertex_areas(t, f)
    total = w.sum()
    if not total > 0:
        raise ConfigError("the ground-truth mesh has zero surface area (all faces degenerate); "
                          "area weighting is undefined: use v2v_cm instead.")
    return float((w * np.linalg.norm(p - t, axis=1)).sum() / total) * _M_TO_CM


def per_vertex_surface_error_cm(pred, truth_verts, truth_faces) -> np.ndarray:
    """(V,) distance in cm from each predicted vertex (pred (V', 3), metres, any count) to the ground-truth
    surface (truth_verts (V, 3) metres, truth_faces (F, 3)): unsigned, to the closest point of any triangle."""
    p = as_points(pred, "pred")
    tv = as_points(truth_verts, "truth_verts")
    tf = _check_faces(truth_faces, tv.shape[0])
    import open3d as o3d  # lazy: heavy import, and needs the system library libusb-1.0

    centre = tv.mean(axis=0)  # centring keeps float32 rounding at ~1e-7 m
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.ascontiguousarray(tv - centre, dtype=np.float32)),
        o3d.core.Tensor(np.ascontiguousarray(tf, dtype=np.uint32)),
    )
    query = o3d.core.Tensor(np.ascontiguousarray(p - centre, dtype=np.float32))
    dist = scene.compute_distance(query).numpy().astype(np.float64)
    return dist * _M_TO_CM


def v2p_cm(pred, truth_verts, truth_faces) -> float:
    """Mean distance in cm from the predicted vertices (V', 3) to the ground-truth surface (see
    `per_vertex_surface_error_cm`)."""
    return float(per_vertex_surface_error_cm(pred, truth_verts, truth_faces).mean())


# ----------------------------------------------------------------------------------------------------
# Naive twins (test oracles)


def v2v_cm_naive(pred, truth) -> float:
    """Loop-over-vertices twin of `v2v_cm`."""
    p, t = _check_pair(pred, truth)
    return sum(float(np.sqrt(sum((p[i, c] - t[i, c]) ** 2 for c in range(3)))) for i in range(len(p))) / len(p) * 100


def v2v_area_weighted_cm_naive(pred, truth, faces) -> float:
    """Loop-over-faces twin of `v2v_area_weighted_cm` (Heron's formula for the face areas)."""
    p, t = _check_pair(pred, truth)
    f = _check_faces(faces, t.shape[0])
    w = np.zeros(len(t))
    for a, b, c in f:
        la, lb, lc = (np.linalg.norm(t[b] - t[c]), np.linalg.norm(t[a] - t[c]), np.linalg.norm(t[a] - t[b]))
        s = 0.5 * (la + lb + lc)
        area = np.sqrt(max(s * (s - la) * (s - lb) * (s - lc), 0.0))
        for i in (a, b, c):
            w[i] += area / 3
    d = np.array([np.linalg.norm(p[i] - t[i]) for i in range(len(p))])
    return float((w * d).sum() / w.sum()) * 100


def _point_segment_distance(q: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(Q, F) distance from points q (Q, 3) to segments a-b (F, 3)."""
    ab = b - a  # (F, 3)
    denom = np.maximum((ab * ab).sum(-1), 1e-300)  # (F,)
    s = np.clip(((q[:, None, :] - a[None]) * ab[None]).sum(-1) / denom, 0.0, 1.0)  # (Q, F) segment parameter
    closest = a[None] + s[..., None] * ab[None]  # (Q, F, 3)
    return np.linalg.norm(q[:, None, :] - closest, axis=-1)


def per_vertex_surface_error_cm_naive(pred, truth_verts, truth_faces, chunk: int = 64) -> np.ndarray:
    """Brute-force twin of `per_vertex_surface_error_cm` (every point against every face, float64).

    The closest point of a triangle is either the projection onto its plane (if that lies inside the
    triangle) or the closest point of one of its three edges; the distance is the minimum over both cases.
    """
    p = as_points(pred, "pred")
    tv = as_points(truth_verts, "truth_verts")
    tf = _check_faces(truth_faces, tv.shape[0])
    a, b, c = tv[tf[:, 0]], tv[tf[:, 1]], tv[tf[:, 2]]  # (F, 3) each
    n = np.cross(b - a, c - a)  # (F, 3) unnormalised normals
    n_len = np.linalg.norm(n, axis=1)
    ok = n_len > 1e-300  # degenerate faces: edges only
    n_unit = np.where(ok[:, None], n / np.where(ok, n_len, 1.0)[:, None], 0.0)
    out = np.empty(len(p))
    for start in range(0, len(p), chunk):
        q = p[start:start + chunk]  # (Q, 3)
        h = ((q[:, None, :] - a[None]) * n_unit[None]).sum(-1)  # (Q, F) signed height above the plane
        foot = q[:, None, :] - h[..., None] * n_unit[None]  # (Q, F, 3) projection onto the plane
        # inside test: the foot is on the inner side of all three edges (same sign as the normal)
        inside = np.broadcast_to(ok[None], h.shape).copy()
        for u, w in ((a, b), (b, c), (c, a)):
            inside &= (np.cross(w - u, foot - u[None]) * n[None]).sum(-1) >= 0
        d_plane = np.where(inside, np.abs(h), np.inf)
        d_edges = np.minimum(np.minimum(_point_segment_distance(q, a, b), _point_segment_distance(q, b, c)),
                             _point_segment_distance(q, c, a))
        out[start:start + chunk] = np.minimum(d_plane, d_edges).min(axis=1)
    return out * 100


def v2p_cm_naive(pred, truth_verts, truth_faces) -> float:
    """Brute-force twin of `v2p_cm`."""
    return float(per_vertex_surface_error_cm_naive(pred, truth_verts, truth_faces).mean())
