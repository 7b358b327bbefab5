"""Checking what the agent is told: one `Rule` per key (type, range, unit) and `ConfigError`.

The TOML checker (`agent.shell.config`) and the configurations that declare their own schema
(`agent.core.estimator_config`) share these, so a key is described once, where it is defined.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path


class ConfigError(ValueError):
    """An input the agent refuses; the message is one line naming it and what was expected."""


@dataclass(frozen=True)
class Rule:
    """One key's type and range: kind is "number", "int", "bool", "str", "path", "table" or
    "pairs" (a list of [number, number] rows)."""

    kind: str
    low: float | None = None          # inclusive unless low_open
    high: float | None = None
    low_open: bool = False
    unit: str = ""
    optional: bool = False            # None allowed (from the defaults; TOML cannot write it)
    choices: tuple = ()

    def expected(self) -> str:
        if self.choices:
            return "one of " + ", ".join(repr(c) for c in self.choices)
        what = {"number": "a number", "int": "an integer", "bool": "true or false", "str": "a string",
                "path": "a path (string)", "table": "a table",
                "pairs": "a list of [number, number] rows", "list": "a list"}[self.kind]
        if self.low is not None and self.high is not None:
            what += f" in {'(' if self.low_open else '['}{self.low:g}, {self.high:g}]"
        elif self.low is not None:
            what += f" {'>' if self.low_open else '>='} {self.low:g}"
        return what + (f" ({self.unit})" if self.unit else "")

    def check(self, value, where: str):
        """`value`, converted (int -> float for numbers, str -> Path), or ConfigError at `where`."""
        if value is None and self.optional:
            return None
        bad = ConfigError(f"{where} = {value!r}: expected {self.expected()}")
        if self.kind in ("number", "int"):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or \
                    (self.kind == "int" and not isinstance(value, int)):
                raise bad
            if not math.isfinite(value) or (self.low is not None and (value <= self.low if self.low_open
                                                                        else value < self.low)) \
                    or (self.high is not None and value > self.high):
                raise bad
            return float(value) if self.kind == "number" else value
        if self.kind == "bool":
            if not isinstance(value, bool):
                raise bad
            return value
        if self.kind in ("str", "path"):
            if isinstance(value, Path) and self.kind == "path":
                return value
            if not isinstance(value, str) or not value or (self.choices and value not in self.choices):
                raise bad
            return Path(value) if self.kind == "path" else value
        if self.kind == "table":
            if not isinstance(value, dict):
                raise bad
            return value
        if self.kind == "list":
            if not isinstance(value, list) or (self.choices and not set(value) <= set(self.choices)):
                raise bad
            return tuple(value)
        if self.kind == "pairs":
            num = (int, float)
            if not isinstance(value, list) or not value or not all(
                    isinstance(r, list) and len(r) == 2 and all(isinstance(x, num) and not isinstance(x, bool)
                                                               and math.isfinite(x) for x in r) for r in value):
                raise bad
            return [[float(x) for x in r] for r in value]
        raise AssertionError(self.kind)


def check_table(data: dict, rules: dict[str, Rule], where: str) -> dict:
    """`data` with every key checked against `rules` (values converted); ConfigError at `where`
    naming an unknown key or a bad value."""
    unknown = sorted(set(data) - set(rules))
    if unknown:
        raise ConfigError(f"{where}: unknown key {unknown[0]!r}; expected one of: {', '.join(sorted(rules))}")
    sep = " " if where.endswith("]") else ": "
    return {k: rules[k].check(v, f"{where}{sep}{k}") for k, v in data.items()}
