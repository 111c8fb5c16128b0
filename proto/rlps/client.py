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
import uuid
import time
from dataclasses import dataclass
from typing import Callable, Iterable, Iterator, Mapping, TypeVar

import grpc
import numpy as np

from rlps.channel import CLIENT_OPTIONS
from rlps.v1 import parameter_server_pb2 as pb
from rlps.v1 import parameter_server_pb2_grpc as pb_grpc
from rlps.wire import (DEFAULT_CHUNK_BYTES, DTYPE_NAMES, ROLE_NAMES, Spec, chunk_data, chunk_decoder,
                       encode_chunk, iter_chunks, payload_views, specs_of, split)

log = logging.getLogger("rlps.client")
T = TypeVar("T")
_KIND_NAMES = {pb.GRADIENT: "gradient", pb.PARAMETERS: "parameters", pb.INITIAL: "initial"}
_KINDS = {v: k for k, v in _KIND_NAMES.items()}


class RlpsClientError(Exception):
    """A call the server refused; `code` and `details` are the gRPC status."""

    def __init__(self, code: grpc.StatusCode, details: str, reason: str = ""):
        super().__init__(f"{code.name}: {details}")
        #: the server's machine-readable reason (trailing metadata rlps-reason), e.g.
        #: "stale_version", "future_version", "not_initialized", "wrong_shape".
        self.code, self.details, self.reason = code, details, reason


class StalePushError(RlpsClientError):
    """The round this push was for has closed (or is not open yet): pull and carry on."""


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


@dataclass
class Weights:
    version: int
    tensors: dict[str, np.ndarray]


@dataclass(frozen=True)
class PushResult:
    round: int
    next_version: int
    duplicate: bool


class ParameterServerClient:
    def __init__(self, target: str, *, name: str = "", token: str | None = None,
                 root_certificates: bytes | None = None, private_key: bytes | None = None,
                 certificate_chain: bytes | None = None, timeout: float = 30.0, push_timeout: float = 600.0,
                 pull_timeout: float = 600.0, retries: int = 8, chunk_bytes: int = DEFAULT_CHUNK_BYTES):
        self.target = target
        # A name makes Join idempotent: a retried Join whose first answer was lost
        # must not register a second (phantom) worker.
        self.name = name or f"client-{uuid.uuid4().hex[:12]}"
        token = token if token is not None else os.environ.get("RLPS_TOKEN") or None
        self._metadata = (("authorization", f"Bearer {token}"),) if token else ()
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
        if self._channel is not None:
            self._channel.close()
        root, key, chain = self._tls
        if root or chain:
            creds = grpc.ssl_channel_credentials(root, key, chain)
            self._channel = grpc.secure_channel(self.target, creds, options=CLIENT_OPTIONS)
        else:
            self._channel = grpc.insecure_channel(self.target, options=CLIENT_OPTIONS)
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

    def close(self) -> None:
        if self._channel is not None:
            self._channel.close()
            self._channel = None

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
        for attempt in range(self.retries + 1):
            if self._cancelled and fn.__name__ != "_leave_once":
                raise RlpsClientError(grpc.StatusCode.CANCELLED, "the client was cancelled")
            try:
                return fn()
            except grpc.RpcError as e:
                code = e.code()
                retryable = code == grpc.StatusCode.UNAVAILABLE or (
                    retry_deadline and code == grpc.StatusCode.DEADLINE_EXCEEDED)
                if retryable and attempt < self.retries:
                    log.info("server unavailable (%s); retry in %.1fs", e.details(), delay)
                    time.sleep(delay * (0.5 + random.random()))
                    delay = min(delay * 2, 5.0)
                    if attempt >= 1:
                        self._connect()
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
                reason = dict(e.trailing_metadata() or ()).get("rlps-reason", "")
                raise RlpsClientError(code, e.details(), reason) from None
        raise AssertionError("unreachable")

    # ----------------------------------------------------------- membership
    def join(self, tensors: Mapping[str, object] | None = None, statistics: Iterable[str] = ()) -> JoinInfo:
        """Register (again) with the server, proposing the tensor layout of `tensors`."""
        self._join_specs = specs_of(tensors, statistics) if tensors else []
        return self._call(self._join_once, rejoin=False)

    def _join_once(self) -> JoinInfo:
        resp = self._stub.Join(
            pb.JoinRequest(name=self.name, tensors=[s.to_proto() for s in self._join_specs]),
            timeout=self.timeout, metadata=self._metadata)
        self.worker_id = resp.worker_id
        self.name = self.name or resp.worker_id
        self.info = JoinInfo(
            resp.worker_id, resp.worker_index, Settings.from_proto(resp.settings),
            [(t.name, DTYPE_NAMES[t.dtype], tuple(t.shape), ROLE_NAMES[t.role]) for t in resp.tensors],
            resp.needs_initial_weights, resp.version)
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
            stream = self._pull(pb.PullRequest(worker_id=self.worker_id or "", min_version=want[0]),
                                timeout=deadline, metadata=self._metadata)
            header: pb.PullHeader | None = None
            buf = bytearray()
            pos = 0
            self._inflight.add(stream)
            try:
                for msg in stream:
                    data = chunk_data(msg)
                    if data is None:
                        header = msg.header
                        buf = bytearray(header.total_bytes)
                    else:
                        n = len(data)
                        buf[pos:pos + n] = data
                        pos += n
            finally:
                self._inflight.discard(stream)
            if header is None or pos != header.total_bytes:
                raise RlpsClientError(grpc.StatusCode.DATA_LOSS,
                                      f"pull ended after {pos} bytes of {header.total_bytes if header else '?'}")
            specs = [Spec.from_proto(t) for t in header.tensors]
            return Weights(header.version, split(specs, buf))

        return self._call(once, rejoined_hook=after_rejoin)

    def push(self, version: int, tensors: Mapping[str, object], *, reward: float = 0.0, loss: float = 0.0,
             num_samples: int = 0, kind: str = "gradient", env_steps: int = 0) -> PushResult:
        """Push one update for `version`; safe to retry (the server deduplicates)."""
        if self.worker_id is None:
            raise RuntimeError("join() first")
        specs = self._join_specs or specs_of(tensors)
        views = payload_views(specs, tensors)

        def once() -> PushResult:
            header = pb.PushHeader(worker_id=self.worker_id, version=version, reward=float(reward),
                                   loss=float(loss), num_samples=int(num_samples), kind=_KINDS[kind],
                                   tensors=[s.to_proto() for s in specs], env_steps=int(env_steps),
                                   total_bytes=sum(len(v) for v in views))

            def messages() -> Iterator[pb.PushChunk | memoryview | bytes]:
                yield pb.PushChunk(header=header)
                yield from iter_chunks(views, self.chunk_bytes)  # encode_chunk frames them as data chunks

            fut = self._push.future(messages(), timeout=self.push_timeout, metadata=self._metadata)
            self._inflight.add(fut)
            try:
                r = fut.result()
            except grpc.FutureCancelledError:
                raise RlpsClientError(grpc.StatusCode.CANCELLED, "the push was cancelled") from None
            finally:
                self._inflight.discard(fut)
            return PushResult(r.round, r.next_version, r.duplicate)

        try:
            return self._call(once, retry_deadline=True)  # the server deduplicates: retries are safe
        except RlpsClientError as e:
            if e.code == grpc.StatusCode.FAILED_PRECONDITION:
                raise StalePushError(e.code, e.details, e.reason) from None
            raise

    def propose_initial(self, tensors: Mapping[str, object]) -> bool:
        """Offer initial weights; True if they became the run's (first writer wins)."""
        return not self.push(0, tensors, kind="initial").duplicate
