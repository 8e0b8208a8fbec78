"""Which results a round keeps: training pairs of f whose fit succeeded, the acceptance threshold, and the
acceptance of a candidate into R_PCA (paper Algorithm 1, line 21, plus an absolute ceiling).

Two rules set the threshold over a round's scores D (Chamfer to the scan, mm), `ACCEPTANCE_RULES`:
- "outliers" (the default): th = median(D) + 3 * 1.4826 * MAD(D), every registration but the outliers (for
  normal scores, 3 standard deviations above the median). The score hardly ranks registrations by their true
  error, and the space g fits with is better for all of them than for the few the paper's rule keeps: measured
  in docs/BENCHMARKS.md, "Which registrations the space learns from". D is the round's scores together with
  the scores at which earlier rounds accepted their registrations (`reference`): after round 1 accepts all
  but its outliers, those outliers are most of what is left, and a batch ingested later may be a few scans;
  either is judged against the collection, not against itself.
- "paper": th = min(D) + std(D), the paper's Algorithm 1.
Both are capped at an absolute ceiling."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Iterable, Mapping, Sequence

import numpy as np

from bliss_core.checks import is_number
from bliss_core.errors import ConfigError

__all__ = ["ACCEPTANCE_RULES", "OUTLIER_MADS", "Threshold", "accept", "describe_threshold", "fit_status",
           "pair_usable", "score_accepted", "threshold", "usable_pairs"]

ACCEPTANCE_RULES = ("outliers", "paper")
OUTLIER_MADS = 3.0
"""The "outliers" rule's threshold: this many robust standard deviations (1.4826 MAD) above the median score."""
_MAD_TO_SD = 1.4826  # MAD * this estimates the standard deviation of normal scores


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
    """The acceptance threshold of a round (mm) under `rule` (module doc), capped at `ceiling_mm`; NaN without
    any score. min_mm and std_mm describe the round's finite scores (n_scores); median_mm and mad_mm those and
    the n_reference scores of earlier rounds' accepted registrations ("outliers" only)."""

    threshold_mm: float
    min_mm: float
    std_mm: float
    ceiling_mm: float
    capped: bool
    n_scores: int
    rule: str
    median_mm: float
    mad_mm: float
    n_reference: int = 0

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def describe(self) -> str:
        return describe_threshold(self.to_dict())


def describe_threshold(th: Mapping) -> str:
    """How a threshold (`Threshold.to_dict`) came about, in words: "best score 6.13 mm + spread 0.56 mm" (the
    paper's rule; also a threshold recorded before the rules, without "rule"), or the outlier rule's."""
    if th.get("rule") == "outliers":
        also = f", with the {th['n_reference']} accepted in earlier rounds" if th.get("n_reference") else ""
        return (f"median score {th['median_mm']:.2f} mm + {OUTLIER_MADS:g} x {_MAD_TO_SD * th['mad_mm']:.2f} mm "
                f"(1.4826 MAD{also}): every registration but the outliers")
    return f"best score {th['min_mm']:.2f} mm + spread {th['std_mm']:.2f} mm"


def _finite(scores: Iterable[float]) -> np.ndarray:
    d = np.asarray([s for s in scores if s is not None], dtype=np.float64)
    return d[np.isfinite(d)]


def threshold(scores: Iterable[float], ceiling_mm: float, rule: str, reference: Iterable[float] = ()) -> Threshold:
    """The threshold of `rule` (module doc) over the round's finite scores (mm), capped at `ceiling_mm`; for
    "outliers" its median and MAD also count the `reference` scores (those at which earlier rounds accepted
    their registrations). NaN when the round has no finite score: nothing is accepted."""
    if not is_number(ceiling_mm) or ceiling_mm <= 0:
        raise ConfigError(f"ceiling_mm must be a positive number, got {ceiling_mm!r}")
    if rule not in ACCEPTANCE_RULES:
        raise ConfigError(f"unknown acceptance rule {rule!r}; choose one of {', '.join(ACCEPTANCE_RULES)}")
    d = _finite(scores)
    if d.size == 0:
        return Threshold(math.nan, math.nan, math.nan, float(ceiling_mm), False, 0, rule, math.nan, math.nan)
    ref = _finite(reference) if rule == "outliers" else np.empty(0)
    both = np.concatenate([d, ref])
    lo, sd, median = float(d.min()), float(d.std()), float(np.median(both))
    mad = float(np.median(np.abs(both - median)))
    th = lo + sd if rule == "paper" else median + OUTLIER_MADS * _MAD_TO_SD * mad
    return Threshold(min(th, float(ceiling_mm)), lo, sd, float(ceiling_mm), th > ceiling_mm, int(d.size), rule,
                     median, mad, int(ref.size))


def accept(chamfer_mm: float, threshold_mm: float) -> bool:
    """A candidate enters R_PCA when its score is finite and strictly below the threshold."""
    return bool(math.isfinite(chamfer_mm) and math.isfinite(threshold_mm) and chamfer_mm < threshold_mm)


def score_accepted(score: Mapping, threshold_mm: float) -> bool:
    """Whether a round's score record (status, chamfer_mm) enters R_PCA: the scan was registered (status ok, not
    a failed fit) and its score is below the threshold (`accept`)."""
    return score.get("status", "ok") == "ok" and accept(float(score.get("chamfer_mm", math.nan)), float(threshold_mm))
