"""The one place that sets gRPC channel and server options, each with its reason.

Client and server import their options from here so that message limits,
keepalives and flow control cannot drift apart.
"""

from __future__ import annotations

from rlps.wire import CHUNK_LIMIT

#: Largest message either side accepts: one full data chunk plus room for a
#: header with thousands of tensor specs. Models of any size travel in chunks,
#: so the limit never has to grow with the model (field notes: raising it into
#: the GiB range is what Flower users end up doing).
MAX_MESSAGE_BYTES: int = CHUNK_LIMIT + 4 * 1024 * 1024

_COMMON: list[tuple[str, int]] = [
    ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
    ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
    # Keepalive pings detect a dead peer (a worker whose host vanished) within
    # ~40 s even while a call sits idle at the barrier.
    ("grpc.keepalive_time_ms", 20_000),
    ("grpc.keepalive_timeout_ms", 20_000),
    ("grpc.keepalive_permit_without_calls", 1),
    ("grpc.http2.max_pings_without_data", 0),
    # Large windows: a 4 MiB chunk should not stall on HTTP/2 flow control.
    ("grpc.http2.bdp_probe", 1),
]

#: Options of the server.
SERVER_OPTIONS: list[tuple[str, int]] = _COMMON + [
    # Accept the clients' 20 s keepalive pings without answering GOAWAY.
    ("grpc.http2.min_ping_interval_without_data_ms", 10_000),
    ("grpc.http2.min_recv_ping_interval_without_data_ms", 10_000),
    # Several workers push at once; reuse of the port lets a restarted server bind at once.
    ("grpc.so_reuseport", 0),
]

#: Options of client channels.
CLIENT_OPTIONS: list[tuple[str, int]] = _COMMON + [
    # Retries are done by the client code (idempotent pushes); gRPC never retries
    # calls above 256 KiB anyway (field notes).
    ("grpc.enable_retries", 0),
    # Reconnect quickly after a server restart instead of backing off to 2 min.
    ("grpc.initial_reconnect_backoff_ms", 200),
    ("grpc.max_reconnect_backoff_ms", 5_000),
]
