"""Learnable parameters of kernels and noise models, flattened generically (GPflow's habit).

Every learnable float field of a `Parameterised` dataclass carries its transform to the real
line (`Positive`: a bounded log) and the spread of its weak prior there, in the field's
metadata. `theta`, `with_theta`, `bounds`, `prior_log_std` and `hyperparameters()` walk the
fields and the child objects generically, so containers know nothing of what they hold, and
`rewrite` rebuilds the tree with some nodes replaced. A `label` prefixes hyperparameter names;
`fixed` names fields held out of learning.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace

import numpy as np

@dataclass(frozen=True)
class Positive:
    """Log transform of a positive parameter, bounded, with a log-normal prior spread."""

    lower: float
    upper: float
    prior_log_std: float

    def forward(self, value: float) -> float:
        return math.log(value) if value < math.inf else math.log(self.upper)

    @staticmethod
    def backward(u: float) -> float:
        return float(np.exp(u))

    @property
    def bounds(self) -> tuple[float, float]:
        return math.log(self.lower), math.log(self.upper)


def parameter(default: float, lower: float, upper: float, prior_log_std: float):
    """A dataclass field that is a learnable positive parameter."""
    return field(default=default, metadata={"transform": Positive(lower, upper, prior_log_std)})


def defines_own(obj, method: str) -> bool:
    """Whether `obj`'s own class, not a parent, defines `method`: the rule for derivatives. A
    subclass may change a formula, so it inherits no derivative rule until it is given one."""
    return method in type(obj).__dict__


_SPECS: dict = {}  # (class, fixed) -> (learnable fields, other field names, learnable names): fields() is slow


@dataclass(frozen=True)
class Parameterised:
    """Learnable fields (with a transform) plus child objects, flattened into one vector."""

    label: str = field(default="", kw_only=True)
    fixed: tuple[str, ...] = field(default=(), kw_only=True)

    def _learnable(self):
        key = (type(self), self.fixed)
        spec = _SPECS.get(key)
        if spec is None:
            own = [f for f in fields(self) if "transform" in f.metadata and f.name not in self.fixed]
            kids = [f.name for f in fields(self) if f.name not in ("label", "fixed") and "transform" not in f.metadata]
            spec = _SPECS[key] = (own, kids, tuple(f.name for f in own))
        return spec[0]

    @property
    def learnable_names(self) -> tuple[str, ...]:
        """Names of this object's own learnable fields (not its children's), in the order of its theta."""
        self._learnable()
        return _SPECS[(type(self), self.fixed)][2]

    def _children(self) -> list[tuple[str, object]]:
        self._learnable()
        out = []
        for name in _SPECS[(type(self), self.fixed)][1]:
            v = getattr(self, name)
            if isinstance(v, Parameterised) or (isinstance(v, tuple) and v and isinstance(v[0], Parameterised)):
                out.append((name, v))
        return out

    def _flat_children(self) -> list["Parameterised"]:
        return [c for _, v in self._children() for c in (v if isinstance(v, tuple) else (v,))]

    @property
    def theta(self) -> np.ndarray:
        own = [f.metadata["transform"].forward(getattr(self, f.name)) for f in self._learnable()]
        return np.concatenate([np.asarray(own, dtype=np.float64)] + [c.theta for c in self._flat_children()])

    def with_theta(self, theta) -> "Parameterised":
        theta = np.asarray(theta, dtype=np.float64)
        if len(theta) != self.n_params:
            raise ValueError(f"{type(self).__name__} has {self.n_params} parameters, got theta of length {len(theta)}")
        own = self._learnable()
        changes = {f.name: f.metadata["transform"].backward(t) for f, t in zip(own, theta)}
        i = len(own)
        for name, v in self._children():
            group = v if isinstance(v, tuple) else (v,)
            new = []
            for c in group:
                n = c.n_params
                new.append(c.with_theta(theta[i:i + n]))
                i += n
            changes[name] = tuple(new) if isinstance(v, tuple) else new[0]
        return replace(self, **changes)

    @property
    def n_params(self) -> int:
        n = self.__dict__.get("_n_params")
        if n is None:  # cached on the (immutable) instance
            n = len(self._learnable()) + sum(c.n_params for c in self._flat_children())
            object.__setattr__(self, "_n_params", n)
        return n

    def _collect(self, what) -> list:
        own = [what(f.metadata["transform"]) for f in self._learnable()]
        return own + [x for c in self._flat_children() for x in c._collect(what)]

    @property
    def bounds(self) -> list[tuple[float, float]]:
        return self._collect(lambda tr: tr.bounds)

    @property
    def prior_log_std(self) -> np.ndarray:
        return np.asarray(self._collect(lambda tr: tr.prior_log_std), dtype=np.float64)

    def hyperparameters(self) -> dict[str, float]:
        """Learnable values by name, children's merged in, all prefixed by this object's label."""
        out = {f.name: float(getattr(self, f.name)) for f in self._learnable()}
        for c in self._flat_children():
            for k, v in c.hyperparameters().items():
                if k in out:
                    raise ValueError(f"hyperparameter {k!r} appears twice in {type(self).__name__}: label the terms")
                out[k] = v
        return {f"{self.label}_{k}" if self.label else k: v for k, v in out.items()}

    def rewrite(self, fn) -> "Parameterised":
        """This tree with `fn` applied top-down: `fn(node)` returns a replacement for the node (its
        subtree is then not visited) or None (the node stays, rebuilt from its rewritten children)."""
        new = fn(self)
        if new is not None:
            return new
        changes = {name: tuple(c.rewrite(fn) for c in v) if isinstance(v, tuple) else v.rewrite(fn)
                   for name, v in self._children()}
        return replace(self, **changes) if changes else self
