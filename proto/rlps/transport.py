"""How the client's pushes and pulls travel: one interface, one implementation per transport.

The client picks one at Join from what the server offered (ParameterServerClient.choose):

- "local": a socket session on the server's local Unix socket (same host, with shared memory);
- "tcp": a socket session on the server's session port (a server without TLS);
- "stream": the gRPC Session stream, where neither socket can be had (TLS, a port not published);
- "unary": PushGradient and PullWeights, one call each (servers without Session, and any
  thread that finds the session busy with another thread's operation).

The three session transports send the same messages (rlps.session); each operation waits for
its answers under its own deadline. Every error is an RlpsClientError.
"""

from __future__ import annotations

import time
from typing import Any, Callable, Protocol

import grpc

from rlps.errors import RlpsClientError, StalePushError, Unavailable
from rlps.framing import chunk_data, chunk_decoder, encode_chunk
from rlps.payload import Payloads, PushResult, Weights, session_messages, unary_messages
from rlps.session import SocketSession, from_rpc, refusal
from rlps.v1 import parameter_server_pb2 as pb


class TransportUnreachable(Unavailable):
    """A session transport's socket could not be opened: the client takes the next transport."""

    def __init__(self, transport: str, why: str):
        super().__init__(grpc.StatusCode.UNAVAILABLE, f"{transport} session: {why}")
        self.transport = transport


def _stale(e: RlpsClientError) -> bool:
    """A refused push after which the server sends the latest weights (an exchange's stale push)."""
    return e.code == grpc.StatusCode.FAILED_PRECONDITION and e.reason != "shm_unavailable"


class Transport(Protocol):
    """What the client needs of a transport. `push` and `exchange` take a built header."""

    name: str
    #: Where it goes (a socket's path, host:port): a Join that offers another one replaces it.
    route: str

    def push(self, header: pb.PushHeader, views: list[memoryview], deadline: float) -> PushResult: ...

    def pull(self, request: pb.PullRequest, deadline: float) -> Weights: ...

    def exchange(self, header: pb.PushHeader, views: list[memoryview], deadline: float) -> Weights:
        """The push, then the weights it released; a stale push raises StalePushError with the
        latest weights in `weights`."""
        ...

    def cancel(self) -> None: ...

    def close(self) -> None: ...


class SessionTransport:
    """One session at a time (opened by `opener`, opened again after it closed); one operation
    at a time on it (the client's lock), each under its own deadline."""

    def __init__(self, name: str, opener: Callable[[], Any], payloads: Payloads, chunk_bytes: int,
                 route: str = ""):
        self.name, self._opener, self._payloads, self._chunk_bytes = name, opener, payloads, chunk_bytes
        self.route = route or name
        self._session: Any = None

    def _run(self, op: Callable[[Any], Any], deadline: float) -> Any:
        if self._session is None or self._session.closed:
            try:
                self._session = self._opener()
            except OSError as e:  # another mount namespace, a port not published, a server gone
                raise TransportUnreachable(self.name, str(e)) from None
        sess = self._session
        sess.arm(deadline)
        try:
            return op(sess)
        finally:
            sess.disarm()

    @staticmethod
    def _answer(sess: Any, want: str) -> Any:
        msg = sess.recv()
        kind = "data" if isinstance(msg, memoryview) else msg.WhichOneof("payload")
        if kind == "error":
            raise refusal(msg.error)
        if kind != want:
            sess.close()
            raise RlpsClientError(grpc.StatusCode.INTERNAL, f"session answered {kind}, expected {want}")
        return getattr(msg, want)

    def push(self, header: pb.PushHeader, views: list[memoryview], deadline: float) -> PushResult:
        def op(sess: Any) -> PushResult:
            session_messages(sess, "push", header, views, self._chunk_bytes)
            return PushResult.of(self._answer(sess, "ack"))

        return self._run(op, deadline)

    def pull(self, request: pb.PullRequest, deadline: float) -> Weights:
        request.inline = True

        def op(sess: Any) -> Weights:
            sess.send(pb.SessionRequest(pull=request))
            return self._read_weights(sess, self._answer(sess, "weights"), request.worker_id)

        return self._run(op, deadline)

    def exchange(self, header: pb.PushHeader, views: list[memoryview], deadline: float) -> Weights:
        def op(sess: Any) -> Weights:
            session_messages(sess, "exchange", header, views, self._chunk_bytes)
            try:
                done = self._answer(sess, "exchanged")
            except RlpsClientError as e:
                if sess.closed:
                    raise
                # The server follows a refusal with the latest weights (stale) or an error.
                msg = sess.recv()
                if isinstance(msg, memoryview) or msg.WhichOneof("payload") != "weights":
                    raise
                latest = self._read_weights(sess, msg.weights, header.worker_id)  # read in any case
                if not _stale(e):
                    raise
                stale = StalePushError(e.code, e.details, e.reason)
                stale.weights = latest
                raise stale from None
            w = self._read_weights(sess, done.weights, header.worker_id)
            w.pushed = PushResult.of(done.ack)
            return w

        return self._run(op, deadline)

    def _read_weights(self, sess: Any, header: pb.PullHeader, worker_id: str) -> Weights:
        """The weights a header announces: inline, from shared memory, or the data messages after it."""
        p = self._payloads
        data = header.data if header.total_bytes else b""  # each read of the field is a copy
        if data:  # inline: copied into a pull buffer (writable arrays, like every pull)
            buf = p.buffer(len(data))
            buf[:] = data
            return p.weights(header, buf)
        if header.HasField("shm"):
            got = p.read_shm(header)
            if got is not None:
                return got
            # The slot was overwritten while we read (we were slow): take the latest by stream.
            sess.send(pb.SessionRequest(pull=pb.PullRequest(worker_id=worker_id, min_version=0)))
            header = self._answer(sess, "weights")
        buf = p.buffer(header.total_bytes)
        view, pos = memoryview(buf), 0
        direct = isinstance(sess, SocketSession)
        while pos < header.total_bytes:
            if direct:  # the payload read straight into the buffer
                got_n = sess.recv_into(view[pos:])
                if isinstance(got_n, int):
                    pos += got_n
                    continue
                chunk = got_n
            else:
                chunk = sess.recv()
            part = chunk_data(chunk) if not isinstance(chunk, memoryview) else chunk
            if part is None:
                raise RlpsClientError(grpc.StatusCode.DATA_LOSS, "weights ended early in the session")
            view[pos:pos + len(part)] = part
            pos += len(part)
        return p.weights(header, buf)

    def cancel(self) -> None:
        if self._session is not None:
            self._session.cancel()

    def close(self) -> None:
        if self._session is not None:
            self._session.close()
            self._session = None

    @property
    def session(self) -> Any:
        """The open session, if any (tests look at its socket's options)."""
        return self._session


class UnaryTransport:
    """PushGradient and PullWeights: safe to share between threads, as gRPC calls are."""

    name = route = "unary"

    def __init__(self, channel: grpc.Channel, metadata: tuple, payloads: Payloads, chunk_bytes: int):
        self._metadata, self._payloads, self._chunk_bytes = metadata, payloads, chunk_bytes
        self._inflight: set = set()
        # The two streaming calls use the fast chunk codec (wire-compatible, fewer copies).
        self._push = channel.stream_unary(
            "/rlps.v1.ParameterServer/PushGradient", request_serializer=encode_chunk,
            response_deserializer=pb.PushResponse.FromString)
        self._pull = channel.unary_stream(
            "/rlps.v1.ParameterServer/PullWeights", request_serializer=pb.PullRequest.SerializeToString,
            response_deserializer=chunk_decoder(pb.PullChunk))

    def push(self, header: pb.PushHeader, views: list[memoryview], deadline: float) -> PushResult:
        fut = self._push.future(unary_messages(header, views, self._chunk_bytes), timeout=deadline,
                                metadata=self._metadata)
        self._inflight.add(fut)
        try:
            return PushResult.of(fut.result())
        except grpc.FutureCancelledError:
            raise RlpsClientError(grpc.StatusCode.CANCELLED, "the push was cancelled") from None
        except grpc.RpcError as e:
            raise from_rpc(e) from None
        finally:
            self._inflight.discard(fut)

    def pull(self, request: pb.PullRequest, deadline: float) -> Weights:
        try:
            return self._pull_once(request, deadline)
        except grpc.RpcError as e:
            raise from_rpc(e) from None

    def _pull_once(self, request: pb.PullRequest, deadline: float) -> Weights:
        stream = self._pull(request, timeout=deadline, metadata=self._metadata)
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
                        got = self._payloads.read_shm(header)
                        if got is not None:
                            return got
                        latest = pb.PullRequest(worker_id=request.worker_id, min_version=0,
                                                shm=self._payloads.shm_ok)
                        return self._pull_once(latest, deadline)
                    buf = self._payloads.buffer(header.total_bytes)
                else:
                    n = len(data)
                    buf[pos:pos + n] = data
                    pos += n
        finally:
            self._inflight.discard(stream)
        if header is None or pos != header.total_bytes:
            raise RlpsClientError(grpc.StatusCode.DATA_LOSS,
                                  f"pull ended after {pos} bytes of {header.total_bytes if header else '?'}")
        return self._payloads.weights(header, buf)

    def exchange(self, header: pb.PushHeader, views: list[memoryview], deadline: float) -> Weights:
        end = time.monotonic() + deadline
        request = pb.PullRequest(worker_id=header.worker_id, shm=self._payloads.shm_ok)
        try:
            pushed = self.push(header, views, deadline)
        except RlpsClientError as e:
            if not _stale(e):
                raise
            stale = StalePushError(e.code, e.details, e.reason)
            stale.weights = self.pull(request, max(0.0, end - time.monotonic()))
            raise stale from None
        request.min_version = pushed.next_version
        w = self.pull(request, max(0.0, end - time.monotonic()))
        w.pushed = pushed
        return w

    def cancel(self) -> None:
        for call in list(self._inflight):
            call.cancel()

    def close(self) -> None:
        self.cancel()
