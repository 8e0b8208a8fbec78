"""The sets of a round (paper Algorithm 1: R_PCA, R_DEFORM, pending U, and the eval split), from the tables."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Iterable

__all__ = ["RoundPlan", "plan_round"]


@dataclass(frozen=True)
class RoundPlan:
    """Scan ids of the sets of one round, from the tables as they stood before it (sorted)."""

    r_pca: tuple[str, ...]
    """Registrations the shape space is built from: manual registered_pca + bliss accepted earlier."""
    r_deform: tuple[str, ...]
    """Manual registered_deform registrations (training pairs of f)."""
    pca_pairs: tuple[str, ...]
    """The manual registrations of R_PCA (registered_pca), f's leave-one-out training pairs where
    `BlissConfig.pca_pairs` is set."""
    pending: tuple[str, ...]
    """Unregistered scans not yet accepted in an earlier round."""
    eval: tuple[str, ...]
    """Eval scans with ground truth."""

    def to_dict(self) -> dict[str, list[str]]:
        return {k: list(v) for k, v in dataclasses.asdict(self).items()}


def plan_round(scans, registrations, number: int, *, truth_ids: Iterable[str] = ()) -> RoundPlan:
    """The sets of round `number` from the `scans` and `registrations` tables (DataFrames).

    Only bliss registrations of rounds before `number` count, so re-running an interrupted round (whose
    accepted rows may already be written) plans it exactly as the first time.
    """
    ok = scans[scans["status"] == "ok"]
    split = dict(zip(ok["scan_id"], ok["split"]))
    manual = set(registrations.loc[registrations["source"] == "manual", "scan_id"])
    earlier = registrations[(registrations["source"] == "bliss") & (registrations["round"] < number)]
    earlier = set(earlier["scan_id"])
    pca_pairs = sorted(s for s in manual if split.get(s) == "registered_pca")
    r_pca = pca_pairs + sorted(earlier - manual)
    r_deform = sorted(s for s in manual if split.get(s) == "registered_deform")
    pending = sorted(s for s, sp in split.items() if sp == "unregistered" and s not in manual and s not in earlier)
    truth = set(truth_ids)
    evals = sorted(s for s, sp in split.items() if sp == "eval" and s in truth)
    return RoundPlan(tuple(r_pca), tuple(r_deform), tuple(pca_pairs), tuple(pending), tuple(evals))
