"""bliss_core.registration: the config, the threshold and the round's sets (pure functions, no Prefect)."""

import math

import numpy as np
import pandas as pd
import pytest

from bliss_core import tables
from bliss_core.errors import ConfigError
from bliss_core.registration import BlissConfig, accept, plan_round, threshold


class TestBlissConfig:
    def test_defaults_are_valid_and_round_trip_through_json(self):
        cfg = BlissConfig()
        assert cfg.k == 11 and cfg.use_njf
        again = BlissConfig.coerce(cfg.to_json())
        assert again == cfg and again.digest() == cfg.digest()

    def test_partial_dicts_fill_in_defaults_including_nested_settings(self):
        cfg = BlissConfig.from_dict({"k": 8, "njf": {"epochs": 3}, "fit": {"trust_radius": [0.1, 0.02]}})
        assert cfg.k == 8 and cfg.njf.epochs == 3 and cfg.njf.width == 128
        assert cfg.fit.trust_radius == (0.1, 0.02)

    @pytest.mark.parametrize("bad", [
        {"k": 0}, {"k": 2.5}, {"k": "11"}, {"threshold_ceiling_mm": -1}, {"threshold_ceiling_mm": math.inf},
        {"chamfer_trim_fraction": 1.0}, {"rounds": 0}, {"max_workers": -2}, {"torch_threads": 0},
        {"task_runner": "ray"}, {"use_njf": "yes"}, {"dask_address": ""}, {"njf": {"epochs": 0}},
        {"fit": {"fine_points": 0}}, {"fit": {"coarse_points": "many"}}, {"colour": "blue"}, {"njf": {"wdth": 3}},
    ])
    def test_bad_values_raise_config_error_naming_the_setting(self, bad):
        with pytest.raises(ConfigError) as err:
            BlissConfig.from_dict(bad)
        key = next(iter(bad))
        inner = bad[key]
        name = next(iter(inner)) if isinstance(inner, dict) else key
        assert name in str(err.value) or key in str(err.value)

    def test_digest_keys_results_not_run_control(self):
        base = BlissConfig()
        assert base.replace(max_workers=7, rounds=9, task_runner="dask").digest() == base.digest()
        assert base.replace(k=10).digest() != base.digest()
        assert BlissConfig.from_dict({"njf": {"epochs": 5}}).digest() != base.digest()

    def test_not_a_mapping_is_refused(self):
        with pytest.raises(ConfigError):
            BlissConfig.coerce([1, 2])
        with pytest.raises(ConfigError):
            BlissConfig.coerce("{not json")


class TestThreshold:
    def test_min_plus_population_std(self):
        d = [10.0, 11.0, 12.0, 15.0]
        th = threshold(d, ceiling_mm=100)
        assert th.threshold_mm == pytest.approx(10.0 + np.std(d))
        assert th.min_mm == 10.0 and not th.capped and th.n_scores == 4

    def test_capped_by_the_ceiling(self):
        th = threshold([30.0, 60.0], ceiling_mm=20.0)
        assert th.threshold_mm == 20.0 and th.capped
        assert not accept(30.0, th.threshold_mm)  # a non-body is not accepted for being the best left

    def test_non_finite_scores_are_ignored_and_none_left_means_nan(self):
        assert threshold([math.nan, 10.0, math.inf], 50).n_scores == 1
        th = threshold([math.nan], 50)
        assert math.isnan(th.threshold_mm) and not accept(1.0, th.threshold_mm)

    def test_accept_is_strict(self):
        assert accept(9.99, 10.0) and not accept(10.0, 10.0) and not accept(math.nan, 10.0)

    def test_bad_ceiling(self):
        with pytest.raises(ConfigError):
            threshold([1.0], 0)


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


def test_a_canonical_shift_with_the_opposite_root_translation_poses_the_same(template):
    """register_points moves the pose's root translation back by the shift of X' that f's pose correction makes."""
    from bliss_core.registration import _pose, _translated_pose

    rng = np.random.default_rng(3)
    pose = np.concatenate([0.2 * rng.standard_normal(3 * template.n_joints), [0.1, -0.2, 0.9]])
    shift = np.array([0.012, -0.008, 0.015])
    before = _pose(template, template.verts, pose)
    after = _pose(template, template.verts + shift, _translated_pose(pose, -shift))
    np.testing.assert_allclose(after, before, atol=1e-9)
    assert np.abs(_pose(template, template.verts + shift, pose) - before).max() > 0.01  # without it: moved
