"""EstimatorConfig: one schema for the TOML checker and the estimators, and the flat table a
recording stores (old recordings' tables included)."""

import json
from dataclasses import fields

import pytest

from agent.core.config import AgentConfig
from agent.core.estimator_config import (
    MEMBERS, EnsembleConfig, EstimatorConfig, PriorConfig, rules,
)
from agent.estimation.ensemble import Ensemble, make_estimator
from agent.estimation.estimator import CurrentEstimator
from agent.recording.recorder import Recorder
from agent.shell.config import ConfigError, validate_config
from agent.recording.reader import recorded_config


def test_every_option_is_checked_by_the_rule_its_field_carries():
    # the TOML checker reads the configuration's own schema: each option's default passes its
    # rule, and a value the rule refuses is refused naming the table and the key
    for cls in (EstimatorConfig, PriorConfig, EnsembleConfig):
        for f in fields(cls):
            rule = f.metadata.get("rule")
            if rule is None or f.default is None:
                continue
            default = list(f.default) if isinstance(f.default, tuple) else f.default
            assert rule.check(default, f.name) == f.default
    assert set(rules()) >= {"kernel", "time_model", "members", "noise_rel", "steady_var_mps2"}
    with pytest.raises(ConfigError, match=r"cfg \[estimator\] n_segments = 0: expected an integer >= 1"):
        validate_config({"estimator": {"n_segments": 0}}, "cfg")
    with pytest.raises(ConfigError, match=r"cfg \[estimator\]: unknown key 'lengthscale'"):
        validate_config({"estimator": {"lengthscale": 3.0}}, "cfg")


def test_a_toml_table_becomes_the_config_the_estimator_is_built_from():
    got = validate_config({"estimator": {"time_model": "se", "constituents": ["M2"], "length_m": 50000}}, "cfg")
    config = got["estimator"]
    assert config == EstimatorConfig(prior=PriorConfig(time_model="se", constituents=("M2",), length_m=50e3))
    est = make_estimator(config)
    assert isinstance(est, CurrentEstimator) and est.config == config
    ens = make_estimator(validate_config({"estimator": {"members": ["static", "tidal"], "latitude_deg": 43.0}},
                                         "cfg")["estimator"])
    assert isinstance(ens, Ensemble) and ens.members == ("static", "tidal")
    assert ens.member_config("tidal").prior == MEMBERS["tidal"]
    # without a latitude there is no inertial period: that member goes without the term
    assert "inertial" not in Ensemble(members=("tidal",)).member_config("tidal").prior.constituents
    with pytest.raises(ConfigError, match="'time_model' .* and 'members'"):
        validate_config({"estimator": {"time_model": "se", "members": ["static"]}}, "cfg")
    with pytest.raises(ConfigError, match="equator"):
        validate_config({"estimator": {"constituents": ["inertial"], "latitude_deg": 0.0}}, "cfg")


@pytest.mark.parametrize("table", [
    {},
    {"time_model": "static"},                                    # one static prior, not the ensemble
    {"time_model": "se", "constituents": ["M2", "K1", "inertial"], "latitude_deg": 43.0, "learn_every": 0},
    {"kernel": "helmholtz", "length_m": 20000.0, "fixed": ["length_m"], "learn_speed_scale": False},
    {"members": ["persistence", "static"], "combine": "stacking", "prior_dives": 3.0},
    {"forecast_score": "own"},
])
def test_the_flat_table_of_a_recording_reads_back_to_the_same_config(table):
    # the tables recordings have always stored (the options as given, lists from JSON)
    config = EstimatorConfig.from_options(table)
    again = EstimatorConfig.from_options(config.to_dict())
    assert again == config
    assert (config.prior is None) == (not set(table) & {"time_model", "length_m"})
    for name, value in table.items():
        group = config.prior if name in ("time_model", "constituents", "length_m", "fixed") else \
            config.ensemble if name in ("members", "combine", "prior_dives", "forecast_score") else config
        assert getattr(group, name) == (tuple(value) if isinstance(value, list) else value)


def test_options_over_a_config_and_what_each_estimator_refuses():
    base = EstimatorConfig(n_segments=20)
    est = CurrentEstimator(base, time_model="se")
    assert est.config.n_segments == 20 and est.config.prior.time_model == "se"
    assert CurrentEstimator().config.prior == PriorConfig()
    with pytest.raises(ValueError, match="an ensemble's options go to an Ensemble"):
        CurrentEstimator(members=("static",))
    with pytest.raises(ValueError, match="'tau_s' shapes one prior"):
        Ensemble(tau_s=3600.0)
    with pytest.raises(TypeError, match="unknown estimator option 'lengthscale'"):
        CurrentEstimator(lengthscale=3.0)
    with pytest.raises(ValueError, match="unknown time_model 'ar1'"):
        PriorConfig(time_model="ar1")
    with pytest.raises(ValueError, match="prior_weights must give every member a positive weight"):
        EnsembleConfig(members=("static",), prior_weights={"static": 0.0})


def _recording(path, config_json: str) -> None:
    rec = Recorder(path.parent, metadata={"config": config_json, "version": "driftnav"}, path=path)
    rec.close()


def test_a_recording_keeps_its_estimator_config_and_old_ones_still_load(tmp_path):
    config = AgentConfig(estimator=EstimatorConfig.from_options({"time_model": "se", "constituents": ["M2"],
                                                                 "n_segments": 25}))
    _recording(tmp_path / "new.mcap", json.dumps(config.metadata(), default=str))
    assert recorded_config(tmp_path / "new.mcap").estimator == config.estimator
    # a recording of an earlier version: the estimator's options as the user gave them, one of
    # them unknown to this version (left out)
    old = {"learn_every": 1, "estimator": {"kernel": "incompressible", "time_model": "matern52", "tau_s": 3600,
                                           "retired_option": 3}}
    _recording(tmp_path / "old.mcap", json.dumps(old))
    got = recorded_config(tmp_path / "old.mcap").estimator
    assert got == EstimatorConfig(prior=PriorConfig(time_model="matern52", tau_s=3600))
    assert isinstance(make_estimator(got), CurrentEstimator)
