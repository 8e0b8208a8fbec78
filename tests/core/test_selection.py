"""bliss_core.selection: the acceptance threshold, acceptance, and the training pairs a round uses."""

import math

import numpy as np
import pytest

from bliss_core.config import BlissConfig
from bliss_core.errors import ConfigError
from bliss_core.selection import accept, describe_threshold, fit_status, pair_usable, threshold, usable_pairs


class TestThreshold:
    def test_the_papers_rule_is_min_plus_population_std(self):
        d = [10.0, 11.0, 12.0, 15.0]
        th = threshold(d, ceiling_mm=100, rule="paper")
        assert th.threshold_mm == pytest.approx(10.0 + np.std(d))
        assert th.min_mm == 10.0 and not th.capped and th.n_scores == 4 and th.rule == "paper"
        assert th.describe() == f"best score 10.00 mm + spread {np.std(d):.2f} mm"

    def test_the_outlier_rule_keeps_all_but_the_outliers(self):
        """median + 3 x 1.4826 MAD: of scores spread like a round's (normal, sd 0.5 mm) and two far ones, every
        score but the far ones is below the threshold, where the paper's rule keeps the best few."""
        d = list(7.5 + 0.5 * np.random.default_rng(0).standard_normal(400)) + [14.3, 12.0]
        th = threshold(d, ceiling_mm=20, rule="outliers")
        median = np.median(d)
        mad = np.median(np.abs(np.asarray(d) - median))
        assert th.threshold_mm == pytest.approx(median + 3 * 1.4826 * mad)
        assert th.median_mm == pytest.approx(median) and th.mad_mm == pytest.approx(mad)
        kept = [x for x in d if accept(x, th.threshold_mm)]
        assert 0.98 * 400 <= len(kept) <= 400 and 14.3 not in kept and 12.0 not in kept
        paper = threshold(d, ceiling_mm=20, rule="paper")
        assert sum(accept(x, paper.threshold_mm) for x in d) < 0.1 * len(d)
        assert th.describe().startswith(f"median score {median:.2f} mm + 3 x ")

    def test_the_outlier_rule_judges_what_is_left_against_the_accepted(self):
        """After round 1 accepted 400 scores spread like a round's, the five outliers left are outliers still:
        alone they would set a threshold above themselves and all be accepted. The paper's rule ignores the
        reference (min + std of the round)."""
        accepted = 7.5 + 0.5 * np.random.default_rng(0).standard_normal(400)
        left = [11.8, 12.0, 12.3, 13.1, 14.3]
        alone = threshold(left, ceiling_mm=20, rule="outliers")
        assert all(accept(x, alone.threshold_mm) for x in left[:4]) and alone.n_reference == 0
        th = threshold(left, ceiling_mm=20, rule="outliers", reference=accepted)
        both = np.concatenate([left, accepted])
        assert th.median_mm == pytest.approx(np.median(both)) and th.n_reference == 400 and th.n_scores == 5
        assert th.threshold_mm < 9.5 and not any(accept(x, th.threshold_mm) for x in left)
        assert accept(8.0, th.threshold_mm)  # a scan like the accepted ones, ingested later, still gets in
        assert "with the 400 accepted in earlier rounds" in th.describe()
        paper = threshold(left, ceiling_mm=20, rule="paper", reference=accepted)
        assert paper.threshold_mm == pytest.approx(threshold(left, 20, "paper").threshold_mm)
        assert paper.n_reference == 0

    @pytest.mark.parametrize("rule", ["outliers", "paper"])
    def test_capped_by_the_ceiling(self, rule):
        th = threshold([30.0, 60.0, 61.0], ceiling_mm=20.0, rule=rule)
        assert th.threshold_mm == 20.0 and th.capped
        assert not accept(30.0, th.threshold_mm)  # a non-body is not accepted for being the best left

    @pytest.mark.parametrize("rule", ["outliers", "paper"])
    def test_non_finite_scores_are_ignored_and_none_left_means_nan(self, rule):
        assert threshold([math.nan, 10.0, math.inf], 50, rule).n_scores == 1
        th = threshold([math.nan], 50, rule)
        assert math.isnan(th.threshold_mm) and not accept(1.0, th.threshold_mm)

    def test_accept_is_strict(self):
        assert accept(9.99, 10.0) and not accept(10.0, 10.0) and not accept(math.nan, 10.0)

    def test_bad_ceiling_or_rule(self):
        with pytest.raises(ConfigError):
            threshold([1.0], 0, "paper")
        with pytest.raises(ConfigError, match="unknown acceptance rule 'best'"):
            threshold([1.0], 10, "best")

    def test_a_threshold_recorded_before_the_rules_reads_as_the_papers(self):
        assert describe_threshold(dict(threshold_mm=7.0, min_mm=6.5, std_mm=0.5)) == \
            "best score 6.50 mm + spread 0.50 mm"


def test_pairs_with_a_failed_fit_are_not_used_for_training():
    ceiling = BlissConfig().fit.max_fit_chamfer_mm
    assert pair_usable(0.4 * ceiling, ceiling) and pair_usable(ceiling, ceiling)
    assert not pair_usable(1.9 * ceiling, ceiling) and not pair_usable(float("nan"), ceiling)


def test_usable_pairs_sorts_and_drops_failed_fits_and_failed_pairs():
    pairs = [dict(scan_id="b", status="ok", fit_chamfer_mm=3.0), dict(scan_id="a", status="ok", fit_chamfer_mm=2.0),
             dict(scan_id="c", status="ok", fit_chamfer_mm=99.0), dict(scan_id="d", status="failed")]
    used, failed = usable_pairs(pairs, max_fit_chamfer_mm=10.0)
    assert [p["scan_id"] for p in used] == ["a", "b"] and failed == ["c"]


def test_a_registration_whose_fit_failed_has_status_fit_failed():
    """Issue 16, item 4: a fit Chamfer above the fit's ceiling (or not finite) is fit_failed, never ok."""
    assert fit_status(10.0, 25.0) == "ok"
    assert fit_status(30.0, 25.0) == fit_status(math.nan, 25.0) == "fit_failed"


def test_a_failed_fit_neither_widens_the_threshold_nor_is_accepted():
    """round_threshold counts the scored scans only (a fit_failed scan scores NaN); decide never accepts one."""
    from bliss_core.round import decide, round_threshold

    scores = [dict(scan_id="a", status="ok", chamfer_mm=10.0), dict(scan_id="b", status="ok", chamfer_mm=12.0),
              dict(scan_id="c", status="fit_failed", chamfer_mm=math.nan)]
    th = round_threshold(scores, ceiling_mm=100, rule="paper")
    assert th["n_scores"] == 2 and th["threshold_mm"] == pytest.approx(10.0 + 1.0)  # min + std of 10 and 12
    assert not decide(dict(scan_id="d", status="fit_failed", chamfer_mm=1.0), th["threshold_mm"])["accepted"]
    assert decide(scores[0], th["threshold_mm"])["accepted"]
