"""The deformation model f of a round, one implementation per choice of `BlissConfig.deformer`.

A `Deformer` takes the canonical PCA fit X0 (V, 3), g's pose theta (J*3 + 3) and the scan points (P, 3; pipeline
frame, metres) and returns a `Deformation`: the canonical registration X' (V, 3), the pose that overlays
LBS(X', pose) on the scan, and, where the deformer poses X' itself, the posed vertices (V, 3).

- `NoDeformer` ("none", PCA only): X' = X0, theta unchanged.
- `NJFDeformer` ("njf"): X' = f(X0, S) with a trained Neural Jacobian Field (`njf`), on the scan un-posed with
  theta; the root translation is shifted back by the move of the centroid, so the body stays where g put it.
- `NonRigidDeformer` ("displacement", "edge"): the paper's non-rigid baselines (`baselines.register_nonrigid`),
  which return X' posed with X0's joints (see the baselines' module doc).

Dimension letters: V vertices, P scan points, J joints.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

from bliss_core import skinning

if TYPE_CHECKING:
    from bliss_core.njf_network import NJFModel
    from bliss_core.poisson import PoissonSystem
    from bliss_core.shape_space import ShapeSpace
    from bliss_core.template import Template

__all__ = ["Deformation", "Deformer", "NJFDeformer", "NoDeformer", "NonRigidDeformer", "unpose_scan"]


@dataclass(frozen=True, eq=False)
class Deformation:
    """What a deformer returns. Arrays in metres."""

    verts: np.ndarray
    """(V, 3) canonical registration X'."""
    pose: np.ndarray
    """(J*3 + 3,) pose such that LBS(X', pose) overlays the scan."""
    posed: np.ndarray | None = None
    """(V, 3) X' posed by the deformer itself (the baselines, with X0's joints); None: pose X' with `pose`."""


class Deformer(Protocol):
    """The deformation model f: X0, theta, scan -> X'. Implementations never modify their arguments."""

    name: str
    """The `BlissConfig.deformer` value it implements."""
    version: str | None
    """Content version of its trained weights; None when it has none."""

    def deform(self, template: "Template", x0: np.ndarray, pose: np.ndarray, points: np.ndarray) -> Deformation:
        """X' for the canonical PCA fit x0 (V, 3), g's pose (J*3 + 3) and the scan points (P, 3)."""
        ...


def unpose_scan(template: "Template", points: np.ndarray, x0: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """(P, 3) scan points brought into the canonical frame of X0 (inverse skinning with the fitted pose)."""
    return skinning.unpose_points(points, x0, pose, template.weights, template.joint_regressor, template.parents)


@dataclass(frozen=True)
class NoDeformer:
    """PCA only: X' = X0."""

    name: str = "none"
    version: str | None = None

    def deform(self, template, x0, pose, points) -> Deformation:
        return Deformation(verts=x0, pose=pose)


@dataclass(frozen=True, eq=False)
class NJFDeformer:
    """A trained NJF (`njf_network.NJFModel`) on the template's Poisson system; `space`: the round's shape space
    (its pose correction may read X0's coordinates in it, `NJFConfig.correction_shape`)."""

    system: "PoissonSystem"
    model: "NJFModel"
    version: str | None
    space: "ShapeSpace | None" = None
    name: str = "njf"

    def deform(self, template, x0, pose, points) -> Deformation:
        from bliss_core import njf, njf_inputs

        canonical = unpose_scan(template, points, x0, pose)
        sample = njf_inputs.prepare_sample(self.system, x0, canonical, pose=pose, space=self.space,
                                           config=self.model.config)
        verts = njf.predict(self.model, self.system, [sample])[0]
        # f's pose correction reshapes X0 and moves its centroid by t; the root translation moves back by t, so
        # the body stays where g placed it (a pure shift of X' with it poses to the same mesh: the joints move
        # with the vertices)
        return Deformation(verts=verts, pose=_translated_pose(pose, -(verts.mean(axis=0) - x0.mean(axis=0))))


@dataclass(frozen=True)
class NonRigidDeformer:
    """A non-rigid baseline of the paper ("displacement": BASELINE 1, "edge": BASELINE 2), default settings."""

    name: str
    version: str | None = None

    def deform(self, template, x0, pose, points) -> Deformation:
        from bliss_core.baselines import NonRigidConfig, register_nonrigid

        result = register_nonrigid(template, x0, pose, points, NonRigidConfig(kind=self.name))
        return Deformation(verts=result.canonical, pose=pose, posed=result.posed)


def _translated_pose(pose: np.ndarray, shift: np.ndarray) -> np.ndarray:
    """A copy of a pose vector (J*3 + 3) with `shift` (3,) added to its root translation."""
    out = np.array(pose, dtype=np.float64)
    out[-3:] += shift
    return out
