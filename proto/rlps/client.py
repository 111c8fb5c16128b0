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
from typing import Any, Callable, Iterable, Mapping, TypeVar

import grpc

from rlps import shm
from rlps.channel import CLIENT_OPTIONS, open_channel, tcp_host, wait_for_server  # noqa: F401  (re-exported)
from rlps.errors import DeadlineExceeded, RlpsClientError, StalePushError, Unavailable  # noqa: F401  (re-exported)
from rlps.payload import Payloads, PushResult, Weights  # noqa: F401  (re-exported)
from rlps.records import JoinInfo, Settings  # noqa: F401  (re-exported)
from rlps.session import LocalSession, Session, TcpSession, Watchdog, from_rpc
from rlps.transport import SessionTransport, Transport, TransportUnreachable, UnaryTransport
from rlps.v1 import parameter_server_pb2 as pb
from rlps.v1 import parameter_server_pb2_grpc as pb_grpc
from rlps.wire import DEFAULT_CHUNK_BYTES, Spec, payload_views, specs_of

log = logging.getLogger("rlps.client")
T = TypeVar("T")
#: The transports in the order the client prefers them (rlps.transport).
TRANSPORTS = ("local", "tcp", "stream", "unary")


def _env_on(name: str) -> bool:
    """An on/off environment switch, on unless set to 0, false or off."""
    return os.environ.get(name, "1").lower() not in ("0", "false", "off")


class ParameterServerClient:
    """A worker's connection to an rlps server.

    Pushes and pulls travel on one transport, picked at Join from what the server offers
    (rlps.transport): its local Unix socket on the same host, its session port, the gRPC
    Session stream, or the unary calls. A transport that cannot be reached is skipped until
    the next Join; a thread that finds the transport busy with another thread's operation
    uses the unary calls, so the client is safe to share between threads.

    session: use a session (one message each way per round instead of two call set-ups);
        off: PushGradient and PullWeights only.
    shm: negotiate same-host shared memory at Join (tensors then skip the byte stream);
        falls back to the byte stream by itself. Also off with RLPS_SHM=0.
    By default a pull lands in the memory of an earlier pull that nothing refers to any more
    (no array of those weights is alive), else in new memory: weights a caller holds are
    never written over, and a loop that drops them allocates nothing a round.
    recycle: pulled arrays live in two buffers that the pulls take in turn, whatever refers
        to them; a Weights' arrays are then overwritten by the next-but-one pull (copy them,
        or load them into a model, before that).
    zero_copy: weights that come through shared memory are read-only views of the
        server's slot, not copies (the pull copies nothing; loading them into a model is
        then the only copy). The server reuses a slot two releases later: a synchronous
        worker that pushes every round always finds its views intact until its
        next-but-one exchange; anyone else (async mode, a dropped straggler, a reader
        that only pulls) loads them and then checks `Weights.intact()`, pulling again
        when it is False. Weights that stream are copies as usual.
    local_session: with shared memory, the session on the server's local Unix socket
        (JoinResponse.session_socket). Also off with RLPS_LOCAL_SESSION=0.
    tcp_session: otherwise the session on the server's session port (JoinResponse.session_port,
        offered by a server without TLS) on the host this client dials: no gRPC stack on
        either side, and a data message's payload sent from the tensors and read into the
        weights without copies. Also off with RLPS_TCP_SESSION=0.
    """

    def __init__(self, target: str, *, name: str = "", token: str | None = None,
                 root_certificates: bytes | None = None, private_key: bytes | None = None,
                 certificate_chain: bytes | None = None, timeout: float = 30.0, push_timeout: float = 600.0,
                 pull_timeout: float = 600.0, retries: int = 8, chunk_bytes: int = DEFAULT_CHUNK_BYTES,
                 session: bool = True, shm: bool = True, recycle: bool = False, zero_copy: bool = False,
                 local_session: bool = True, tcp_session: bool = True):
        self.target = target
        self.use_session = session
        self.use_shm = shm and _env_on("RLPS_SHM")
        self.use_local_session = local_session and _env_on("RLPS_LOCAL_SESSION")
        self.use_tcp_session = tcp_session and _env_on("RLPS_TCP_SESSION")
        self._payloads = Payloads(recycle, zero_copy)
        self._lock = threading.Lock()  # one operation at a time on the chosen transport
        self._transport: Any = None  # the chosen transport, picked at the first operation after a Join
        self._skip: set[str] = set()  # transports found unreachable since the last Join
        self._watchdog: Watchdog | None = None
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
        self._cancelled = False
        self._join_specs: list[Spec] = []
        self._channel: grpc.Channel | None = None
        self._connect()

    @property
    def transport(self) -> str:
        """The transport pushes and pulls use now: "local", "tcp", "stream" or "unary"
        ("" before the first operation after a Join)."""
        t = self._transport
        return t.name if t is not None else ""

    @property
    def uses_shm(self) -> bool:
        """Whether tensors travel through same-host shared memory now (negotiated at Join, and
        off after the server could not use this client's segment)."""
        return self._payloads.shm_ok

    @property
    def pull_allocations(self) -> int:
        """How many pulls allocated memory for their weights; the others reused the memory of
        an earlier pull that nothing referred to any more."""
        return self._payloads.allocated

    # ----------------------------------------------------------- transports
    def _connect(self) -> None:
        """A new channel, and a transport picked again at the next operation."""
        self._drop_transport()
        if self._channel is not None:
            self._channel.close()
        self._channel = open_channel(self.target, self._tls, CLIENT_OPTIONS)
        self._stub = pb_grpc.ParameterServerStub(self._channel)
        self._unary = UnaryTransport(self._channel, self._metadata, self._payloads, self.chunk_bytes)

    def _drop_transport(self) -> None:
        if self._transport is not None:
            self._transport.close()
            self._transport = None

    def _dog(self) -> Watchdog:
        if self._watchdog is None:
            self._watchdog = Watchdog()
        return self._watchdog

    def _choose(self) -> Transport:
        """The first transport of TRANSPORTS that this client uses and the last Join offered."""
        info, host = self.info, tcp_host(self.target)
        p, chunk = self._payloads, self.chunk_bytes
        for name in TRANSPORTS:
            if name in self._skip or (name != "unary" and not self.use_session):
                continue
            if name == "local" and self.use_local_session and p.shm_ok and info and info.session_socket:
                path = info.session_socket
                return SessionTransport(name, lambda: LocalSession(path, self._token, self.timeout, self._dog()),
                                        p, chunk, route=path)
            if name == "tcp" and self.use_tcp_session and info and info.session_port and host:
                port = info.session_port
                # Connecting is quick or hopeless (a port not published, a firewall dropping SYNs):
                # a short limit, so that a worker behind one falls back in seconds, not minutes.
                return SessionTransport(name, lambda: TcpSession(host, port, self._token, min(self.timeout, 5.0),
                                                                 self._dog()), p, chunk, route=f"{host}:{port}")
            if name == "stream":
                return SessionTransport(name, lambda: Session(self._channel, self._metadata, self._dog()), p, chunk)
        return self._unary

    def _on_transport(self, op: Callable[[Transport], T]) -> T:
        """Run `op` on the chosen transport if this thread can have it, else on the unary calls.

        A session carries one operation at a time (answers come back in order): a thread that
        finds it busy (another thread waiting in pull() at the barrier, say) uses the unary calls.
        """
        if not self._lock.acquire(blocking=False):
            return op(self._unary)
        try:
            if self._transport is None:
                self._transport = self._choose()
            return op(self._transport)
        finally:
            self._lock.release()

    def _degrade(self, e: RlpsClientError) -> bool:
        """Whether an error means a lesser way to try the same call again at once (no retry used):
        a transport that cannot be reached, a server without the Session call, a server that
        cannot use this worker's shared memory. Every fallback of the client is decided here."""
        gone = e.transport if isinstance(e, TransportUnreachable) else (
            "stream" if e.code == grpc.StatusCode.UNIMPLEMENTED and self.transport == "stream" else "")
        if gone:
            log.info("%s: taking the next transport", e.details if gone != "stream" else
                     "server has no Session call")
            self._skip.add(gone)
            if self.transport == gone and self._lock.acquire(blocking=False):  # not under another thread
                try:
                    self._drop_transport()
                finally:
                    self._lock.release()
            return True
        if e.reason in ("shm_unavailable", "shm_not_negotiated") and self._payloads.shm_ok:
            self._payloads.shm_off(f"server cannot map this worker's segment ({e.details})")
            return True
        return False

    def cancel(self) -> None:
        """Cancel the calls in flight and refuse new ones (leave() still works).

        Safe to call from a signal handler: a blocked pull or push returns at once
        with CANCELLED instead of the handler raising inside gRPC's wait.
        """
        self._cancelled = True
        self._unary.cancel()
        if self._transport is not None:
            self._transport.cancel()

    def close(self) -> None:
        self._drop_transport()
        if self._channel is not None:
            self._channel.close()
            self._channel = None
        self._payloads.close()

    def __del__(self) -> None:
        try:
            self._payloads.close()  # never leave a segment in /dev/shm behind
        except Exception:
            pass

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
            except (RlpsClientError, grpc.RpcError) as caught:
                e = caught if isinstance(caught, RlpsClientError) else from_rpc(caught)
            if self._degrade(e):
                continue
            if (e.code == grpc.StatusCode.UNAVAILABLE or (retry_deadline and e.code == grpc.StatusCode.DEADLINE_EXCEEDED)) \
                    and attempt < self.retries:
                log.info("server unavailable (%s); retry in %.1fs", e.details, delay)
                time.sleep(delay * (0.5 + random.random()))
                delay = min(delay * 2, 5.0)
                if attempt >= 1:
                    self._connect()
                attempt += 1
                continue
            if e.code == grpc.StatusCode.NOT_FOUND and rejoin and not rejoined and self.worker_id:
                log.info("server does not know %s (restarted?): joining again", self.worker_id)
                info = self._call(self._join_once, rejoin=False)
                rejoined = True
                if rejoined_hook is not None:
                    rejoined_hook()
                if self.on_rejoin is not None:
                    self.on_rejoin(info)
                continue
            raise e from None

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
        self._payloads.shm_ok = resp.shm
        self.info = JoinInfo.from_proto(resp)
        self._skip.clear()
        if self._lock.acquire(blocking=False):
            try:  # e.g. after a server restart: a new socket, or back from the Session call to one
                if self._transport is not None and self._transport.route != self._choose().route:
                    self._drop_transport()
            finally:
                self._lock.release()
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
            request = pb.PullRequest(worker_id=self.worker_id or "", min_version=want[0], shm=self._payloads.shm_ok)
            return self._on_transport(lambda t: t.pull(request, deadline))

        return self._call(once, rejoined_hook=after_rejoin)

    def _prepare(self, tensors: Mapping[str, object], meta: dict) -> Callable[[], tuple[pb.PushHeader, list]]:
        """The push's header and byte views, built again for each attempt (the shared-memory
        staging may change between them)."""
        if self.worker_id is None:
            raise RuntimeError("join() first")
        specs = self._join_specs or specs_of(tensors)
        views = payload_views(specs, tensors)
        worker_id = self.worker_id
        return lambda: (self._payloads.header(worker_id, specs=specs, views=views, **meta), views)

    def push(self, version: int, tensors: Mapping[str, object], *, reward: float = 0.0, loss: float = 0.0,
             num_samples: int = 0, kind: str = "gradient", env_steps: int = 0,
             metrics: Mapping[str, float] | None = None) -> PushResult:
        """Push one update for `version`; safe to retry (the server deduplicates).

        `metrics`: optional diagnostics of the update by name (PushHeader.metrics; at
        most 32, names of at most 64 characters, finite values), averaged per round by
        the server into the round log and TensorBoard.
        """
        build = self._prepare(tensors, dict(version=version, reward=reward, loss=loss, num_samples=num_samples,
                                            kind=kind, env_steps=env_steps, metrics=metrics))

        def once() -> PushResult:
            return self._on_transport(lambda t: t.push(*build(), self.push_timeout))

        try:
            return self._call(once, retry_deadline=True)  # the server deduplicates: retries are safe
        except RlpsClientError as e:
            if e.code == grpc.StatusCode.FAILED_PRECONDITION and not isinstance(e, StalePushError):
                raise StalePushError(e.code, e.details, e.reason) from None
            raise
        finally:
            self._payloads.release_segment()

    def exchange(self, version: int, tensors: Mapping[str, object], *, reward: float = 0.0, loss: float = 0.0,
                 num_samples: int = 0, kind: str = "gradient", env_steps: int = 0,
                 metrics: Mapping[str, float] | None = None, timeout: float | None = None) -> Weights:
        """Push one update for `version` and return the next released weights (one round trip).

        The same as push() then pull(next_version), in one message each way on a session
        (`metrics` as in push()). A stale push raises StalePushError with `weights` set to the
        latest released weights. `timeout` (default push_timeout + pull_timeout) bounds the
        whole call; after DEADLINE_EXCEEDED it is safe to call again (the server
        deduplicates the push).
        """
        build = self._prepare(tensors, dict(version=version, reward=reward, loss=loss, num_samples=num_samples,
                                            kind=kind, env_steps=env_steps, metrics=metrics))
        deadline = timeout if timeout is not None else self.push_timeout + self.pull_timeout

        def once() -> Weights:
            return self._on_transport(lambda t: t.exchange(*build(), deadline))

        # Not retried on DEADLINE_EXCEEDED: the deadline bounds the wait at the barrier too.
        try:
            return self._call(once)
        finally:
            self._payloads.release_segment()

    def propose_initial(self, tensors: Mapping[str, object]) -> bool:
        """Offer initial weights; True if they became the run's (first writer wins)."""
        return not self.push(0, tensors, kind="initial").duplicate
