"""A minimal Foxglove WebSocket protocol client (``foxglove.websocket.v1``) for the tests.

Written from the protocol's specification (github.com/foxglove/ws-protocol, docs/spec.md) and
RFC 6455, on asyncio streams only:

- the HTTP upgrade offering the subprotocols :data:`SUBPROTOCOLS`: the protocol's original
  name ``foxglove.websocket.v1`` and ``foxglove.sdk.v1``, the name the foxglove-sdk server
  (0.30) and foxglove_bridge 3.x accept for the same protocol (they refuse a handshake that
  offers only the old name with "400 Missing expected sec-websocket-protocol header"); the
  accept key is checked, and the server must select one of them;
- frames: client frames masked, fragmented messages reassembled, pings answered, close;
- JSON ops ``serverInfo`` and ``advertise`` read, ``subscribe`` sent for every channel;
- binary op 0x01 (message data: uint32 subscription id, uint64 receive time, payload) decoded:
  ``json`` channels with ``json.loads``, ``protobuf`` channels with :class:`ProtobufDecoder`,
  driven by the ``FileDescriptorSet`` the server advertised (no protobuf package needed).
"""

from __future__ import annotations

import asyncio
import base64
import hashlib
import json
import os
import struct
from dataclasses import dataclass, field
from typing import Any

SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")
_GUID = "258EAFA5-E914-47DA-95CA-C5AB0DC85B11"


# -- protobuf wire format --------------------------------------------------------------------


def _varint(data: bytes, pos: int) -> tuple[int, int]:
    result = shift = 0
    while True:
        byte = data[pos]
        pos += 1
        result |= (byte & 0x7F) << shift
        if not byte & 0x80:
            return result, pos
        shift += 7


def wire_fields(data: bytes) -> list[tuple[int, int, Any]]:
    """``[(field number, wire type, raw value)]`` of one protobuf message."""
    out = []
    pos = 0
    while pos < len(data):
        key, pos = _varint(data, pos)
        number, wire = key >> 3, key & 7
        if wire == 0:
            value, pos = _varint(data, pos)
        elif wire == 1:
            value = data[pos:pos + 8]
            pos += 8
        elif wire == 2:
            length, pos = _varint(data, pos)
            value = data[pos:pos + length]
            pos += length
        elif wire == 5:
            value = data[pos:pos + 4]
            pos += 4
        else:
            raise ValueError(f"unsupported wire type {wire}")
        out.append((number, wire, value))
    return out


# FieldDescriptorProto.type values used by the foxglove schemas
_DOUBLE, _FLOAT, _INT64, _UINT64, _INT32, _FIXED64, _FIXED32, _BOOL, _STRING = (
    1, 2, 3, 4, 5, 6, 7, 8, 9)
_MESSAGE, _BYTES, _UINT32, _ENUM = 11, 12, 13, 14


@dataclass
class _Field:
    name: str
    number: int
    type: int
    type_name: str
    repeated: bool


class ProtobufDecoder:
    """Decodes messages of the types in a serialised ``FileDescriptorSet`` into dicts."""

    def __init__(self, descriptor_set: bytes):
        self.messages: dict[str, dict[int, _Field]] = {}
        for number, _wire, file_bytes in wire_fields(descriptor_set):
            if number != 1:  # FileDescriptorSet.file
                continue
            package = ""
            for fnum, _w, value in wire_fields(file_bytes):
                if fnum == 2:  # FileDescriptorProto.package
                    package = value.decode()
            for fnum, _w, value in wire_fields(file_bytes):
                if fnum == 4:  # FileDescriptorProto.message_type
                    self._add_message(package, value)

    def _add_message(self, scope: str, data: bytes) -> None:
        name = ""
        fields: dict[int, _Field] = {}
        nested = []
        for number, _wire, value in wire_fields(data):
            if number == 1:
                name = value.decode()
            elif number == 2:  # DescriptorProto.field
                info = {"name": "", "number": 0, "label": 1, "type": 0, "type_name": ""}
                for fnum, _w, fval in wire_fields(value):
                    key = {1: "name", 3: "number", 4: "label", 5: "type", 6: "type_name"}.get(
                        fnum)
                    if key in ("name", "type_name"):
                        info[key] = fval.decode()
                    elif key:
                        info[key] = fval
                fields[info["number"]] = _Field(info["name"], info["number"], info["type"],
                                                info["type_name"].lstrip("."),
                                                info["label"] == 3)
            elif number == 3:  # nested_type
                nested.append(value)
        full = f"{scope}.{name}" if scope else name
        self.messages[full] = fields
        for item in nested:
            self._add_message(full, item)

    def decode(self, type_name: str, data: bytes) -> dict[str, Any]:
        fields = self.messages[type_name]
        out: dict[str, Any] = {}
        for number, wire, raw in wire_fields(data):
            spec = fields.get(number)
            if spec is None:
                continue
            values = self._values(spec, wire, raw)
            if spec.repeated:
                out.setdefault(spec.name, []).extend(values)
            else:
                out[spec.name] = values[-1]
        return out

    def _values(self, spec: _Field, wire: int, raw: Any) -> list[Any]:
        if spec.type == _MESSAGE:
            return [self.decode(spec.type_name, raw)]
        if spec.type == _STRING:
            return [raw.decode()]
        if spec.type == _BYTES:
            return [bytes(raw)]
        if wire == 2:  # packed scalars
            items, pos = [], 0
            size = {_DOUBLE: 8, _FIXED64: 8, _FLOAT: 4, _FIXED32: 4}.get(spec.type)
            while pos < len(raw):
                if size:
                    items.append(self._scalar(spec.type, raw[pos:pos + size]))
                    pos += size
                else:
                    value, pos = _varint(raw, pos)
                    items.append(self._scalar(spec.type, value))
            return items
        return [self._scalar(spec.type, raw)]

    @staticmethod
    def _scalar(kind: int, raw: Any) -> Any:
        if kind == _DOUBLE:
            return struct.unpack("<d", raw)[0]
        if kind == _FLOAT:
            return struct.unpack("<f", raw)[0]
        if kind == _FIXED64:
            return struct.unpack("<Q", raw)[0]
        if kind == _FIXED32:
            return struct.unpack("<I", raw)[0]
        if kind == _BOOL:
            return bool(raw)
        return int(raw)


# -- WebSocket -------------------------------------------------------------------------------


class ProtocolError(RuntimeError):
    pass


@dataclass
class Session:
    """What the client saw: server info, advertised channels, decoded messages per topic."""

    subprotocol: str | None = None
    server_info: dict[str, Any] | None = None
    channels: dict[int, dict[str, Any]] = field(default_factory=dict)
    messages: dict[str, list[Any]] = field(default_factory=dict)
    receive_times: dict[str, list[int]] = field(default_factory=dict)
    errors: list[str] = field(default_factory=list)


class FoxgloveClient:
    def __init__(self, host: str, port: int):
        self.host, self.port = host, port
        self.reader: asyncio.StreamReader | None = None
        self.writer: asyncio.StreamWriter | None = None
        self.session = Session()
        self._subscriptions: dict[int, int] = {}  # subscription id -> channel id
        self._decoders: dict[int, Any] = {}
        self.subprotocol: str | None = None
        self.on_subscribed = None

    async def connect(self, timeout: float = 10.0) -> None:
        self.reader, self.writer = await asyncio.wait_for(
            asyncio.open_connection(self.host, self.port), timeout)
        key = base64.b64encode(os.urandom(16)).decode()
        request = (f"GET / HTTP/1.1\r\nHost: {self.host}:{self.port}\r\nUpgrade: websocket\r\n"
                   f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
                   f"Sec-WebSocket-Version: 13\r\n"
                   f"Sec-WebSocket-Protocol: {', '.join(SUBPROTOCOLS)}\r\n\r\n")
        self.writer.write(request.encode())
        await self.writer.drain()
        head = await asyncio.wait_for(self.reader.readuntil(b"\r\n\r\n"), timeout)
        lines = head.decode("latin-1").split("\r\n")
        if " 101 " not in lines[0] + " ":
            raise ProtocolError(f"no upgrade: {lines[0]}")
        headers = {k.strip().lower(): v.strip() for k, _, v in
                   (line.partition(":") for line in lines[1:] if line)}
        accept = base64.b64encode(hashlib.sha1((key + _GUID).encode()).digest()).decode()
        if headers.get("sec-websocket-accept") != accept:
            raise ProtocolError("bad Sec-WebSocket-Accept")
        self.subprotocol = headers.get("sec-websocket-protocol")
        if self.subprotocol not in SUBPROTOCOLS:
            raise ProtocolError(f"server chose subprotocol {self.subprotocol!r}")

    async def _send_frame(self, opcode: int, payload: bytes) -> None:
        mask = os.urandom(4)
        head = bytearray([0x80 | opcode])
        n = len(payload)
        if n < 126:
            head.append(0x80 | n)
        elif n < 1 << 16:
            head += bytes([0x80 | 126]) + struct.pack(">H", n)
        else:
            head += bytes([0x80 | 127]) + struct.pack(">Q", n)
        masked = bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
        self.writer.write(bytes(head) + mask + masked)
        await self.writer.drain()

    async def send_json(self, data: dict[str, Any]) -> None:
        await self._send_frame(0x1, json.dumps(data).encode())

    async def _read_frame(self) -> tuple[bool, int, bytes]:
        b0, b1 = await self.reader.readexactly(2)
        fin, opcode = bool(b0 & 0x80), b0 & 0x0F
        n = b1 & 0x7F
        if n == 126:
            n = struct.unpack(">H", await self.reader.readexactly(2))[0]
        elif n == 127:
            n = struct.unpack(">Q", await self.reader.readexactly(8))[0]
        mask = await self.reader.readexactly(4) if b1 & 0x80 else None
        payload = await self.reader.readexactly(n)
        if mask:
            payload = bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
        return fin, opcode, payload

    async def read_message(self) -> tuple[int, bytes] | None:
        """One whole message (opcode 1 text or 2 binary); None when the server closed."""
        opcode, parts = None, []
        while True:
            fin, op, payload = await self._read_frame()
            if op == 0x8:
                return None
            if op == 0x9:
                await self._send_frame(0xA, payload)
                continue
            if op == 0xA:
                continue
            if op in (0x1, 0x2):
                opcode, parts = op, [payload]
            elif op == 0x0:
                parts.append(payload)
            if fin and opcode is not None:
                return opcode, b"".join(parts)

    async def _subscribe_new(self, channels: list[dict[str, Any]]) -> None:
        subscriptions = []
        for channel in channels:
            self.session.channels[channel["id"]] = channel
            sub_id = len(self._subscriptions) + 1
            self._subscriptions[sub_id] = channel["id"]
            if channel["encoding"] == "protobuf":
                self._decoders[channel["id"]] = ProtobufDecoder(
                    base64.b64decode(channel["schema"]))
            subscriptions.append({"id": sub_id, "channelId": channel["id"]})
        if subscriptions:
            await self.send_json({"op": "subscribe", "subscriptions": subscriptions})
            if self.on_subscribed is not None:
                self.on_subscribed(self.session)

    def _decode(self, channel: dict[str, Any], payload: bytes) -> Any:
        if channel["encoding"] == "json":
            return json.loads(payload)
        if channel["encoding"] == "protobuf":
            return self._decoders[channel["id"]].decode(channel["schemaName"], payload)
        raise ProtocolError(f"no decoder for encoding {channel['encoding']}")

    async def run(self, duration: float, until=None) -> Session:
        """Subscribe to every channel advertised and collect messages for ``duration`` s, or
        until ``until()`` is true (checked at least every 0.2 s)."""
        loop = asyncio.get_running_loop()
        end = loop.time() + duration
        pending = None
        while True:
            remaining = end - loop.time()
            if remaining <= 0 or (until is not None and until()):
                break
            if pending is None:
                pending = asyncio.ensure_future(self.read_message())
            done, _ = await asyncio.wait({pending}, timeout=min(remaining, 0.2))
            if not done:
                continue
            item, pending = pending.result(), None
            if item is None:
                break
            opcode, payload = item
            if opcode == 0x1:
                data = json.loads(payload)
                if data.get("op") == "serverInfo":
                    self.session.server_info = data
                elif data.get("op") == "advertise":
                    await self._subscribe_new(data["channels"])
                elif data.get("op") == "status" and data.get("level", 0) >= 2:
                    self.session.errors.append(data.get("message", ""))
                continue
            if payload[:1] != b"\x01":
                continue  # time and other binary ops
            sub_id, receive_ns = struct.unpack_from("<IQ", payload, 1)
            channel = self.session.channels[self._subscriptions[sub_id]]
            topic = channel["topic"]
            self.session.messages.setdefault(topic, []).append(
                self._decode(channel, payload[13:]))
            self.session.receive_times.setdefault(topic, []).append(receive_ns)
        if pending is not None:
            pending.cancel()
        return self.session

    async def close(self) -> None:
        if self.writer is not None:
            try:
                await self._send_frame(0x8, struct.pack(">H", 1000))
            except (ConnectionError, RuntimeError):
                pass
            self.writer.close()


def collect(host: str, port: int, duration: float, until=None, on_subscribed=None) -> Session:
    """Connect, subscribe to everything, collect for ``duration`` s or until ``until()``
    (blocking). ``on_subscribed(session)`` is called once channels are subscribed."""

    async def main() -> Session:
        client = FoxgloveClient(host, port)
        await client.connect()
        client.session.subprotocol = client.subprotocol
        client.on_subscribed = on_subscribed
        try:
            return await client.run(duration, until)
        finally:
            await client.close()

    return asyncio.run(main())
