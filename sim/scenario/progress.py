"""The progress output of ``flightd sim``: one line updated in place on a terminal, one line per
call otherwise (a log file, CI: greppable, nothing rewritten).

Runs on the runner's main thread.
"""

from __future__ import annotations

import os
import shutil
import sys
from typing import TextIO

_CLEAR_EOL = "\x1b[K"


class Progress:
    """Status lines and messages on ``stream``.

    ``interactive`` (default: ``stream.isatty()`` and ``TERM`` is not ``dumb``): :meth:`status`
    rewrites one line in place (carriage return, clear to the end of the line, cut to the
    terminal's width); :meth:`message` leaves the last status as it is and prints a lasting line
    below it. Not interactive: both
    print one plain line each, and the caller decides how often (``status_period_s``).
    """

    def __init__(self, stream: TextIO | None = None, *, interactive: bool | None = None):
        self.stream = stream if stream is not None else sys.stdout
        if interactive is None:
            isatty = getattr(self.stream, "isatty", None)
            interactive = bool(isatty and isatty()) and os.environ.get("TERM", "") != "dumb"
        self.interactive = interactive
        self._shown = False

    @property
    def status_period_s(self) -> float:
        """How often the runner should call :meth:`status`: often in place, once a second in a log."""
        return 0.2 if self.interactive else 1.0

    def status(self, line: str) -> None:
        if not self.interactive:
            self._write(line + "\n")
            return
        width = shutil.get_terminal_size((100, 24)).columns
        if len(line) >= width:
            line = line[: max(1, width - 2)] + "…"
        self._write("\r" + line + _CLEAR_EOL)
        self._shown = True

    def message(self, line: str) -> None:
        self.close()  # the last status stays on screen, above the message
        self._write(line + "\n")

    def close(self) -> None:
        """End the status line (the next output starts on a fresh line)."""
        if self._shown:
            self._write("\n")
            self._shown = False

    def _write(self, text: str) -> None:
        self.stream.write(text)
        self.stream.flush()


def status_line(
    elapsed_s: float,
    states: dict,
    formation_error_m: float | None,
    *,
    remaining_s: float | None = None,
    phase: str = "",
    interactive: bool = False,
) -> str:
    """One progress line. ``states``: vehicle id → mission state (``None``: not heard yet).

    The non-interactive form is the same as it always was (``t=  12.0 s  uav1:track  ...
    formation error 0.05 m``), so existing greps keep working; the in-place form adds the phase
    and the remaining time."""
    err = f"  formation error {formation_error_m:.2f} m" if formation_error_m is not None else ""
    vehicles = "  ".join(f"uav{v}:{s if s else '?'}" for v, s in states.items())
    if not interactive:
        return f"[flightd sim] t={elapsed_s:6.1f} s  {vehicles}{err}"
    left = f"  {remaining_s:5.1f} s left" if remaining_s is not None else ""
    return f"[flightd sim] {phase} t={elapsed_s:6.1f} s{left}  {vehicles}{err}"
