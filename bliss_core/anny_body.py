"""Anny as the source of realistic bodies: shapes, the canonical T-pose, and posing.

This is the only module that imports `anny` (slow to import, builds a ~1 GB disk cache on first use in
$ANNY_CACHE_DIR). It is used to build the template and to generate synthetic collections; loading a built
template or registering scans never touches it.

Frames: Anny's own world frame has z up, metres, the body facing -y, its left at +x, and the root bone head
above the origin. Our canonical frame is the same with the root joint moved to the origin. Every array
returned here is in our canonical frame (or posed from it) in float64.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

# Local changes that are not a body's overall shape, or that no scan captures realistically.
EXCLUDED_LOCAL_CHANGES = ("bulge-incr", "nipple")
ADULT_AGES = (18.0, 65.0)
"""Morphological ages (years) of the synthetic collections' bodies: adults, as in CAESAR."""
ANNY_AGES = (0.0, 90.0)
"""Morphological ages (years) that anny's `SimpleShapeDistribution` draws by default (children included)."""


def default_cache_dirs(root: Path) -> None:
    """Point anny's and warp's disk caches into `root` unless the user already chose."""
    os.environ.setdefault("ANNY_CACHE_DIR", str(root / "anny"))
    os.environ.setdefault("WARP_CACHE_PATH", str(root / "warp"))


@dataclass(frozen=True)
class BodyShapes:
    """Shape parameters of B bodies: phenotypes (B, 6) in [0, 1] and local changes (B, 254) in [-1, 1]."""

    phenotypes: np.ndarray
    local_changes: np.ndarray

    def __len__(self) -> int:
        return len(self.phenotypes)

    def subset(self, index) -> "BodyShapes":
        return BodyShapes(self.phenotypes[index], self.local_changes[index])


def _rotation_between(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Smallest rotation taking unit vectors a (B, 3) onto b (B, 3), as (B, 3, 3) (Rodrigues)."""
    axis = torch.cross(a, b, dim=-1)
    sin = axis.norm(dim=-1, keepdim=True)
    cos = (a * b).sum(-1, keepdim=True)
    k = axis / sin.clamp_min(1e-12)
    kx = torch.zeros(a.shape[:-1] + (3, 3), dtype=a.dtype)
    kx[..., 0, 1], kx[..., 0, 2], kx[..., 1, 2] = -k[..., 2], k[..., 1], -k[..., 0]
    kx = kx - kx.transpose(-1, -2)
    eye = torch.eye(3, dtype=a.dtype).expand_as(kx)
    # R = I + sin K + (1 - cos) K^2
    return eye + sin[..., None] * kx + (1 - cos)[..., None] * (kx @ kx)


ANNY_MODELS = {  # subject -> anny.Anny arguments (both offline; never the smpl/smplx topologies, which download)
    "body": dict(),
    "head": dict(rig="makehuman-head", topology="head"),  # 4,538 vertices, 64 bones (neck, head, jaw, face)
}


class AnnyBodies:
    """Anny's full-body model (subject "body") or its head and neck ("head"), with 254 local changes (142 of
    them move the head), posed through world bone poses."""

    def __init__(self, subject: str = "body"):
        if subject not in ANNY_MODELS:
            raise ValueError(f"unknown Anny subject {subject!r}; choose one of {sorted(ANNY_MODELS)}")
        try:  # anny imports warp, whose banner is noise on a CPU machine
            import warp

            warp.config.quiet = True
        except ImportError:
            pass
        import anny  # slow: only here

        self.subject = subject
        self.model = anny.Anny(local_changes="default", skinning_method="lbs", **ANNY_MODELS[subject])
        self.model.requires_grad_(False)
        self.phenotype_labels = list(self.model.phenotype_labels)
        self.local_change_labels = list(self.model.local_change_labels)
        self.bone_labels = list(self.model.bone_labels)
        self.bone_parents = np.asarray(self.model.bone_parents, dtype=np.int64)
        self.faces = self.model.get_triangular_faces().numpy().astype(np.int64)
        self.n_verts = int(self.model.template_vertices.shape[0])
        self.version = anny.__version__
        self.dense_weights = self._dense_weights()
        self._subtrees = {b: self._subtree(self.bone_labels.index(b)) for b in self.bone_labels}

    def _dense_weights(self) -> np.ndarray:
        """(13718, J) skinning weights, each row summing to 1."""
        w = np.zeros((self.n_verts, len(self.bone_labels)))
        rows = np.repeat(np.arange(self.n_verts), self.model.vertex_bone_indices.shape[1])
        np.add.at(w, (rows, self.model.vertex_bone_indices.numpy().ravel()),
                  self.model.vertex_bone_weights.numpy().ravel())
        return w

    def _subtree(self, bone: int) -> list[int]:
        out, frontier = [bone], [bone]
        while frontier:
            frontier = [c for c in range(len(self.bone_parents)) if self.bone_parents[c] in frontier]
            out += frontier
        return out

    # ---- shapes -------------------------------------------------------------------------------------

    def mean_adult(self) -> BodyShapes:
        """The body the template is built from: average adult phenotypes, no local changes."""
        values = {"gender": 0.5, "age": 0.8, "muscle": 0.5, "weight": 0.5, "height": 0.5, "proportions": 0.5}
        phen = np.array([[values[k] for k in self.phenotype_labels]])
        return BodyShapes(phen, np.zeros((1, len(self.local_change_labels))))

    def sample_shapes(self, n: int, seed: int, local_change_scale: float = 0.5,
                      ages: tuple[float, float] = ADULT_AGES) -> BodyShapes:
        """Realistic bodies: phenotypes from anny's `SimpleShapeDistribution` (gender U[0, 1]; height, weight,
        muscle and proportions from Beta distributions given age, calibrated on WHO data) with morphological age
        U[ages] (default: adults, 18-65 y), and symmetric local changes.

        Local changes are U[-s, s]; each right-side change copies its left partner plus a little asymmetry
        (5 % of s); changes in EXCLUDED_LOCAL_CHANGES stay 0; s = 0 gives phenotypes only. The phenotypes of a
        seed do not depend on s. Deterministic for a seed.
        """
        from anny.shape_distribution import SimpleShapeDistribution

        with torch.random.fork_rng():
            torch.manual_seed(seed)
            dist = SimpleShapeDistribution(
                self.model,
                morphological_age_distribution=torch.distributions.Uniform(
                    torch.tensor(float(ages[0]), dtype=torch.float64),
                    torch.tensor(float(ages[1]), dtype=torch.float64)))
            _, kwargs = dist.sample(n)
        phen = np.stack([kwargs[k].numpy() for k in self.phenotype_labels], axis=1)

        rng = np.random.default_rng(seed)
        s = local_change_scale
        lc = rng.uniform(-s, s, size=(n, len(self.local_change_labels)))
        asym = rng.normal(0.0, 0.05 * s, size=lc.shape)
        index = {label: i for i, label in enumerate(self.local_change_labels)}
        for label, i in index.items():
            if label.startswith("r-") and "l-" + label[2:] in index:
                lc[:, i] = np.clip(lc[:, index["l-" + label[2:]]] + asym[:, i], -1, 1)
            if any(x in label for x in EXCLUDED_LOCAL_CHANGES):
                lc[:, i] = 0.0
        return BodyShapes(phen, lc)

    def with_heights(self, shapes: BodyShapes, heights, iterations: int = 14) -> BodyShapes:
        """The same bodies with the height phenotype set (bisection in [0, 1], one batch per step) so that each
        canonical body's standing height (vertical extent, metres) is `heights` (B,), as far as the phenotype
        reaches. For the tails of a collection: very tall or short bodies of a given gender and weight."""
        target = np.broadcast_to(np.asarray(heights, dtype=np.float64), (len(shapes),))
        column = self.phenotype_labels.index("height")
        phen = shapes.phenotypes.copy()
        lo, hi = np.zeros(len(shapes)), np.ones(len(shapes))
        for _ in range(iterations):
            phen[:, column] = (lo + hi) / 2
            verts = self.canonical(BodyShapes(phen, shapes.local_changes))["verts"]
            short = np.ptp(verts[..., 2], axis=1) < target
            lo, hi = np.where(short, phen[:, column], lo), np.where(short, hi, phen[:, column])
        phen[:, column] = (lo + hi) / 2
        return BodyShapes(phen, shapes.local_changes)

    # ---- poses --------------------------------------------------------------------------------------

    def _inputs(self, shapes: BodyShapes):
        t = lambda a: torch.as_tensor(a, dtype=torch.float64)  # noqa: E731
        return t(shapes.phenotypes), t(shapes.local_changes)

    def canonical(self, shapes: BodyShapes) -> dict[str, np.ndarray]:
        """Canonical T-pose of each body: arms horizontal, elbows straight, root joint at the origin (a head has
        no arms: its canonical pose is Anny's rest pose, neck straight, with the root joint at the origin).

        Returns verts (B, 13718, 3), bone_poses (B, J, 4, 4) (world poses of the bones in the canonical frame),
        joints (B, J, 3) (bone heads), root_offset (B, 3) (Anny's root head, subtracted from everything).
        """
        phen, lc = self._inputs(shapes)
        with torch.no_grad():
            rest = self.model(phenotype_kwargs=phen, local_changes_kwargs=lc)
            poses = rest["rest_bone_poses"].clone()
            sides = (("L", 1.0), ("R", -1.0)) if "upperarm01.L" in self.bone_labels else ()
            for side, sign in sides:
                target = torch.tensor([sign, 0.0, 0.0], dtype=torch.float64).expand(len(phen), 3)
                # Upper arm to horizontal, then the forearm in line with it.
                for bone, tip in ((f"upperarm01.{side}", f"lowerarm01.{side}"),
                                  (f"lowerarm01.{side}", f"wrist.{side}")):
                    b, e = self.bone_labels.index(bone), self.bone_labels.index(tip)
                    head = poses[:, b, :3, 3]
                    d = poses[:, e, :3, 3] - head
                    rot = _rotation_between(d / d.norm(dim=-1, keepdim=True), target)
                    poses = _rotate_subtree(poses, self._subtrees[bone], rot, head)
            root = poses[:, 0, :3, 3].clone()
            out = self.model(pose_parameters=poses, phenotype_kwargs=phen, local_changes_kwargs=lc,
                             pose_parameterization="world")
        poses[:, :, :3, 3] -= root[:, None]
        return dict(verts=(out["vertices"] - root[:, None]).numpy(), bone_poses=poses.numpy(),
                    joints=poses[:, :, :3, 3].numpy(), root_offset=root.numpy())

    def posed(self, shapes: BodyShapes, canonical_bone_poses: np.ndarray, transforms: np.ndarray) -> np.ndarray:
        """Anny's own mesh posed by global bone transforms A (B, J, 4, 4) applied to the canonical pose.

        A_j maps the canonical frame to the posed one for bone j (as from `skinning.forward_kinematics`); the
        posed bone poses are A_j C_j. Returns (B, 13718, 3) in the frame A maps into.
        """
        phen, lc = self._inputs(shapes)
        with torch.no_grad():
            rest = self.model(phenotype_kwargs=phen, local_changes_kwargs=lc)
            root = rest["rest_bone_poses"][:, 0, :3, 3]
            world = torch.as_tensor(transforms) @ torch.as_tensor(canonical_bone_poses)
            world[:, :, :3, 3] += root[:, None]  # back into Anny's frame, whose root sits at `root`
            out = self.model(pose_parameters=world, phenotype_kwargs=phen, local_changes_kwargs=lc,
                             pose_parameterization="world")
        return (out["vertices"] - root[:, None]).numpy()


def _rotate_subtree(poses: torch.Tensor, bones: list[int], rot: torch.Tensor, centre: torch.Tensor) -> torch.Tensor:
    """Rotate the world poses of `bones` (B, J, 4, 4) by rot (B, 3, 3) about centre (B, 3)."""
    out = poses.clone()
    sub = poses[:, bones]
    out[:, bones, :3, :3] = rot[:, None] @ sub[..., :3, :3]
    out[:, bones, :3, 3] = ((sub[..., :3, 3] - centre[:, None])[..., None, :] @ rot[:, None].transpose(-1, -2))[..., 0, :] \
        + centre[:, None]
    return out
