"""Covariance kernels for a 2-D current field w = (east_mps, north_mps), in space and time.

A kernel is a small frozen dataclass. `parts(a, b)` returns the three distinct entries
(ee, en, nn), each (Na, Nb), of the symmetric 2x2 block covariance between w at points `a` and
w at points `b`; `cov(a, b)` assembles them into (Na, Nb, 2, 2) and `diag(a)` is the prior
covariance at each point, (Na, 2, 2). Points are (N, 2) ENU metres, or (N, 3) with the time in
seconds as a third column (a point without a time is at t = 0).

Parameters are `agent.estimation.params` fields (a bounded log transform and a weak prior
spread each), walked generically, so `Sum` and `SpaceTime` know nothing of what they hold.

Spatial kernels share one squared exponential e(d) = var exp(-|d|^2 / 2 l^2), d = a - b, in
u = d / l (the offsets and their products are computed once per evaluation, `Offsets`):

- `Incompressible`: w is the rotated gradient of a streamfunction psi ~ GP(0, s^2 exp(...)),
  w = (d psi/d north, -d psi/d east), var = s^2 / l^2 the variance of one component:
  ee = e (1 - u_n^2), en = e u_e u_n, nn = e (1 - u_e^2).
- `CurlFree`: w = grad chi, the Hessian-form counterpart (no vorticity).
- `Standard`: independent components, e I2 (the usual comparison kernel).
- `Helmholtz`: the Sum of an incompressible and a curl-free part (Berlinghieri et al. 2023).

In time, `SpaceTime(space, time)` multiplies a spatial kernel by a stationary factor of
dt = t_a - t_b (`agent.estimation.time_factors`): each product is still the covariance of the
curl of a streamfunction, divergence-free at every instant, and vanishes beyond the factor's
finite `horizon_s`, which the GP uses to skip observations.

Gradients: every kernel owns its derivative. `parts_grads(off)` yields d(ee, en, nn)/d(log p),
each (Na, Nb), for every learnable parameter p, in the order of `theta` (learning contracts each
with the likelihood's weight matrix at once, so only one derivative is held at a time). With
r = |d|^2 / l^2 every spatial block is e (c0 + c1 prod / l^2), e = var exp(-r / 2), c0 = 1 on
the diagonal blocks and 0 off it (c1 = 0 for `Standard`):

    d/d log var = the block itself,    d/d log l = block (r - 2) + 2 c0 e.

A space-time block is the spatial block times k_t(dt): the spatial parameters' derivatives are
the spatial ones times k_t, a time parameter's is the spatial block times dk_t/d log tau (the
factor's own `log_grads`); a `Sum`'s are its terms' in turn. A class has an exact derivative
only if it defines `parts_grads` itself (and so do its parts: `has_gradient`): a subclass may
change the formula, and learning then falls back on numerical differences.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field, replace

import numpy as np

from agent.core.estimator_config import KERNEL_NAMES
from agent.estimation.params import Parameterised, defines_own, parameter
from agent.estimation.time_factors import Oscillation, TimeFactor, TimeSE, gaussian_envelope

LENGTH_BOUNDS_M = (1e3, 1e6)
VAR_BOUNDS_MPS2 = (1e-7, 4.0)
# Spreads (log units) of the weak log-normal priors about the configured values. Length: real
# mesoscale scales (10-150 km) lie within 3 spreads of a 35 km centre, reachable when the drifts
# say so (a wider spread lets the few drifts of one survey square pick scales beyond what they
# resolve; a narrower one pins large gyres near the centre); variances: an order of magnitude
# between regions.
LENGTH_PRIOR_LOG_STD = 0.5
VAR_PRIOR_LOG_STD = 2.0
# The curl-free part of a Helmholtz kernel starts at this share of the divergence-free variance.
CURL_VAR_RATIO = 0.1


def _length(default=35e3):
    return parameter(default, *LENGTH_BOUNDS_M, LENGTH_PRIOR_LOG_STD)


def _var(default=0.5):
    return parameter(default, *VAR_BOUNDS_MPS2, VAR_PRIOR_LOG_STD)


def _split(a) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2|3) points -> ((N, 2) east/north m, (N,) time s; 0 where no time is given)."""
    a = np.asarray(a, dtype=np.float64)
    if a.ndim == 1:
        a = a.reshape(1, -1)
    if a.shape[-1] not in (2, 3):
        raise ValueError(f"points must have 2 (east, north) or 3 (east, north, time) columns, got shape {a.shape}")
    return a[:, :2], (a[:, 2] if a.shape[1] == 3 else np.zeros(len(a)))


def with_time(points, time_s=None) -> np.ndarray:
    """(N, 3) (east, north, time) from (N, 2) points and a time (scalar or (N,); default 0) or (N, 3)."""
    p = np.asarray(points, dtype=np.float64)
    if p.ndim == 1:
        p = p.reshape(1, -1)
    if p.ndim != 2 or p.shape[1] not in (2, 3):
        raise ValueError(f"points must have shape (N, 2) or (N, 3), got {p.shape}")
    if p.shape[1] == 3:
        if time_s is not None:
            raise ValueError("points already carry times (3 columns): time_s must be None")
        return p
    t = np.zeros(len(p)) if time_s is None else np.broadcast_to(np.asarray(time_s, dtype=np.float64), (len(p),))
    return np.column_stack([p, t])


class Offsets:
    """Pairwise offsets between two point sets, computed once and shared by every term of a
    kernel evaluated on them (products of offsets are formed on first use)."""

    def __init__(self, a, b):
        (pa, self.ta), (pb, self.tb) = _split(a), _split(b)
        self.de = pa[:, None, 0] - pb[None, :, 0]
        self.dn = pa[:, None, 1] - pb[None, :, 1]

    @functools.cached_property
    def de2(self) -> np.ndarray:
        return self.de * self.de

    @functools.cached_property
    def dn2(self) -> np.ndarray:
        return self.dn * self.dn

    @functools.cached_property
    def dedn(self) -> np.ndarray:
        return self.de * self.dn

    @functools.cached_property
    def d2(self) -> np.ndarray:
        return self.de2 + self.dn2

    @functools.cached_property
    def dt(self) -> np.ndarray:
        return self.ta[:, None] - self.tb[None, :]


@dataclass(frozen=True)
class Kernel(Parameterised):
    """A covariance of the 2-D current between point sets.

    `parts` goes through `time_cache` (what depends only on the two sets' times) and
    `parts_at` (the rest, from shared offsets): a caller evaluating the same times against
    moving positions (EM moves a dive's track, never its times) keeps the time cache."""

    def parts(self, a, b) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        off = Offsets(a, b)
        return self.parts_at(off, self.time_cache(off))

    def time_cache(self, off: Offsets):
        """What `parts_at` needs that depends on the times alone (None: nothing)."""
        return None

    @property
    def horizon_s(self) -> float:
        """Time offset beyond which the covariance is exactly 0 (inf: the kernel never forgets)."""
        return math.inf

    def parts_at(self, off: Offsets, cache, factor=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(ee, en, nn) at the offsets `off`, times a scalar covariance `factor` (array) if given."""
        raise NotImplementedError

    def diag(self, a) -> np.ndarray:
        """(Na, 2, 2) prior covariance of w at each point."""
        raise NotImplementedError

    def stream_cov(self, a, b) -> np.ndarray:
        """(Na, Nb, 2) covariance of the streamfunction at `a` with w at `b`, m^3/s^2."""
        raise ValueError(f"kernel {type(self).__name__} has no streamfunction")

    def parts_grads(self, off: Offsets, factor=None):
        """Yield d(ee, en, nn)/d(log p) at the offsets `off` (times a scalar covariance `factor` if
        given) for each learnable parameter p, in the order of `theta` (module docstring)."""
        raise ValueError(f"no derivative rule for kernel {type(self).__name__}")

    @property
    def has_gradient(self) -> bool:
        """Whether this class gives its own `parts_grads` and so do all its parts."""
        return defines_own(self, "parts_grads") and all(c.has_gradient for c in self._flat_children())

    def cov(self, a, b) -> np.ndarray:
        kee, ken, knn = self.parts(a, b)
        out = np.empty(kee.shape + (2, 2))
        out[..., 0, 0], out[..., 1, 1] = kee, knn
        out[..., 0, 1] = out[..., 1, 0] = ken
        return out

    def __add__(self, other: "Kernel") -> "Sum":
        return Sum((self, other))


def _one_minus(sq: np.ndarray, inv_l2: float, e: np.ndarray) -> np.ndarray:
    """e (1 - sq / l^2) in one new array."""
    out = np.multiply(sq, -inv_l2)
    out += 1.0
    out *= e
    return out


def _times(prod: np.ndarray, scale: float, e: np.ndarray) -> np.ndarray:
    """e prod scale in one new array."""
    out = np.multiply(prod, scale)
    out *= e
    return out


@dataclass(frozen=True)
class SquaredExponential(Kernel):
    """The shared base: length scale and per-component variance over the shared offsets."""

    length_m: float = _length()
    var_mps2: float = _var()

    def scaled(self, a, b, var: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(u_e, u_n, e): offsets a - b over the length scale, and var exp(-|u|^2/2)."""
        (pa, _), (pb, _) = _split(a), _split(b)
        inv = 1.0 / self.length_m
        ue = (pa[:, None, 0] - pb[None, :, 0]) * inv
        un = (pa[:, None, 1] - pb[None, :, 1]) * inv
        return ue, un, (self.var_mps2 if var is None else var) * np.exp(-0.5 * (ue * ue + un * un))

    def combine_at(self, off: Offsets, e, inv_l2: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The (ee, en, nn) blocks from the shared offset products (u_e u_n = de dn / l^2 ...)
        and the squared exponential `e` (which the result may reuse)."""
        raise NotImplementedError

    def se_at(self, off: Offsets, factor=None) -> tuple[np.ndarray, float]:
        """(var exp(-|d|^2 / 2 l^2) times `factor` if given, in a new array; 1 / l^2)."""
        inv_l2 = 1.0 / (self.length_m * self.length_m)
        e = np.multiply(off.d2, -0.5 * inv_l2)
        np.exp(e, out=e)
        e *= self.var_mps2
        if factor is not None:
            e *= factor
        return e, inv_l2

    def parts_at(self, off, cache, factor=None):
        return self.combine_at(off, *self.se_at(off, factor))

    def diag(self, a) -> np.ndarray:
        return np.broadcast_to(self.var_mps2 * np.eye(2), (len(_split(a)[0]), 2, 2)).copy()

    def se_parts_grads(self, off: Offsets, factor=None):
        """The derivative rule of blocks e (c0 + c1 prod / l^2): a subclass whose `combine_at` has
        that form makes it its own (`parts_grads = SquaredExponential.se_parts_grads`)."""
        names = self.learnable_names
        if not names:
            return
        e, inv_l2 = self.se_at(off, factor)
        parts = self.combine_at(off, e.copy(), inv_l2)   # a copy: `Standard` hands `e` back as a block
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
                raise ValueError(f"no derivative rule for parameter {name!r} of {type(self).__name__}")


@dataclass(frozen=True)
class Incompressible(SquaredExponential):
    """Divergence-free kernel from a squared-exponential streamfunction."""

    def combine_at(self, off, e, inv_l2):
        return _one_minus(off.dn2, inv_l2, e), _times(off.dedn, inv_l2, e), _one_minus(off.de2, inv_l2, e)

    parts_grads = SquaredExponential.se_parts_grads

    def stream_cov(self, a, b) -> np.ndarray:
        ue, un, e = self.scaled(a, b)
        el = e * self.length_m
        return np.stack([el * un, -el * ue], axis=-1)


@dataclass(frozen=True)
class CurlFree(SquaredExponential):
    """Irrotational kernel from a squared-exponential velocity potential."""

    var_mps2: float = _var(0.05)

    def combine_at(self, off, e, inv_l2):
        return _one_minus(off.de2, inv_l2, e), _times(off.dedn, -inv_l2, e), _one_minus(off.dn2, inv_l2, e)

    parts_grads = SquaredExponential.se_parts_grads

    def stream_cov(self, a, b) -> np.ndarray:
        # the potential is independent of the streamfunction: it adds nothing to psi's covariance
        return np.zeros((len(_split(a)[0]), len(_split(b)[0]), 2))


@dataclass(frozen=True)
class Standard(SquaredExponential):
    """Independent squared-exponential components: e I2."""

    def combine_at(self, off, e, inv_l2):
        return e, np.zeros_like(e), e.copy()

    parts_grads = SquaredExponential.se_parts_grads


@dataclass(frozen=True)
class Sum(Kernel):
    """Sum of any number of kernels; its theta is the concatenation of theirs."""

    terms: tuple[Kernel, ...] = ()

    def time_cache(self, off):
        """Oscillating terms with the same spatial kernel and envelope are evaluated together:
        sum_c s_c^2 cos(w_c (t_a - t_b)) = sum_c s_c^2 (cos w_c t_a cos w_c t_b + sin w_c t_a sin w_c t_b)
        is one small matrix product, the envelope is applied once and the spatial part computed
        once: the cache is ([(a term, its cache)], [(a group's spatial kernel at unit variance,
        the group's factor in time)])."""
        groups: dict = {}
        singles = []
        for term in self.terms:
            key = oscillation_group(term)
            if key is None:
                singles.append((term, term.time_cache(off)))
            else:
                groups.setdefault(key, []).append(term)
        return singles, [(_unit(terms[0].space), _oscillation_factor(terms, off)) for terms in groups.values()]

    def parts_at(self, off, cache, factor=None):
        singles, groups = cache
        out = None
        jobs = [(term, c, factor) for term, c in singles if not (isinstance(term, SpaceTime) and c[2])]
        jobs += [(space, None, f if factor is None else f * factor) for space, f in groups]
        if not jobs:   # only terms that vanish at these times
            return singles[0][0].parts_at(off, singles[0][1], factor)
        for term, c, f in jobs:
            p = term.parts_at(off, c, f)
            if out is None:
                out = p
            else:
                for x, y in zip(out, p):
                    x += y
        return out

    def parts_grads(self, off, factor=None):
        """The terms' derivatives in turn; an oscillating term whose one learnable parameter is its
        amplitude has its own block as that derivative: the group's unit spatial block (one
        exponential for the group) times s^2 cos(w dt), formed separably as
        s^2 (cos w t_a cos w t_b + sin w t_a sin w t_b) (no cosine per entry)."""
        unit: dict = {}
        for term in self.terms:
            key = oscillation_group(term)
            if key is None or term.space.learnable_names != ("var_mps2",) or term.time.learnable_names:
                yield from term.parts_grads(off, factor)
                continue
            if key not in unit:
                env = gaussian_envelope(off.dt, term.time.tau_s)
                if factor is not None:
                    env *= factor
                unit[key] = _unit(term.space).parts_at(off, None, env)
            omega = 2.0 * math.pi / term.time.period_s
            wa, wb = omega * off.ta, omega * off.tb
            c = np.outer(np.cos(wa), np.cos(wb))
            c += np.outer(np.sin(wa), np.sin(wb))
            c *= term.space.var_mps2
            yield tuple(p * c for p in unit[key])

    @property
    def horizon_s(self) -> float:
        return max(term.horizon_s for term in self.terms)

    def diag(self, a):
        return sum(term.diag(a) for term in self.terms)

    def stream_cov(self, a, b):
        return sum(term.stream_cov(a, b) for term in self.terms)

    def __add__(self, other: Kernel) -> "Sum":
        return Sum(self.terms + (other,))


def Helmholtz(length_m: float = 35e3, var_mps2: float = 0.5, curl_length_m: float | None = None,
              curl_var_mps2: float | None = None, fixed: tuple[str, ...] = ()) -> Sum:
    """Divergence-free plus curl-free parts, each with its own length scale and variance (learned
    apart); the curl-free part starts at the same length scale and CURL_VAR_RATIO of the variance
    unless given. `fixed` holds those parameters of both parts out of learning."""
    curl_length_m = length_m if curl_length_m is None else curl_length_m
    curl_var_mps2 = CURL_VAR_RATIO * var_mps2 if curl_var_mps2 is None else curl_var_mps2
    return Sum((Incompressible(length_m, var_mps2, label="div_free", fixed=fixed),
                CurlFree(curl_length_m, curl_var_mps2, label="curl_free", fixed=fixed)))


def _dt(a, b) -> np.ndarray:
    ta, tb = _split(a)[1], _split(b)[1]
    return ta[:, None] - tb[None, :]


@dataclass(frozen=True)
class SpaceTime(Kernel):
    """A spatial kernel times a stationary covariance in time: k((x,t),(x',t')) = k_x(x,x') k_t(t-t')."""

    space: Kernel = field(default_factory=Incompressible)
    time: TimeFactor = field(default_factory=TimeSE)

    @property
    def horizon_s(self) -> float:
        return min(self.time.horizon_s, self.space.horizon_s)

    def time_cache(self, off):
        f = self.time.factor(off.dt)
        return f, self.space.time_cache(off), not f.any()

    def parts_at(self, off, cache, factor=None):
        f, inner, vanishes = cache
        if vanishes:   # every pair further apart in time than the factor's float64 range: exactly 0
            shape = (len(off.ta), len(off.tb))
            return np.zeros(shape), np.zeros(shape), np.zeros(shape)
        return self.space.parts_at(off, inner, f if factor is None else f * factor)

    def diag(self, a):
        return self.space.diag(a) * float(self.time.factor(np.zeros(1))[0])

    def stream_cov(self, a, b):
        return self.space.stream_cov(a, b) * self.time.factor(_dt(a, b))[..., None]

    def parts_grads(self, off, factor=None):
        f = self.time.factor(off.dt)
        yield from self.space.parts_grads(off, f if factor is None else f * factor)
        for df in self.time.log_grads(off.dt):
            yield self.space.parts_at(off, self.space.time_cache(off), df if factor is None else df * factor)


def oscillation_group(term):
    """Key of the group an oscillating space-time term is evaluated with (None for any other term):
    terms with the same spatial kernel and envelope share their spatial block at unit variance."""
    if isinstance(term, SpaceTime) and isinstance(term.time, Oscillation) and \
            type(term.space) in (Incompressible, CurlFree, Standard):
        return type(term.space), term.space.length_m, term.time.tau_s
    return None


def _unit(space: SquaredExponential) -> SquaredExponential:
    """The spatial kernel at unit variance (a group's shared block)."""
    return replace(space, var_mps2=1.0)


def _oscillation_factor(terms, off: Offsets) -> np.ndarray:
    """sum_c s_c^2 cos(w_c dt) exp(-dt^2 / 2 tau^2) of a group of oscillating terms (shared tau)."""
    ta, tb = off.ta, off.tb
    omega = np.array([2.0 * math.pi / t.time.period_s for t in terms])
    amp = np.sqrt(np.array([t.space.var_mps2 for t in terms]))
    wa, wb = np.outer(ta, omega), np.outer(tb, omega)
    left = np.hstack([amp * np.cos(wa), amp * np.sin(wa)])
    right = np.hstack([amp * np.cos(wb), amp * np.sin(wb)])
    r = gaussian_envelope(off.dt, terms[0].time.tau_s)
    r *= left @ right.T
    return r


def make_kernel(name: str, length_m: float = 35e3, var_mps2: float = 0.5, fixed: tuple[str, ...] = ()) -> Kernel:
    """Spatial kernel by name: "incompressible" (default), "standard" or "helmholtz"; `fixed`
    names parameters ("length_m", "var_mps2") held out of learning."""
    fixed = tuple(fixed)
    if name == "incompressible":
        return Incompressible(length_m, var_mps2, fixed=fixed)
    if name == "standard":
        return Standard(length_m, var_mps2, fixed=fixed)
    if name == "helmholtz":
        return Helmholtz(length_m, var_mps2, fixed=fixed)
    raise ValueError(f"unknown kernel {name!r}: expected one of {KERNEL_NAMES}")


def as_matrix(block: np.ndarray) -> np.ndarray:
    """(Na, Nb, 2, 2) block covariance as a (2Na, 2Nb) matrix, point-major ([e0, n0, e1, n1, ...])."""
    na, nb = block.shape[:2]
    return block.transpose(0, 2, 1, 3).reshape(2 * na, 2 * nb)
