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
dt = t_a - t_b: `TimeSE`, `TimeMatern52`, `TimeMatern12` (learned coherence time tau; tau = inf is the
static kernel exactly) or `Oscillation` (cos(omega dt) exp(-dt^2 / 2 tau^2): a tidal constituent or
the inertial oscillation). The factor is a scalar covariance in time, so each product is still
the covariance of the curl of a streamfunction: divergence-free at every instant.
Each time factor is exactly 0 beyond a finite `horizon_s` (where it falls under
NEGLIGIBLE_FACTOR): observations further apart in time than every term's horizon are
uncorrelated, which the GP uses to skip them.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field, replace

import numpy as np

from agent.estimation.params import Parameterised, parameter

LENGTH_BOUNDS_M = (1e3, 1e6)
VAR_BOUNDS_MPS2 = (1e-7, 4.0)
TAU_BOUNDS_S = (600.0, 1e8)
# Spreads (log units) of the weak log-normal priors about the configured values. Length: real
# mesoscale scales (10-150 km) lie within 3 spreads of a 35 km centre, reachable when the drifts
# say so (a wider spread lets the few drifts of one survey square pick scales beyond what they
# resolve; a narrower one pins large gyres near the centre); variances: an order of magnitude
# between regions; coherence time: hours to weeks within two spreads of 2 days.
LENGTH_PRIOR_LOG_STD = 0.5
VAR_PRIOR_LOG_STD = 2.0
TAU_PRIOR_LOG_STD = 1.5

# Time factors below this are set to exactly 0 (a covariance under float64 rounding of the
# variances it is added to): each time factor then has a finite horizon, beyond which
# observations cannot change the estimate, and updates skip them (cost bounded in mission length).
NEGLIGIBLE_FACTOR = 1e-16
SE_CUTOFF = math.sqrt(-2.0 * math.log(NEGLIGIBLE_FACTOR))   # |dt| / tau where exp(-r^2 / 2) = that


def _matern52_cutoff() -> float:
    """r = sqrt5 |dt| / tau where (1 + r + r^2 / 3) exp(-r) falls to NEGLIGIBLE_FACTOR (bisection)."""
    lo, hi = 1.0, 100.0
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if (1.0 + mid + mid * mid / 3.0) * math.exp(-mid) > NEGLIGIBLE_FACTOR else (lo, mid)
    return hi


MATERN52_CUTOFF = _matern52_cutoff()
MATERN12_CUTOFF = -math.log(NEGLIGIBLE_FACTOR)   # |dt| / tau where exp(-r) falls to NEGLIGIBLE_FACTOR

OMEGA_EARTH_RADPS = 7.2921e-5  # sidereal rotation rate of the Earth
HOUR_S = 3600.0
# Periods of the main tidal constituents (Doodson / IHO tables, rounded to 0.01 h).
TIDAL_PERIODS_S = {"M2": 12.42 * HOUR_S, "S2": 12.00 * HOUR_S, "K1": 23.93 * HOUR_S, "O1": 25.82 * HOUR_S}


def _length(default=35e3):
    return parameter(default, *LENGTH_BOUNDS_M, LENGTH_PRIOR_LOG_STD)


def _var(default=0.5):
    return parameter(default, *VAR_BOUNDS_MPS2, VAR_PRIOR_LOG_STD)


def _tau(default):
    return parameter(default, *TAU_BOUNDS_S, TAU_PRIOR_LOG_STD)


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


@dataclass(frozen=True)
class Incompressible(SquaredExponential):
    """Divergence-free kernel from a squared-exponential streamfunction."""

    def combine_at(self, off, e, inv_l2):
        return _one_minus(off.dn2, inv_l2, e), _times(off.dedn, inv_l2, e), _one_minus(off.de2, inv_l2, e)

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

    def stream_cov(self, a, b) -> np.ndarray:
        # the potential is independent of the streamfunction: it adds nothing to psi's covariance
        return np.zeros((len(_split(a)[0]), len(_split(b)[0]), 2))


@dataclass(frozen=True)
class Standard(SquaredExponential):
    """Independent squared-exponential components: e I2."""

    def combine_at(self, off, e, inv_l2):
        return e, np.zeros_like(e), e.copy()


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
            key = _oscillation_key(term)
            if key is None:
                singles.append((term, term.time_cache(off)))
            else:
                groups.setdefault(key, []).append(term)
        return singles, [(replace(terms[0].space, var_mps2=1.0), _oscillation_factor(terms, off))
                         for terms in groups.values()]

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

    @property
    def horizon_s(self) -> float:
        return max(term.horizon_s for term in self.terms)

    def diag(self, a):
        return sum(term.diag(a) for term in self.terms)

    def stream_cov(self, a, b):
        return sum(term.stream_cov(a, b) for term in self.terms)

    def __add__(self, other: Kernel) -> "Sum":
        return Sum(self.terms + (other,))


def Helmholtz(length_m: float = 35e3, var_mps2: float = 0.5,
              curl_length_m: float = 35e3, curl_var_mps2: float = 0.05) -> Sum:
    """Divergence-free plus curl-free parts, each with its own length scale and variance."""
    return Sum((Incompressible(length_m, var_mps2, label="div_free"),
                CurlFree(curl_length_m, curl_var_mps2, label="curl_free")))


# ----- time -----
def _dt(a, b) -> np.ndarray:
    ta, tb = _split(a)[1], _split(b)[1]
    return ta[:, None] - tb[None, :]


def gaussian_envelope(dt: np.ndarray, tau_s: float) -> np.ndarray:
    """exp(-dt^2 / 2 tau^2), exactly 0 beyond SE_CUTOFF tau (one new array)."""
    r = dt * (1.0 / tau_s)
    r *= r
    far = r > SE_CUTOFF * SE_CUTOFF
    r *= -0.5
    np.exp(r, out=r)
    r[far] = 0.0
    return r


@dataclass(frozen=True)
class TimeSE(Parameterised):
    """exp(-dt^2 / 2 tau^2): smooth evolution over the coherence time tau (inf: static)."""

    tau_s: float = _tau(2 * 86400.0)

    @property
    def horizon_s(self) -> float:
        return SE_CUTOFF * self.tau_s

    def factor(self, dt: np.ndarray) -> np.ndarray:
        return gaussian_envelope(dt, self.tau_s)


@dataclass(frozen=True)
class TimeMatern52(Parameterised):
    """Matern-5/2 in time: (1 + sqrt5 r + 5 r^2 / 3) exp(-sqrt5 r), r = |dt| / tau; rougher than SE."""

    tau_s: float = _tau(2 * 86400.0)

    @property
    def horizon_s(self) -> float:
        return MATERN52_CUTOFF * self.tau_s / math.sqrt(5.0)

    def factor(self, dt: np.ndarray) -> np.ndarray:
        r = math.sqrt(5.0) * np.abs(dt) / self.tau_s
        out = (1.0 + r + r * r / 3.0) * np.exp(-r)
        out[r > MATERN52_CUTOFF] = 0.0
        return out


@dataclass(frozen=True)
class TimeMatern12(Parameterised):
    """Matern-1/2 (Ornstein-Uhlenbeck) in time: exp(-|dt| / tau). A Markov process: the current
    of each dive is the last one's plus a random change, so with a long spatial scale the
    forecast is an exponentially weighted mean of past dive currents (persistence's smooth kin)."""

    tau_s: float = _tau(2 * 86400.0)

    @property
    def horizon_s(self) -> float:
        return MATERN12_CUTOFF * self.tau_s

    def factor(self, dt: np.ndarray) -> np.ndarray:
        r = np.abs(dt) * (1.0 / self.tau_s)
        far = r > MATERN12_CUTOFF
        np.negative(r, out=r)
        np.exp(r, out=r)
        r[far] = 0.0
        return r


@dataclass(frozen=True)
class Oscillation(Parameterised):
    """cos(2 pi dt / period) exp(-dt^2 / 2 tau^2): a quasi-periodic term (tide, inertial)."""

    period_s: float = TIDAL_PERIODS_S["M2"]
    tau_s: float = _tau(10 * 86400.0)

    @property
    def horizon_s(self) -> float:
        return SE_CUTOFF * self.tau_s

    def factor(self, dt: np.ndarray) -> np.ndarray:
        return np.cos((2.0 * math.pi / self.period_s) * dt) * gaussian_envelope(dt, self.tau_s)


@dataclass(frozen=True)
class SpaceTime(Kernel):
    """A spatial kernel times a stationary covariance in time: k((x,t),(x',t')) = k_x(x,x') k_t(t-t')."""

    space: Kernel = field(default_factory=Incompressible)
    time: Parameterised = field(default_factory=TimeSE)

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


def _oscillation_key(term):
    """Grouping key of an oscillating space-time term (None for any other term)."""
    if isinstance(term, SpaceTime) and isinstance(term.time, Oscillation) and \
            type(term.space) in (Incompressible, CurlFree, Standard):
        return type(term.space), term.space.length_m, term.time.tau_s
    return None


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


def inertial_period_s(latitude_deg: float) -> float:
    """2 pi / f, f = 2 Omega sin|lat|: the period of inertial oscillations (inf at the equator)."""
    s = abs(math.sin(math.radians(latitude_deg)))
    return math.inf if s < 1e-9 else 2.0 * math.pi / (2.0 * OMEGA_EARTH_RADPS * s)


KERNEL_NAMES = ("incompressible", "standard", "helmholtz")
TIME_MODELS = ("static", "se", "matern52", "matern12")


def make_kernel(name: str, length_m: float = 35e3, var_mps2: float = 0.5, fixed: tuple[str, ...] = ()) -> Kernel:
    """Spatial kernel by name: "incompressible" (default), "standard" or "helmholtz"; `fixed`
    names parameters ("length_m", "var_mps2") held out of learning."""
    fixed = tuple(fixed)
    if name == "incompressible":
        return Incompressible(length_m, var_mps2, fixed=fixed)
    if name == "standard":
        return Standard(length_m, var_mps2, fixed=fixed)
    if name == "helmholtz":
        return Sum((Incompressible(length_m, var_mps2, label="div_free", fixed=fixed),
                    CurlFree(length_m, 0.1 * var_mps2, label="curl_free", fixed=fixed)))
    raise ValueError(f"unknown kernel {name!r}: expected one of {KERNEL_NAMES}")


def as_matrix(block: np.ndarray) -> np.ndarray:
    """(Na, Nb, 2, 2) block covariance as a (2Na, 2Nb) matrix, point-major ([e0, n0, e1, n1, ...])."""
    na, nb = block.shape[:2]
    return block.transpose(0, 2, 1, 3).reshape(2 * na, 2 * nb)
