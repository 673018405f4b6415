"""Thin wrapper over Eclipse Zenoh 1.x (``eclipse-zenoh``) for flightd's pub/sub and liveliness.

Threads: Zenoh runs every subscriber callback on one of its own threads, never on the asyncio
event loop. This module hands samples to the loop with ``loop.call_soon_threadsafe``, so the
callbacks *you* pass to :meth:`Bus.subscribe_latest` and :meth:`Bus.subscribe_liveliness` run on
the event loop thread (the loop that was running when you subscribed, or the one you pass). With
``loop=None`` outside a running loop, nothing is scheduled and you poll
:meth:`LatestSubscription.latest` / :meth:`LatestSubscription.take` from any thread.
:meth:`Bus.subscribe_direct` and :meth:`Bus.subscribe_queued` run on Zenoh's receiving thread
itself: the first calls yours there, the second queues the samples for a reader that drains
them (:class:`SampleQueue`) when it needs them.

QoS: every publisher uses congestion control DROP (a slow link loses samples instead of stalling
the sender: BLOCK can stall for seconds and close the transport). Realtime streams (mocap
relays, states, setpoints) are ``express`` (no batching) at priority REAL_TIME; others at
INTERACTIVE_HIGH.
"""

from __future__ import annotations

import asyncio
import collections
import json
import logging
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import zenoh

log = logging.getLogger(__name__)

#: ``on_sample(key, payload, recv_monotonic_s)``; ``recv_monotonic_s`` is ``time.monotonic()``
#: taken on the Zenoh thread the moment the sample arrived.
SampleCallback = Callable[[str, bytes, float], None]
#: ``on_change(key, alive)``.
LivelinessCallback = Callable[[str, bool], None]


def zenoh_config(
    mode: str | None = "peer",
    listen: Iterable[str] = (),
    connect: Iterable[str] = (),
    multicast: bool = False,
    config_file: str | None = None,
    extra_json5: Mapping[str, str] | None = None,
) -> zenoh.Config:
    """Build a Zenoh config.

    ``mode``: ``"peer"``, ``"client"`` or ``"router"``. ``listen`` / ``connect``: endpoint strings
    such as ``"tcp/127.0.0.1:7447"``. The listen endpoints are ALWAYS set explicitly, because
    Zenoh's default listens on all interfaces: the default ``listen=()`` means the session
    listens nowhere, so it can only reach others through its own ``connect`` endpoints (nobody
    can connect to it). ``multicast``: multicast scouting (off unless asked for: it would find
    peers on every interface). ``config_file``: a JSON5 file loaded first (its TLS and access
    control settings, for example); the arguments override it, except that with a file
    ``mode=None`` keeps the file's mode and an empty ``listen`` / ``connect`` keeps the file's
    endpoints (the file's listen endpoints only where it sets them: a file without any listens
    nowhere, as above). Without a file, ``mode=None`` means ``"peer"``. ``extra_json5``: further
    ``{key_path: json5_value_text}`` insertions applied last, e.g.
    ``{"transport/link/tx/lease": "2000"}`` (milliseconds, how fast a dead peer's liveliness
    token disappears). Zenoh's shared-memory transport is always off (over a file's setting;
    ``extra_json5`` may turn it back on).
    """
    if mode is not None and mode not in ("peer", "client", "router"):
        raise ValueError(f"zenoh mode must be peer, client or router, got {mode!r}")
    listen, connect = [str(e) for e in listen], [str(e) for e in connect]
    if config_file:
        cfg = zenoh.Config.from_file(config_file)
        if not listen and cfg.get_json("listen/endpoints") != zenoh.Config().get_json("listen/endpoints"):
            listen = None  # the file's own
        if not connect:
            connect = None
    else:
        cfg = zenoh.Config()
        mode = mode or "peer"
    if mode is not None:
        cfg.insert_json5("mode", json.dumps(mode))
    if listen is not None:
        cfg.insert_json5("listen/endpoints", json.dumps(listen))
    if connect is not None:
        cfg.insert_json5("connect/endpoints", json.dumps(connect))
    cfg.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast)))
    # Zenoh's shared memory is for sessions on one host. Its lazy pool is mapped and touched
    # the first time a payload above its size threshold goes to a local peer, which adds the
    # whole pool and two watchdog threads to the process at an unpredictable moment of the
    # flight. A vehicle's peers are other computers, so it buys nothing here.
    cfg.insert_json5("transport/shared_memory/enabled", "false")
    for key, value in (extra_json5 or {}).items():
        cfg.insert_json5(key, value)
    return cfg


def _running_loop() -> asyncio.AbstractEventLoop | None:
    try:
        return asyncio.get_running_loop()
    except RuntimeError:
        return None


class Publisher:
    """A declared publisher. :meth:`put` never blocks on congestion and never raises."""

    def __init__(self, pub: zenoh.Publisher, key: str):
        self._pub = pub
        self.key = key
        self.sent = 0
        self.errors = 0

    def put(self, payload: bytes) -> bool:
        """Publish ``payload``; False (and a counted, logged-once error) if Zenoh refused it."""
        try:
            self._pub.put(payload)
        except Exception as e:  # a closed session or transport error must not kill the caller
            self.errors += 1
            if self.errors == 1:
                log.warning("zenoh put on %s failed: %s", self.key, e)
            return False
        self.sent += 1
        return True

    def close(self) -> None:
        try:
            self._pub.undeclare()
        except Exception:  # already undeclared / session closed
            pass


def _undeclare(entity: Any) -> None:
    """Undeclare a Zenoh subscriber/token if there is one; a closed session is not an error."""
    if entity is not None:
        try:
            entity.undeclare()
        except Exception:
            pass


class LatestSubscription:
    """Keeps the latest sample per key; optionally pushes it to an asyncio loop.

    When a loop is attached, at most one hand-off per key is pending at a time: if the loop falls
    behind, older samples of that key are overwritten (counted in :attr:`overwritten`) and the
    loop receives only the newest one. Samples of different keys (wildcard subscriptions such as
    ``flightd/*/state``) never overwrite each other.
    """

    def __init__(
        self, key_expr: str, on_sample: SampleCallback | None, loop: asyncio.AbstractEventLoop | None
    ):
        self.key_expr = key_expr
        self._on_sample = on_sample
        self._loop = loop
        self._lock = threading.Lock()
        self._latest: dict[str, tuple[bytes, float]] = {}
        self._pending: dict[str, tuple[bytes, float]] = {}
        self._scheduled = False
        self._sub: Any = None
        self.received = 0
        self.overwritten = 0

    # --- Zenoh thread ---
    def _on_zenoh(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        t = time.monotonic()
        key = str(sample.key_expr)
        payload = sample.payload.to_bytes()
        schedule = False
        with self._lock:
            self.received += 1
            self._latest[key] = (payload, t)
            if self._loop is not None and self._on_sample is not None:
                if key in self._pending:
                    self.overwritten += 1
                self._pending[key] = (payload, t)
                if not self._scheduled:
                    self._scheduled = schedule = True
        if schedule:
            try:
                self._loop.call_soon_threadsafe(self._drain)  # type: ignore[union-attr]
            except RuntimeError:  # loop closed during shutdown
                with self._lock:
                    self._scheduled = False

    # --- event loop thread ---
    def _drain(self) -> None:
        with self._lock:
            batch, self._pending = self._pending, {}
            self._scheduled = False
        for key, (payload, t) in batch.items():
            try:
                self._on_sample(key, payload, t)  # type: ignore[misc]
            except Exception:
                log.exception("subscriber callback for %s raised", key)

    # --- any thread ---
    def latest(self, key: str | None = None) -> tuple[str, bytes, float] | None:
        """The newest ``(key, payload, recv_monotonic_s)`` (of ``key``, or of any key), or None."""
        with self._lock:
            if key is not None:
                v = self._latest.get(key)
                return None if v is None else (key, v[0], v[1])
            if not self._latest:
                return None
            k, v = max(self._latest.items(), key=lambda kv: kv[1][1])
            return (k, v[0], v[1])

    def take(self, key: str | None = None) -> tuple[str, bytes, float] | None:
        """Like :meth:`latest` but removes what it returns, so each sample is seen once."""
        with self._lock:
            if key is None:
                if not self._latest:
                    return None
                key = max(self._latest.items(), key=lambda kv: kv[1][1])[0]
            v = self._latest.pop(key, None)
            return None if v is None else (key, v[0], v[1])

    def close(self) -> None:
        _undeclare(self._sub)
        self._sub = None


class SampleQueue:
    """Samples of one or more subscriptions (:meth:`Bus.subscribe_queued`), queued in arrival
    order for a reader that takes them when it needs them, instead of one hand-off to the
    event loop (a wake-up) per sample.

    Zenoh's receiving thread appends ``(key, payload, recv_monotonic_s)``; :meth:`drain` runs
    ``on_sample`` for each, oldest first, on the caller's thread. At most ``maxlen`` wait:
    beyond that the oldest go (counted in :attr:`overwritten`). Drain from one thread only.
    """

    def __init__(self, on_sample: SampleCallback, maxlen: int = 1024):
        self._on_sample = on_sample
        self._items: collections.deque[tuple[str, bytes, float]] = collections.deque(maxlen=maxlen)
        self._maxlen = maxlen
        #: held by the Zenoh threads while they count and append (see _on_zenoh)
        self._lock = threading.Lock()
        self.received = 0
        self.overwritten = 0

    # --- Zenoh thread ---
    def _on_zenoh(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        t = time.monotonic()
        try:
            item = (str(sample.key_expr), sample.payload.to_bytes(), t)
        except Exception:  # a sample without a readable payload: nothing to hand over
            return
        # Several subscriptions share a queue and Zenoh runs their callbacks on its receiving
        # threads (one per link), so two can count at once: the counts under a lock, else one
        # thread's += overwrites the other's. The reader needs none (append/popleft are atomic).
        with self._lock:
            self.received += 1
            if len(self._items) == self._maxlen:
                self.overwritten += 1
            self._items.append(item)

    # --- the reader's thread ---
    def drain(self) -> int:
        """Run ``on_sample`` for every sample queued now, oldest first; returns how many."""
        items = self._items
        n = 0
        for _ in range(len(items)):
            key, payload, t = items.popleft()
            n += 1
            try:
                self._on_sample(key, payload, t)
            except Exception:
                log.exception("subscriber callback for %s raised", key)
        return n


class LivelinessSubscription:
    """Reports liveliness tokens appearing (alive=True) and disappearing (alive=False)."""

    def __init__(self, on_change: LivelinessCallback, loop: asyncio.AbstractEventLoop | None):
        self._on_change = on_change
        self._loop = loop
        self._sub: Any = None

    def _on_zenoh(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        alive = sample.kind == zenoh.SampleKind.PUT
        if self._loop is None:
            self._call(key, alive)
            return
        try:
            self._loop.call_soon_threadsafe(self._call, key, alive)
        except RuntimeError:
            pass

    def _call(self, key: str, alive: bool) -> None:
        try:
            self._on_change(key, alive)
        except Exception:
            log.exception("liveliness callback for %s raised", key)

    def close(self) -> None:
        _undeclare(self._sub)
        self._sub = None


class Bus:
    """One Zenoh session plus everything declared on it; :meth:`close` undeclares all of it."""

    def __init__(self, session: zenoh.Session):
        self.session = session
        self._owned: list[Any] = []
        self._closed = False

    @classmethod
    def open(cls, config: zenoh.Config) -> Bus:
        """Open a session (blocks for a few ms; from asyncio, call it in an executor if you care)."""
        return cls(zenoh.open(config))

    def close(self) -> None:
        """Undeclare publishers, subscribers and tokens, then close the session. Idempotent."""
        if self._closed:
            return
        self._closed = True
        for obj in reversed(self._owned):
            try:
                obj.close() if hasattr(obj, "close") else obj.undeclare()
            except Exception:
                pass
        self._owned.clear()
        try:
            self.session.close()
        except Exception as e:
            log.warning("closing zenoh session: %s", e)

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def publisher(self, key: str, *, realtime: bool = True) -> Publisher:
        """Declare a publisher on ``key`` (congestion DROP; see module docstring for priorities)."""
        pub = self.session.declare_publisher(
            key,
            congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.REAL_TIME if realtime else zenoh.Priority.INTERACTIVE_HIGH,
            express=realtime,
        )
        p = Publisher(pub, key)
        self._owned.append(p)
        return p

    def subscribe_latest(
        self,
        key_expr: str,
        on_sample: SampleCallback | None = None,
        *,
        loop: asyncio.AbstractEventLoop | None = None,
    ) -> LatestSubscription:
        """Subscribe to ``key_expr`` (wildcards allowed) keeping the latest sample per key.

        ``on_sample(key, payload, recv_monotonic_s)`` runs on ``loop`` (default: the running
        loop, if called from a coroutine). Without a loop, poll the returned object.
        """
        if loop is None and on_sample is not None:
            loop = _running_loop()
            if loop is None:
                raise RuntimeError(
                    "subscribe_latest with a callback needs a loop: pass loop= or call it from async code"
                )
        sub = LatestSubscription(key_expr, on_sample, loop)
        sub._sub = self.session.declare_subscriber(key_expr, sub._on_zenoh)
        self._owned.append(sub)
        return sub

    def subscribe_direct(self, key_expr: str, on_sample: Callable[[zenoh.Sample], None]) -> Any:
        """Subscribe with ``on_sample(sample)`` run on Zenoh's own receiving thread (``rx-N``).

        The binding otherwise hands every sample to a Python thread of its own per subscriber
        (a channel, a wake-up and a thread that runs at whatever priority it inherited) before
        the callback runs. For a latency-critical stream whose callback only stores the sample
        and wakes its reader, running it where the sample is read saves that hop. The callback
        must be quick and never block: the link waits for it."""
        sub = self.session.declare_subscriber(
            key_expr, zenoh.handlers.Callback(on_sample, None, indirect=False)
        )
        self._owned.append(sub)
        return sub

    def subscribe_queued(self, key_expr: str, into: SampleQueue) -> Any:
        """Subscribe to ``key_expr`` with its samples appended to ``into`` on Zenoh's receiving
        thread (no callback thread of the binding, no event-loop hand-off); the reader takes
        them with :meth:`SampleQueue.drain`. Several subscriptions may share one queue."""
        sub = self.session.declare_subscriber(
            key_expr, zenoh.handlers.Callback(into._on_zenoh, None, indirect=False)
        )
        self._owned.append(sub)
        return sub

    def declare_liveliness(self, key: str) -> zenoh.LivelinessToken:
        """Declare a liveliness token; it disappears for others when undeclared or the session dies."""
        token = self.session.liveliness().declare_token(key)
        self._owned.append(token)
        return token

    def subscribe_liveliness(
        self,
        key_expr: str,
        on_change: LivelinessCallback,
        *,
        history: bool = True,
        loop: asyncio.AbstractEventLoop | None = None,
    ) -> LivelinessSubscription:
        """Call ``on_change(key, alive)`` for tokens matching ``key_expr`` appearing / vanishing.

        With ``history=True`` tokens that already exist are reported (alive=True) at once.
        ``on_change`` runs on ``loop`` (default: the running loop); with no loop at all it runs
        directly on the Zenoh thread, so it must then be thread-safe and quick.
        """
        if loop is None:
            loop = _running_loop()
        sub = LivelinessSubscription(on_change, loop)
        sub._sub = self.session.liveliness().declare_subscriber(key_expr, sub._on_zenoh, history=history)
        self._owned.append(sub)
        return sub
