"""Which results a round keeps: training pairs of f whose fit succeeded, the acceptance threshold, and the
acceptance of a candidate into R_PCA (paper Algorithm 1, line 21, plus an absolute ceiling)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Iterable, Mapping, Sequence

import numpy as np

from bliss_core.checks import is_number
from bliss_core.errors import ConfigError

__all__ = ["Threshold", "accept", "fit_status", "pair_usable", "threshold", "usable_pairs"]


def pair_usable(fit_chamfer_mm: float, max_fit_chamfer_mm: float) -> bool:
    """A training pair of f is used only when its fit g(S_X) succeeded (Chamfer within the fit's ceiling,
    `FitConfig.max_fit_chamfer_mm`): a failed fit's X0 dominates the squared vertex loss."""
    return bool(math.isfinite(fit_chamfer_mm) and fit_chamfer_mm <= max_fit_chamfer_mm)


def fit_status(fit_chamfer_mm: float, max_fit_chamfer_mm: float) -> str:
    """'ok', or 'fit_failed' when the projection g(S) did not fit the scan (its Chamfer is not finite or above
    the fit's ceiling `FitConfig.max_fit_chamfer_mm`): such a registration is never accepted by a round."""
    return "ok" if pair_usable(float(fit_chamfer_mm), max_fit_chamfer_mm) else "fit_failed"


def usable_pairs(pairs: Sequence[Mapping], max_fit_chamfer_mm: float) -> tuple[list[Mapping], list[str]]:
    """(the prepared pairs to train on, sorted by scan id; the ids of those left out because their fit
    failed). `pairs` are records of prepared pairs (status, scan_id, fit_chamfer_mm); failed ones are dropped."""
    ok = sorted((p for p in pairs if p.get("status") == "ok"), key=lambda p: p["scan_id"])
    failed = [p["scan_id"] for p in ok if not pair_usable(float(p["fit_chamfer_mm"]), max_fit_chamfer_mm)]
    return [p for p in ok if p["scan_id"] not in failed], failed


@dataclass(frozen=True)
class Threshold:
    """The acceptance threshold of a round (mm): min(min(D) + std(D), ceiling_mm), NaN without any score."""

    threshold_mm: float
    min_mm: float
    std_mm: float
    ceiling_mm: float
    capped: bool
    n_scores: int

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def threshold(scores: Iterable[float], ceiling_mm: float) -> Threshold:
    """th = min(D) + std(D) (population std) over the finite scores, capped at `ceiling_mm` (paper Algorithm 1,
    line 21, plus the cap). NaN when there is no finite score: nothing is accepted."""
    if not is_number(ceiling_mm) or ceiling_mm <= 0:
        raise ConfigError(f"ceiling_mm must be a positive number, got {ceiling_mm!r}")
    d = np.asarray([s for s in scores if s is not None], dtype=np.float64)
    d = d[np.isfinite(d)]
    if d.size == 0:
        return Threshold(math.nan, math.nan, math.nan, float(ceiling_mm), False, 0)
    lo, sd = float(d.min()), float(d.std())
    th = lo + sd
    return Threshold(min(th, float(ceiling_mm)), lo, sd, float(ceiling_mm), th > ceiling_mm, int(d.size))


def accept(chamfer_mm: float, threshold_mm: float) -> bool:
    """A candidate enters R_PCA when its score is finite and strictly below the threshold."""
    return bool(math.isfinite(chamfer_mm) and math.isfinite(threshold_mm) and chamfer_mm < threshold_mm)
