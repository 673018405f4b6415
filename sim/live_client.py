"""A small Foxglove WebSocket client for the live view.

The protocol is Foxglove's WebSocket protocol; foxglove-sdk servers negotiate it under the name
``foxglove.sdk.v1`` and refuse the older name ``foxglove.websocket.v1`` (HTTP 400), which older
servers use for the same messages. The client offers both and speaks whichever is chosen.

Threads: asyncio, on the caller's event loop. Used by the tests, ``benchmarks/bench_live.py`` and
``sim/live_render.py``; the simulator itself never imports it. Needs the ``test`` extra
(``websockets``, ``protobuf``).

It reads the server's ``advertise`` messages, subscribes to channels by topic, and decodes each
message with the schema the server advertised for its channel: ``protobuf`` channels with the
advertised FileDescriptorSet (into a dict, protobuf field names, ``MessageToDict`` conventions:
64-bit integers as strings, default values omitted), ``json`` channels as JSON.
"""

from __future__ import annotations

import base64
import json
import struct
from dataclasses import dataclass, field
from typing import Any

#: the protocol's names, newest first
SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")
#: first byte of a binary server message carrying a channel's message
_OP_MESSAGE_DATA = 0x01


@dataclass
class ChannelInfo:
    """One advertised channel: ``id``, ``topic``, ``encoding`` ("protobuf" / "json"),
    ``schema_name``, ``schema`` (text as sent), ``schema_encoding``."""

    id: int
    topic: str
    encoding: str
    schema_name: str
    schema: str
    schema_encoding: str
    _decode: Any = field(default=None, repr=False)

    def decoder(self):
        """A function ``bytes -> dict`` for this channel's messages."""
        if self._decode is None:
            if self.encoding == "json":
                self._decode = lambda b: json.loads(bytes(b).decode("utf-8"))
            elif self.encoding == "protobuf":
                cls = _protobuf_class(self.schema_name, self.schema)
                from google.protobuf.json_format import MessageToDict

                self._decode = lambda b: MessageToDict(
                    cls.FromString(bytes(b)), preserving_proto_field_name=True
                )
            else:
                raise ValueError(f"{self.topic}: no decoder for encoding {self.encoding!r}")
        return self._decode


def _protobuf_class(schema_name: str, schema_b64: str):
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(schema_b64))
    pool = descriptor_pool.DescriptorPool()
    for fd in fds.file:
        pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))


class LiveClient:
    """``async with LiveClient(url) as c``: connected, with :attr:`channels` (topic -> info) filled
    from the first ``advertise``. :meth:`subscribe` then :meth:`messages` yields
    ``(topic, log_time_ns, payload_bytes)``; :meth:`decode` turns a payload into a dict."""

    def __init__(self, url: str, open_timeout_s: float = 10.0):
        self.url = url
        self.open_timeout_s = open_timeout_s
        self.channels: dict[str, ChannelInfo] = {}
        self.by_id: dict[int, ChannelInfo] = {}
        self.server_info: dict = {}
        self._subs: dict[int, ChannelInfo] = {}
        self._next_sub = 1
        self.ws = None

    async def __aenter__(self) -> LiveClient:
        import asyncio

        from websockets.asyncio.client import connect

        self.ws = await connect(
            self.url, subprotocols=list(SUBPROTOCOLS), open_timeout=self.open_timeout_s, max_size=None
        )
        if self.ws.subprotocol not in SUBPROTOCOLS:
            await self.ws.close()
            raise RuntimeError(f"server chose subprotocol {self.ws.subprotocol!r}, not one of {SUBPROTOCOLS}")

        async def first_advertise():
            while not self.channels:
                self._control(await self.ws.recv())

        await asyncio.wait_for(first_advertise(), self.open_timeout_s)
        return self

    async def __aexit__(self, *exc) -> None:
        await self.ws.close()

    def _control(self, msg) -> None:
        if isinstance(msg, bytes):
            return
        obj = json.loads(msg)
        op = obj.get("op")
        if op == "serverInfo":
            self.server_info = obj
        elif op == "advertise":
            for ch in obj["channels"]:
                info = ChannelInfo(
                    int(ch["id"]),
                    ch["topic"],
                    ch["encoding"],
                    ch.get("schemaName", ""),
                    ch.get("schema", ""),
                    ch.get("schemaEncoding", ""),
                )
                self.channels[info.topic] = info
                self.by_id[info.id] = info
        elif op == "unadvertise":
            for cid in obj.get("channelIds", []):
                info = self.by_id.pop(cid, None)
                if info is not None:
                    self.channels.pop(info.topic, None)

    async def subscribe(self, topics) -> None:
        """Subscribe to every advertised topic in ``topics``; KeyError names one not advertised."""
        subs = []
        for t in topics:
            info = self.channels[t]
            sid = self._next_sub
            self._next_sub += 1
            self._subs[sid] = info
            subs.append({"id": sid, "channelId": info.id})
        await self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    async def messages(self):
        """Yield ``(topic, log_time_ns, payload)`` of subscribed channels, for ever."""
        while True:
            msg = await self.ws.recv()
            if isinstance(msg, str):
                self._control(msg)
                continue
            if len(msg) < 13 or msg[0] != _OP_MESSAGE_DATA:
                continue
            sid, log_ns = struct.unpack_from("<IQ", msg, 1)
            info = self._subs.get(sid)
            if info is not None:
                yield info.topic, log_ns, memoryview(msg)[13:]

    def decode(self, topic: str, payload) -> dict:
        return self.channels[topic].decoder()(payload)


def entity_positions(scene: dict) -> dict[str, list[tuple[float, float, float]]]:
    """``{entity id: [primitive position (x, y, z), ...]}`` of a decoded SceneUpdate dict (poses of
    its arrows, cubes, spheres and cylinders, in the entity's frame)."""
    out: dict[str, list[tuple[float, float, float]]] = {}
    for e in scene.get("entities", []):
        pts = []
        for kind in ("arrows", "cubes", "spheres", "cylinders"):
            for prim in e.get(kind, []):
                pos = prim.get("pose", {}).get("position", {})
                pts.append((float(pos.get("x", 0.0)), float(pos.get("y", 0.0)), float(pos.get("z", 0.0))))
        out[e.get("id", "")] = pts
    return out


def translation(tf: dict) -> tuple[float, float, float]:
    """(x, y, z) of a decoded FrameTransform dict (protobuf leaves zeros out)."""
    t = tf.get("translation", {})
    return float(t.get("x", 0.0)), float(t.get("y", 0.0)), float(t.get("z", 0.0))
