"""bliss_core.plan: the sets of a round from the tables."""

import pandas as pd

from bliss_core import tables
from bliss_core.plan import plan_round


def _scans(rows):
    return pd.DataFrame(rows, columns=["scan_id", "split", "status"])


def _regs(rows):
    return pd.DataFrame(rows, columns=["scan_id", "source", "round"])


class TestPlanRound:
    scans = _scans([("a", "registered_pca", "ok"), ("b", "registered_pca", "ok"), ("c", "registered_deform", "ok"),
                    ("e", "eval", "ok"), ("f", "eval", "ok"), ("u1", "unregistered", "ok"),
                    ("u2", "unregistered", "ok"), ("u3", "unregistered", "quarantined")])
    regs = _regs([("a", "manual", 0), ("b", "manual", 0), ("c", "manual", 0), ("u1", "bliss", 1)])

    def test_sets_of_round_two_include_earlier_acceptances(self):
        plan = plan_round(self.scans, self.regs, 2, truth_ids=["e"])
        assert plan.r_pca == ("a", "b", "u1") and plan.r_deform == ("c",)
        assert plan.pending == ("u2",) and plan.eval == ("e",)

    def test_rerunning_round_one_ignores_what_it_accepted(self):
        plan = plan_round(self.scans, self.regs, 1)
        assert plan.r_pca == ("a", "b") and plan.pending == ("u1", "u2") and plan.eval == ()

    def test_works_on_real_empty_tables(self):
        plan = plan_round(tables.SCANS.empty_table().to_pandas(), tables.REGISTRATIONS.empty_table().to_pandas(), 1)
        assert plan.r_pca == () and plan.pending == ()
