"""A third-party Foxglove WebSocket client, for the tests and the ``foxglove`` benchmark.

It speaks the protocol itself over the ``websockets`` package (subprotocol ``foxglove.sdk.v1``) and
decodes what it receives with independent libraries only: protobuf channels with Google's
``protobuf`` from the FileDescriptorSet the server advertises, JSON channels with ``json`` checked by
``jsonschema`` against the advertised schema. Nothing of ours (``sim.bus.messages``, ``foxglove-sdk``)
is used on this side, so a test that passes proves the wire, not our encoder read by our decoder.

Protocol facts used (Foxglove ws-protocol spec): text frames are JSON ``{"op": ...}`` (``serverInfo``,
``advertise``, ``unadvertise``, ``subscribe``, client ``advertise``); a server binary frame of opcode
0x01 is ``u8 op, u32 subscription id, u64 log time (ns), payload``; a client's binary frame of
opcode 0x01 is ``u8 op, u32 client channel id, payload``.
"""

from __future__ import annotations

import asyncio
import base64
import json
import struct
import time
from dataclasses import dataclass, field
from typing import Any

SUBPROTOCOL = "foxglove.sdk.v1"


@dataclass
class Received:
    topic: str
    log_time_ns: int
    recv_time_ns: int
    data: bytes


@dataclass
class FoxgloveClient:
    """One connection; ``channels`` maps channel id -> the advertised channel (JSON as sent)."""

    ws: Any
    server_info: dict
    channels: dict[int, dict] = field(default_factory=dict)
    subscriptions: dict[int, int] = field(default_factory=dict)     # subscription id -> channel id
    _decoders: dict[int, Any] = field(default_factory=dict)
    _validators: dict[int, Any] = field(default_factory=dict)
    _next_client_channel: int = 1

    @classmethod
    async def connect(cls, url: str, timeout: float = 10.0) -> "FoxgloveClient":
        import websockets

        ws = await websockets.connect(url, subprotocols=[SUBPROTOCOL], max_size=None, open_timeout=timeout)
        info = json.loads(await asyncio.wait_for(ws.recv(), timeout))
        assert info.get("op") == "serverInfo", info
        client = cls(ws, info)
        return client

    async def wait_for_channels(self, topics: set[str], timeout: float = 10.0) -> None:
        """Read advertisements until every topic in ``topics`` is advertised."""
        t_end = time.monotonic() + timeout
        while not topics <= {c["topic"] for c in self.channels.values()}:
            left = t_end - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"not advertised: {sorted(topics - {c['topic'] for c in self.channels.values()})}")
            self._handle(await asyncio.wait_for(self.ws.recv(), left))

    def _handle(self, m: Any) -> Received | None:
        if isinstance(m, bytes):
            if m[0] != 0x01:
                return None
            sub, log_time = struct.unpack_from("<IQ", m, 1)
            cid = self.subscriptions.get(sub)
            if cid is None:
                return None
            return Received(self.channels[cid]["topic"], log_time, time.time_ns(), m[13:])
        d = json.loads(m)
        if d.get("op") == "advertise":
            for c in d["channels"]:
                self.channels[c["id"]] = c
        elif d.get("op") == "unadvertise":
            for cid in d["channelIds"]:
                self.channels.pop(cid, None)
        return None

    async def subscribe(self, topics: set[str] | None = None) -> None:
        subs = []
        for cid, c in self.channels.items():
            if topics is None or c["topic"] in topics:
                sid = len(self.subscriptions)
                self.subscriptions[sid] = cid
                subs.append({"id": sid, "channelId": cid})
        await self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    async def receive(self, seconds: float) -> list[Received]:
        """Everything that arrives on the subscriptions within ``seconds``."""
        out: list[Received] = []
        t_end = time.monotonic() + seconds
        while (left := t_end - time.monotonic()) > 0:
            try:
                m = await asyncio.wait_for(self.ws.recv(), left)
            except asyncio.TimeoutError:
                break
            r = self._handle(m)
            if r is not None:
                out.append(r)
        return out

    async def advertise(self, topic: str, encoding: str = "json", schema_name: str = "geometry_msgs/msg/Twist") -> int:
        cid = self._next_client_channel
        self._next_client_channel += 1
        await self.ws.send(json.dumps({"op": "advertise", "channels": [
            {"id": cid, "topic": topic, "encoding": encoding, "schemaName": schema_name}]}))
        return cid

    async def publish(self, client_channel: int, payload: bytes) -> None:
        await self.ws.send(b"\x01" + struct.pack("<I", client_channel) + payload)

    async def close(self) -> None:
        await self.ws.close()

    # ------------------------------------------------------------ decoding (independent libraries)
    def channel_of(self, topic: str) -> dict:
        for c in self.channels.values():
            if c["topic"] == topic:
                return c
        raise KeyError(topic)

    def decode(self, r: Received) -> Any:
        """A protobuf message object or a JSON value, checked against the advertised schema."""
        c = self.channel_of(r.topic)
        if c["encoding"] == "protobuf":
            cls = self._decoders.get(c["id"])
            if cls is None:
                cls = self._decoders[c["id"]] = _protobuf_class(c["schema"], c["schemaName"])
            msg = cls()
            msg.ParseFromString(r.data)
            return msg
        if c["encoding"] == "json":
            value = json.loads(r.data)
            v = self._validators.get(c["id"])
            if v is None and c.get("schemaEncoding") == "jsonschema" and c.get("schema"):
                import jsonschema

                schema = json.loads(c["schema"])
                cls = jsonschema.validators.validator_for(schema, default=jsonschema.Draft202012Validator)
                v = self._validators[c["id"]] = cls(schema)
            if v is not None:
                v.validate(value)
            return value
        raise ValueError(f"{r.topic}: encoding {c['encoding']} not decoded here")


def _protobuf_class(schema_b64: str, name: str):
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(schema_b64))
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))


def twist(x: float = 0.0, y: float = 0.0, z: float = 0.0) -> bytes:
    """What Foxglove's Teleop panel publishes (geometry_msgs/Twist as JSON)."""
    return json.dumps({"linear": {"x": x, "y": y, "z": z}, "angular": {"x": 0.0, "y": 0.0, "z": 0.0}}).encode()
