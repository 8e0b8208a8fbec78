"""Synthetic scan collections ("synthetic CAESAR") with ground truth.

Each scan: a realistic adult from Anny (calibrated phenotypes + symmetric local changes), in a perturbed
A-pose facing a random direction, standing on the floor, captured by the virtual 4-tower scanner. Its ground
truth, in template topology, goes to `truth/<scan_id>.npz`: the canonical registration, the posed registration
(in the frame of the scan file as written), the pose vector, phenotypes and local changes.

Scans are assigned to the splits of the method (registered_pca, registered_deform, eval, unregistered);
scans of the two registered splits also get a `manual` row in the `registrations` table: in a real
collection an artist would have made them.

A collection for the `anny-head` template (the workspace's template decides) is a head collection: Anny's
head and neck with realistic face shapes (the same calibrated phenotypes and local changes, 142 of which move
the head), held almost still (`HeadPoseSampling`), captured by the head scanner (`scanner_config.HEAD_SCANNER`);
its presets (`HEAD_PRESETS`) have the body presets' split sizes with fewer points per scan.

Generation is deterministic for a seed (scan i depends only on (seed, i)) and resumable: scans already
recorded in the workspace are kept and skipped.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bliss_core import skinning
from bliss_core.errors import ConfigError
from bliss_core.template import Template
from bliss_core.template_profile import profile_of

SPLITS = ("registered_pca", "registered_deform", "eval", "unregistered")


@dataclass(frozen=True)
class SynthPreset:
    """Sizes of a synthetic collection: scans per split, and points per scan."""

    registered_pca: int
    registered_deform: int
    eval: int
    unregistered: int
    target_points: int

    def split_sizes(self) -> dict[str, int]:
        return {s: getattr(self, s) for s in SPLITS}

    @property
    def n_scans(self) -> int:
        return sum(self.split_sizes().values())


PRESETS = {
    "tiny": SynthPreset(12, 4, 4, 6, 20_000),  # tests: 26 scans of 20k points (k <= 11 needs 12 for the PCA)
    "small": SynthPreset(20, 20, 30, 100, 100_000),  # the demo
    "paper": SynthPreset(100, 100, 229, 800, 100_000),  # the paper's protocol (Table 2)
}


@dataclass(frozen=True)
class PoseSampling:
    """Realistic scan poses around the A-pose (degrees; normal spreads unless said otherwise)."""

    arm_down_mean: float = 45.0
    arm_down_sd: float = 5.0
    shoulder_sd: float = 6.0  # per axis, on top of the arm-down angle
    elbow_flexion_sd: float = 8.0  # |N(0, sd)|, forearm bending forward
    leg_out_mean: float = 6.0
    hip_sd: tuple[float, float, float] = (4.0, 2.0, 3.0)  # per axis
    knee_flexion_sd: float = 4.0  # |N(0, sd)|, shin bending backward
    spine_sd: float = 2.0  # per axis, for each spine, neck and head bone
    placement_sd_m: float = 0.05  # horizontal offset of the body from the scanner's axis


HEAD_PRESETS = {
    "tiny": SynthPreset(12, 4, 4, 6, 8_000),  # tests
    "small": SynthPreset(20, 20, 30, 100, 30_000),  # the demo (`bliss demo --template anny-head`)
    "paper": SynthPreset(100, 100, 229, 800, 30_000),  # the paper's protocol on heads
}


@dataclass(frozen=True)
class HeadPoseSampling:
    """Head-scanner poses: a person seated in the ring, facing it, holding still (degrees; normal spreads)."""

    yaw_sd: float = 10.0  # of the whole head and neck about the vertical
    neck_sd: float = 3.0  # per axis, for each of the three neck bones
    head_sd: float = 4.0  # per axis
    jaw_open_sd: float = 1.5  # |N(0, sd)|: the mouth a little open or closed
    placement_sd_m: float = 0.01  # horizontal offset of the head from the scanner's axis


def preset(name: str, subject: str = "body") -> SynthPreset:
    """The preset `name` of a body collection, or of a head collection (`subject` "head")."""
    presets = HEAD_PRESETS if subject == "head" else PRESETS
    if name not in presets:
        raise ConfigError(f"unknown synthetic preset {name!r}; choose one of {', '.join(presets)}")
    return presets[name]


def split_of(index: int, sizes: dict[str, int]) -> str:
    for split in SPLITS:
        if index < sizes[split]:
            return split
        index -= sizes[split]
    raise IndexError(index)


def scan_id_of(index: int) -> str:
    return f"scan-{index:05d}"


def sample_pose(bone_names, rng: np.random.Generator, p: PoseSampling = PoseSampling()) -> np.ndarray:
    """A perturbed A-pose with a random facing direction (yaw about z, any angle), as a pose vector.

    Rotations are about canonical axes (see `skinning`); small perturbations are added to the axis-angle
    vectors, which is accurate enough for sampling.
    """
    rot = np.zeros((len(bone_names), 3))
    idx = bone_names.index
    deg = np.radians
    rot[idx("root"), 2] = rng.uniform(-np.pi, np.pi)
    for side, s in (("L", 1.0), ("R", -1.0)):
        # left arm lies along +x: +y rotation lowers it; the right arm mirrors (see template_build.a_pose)
        rot[idx(f"upperarm01.{side}")] = [0.0, s * deg(rng.normal(p.arm_down_mean, p.arm_down_sd)), 0.0]
        rot[idx(f"upperarm01.{side}")] += deg(rng.normal(0.0, p.shoulder_sd, 3))
        rot[idx(f"lowerarm01.{side}"), 2] = -s * deg(abs(rng.normal(0.0, p.elbow_flexion_sd)))
        rot[idx(f"upperleg01.{side}")] = [0.0, -s * deg(p.leg_out_mean), 0.0]
        rot[idx(f"upperleg01.{side}")] += deg(rng.normal(0.0, p.hip_sd))
        rot[idx(f"lowerleg01.{side}"), 0] = deg(abs(rng.normal(0.0, p.knee_flexion_sd)))
    for bone in ("spine01", "spine02", "spine03", "spine04", "spine05", "neck01", "neck02", "neck03", "head"):
        rot[idx(bone)] = deg(rng.normal(0.0, p.spine_sd, 3))
    return skinning.pack_pose(rot, np.zeros(3))


def sample_head_pose(bone_names, rng: np.random.Generator, p: HeadPoseSampling = HeadPoseSampling()) -> np.ndarray:
    """A head-scanner pose (see `HeadPoseSampling`) as a pose vector; the face's expression bones stay still."""
    rot = np.zeros((len(bone_names), 3))
    idx = bone_names.index
    deg = np.radians
    rot[idx("root"), 2] = deg(rng.normal(0.0, p.yaw_sd))
    for bone in ("neck01", "neck02", "neck03"):
        rot[idx(bone)] = deg(rng.normal(0.0, p.neck_sd, 3))
    rot[idx("head")] = deg(rng.normal(0.0, p.head_sd, 3))
    rot[idx("jaw"), 0] = deg(abs(rng.normal(0.0, p.jaw_open_sd)))  # +x rotation lowers the chin
    return skinning.pack_pose(rot, np.zeros(3))


def global_transforms(pose: np.ndarray, joints: np.ndarray, parents) -> np.ndarray:
    """(1, J, 4, 4) world transforms of the bones for a pose vector (J*3 + 3) and canonical joints (J, 3)."""
    import torch

    aa, transl = skinning.unpack_pose(torch.as_tensor(pose[None]), len(parents))
    a = skinning.forward_kinematics(skinning.axis_angle_to_matrix(aa), torch.as_tensor(joints[None]), parents, transl)
    return a.numpy()


def place_on_floor(verts: np.ndarray, rng: np.random.Generator, sd_m: float) -> np.ndarray:
    """Translation that puts the lowest vertex on z=0 and the body near the scanner axis (random offset)."""
    centre = 0.5 * (verts.min(0) + verts.max(0))
    offset = rng.normal(0.0, sd_m, 2)
    return np.array([offset[0] - centre[0], offset[1] - centre[1], -verts[:, 2].min()])


@dataclass
class SynthBody:
    """Everything generated for one scan before it is written."""

    scan_id: str
    split: str
    points: np.ndarray  # (P, 3) float32, metres, z up, on the floor
    canonical_verts: np.ndarray  # (V, 3) template topology
    posed_verts: np.ndarray  # (V, 3) template topology, in the frame of `points`
    pose: np.ndarray  # (J*3+3,)
    phenotypes: np.ndarray
    local_changes: np.ndarray
    scan_seconds: float


class SynthGenerator:
    """Generates the scans of one collection (anny loaded once, bodies in small batches)."""

    def __init__(self, template: Template, preset: SynthPreset, seed: int, scanner_config=None,
                 pose_sampling: PoseSampling | HeadPoseSampling | None = None):
        """The template's profile decides the subject (a body or a head), hence the Anny model, the pose
        sampling (default `PoseSampling` or `HeadPoseSampling`) and the scanner (default the 4-tower body
        scanner or `HEAD_SCANNER`, at the preset's point count)."""
        import dataclasses

        from bliss_core.anny_body import AnnyBodies
        from bliss_core.scanner_config import HEAD_SCANNER, ScannerConfig
        from bliss_core.template_build import body_component

        subject = profile_of(template.name).subject
        self.template, self.preset, self.seed = template, preset, seed
        self.sample_pose = sample_head_pose if subject == "head" else sample_pose
        self.pose_sampling = pose_sampling or (HeadPoseSampling() if subject == "head" else PoseSampling())
        self.bodies = AnnyBodies(subject)
        self.scanner_config = scanner_config or (
            dataclasses.replace(HEAD_SCANNER, target_points=preset.target_points) if subject == "head"
            else ScannerConfig(target_points=preset.target_points))
        self.shapes = self.bodies.sample_shapes(preset.n_scans, seed)
        mean = self.bodies.canonical(self.bodies.mean_adult())["verts"][0]
        self.scan_faces = body_component(mean, self.bodies.faces)  # scan the body (or head), not the eyeballs

    def generate(self, indices: list[int]) -> list[SynthBody]:
        from bliss_core.scanner import scan_mesh

        shapes = self.shapes.subset(np.asarray(indices))
        canon = self.bodies.canonical(shapes)
        out = []
        for k, i in enumerate(indices):
            rng = np.random.default_rng([self.seed, i])
            pose = self.sample_pose(list(self.template.bone_names), rng, self.pose_sampling)
            transforms = global_transforms(pose, canon["joints"][k], self.template.parents)
            posed_anny = self.bodies.posed(shapes.subset([k]), canon["bone_poses"][k:k + 1], transforms)[0]
            shift = place_on_floor(posed_anny, rng, self.pose_sampling.placement_sd_m)
            pose[-3:] += shift  # a root translation moves every bone alike
            posed_anny = posed_anny + shift
            t = time.perf_counter()
            scan = scan_mesh(posed_anny, self.scan_faces, self.scanner_config, rng)
            out.append(SynthBody(
                scan_id=scan_id_of(i), split=split_of(i, self.preset.split_sizes()), points=scan.points,
                canonical_verts=self.template.from_anny @ canon["verts"][k],
                posed_verts=self.template.from_anny @ posed_anny, pose=pose,
                phenotypes=shapes.phenotypes[k], local_changes=shapes.local_changes[k],
                scan_seconds=time.perf_counter() - t))
        return out


def save_truth(path: Path, body: SynthBody) -> None:
    """Ground truth of one scan, written atomically."""
    from bliss_core.tables import atomic_open

    with atomic_open(path) as f:
        np.savez(f, canonical_verts=body.canonical_verts.astype(np.float32),
                 posed_verts=body.posed_verts.astype(np.float32), pose=body.pose.astype(np.float64),
                 phenotypes=body.phenotypes, local_changes=body.local_changes, split=np.array(body.split))


def load_truth(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


STAGING = ".synth-staging"
"""A workspace's folder for scans being synthesized: there while `synthesize_collection` runs, and left behind
when it was interrupted."""


def synthesis_interrupted(root: Path) -> bool:
    """Whether `synthesize_collection` was stopped before it finished in workspace `root` (run it again to
    complete the collection)."""
    return (Path(root) / STAGING).is_dir()


def synthesize_collection(root: Path, template: Template, preset_name: str, seed: int, *, batch_size: int = 8,
                          progress: bool = True, log=print) -> dict:
    """Generate (or complete) a synthetic collection in workspace `root`; returns a summary.

    Scans already recorded in the workspace's `scans` table are kept; the others are generated, their truth
    written, their file ingested like any user scan (so the same validation, digests and table rows apply),
    and the registered splits' manual registrations recorded.
    """
    from tqdm import tqdm

    from bliss_core import tables
    from bliss_core.scan_io import write_point_cloud_ply
    from bliss_core.report import render_scans_png
    from bliss_core.ingest import ingest_files
    from bliss_core.workspace import Workspace

    sizes = preset(preset_name, profile_of(template.name).subject)
    ws = Workspace.create(root, template=template.name)  # an existing workspace must use this template
    done = set(tables.read_table(ws.table_path("scans"), tables.SCANS).query("status == 'ok'")["scan_id"])
    todo = [i for i in range(sizes.n_scans) if scan_id_of(i) not in done]
    log(f"synthetic collection {preset_name!r} (seed {seed}, template {template.name}) in {ws.root}: {sizes.n_scans} scans "
        f"({', '.join(f'{k} {v}' for k, v in sizes.split_sizes().items())}), {len(done)} already there")
    t0 = time.perf_counter()
    scan_seconds = []
    if todo:
        generator = SynthGenerator(template, sizes, seed)
        staging = ws.root / STAGING
        staging.mkdir(exist_ok=True)
        bar = tqdm(total=len(todo), desc="scanning bodies", unit="scan", disable=not progress)
        for start in range(0, len(todo), batch_size):
            manual = []
            for body in generator.generate(todo[start:start + batch_size]):
                save_truth(ws.truth_dir / f"{body.scan_id}.npz", body)  # truth first: a crash re-makes the scan
                leftover = ws.scans_dir / f"{body.scan_id}.ply"  # stored by an interrupted run, never recorded
                if leftover.exists():
                    leftover.unlink()
                ply = write_point_cloud_ply(staging / f"{body.scan_id}.ply", body.points)
                [record] = ingest_files(ws, [ply], split=body.split)
                if record["status"] != "ok" or record["scan_id"] != body.scan_id:
                    raise RuntimeError(f"synthetic scan {body.scan_id} was not ingested cleanly: {record}")
                if body.split.startswith("registered"):
                    manual.append(dict(scan_id=body.scan_id, source="manual", round=0,
                                       verts=tables.verts_to_list(body.canonical_verts),
                                       pose=body.pose.astype(np.float32)))
                scan_seconds.append(body.scan_seconds)
                bar.update()
            if manual:
                tables.upsert_rows(ws.table_path("registrations"), tables.REGISTRATIONS, manual)
        bar.close()
        staging.rmdir()
    picture = ws.reports_dir / "synth_scans.png"
    if todo or not picture.exists():
        from bliss_core.workspace import load_scan

        ws.reports_dir.mkdir(exist_ok=True)
        firsts = [scan_id_of(i) for i in range(min(4, sizes.n_scans))]
        render_scans_png([(load_scan(ws, s).points, s) for s in firsts], picture)
    return dict(workspace=str(ws.root), n_scans=sizes.n_scans, n_generated=len(todo),
                seconds=time.perf_counter() - t0,
                median_scan_seconds=float(np.median(scan_seconds)) if scan_seconds else None,
                picture=str(picture))
