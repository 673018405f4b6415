"""One MCAP file per flight, JSON-encoded messages, written by a background thread.

Topics (JSON schema per topic, see :data:`TOPIC_SCHEMAS` and ``docs/wire-formats.md``):
``/mocap/self``, ``/mocap/target``, ``/peers``, ``/planner``, ``/setpoint``, ``/state``,
``/timing``, ``/events``; and Foxglove's well-known types with their published JSON schemas
(:data:`FOXGLOVE_TOPICS`, ``docs/flight-log-foxglove.md``): ``/tf`` (foxglove.FrameTransform),
``/reference`` (foxglove.PoseInFrame), ``/scene`` (foxglove.SceneUpdate). Other topics starting
with ``/`` are accepted with a generic object schema.

Threads: :meth:`FlightLog.log` runs on any thread (the control thread, the event loop, the
safety thread) and only encodes and enqueues; :meth:`FlightLog.log_values` only enqueues (the
writer thread encodes those records); the file is created, written, flushed and closed
on the log's own writer thread (``flightlog:<file name>``), so no caller ever waits for a disk,
and a full or failing disk means dropped records, counted (:meth:`FlightLog.counters`).

File: a chunked, compressed MCAP file as :class:`mcap.writer.Writer` writes it, by the flight
log's own writer (:class:`_McapFile`: the library's records for everything but the messages,
which it packs itself, so that a record costs a few Python operations).

Crash safety: the open MCAP chunk lives in memory until it is closed, and the index is written
only by :meth:`FlightLog.close`. So the writer thread closes the chunk and fsyncs the file every
``flush_period_s`` (default 0.5 s), and closes the chunk whenever it fills (``chunk_size``
bytes, default 64 KiB). A record is durable only once the fsync after it has run: a process
killed with SIGKILL loses at most the last flush period, whatever the batch period (records
wait at most ``batch_period_s`` in the queue, then in the open chunk until the next fsync,
which comes ``flush_period_s`` after the last one either way). The cut file has no summary or
footer, which the standard seeking reader needs, so read it with :func:`read_messages`, which
scans records in order and stops cleanly at the cut.

Clock: ``t_ns`` is the MCAP log time in integer nanoseconds; flightd uses wall-clock
``time.time_ns()`` so that Foxglove / PlotJuggler show real dates. Message payloads are encoded
in the caller's thread (so later mutation of arrays cannot corrupt the log), except those of
:meth:`FlightLog.log_values`, whose values are immutable; numpy arrays and
scalars become JSON lists / numbers, non-finite floats become ``null`` (JSON has no NaN).
"""

from __future__ import annotations

import collections
import io
import json
import logging
import math
import os
import struct
import threading
import time
import zlib
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Message,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.stream_reader import breakup_chunk
from mcap.writer import CompressionType, Writer

from flightd.compiled import optional_extension, use_compiled
from flightd.io import foxglove_schemas

#: the interface of the compiled message packing this module and flightd.vehicle.outputs use
FLIGHTLOG_C_API = 1
# the optional compiled message packing (setup.py); the Python below is its reference
_flightlog_c = optional_extension("flightd.io._flightlog_c", FLIGHTLOG_C_API)

log = logging.getLogger(__name__)

#: Python encoder → its compiled twin in ``flightd.io._flightlog_c``, for the records the
#: compiled packing encodes itself (the extension's own dict, filled by the encoders' module,
#: :mod:`flightd.vehicle.outputs`); empty where the extension is not built
COMPILED_ENCODERS: dict[Callable[[Any], bytes], Callable[[Any], bytes | None]] = (
    {} if _flightlog_c is None else _flightlog_c.ENCODERS
)
#: the compiled message packing is built in this install
COMPILED_PACK = _flightlog_c is not None

_NUM = {"type": "number"}
_VEC3 = {"type": "array", "items": _NUM, "minItems": 3, "maxItems": 3}
_QUAT = {"type": "array", "items": _NUM, "minItems": 4, "maxItems": 4, "description": "[w, x, y, z]"}


def _obj(title: str, description: str, properties: Mapping[str, Any] | None = None) -> dict:
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "description": description,
        "type": "object",
        "properties": dict(properties or {}),
        "additionalProperties": True,
    }


_POSE_PROPS = {"stamp_s": _NUM, "position_m": _VEC3, "q": _QUAT, "age_s": _NUM}

#: JSON schema per known topic. Properties list what producers are expected to send; extra
#: fields are allowed, so adding a field never breaks a reader.
TOPIC_SCHEMAS: dict[str, dict] = {
    "/mocap/self": _obj("flightd.MocapSelf", "Own mocap pose, ENU/FLU.", _POSE_PROPS),
    "/mocap/target": _obj("flightd.MocapTarget", "Ground target mocap pose, ENU.", _POSE_PROPS),
    "/peers": _obj(
        "flightd.Peers",
        "Latest known state of other vehicles, keyed by vehicle id.",
        {"peers": {"type": "object"}},
    ),
    "/planner": _obj(
        "flightd.Planner",
        "Distributed PSO planner step: its reference (ENU), cost, the vehicles planned for, and "
        "what it was given for this vehicle (position, from mocap or the last reference; velocity).",
        {
            "p_d_m": _VEC3,
            "v_d_m_s": _VEC3,
            "yaw_rad": _NUM,
            "cost": _NUM,
            "n": {"type": "integer"},
            "plan_s": _NUM,
            "own_m": _VEC3,
            "own_from": {"type": "string", "enum": ["measured", "reference"]},
            "own_v_m_s": {"anyOf": [_VEC3, {"type": "null"}]},
        },
    ),
    "/setpoint": _obj(
        "flightd.Setpoint",
        "Attitude setpoint sent to the autopilot (NED Euler degrees, thrust 0..1) and its source.",
        {"roll_deg": _NUM, "pitch_deg": _NUM, "yaw_deg": _NUM, "thrust_norm": _NUM, "reference_m": _VEC3},
    ),
    "/state": _obj("flightd.VehicleState", "This vehicle's published VehicleState (flightd.io.wire)."),
    "/timing": _obj(
        "flightd.Timing", "Control-loop timing, seconds.", {"loop_dt_s": _NUM, "compute_s": _NUM}
    ),
    "/events": _obj(
        "flightd.Event",
        "Discrete events: mission state changes, errors, commands.",
        {"event": {"type": "string"}, "detail": {"type": "string"}},
    ),
}
#: topics recorded as Foxglove well-known types: topic → schema name (flightd.io.foxglove_schemas)
FOXGLOVE_TOPICS: dict[str, str] = {
    "/tf": "foxglove.FrameTransform",
    "/reference": "foxglove.PoseInFrame",
    "/scene": "foxglove.SceneUpdate",
}
TOPICS = tuple(TOPIC_SCHEMAS) + tuple(FOXGLOVE_TOPICS)
_GENERIC_SCHEMA = _obj("flightd.Generic", "Unlisted topic.")


def schema_for(topic: str) -> tuple[str, bytes]:
    """``(schema name, JSON schema bytes)`` of ``topic`` in a flight log (encoding ``jsonschema``)."""
    fox = FOXGLOVE_TOPICS.get(topic)
    if fox is not None:
        return fox, foxglove_schemas.schema_bytes(fox)
    known = TOPIC_SCHEMAS.get(topic)
    if known is not None:
        return known["title"], json.dumps(known).encode()
    return f"flightd.Generic{topic}", json.dumps(_GENERIC_SCHEMA).encode()


_STOP = object()

#: s, the longest a record waits in the queue before the writer wakes for it: the writer takes
#: what queued meanwhile in one wake-up instead of one wake-up per record. Half the default
#: flush period: records become durable only at the fsync, so a longer batch period loses no
#: more in a crash, and each wake-up (a thread that slept runs its first work slowly) carries
#: more records (benchmarks/RESULTS.md)
BATCH_PERIOD_S = 0.25
#: records that wake the writer at once, before the batch period is over
BATCH_RECORDS = 256


def _default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, set | frozenset | tuple):
        return list(o)
    raise TypeError(f"{type(o).__name__} is not JSON serialisable")


def _finite(o: Any) -> Any:
    """``o`` with every non-finite float replaced by None (slow path; only when needed)."""
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, Mapping):
        return {k: _finite(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_finite(v) for v in o]
    if isinstance(o, np.ndarray):
        return _finite(o.tolist())
    if isinstance(o, np.generic):
        return _finite(o.item())
    return o


#: one encoder for every record (``json.dumps`` with arguments builds one per call)
_ENCODER = json.JSONEncoder(separators=(",", ":"), default=_default, allow_nan=False)
#: the C encoder that ``_ENCODER.encode`` builds on every call, built once with the same
#: arguments (so the same bytes), but without the circular-reference check: that check keeps
#: state in the encoder, which every thread shares, and a record that contains itself still
#: fails (RecursionError, refused like a value that cannot be encoded)
_C_ENCODE = (
    None
    if json.encoder.c_make_encoder is None
    else json.encoder.c_make_encoder(
        None, _default, json.encoder.encode_basestring_ascii, None, ":", ",", False, False, False
    )
)


def _checked_time(topic: Any, t_ns: Any) -> int:
    """``t_ns`` as an MCAP log time (int ns); TypeError for a topic that is not a string starting
    with ``/``, ValueError (or OverflowError) for a time outside MCAP's uint64 range."""
    if not isinstance(topic, str) or not topic.startswith("/"):
        raise TypeError(f"topic must be a string starting with '/', got {topic!r}")
    t = int(t_ns)
    if not 0 <= t < 2**64:
        raise ValueError(f"t_ns {t_ns!r} outside the MCAP uint64 range")
    return t


def encode_json(msg: Mapping[str, Any]) -> bytes:
    """Compact JSON bytes of ``msg``: numpy → lists/numbers, NaN/inf → null. Raises TypeError
    (a value JSON cannot hold) or ValueError (a record that contains itself). Any thread."""
    enc = _C_ENCODE
    if enc is None:
        try:
            text = _ENCODER.encode(msg)
        except ValueError:  # a non-finite float somewhere
            text = _ENCODER.encode(_finite(msg))
        return text.encode("utf-8")
    try:
        try:
            return "".join(enc(msg, 0)).encode("utf-8")
        except ValueError:  # a non-finite float somewhere
            return "".join(enc(_finite(msg), 0)).encode("utf-8")
    except RecursionError as e:
        raise ValueError(f"not JSON serialisable: {e}") from None


#: a Message record's opcode, length, channel id, sequence, log time and publish time (MCAP spec)
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")
#: a Message Index record's opcode, length, channel id and the byte length of its entries
_MESSAGE_INDEX_HEAD = struct.Struct("<BQHI")


#: the chunks' zstd level: 1, not the library's 3; on a tracking daemon's records it took 2 µs
#: less writer CPU per record (about a ninth of the writer) for files 0.9 % larger
#: (benchmarks/RESULTS.md); the same frames, read by every zstd decoder
ZSTD_LEVEL = 1


def _compressor(compression: CompressionType) -> tuple[str, Callable[[bytes], bytes]]:
    """The chunk compression's MCAP name and function, as :class:`mcap.writer.Writer` has them
    (zstd at :data:`ZSTD_LEVEL`)."""
    if compression == CompressionType.ZSTD:
        import zstandard

        # what zstandard.compress does, without a new compression context for every chunk
        return "zstd", zstandard.ZstdCompressor(level=ZSTD_LEVEL).compress
    if compression == CompressionType.LZ4:
        import lz4.frame

        return "lz4", lz4.frame.compress
    return "", bytes


class _McapFile:
    """The chunked MCAP file of one :class:`FlightLog`, used only on its writer thread.

    The file :class:`mcap.writer.Writer` would write (header, schemas, channels, compressed chunks
    each followed by its message indexes, then data end, the summary with schemas, channels,
    statistics, chunk, attachment and metadata indexes and summary offsets, and the footer),
    with the schemas and channels written at their registration, ahead of the chunks, rather
    than inside the first chunk. The rare records are written with ``mcap.records``; a message
    and a chunk's message indexes are packed here directly from their layout in the MCAP
    specification, one ``struct`` call per message, so that a batch of records costs a few
    Python operations per record instead of the library's per-field calls.
    ``on_encode_error(topic, exc)``: told of a queued value that its encoder refused.
    ``compiled``: pack runs of usual messages with ``_flightlog_c.pack`` (it must be built).
    """

    def __init__(
        self,
        f: BinaryIO,
        chunk_size: int,
        compression: CompressionType,
        on_encode_error: Callable[[str, BaseException], None],
        compiled: bool = False,
    ):
        self._f = f
        self._c_pack = _flightlog_c.pack if compiled else None
        self._pos = 0  # bytes written to f: records' offsets, without asking the file
        self._chunk_size = int(chunk_size)
        self._compression, self._compress = _compressor(compression)
        self._on_encode_error = on_encode_error
        self._schemas: list[Schema] = []
        self._channel_records: list[Channel] = []
        #: topic -> [channel id, next sequence, this chunk's log time, offset, log time, offset, …
        #: of its messages (flat)]
        self._channels: dict[str, list] = {}
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._metadata_count = 0
        self._message_count = 0
        self._start_ns = 0
        self._end_ns = 0
        # the open chunk: its records (bytes), their length, its time range
        self._parts: list[bytes] = []
        self._size = 0
        self._lo = 2**64
        self._hi = -1

    def _write(self, data: bytes) -> None:
        self._f.write(data)
        self._pos += len(data)

    def _write_record(self, record: Any) -> int:
        """Write one ``mcap.records`` record now; returns its offset."""
        rb = RecordBuilder()
        record.write(rb)
        at = self._pos
        self._write(rb.end())
        return at

    def start(self, profile: str, library: str) -> None:
        self._write(MCAP_MAGIC)
        self._write_record(Header(profile=profile, library=library))

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        rb = RecordBuilder()
        Metadata(name=name, metadata=dict(data)).write(rb)
        rec = rb.end()
        self._metadata_indexes.append(MetadataIndex(offset=self._pos, length=len(rec), name=name))
        self._metadata_count += 1
        self._write(rec)

    def channel(self, topic: str) -> list:
        """The channel entry of ``topic``; its schema and channel records are written at once."""
        ch = self._channels.get(topic)
        if ch is None:
            name, data = schema_for(topic)
            schema = Schema(id=len(self._schemas) + 1, data=data, encoding="jsonschema", name=name)
            self._schemas.append(schema)
            self._write_record(schema)
            channel = Channel(
                id=len(self._channel_records) + 1,
                topic=topic,
                message_encoding="json",
                metadata={},
                schema_id=schema.id,
            )
            self._channel_records.append(channel)
            self._write_record(channel)
            ch = self._channels[topic] = [channel.id, 0, []]
        return ch

    def write_batch(self, batch: list[Any]) -> tuple[int, bool]:
        """Add the queued items of ``batch`` to the open chunk, in order: ``(topic, t_ns, data)``
        from :meth:`FlightLog.log`, ``(topic, t_ns, encode, values)`` from
        :meth:`FlightLog.log_values` (encoded and checked here), and the stop marker. A chunk
        that passes ``chunk_size`` bytes is closed and written at once. Returns the messages
        added and whether the stop marker was in the batch.

        With the compiled packing, runs of usual items go through one C call
        (``_flightlog_c.pack``, on these same objects); each item it leaves takes the Python
        below, which is the reference."""
        channels = self._channels
        parts = self._parts
        append = parts.append
        pack = _MESSAGE_HEAD.pack
        limit = self._chunk_size
        c_pack = self._c_pack
        encoders = COMPILED_ENCODERS
        size, lo, hi = self._size, self._lo, self._hi
        n = 0
        stop = False
        i, end = 0, len(batch)
        while i < end:
            if c_pack is not None:
                i, size, lo, hi, k = c_pack(batch, i, channels, parts, size, lo, hi, limit, encoders)
                n += k
                if size > limit:
                    self._size, self._lo, self._hi = size, lo, hi
                    self.close_chunk()
                    size, lo, hi = 0, self._lo, self._hi
                    continue
                if i == end:
                    break
            item = batch[i]
            i += 1
            if item is _STOP:
                stop = True
                continue  # the last item: close() queues it under the lock that stops records
            if len(item) == 3:
                topic, t_ns, data = item
            else:  # queued by log_values: encoded here, checked as log() checks
                topic, t_ns, encode, values = item
                try:
                    data = encode(values)
                    if type(data) is not bytes:
                        raise TypeError(f"the encoder of {topic} returned {type(data).__name__}, not bytes")
                    t_ns = _checked_time(topic, t_ns)
                except Exception as e:  # a caller's encoder must not take the writer down
                    self._on_encode_error(topic, e)
                    continue
            ch = channels.get(topic)
            if ch is None:
                ch = self.channel(topic)
            seq = ch[1]
            ch[1] = seq + 1
            entries = ch[2]
            entries.append(t_ns)
            entries.append(size)
            length = len(data)
            append(pack(Opcode.MESSAGE, 22 + length, ch[0], seq, t_ns, t_ns))
            append(data)
            size += 31 + length
            if t_ns < lo:
                lo = t_ns
            if t_ns > hi:
                hi = t_ns
            n += 1
            if size > limit:
                self._size, self._lo, self._hi = size, lo, hi
                self.close_chunk()
                size, lo, hi = 0, self._lo, self._hi
        self._size, self._lo, self._hi = size, lo, hi
        self._message_count += n
        return n, stop

    def close_chunk(self) -> None:
        """Compress the open chunk and write it with its message indexes (nothing when empty)."""
        if not self._parts:
            return
        data = b"".join(self._parts)
        self._parts.clear()
        lo, hi = self._lo, self._hi
        if not self._chunk_indexes:
            self._start_ns = lo
        else:
            self._start_ns = min(self._start_ns, lo)
        self._end_ns = max(self._end_ns, hi)
        compressed = self._compress(data)
        chunk_at = self._write_record(
            Chunk(
                compression=self._compression,
                data=compressed,
                message_start_time=lo,
                message_end_time=hi,
                uncompressed_crc=zlib.crc32(data),
                uncompressed_size=len(data),
            )
        )
        index_at = self._pos
        offsets: dict[int, int] = {}
        records = []
        at = index_at
        for cid, _, entries in self._channels.values():
            if not entries:
                continue
            k = len(entries)
            rec = _MESSAGE_INDEX_HEAD.pack(Opcode.MESSAGE_INDEX, 6 + 8 * k, cid, 8 * k)
            rec += struct.pack(f"<{k}Q", *entries)
            entries.clear()
            offsets[cid] = at
            at += len(rec)
            records.append(rec)
        self._write(b"".join(records))
        self._chunk_indexes.append(
            ChunkIndex(
                message_start_time=lo,
                message_end_time=hi,
                chunk_start_offset=chunk_at,
                chunk_length=index_at - chunk_at,
                message_index_offsets=offsets,
                message_index_length=at - index_at,
                compression=self._compression,
                compressed_size=len(compressed),
                uncompressed_size=len(data),
            )
        )
        self._size, self._lo, self._hi = 0, 2**64, -1

    def finish(self) -> None:
        """Close the open chunk and write the summary, the footer and the closing magic."""
        self.close_chunk()
        self._write_record(DataEnd(data_section_crc=0))
        summary_at = self._pos
        rb = RecordBuilder()
        offsets = []
        counts = {cid: seq for cid, seq, _ in self._channels.values() if seq}
        stats = Statistics(
            attachment_count=0,
            channel_count=len(self._channel_records),
            channel_message_counts=counts,
            chunk_count=len(self._chunk_indexes),
            message_count=self._message_count,
            message_end_time=self._end_ns,
            message_start_time=self._start_ns,
            metadata_count=self._metadata_count,
            schema_count=len(self._schemas),
        )
        groups = (
            (Opcode.SCHEMA, self._schemas),
            (Opcode.CHANNEL, self._channel_records),
            (Opcode.STATISTICS, [stats]),
            (Opcode.CHUNK_INDEX, self._chunk_indexes),
            (Opcode.ATTACHMENT_INDEX, []),
            (Opcode.METADATA_INDEX, self._metadata_indexes),
        )
        for opcode, records in groups:
            start = rb.count
            for rec in records:
                rec.write(rb)
            offsets.append(
                SummaryOffset(
                    group_opcode=opcode, group_start=summary_at + start, group_length=rb.count - start
                )
            )
        offsets_at = summary_at + rb.count
        for off in offsets:
            off.write(rb)
        summary = rb.end()
        crc = zlib.crc32(summary)
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_at, offsets_at), crc)
        self._write(summary)
        self._write_record(Footer(summary_start=summary_at, summary_offset_start=offsets_at, summary_crc=crc))
        self._write(MCAP_MAGIC)


#: set to "1": the flight logs pack their messages in Python even where the compiled packing is built
PURE_ENV = "FLIGHTD_PURE_FLIGHTLOG"
_said: set[str] = set()


def _say_packing(packing: str) -> None:
    """Log once per process who packs the flight logs' messages (any thread)."""
    if packing not in _said:
        _said.add(packing)
        log.info("flight log: messages packed by %s", "the compiled packing" if packing == "c" else "Python")


class FlightLog:
    """Non-blocking MCAP flight log.

    ``log(topic, t_ns, msg)`` encodes ``msg`` and enqueues it: it never waits for I/O and never
    raises; it returns False and counts a drop when the queue of ``queue_size`` messages is full
    (a slow disk), when the file cannot be written (a full disk, an I/O error: see
    :attr:`write_error`) or when ``msg`` cannot be encoded. A daemon thread owns the file: it
    creates it (never overwriting one), writes the header, the records and a closed chunk plus
    an fsync at least every ``flush_period_s``, so the constructor does no I/O at all and a
    disk that blocks stalls only that thread. The writer takes the queue in batches: it wakes
    every ``batch_period_s`` (at most ``flush_period_s``), or sooner once :data:`BATCH_RECORDS`
    records (half the queue, if that is less) wait, not once per record. :meth:`close` drains
    the queue, writes the index and a ``flightlog`` metadata record with the counters, and fsyncs.

    After a write error the file ends at its last whole record (:func:`read_messages` reads it)
    and every record from then on is dropped and counted; the writer does not retry. ``opener``:
    how the file is opened (default: exclusive create, binary); tests use it for a file whose
    writes block. ``compiled``: ``"auto"`` (the compiled message packing where it is built,
    unless ``FLIGHTD_PURE_FLIGHTLOG=1``), ``"c"`` or ``"python"``; the file's bytes are the same.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        queue_size: int = 20_000,
        flush_period_s: float = 0.5,
        batch_period_s: float = BATCH_PERIOD_S,
        chunk_size: int = 64 * 1024,
        compression: CompressionType = CompressionType.ZSTD,
        metadata: Mapping[str, str] | None = None,
        opener: Callable[[Path], BinaryIO] | None = None,
        compiled: str = "auto",
    ):
        #: "c" or "python": who packs the messages (the same bytes either way)
        self.packing = (
            "c"
            if use_compiled(
                compiled, COMPILED_PACK, name="compiled", what="flight log packing", pure_env=PURE_ENV
            )
            else "python"
        )
        _say_packing(self.packing)
        self.path = Path(path)
        self.flush_period_s = float(flush_period_s)
        self.batch_period_s = min(float(batch_period_s), self.flush_period_s)
        # A plain deque, not a queue.Queue: its put would wake the writer for every record.
        self._queue: collections.deque[Any] = collections.deque()
        self._queue_size = int(queue_size)
        self._wake_at = max(1, min(BATCH_RECORDS, self._queue_size // 2))
        #: set to wake the writer before its batch period ends (many records, close)
        self._wake = threading.Event()
        self._lock = threading.Lock()
        #: held by whoever appends to the queue (records, the stop marker): see _enqueue
        self._enqueue_lock = threading.Lock()
        #: records not written, in total and per topic (``dropped_queue_full`` + ``dropped_write_error``)
        self.dropped = 0
        self.dropped_by_topic: dict[str, int] = {}
        #: records dropped because the queue was full (the writer fell behind: a slow disk)
        self.dropped_queue_full = 0
        #: records dropped because the file could not be written (see :attr:`write_error`)
        self.dropped_write_error = 0
        self.encode_errors = 0
        self.written = 0
        self.flushes = 0
        #: why the writer stopped writing (a full disk, an I/O error, the file existing), or None
        self.write_error: BaseException | None = None
        self._closed = False
        self._chunk_size = chunk_size
        self._compression = compression
        self._metadata = dict(metadata or {})
        self._opener = opener or (lambda p: open(p, "xb"))  # never overwrite a flight
        self._file: BinaryIO | None = None
        self._mcap: _McapFile | None = None
        #: ``slot(t)`` → when to wake for a batch due at monotonic ``t`` (called on the writer
        #: thread; the daemon sets the control loop's quiet slot after a tick, so the batch holds
        #: the GIL while no mocap sample is due); None: at ``t``
        self.wake_slot: Callable[[float], float] | None = None
        self._thread = threading.Thread(target=self._run, name=f"flightlog:{self.path.name}", daemon=True)
        self._thread.start()

    # --- caller's thread -------------------------------------------------------------------

    def log(self, topic: str, t_ns: int, msg: Mapping[str, Any]) -> bool:
        """Queue ``msg`` for ``topic`` at log time ``t_ns`` (int ns). Never blocks, never raises."""
        if self._closed:
            return False
        if self.write_error is not None:  # nothing reaches the file any more: count, skip the encoding
            self._count_drop(topic, full=False)
            return False
        try:
            item = (topic, _checked_time(topic, t_ns), encode_json(msg))
        except (TypeError, ValueError, OverflowError) as e:
            self._encode_failed(topic, e)
            return False
        return self._enqueue(topic, item)

    def log_values(self, topic: str, t_ns: int, encode: Callable[[Any], bytes], values: Any) -> bool:
        """Queue a record that the writer thread encodes, ``encode(values)`` → JSON bytes, for
        ``topic`` at ``t_ns``: the caller only appends (for the control thread's per-tick
        records). ``values`` must not change after the call (floats, strings, tuples of them,
        frozen records of those); ``encode`` raises TypeError or ValueError on what it cannot
        encode, counted in ``encode_errors`` like a record :meth:`log` refuses. Never blocks,
        never raises; False when the record is dropped (counted) or the log is closed."""
        if self._closed:
            return False
        if self.write_error is not None:
            self._count_drop(topic, full=False)
            return False
        return self._enqueue(topic, (topic, t_ns, encode, values))

    def _enqueue(self, topic: str, item: tuple) -> bool:
        """Append ``item`` to the writer's queue unless it is full (then counted); any thread."""
        q = self._queue
        # The look at _closed and the append under the lock close() takes to set _closed and
        # append the stop marker: a record let in while close() ran on another thread would
        # land behind the writer's last batch, accepted and never written nor counted.
        with self._enqueue_lock:
            if self._closed:
                return False
            n = len(q)
            if n < self._queue_size:
                q.append(item)
        if n >= self._queue_size:
            self._count_drop(topic, full=True)
            return False
        if n + 1 >= self._wake_at:
            self._wake.set()
        return True

    def _encode_failed(self, topic: Any, e: BaseException) -> None:
        with self._lock:
            self.encode_errors += 1
            first = self.encode_errors == 1
        if first:
            log.warning("flight log: cannot encode a %s message (further errors not logged): %s", topic, e)

    def counters(self) -> dict[str, int]:
        """``written``, ``dropped`` (of which ``dropped_queue_full``, ``dropped_write_error``)
        and ``encode_errors`` so far (any thread)."""
        with self._lock:
            return {
                "written": self.written,
                "dropped": self.dropped,
                "dropped_queue_full": self.dropped_queue_full,
                "dropped_write_error": self.dropped_write_error,
                "encode_errors": self.encode_errors,
            }

    def close(self, timeout_s: float = 10.0) -> None:
        """Write what is queued, finish the file (summary + index), fsync and close. Idempotent.
        Waits at most ``timeout_s`` for the writer (a blocked disk: the file then has no index)."""
        if self._closed:
            return
        deadline = time.monotonic() + timeout_s
        with self._enqueue_lock:  # no record after the marker (see _enqueue)
            self._closed = True
            self._queue.append(_STOP)  # the marker goes in even when the queue is full
        self._wake.set()
        self._thread.join(max(0.0, deadline - time.monotonic()))
        if self._thread.is_alive():
            log.error("flight log writer did not finish within %.1f s; %s has no index", timeout_s, self.path)

    def __enter__(self) -> FlightLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _count_drop(self, topic: str, *, full: bool) -> None:
        with self._lock:
            self.dropped += 1
            self.dropped_by_topic[topic] = self.dropped_by_topic.get(topic, 0) + 1
            if full:
                self.dropped_queue_full += 1
            else:
                self.dropped_write_error += 1

    # --- writer thread ---------------------------------------------------------------------

    def _open(self) -> None:
        self._file = self._opener(self.path)
        self._mcap = _McapFile(
            self._file, self._chunk_size, self._compression, self._encode_failed, self.packing == "c"
        )
        self._mcap.start(profile="", library="flightd")
        if self._metadata:
            self._mcap.add_metadata("flight", {str(k): str(v) for k, v in self._metadata.items()})
        for topic in TOPICS:
            self._mcap.channel(topic)
        self._sync()
        self.flushes = 0  # the header's sync is not a periodic flush

    def _write_batch(self, batch: list[Any]) -> bool:
        """Add ``batch`` to the open chunk and count it; True when it held the stop marker."""
        n, stop = self._mcap.write_batch(batch)
        if n:
            with self._lock:
                self.written += n
        return stop

    def _sync(self) -> None:
        self._mcap.close_chunk()
        self._file.flush()
        os.fsync(self._file.fileno())
        self.flushes += 1

    def _run(self) -> None:
        try:
            self._open()
            self._write_until_stop()
            with self._lock:
                counters = {
                    "written": str(self.written),
                    "dropped": str(self.dropped),
                    "encode_errors": str(self.encode_errors),
                }
            self._mcap.add_metadata("flightlog", counters)
            self._mcap.finish()
            self._file.flush()
            os.fsync(self._file.fileno())
        except BaseException as e:  # disk full, I/O error: keep the daemon flying, say why
            self.write_error = e
            log.error("flight log %s: writer stopped, records from now on are dropped: %s", self.path, e)
            self._drop_until_stop()
        finally:
            if self._file is not None:
                try:
                    self._file.close()
                except OSError:  # the buffered tail cannot be written either
                    pass

    def _take_batch(self) -> list[Any]:
        """Everything queued now, oldest first (writer thread)."""
        q = self._queue
        out = []
        for _ in range(len(q)):
            out.append(q.popleft())  # only this thread takes; callers only append
        return out

    def _write_until_stop(self) -> None:
        """Write batches until the stop marker: wake every ``batch_period_s`` (sooner when
        :data:`BATCH_RECORDS` wait or :meth:`close` asks), write what queued, and close the
        chunk and fsync every ``flush_period_s`` when anything was written."""
        next_flush = time.monotonic() + self.flush_period_s
        dirty = False
        while True:
            now = time.monotonic()
            due = now + min(self.batch_period_s, next_flush - now)
            slot = self.wake_slot
            if slot is not None:
                try:
                    due = slot(due)
                except Exception:  # a batch a little off the slot is still a batch
                    pass
            self._wake.wait(max(0.0, due - now))
            self._wake.clear()
            batch = self._take_batch()
            if batch:
                dirty = True
                if self._write_batch(batch):
                    break
            if time.monotonic() >= next_flush:
                if dirty:
                    self._sync()
                    dirty = False
                next_flush = time.monotonic() + self.flush_period_s

    def _drop_until_stop(self) -> None:
        """After a write error: take what is queued and count it as dropped, until :meth:`close`."""
        while True:
            self._wake.wait(self.batch_period_s)
            self._wake.clear()
            for item in self._take_batch():
                if item is _STOP:
                    return
                self._count_drop(item[0], full=False)


MCAP_MAGIC = b"\x89MCAP0\r\n"
_MAX_RECORD_BYTES = 256 * 2**20


def read_messages(path: str | os.PathLike[str]) -> Iterator[tuple[str, int, dict]]:
    """Yield ``(topic, log_time_ns, message_dict)`` in file order, from finished or cut files.

    Reads the records sequentially (no summary or index needed). Each record's length is checked
    against the file size before it is parsed, so a record cut by a crash (or anything
    unparseable after it) ends the iteration quietly: what is yielded is always a clean prefix of
    what was written. An empty file (or a partial magic) yields nothing. Raises
    :class:`mcap.exceptions.McapError` if the file does not start with the MCAP magic.
    """
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        magic = f.read(len(MCAP_MAGIC))
        if magic != MCAP_MAGIC:
            if MCAP_MAGIC.startswith(magic):
                return  # cut before the header was complete
            raise McapError(f"{path}: not an MCAP file (starts with {magic!r})")
        channels: dict[int, Channel] = {}
        offset = len(MCAP_MAGIC)
        while offset + 9 <= size:
            head = f.read(9)
            if len(head) < 9:
                return
            opcode, length = _RECORD_HEAD.unpack(head)
            if length > _MAX_RECORD_BYTES or offset + 9 + length > size:
                return  # cut mid-record (or a corrupt length): stop at the last whole record
            body = f.read(length)
            if len(body) < length:
                return
            offset += 9 + length
            try:
                records = _parse_record(opcode, body)
            except Exception as e:  # corrupt record: everything before it is still good
                log.warning(
                    "%s: unreadable record (opcode %d) at offset %d: %s; stopping",
                    path,
                    opcode,
                    offset - 9 - length,
                    e,
                )
                return
            for rec in records:
                if isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Message):
                    ch = channels.get(rec.channel_id)
                    if ch is None:
                        continue
                    try:
                        msg = json.loads(rec.data)
                    except ValueError:
                        log.warning(
                            "%s: message on %s at %d is not JSON; skipped", path, ch.topic, rec.log_time
                        )
                        continue
                    yield ch.topic, rec.log_time, msg
            if opcode == Opcode.FOOTER:
                return


_RECORD_HEAD = struct.Struct("<BQ")


def _parse_record(opcode: int, body: bytes) -> list[Any]:
    stream = ReadDataStream(io.BytesIO(body))
    if opcode == Opcode.CHANNEL:
        return [Channel.read(stream)]
    if opcode == Opcode.MESSAGE:
        return [Message.read(stream, len(body))]
    if opcode == Opcode.CHUNK:
        out: list[Any] = []
        for rec in breakup_chunk(Chunk.read(stream), validate_crc=True):
            out.append(rec)
        return out
    return []  # header, schema, indexes, statistics, metadata: not needed for the messages


def repair(src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> int:
    """Write every message :func:`read_messages` finds in ``src`` (a file cut by a kill: no
    summary, no footer) to a new, finished MCAP file ``dst`` (never overwritten), with the
    index and footer the standard seeking readers need. Returns the number of messages.

    Runs on the calling thread (``flightd log repair``), never in the daemon."""
    n = 0
    with open(dst, "xb") as out:
        w = Writer(out, compression=CompressionType.ZSTD)
        w.start(profile="", library="flightd log repair")
        channels: dict[str, int] = {}
        seq: dict[str, int] = {}
        for topic, t_ns, msg in read_messages(src):
            cid = channels.get(topic)
            if cid is None:
                schema = TOPIC_SCHEMAS.get(topic, _GENERIC_SCHEMA)
                sid = w.register_schema(
                    name=schema["title"] if topic in TOPIC_SCHEMAS else f"flightd.Generic{topic}",
                    encoding="jsonschema",
                    data=json.dumps(schema).encode(),
                )
                cid = w.register_channel(topic=topic, message_encoding="json", schema_id=sid)
                channels[topic] = cid
                seq[topic] = 0
            seq[topic] += 1
            w.add_message(
                channel_id=cid, log_time=t_ns, data=encode_json(msg), publish_time=t_ns, sequence=seq[topic]
            )
            n += 1
        w.add_metadata("flightlog_repair", {"source": os.path.basename(os.fspath(src)), "messages": str(n)})
        w.finish()
        out.flush()
        os.fsync(out.fileno())
    return n
