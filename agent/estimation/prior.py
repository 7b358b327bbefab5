"""The estimator's prior: which kernel its options build, and how its hyperparameters are learned.

Kernel: the spatial kernel ("incompressible", "standard", "helmholtz"), times a coherence
factor in time unless `time_model="static"`, plus one quasi-periodic term per constituent,
each `Incompressible(l_c, s_c^2) * Oscillation(period_c, tau_c)` (`Standard` for the standard
kernel) with fixed large l_c and tau_c and a learned amplitude s_c^2 whose prior centre is
small: a constituent is absent unless the drifts say otherwise.

Learning is MAP-II: maximise log p(drifts | theta) + log p(theta) over the unconstrained
(log) parameters with L-BFGS-B, p(theta) log-normal about the configured starting values
with the spreads the parameters carry. The likelihood of a few correlated drifts is
multimodal in the length scale, so the posterior is first evaluated on a grid of length
scales (`length_starts_m`, the other parameters at their current values) and the optimiser
starts from the current values, from the best grid point and, with constituents, from every
constituent present; the best result is kept.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
from scipy.optimize import minimize

from agent.core.estimator_config import CONSTITUENTS, EstimatorConfig
from agent.estimation.gp import FunctionalGP
from agent.estimation.noise import DriftNoise, FleetNoise
from agent.estimation.kernels import Incompressible, Kernel, SpaceTime, SquaredExponential, Standard, Sum, make_kernel
from agent.estimation.time_factors import (
    TIDAL_PERIODS_S, Oscillation, TimeMatern12, TimeMatern52, TimeSE, inertial_period_s,
)

assert set(CONSTITUENTS) == set(TIDAL_PERIODS_S) | {"inertial"}, "every configurable constituent has a period"
# A start with every oscillating term present (5 cm/s): from the absent end, the optimiser
# may not find a tide the drifts already show, since its amplitudes start at a flat prior
# centre and the field's coherence time can absorb it.
OSCILLATION_START_VAR_MPS2 = 0.05**2
GRID_SAME_LOG = np.log(1.5)  # a grid point within this factor of the current length is no new start
_FAILED = 1e300  # objective value of hyperparameters whose Gram matrix cannot be factorised


TIME_FACTORS = {"se": TimeSE, "matern52": TimeMatern52, "matern12": TimeMatern12}
STEADY_LABEL = "steady"   # the permanent part's hyperparameters: steady_length_m, steady_var_mps2


def validate_prior_options(config: EstimatorConfig) -> None:
    """Raise ValueError for what the configuration cannot build a prior from beyond its own checks
    (EstimatorConfig checks the names and combinations): an inertial term where f = 0."""
    lat = config.latitude_deg
    if "inertial" in config.prior.constituents and lat is not None and not np.isfinite(inertial_period_s(lat)):
        raise ValueError(f"no inertial oscillation at latitude {lat} (f = 0 at the equator)")


def period_s(constituent: str, latitude_deg: float | None) -> float:
    """A constituent's period; the inertial one needs the latitude (the agent passes its frame
    origin's when none is configured)."""
    if constituent != "inertial":
        return TIDAL_PERIODS_S[constituent]
    if latitude_deg is None:
        raise ValueError("constituent 'inertial' needs latitude_deg (f = 2 Omega sin(latitude)): configure it, "
                         "or let the agent take its frame origin's")
    return inertial_period_s(latitude_deg)


def build_kernel(config: EstimatorConfig) -> Kernel:
    """The prior kernel a configuration with a prior describes."""
    p = config.prior
    space = make_kernel(config.kernel, p.length_m, p.var_mps2, p.fixed)
    if p.time_model == "static":
        main = space
    else:
        never = ("tau_s",) if math.isinf(p.tau_s) else ()   # tau = inf is the static field, not a start
        factor = TIME_FACTORS[p.time_model](p.tau_s, fixed=never)
        main = SpaceTime(space, factor)
        if p.steady_var_mps2 is not None:
            # a permanent part beside the evolving one: the data share the variance between them
            steady = make_kernel(config.kernel, p.length_m, p.steady_var_mps2, p.fixed)
            main = Sum((replace(steady, label=STEADY_LABEL), main))
    if not p.constituents:
        return main
    family = Standard if config.kernel == "standard" else Incompressible
    terms = [SpaceTime(family(p.tide_length_m, p.tide_var_mps2, fixed=("length_m",)),
                       Oscillation(period_s(c, config.latitude_deg), p.tide_tau_s, fixed=("tau_s",)), label=c)
             for c in p.constituents]
    return Sum((main, *terms))


def build_noise(config: EstimatorConfig) -> DriftNoise:
    """The drift-noise prior a configuration describes (its scales are the prior centres)."""
    return DriftNoise(config.noise_rate_mps, config.noise_rel, distance_rel=config.noise_distance_rel,
                      surface_mps=config.noise_surface_mps)


def _with_length(kernel: Kernel, noise: DriftNoise, length_m: float) -> np.ndarray:
    """theta of (kernel, noise) with every learnable `length_m` of the main term set to `length_m`:
    a Sum's first term (not its constituents, nor a Helmholtz kernel's curl-free part), or each
    term of a Sum that starts with the steady part (steady and evolving alike)."""
    def main_length(k):
        if isinstance(k, Sum) and k.terms and k.terms[0].label != STEADY_LABEL:
            return replace(k, terms=(k.terms[0].rewrite(main_length), *k.terms[1:]))
        if isinstance(k, SquaredExponential) and "length_m" not in k.fixed:
            return replace(k, length_m=float(length_m))
        return None
    return np.concatenate([kernel.rewrite(main_length).theta, noise.theta])


def _with_amplitudes(kernel: Kernel, noise: DriftNoise, var_mps2: float) -> np.ndarray | None:
    """theta of (kernel, noise) with every learnable oscillating term's variance set to
    `var_mps2` (None when the kernel has none)."""
    changed = []

    def amplitude(k):
        if isinstance(k, SpaceTime) and isinstance(k.time, Oscillation) and "var_mps2" not in k.space.fixed:
            changed.append(k)
            return replace(k, space=replace(k.space, var_mps2=float(var_mps2)))
        return None
    started = kernel.rewrite(amplitude)
    return np.concatenate([started.theta, noise.theta]) if changed else None


def has_exact_gradient(kernel: Kernel, noise: DriftNoise) -> bool:
    """Whether every part of (kernel, noise) has a derivative rule (else: numerical differences)."""
    return kernel.has_gradient and isinstance(noise, (DriftNoise, FleetNoise)) and noise.has_log_grads()


def log_posterior(gp: FunctionalGP, kernel0: Kernel, noise0: DriftNoise):
    """The function learning minimises, of x = [kernel theta, noise theta] (log-parameters):
    (value, gradient) of -log p(observations | x) - log p(x) up to a constant, p(x) log-normal
    about (kernel0, noise0)'s values with the spreads the parameters carry. The gradient is
    exact where every part of the kernel has a derivative rule, else None. Non-factorisable
    hyperparameters give a huge value (and a zero gradient)."""
    kernel, noise = gp.kernel, gp.noise
    nk = kernel.n_params
    prior_mean = np.concatenate([kernel0.theta, noise0.theta])
    prior_var = np.concatenate([kernel.prior_log_std, noise.prior_log_std]) ** 2
    exact = has_exact_gradient(kernel, noise)

    def value_and_grad(x, with_grad: bool = True):
        x = np.asarray(x, dtype=np.float64)
        k, nz = kernel.with_theta(x[:nk]), noise.with_theta(x[nk:])
        try:
            if with_grad and exact:
                lml, g = gp.log_marginal_likelihood_and_grad(k, nz)
            else:
                lml, g = gp.log_marginal_likelihood(k, nz), None
        except np.linalg.LinAlgError:
            return _FAILED, (np.zeros(len(x)) if with_grad and exact else None)
        step = x - prior_mean
        f = -lml + 0.5 * np.sum(step * step / prior_var)
        return f, (None if g is None else -g + step / prior_var)

    return value_and_grad


def learn(gp: FunctionalGP, kernel0: Kernel, noise0: DriftNoise, length_starts_m=(), maxiter: int = 60):
    """(kernel, noise) maximising the posterior on `gp`'s observations, or None if no start improves
    on the current values. L-BFGS-B gets the exact gradient when the kernel has one (a forward
    difference on a likelihood carrying ~1e-10 of rounding is wrong by ~1e-2 near the optimum,
    so the search would stop wherever the rounding sends it)."""
    gp = gp.keeping_offsets()   # the window's node offsets are the same at every evaluation
    kernel, noise = gp.kernel, gp.noise
    nk = kernel.n_params
    bounds = kernel.bounds + noise.bounds
    posterior = log_posterior(gp, kernel0, noise0)
    exact = has_exact_gradient(kernel, noise)

    def objective(x):
        return posterior(x, with_grad=False)[0]

    lo, hi = np.array(bounds).T
    x_now = np.clip(np.concatenate([kernel.theta, noise.theta]), lo, hi)
    best_x, best_f = x_now, objective(x_now)
    f_now = best_f
    # a cheap scan of the length-scale grid (one likelihood each); the optimiser then starts from
    # the current values and from the best grid point
    grid = [np.clip(_with_length(kernel, noise, l), lo, hi) for l in length_starts_m]
    starts = [x_now]
    if grid:
        x_grid = min(grid, key=objective)
        if np.max(np.abs(x_grid - x_now)) > GRID_SAME_LOG:
            starts.append(x_grid)
    x_osc = _with_amplitudes(kernel, noise, OSCILLATION_START_VAR_MPS2)
    if x_osc is not None:
        x_osc = np.clip(x_osc, lo, hi)
        if np.max(np.abs(x_osc - x_now)) > GRID_SAME_LOG:
            starts.append(x_osc)
    for x0 in starts:
        if exact:
            res = minimize(posterior, x0, jac=True, method="L-BFGS-B", bounds=bounds, options={"maxiter": maxiter})
        else:
            res = minimize(objective, x0, method="L-BFGS-B", bounds=bounds, options={"maxiter": maxiter})
        if np.all(np.isfinite(res.x)) and res.fun < best_f:
            best_x, best_f = res.x, res.fun
    if not best_f < f_now:
        return None
    return kernel.with_theta(best_x[:nk]), noise.with_theta(best_x[nk:])
