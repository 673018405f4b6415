"""The flight log's own MCAP writer: the file it writes holds what the mcap library's Writer
writes of the same records (schemas, channels, messages byte for byte with their log and
publish times and sequences, metadata, statistics), and its indexes and checksums are right."""

from __future__ import annotations

import io
import json
import math
import struct
import time
import zlib

import numpy as np
import pytest
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import NonSeekingReader, make_reader
from mcap.records import Chunk, Footer, Message, MessageIndex
from mcap.writer import CompressionType, Writer

from flightd.io.flightlog import (
    TOPICS,
    FlightLog,
    _default,
    _finite,
    encode_json,
    read_messages,
    schema_for,
)


def _records(t0: int) -> list[tuple[str, int, dict]]:
    """A mix of topics, times out of order now and then (as threads queue them)."""
    out = []
    for i in range(600):
        t = t0 + i * 5_000_000 - (3_000_000 if i % 7 == 3 else 0)
        out.append(("/setpoint", t, {"i": i, "thrust_norm": 0.5 + i * 1e-4}))
        if i % 4 == 0:
            out.append(("/mocap/target", t, {"stamp_s": i * 0.01, "position_m": [1.0, 2.0, 0.0]}))
        if i % 50 == 0:
            out.append(("/timing", t, {"k": "x" * 200, "i": i}))
        if i == 300:
            out.append(("/custom/late", t, {"first": True}))  # a channel made while chunks exist
    return out


def _encode_values(values: tuple) -> bytes:
    return encode_json({"i": values[0], "thrust_norm": values[1]})


def _write_ours(path, records, **kw) -> FlightLog:
    with FlightLog(path, metadata={"vehicle_id": "2"}, **kw) as fl:
        for topic, t, msg in records:
            if topic == "/setpoint":  # queued as values, encoded on the writer thread
                assert fl.log_values(topic, t, _encode_values, (msg["i"], msg["thrust_norm"]))
            else:
                assert fl.log(topic, t, msg)
    return fl


def _write_reference(path, records, written: int) -> None:
    """The same file through mcap.writer.Writer."""
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=64 * 1024, compression=CompressionType.ZSTD)
        w.start(profile="", library="flightd")
        w.add_metadata("flight", {"vehicle_id": "2"})
        channels, seq = {}, {}

        def channel(topic):
            if topic not in channels:
                name, data = schema_for(topic)
                sid = w.register_schema(name=name, encoding="jsonschema", data=data)
                channels[topic] = w.register_channel(topic=topic, message_encoding="json", schema_id=sid)
                seq[topic] = 0
            return channels[topic]

        for topic in TOPICS:
            channel(topic)
        for topic, t, msg in records:
            cid = channel(topic)
            w.add_message(
                channel_id=cid, log_time=t, data=encode_json(msg), publish_time=t, sequence=seq[topic]
            )
            seq[topic] += 1
        w.add_metadata("flightlog", {"written": str(written), "dropped": "0", "encode_errors": "0"})
        w.finish()


def _content(path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        s = reader.get_summary()
        schemas = {i: (x.name, x.encoding, x.data) for i, x in s.schemas.items()}
        channels = {i: (c.topic, c.message_encoding, c.schema_id, c.metadata) for i, c in s.channels.items()}
        st = s.statistics
        stats = (
            st.message_count,
            st.schema_count,
            st.channel_count,
            st.metadata_count,
            st.attachment_count,
            st.message_start_time,
            st.message_end_time,
            dict(st.channel_message_counts),
        )
        msgs = [
            (ch.topic, m.sequence, m.log_time, m.publish_time, m.data) for _, ch, m in reader.iter_messages()
        ]
        in_time_order = [(ch.topic, m.log_time) for _, ch, m in reader.iter_messages(log_time_order=True)]
        meta = [(m.name, m.metadata) for m in reader.iter_metadata()]
        header = reader.get_header()
    return schemas, channels, stats, msgs, in_time_order, meta, (header.profile, header.library)


def test_the_file_holds_what_the_mcap_writer_writes(tmp_path):
    records = _records(time.time_ns())
    ours = tmp_path / "ours.mcap"
    fl = _write_ours(ours, records)
    assert fl.written == len(records) and fl.encode_errors == 0
    ref = tmp_path / "ref.mcap"
    _write_reference(ref, records, fl.written)
    got, want = _content(ours), _content(ref)
    for name, a, b in zip(
        ("schemas", "channels", "statistics", "messages", "time order", "metadata", "header"),
        got,
        want,
        strict=True,
    ):
        assert a == b, name
    # the stream readers agree too: the library's (checking every CRC) and ours
    with open(ours, "rb") as f:
        streamed = [
            (ch.topic, m.log_time, m.data)
            for _, ch, m in NonSeekingReader(f, validate_crcs=True).iter_messages()
        ]
    assert streamed == [(t, lt, d) for t, _, lt, _, d in want[3]]
    assert [(t, lt) for t, lt, _ in read_messages(ours)] == [(t, lt) for t, lt, _ in streamed]


def _record_at(data: bytes, offset: int) -> tuple[int, bytes]:
    opcode, length = struct.unpack_from("<BQ", data, offset)
    return opcode, data[offset + 9 : offset + 9 + length]


def test_indexes_and_checksums_point_at_the_records(tmp_path):
    """Every chunk index points at its chunk and message indexes; every message index entry at
    a message of its channel with its log time; the footer's summary CRC is right. Small chunks:
    one batch fills several, and each is closed as it fills."""
    path = tmp_path / "f.mcap"
    records = _records(time.time_ns())
    fl = _write_ours(path, records, chunk_size=2048, flush_period_s=30.0)
    data = path.read_bytes()
    with open(path, "rb") as f:
        s = make_reader(f).get_summary()
    assert s.statistics.chunk_count == len(s.chunk_indexes) > 10
    seen = 0
    for ci in s.chunk_indexes:
        opcode, body = _record_at(data, ci.chunk_start_offset)
        assert opcode == Opcode.CHUNK and ci.chunk_length == 9 + len(body)
        chunk = Chunk.read(ReadDataStream(io.BytesIO(body)))
        raw = zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=chunk.uncompressed_size)
        assert len(raw) == chunk.uncompressed_size == ci.uncompressed_size
        assert zlib.crc32(raw) == chunk.uncompressed_crc
        assert len(raw) <= 2048 + 9 + 22 + 300  # closed once it passed the chunk size
        assert (chunk.message_start_time, chunk.message_end_time) == (
            ci.message_start_time,
            ci.message_end_time,
        )
        times = []
        for cid, at in ci.message_index_offsets.items():
            opcode, body = _record_at(data, at)
            assert opcode == Opcode.MESSAGE_INDEX
            mi = MessageIndex.read(ReadDataStream(io.BytesIO(body)))
            assert mi.channel_id == cid and mi.records
            for t, off in mi.records:
                opcode, mbody = _record_at(raw, off)
                assert opcode == Opcode.MESSAGE
                m = Message.read(ReadDataStream(io.BytesIO(mbody)), len(mbody))
                assert (m.channel_id, m.log_time, m.publish_time) == (cid, t, t)
                times.append(t)
                seen += 1
        assert min(times) == ci.message_start_time and max(times) == ci.message_end_time
    assert seen == fl.written == len(records)
    # the footer: summary start, summary offsets, and the CRC over the summary and the footer's head
    footer_at = len(data) - 8 - 9 - 20
    opcode, body = _record_at(data, footer_at)
    assert opcode == Opcode.FOOTER
    footer = Footer.read(ReadDataStream(io.BytesIO(body)))
    crc = zlib.crc32(data[footer.summary_start : footer_at + 9 + 16])
    assert crc == footer.summary_crc


def test_encode_json_writes_what_the_json_encoder_writes():
    """The encoder built once gives the bytes ``json`` gives with the flight log's arguments;
    a record that contains itself is refused with ValueError, as are non-JSON values (TypeError)."""
    reference = json.JSONEncoder(separators=(",", ":"), default=_default, allow_nan=False)
    records = [
        {"a": 1, "b": 2.5, "c": None, "d": True, "e": 'x\u00e9\n"', "f": [1, [2.0, {"g": ()}]]},
        {"n": np.int64(7), "f": np.float32(0.1), "v": np.array([1.0, 2.0]), "s": frozenset({3})},
        {"t": (1.0, 2.0, 3.0), "ids": [4, 5], "deep": {"x": {"y": {"z": 1e-300}}}},
        {"nan": math.nan, "inf": [-math.inf, 1.0], "arr": np.array([math.nan, 1.0])},
        {},
    ]
    for rec in records:
        try:
            want = reference.encode(rec).encode()
        except ValueError:
            want = reference.encode(_finite(rec)).encode()
        assert encode_json(rec) == want
    looped: dict = {"a": 1}
    looped["self"] = looped
    with pytest.raises(ValueError):
        encode_json(looped)
    with pytest.raises(TypeError):
        encode_json({"x": object()})
    assert encode_json({"still": "fine"}) == b'{"still":"fine"}'
