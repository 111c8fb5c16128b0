"""The one place that sets gRPC channel and server options, each with its reason.

Client and server import their options from here so that message limits,
keepalives and flow control cannot drift apart.

Flow control (grpcio 1.86.0; read in grpc/grpc at v1.86.0, the sources the
grpcio sdist carries):

* include/grpc/impl/channel_arg_names.h names the arguments used below.
* src/core/ext/transport/chttp2/transport/chttp2_transport.cc (read_channel_args)
  turns `grpc.http2.lookahead_bytes` into the SETTINGS_INITIAL_WINDOW_SIZE we
  announce, i.e. the per-stream receive window, and `grpc.http2.bdp_probe`
  (default on) into the transport's BDP estimator.
* src/core/ext/transport/chttp2/transport/flow_control.cc: with BDP probing on,
  TransportFlowControl::PeriodicUpdate replaces that window with
  max(4 MiB, 2 x estimated BDP), rounded up to a power of two, and the maximum
  frame size with the same figure (16 KiB .. 16 MiB). The window only shrinks
  under memory pressure, and Python cannot give a server a memory quota
  (`grpc.resource_quota` is a pointer argument, see
  src/python/grpcio/grpc/_cython/_cygrpc/arguments.pyx.pxi; the default quota in
  src/core/lib/resource_quota/memory_quota.h is unlimited), so the pressure
  stays 0: every push that waits for its turn could park 4-16 MiB in the server.
  So lookahead_bytes only holds with BDP probing off.
* Same file, StreamFlowControl::DesiredAnnounceSize: a stream whose reader is
  waiting for a message gets up to min(bytes still missing, 1 MiB) of window
  beyond the initial one (kMaxWindowDelta in flow_control.h); a stream nobody
  reads gets none. A small initial window therefore costs a stream that is
  being read little, and caps one that is not.
* src/core/lib/event_engine/posix_engine/posix_endpoint.cc (FinishEstimate,
  MaybeMakeReadSlices): each connection's read buffer target doubles whenever a
  read fills 80 % of it and is preallocated for the next read, so every
  connection that once streamed a model at full speed keeps megabytes of read
  slices; only `grpc.experimental.tcp_max_read_buffer_size` bounds it (read in
  src/core/lib/event_engine/posix_engine/tcp_socket_utils.cc; the iomgr
  endpoint, src/core/lib/iomgr/tcp_posix.cc, honours it too). The
  tcp_min/max_read_chunk_size arguments are stored but unused by that endpoint.
* Not used: `grpc.http2.write_buffer_size` only applies to messages sent with
  GRPC_WRITE_BUFFER_HINT, which Python never sets (chttp2_transport.cc,
  send_message_locked); `grpc.max_concurrent_streams` limits streams per
  connection, and every worker has its own connection with one stream;
  `grpc.http2.max_frame_size` made no measurable difference (1 MiB, 16 MiB - 1).

Measured with bench/bench_server.py --only sweep (docs/benchmarks.md, "gRPC windows",
has the figures and the command): with BDP probing the server's memory grows with
the pushes waiting at once; a fixed 64 KiB server window and a capped read buffer
keep it near what one round of 2 costs. Only a larger server window bought push
speed, at megabytes per waiting push; the other settings moved push and pull speed
no more than the run-to-run noise: the Python gRPC stack, not the windows, sets it.
The client's window speeds pulls a little and costs the server nothing. The values
are in rlps.tuning. What still grows with k is the server's pull side,
which no option bounds: each pull streaming at once holds its current chunk
twice (the serialized bytes and the copy gRPC makes of them, SendMessageOperation
in src/python/grpcio/grpc/_cython/_cygrpc/operation.pyx.pxi).
"""

from __future__ import annotations

import grpc

from rlps.errors import Unavailable
from rlps.tuning import CLIENT_STREAM_WINDOW, READ_BUFFER_BYTES, SERVER_STREAM_WINDOW  # noqa: F401
from rlps.wire import CHUNK_LIMIT

#: Largest message either side accepts: one full data chunk plus room for a
#: header with thousands of tensor specs. Models of any size travel in chunks,
#: so the limit never has to grow with the model (protobuf caps one message near
#: 2 GiB, so raising the limit does not scale).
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
    # Fixed windows (lookahead_bytes, per side below) instead of BDP-probed ones,
    # which would let every push that waits for its turn park 4-16 MiB in the server.
    ("grpc.http2.bdp_probe", 0),
    # The read buffer would otherwise grow to megabytes on every connection that
    # once carried a model and stay allocated while the connection idles.
    ("grpc.experimental.tcp_max_read_buffer_size", READ_BUFFER_BYTES),
]

#: Options of the server.
SERVER_OPTIONS: list[tuple[str, int]] = _COMMON + [
    # A push waiting for its turn parks at most 64 KiB here, so the server's memory
    # does not grow with the number of workers; the push being read still gets up to
    # 1 MiB more window while the server waits for its chunk (see above).
    ("grpc.http2.lookahead_bytes", SERVER_STREAM_WINDOW),
    # Accept the clients' 20 s keepalive pings without answering GOAWAY.
    ("grpc.http2.min_ping_interval_without_data_ms", 10_000),
    ("grpc.http2.min_recv_ping_interval_without_data_ms", 10_000),
    # No SO_REUSEPORT (gRPC turns it on by default): a second server started on a
    # busy port fails to bind instead of silently sharing the port with the first
    # (tests/test_transport.py checks it). A restarted server still binds at once:
    # gRPC always sets SO_REUSEADDR on listeners
    # (src/core/lib/event_engine/posix_engine/posix_interface_posix.cc).
    ("grpc.so_reuseport", 0),
]

#: Options of client channels.
CLIENT_OPTIONS: list[tuple[str, int]] = _COMMON + [
    ("grpc.http2.lookahead_bytes", CLIENT_STREAM_WINDOW),
    # Retries are done by the client code (idempotent pushes); gRPC never retries
    # calls larger than its retry buffer anyway (grpc.per_rpc_retry_buffer_size,
    # 256 KiB by default).
    ("grpc.enable_retries", 0),
    # Reconnect quickly after a server restart instead of backing off to 2 min.
    ("grpc.initial_reconnect_backoff_ms", 200),
    ("grpc.max_reconnect_backoff_ms", 5_000),
    # Every client its own TCP connection. gRPC otherwise shares one connection
    # among all channels of a process with the same target and options (the global
    # subchannel pool, src/core/client_channel/client_channel.cc), so clients in one
    # process (tests, benchmarks, a trainer's threads) would share flow control,
    # keepalives and reconnects, unlike workers in their own processes.
    ("grpc.use_local_subchannel_pool", 1),
]


# ---------------------------------------------------------------- socket sessions
#: TCP keepalive of a session on the server's TCP port (both ends), as gRPC's pings
#: above: a peer whose host vanished is noticed after about 20 + 4 x 5 = 40 s even
#: while the session waits at the barrier, and a NAT or firewall between the hosts
#: keeps the idle connection's state.
SESSION_KEEPALIVE_IDLE_S = 20
SESSION_KEEPALIVE_INTERVAL_S = 5
SESSION_KEEPALIVE_PROBES = 4


def tune_session_socket(sock) -> None:
    """Options of a TCP session socket (server/socket_sessions.py, rlps.session.TcpSession):
    no Nagle delay (a round is small messages both ways) and the keepalive above."""
    import socket

    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_KEEPALIVE, 1)
    for name, value in (("TCP_KEEPIDLE", SESSION_KEEPALIVE_IDLE_S), ("TCP_KEEPINTVL", SESSION_KEEPALIVE_INTERVAL_S),
                        ("TCP_KEEPCNT", SESSION_KEEPALIVE_PROBES)):
        if hasattr(socket, name):  # Linux; elsewhere the system's keepalive timings
            sock.setsockopt(socket.IPPROTO_TCP, getattr(socket, name), value)


def open_channel(target: str, tls: tuple[bytes | None, bytes | None, bytes | None],
                 options: list[tuple[str, int]] | None = None) -> grpc.Channel:
    """A channel to ``target``: TLS when ``tls`` (root, key, chain) names certificates."""
    root, key, chain = tls
    if root or chain:
        return grpc.secure_channel(target, grpc.ssl_channel_credentials(root, key, chain), options=options)
    return grpc.insecure_channel(target, options=options)


def wait_for_server(target: str, seconds: float, root_certificates: bytes | None = None,
                    private_key: bytes | None = None, certificate_chain: bytes | None = None) -> None:
    """Wait up to ``seconds`` for a connection to the server at ``target`` (TLS when
    certificates are given), else raise Unavailable: a wrong address fails in seconds
    instead of after a client's full retry schedule."""
    channel = open_channel(target, (root_certificates, private_key, certificate_chain))
    try:
        grpc.channel_ready_future(channel).result(timeout=seconds)
    except grpc.FutureTimeoutError:
        raise Unavailable(grpc.StatusCode.UNAVAILABLE, f"no connection within {seconds:g} s") from None
    finally:
        channel.close()


def tcp_host(target: str) -> str | None:
    """The host part of a gRPC target ("host:port", "dns:///host:port", "ipv4:a:p,b:p",
    "[::1]:p"), to reach the server's session port on the same host; None for a Unix
    socket target or one we cannot read."""
    t = target
    for scheme in ("dns:", "ipv4:", "ipv6:"):
        if t.startswith(scheme):
            t = t[len(scheme):]
            if t.startswith("//"):  # dns://[authority]/host:port
                t = t[2:].split("/", 1)[-1]
            break
    else:
        if ":" in t.split("/")[0] and t.split(":")[0] in ("unix", "unix-abstract", "vsock"):
            return None
    t = t.split(",")[0]
    if t.startswith("/") or not t:
        return None
    if t.startswith("["):
        end = t.find("]")
        return t[1:end] if end > 0 else None
    if t.count(":") > 1:  # a bare IPv6 address: host and port cannot be told apart
        return None
    return t.split(":")[0] or None
