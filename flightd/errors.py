"""Typed errors. Each carries a human-readable reason naming what is wrong.

Raised and caught on any thread; the classes hold no shared state.
"""

from __future__ import annotations


class FlightdError(Exception):
    """Base of every error flightd raises on purpose."""


class GainConditionError(FlightdError, ValueError):
    """A set of controller gains and bounds violates one or more stability/feasibility conditions.

    ``violations`` lists one sentence per violated condition, each naming the gains and numbers.
    """

    def __init__(self, what: str, violations: list[str]):
        self.what = what
        self.violations = list(violations)
        super().__init__(f"{what}: " + "; ".join(self.violations))


class DecodeError(FlightdError, ValueError):
    """A network payload could not be decoded; the message says which field and why."""


class ConfigError(FlightdError, ValueError):
    """An invalid configuration. ``problems`` holds (file, key_path, reason) triples."""

    def __init__(self, problems: list[tuple[str, str, str]]):
        self.problems = list(problems)
        super().__init__("\n".join(f"{f}: {k}: {r}" for f, k, r in self.problems))
