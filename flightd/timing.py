"""Rules on the control loop's timing parameters, shared by the schedule and the config check.

Pure arithmetic on seconds, no threads and no clock; any thread may call it. The phase-locked
schedule (:class:`flightd.vehicle.schedule.MocapLockedSchedule`) refuses parameters that break
these rules, and ``flightd check`` reports the same sentences against the config keys, so the
configuration never needs to import the vehicle code.
"""

from __future__ import annotations

import math


def mocap_window_violations(
    period_s: float, window_s: float, hold_s: float | None = None, jitter_budget_s: float | None = None
) -> list[tuple[str, str]]:
    """The broken rules of a mocap-locked tick window, as ``(parameter, sentence)`` pairs.

    ``period_s``: the control period; ``window_s``: how far before and after a sample's expected
    arrival it still counts as the tick's sample, ``0 < window_s <= period_s / 4`` (the windows
    of neighbouring ticks stay well apart); ``hold_s``: the earliest a tick fires relative to the
    expected arrival, ``-window_s <= hold_s <= window_s`` (``None``: not given, nothing to check);
    ``jitter_budget_s``: the period deviation the adaptive hold lets the arrivals add,
    ``0 <= jitter_budget_s <= window_s`` (0: a fixed hold; ``None``: not given). All in seconds.
    The parameter is ``"period_s"``, ``"window_s"``, ``"hold_s"`` or ``"jitter_budget_s"``; the
    hold and the budget are judged only against a valid window. Empty when all rules hold.
    """
    if not (math.isfinite(period_s) and period_s > 0):
        return [("period_s", f"period_s must be positive and finite, got {period_s}")]
    if not (math.isfinite(window_s) and 0 < window_s <= period_s / 4):
        return [
            (
                "window_s",
                f"window_s = {window_s * 1e3:g} ms must be positive and at most a quarter of the "
                f"control period ({period_s * 250:g} ms)",
            )
        ]
    out = []
    if hold_s is not None and not (math.isfinite(hold_s) and -window_s <= hold_s <= window_s):
        out.append(
            (
                "hold_s",
                f"hold_s = {hold_s * 1e3:g} ms must lie within the window "
                f"(-{window_s * 1e3:g} to {window_s * 1e3:g} ms)",
            )
        )
    if jitter_budget_s is not None and not (
        math.isfinite(jitter_budget_s) and 0 <= jitter_budget_s <= window_s
    ):
        out.append(
            (
                "jitter_budget_s",
                f"jitter_budget_s = {jitter_budget_s * 1e3:g} ms must be finite, at least 0 and at "
                f"most the window ({window_s * 1e3:g} ms)",
            )
        )
    return out
