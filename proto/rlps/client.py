"""The Python client for custom workers: join, pull, push and leave over torch tensors or NumPy arrays.

Every call has a deadline. UNAVAILABLE (server restarting, network blip) is
retried with exponential backoff, reconnecting the channel; pushes are safe to
retry because the server deduplicates them by (worker id, version). A server
that forgot this worker (restarted) answers NOT_FOUND: the client joins again
under the same name and retries.
"""

from __future__ import annotations

import logging
import os
import random
import threading
import time
import uuid
from dataclasses import dataclass
from typing import Callable, Iterable, Iterator, Mapping, TypeVar

import grpc
import numpy as np

from rlps import shm
from rlps.channel import CLIENT_OPTIONS
from rlps.errors import DeadlineExceeded, RlpsClientError, StalePushError, Unavailable  # noqa: F401  (re-exported)
from rlps.parallel import copy_bytes
from rlps.session import LocalSession, Session, SessionRefused, SocketSession, TcpSession, Watchdog, tcp_host
from rlps.v1 import parameter_server_pb2 as pb
from rlps.v1 import parameter_server_pb2_grpc as pb_grpc
from rlps.wire import (
    DEFAULT_CHUNK_BYTES,
    DTYPE_NAMES,
    INLINE_LIMIT,
    ROLE_NAMES,
    Spec,
    chunk_data,
    chunk_decoder,
    encode_chunk,
    iter_chunks,
    payload_views,
    specs_of,
    split,
)

log = logging.getLogger("rlps.client")
T = TypeVar("T")
_KIND_NAMES = {pb.GRADIENT: "gradient", pb.PARAMETERS: "parameters", pb.INITIAL: "initial"}
_KINDS = {v: k for k, v in _KIND_NAMES.items()}


def _env_on(name: str) -> bool:
    """An on/off environment switch, on unless set to 0, false or off."""
    return os.environ.get(name, "1").lower() not in ("0", "false", "off")


@dataclass(frozen=True)
class Settings:
    barrier_size: int
    min_workers: int
    barrier_timeout_seconds: float
    aggregator: str
    h: float
    update_kind: str
    optimizer: str
    learning_rate: float
    seed: int
    mode: str

    @staticmethod
    def from_proto(s: pb.RunSettings) -> "Settings":
        return Settings(s.barrier_size, s.min_workers, s.barrier_timeout_seconds, s.aggregator, s.h,
                        _KIND_NAMES.get(s.update_kind, "gradient"), s.optimizer, s.learning_rate, s.seed, s.mode)


@dataclass(frozen=True)
class JoinInfo:
    worker_id: str
    worker_index: int
    settings: Settings
    specs: list[tuple[str, str, tuple[int, ...], str]]
    needs_initial_weights: bool
    version: int
    #: Same-host shared memory was negotiated: tensors skip the byte stream.
    shm: bool = False


@dataclass
class Weights:
    version: int
    tensors: dict[str, np.ndarray]
    #: For exchange(): how the server acknowledged the push.
    pushed: "PushResult | None" = None
    #: zero_copy: whether the server's slot still holds this version (the seqlock).
    _intact: "Callable[[], bool] | None" = None

    def intact(self) -> bool:
        """Whether `tensors` still hold this version. Always True for copied weights; for
        zero-copy views, False once the server has reused their shared-memory slot: load
        (copy) the views, then check this, and pull again if it is False."""
        return self._intact is None or self._intact()


@dataclass(frozen=True)
class PushResult:
    round: int
    next_version: int
    duplicate: bool


def _reason(e: grpc.RpcError) -> str:
    """The server's machine-readable reason of a refusal (trailing metadata rlps-reason)."""
    try:
        return dict(e.trailing_metadata() or ()).get("rlps-reason", "")
    except Exception:  # an error raised before the call had metadata
        return ""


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


class ParameterServerClient:
    """A worker's connection to an rlps server.

    session: use one long-lived Session stream for pushes, pulls and exchanges
        (one message each way per round instead of two call set-ups); falls back
        to PushGradient/PullWeights by itself against a server without it.
    shm: negotiate same-host shared memory at Join (tensors then skip the byte
        stream); falls back to the byte stream by itself. Also off with RLPS_SHM=0.
    recycle: pulled arrays live in two buffers that the pulls take in turn, so a
        pull allocates nothing; a Weights' arrays are then overwritten by the
        next-but-one pull (copy them, or load them into a model, before that).
    zero_copy: weights that come through shared memory are read-only views of the
        server's slot, not copies (the pull copies nothing; loading them into a model is
        then the only copy). The server reuses a slot two releases later: a synchronous
        worker that pushes every round always finds its views intact until its
        next-but-one exchange; anyone else (async mode, a dropped straggler, a reader
        that only pulls) loads them and then checks `Weights.intact()`, pulling again
        when it is False. Weights that stream are copies as usual.
    local_session: with shared memory, run the session on the server's local Unix socket
        (JoinResponse.session_socket) instead of the gRPC stream: the same messages, read and
        written by the calling thread, with no gRPC threads between. Falls back to the
        Session call by itself. Also off with RLPS_LOCAL_SESSION=0.
    tcp_session: otherwise run the session on the server's session port
        (JoinResponse.session_port, offered by a server without TLS) on the host this
        client dials: the same messages with no gRPC stack on either side, and a
        data message's payload sent from the tensors and read into the weights
        without copies. Falls back to the Session call by itself (a firewall, a port
        not published). Also off with RLPS_TCP_SESSION=0.
    """

    def __init__(self, target: str, *, name: str = "", token: str | None = None,
                 root_certificates: bytes | None = None, private_key: bytes | None = None,
                 certificate_chain: bytes | None = None, timeout: float = 30.0, push_timeout: float = 600.0,
                 pull_timeout: float = 600.0, retries: int = 8, chunk_bytes: int = DEFAULT_CHUNK_BYTES,
                 session: bool = True, shm: bool = True, recycle: bool = False, zero_copy: bool = False,
                 local_session: bool = True, tcp_session: bool = True):
        self.target = target
        self.zero_copy = zero_copy
        self.use_session = session
        self.use_shm = shm and _env_on("RLPS_SHM")
        self.use_local_session = local_session and _env_on("RLPS_LOCAL_SESSION")
        self.use_tcp_session = tcp_session and _env_on("RLPS_TCP_SESSION")
        self._session_socket = ""  # the server's local-session socket, when its Join offered one
        self._session_port = 0  # the server's session port, when its Join offered one
        self.recycle = recycle
        self._session: Session | SocketSession | None = None
        self._session_lock = threading.Lock()  # one operation at a time on the session
        # One push at a time owns the shared-memory push segment, until it is answered.
        self._segment_lock = threading.Lock()
        self._segment_owner = threading.local()
        self._fell_back = False
        self._layout: tuple | None = None
        self._pulled_layout: tuple | None = None  # (the tensors field of the last pull, its specs)
        self._watchdog: Watchdog | None = None
        self._shm_ok = False
        self._push_segment: "shm.Segment | None" = None
        self._attached = None
        self._buffers: list[bytearray] = []
        # A name makes Join idempotent: a retried Join whose first answer was lost
        # must not register a second (phantom) worker.
        self.name = name or f"client-{uuid.uuid4().hex[:12]}"
        token = token if token is not None else os.environ.get("RLPS_TOKEN") or None
        self._metadata = (("authorization", f"Bearer {token}"),) if token else ()
        self._token = token
        self._tls = (root_certificates, private_key, certificate_chain)
        self.timeout, self.push_timeout, self.pull_timeout = timeout, push_timeout, pull_timeout
        self.retries = retries
        self.chunk_bytes = chunk_bytes
        self.worker_id: str | None = None
        self.info: JoinInfo | None = None
        #: Called with the new JoinInfo after an automatic re-join (the server restarted).
        #: A worker can propose its current weights there when info.needs_initial_weights.
        self.on_rejoin: Callable[[JoinInfo], None] | None = None
        self._inflight: set = set()
        self._cancelled = False
        self._join_specs: list[Spec] = []
        self._channel: grpc.Channel | None = None
        self._stub: pb_grpc.ParameterServerStub | None = None
        self._connect()

    # ----------------------------------------------------------- connection
    def _connect(self) -> None:
        self._drop_session()
        if self._channel is not None:
            self._channel.close()
        self._channel = open_channel(self.target, self._tls, CLIENT_OPTIONS)
        self._stub = pb_grpc.ParameterServerStub(self._channel)
        # The two streaming calls use the fast chunk codec (wire-compatible, fewer copies).
        self._push = self._channel.stream_unary(
            "/rlps.v1.ParameterServer/PushGradient", request_serializer=encode_chunk,
            response_deserializer=pb.PushResponse.FromString)
        self._pull = self._channel.unary_stream(
            "/rlps.v1.ParameterServer/PullWeights", request_serializer=pb.PullRequest.SerializeToString,
            response_deserializer=chunk_decoder(pb.PullChunk))

    def cancel(self) -> None:
        """Cancel the calls in flight and refuse new ones (leave() still works).

        Safe to call from a signal handler: a blocked pull or push returns at once
        with CANCELLED instead of the handler raising inside gRPC's wait.
        """
        self._cancelled = True
        for call in list(self._inflight):
            call.cancel()
        if self._session is not None:
            self._session.cancel()

    def close(self) -> None:
        self._drop_session()
        if self._channel is not None:
            self._channel.close()
            self._channel = None
        if self._push_segment is not None:
            self._push_segment.close()
            self._push_segment = None
        if self._attached is not None:
            self._attached.close()
            self._attached = None

    def __del__(self) -> None:
        try:
            if self._push_segment is not None:  # never leave a segment in /dev/shm behind
                self._push_segment.close()
        except Exception:
            pass

    # ----------------------------------------------------------- session
    def _drop_session(self) -> None:
        if self._session is not None:
            self._session.close()
            self._session = None

    def _open_session(self) -> Session | SocketSession | None:
        """The open session, opening one if needed; None when sessions are off or unsupported.
        On the server's host the local socket is tried first, elsewhere the session port,
        then the Session call."""
        if not self.use_session:
            return None
        if self._session is None or self._session.closed:
            if self._watchdog is None:
                self._watchdog = Watchdog()
            self._session = self._socket_session(self._watchdog)
            if self._session is None:
                self._session = Session(self._channel, self._metadata, self._watchdog)
        return self._session

    def _socket_session(self, watchdog: Watchdog) -> SocketSession | None:
        if self.use_local_session and self._shm_ok and self._session_socket:
            try:
                return LocalSession(self._session_socket, self._token, self.timeout, watchdog)
            except OSError as e:  # another mount namespace, a server gone: the next way serves
                log.info("local session %s unavailable (%s)", self._session_socket, e)
                self._session_socket = ""  # until a Join offers one again
        host = tcp_host(self.target)
        if self.use_tcp_session and self._session_port and host:
            try:
                # Connecting is quick or hopeless (a port not published, a firewall dropping SYNs):
                # a short limit, so that a worker behind one falls back in seconds, not minutes.
                return TcpSession(host, self._session_port, self._token, min(self.timeout, 5.0), watchdog)
            except OSError as e:
                log.info("session port %s:%d unavailable (%s): using the Session call", host, self._session_port, e)
                self._session_port = 0  # until a Join offers it again
        return None

    def _offered_socket(self) -> bool:
        return bool((self.use_local_session and self._shm_ok and self._session_socket)
                    or (self.use_tcp_session and self._session_port and tcp_host(self.target)))

    def _session_or(self, op: Callable[[Session], T], deadline: float, plain: Callable[[], T]) -> T:
        """Run `op` on the session if this thread can have it, else `plain()` (the unary calls).

        A session carries one operation at a time: gRPC allows one read in flight per
        call, and answers come back in order. A thread that finds the session busy
        (another thread waiting in pull() at the barrier, say) uses the plain calls, so
        the client stays safe to share between threads.
        """
        if not self.use_session or not self._session_lock.acquire(blocking=False):
            return plain()
        try:
            if self._open_session() is None:
                return plain()
            return self._in_session(op, deadline)
        finally:
            self._session_lock.release()

    def _in_session(self, op: Callable[[Session], T], deadline: float) -> T:
        """Run one operation on the session under `deadline` seconds; a transport error
        drops the session (the next operation opens a new one)."""
        sess = self._open_session()
        sess.arm(deadline)
        try:
            return op(sess)
        except SessionRefused:
            raise
        except grpc.RpcError as e:
            self._drop_session()
            if e.code() == grpc.StatusCode.UNIMPLEMENTED:  # an older server: plain calls from now on
                log.info("server has no Session call: using PushGradient/PullWeights")
                self.use_session, self._fell_back = False, True
            raise
        finally:
            sess.disarm()

    @staticmethod
    def _answer(sess: Session, want: str):
        msg = sess.recv()
        kind = "data" if isinstance(msg, memoryview) else msg.WhichOneof("payload")
        if kind == "error":
            raise SessionRefused(msg.error)
        if kind != want:
            sess.close()
            raise RlpsClientError(grpc.StatusCode.INTERNAL, f"session answered {kind}, expected {want}")
        return getattr(msg, want)

    def __enter__(self) -> "ParameterServerClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _call(self, fn: Callable[[], T], rejoin: bool = True, retry_deadline: bool = False,
              rejoined_hook: Callable[[], None] | None = None) -> T:
        """Run one call with retries on UNAVAILABLE (and DEADLINE_EXCEEDED when the call is
        idempotent) and a re-join on an unknown worker."""
        delay = 0.2
        rejoined = False
        attempt = 0  # counts retries only: a fallback or a re-join repeats the call without using one
        while True:
            if self._cancelled and fn.__name__ != "_leave_once":
                raise RlpsClientError(grpc.StatusCode.CANCELLED, "the client was cancelled")
            try:
                return fn()
            except grpc.RpcError as e:
                code = e.code()
                if code == grpc.StatusCode.UNIMPLEMENTED and self._fell_back:
                    self._fell_back = False  # the same call again, on the plain RPCs
                    continue
                if _reason(e) in ("shm_unavailable", "shm_not_negotiated") and self._shm_ok:
                    log.info("server cannot map this worker's segment (%s): streaming from now on", e.details())
                    self._shm_ok = False  # the same call again, with the bytes in the stream
                    continue
                retryable = code == grpc.StatusCode.UNAVAILABLE or (
                    retry_deadline and code == grpc.StatusCode.DEADLINE_EXCEEDED)
                if retryable and attempt < self.retries:
                    log.info("server unavailable (%s); retry in %.1fs", e.details(), delay)
                    time.sleep(delay * (0.5 + random.random()))
                    delay = min(delay * 2, 5.0)
                    if attempt >= 1:
                        self._connect()
                    attempt += 1
                    continue
                if code == grpc.StatusCode.NOT_FOUND and rejoin and not rejoined and self.worker_id:
                    log.info("server does not know %s (restarted?): joining again", self.worker_id)
                    info = self._call(self._join_once, rejoin=False)
                    rejoined = True
                    if rejoined_hook is not None:
                        rejoined_hook()
                    if self.on_rejoin is not None:
                        self.on_rejoin(info)
                    continue
                raise RlpsClientError.of(code, e.details(), _reason(e)) from None

    # ----------------------------------------------------------- membership
    def join(self, tensors: Mapping[str, object] | None = None, statistics: Iterable[str] = ()) -> JoinInfo:
        """Register (again) with the server, proposing the tensor layout of `tensors`."""
        self._join_specs = specs_of(tensors, statistics) if tensors else []
        return self._call(self._join_once, rejoin=False)

    def _join_once(self) -> JoinInfo:
        req = pb.JoinRequest(name=self.name, tensors=[s.to_proto() for s in self._join_specs])
        probe = None
        if self.use_shm and shm.available():
            try:
                probe, token = shm.make_probe()
                req.shm_probe.name, req.shm_token = probe.name, token
            except shm.ShmError as e:
                log.info("no shared memory here (%s): streaming tensors", e)
        try:
            resp = self._stub.Join(req, timeout=self.timeout, metadata=self._metadata)
        finally:
            if probe is not None:
                probe.close()
        self.worker_id = resp.worker_id
        self.name = self.name or resp.worker_id
        self._shm_ok = resp.shm
        self._session_socket = resp.session_socket if resp.shm else ""
        self._session_port = resp.session_port
        if (self._offered_socket() and isinstance(self._session, Session)
                and self._session_lock.acquire(blocking=False)):
            try:  # e.g. after a server restart: move from the Session call back to the (new) socket
                self._drop_session()
            finally:
                self._session_lock.release()
        self.info = JoinInfo(
            resp.worker_id, resp.worker_index, Settings.from_proto(resp.settings),
            [(t.name, DTYPE_NAMES[t.dtype], tuple(t.shape), ROLE_NAMES[t.role]) for t in resp.tensors],
            resp.needs_initial_weights, resp.version, resp.shm)
        return self.info

    def leave(self) -> None:
        if self.worker_id:
            self._call(self._leave_once, rejoin=False)

    def _leave_once(self) -> None:
        self._stub.Leave(pb.LeaveRequest(worker_id=self.worker_id), timeout=self.timeout, metadata=self._metadata)

    def status(self) -> pb.StatusResponse:
        return self._call(lambda: self._stub.GetStatus(pb.StatusRequest(), timeout=self.timeout,
                                                       metadata=self._metadata))

    # ----------------------------------------------------------- weights
    def pull(self, min_version: int = 0, timeout: float | None = None) -> Weights:
        """The latest released weights, once their version is >= min_version (waits at the barrier)."""
        deadline = timeout if timeout is not None else self.pull_timeout
        want = [min_version]

        def after_rejoin() -> None:
            # A restarted server may have resumed from an older checkpoint: the version
            # waited for may never come, so take the latest.
            want[0] = 0

        def once() -> Weights:
            return self._session_or(lambda sess: self._session_pull(sess, want[0]), deadline,
                                    lambda: self._unary_pull(want[0], deadline))

        return self._call(once, rejoined_hook=after_rejoin)

    def _pull_request(self, min_version: int) -> pb.PullRequest:
        return pb.PullRequest(worker_id=self.worker_id or "", min_version=min_version, shm=self._shm_ok)

    def _session_pull(self, sess: Session, min_version: int) -> Weights:
        request = self._pull_request(min_version)
        request.inline = True
        sess.send(pb.SessionRequest(pull=request))
        return self._read_weights(sess, self._answer(sess, "weights"))

    def _read_weights(self, sess: Session, header: pb.PullHeader) -> Weights:
        """The weights a header announces: inline, from shared memory, or the data messages after it."""
        data = header.data if header.total_bytes else b""  # each read of the field is a copy
        if data:
            return self._weights(header, bytearray(data))  # writable arrays, like every pull
        if header.HasField("shm"):
            got = self._read_shm(header)
            if got is not None:
                return got
            # The slot was overwritten while we read (we were slow): take the latest by stream.
            sess.send(pb.SessionRequest(pull=pb.PullRequest(worker_id=self.worker_id or "", min_version=0)))
            header = self._answer(sess, "weights")
        buf = self._buffer(header.total_bytes)
        view, pos = memoryview(buf), 0
        direct = isinstance(sess, SocketSession)
        while pos < header.total_bytes:
            if direct:  # the payload read straight into the buffer
                got = sess.recv_into(view[pos:])
                if isinstance(got, int):
                    pos += got
                    continue
                data = got
            else:
                data = sess.recv()
            if not isinstance(data, memoryview):
                data = chunk_data(data)
                if data is None:
                    raise RlpsClientError(grpc.StatusCode.DATA_LOSS, "weights ended early in the session")
            view[pos:pos + len(data)] = data
            pos += len(data)
        return self._weights(header, buf)

    def _read_shm(self, header: pb.PullHeader) -> Weights | None:
        ref = header.shm
        if self._attached is None:
            self._attached = shm.Attached(limit=4)
        try:
            seg = self._attached.get(ref.name)
            if seg.sequence(ref.offset) != ref.sequence:
                return None
            if self.zero_copy:
                views = split(self._specs_of(header), seg.view(ref.offset, ref.length))
                return Weights(header.version, views,
                               _intact=lambda: seg.sequence(ref.offset) == ref.sequence)
            buf = self._buffer(ref.length)
            copy_bytes(memoryview(buf), seg.view(ref.offset, ref.length))
            if seg.sequence(ref.offset) != ref.sequence:
                return None
        except shm.ShmError as e:
            log.info("shared-memory weights unreadable (%s): streaming from now on", e)
            self._shm_ok = False
            return None
        return self._weights(header, buf)

    def _buffer(self, nbytes: int) -> bytearray:
        """Where a pull lands: a fresh buffer, or (recycle) the older of two kept ones."""
        if not self.recycle:
            return bytearray(nbytes)
        self._buffers = [b for b in self._buffers if len(b) == nbytes]
        if len(self._buffers) < 2:
            self._buffers.append(bytearray(nbytes))
        else:
            self._buffers.append(self._buffers.pop(0))
        return self._buffers[-1]

    def _weights(self, header: pb.PullHeader, buf: bytearray) -> Weights:
        return Weights(header.version, split(self._specs_of(header), buf))

    def _specs_of(self, header: pb.PullHeader) -> list[Spec]:
        """The specs a pull's header lists, parsed once per layout: every pull repeats them, and
        comparing the field with the last one costs a fraction of parsing it."""
        last = self._pulled_layout
        if last is not None and last[0] == header.tensors:
            return last[1]
        specs = [Spec.from_proto(t) for t in header.tensors]
        copy = pb.PullHeader()
        copy.tensors.extend(header.tensors)
        self._pulled_layout = (copy.tensors, specs)
        return specs

    def _unary_pull(self, min_version: int, deadline: float) -> Weights:
        stream = self._pull(self._pull_request(min_version), timeout=deadline, metadata=self._metadata)
        header: pb.PullHeader | None = None
        buf = bytearray()
        pos = 0
        self._inflight.add(stream)
        try:
            for msg in stream:
                data = chunk_data(msg)
                if data is None:
                    header = msg.header
                    if header.HasField("shm"):
                        stream.cancel()
                        got = self._read_shm(header)
                        return got if got is not None else self._unary_pull(0, deadline)
                    buf = self._buffer(header.total_bytes)
                else:
                    n = len(data)
                    buf[pos:pos + n] = data
                    pos += n
        finally:
            self._inflight.discard(stream)
        if header is None or pos != header.total_bytes:
            raise RlpsClientError(grpc.StatusCode.DATA_LOSS,
                                  f"pull ended after {pos} bytes of {header.total_bytes if header else '?'}")
        return self._weights(header, buf)

    def _header(self, version: int, specs: list[Spec], views: list[memoryview], *, reward: float, loss: float,
                num_samples: int, kind: str, env_steps: int,
                metrics: Mapping[str, float] | None = None) -> pb.PushHeader:
        """The push's header; on the same host the bytes go to shared memory (on a session, a
        small push's bytes travel inside the header: `_send_push`)."""
        header = pb.PushHeader()
        header.CopyFrom(self._layout_header(specs))  # the specs, built once per layout
        header.worker_id, header.version = self.worker_id, int(version)
        header.reward, header.loss = float(reward), float(loss)
        header.num_samples, header.kind, header.env_steps = int(num_samples), _KINDS[kind], int(env_steps)
        if metrics:  # set on this push's copy only: the cached template never holds metrics
            header.metrics.update({str(k): float(v) for k, v in metrics.items()})
        header.total_bytes = sum(len(v) for v in views)
        if self._shm_ok and self._claim_segment() and self._stage_in_shm(views):
            header.shm.name, header.shm.offset, header.shm.length = self._push_segment.name, 0, header.total_bytes
        return header

    def _layout_header(self, specs: list[Spec]) -> pb.PushHeader:
        key = tuple(specs)
        if self._layout is None or self._layout[0] != key:
            self._layout = (key, pb.PushHeader(tensors=[s.to_proto() for s in specs]))
        return self._layout[1]

    def _claim_segment(self) -> bool:
        """The push segment for this thread's push, held until release_segment(); False while
        another thread's push holds it (the server reads the segment before it answers), and
        that push then streams its bytes instead."""
        if getattr(self._segment_owner, "held", False):
            return True  # a retry of this thread's push
        if self._segment_lock.acquire(blocking=False):
            self._segment_owner.held = True
            return True
        return False

    def _release_segment(self) -> None:
        if getattr(self._segment_owner, "held", False):
            self._segment_owner.held = False
            self._segment_lock.release()

    def _stage_in_shm(self, views: list[memoryview]) -> bool:
        """Copy a push into this client's segment (created or grown as needed)."""
        total = sum(len(v) for v in views)
        try:
            if self._push_segment is None or self._push_segment.size < total:
                if self._push_segment is not None:
                    self._push_segment.close()
                else:
                    shm.sweep()  # what killed workers of this host left behind
                self._push_segment = shm.Segment.create("cli", total)
            pos = 0
            for v in views:
                copy_bytes(self._push_segment.view(pos, len(v)), v)
                pos += len(v)
            return True
        except shm.ShmError as e:
            log.info("cannot stage a push in shared memory (%s): streaming from now on", e)
            self._shm_ok = False
            return False

    def _send_push(self, sess: Session, field: str, header: pb.PushHeader, views: list[memoryview]) -> None:
        """A push on a session: the header alone (shared memory), with the bytes inside it
        (up to INLINE_LIMIT: one message; servers with Session accept both), or followed by
        data messages."""
        if header.HasField("shm"):
            sess.send(pb.SessionRequest(**{field: header}))
        elif header.total_bytes <= INLINE_LIMIT:
            if isinstance(sess, SocketSession):
                sess.send_with_data(field, header, views)  # the bytes go from the tensors to the socket
            else:
                header.data = b"".join(views)
                sess.send(pb.SessionRequest(**{field: header}))
        else:
            sess.send(pb.SessionRequest(**{field: header}))
            sess.send(*iter_chunks(views, self.chunk_bytes))

    def _push_result(self, r: pb.PushResponse) -> PushResult:
        return PushResult(r.round, r.next_version, r.duplicate)

    def push(self, version: int, tensors: Mapping[str, object], *, reward: float = 0.0, loss: float = 0.0,
             num_samples: int = 0, kind: str = "gradient", env_steps: int = 0,
             metrics: Mapping[str, float] | None = None) -> PushResult:
        """Push one update for `version`; safe to retry (the server deduplicates).

        `metrics`: optional diagnostics of the update by name (PushHeader.metrics; at
        most 32, names of at most 64 characters, finite values), averaged per round by
        the server into the round log and TensorBoard.
        """
        if self.worker_id is None:
            raise RuntimeError("join() first")
        specs = self._join_specs or specs_of(tensors)
        views = payload_views(specs, tensors)
        meta = dict(reward=reward, loss=loss, num_samples=num_samples, kind=kind, env_steps=env_steps,
                    metrics=metrics)

        def in_session(sess: Session) -> PushResult:
            self._send_push(sess, "push", self._header(version, specs, views, **meta), views)
            return self._push_result(self._answer(sess, "ack"))

        def once() -> PushResult:
            return self._session_or(in_session, self.push_timeout,
                                    lambda: self._unary_push(self._header(version, specs, views, **meta), views))

        try:
            return self._call(once, retry_deadline=True)  # the server deduplicates: retries are safe
        except RlpsClientError as e:
            if e.code == grpc.StatusCode.FAILED_PRECONDITION:
                raise StalePushError(e.code, e.details, e.reason) from None
            raise
        finally:
            self._release_segment()

    def _unary_push(self, header: pb.PushHeader, views: list[memoryview]) -> PushResult:
        def messages() -> Iterator[pb.PushChunk | memoryview | bytes]:
            yield pb.PushChunk(header=header)
            if not header.HasField("shm"):
                yield from iter_chunks(views, self.chunk_bytes)  # encode_chunk frames them as data chunks

        fut = self._push.future(messages(), timeout=self.push_timeout, metadata=self._metadata)
        self._inflight.add(fut)
        try:
            r = fut.result()
        except grpc.FutureCancelledError:
            raise RlpsClientError(grpc.StatusCode.CANCELLED, "the push was cancelled") from None
        finally:
            self._inflight.discard(fut)
        return self._push_result(r)

    def exchange(self, version: int, tensors: Mapping[str, object], *, reward: float = 0.0, loss: float = 0.0,
                 num_samples: int = 0, kind: str = "gradient", env_steps: int = 0,
                 metrics: Mapping[str, float] | None = None, timeout: float | None = None) -> Weights:
        """Push one update for `version` and return the next released weights (one round trip).

        The same as push() then pull(next_version), in one message each way on the
        session (`metrics` as in push()). A stale push raises StalePushError with `weights` set to the latest
        released weights. `timeout` (default push_timeout + pull_timeout) bounds the
        whole call; after DEADLINE_EXCEEDED it is safe to call again (the server
        deduplicates the push).
        """
        if self.worker_id is None:
            raise RuntimeError("join() first")
        specs = self._join_specs or specs_of(tensors)
        views = payload_views(specs, tensors)
        meta = dict(reward=reward, loss=loss, num_samples=num_samples, kind=kind, env_steps=env_steps,
                    metrics=metrics)
        deadline = (timeout if timeout is not None else self.push_timeout + self.pull_timeout)
        refusal: list[SessionRefused] = []

        def in_session(sess: Session) -> Weights:
            self._send_push(sess, "exchange", self._header(version, specs, views, **meta), views)
            try:
                done = self._answer(sess, "exchanged")
            except SessionRefused as e:
                if e.code() != grpc.StatusCode.FAILED_PRECONDITION or _reason(e) == "shm_unavailable":
                    self._read_weights_or_error(sess)
                    raise
                refusal.append(e)
                return self._read_weights(sess, self._answer(sess, "weights"))
            w = self._read_weights(sess, done.weights)
            w.pushed = self._push_result(done.ack)
            return w

        def plain() -> Weights:
            try:
                pushed = self._unary_push(self._header(version, specs, views, **meta), views)
            except grpc.RpcError as e:
                if e.code() != grpc.StatusCode.FAILED_PRECONDITION or _reason(e) == "shm_unavailable":
                    raise
                refusal.append(e)
                return self._unary_pull(0, self.pull_timeout)
            w = self._unary_pull(pushed.next_version, self.pull_timeout)
            w.pushed = pushed
            return w

        def once() -> Weights:
            refusal.clear()
            return self._session_or(in_session, deadline, plain)

        # Not retried on DEADLINE_EXCEEDED: the deadline bounds the wait at the barrier too.
        try:
            w = self._call(once)
        finally:
            self._release_segment()
        if refusal:
            e = refusal[-1]
            err = StalePushError(e.code(), e.details(), _reason(e))
            err.weights = w
            raise err
        return w

    def _read_weights_or_error(self, sess: Session) -> None:
        """Consume the second answer of a refused exchange (weights or an error)."""
        msg = sess.recv()
        if not isinstance(msg, memoryview) and msg.WhichOneof("payload") == "weights":
            self._read_weights(sess, msg.weights)

    def propose_initial(self, tensors: Mapping[str, object]) -> bool:
        """Offer initial weights; True if they became the run's (first writer wins)."""
        return not self.push(0, tensors, kind="initial").duplicate
