"""A bound on a process's shutdown: once armed, the process ends within ``timeout_s`` whatever
hangs, with every Python thread's stack on stderr first.

Runs on the thread that arms it (a signal handler, or the main thread as it begins to close);
the bound itself is kept by faulthandler's own C watchdog thread, which needs neither the GIL
nor the event loop, so a thread stuck in a native call cannot hold it back.
"""

from __future__ import annotations

import faulthandler
import os
import sys

#: the exit status of a process ended by the bound
EXIT_FORCED = 1


def arm(timeout_s: float, what: str) -> None:
    """From now, end this process after ``timeout_s`` s (s > 0) unless it has exited: print
    ``what`` and the reason, dump every thread's stack to stderr, then ``_exit(EXIT_FORCED)``.
    Arming again restarts the bound. Safe in a Python signal handler (one unbuffered write)."""
    if not timeout_s > 0.0:
        raise ValueError(f"shutdown bound {timeout_s!r} s: must be > 0")
    # os.write, not print: a handler that prints while the interrupted code prints raises
    line = f"{what}: stopping; forced exit if not done in {timeout_s:g} s\n"
    try:
        os.write(sys.stderr.fileno(), line.encode())
    except (OSError, ValueError):  # no stderr: the bound holds all the same
        pass
    faulthandler.dump_traceback_later(timeout_s, repeat=False, file=sys.stderr, exit=True)


def disarm() -> None:
    """Cancel the bound (the shutdown finished, or was called off)."""
    faulthandler.cancel_dump_traceback_later()
