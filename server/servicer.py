"""The gRPC servicer: a thin layer that maps messages to the core and refusals to status codes.

It reads the push header under its own timeout, turns the remaining stream
into plain bytes for the core, and converts the core's dataclasses into
rlps.v1 messages. The bearer token, call metrics and the status of a refusal
are the interceptor's (`rlps.server.interceptor`), once for every method. No
barrier or aggregation logic lives here.
"""

from __future__ import annotations

import asyncio
import functools
import time
from typing import AsyncIterator, Callable, Protocol

import grpc

from rlps.framing import Encoded, chunk_data, chunk_decoder, encode_chunk
from rlps.server import errors
from rlps.server.core import ParameterServerCore
from rlps.server.messages import (
    Undecodable,
    ack_proto,
    decoded,
    exchanged,
    joined_proto,
    pull_chunk,
    session_decoder,
    session_error,
    status_of,
    status_proto,
    tolerant,
    weights_message,
)
from rlps.server.metrics import CallMetrics
from rlps.server.released import Released
from rlps.tuning import PULL_STREAMS
from rlps.v1 import parameter_server_pb2 as pb
from rlps.v1 import parameter_server_pb2_grpc as pb_grpc
from rlps.wire import DEFAULT_CHUNK_BYTES, INLINE_LIMIT


class DirectWriter(Protocol):
    """A socket session's synchronous write side (server/frames.FrameReader)."""

    def writable_now(self) -> bool:
        """True if an answer written now goes to the socket without waiting."""

    def write_now(self, item: Encoded) -> None:
        """Write one answer now (only after writable_now())."""

    def land(self, dest: memoryview | None) -> None:
        """Read the next large data chunk straight into `dest` (None: no more, and a chunk
        still arriving is moved to memory of its own, so `dest` may be reused at once)."""


class PushData:
    """A session push's data chunks: exactly `expect` bytes, each within the header timeout.
    `land` (a socket session's, else None) lets the core read a chunk straight into its
    staging buffer instead of copying it there."""

    def __init__(self, servicer: "ParameterServerServicer", stream, expect: int,
                 direct: DirectWriter | None = None):
        self._servicer, self._stream, self.expect, self.got = servicer, stream, expect, 0
        self.land = getattr(direct, "land", None)

    def __aiter__(self) -> "PushData":
        return self

    async def __anext__(self) -> memoryview:
        if self.got >= self.expect:
            raise StopAsyncIteration
        chunk = await self._servicer._next_data(self._stream)
        if chunk is None:
            raise errors.StreamCut(f"session ended after {self.got} of {self.expect} bytes of a push")
        self.got += len(chunk)
        return chunk


class ParameterServerServicer(pb_grpc.ParameterServerServicer):
    def __init__(self, core: ParameterServerCore, calls: CallMetrics | None = None,
                 chunk_bytes: int = DEFAULT_CHUNK_BYTES):
        self.core = core
        self.metrics = core.metrics
        #: Counts the pushes and pulls inside Session streams (the interceptor counts whole calls).
        self.calls = calls or CallMetrics(core.metrics)
        self.chunk_bytes = chunk_bytes
        #: The local-session socket offered to same-host workers (server/socket_sessions.py); "" none.
        self.local_socket = ""
        #: The TCP session port offered to every worker (server/socket_sessions.py); 0 none.
        self.session_port = 0
        # Every streaming pull keeps a chunk or two queued in gRPC until the worker's
        # window takes them: 256 pulls at once would hold the model several times over.
        # A few at a time keep memory flat in k and still fill the link.
        self._streaming = asyncio.Semaphore(PULL_STREAMS)

    # ------------------------------------------------------------------- calls
    async def Join(self, request: pb.JoinRequest, context) -> pb.JoinResponse:
        request = decoded(request)
        joined = self.core.join(request.name, request.tensors,
                                request.shm_probe if request.HasField("shm_probe") else None, request.shm_token)
        resp = joined_proto(joined, self.core)
        if resp.shm and self.local_socket:
            resp.session_socket = self.local_socket
        resp.session_port = self.session_port
        return resp

    async def Leave(self, request: pb.LeaveRequest, context) -> pb.LeaveResponse:
        request = decoded(request)
        self.core.leave(request.worker_id)
        return pb.LeaveResponse()

    async def GetStatus(self, request: pb.StatusRequest, context) -> pb.StatusResponse:
        decoded(request)
        return status_proto(self.core.status(), self.core)

    async def PushGradient(self, request_iterator: AsyncIterator[pb.PushChunk], context) -> pb.PushResponse:
        stream = request_iterator.__aiter__()
        try:
            first = await asyncio.wait_for(stream.__anext__(), self.core.settings.header_timeout)
        except asyncio.TimeoutError:
            raise errors.HeaderTimeout(
                f"no push header within {self.core.settings.header_timeout:g} s") from None
        except StopAsyncIteration:
            raise errors.InvalidUpdate("empty push stream: the first message must be a PushHeader",
                                       "no_header") from None
        first = decoded(first)
        if chunk_data(first) is not None or first.WhichOneof("payload") != "header":
            raise errors.InvalidUpdate("the first message of a push must be a PushHeader", "no_header")

        async def data() -> AsyncIterator[memoryview]:
            while (chunk := await self._next_data(stream)) is not None:
                yield chunk

        return ack_proto(await self.core.push(first.header, data()))

    async def _next_data(self, stream) -> memoryview | None:
        """The next data chunk of a push, None at the end of the stream.

        A push that stalls mid-stream would hold a staging buffer and the round:
        each chunk must arrive within the header timeout, and within the barrier
        timeout (a stalled push is a straggler)."""
        limit = min(self.core.settings.header_timeout, self.core.settings.barrier_timeout)
        try:
            msg = await asyncio.wait_for(stream.__anext__(), limit)
        except StopAsyncIteration:
            return None
        except asyncio.TimeoutError:
            raise errors.HeaderTimeout(f"push stalled: no data for {limit:g} s") from None
        chunk = chunk_data(decoded(msg))
        if chunk is None:
            raise errors.InvalidUpdate("a second header inside one push", "invalid")
        return chunk

    async def PullWeights(self, request: pb.PullRequest, context) -> AsyncIterator[pb.PullChunk]:
        request = decoded(request)
        released = await self.core.released_version(request.min_version, request.worker_id)
        async for item in self._weights(released, request, pull_chunk, b"pull"):
            yield item

    async def _weights(self, released: Released, request: pb.PullRequest, wrap, key: bytes) -> AsyncIterator:
        """A released version as a header plus data chunks, or one message naming its
        shared-memory slot (worker negotiated shared memory) or carrying it inline."""
        encoded, mode = self._header(released, request, wrap, key)
        self._count_shm(mode, released)
        yield encoded
        if mode != "stream":
            return
        slot = await self._stream_slot()
        released.hold()  # the slot is not reused while this pull streams from it
        try:
            view, step = released.view, self.chunk_bytes
            for pos in range(0, len(view), step):
                yield view[pos:pos + step]  # encode_chunk writes it as a data message
        finally:
            released.drop()
            if slot:
                self._streaming.release()

    def _header(self, released: Released, request: pb.PullRequest, wrap, key: bytes) -> tuple[Encoded, str]:
        """The first message of a pull and how the bytes travel: "shm", "inline" (the whole
        answer is this message) or "stream" (data chunks follow).

        `wrap(header)` is the message around the header; `key` names that wrapping.
        Every worker of a version gets the same header, so it is serialized once."""
        ref = released.shm_ref() if request.shm and self.core.uses_shm(request.worker_id) else None
        mode = "shm" if ref else "inline" if request.inline and len(released.view) <= INLINE_LIMIT else "stream"
        encoded = released.encoded.get((mode, key))
        if encoded is None:
            header = pb.PullHeader(version=released.version, tensors=released.tensor_protos(),
                                   total_bytes=len(released.view))
            if ref is not None:
                header.shm.CopyFrom(ref)
            elif mode == "inline":
                header.data = released.inline()
            encoded = Encoded(wrap(header).SerializeToString())
            if len(released.encoded) < 8:
                released.encoded[mode, key] = encoded
        return encoded, mode

    def _count_shm(self, mode: str, released: Released) -> None:
        if mode == "shm":
            self.metrics.shm_bytes.labels("pull").inc(len(released.view))

    async def _stream_slot(self) -> bool:
        """Wait for one of the PULL_STREAMS turns to stream. A worker that stops reading
        holds its turn until its deadline or keepalive ends the call; so that such
        workers cannot stall every pull, a pull that waited the header timeout streams
        anyway (False: without a turn)."""
        try:
            await asyncio.wait_for(self._streaming.acquire(), self.core.settings.header_timeout)
            return True
        except asyncio.TimeoutError:
            return False

    # ------------------------------------------------------------------ session
    async def Session(self, request_iterator: AsyncIterator, context,
                      direct: DirectWriter | None = None) -> AsyncIterator:
        """One worker's long-lived stream: pushes, pulls and exchanges, answered in order.

        A refused operation is answered with a SessionError and the stream goes on;
        a broken stream (a push cut off or stalled) raises, and the interceptor ends
        the call with the refusal's status. `direct`: a socket session's write side, for
        answers written at the release itself (`session_pull`)."""
        stream = request_iterator.__aiter__()
        self.metrics.sessions_open.inc()
        try:
            while True:
                try:
                    msg = await stream.__anext__()
                except StopAsyncIteration:
                    return
                if isinstance(msg, Undecodable):  # refused like an unknown kind: the session goes on
                    e = errors.InvalidUpdate(f"malformed message: {msg.error}", "malformed")
                    self.calls.reject(e.reason)
                    yield session_error(e)
                    continue
                kind = msg.WhichOneof("payload") if chunk_data(msg) is None else "data"
                if kind == "push":
                    yield await self._session_push(msg.push, stream, direct)
                elif kind == "exchange":
                    header = msg.exchange
                    answer = await self._session_push(header, stream, direct)
                    accepted = answer.WhichOneof("payload") == "ack"
                    if not accepted:
                        yield answer
                    # The weights come in shared memory when this worker negotiated it.
                    pull = pb.PullRequest(worker_id=header.worker_id, shm=True, inline=True,
                                          min_version=answer.ack.next_version if accepted else 0)
                    if accepted:
                        wrap = functools.partial(exchanged, answer.ack)
                        key = b"exchanged" + answer.ack.SerializeToString()
                    else:
                        wrap, key = weights_message, b"weights"
                    async for item in self.session_pull(pull, wrap, key, direct):
                        yield item
                elif kind == "pull":
                    async for item in self.session_pull(msg.pull, direct=direct):
                        yield item
                else:
                    e = errors.InvalidUpdate("a session message must be push, pull or exchange", "invalid")
                    self.calls.reject(e.reason)
                    yield session_error(e)
        finally:
            self.metrics.sessions_open.dec()

    async def _session_push(self, header: pb.PushHeader, stream,
                            direct: DirectWriter | None = None) -> pb.SessionResponse:
        """One push inside a session: exactly total_bytes of data follow (none for shared memory)."""
        t0, code = time.monotonic(), grpc.StatusCode.OK
        data = PushData(self, stream, 0 if header.HasField("shm") or header.data else header.total_bytes, direct)
        try:
            if not (header.HasField("shm") or header.data or header.total_bytes):
                raise errors.InvalidUpdate("a push in a session must declare total_bytes", "wrong_length")
            answer = pb.SessionResponse(ack=ack_proto(await self.core.push(header, data)))
        except (errors.StreamCut, errors.HeaderTimeout) as e:
            code = status_of(e)  # the stream broke: the interceptor refuses the whole call
            raise
        except errors.Refused as e:
            code = status_of(e)
            self.calls.reject(e.reason)
            answer = session_error(e)
        except asyncio.CancelledError:
            code = grpc.StatusCode.CANCELLED
            self.calls.reject(errors.StreamCut.reason)  # the client went away mid-push
            raise
        finally:
            self.calls.count("PushGradient", code, t0)
        async for _ in data:  # the rest of a refused push's bytes
            pass
        return answer

    async def session_pull(self, request: pb.PullRequest, wrap=None, key: bytes = b"weights",
                            direct: DirectWriter | None = None) -> AsyncIterator:
        """A pull inside a session. With `direct` (a socket session's), an answer that is one
        message (shared memory, inline) is written at the release itself, right after the
        answers of the workers that waited before this one, and nothing is yielded: the
        round's k answers go out back to back instead of one per waking task."""
        t0, code = time.monotonic(), grpc.StatusCode.OK
        wrap = wrap or weights_message
        answered = False

        def at_release(released: Released) -> Callable[[], None] | None:
            nonlocal answered
            assert direct is not None  # at_release is only given with a direct writer
            encoded, mode = self._header(released, request, wrap, key)
            if mode == "stream" or not direct.writable_now():
                return None  # answered when this task wakes
            self._count_shm(mode, released)  # counted before the worker can read its answer
            self.calls.count("PullWeights", code, t0)
            answered = True  # last: whatever raised before it leaves the answer to this task
            return functools.partial(direct.write_now, encoded)

        try:
            try:
                released = await self.core.released_version(request.min_version, request.worker_id,
                                                            at_release if direct else None)
            except errors.Refused as e:
                code = status_of(e)
                self.calls.reject(e.reason)
                yield session_error(e)
                return
            if answered:
                return
            async for item in self._weights(released, request, wrap, key):
                yield item
        finally:
            if not answered:
                self.calls.count("PullWeights", code, t0)


def add_to_server(servicer: ParameterServerServicer, server: grpc.aio.Server,
                  methods: dict | None = None) -> None:
    """Register the service (all of `handlers`, or the given subset of them)."""
    name = pb.DESCRIPTOR.services_by_name["ParameterServer"].full_name
    server.add_generic_rpc_handlers(
        (grpc.method_handlers_generic_handler(name, methods if methods is not None else handlers(servicer)),))


def handlers(servicer: ParameterServerServicer) -> dict[str, grpc.RpcMethodHandler]:
    """The service's methods, with the fast chunk codec on the streaming calls.

    Wire-compatible with the generated code: the same method names and message
    encodings, only fewer copies (rlps.framing.encode_chunk / chunk_decoder).
    """
    return {
        "Join": grpc.unary_unary_rpc_method_handler(
            servicer.Join, request_deserializer=tolerant(pb.JoinRequest.FromString),
            response_serializer=pb.JoinResponse.SerializeToString),
        "Leave": grpc.unary_unary_rpc_method_handler(
            servicer.Leave, request_deserializer=tolerant(pb.LeaveRequest.FromString),
            response_serializer=pb.LeaveResponse.SerializeToString),
        "GetStatus": grpc.unary_unary_rpc_method_handler(
            servicer.GetStatus, request_deserializer=tolerant(pb.StatusRequest.FromString),
            response_serializer=pb.StatusResponse.SerializeToString),
        "PushGradient": grpc.stream_unary_rpc_method_handler(
            servicer.PushGradient, request_deserializer=tolerant(chunk_decoder(pb.PushChunk)),
            response_serializer=pb.PushResponse.SerializeToString),
        "PullWeights": grpc.unary_stream_rpc_method_handler(
            servicer.PullWeights, request_deserializer=tolerant(pb.PullRequest.FromString),
            response_serializer=encode_chunk),
        "Session": grpc.stream_stream_rpc_method_handler(
            servicer.Session, request_deserializer=session_decoder(),
            response_serializer=encode_chunk),
    }
