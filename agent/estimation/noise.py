"""The drift observation's noise model: what a drift's error is made of, learned with the kernel."""

from __future__ import annotations

from dataclasses import dataclass

from agent.estimation.params import Parameterised, parameter

NOISE_PRIOR_LOG_STD = 1.5  # noise scales are known to within a factor of a few (log-normal prior spread)


@dataclass(frozen=True)
class DriftNoise(Parameterised):
    """Per-axis variance of a drift observation.

    GPS error at both ends of the dive (known from the fixes) plus a dead-reckoning / model term
    that grows with the dive: `rate_mps * duration` and `rel * |drift|`, and a share `unknown`
    of the forecast's own std (how far the field was from known before the dive). All learned.
    """

    rate_mps: float = parameter(1e-3, 1e-5, 0.1, NOISE_PRIOR_LOG_STD)
    rel: float = parameter(0.03, 1e-4, 0.5, NOISE_PRIOR_LOG_STD)
    unknown: float = parameter(0.01, 1e-5, 1.0, NOISE_PRIOR_LOG_STD)

    def var_m2(self, gps_var_m2, duration_s, drift_m, forecast_std_m=0.0):
        return (gps_var_m2 + (self.rate_mps * duration_s) ** 2 + (self.rel * drift_m) ** 2
                + (self.unknown * forecast_std_m) ** 2)

    def has_log_grads(self) -> bool:
        """Whether `var_m2_log_grads` knows every learnable parameter (a subclass may change `var_m2`)."""
        return type(self) is DriftNoise and set(self.learnable_names) <= {"rate_mps", "rel", "unknown"}

    def var_m2_log_grads(self, duration_s, drift_m, forecast_std_m=0.0) -> list:
        """d var_m2 / d log p for each learnable parameter p, in the order of `theta`."""
        term = {"rate_mps": self.rate_mps * duration_s, "rel": self.rel * drift_m,
                "unknown": self.unknown * forecast_std_m}
        return [2.0 * term[name] ** 2 for name in self.learnable_names]
