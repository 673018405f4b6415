"""One vehicle's MAVLink link: a UDP socket on 127.0.0.1, pymavlink for framing.

Like PX4 SITL, the endpoint binds a local port (default 14580+i) and sends to a remote port
(default 14540+i, where MAVSDK listens with ``udpin://127.0.0.1:14540+i``). Any other client
that sends to the local port (a second pymavlink program, a ground station) is added to the
destinations while it keeps talking, so it gets telemetry, ACKs and can command the vehicle
too (e.g. a pilot takeover with DO_SET_MODE).

Used only by the simulator's loop thread (:meth:`sim.world.World.poll_io` between ticks, the
telemetry it sends). Every datagram is parsed with a parser of its own per sender address, with
pymavlink's robust parsing: garbage, bad CRCs, truncated frames and unknown message ids are
counted and dropped, never raised. Nothing here blocks: :meth:`poll` drains what is queued in
the socket, bounded in datagrams and bytes per call (a flood waits in the kernel's buffer, which
drops the excess, instead of stalling the physics loop). A datagram longer than
:data:`MAX_DATAGRAM_BYTES` is not parsed at all: MAVLink frames are at most 280 bytes and
senders put one, or a few, in a datagram.

Counters (``counters``, published in the simulator's status under ``link``): ``bad_frames`` is
the total of the rejected frames and datagrams, split by reason into ``bad_crc``,
``bad_prefix`` (bytes that start no frame), ``bad_header`` (e.g. unknown incompatibility
flags), ``truncated`` (a partial frame at the end of a datagram), ``oversize`` and ``empty``
datagrams, and ``unparseable`` (pymavlink raised). ``unknown_messages`` are frames with a
message id the dialect does not know (their CRC cannot be checked).
"""

from __future__ import annotations

import logging
import socket
import time
from collections.abc import Callable

from pymavlink.dialects.v20 import common as mavlink2

log = logging.getLogger(__name__)

#: a client that stayed silent this long stops receiving telemetry [s]
PEER_TIMEOUT_S = 10.0
_MAX_PEERS = 16
_MAX_DATAGRAMS_PER_POLL = 256
#: a datagram longer than this is dropped unparsed [bytes]
MAX_DATAGRAM_BYTES = 4096
#: at most this many bytes are parsed per poll; the rest waits for the next [bytes]
_MAX_BYTES_PER_POLL = 16384
#: reasons a frame or datagram is rejected, each a counter; ``bad_frames`` is their total
BAD_FRAME_REASONS = ("bad_crc", "bad_prefix", "bad_header", "truncated", "oversize", "empty", "unparseable")


def _reset(parser: mavlink2.MAVLink) -> None:
    """Drop whatever partial frame the parser holds."""
    parser.buf = bytearray()
    parser.buf_index = 0
    parser.expected_length = mavlink2.HEADER_LEN_V1 + 2
    parser.have_prefix_error = False


class MavlinkEndpoint:
    """UDP MAVLink endpoint of one simulated autopilot (system ``sysid``, component 1).

    ``on_message(msg, addr)`` is called for every well-formed message (pymavlink object).
    ``counters`` counts datagrams, messages, bad frames (CRC, length, garbage), unknown ids and
    send errors.
    """

    def __init__(
        self,
        sysid: int,
        remote_port: int,
        local_port: int = 0,
        *,
        host: str = "127.0.0.1",
        compid: int = 1,
        on_message: Callable[[object, tuple], None] | None = None,
    ):
        self.sysid = sysid
        self.compid = compid
        self.host = host
        self.remote = (host, int(remote_port))
        self.on_message = on_message
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind((host, int(local_port)))
        except OSError:
            self.sock.close()
            raise
        self.sock.setblocking(False)
        self.local_port = self.sock.getsockname()[1]
        # one encoder for everything we send: it owns the sequence number
        self._enc = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self._parsers: dict[tuple, mavlink2.MAVLink] = {}
        self._peers: dict[tuple, float] = {}
        self.counters = {
            "datagrams_in": 0,
            "messages_in": 0,
            "bad_frames": 0,
            **dict.fromkeys(BAD_FRAME_REASONS, 0),
            "unknown_messages": 0,
            "handler_errors": 0,
            "messages_out": 0,
            "send_errors": 0,
        }

    def fileno(self) -> int:
        return self.sock.fileno()

    @property
    def destinations(self) -> list[tuple]:
        """The configured remote plus every peer heard from within PEER_TIMEOUT_S."""
        now = time.monotonic()
        out = [self.remote]
        for addr, seen in list(self._peers.items()):
            if now - seen > PEER_TIMEOUT_S:
                del self._peers[addr]
                self._parsers.pop(addr, None)
            elif addr != self.remote:
                out.append(addr)
        return out

    def _parser(self, addr: tuple) -> mavlink2.MAVLink:
        p = self._parsers.get(addr)
        if p is None:
            if len(self._parsers) >= _MAX_PEERS:
                # a flood of fake senders must not grow memory without bound
                oldest = min(self._peers, key=self._peers.get) if self._peers else next(iter(self._parsers))
                self._parsers.pop(oldest, None)
                self._peers.pop(oldest, None)
            p = mavlink2.MAVLink(None, srcSystem=self.sysid, srcComponent=self.compid)
            p.robust_parsing = True
            self._parsers[addr] = p
        return p

    def poll(self) -> int:
        """Read and dispatch every queued datagram (bounded per call); returns messages handled."""
        handled = 0
        budget = _MAX_BYTES_PER_POLL
        for _ in range(_MAX_DATAGRAMS_PER_POLL):
            if budget <= 0:
                break
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as e:
                # e.g. ECONNREFUSED from an ICMP port-unreachable of an earlier send
                log.debug("recv on %s: %s", self.local_port, e)
                continue
            self.counters["datagrams_in"] += 1
            budget -= len(data)
            handled += self._handle_datagram(data, addr)
        return handled

    def _bad(self, reason: str) -> None:
        self.counters["bad_frames"] += 1
        self.counters[reason] += 1

    def _handle_datagram(self, data: bytes, addr: tuple) -> int:
        if not data:
            self._bad("empty")
            return 0
        if len(data) > MAX_DATAGRAM_BYTES:
            self._bad("oversize")
            return 0
        parser = self._parser(addr)
        try:
            msgs = parser.parse_buffer(data) or []
        except Exception as e:  # pymavlink raises a zoo of errors on hostile input
            self._bad("unparseable")
            log.debug("unparseable datagram from %s: %s", addr, e)
            _reset(parser)
            return 0
        if parser.buf_len() > 0:
            # UDP carries whole frames: a partial frame left at the end of a datagram is garbage
            # and must not swallow the start of the next datagram
            self._bad("truncated")
            _reset(parser)
        n = 0
        good = False
        for msg in msgs:
            mtype = msg.get_type()
            if mtype == "BAD_DATA":
                why = str(getattr(msg, "reason", ""))
                self._bad("bad_crc" if "CRC" in why else "bad_prefix" if "prefix" in why else "bad_header")
                continue
            if mtype.startswith("UNKNOWN"):
                # counted, but it does not make the sender a telemetry destination: without the
                # message's CRC seed its checksum proves nothing
                self.counters["unknown_messages"] += 1
                continue
            good = True
            self.counters["messages_in"] += 1
            n += 1
            if self.on_message is not None:
                try:
                    self.on_message(msg, addr)
                except Exception:
                    self.counters["handler_errors"] += 1
                    log.exception("handler failed on %s from %s", mtype, addr)
        if good:
            # only a sender of valid MAVLink becomes a telemetry destination
            if addr in self._peers or len(self._peers) < _MAX_PEERS:
                self._peers[addr] = time.monotonic()
        return n

    def send(self, msg) -> None:
        """Pack ``msg`` once (our sysid/compid, next sequence number) and send it to every destination."""
        try:
            buf = msg.pack(self._enc)
        except Exception:
            self.counters["send_errors"] += 1
            log.exception("cannot pack %s", msg.get_type())
            return
        self._enc.seq = (self._enc.seq + 1) % 256
        for addr in self.destinations:
            try:
                self.sock.sendto(buf, addr)
            except OSError:
                # nobody listening yet (ECONNREFUSED) or a full buffer: UDP drops, so do we
                self.counters["send_errors"] += 1
        self.counters["messages_out"] += 1

    def close(self) -> None:
        try:
            self.sock.close()
        except OSError:
            pass
