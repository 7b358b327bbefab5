"""Derivatives of kernel blocks with respect to their log-parameters (exact likelihood gradients).

`parts_grads(kernel, off)` yields d(ee, en, nn)/d(log p), each (Na, Nb), for every learnable
parameter p of `kernel`, in the order of `kernel.theta`. Learning contracts each with the
likelihood's weight matrix at once, so only one derivative is held at a time.

With r = |d|^2 / l^2 every spatial block is e (c0 + c1 prod / l^2), e = var exp(-r / 2), c0 = 1
on the diagonal blocks and 0 off it (c1 = 0 for `Standard`):

    d/d log var = the block itself,    d/d log l = block (r - 2) + 2 c0 e.

A space-time block is the spatial block times the time factor k_t(dt): the spatial parameters'
derivatives are the spatial ones times k_t, a time parameter's is the spatial block times
dk_t/d log tau, with (x = dt / tau)

    SE and the oscillation's envelope: k_t x^2,    Matern-5/2 (s = sqrt5 |dt| / tau): s^2 (1 + s) e^-s / 3,
    Matern-1/2: k_t |x|.

Rules are looked up by exact class: a subclass may change the formula, so it has none until it
is given one, and `has_grads` tells learning to fall back on numerical differences.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from agent.estimation.kernels import (
    CurlFree, Incompressible, Kernel, Offsets, Oscillation, SpaceTime, Standard, Sum, TimeMatern12, TimeMatern52,
    TimeSE,
    gaussian_envelope,
)

def _se_grads(kernel, off: Offsets, factor):
    names = kernel.learnable_names
    if not names:
        return
    e, inv_l2 = kernel.se_at(off, factor)
    parts = kernel.combine_at(off, e.copy(), inv_l2)   # a copy: `Standard` hands `e` back as a block
    for name in names:
        if name == "var_mps2":
            yield parts
        elif name == "length_m":
            r = np.multiply(off.d2, inv_l2)
            r -= 2.0
            two_e = np.multiply(e, 2.0)
            ee, en, nn = (np.multiply(p, r) for p in parts)
            ee += two_e
            nn += two_e
            yield ee, en, nn
        else:
            raise ValueError(f"no derivative rule for parameter {name!r} of {type(kernel).__name__}")


def _time_grads(time, dt: np.ndarray) -> list[np.ndarray]:
    """dk_t / d log p for each learnable parameter p of a time factor."""
    out = []
    for name in time.learnable_names:
        if name != "tau_s":
            raise ValueError(f"no derivative rule for parameter {name!r} of {type(time).__name__}")
        if type(time) is TimeMatern52:
            s = (math.sqrt(5.0) / time.tau_s) * np.abs(dt)
            out.append(s * s * (1.0 + s) * np.exp(-s) / 3.0)
        elif type(time) is TimeMatern12:
            out.append(time.factor(dt) * (np.abs(dt) / time.tau_s))
        else:
            x2 = dt * (1.0 / time.tau_s)
            x2 *= x2
            out.append(time.factor(dt) * x2)
    return out


def _spacetime_grads(kernel: SpaceTime, off: Offsets, factor):
    f = kernel.time.factor(off.dt)
    yield from parts_grads(kernel.space, off, f if factor is None else f * factor)
    for df in _time_grads(kernel.time, off.dt):
        yield kernel.space.parts_at(off, kernel.space.time_cache(off), df if factor is None else df * factor)


def _amplitude_only_oscillation(term):
    """Grouping key of an oscillating term whose one learnable parameter is its amplitude (None
    for any other term): such terms share their spatial block at unit variance and envelope."""
    if type(term) is SpaceTime and type(term.time) is Oscillation and \
            type(term.space) in (Incompressible, CurlFree, Standard) and \
            term.space.learnable_names == ("var_mps2",) and not term.time.learnable_names:
        return type(term.space), term.space.length_m, term.time.tau_s
    return None


def _sum_grads(kernel: Sum, off: Offsets, factor):
    """The terms' derivatives in turn; an oscillating term's amplitude derivative is its own block,
    the group's unit spatial block (one exponential for the group) times s^2 cos(w dt), formed
    separably as s^2 (cos w t_a cos w t_b + sin w t_a sin w t_b) (no cosine per entry)."""
    unit: dict = {}
    for term in kernel.terms:
        key = _amplitude_only_oscillation(term)
        if key is None:
            yield from parts_grads(term, off, factor)
            continue
        if key not in unit:
            env = gaussian_envelope(off.dt, term.time.tau_s)
            if factor is not None:
                env *= factor
            unit[key] = replace(term.space, var_mps2=1.0).parts_at(off, None, env)
        omega = 2.0 * math.pi / term.time.period_s
        wa, wb = omega * off.ta, omega * off.tb
        c = np.outer(np.cos(wa), np.cos(wb))
        c += np.outer(np.sin(wa), np.sin(wb))
        c *= term.space.var_mps2
        yield tuple(p * c for p in unit[key])


_RULES = {Incompressible: _se_grads, CurlFree: _se_grads, Standard: _se_grads,
          SpaceTime: _spacetime_grads, Sum: _sum_grads}
_TIME_RULES = (TimeSE, TimeMatern52, TimeMatern12, Oscillation)


def has_grads(kernel) -> bool:
    """Whether `parts_grads` knows every part of `kernel` (and each of their learnable parameters)."""
    if type(kernel) in _TIME_RULES:
        return set(kernel.learnable_names) <= {"tau_s"}
    if type(kernel) not in _RULES:
        return False
    if type(kernel) is Sum:
        return all(has_grads(t) for t in kernel.terms)
    if type(kernel) is SpaceTime:
        return has_grads(kernel.space) and has_grads(kernel.time)
    return set(kernel.learnable_names) <= {"length_m", "var_mps2"}


def parts_grads(kernel: Kernel, off: Offsets, factor=None):
    """Yield d(ee, en, nn)/d(log p) at the offsets `off` (times a scalar covariance `factor` if
    given) for each learnable parameter p of `kernel`, in the order of `kernel.theta`."""
    rule = _RULES.get(type(kernel))
    if rule is None:
        raise ValueError(f"no derivative rule for kernel {type(kernel).__name__}")
    yield from rule(kernel, off, factor)
