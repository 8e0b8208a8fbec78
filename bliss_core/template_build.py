"""Build the built-in templates from Anny (the only place a template meets anny): the default `anny-7k` (the
body) and `anny-head` (head and neck, `build_anny_head`). `ensure_template(data_root, name=...)` loads one from
its cache, building it when missing or when its inputs changed.

Steps of `anny-7k` (each a function below):
1. The mean adult in the canonical T-pose; keep Anny's body component (drop eyes and tongue).
2. Quadric decimation to about 6,900 vertices (open3d), once.
3. `from_anny`: each decimated vertex becomes a fixed barycentric point of Anny's surface, so every Anny shape
   in every pose maps exactly into template topology; the template's vertices are that map of the mean body.
4. Skinning weights: Anny's weights through the same map (rows still sum to 1).
5. Joint regressor: least squares over the nearest template vertices of each joint, fitted on the canonical
   T-pose of many sampled adults, with weights summing to 1 (translation-equivariant); error on held-out bodies.
6. The A-pose used to initialize fits.

`anny-head` is Anny's head topology (rig "makehuman-head": 64 bones) without eyeballs and tongue: its largest
component, 4,200 vertices, open at the neck, not decimated (`from_anny` selects vertices); its canonical pose
is Anny's rest pose with the root joint (the neck's base) at the origin, its fits start from that pose, and its
joint regressor is fitted like the body's, on sampled heads.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from bliss_core.errors import TemplateError
from bliss_core.template import DEFAULT_TEMPLATE, Template, load_template, save_template
from bliss_core.template_profile import HEAD, template_names

BUILD_CODE_VERSION = 1  # bump when the build changes what it produces
HEAD_BUILD_CODE_VERSION = 1  # likewise for anny-head


@dataclass(frozen=True)
class TemplateBuildConfig:
    """Inputs of the `anny-7k` build; the template is rebuilt whenever any of them (or anny's version) changes."""

    target_verts: int = 6890  # decimation target (SMPL-sized)
    n_regressor_bodies: int = 1200  # sampled adults the joint regressor is fitted on
    n_holdout_bodies: int = 200  # further adults its error is measured on
    regressor_neighbours: int = 1024  # template vertices each joint is regressed from
    # Ridge on the regressor weights (relative to the data's scale). Without it the weights cancel in large
    # amounts (a row's norm up to 140): 1 mm of vertex noise then moves joints by centimetres. 1e-5 keeps
    # the held-out error under 0.5 mm and the noise gain (row norm) under 5.
    regressor_ridge: float = 1e-5
    seed: int = 20261212
    local_change_scale: float = 0.5
    batch_size: int = 50


@dataclass(frozen=True)
class HeadTemplateBuildConfig:
    """Inputs of the `anny-head` build (rebuilt whenever any of them, or anny's version, changes)."""

    n_regressor_heads: int = 1200  # sampled adult heads the joint regressor is fitted on
    n_holdout_heads: int = 200  # further heads its error is measured on
    regressor_neighbours: int = 1024  # template vertices each joint is regressed from
    regressor_ridge: float = 1e-5  # as the body's (see TemplateBuildConfig)
    seed: int = 20261213
    local_change_scale: float = 0.5
    batch_size: int = 100


def template_path(data_root: Path, name: str = DEFAULT_TEMPLATE) -> Path:
    return Path(data_root) / "templates" / name / "template.npz"


def build_digest(config: TemplateBuildConfig | HeadTemplateBuildConfig, anny_version: str) -> str:
    """16 hex digits keying a build's inputs (the anny-7k digest hashes what it always hashed)."""
    payload = dict(config=asdict(config), anny=anny_version, code=BUILD_CODE_VERSION)
    if isinstance(config, HeadTemplateBuildConfig):
        payload.update(template=HEAD.name, code=HEAD_BUILD_CODE_VERSION)
    blob = json.dumps(payload, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def check_builtin_name(name: str) -> str:
    """`name` if it is a built-in template, else TemplateError saying which exist."""
    if name not in template_names():
        raise TemplateError(f"unknown template {name!r}; the built-in ones are {', '.join(template_names())} "
                            "(a template of your own: pass the path of its .npz)")
    return name


def installed_anny_version() -> str:
    from importlib.metadata import version

    return version("anny")


def ensure_template(data_root: Path, config: TemplateBuildConfig | HeadTemplateBuildConfig | None = None, *,
                    name: str = DEFAULT_TEMPLATE, force: bool = False, log=print) -> tuple[Template, dict, bool]:
    """Load the cached built-in template `name` (`anny-7k` or `anny-head`), building it first if missing or
    if its inputs changed. `config`: the build's inputs (default: that template's defaults).

    Returns (template, manifest, built_now).
    """
    check_builtin_name(name)
    build = build_anny_head if name == HEAD.name else build_anny_7k
    config_type = HeadTemplateBuildConfig if name == HEAD.name else TemplateBuildConfig
    config = config_type() if config is None else config
    if not isinstance(config, config_type):
        raise TemplateError(f"template {name!r} is built from a {config_type.__name__}, got {type(config).__name__}")
    path = template_path(data_root, name)
    digest = build_digest(config, installed_anny_version())
    manifest_path = path.parent / "manifest.json"
    if not force and path.exists() and manifest_path.exists():
        manifest = json.loads(manifest_path.read_text())
        if manifest.get("digest") == digest:
            return load_template(path), manifest, False
        log(f"template inputs changed (digest {manifest.get('digest')} -> {digest}): rebuilding")
    template, manifest = build(config, digest, log=log)
    save_template(template, path, manifest)
    return template, manifest, True


def body_component(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Faces of the largest connected component (Anny's body without eyeballs and tongue)."""
    import trimesh

    adjacency = trimesh.Trimesh(verts, faces, process=False).face_adjacency
    labels = trimesh.graph.connected_component_labels(adjacency, len(faces))
    return faces[labels == np.argmax(np.bincount(labels))]


def decimate(verts: np.ndarray, faces: np.ndarray, target_verts: int) -> tuple[np.ndarray, np.ndarray]:
    """Quadric decimation of a closed genus-0 mesh to `target_verts` vertices (F = 2V - 4)."""
    import open3d as o3d

    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(verts), o3d.utility.Vector3iVector(faces))
    low = mesh.simplify_quadric_decimation(target_number_of_triangles=2 * target_verts - 4)
    low.remove_unreferenced_vertices()
    return np.asarray(low.vertices), np.asarray(low.triangles).astype(np.int64)


def barycentric_map(points: np.ndarray, verts: np.ndarray, faces: np.ndarray, n_cols: int) -> sp.csr_matrix:
    """(len(points), n_cols) sparse matrix: each row the barycentric weights of the closest surface point."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(verts.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    hit = scene.compute_closest_points(o3d.core.Tensor(points.astype(np.float32)))
    tri = faces[hit["primitive_ids"].numpy().astype(np.int64)]
    u, v = hit["primitive_uvs"].numpy().astype(np.float64).T
    bary = np.clip(np.stack([1 - u - v, u, v], axis=1), 0, 1)  # open3d: p = (1-u-v) a + u b + v c
    bary /= bary.sum(1, keepdims=True)
    rows = np.repeat(np.arange(len(points)), 3)
    return sp.csr_matrix((bary.ravel(), (rows, tri.ravel())), shape=(len(points), n_cols))


def fit_joint_regressor(verts: np.ndarray, joints: np.ndarray, mean_verts: np.ndarray, n_neighbours: int,
                        ridge: float) -> sp.csr_matrix:
    """Least-squares joint regressor (J, V), each row summing to exactly 1.

    verts (N, V, 3) and joints (N, J, 3) of N training bodies in the canonical pose. Joint j is regressed from
    its `n_neighbours` nearest vertices of `mean_verts`; with a the nearest one, weights solve
        j - x_a = sum_{v != a} w_v (x_v - x_a),  w_a = 1 - sum w_v,
    so the regressor commutes with translations. A small ridge keeps the cancelling weights bounded.
    """
    n_bodies, n_verts, _ = verts.shape
    tree = cKDTree(mean_verts)
    rows, cols, vals = [], [], []
    for j in range(joints.shape[1]):
        _, nbr = tree.query(joints.mean(0)[j], k=n_neighbours)
        anchor, rest = nbr[0], nbr[1:]
        x = (verts[:, rest] - verts[:, anchor, None]).transpose(0, 2, 1).reshape(-1, len(rest))  # (N*3, K-1)
        y = (joints[:, j] - verts[:, anchor]).reshape(-1)  # (N*3,)
        gram = x.T @ x
        gram[np.diag_indices_from(gram)] += ridge * np.trace(gram) / len(rest)
        w = np.linalg.solve(gram, x.T @ y)
        rows += [j] * n_neighbours
        cols += [anchor, *rest]
        vals += [1.0 - w.sum(), *w]
    return sp.csr_matrix((vals, (rows, cols)), shape=(joints.shape[1], n_verts))


def a_pose(bone_names: list[str], arm_down_deg: float = 45.0, leg_out_deg: float = 6.0) -> np.ndarray:
    """Pose vector of the A-pose: upper arms rotated down from horizontal, legs slightly apart."""
    rot = np.zeros((len(bone_names), 3))
    rot[bone_names.index("upperarm01.L"), 1] = np.radians(arm_down_deg)  # about +y: +x arm goes down
    rot[bone_names.index("upperarm01.R"), 1] = -np.radians(arm_down_deg)
    rot[bone_names.index("upperleg01.L"), 1] = -np.radians(leg_out_deg)  # left leg towards +x
    rot[bone_names.index("upperleg01.R"), 1] = np.radians(leg_out_deg)
    return np.concatenate([rot.ravel(), np.zeros(3)])


def canonical_bodies(bodies, shapes, from_anny: sp.csr_matrix, batch_size: int, log=print):
    """Canonical T-pose template vertices (N, V, 3) and Anny joints (N, J, 3) of many bodies, in batches."""
    verts, joints = [], []
    for start in range(0, len(shapes), batch_size):
        c = bodies.canonical(shapes.subset(slice(start, start + batch_size)))
        verts += [from_anny @ v for v in c["verts"]]
        joints.append(c["joints"])
        log(f"  canonical bodies {min(start + batch_size, len(shapes))}/{len(shapes)}")
    return np.stack(verts), np.concatenate(joints)


def build_anny_7k(config: TemplateBuildConfig, digest: str, log=print) -> tuple[Template, dict]:
    from bliss_core.anny_body import AnnyBodies

    timings = {}
    t0 = time.perf_counter()
    bodies = AnnyBodies()
    timings["load_anny_s"] = time.perf_counter() - t0

    t = time.perf_counter()
    mean = bodies.canonical(bodies.mean_adult())["verts"][0]
    faces = body_component(mean, bodies.faces)
    low_verts, low_faces = decimate(mean, faces, config.target_verts)
    from_anny = barycentric_map(low_verts, mean, faces, bodies.n_verts)
    verts = from_anny @ mean
    weights = from_anny @ bodies.dense_weights
    timings["decimate_map_s"] = time.perf_counter() - t
    log(f"decimated Anny's body ({len(np.unique(faces))} vertices) to {len(verts)} vertices, {len(low_faces)} faces")

    t = time.perf_counter()
    n_fit, n_test = config.n_regressor_bodies, config.n_holdout_bodies
    shapes = bodies.sample_shapes(n_fit + n_test, config.seed, config.local_change_scale)
    all_verts, all_joints = canonical_bodies(bodies, shapes, from_anny, config.batch_size, log=log)
    timings["sample_bodies_s"] = time.perf_counter() - t
    t = time.perf_counter()
    regressor = fit_joint_regressor(all_verts[:n_fit], all_joints[:n_fit], verts, config.regressor_neighbours,
                                    config.regressor_ridge)
    timings["fit_regressor_s"] = time.perf_counter() - t
    regressor_figures = _regressor_heldout(regressor, all_verts[n_fit:], all_joints[n_fit:], log)

    template = Template(
        name=DEFAULT_TEMPLATE, verts=verts, faces=low_faces, weights=weights, joint_regressor=regressor,
        bone_names=tuple(bodies.bone_labels), parents=bodies.bone_parents, a_pose=a_pose(bodies.bone_labels),
        from_anny=from_anny, digest=digest)
    timings["total_s"] = time.perf_counter() - t0
    manifest = dict(
        name=DEFAULT_TEMPLATE, digest=digest, anny_version=bodies.version, config=asdict(config),
        n_verts=len(verts), n_faces=len(low_faces), n_joints=len(bodies.bone_labels),
        **regressor_figures,
        decimation_offset_mm=_offset_mm(low_verts, verts), timings=timings,
        built_at=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
    return template, manifest


def head_component(verts: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(kept, faces): the Anny vertices of the largest connected component (the head without eyeballs and
    tongue) in their order, and its faces re-indexed into them."""
    component = body_component(verts, faces)
    kept = np.unique(component)
    new_index = np.full(len(verts), -1, dtype=np.int64)
    new_index[kept] = np.arange(len(kept))
    return kept, new_index[component]


def build_anny_head(config: HeadTemplateBuildConfig, digest: str, log=print) -> tuple[Template, dict]:
    """The `anny-head` template (see the module doc); the steps of `build_anny_7k` without decimation."""
    from bliss_core.anny_body import AnnyBodies

    timings = {}
    t0 = time.perf_counter()
    heads = AnnyBodies("head")
    timings["load_anny_s"] = time.perf_counter() - t0

    mean = heads.canonical(heads.mean_adult())["verts"][0]
    kept, faces = head_component(mean, heads.faces)
    # from_anny selects the kept vertices: template verts = from_anny @ Anny verts, exactly
    from_anny = sp.csr_matrix((np.ones(len(kept)), (np.arange(len(kept)), kept)), shape=(len(kept), heads.n_verts))
    verts = from_anny @ mean
    weights = from_anny @ heads.dense_weights
    log(f"Anny's head: kept its largest component, {len(verts)} of {heads.n_verts} vertices, {len(faces)} faces")

    t = time.perf_counter()
    n_fit, n_test = config.n_regressor_heads, config.n_holdout_heads
    shapes = heads.sample_shapes(n_fit + n_test, config.seed, config.local_change_scale)
    all_verts, all_joints = canonical_bodies(heads, shapes, from_anny, config.batch_size, log=log)
    timings["sample_heads_s"] = time.perf_counter() - t
    t = time.perf_counter()
    regressor = fit_joint_regressor(all_verts[:n_fit], all_joints[:n_fit], verts,
                                    min(config.regressor_neighbours, len(verts)), config.regressor_ridge)
    timings["fit_regressor_s"] = time.perf_counter() - t
    regressor_figures = _regressor_heldout(regressor, all_verts[n_fit:], all_joints[n_fit:], log)

    n_joints = len(heads.bone_labels)
    template = Template(
        name=HEAD.name, verts=verts, faces=faces, weights=weights, joint_regressor=regressor,
        bone_names=tuple(heads.bone_labels), parents=heads.bone_parents, a_pose=np.zeros(n_joints * 3 + 3),
        from_anny=from_anny, digest=digest)
    timings["total_s"] = time.perf_counter() - t0
    manifest = dict(
        name=HEAD.name, digest=digest, anny_version=heads.version, config=asdict(config),
        n_verts=len(verts), n_faces=len(faces), n_joints=n_joints, n_anny_verts=heads.n_verts,
        **regressor_figures,
        timings=timings, built_at=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
    return template, manifest


def _regressor_heldout(regressor, verts: np.ndarray, joints: np.ndarray, log) -> dict:
    """The manifest's figures of a joint regressor on held-out bodies (verts (N, V, 3), joints (N, J, 3)):
    error mean / p99 / max in mm and the largest noise gain of a row; the mean and worst go to `log`."""
    err = np.linalg.norm(np.stack([regressor @ v for v in verts]) - joints, axis=-1)
    log(f"joint regressor: held-out mean error {err.mean() * 1000:.3f} mm, worst {err.max() * 1000:.2f} mm")
    return dict(regressor_heldout_mean_mm=float(err.mean() * 1000),
                regressor_heldout_p99_mm=float(np.percentile(err, 99) * 1000),
                regressor_heldout_max_mm=float(err.max() * 1000),
                regressor_noise_gain_max=float(np.sqrt(np.asarray(regressor.multiply(regressor).sum(1))).max()))


def _offset_mm(decimated: np.ndarray, mapped: np.ndarray) -> dict:
    d = np.linalg.norm(decimated - mapped, axis=1) * 1000
    return dict(mean=float(d.mean()), p99=float(np.percentile(d, 99)), max=float(d.max()))


def load_or_build(data_root: Path, name: str = DEFAULT_TEMPLATE) -> Template:
    """The built-in template `name`, building it on first use."""
    return ensure_template(Path(data_root), name=name)[0]


def resolve_template_file(template: str | None, data_root: Path, name: str = DEFAULT_TEMPLATE) -> str:
    """Path of the template file: `template` (a built-in template's name, or a .npz path), or the built-in
    template `name` under `data_root` (built on first use). A workspace's rounds pass its template's name
    (`workspace.workspace_template`); the template a round uses must carry that name (`round_steps.start_round`)."""
    from bliss_core.errors import WorkspaceError

    if template in template_names():
        template, name = None, template
    if template:
        path = Path(template)
        if not path.is_file():
            raise WorkspaceError(f"template file {path} does not exist; build it with `bliss template build` "
                                 "or pass the path of a template .npz")
        return str(path.resolve())
    path = template_path(data_root, check_builtin_name(name))
    if not path.is_file():
        from bliss_core.anny_body import default_cache_dirs

        default_cache_dirs(Path(data_root) / "cache")
        ensure_template(data_root, name=name)
    return str(path.resolve())
