"""What an estimator is told: `EstimatorConfig`, one typed configuration with one schema.

Three groups of options:

- `PriorConfig`: what shapes one prior (its scales, its time model and constituents, the
  learning grid). With a prior (`EstimatorConfig.prior`) the estimator is one `CurrentEstimator`;
  without, it is the `Ensemble` of candidate priors (`MEMBERS`), each member with its own.
- `EnsembleConfig`: how the ensemble combines its members (only without a prior).
- the fields of `EstimatorConfig` itself, shared by every estimator: the spatial kernel family,
  EM, the drift-noise prior, learning's cadence and window, the vehicle's speed scale.

Every field carries its `Rule` (type, range, unit) in its metadata: the TOML checker reads the
same schema (`rules()`), so an option is added here alone (its field, default and rule) and
read where it is used. A field without a rule (`prior_weights`) is set from Python only. In a
TOML `[estimator]` table and in a recording's metadata the three groups are one flat table
(`from_options`, `to_dict`), in which any prior option makes it one prior.

The checks that need no estimation (names, combinations, ranges of the ensemble's numbers) run
here, on construction; what needs the estimator's own maths (an inertial term at the equator)
is checked when the estimator is built.
"""

from __future__ import annotations

import math
from dataclasses import MISSING, dataclass, field, fields, replace

from agent.core.records import MAX_DRIFT_SPEED_MPS
from agent.core.rules import Rule

KERNEL_NAMES = ("incompressible", "standard", "helmholtz")
TIME_MODELS = ("static", "se", "matern52", "matern12")
MODES = ("integral", "paper")
CONSTITUENTS = ("M2", "S2", "K1", "O1", "inertial")
# Length scales scanned before optimising: log-spaced over the 10-250 km of ocean mesoscale fields.
LENGTH_GRID_M = (15e3, 25e3, 40e3, 60e3, 100e3, 150e3, 250e3)
COMBINE_RULES = ("bma", "stacking")
# What weights the means of the ensemble's drift forecasts: each member's forecast mean scored
# under the ensemble's own forecast covariance ("shared": the mean alone counts), or the member's
# own calibrated density ("own": the weights of the field and of every covariance).
FORECAST_SCORES = ("shared", "own")
FORGETTING = 0.8         # dynamic model averaging: the weights remember about 1 / (1 - 0.8) = 5 dives
CALIBRATION_DOF = 4.0    # strength of the calibration prior (inverse-gamma, mean scale 1), in chi-square dof
PRIOR_DIVES = 2.0        # strength of the stacking prior, in dives
# Observations from which an estimate switches to the scalable form (docs/estimation.md, "Cost
# that does not grow": where its update became cheaper than the exact one's, bench.update_latency).
SCALABLE_FROM = 200

_POSITIVE_M = Rule("number", 0.0, low_open=True, unit="m")
_POSITIVE_S = Rule("number", 0.0, low_open=True, unit="s")
_POSITIVE_MPS = Rule("number", 0.0, low_open=True, unit="m/s")
_POSITIVE_MPS2 = Rule("number", 0.0, low_open=True, unit="m²/s²")
_SHARE = Rule("number", 0.0)


def option(default, rule: Rule | None):
    """A configuration field: its default and the rule a TOML value must follow (None: Python only)."""
    return field(default=default, metadata={"rule": rule})


@dataclass(frozen=True)
class PriorConfig:
    """What shapes one prior (the centres of its hyperparameter priors; see agent.estimation.prior).

    time_model : coherence of the field in time; constituents : quasi-periodic terms (tides, and
    "inertial", which needs a latitude); length_m, var_mps2 : the spatial scale and per-component
    variance; tau_s : the coherence time; tide_var_mps2 : each oscillating term's variance
    ("absent"), tide_length_m and tide_tau_s its fixed scales; steady_var_mps2 : with a time
    model, the variance of a permanent part beside the evolving one (None: no such part);
    fixed : spatial parameters held at their values; length_starts_m : the learning's grid."""

    time_model: str = option("static", Rule("str", choices=TIME_MODELS))
    constituents: tuple[str, ...] = option((), Rule("list", choices=CONSTITUENTS))
    length_m: float = option(35e3, _POSITIVE_M)
    var_mps2: float = option(0.5, _POSITIVE_MPS2)
    tau_s: float = option(2 * 86400.0, _POSITIVE_S)
    tide_var_mps2: float = option(1e-4, _POSITIVE_MPS2)
    tide_length_m: float = option(300e3, _POSITIVE_M)
    tide_tau_s: float = option(10 * 86400.0, _POSITIVE_S)
    steady_var_mps2: float | None = option(None, Rule("number", 0.0, 4.0, low_open=True, unit="m²/s²",
                                                      optional=True))
    fixed: tuple[str, ...] = option((), Rule("list"))
    length_starts_m: tuple[float, ...] = option(LENGTH_GRID_M, Rule("list"))

    def __post_init__(self) -> None:
        s = self.steady_var_mps2
        if s is not None and self.time_model == "static":
            raise ValueError("steady_var_mps2 adds a permanent part to a time-varying field: it needs time_model "
                             "'se', 'matern52' or 'matern12', not 'static'")
        if s is not None and not (isinstance(s, (int, float)) and math.isfinite(s) and s > 0):
            raise ValueError(f"steady_var_mps2 must be a positive variance (m^2/s^2), got {s!r}")
        if self.time_model not in TIME_MODELS:
            raise ValueError(f"unknown time_model {self.time_model!r}: expected one of {TIME_MODELS}")
        for c in self.constituents:
            if c not in CONSTITUENTS:
                raise ValueError(f"unknown constituent {c!r}: expected any of {CONSTITUENTS}")


_MARKOV = PriorConfig(time_model="matern12", tau_s=86400.0)
# The ensemble's candidate priors, by name.
MEMBERS = {
    "persistence": _MARKOV,
    "static": PriorConfig(),
    "spacetime": PriorConfig(time_model="se"),
    "tidal": PriorConfig(time_model="se", constituents=CONSTITUENTS),
    "tidal-persistence": replace(_MARKOV, length_m=300e3, constituents=CONSTITUENTS),
}
DEFAULT_MEMBERS = tuple(MEMBERS)
# Prior weights: the persistence-like member as much as three others, so that before the dives
# say otherwise the forecast stays near what a pilot would assume.
PRIOR_WEIGHTS = {"persistence": 3.0, "static": 1.0, "spacetime": 1.0, "tidal": 1.0, "tidal-persistence": 1.0}


def _positive(value, name: str) -> float:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a positive number, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class EnsembleConfig:
    """How the ensemble combines its members (agent.estimation.ensemble).

    members : names from `MEMBERS`, at least one; combine : "bma" (dynamic model averaging with
    `forgetting` in (0, 1], 1 being plain Bayesian model averaging) or "stacking" (with a prior of
    `prior_dives` dives); forecast_score : what weights the drift forecasts' means: "shared"
    scores each member's forecast mean under the ensemble's own forecast covariance, "own" uses
    the weights of the field and the covariances (each member's own calibrated density);
    prior_weights : {name: weight} before any dive is scored (normalised; None: PRIOR_WEIGHTS);
    calibration_dof : each member's calibration prior, in chi-square dof."""

    members: tuple[str, ...] = option(DEFAULT_MEMBERS, Rule("list", choices=tuple(MEMBERS)))
    combine: str = option("bma", Rule("str", choices=COMBINE_RULES))
    forecast_score: str = option("shared", Rule("str", choices=FORECAST_SCORES))
    prior_weights: dict | None = option(None, None)
    forgetting: float = option(FORGETTING, Rule("number", 0.0, 1.0, low_open=True))
    calibration_dof: float = option(CALIBRATION_DOF, Rule("number", 2.0, low_open=True))
    prior_dives: float = option(PRIOR_DIVES, Rule("number", 0.0, low_open=True))

    def __post_init__(self) -> None:
        members = self.members
        if not members:
            raise ValueError("an ensemble needs at least one member")
        unknown = [m for m in members if m not in MEMBERS]
        if unknown:
            raise ValueError(f"unknown ensemble member {unknown[0]!r}: expected any of {tuple(MEMBERS)}")
        if len(set(members)) != len(members):
            raise ValueError(f"ensemble members repeat: {members}")
        if self.combine not in COMBINE_RULES:
            raise ValueError(f"unknown combine rule {self.combine!r}: expected one of {COMBINE_RULES}")
        if self.forecast_score not in FORECAST_SCORES:
            raise ValueError(f"unknown forecast_score {self.forecast_score!r}: expected one of {FORECAST_SCORES}")
        weights = self.weights
        if any(m not in weights for m in members) or not all(weights[m] > 0 for m in members):
            raise ValueError(f"prior_weights must give every member a positive weight, got {weights}")
        if _positive(self.forgetting, "forgetting") > 1:
            raise ValueError(f"forgetting must be in (0, 1], got {self.forgetting!r}")
        if _positive(self.calibration_dof, "calibration_dof") <= 2:
            raise ValueError(f"calibration_dof must exceed 2 (a t with finite variance), got {self.calibration_dof!r}")
        _positive(self.prior_dives, "prior_dives")

    @property
    def weights(self) -> dict:
        """The prior weights by member name (PRIOR_WEIGHTS unless given)."""
        return dict(PRIOR_WEIGHTS if self.prior_weights is None else self.prior_weights)


@dataclass(frozen=True)
class EstimatorConfig:
    """What an estimator is told (module docstring). The shared options:

    kernel : spatial family; mode : "integral" (each dive a drift observation) or "paper" (its
    pseudo-targets); latitude_deg : for the inertial term (None: the agent's frame origin's);
    noise_rate_mps, noise_rel, noise_distance_rel, noise_surface_mps : drift-noise prior centres;
    n_segments : EM segments per dive; max_em_iter, em_tol_m : EM's stopping rule; learn_every :
    re-learn after every k-th cycle (0: never by itself); learn_window : the most recent
    observations learned on; store_nodes : Gauss-Legendre nodes kept per dive (None: every
    segment); pseudo_std_mps : noise of the paper mode's pseudo-targets; learn_speed_scale : learn
    the through-water speed-scale error and heading bias (None: not said, off unless the agent
    turns it on for dives dead-reckoned at a nominal speed); speed_scale_std,
    heading_bias_std_rad : their prior stds; max_drift_speed_mps : the fastest current a drift
    may imply; scalable_from : from this many observations on, the estimate takes the form whose
    cost per dive does not grow (agent.estimation.scalable; 0: never)."""

    kernel: str = option("incompressible", Rule("str", choices=KERNEL_NAMES))
    mode: str = option("integral", Rule("str", choices=MODES))
    latitude_deg: float | None = option(None, Rule("number", -90.0, 90.0, unit="deg", optional=True))
    noise_rate_mps: float = option(1e-3, _POSITIVE_MPS)
    noise_rel: float = option(0.03, _SHARE)
    noise_distance_rel: float = option(0.01, _SHARE)
    noise_surface_mps: float = option(0.05, _POSITIVE_MPS)
    n_segments: int = option(40, Rule("int", 1))
    max_em_iter: int = option(30, Rule("int", 1))
    em_tol_m: float = option(1.0, _POSITIVE_M)
    learn_every: int = option(1, Rule("int", 0))
    learn_window: int = option(60, Rule("int", 1))
    store_nodes: int | None = option(8, Rule("int", 0))
    pseudo_std_mps: float = option(0.01, _POSITIVE_MPS)
    learn_speed_scale: bool | None = option(None, Rule("bool"))
    speed_scale_std: float = option(0.3, _SHARE)
    heading_bias_std_rad: float = option(0.1, _SHARE)
    max_drift_speed_mps: float = option(MAX_DRIFT_SPEED_MPS, _POSITIVE_MPS)
    scalable_from: int = option(SCALABLE_FROM, Rule("int", 0))
    prior: PriorConfig | None = None          # one prior; None: the ensemble's members
    ensemble: EnsembleConfig | None = None    # the ensemble's options (None: the defaults); only without a prior

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"unknown mode {self.mode!r}: expected 'integral' or 'paper'")
        if self.kernel not in KERNEL_NAMES:
            raise ValueError(f"unknown kernel {self.kernel!r}: expected one of {KERNEL_NAMES}")
        if self.prior is not None and self.ensemble is not None:
            shaping, combining = _set(self.prior) or ["time_model"], _set(self.ensemble) or ["members"]
            raise ValueError(f"estimator options {shaping[0]!r} (one prior) and {combining[0]!r} (an ensemble of "
                             f"priors) do not go together: choose one")

    @classmethod
    def from_options(cls, options: dict | None = None, base: EstimatorConfig | None = None) -> EstimatorConfig:
        """The configuration a flat table of options describes, over `base` (default: the defaults):
        prior options set (or make) its prior, ensemble options its ensemble; lists become tuples.
        TypeError naming an option that is none of these."""
        base = base or cls()
        groups: dict = {"": {}, "prior": {}, "ensemble": {}}
        for name, value in (options or {}).items():
            group = _GROUP_OF.get(name)
            if group is None:
                raise TypeError(f"unknown estimator option {name!r}: expected one of {', '.join(sorted(_GROUP_OF))}")
            groups[group][name] = tuple(value) if isinstance(value, list) else value
        out = groups[""]
        for group, kind in (("prior", PriorConfig), ("ensemble", EnsembleConfig)):
            if groups[group]:
                out[group] = replace(getattr(base, group) or kind(), **groups[group])
        return replace(base, **out)

    def to_dict(self) -> dict:
        """The flat table (TOML's and a recording's form) that `from_options` reads back to this
        configuration: the options that differ from their defaults (a prior names its time model)."""
        out = {name: getattr(self, name) for name in _set(self)}
        if self.prior is not None:
            out |= {name: getattr(self.prior, name) for name in _set(self.prior) or ["time_model"]}
        if self.ensemble is not None:
            out |= {name: getattr(self.ensemble, name) for name in _set(self.ensemble)}
        return out


def _options(cls) -> list:
    return [f for f in fields(cls) if "rule" in f.metadata]


def _set(config) -> list[str]:
    """Names of the options of `config` (one group) that differ from their defaults, in field order."""
    return [f.name for f in _options(type(config)) if getattr(config, f.name) != f.default]


_GROUP_OF = {f.name: group for group, cls in (("", EstimatorConfig), ("prior", PriorConfig),
                                              ("ensemble", EnsembleConfig)) for f in _options(cls)}
OPTION_NAMES = tuple(_GROUP_OF)   # every option of the flat table
PRIOR_OPTIONS = tuple(f.name for f in _options(PriorConfig))
assert all(f.default is not MISSING for cls in (EstimatorConfig, PriorConfig, EnsembleConfig) for f in _options(cls))


def rules() -> dict[str, Rule]:
    """The rule of every option a TOML `[estimator]` table may set, by name (one flat table)."""
    return {f.name: f.metadata["rule"] for cls in (EstimatorConfig, PriorConfig, EnsembleConfig)
            for f in _options(cls) if f.metadata["rule"] is not None}
