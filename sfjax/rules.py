"""Rules of numeric and choice settings, each with its own one-line description of what is valid.

``problem(rules, key, value)`` is ``"key: problem (valid: ...)"`` where ``value`` breaks
``rules[key]``, else None; the maze env's rules are ``sfjax.mazes.checks.RULES``, the agent's
``sfjax.agent.config.AGENT_RULES``.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np


def _is_int(v) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))


def _is_number(v) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))


@dataclasses.dataclass(frozen=True)
class Range:
    """An integer or a finite number within [low, high] (``open_low`` / ``open_high``: excluded)."""

    integer: bool = False
    low: float | None = None
    high: float | None = None
    open_low: bool = False
    open_high: bool = False

    @property
    def valid(self) -> str:
        what = "an integer" if self.integer else "a finite number"
        lo = None if self.low is None else f"{'>' if self.open_low else '>='} {self.low:g}"
        hi = None if self.high is None else f"{'<' if self.open_high else '<='} {self.high:g}"
        if lo and hi:
            return (
                f"{what} in {'(' if self.open_low else '['}{self.low:g}, {self.high:g}{')' if self.open_high else ']'}"
            )
        return f"{what} {lo or hi}" if lo or hi else what

    def problem(self, value) -> str | None:
        if self.integer and not _is_int(value):
            return f"{value!r} is not an integer"
        if not self.integer and not _is_number(value):
            return f"{value!r} is not a number"
        if not math.isfinite(value):
            return f"{value!r} is not finite"
        below = self.low is not None and (value < self.low or self.open_low and value == self.low)
        above = self.high is not None and (value > self.high or self.open_high and value == self.high)
        return f"{value!r} is out of range" if below or above else None


@dataclasses.dataclass(frozen=True)
class OneOf:
    choices: tuple

    @property
    def valid(self) -> str:
        return ", ".join(map(str, self.choices))

    def problem(self, value) -> str | None:
        return None if value in self.choices else f"{value!r} is not a valid choice"


COUNT = Range(integer=True, low=1)  # >= 1
POSITIVE = Range(low=0, open_low=True)  # a finite number > 0
NON_NEGATIVE = Range(low=0)
NUMBER = Range()


def problem(rules: dict, key: str, value) -> str | None:
    rule = rules.get(key)
    p = rule.problem(value) if rule is not None else None
    return None if p is None else f"{key}: {p} (valid: {rule.valid})"
