"""bliss_core.config: the settings of a run, their validation, JSON round trip, older versions and digest."""

import math

import pytest

from bliss_core.config import BlissConfig
from bliss_core.errors import ConfigError
from bliss_core.final_fit import FinalFitConfig
from bliss_core.fit_config import FitConfig


class TestBlissConfig:
    def test_defaults_are_valid_and_round_trip_through_json(self):
        cfg = BlissConfig()
        assert cfg.k == 11 and cfg.deformer == "njf" and cfg.trains
        again = BlissConfig.coerce(cfg.to_json())
        assert again == cfg and again.digest() == cfg.digest()

    def test_partial_dicts_fill_in_defaults_including_nested_settings(self):
        cfg = BlissConfig.from_dict({"k": 8, "njf": {"epochs": 3}, "fit": {"trust_radius": [0.1, 0.02]}})
        assert cfg.k == 8 and cfg.njf.epochs == 3 and cfg.njf.width == 128
        assert cfg.fit.trust_radius == (0.1, 0.02)

    @pytest.mark.parametrize("bad", [
        {"k": 0}, {"k": 2.5}, {"k": "11"}, {"threshold_ceiling_mm": -1}, {"threshold_ceiling_mm": math.inf},
        {"chamfer_trim_fraction": 1.0}, {"rounds": 0}, {"max_workers": -2}, {"torch_threads": 0},
        {"task_runner": "ray"}, {"use_njf": "yes"}, {"deformer": "cpd"}, {"dask_address": ""}, {"njf": {"epochs": 0}},
        {"fit": {"fine_points": 0}}, {"fit": {"coarse_points": "many"}}, {"colour": "blue"}, {"njf": {"wdth": 3}},
        {"k_max": 5}, {"k_max": 30.5}, {"fit": {"retry_chamfer_mm": 0}}, {"fit": {"retry_chamfer_mm": "high"}}, {"bliss_weight": 0}, {"bliss_weight": 1.5}, {"bliss_weight": True},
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

    def test_a_growing_space_takes_half_the_registrations_between_k_and_k_max(self):
        assert [BlissConfig().components_for(n) for n in (12, 100, 1000)] == [11, 11, 11]  # the paper: k fixed
        grows = BlissConfig(k_max=60)
        assert [grows.components_for(n) for n in (12, 20, 23, 40, 121, 1000)] == [11, 11, 11, 20, 60, 60]
        assert grows.digest() != BlissConfig().digest()  # and k_max null hashes as before it existed (below)

    def test_a_bliss_weight_of_one_is_the_plain_pca_and_hashes_as_before_it_existed(self):
        assert BlissConfig(bliss_weight=1.0).digest() == BlissConfig().digest()
        assert BlissConfig(bliss_weight=0.1).digest() != BlissConfig().digest()

    def test_the_acceptance_rule_defaults_to_outliers_and_keys_no_digest(self):
        """The rule only decides which registrations the next round's space learns from (that space's version
        keys it); a round recorded before the rules accepted by the paper's threshold."""
        assert BlissConfig().acceptance == "outliers"
        assert BlissConfig(acceptance="paper").digest() == BlissConfig().digest()
        before_rules = {k: v for k, v in BlissConfig().to_dict().items() if k != "acceptance"}
        assert BlissConfig.recorded(before_rules).acceptance == "paper"
        with pytest.raises(ConfigError, match="acceptance must be one of"):
            BlissConfig(acceptance="best")

    def test_not_a_mapping_is_refused(self):
        with pytest.raises(ConfigError):
            BlissConfig.coerce([1, 2])
        with pytest.raises(ConfigError):
            BlissConfig.coerce("{not json")


    def test_digest_of_the_default_settings_is_stable(self):
        """Digests key every stored result. A round recorded before the final fit existed (no `final_fit` in
        its round.json) ran without it, and without the cap on g's shape steps: it keeps the digest it had; the
        default settings now include both, and g's coarse stage at a subset of the model's vertices."""
        old = {k: v for k, v in BlissConfig().to_dict().items() if k not in ("final_fit", "pca_pairs")}
        old["njf"] = {k: v for k, v in old["njf"].items() if k not in ("correction_shape", "patience")}
        old["fit"] = {k: v for k, v in old["fit"].items()
                      if k not in ("max_shape_step", "coarse_vertices", "retry_chamfer_mm", "bone_length_sd",
                                  "fine_shape_prior_scale")}
        assert BlissConfig.recorded(old).digest() == "f688f7f2c375a4a0"
        assert BlissConfig.recorded(dict(old, deformer="none")).digest() == "a16ceb4d8c4ab4af"
        assert BlissConfig.recorded(dict(old, deformer="edge")).digest() == "46aed390207a5e34"
        assert BlissConfig.recorded(dict(old, k=8, deformer="none")).digest() == "350b254bf6143614"
        assert not BlissConfig.recorded(old).final_fit.enabled
        # a round recorded with the first final fit (one pass of 3 alternations of 4 x 4 solves; no `passes` then)
        # and g's coarse stage at every vertex (no `coarse_vertices` then) keeps its digest too
        first = {k: v for k, v in BlissConfig().to_dict().items() if k != "pca_pairs"}
        first["njf"] = old["njf"]
        first["final_fit"] = {k: v for k, v in dict(first["final_fit"], alternations=3, offset_iterations=4,
                                                    solves_per_match=4).items()
                              if k not in ("passes", "restart_shape_prior", "first_pose_iterations",
                                           "residual_components", "calibration_components")}
        first["fit"] = {k: v for k, v in first["fit"].items()
                        if k not in ("coarse_vertices", "retry_chamfer_mm", "bone_length_sd", "fine_shape_prior_scale")}
        assert BlissConfig.recorded(first).digest() == "ce9a0b1516733681"
        assert BlissConfig.recorded(first).fit.coarse_vertices is None
        assert BlissConfig.recorded(first).final_fit.passes == 1
        # and a round recorded before g ran a bad fit again (no `retry_chamfer_mm` then) keeps the digest the
        # default settings had until then
        # (rounds recorded from session 9 to 12 ran two passes of the final fit, the default then)
        two_passes = BlissConfig().replace(final_fit=FinalFitConfig(passes=2, first_pose_iterations=None)).to_dict()
        del two_passes["final_fit"]["first_pose_iterations"]  # rounds recorded before the setting
        del two_passes["final_fit"]["residual_components"]  # (and before the final fit's own space)
        del two_passes["final_fit"]["calibration_components"]  # (and before the calibration)
        two_passes["njf"] = {k: v for k, v in two_passes["njf"].items() if k not in ("correction_shape", "patience")}
        before_retry = {k: v for k, v in two_passes.items() if k != "pca_pairs"}
        before_retry["fit"] = {k: v for k, v in before_retry["fit"].items()
                               if k not in ("retry_chamfer_mm", "bone_length_sd", "fine_shape_prior_scale")}
        assert BlissConfig.recorded(before_retry).digest() == "a004a8bc9070ceb9"
        assert BlissConfig.recorded(before_retry).fit.retry_chamfer_mm is None
        # and a round recorded before f learned from R_PCA's manual registrations too (no `pca_pairs` then)
        before_pca_pairs = {k: v for k, v in two_passes.items() if k != "pca_pairs"}
        before_pca_pairs["fit"] = {k: v for k, v in before_pca_pairs["fit"].items()
                                   if k not in ("bone_length_sd", "fine_shape_prior_scale")}
        assert BlissConfig.recorded(before_pca_pairs).digest() == "ce44ffd56f177416"
        assert not BlissConfig.recorded(before_pca_pairs).pca_pairs
        # and a round recorded before g fitted segment lengths beside the space (no `bone_length_sd` then)
        before_lengths = dict(two_passes)
        before_lengths["fit"] = {k: v for k, v in before_lengths["fit"].items()
                                 if k not in ("bone_length_sd", "fine_shape_prior_scale")}
        assert BlissConfig.recorded(before_lengths).digest() == "c2ce6296a3aea651"
        assert BlissConfig.recorded(before_lengths).fit.bone_length_sd is None
        assert BlissConfig(deformer="none").replace(fit=FitConfig(bone_length_sd=None, fine_shape_prior_scale=None),
                                                    final_fit=FinalFitConfig(passes=2, first_pose_iterations=None)
                                                    ).digest() == "281422d6efae38a1"
        # and a round recorded before the betas' prior held in g's fine stage (no `fine_shape_prior_scale` then)
        before_hold = dict(two_passes)
        before_hold["fit"] = {k: v for k, v in before_hold["fit"].items() if k != "fine_shape_prior_scale"}
        assert BlissConfig.recorded(before_hold).digest() == "1937e0154e3fac35"
        assert BlissConfig.recorded(before_hold).fit.fine_shape_prior_scale is None
        # and a round recorded with the betas' prior held and two passes of the final fit (no new setting: the
        # record says passes = 2)
        assert BlissConfig.recorded(two_passes).digest() == "2dbd6a74e123752d"
        # and a round recorded with one pass and f's correction from the pose alone (no `correction_shape` then)
        one_pass = dict(two_passes, final_fit=dict(two_passes["final_fit"], passes=1))
        assert BlissConfig.recorded(one_pass).digest() == "eb65017bdadaad88"
        assert not BlissConfig.recorded(one_pass).njf.correction_shape
        assert BlissConfig().final_fit.passes == 1 and BlissConfig().njf.correction_shape
        # and a round recorded before the first pose step of the final fit had its own number of iterations
        # (sessions 13-15: the default settings then) keeps the digest it had
        same_steps = dict(one_pass, njf={k: v for k, v in BlissConfig().to_dict()["njf"].items() if k != "patience"})
        assert BlissConfig.recorded(same_steps).digest() == "5d1b741449a2f8c4"
        assert BlissConfig.recorded(same_steps).final_fit.first_pose_iterations is None
        assert BlissConfig().final_fit.first_pose_iterations == 4
        # and a round recorded before the final fit had a space of its own (session 15's defaults)
        own_first_step = BlissConfig().to_dict()
        del own_first_step["final_fit"]["residual_components"], own_first_step["final_fit"]["calibration_components"]
        del own_first_step["njf"]["patience"]
        assert BlissConfig.recorded(own_first_step).digest() == "d188fd6e4b3ae9f9"
        assert BlissConfig.recorded(own_first_step).residual_components == 0
        # and a round recorded before the calibration of the registrations (sessions 16-17's defaults)
        own_space = BlissConfig().to_dict()
        del own_space["final_fit"]["calibration_components"], own_space["njf"]["patience"]
        assert BlissConfig.recorded(own_space).digest() == "8becacac1d9a4daf"
        assert BlissConfig.recorded(own_space).calibration_components == 0
        assert BlissConfig().residual_components == 32 and BlissConfig().calibration_components == 200
        assert BlissConfig(deformer="none").calibration_components == 0  # no f: no pairs to learn it from
        # and a round recorded before f's training stopped early (sessions 18-19's defaults)
        every_epoch = BlissConfig().to_dict()
        del every_epoch["njf"]["patience"]
        assert BlissConfig.recorded(every_epoch).digest() == "866c53a0cafa640d"
        assert BlissConfig.recorded(every_epoch).njf.patience is None and BlissConfig().njf.patience == 12
        # the pairs made from earlier rounds' registrations change the calibration, whose version keys the model;
        # the digest does not see them, and a round recorded before them learns from the manual pairs alone
        made = BlissConfig().to_dict()
        del made["final_fit"]["calibration_made_pairs"]
        assert BlissConfig.recorded(made).final_fit.calibration_made_pairs == 0
        assert BlissConfig.recorded(made).digest() == BlissConfig().digest()
        assert BlissConfig().final_fit.calibration_made_pairs == 1000
        assert BlissConfig().digest() == "a06a2508bec9d464"
        assert BlissConfig().final_fit.enabled and BlissConfig.recorded(BlissConfig().to_dict()) == BlissConfig()
        assert BlissConfig.from_dict({"final_fit": {"laplacian_weight": 30.0}}).digest() != BlissConfig().digest()

    def test_settings_of_older_versions_load(self):
        """round.json of older versions: use_njf false is the "none" deformer; use_njf true keeps `deformer`."""
        old = {k: v for k, v in BlissConfig().to_dict().items() if k != "deformer"}
        assert BlissConfig.from_dict(dict(old, use_njf=False)).deformer == "none"
        assert BlissConfig.from_dict(dict(old, use_njf=True)) == BlissConfig()
        assert BlissConfig.from_dict(dict(old, use_njf=True, deformer="edge")).deformer == "edge"
        assert BlissConfig.from_dict(dict(old, use_njf=False, deformer="njf")).deformer == "none"
        assert "use_njf" not in BlissConfig().to_dict()

    def test_only_njf_trains_and_each_deformer_has_its_own_digest(self):
        cfgs = [BlissConfig(deformer=d) for d in ("none", "njf", "displacement", "edge")]
        assert [c.trains for c in cfgs] == [False, True, False, False]
        assert len({c.digest() for c in cfgs}) == 4
        assert all(BlissConfig.from_dict(c.to_dict()) == c for c in cfgs)
