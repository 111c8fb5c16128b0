"""Framing: the only module that knows protobuf's byte layout and the socket session's frames.

PushChunk, PullChunk and SessionResponse carry a data chunk's bytes in field 2. On the wire
such a chunk is the tag 0x12, a varint length and the bytes, so building and parsing a
protobuf message per chunk (three copies of every byte) is avoidable: these functions write
and read that form directly and stay wire-compatible with any protobuf implementation.
Anything else (headers, or a peer's unusual but valid encoding) goes through protobuf.

A socket session (JoinResponse.session_socket, session_port in the .proto) sends the same
messages, each behind a 4-byte little-endian length (FRAME).
"""

from __future__ import annotations

import struct
from typing import Any, Callable, Iterable

from rlps.v1 import parameter_server_pb2 as pb

#: The tag of a chunk's `data` field (field 2, length-delimited).
DATA_TAG = b"\x12"
#: The most bytes before a data chunk's payload: the tag and a varint of up to 10 bytes.
DATA_HEAD_MAX = 11
#: A socket session's frame length prefix.
FRAME = struct.Struct("<I")


def varint(n: int) -> bytes:
    """n as a protobuf varint (little-endian base-128)."""
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


class Encoded:
    """A message already serialized (e.g. once per released version for every puller):
    encode_chunk sends its bytes as they are."""

    __slots__ = ("data", "framed")

    def __init__(self, data: bytes):
        self.data = data
        #: The same bytes framed for a socket session, built by the first session that writes
        #: them: every worker of a released version gets the same answer, framed once.
        self.framed: bytes | None = None


def data_header(n: int) -> bytes:
    """The bytes before a data chunk's payload of n bytes: the tag and the length."""
    return DATA_TAG + varint(n)


def data_length(head) -> tuple[int, int] | None:
    """(payload length, header size) when `head` starts a data chunk; None otherwise."""
    if head[:1] != DATA_TAG:
        return None
    n, shift, pos = 0, 0, 1
    while pos < len(head) and pos < DATA_HEAD_MAX:
        b = head[pos]
        pos += 1
        n |= (b & 0x7F) << shift
        shift += 7
        if not b & 0x80:
            return n, pos
    return None


def may_start_data(head) -> bool:
    """Whether a frame's first bytes, fewer than DATA_HEAD_MAX, may still begin a data chunk."""
    return head[:1] in (b"", DATA_TAG)


def encode_chunk(item: Any) -> bytes:
    """Serializer for a stream of chunk messages: raw bytes/memoryview -> a data chunk."""
    if isinstance(item, Encoded):
        return item.data
    if isinstance(item, (bytes, bytearray, memoryview)):
        return b"".join((data_header(len(item)), item))
    return item.SerializeToString()


def chunk_decoder(message_cls: Any) -> Callable[[bytes], Any]:
    """Deserializer: a plain data chunk -> memoryview of its bytes (no copy); else the message."""
    def decode(data: bytes):
        head = data_length(data[:DATA_HEAD_MAX])
        if head is not None and head[0] + head[1] == len(data):
            return memoryview(data)[head[1]:]
        return message_cls.FromString(data)

    return decode


def chunk_data(item: Any) -> memoryview | None:
    """The bytes of a decoded chunk (fast or protobuf form), or None for a header."""
    if isinstance(item, memoryview):
        return item
    if item.WhichOneof("payload") == "data":
        return memoryview(item.data)
    return None


# ---------------------------------------------------------------- socket session frames
def frame(data: bytes) -> bytes:
    return FRAME.pack(len(data)) + data


def data_prefix(n: int) -> bytes:
    """A frame's length prefix and a data chunk's header, for a payload of n bytes sent after it."""
    head = data_header(n)
    return FRAME.pack(len(head) + n) + head


def frame_parts(messages: Iterable[Any]) -> list:
    """The frames of `messages` as buffers for sendmsg: a data chunk's payload is not copied."""
    parts: list = []
    for m in messages:
        if isinstance(m, (bytes, bytearray, memoryview)):
            view = memoryview(m).cast("B")
            parts += (data_prefix(len(view)), view)
        else:
            parts.append(frame(encode_chunk(m)))
    return parts


#: The tags of PushHeader.data and of the SessionRequest fields a push travels in (length-delimited).
_HEADER_DATA_TAG = varint(pb.PushHeader.DESCRIPTOR.fields_by_name["data"].number << 3 | 2)
_FIELD_TAGS = {f: varint(pb.SessionRequest.DESCRIPTOR.fields_by_name[f].number << 3 | 2) for f in ("push", "exchange")}


def with_data(field: str, header: pb.PushHeader, views: list) -> list:
    """The frame of SessionRequest{field: header} with header.data set to the concatenated
    `views`, as buffers for sendmsg: protobuf serializes the header, and its data field
    follows as a tag, a length and the views themselves. Parsers accept a message's fields
    in any order, so this is the message protobuf would write (tests/test_session.py checks
    that it parses to the same), minus three copies of the payload (the join, the
    SessionRequest's copy of the header, its serialization)."""
    n = sum(len(v) for v in views)
    head = header.SerializeToString()
    data = _HEADER_DATA_TAG + varint(n)
    body = len(head) + len(data) + n
    outer = _FIELD_TAGS[field] + varint(body)
    return [FRAME.pack(len(outer) + body) + outer + head + data, *views]
