"""The systemd notify protocol (``sd_notify``), implemented directly on an AF_UNIX datagram socket.

systemd passes ``$NOTIFY_SOCKET`` to a ``Type=notify`` service: a filesystem path, or a name in
the abstract namespace when it starts with ``@`` (the ``@`` stands for a leading NUL byte). Each
datagram holds newline-separated ``VAR=value`` assignments (``READY=1``, ``STATUS=...``,
``WATCHDOG=1``, ``STOPPING=1``, ``EXTEND_TIMEOUT_USEC=...``).

``$WATCHDOG_USEC`` is the service's ``WatchdogSec`` in microseconds; ``WATCHDOG=1`` must arrive
more often than that, so :attr:`Notifier.watchdog_period_s` is half of it. Send it from the
control loop itself (so a stalled loop stops feeding the watchdog), not from a timer thread.
``$WATCHDOG_PID``, when set, names the process that must send it; any other process sees no
watchdog.

Without ``$NOTIFY_SOCKET`` (not run by systemd) every method is a no-op. Sending never raises:
a failure is logged once and counted in :attr:`Notifier.send_errors`.
"""

from __future__ import annotations

import logging
import os
import socket
from collections.abc import Mapping

log = logging.getLogger(__name__)


class Notifier:
    """Sends state changes to systemd. Thread-safe enough: each call is one ``sendto``."""

    def __init__(
        self,
        socket_path: str | None,
        watchdog_usec: int | None = None,
    ):
        """``socket_path``: the ``$NOTIFY_SOCKET`` value (``@name`` = abstract) or None to disable.

        ``watchdog_usec``: the watchdog timeout in microseconds, or None for no watchdog.
        """
        self._address: str | bytes | None = None
        if socket_path:
            if socket_path.startswith("@"):
                self._address = b"\0" + socket_path[1:].encode()
            elif socket_path.startswith("/"):
                self._address = socket_path
            else:
                log.warning(
                    "NOTIFY_SOCKET %r is neither a path nor @abstract: notifications disabled", socket_path
                )
        self.socket_path = socket_path if self._address is not None else None
        self.watchdog_period_s: float | None = (
            watchdog_usec / 2e6 if watchdog_usec and watchdog_usec > 0 else None
        )
        self._sock: socket.socket | None = None
        self.send_errors = 0
        self.sent = 0

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None) -> Notifier:
        """Build from ``$NOTIFY_SOCKET``, ``$WATCHDOG_USEC`` and ``$WATCHDOG_PID``.

        A malformed ``WATCHDOG_USEC`` / ``WATCHDOG_PID`` is logged and means: no watchdog.
        """
        env = os.environ if environ is None else environ
        usec: int | None = None
        raw = env.get("WATCHDOG_USEC")
        if raw:
            try:
                usec = int(raw)
            except ValueError:
                log.warning("WATCHDOG_USEC=%r is not an integer: watchdog disabled", raw)
            pid_raw = env.get("WATCHDOG_PID")
            if usec is not None and pid_raw:
                try:
                    if int(pid_raw) != os.getpid():
                        usec = None  # the watchdog belongs to another process (e.g. our parent)
                except ValueError:
                    log.warning("WATCHDOG_PID=%r is not an integer: watchdog disabled", pid_raw)
                    usec = None
        return cls(env.get("NOTIFY_SOCKET") or None, usec)

    @property
    def enabled(self) -> bool:
        """True when notifications go to a socket (run under systemd)."""
        return self._address is not None

    def notify(self, text: str) -> bool:
        """Send one raw datagram of ``VAR=value`` lines. Returns True if it was sent."""
        if self._address is None:
            return False
        try:
            if self._sock is None:
                # non-blocking: WATCHDOG=1 comes from the control thread, which must never wait
                # on a systemd that stopped reading (a full queue is a failed send, counted)
                self._sock = socket.socket(
                    socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC | socket.SOCK_NONBLOCK
                )
            self._sock.sendto(text.encode("utf-8", "replace"), self._address)
        except OSError as e:
            self.send_errors += 1
            if self.send_errors == 1:
                log.warning("sd_notify to %s failed (further failures not logged): %s", self.socket_path, e)
            return False
        self.sent += 1
        return True

    def ready(self, status: str | None = None) -> bool:
        """``READY=1`` (plus ``STATUS=`` if given): startup finished, systemd marks the unit active."""
        return self.notify("READY=1" + ("" if status is None else "\nSTATUS=" + _one_line(status)))

    def status(self, text: str) -> bool:
        """``STATUS=<text>``, shown by ``systemctl status`` (newlines become spaces)."""
        return self.notify("STATUS=" + _one_line(text))

    def watchdog(self) -> bool:
        """``WATCHDOG=1``; a no-op (False) when the unit has no watchdog for this process."""
        if self.watchdog_period_s is None:
            return False
        return self.notify("WATCHDOG=1")

    def stopping(self, status: str | None = None) -> bool:
        """``STOPPING=1``: shutdown (e.g. landing) has begun."""
        return self.notify("STOPPING=1" + ("" if status is None else "\nSTATUS=" + _one_line(status)))

    def extend_timeout(self, seconds: float) -> bool:
        """``EXTEND_TIMEOUT_USEC``: ask for ``seconds`` more before a start/stop timeout fires."""
        return self.notify(f"EXTEND_TIMEOUT_USEC={max(0, round(seconds * 1e6))}")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def _one_line(text: str) -> str:
    return " ".join(str(text).splitlines())
