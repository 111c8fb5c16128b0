"""The gRPC servicer: a thin layer that maps messages to the core and refusals to status codes.

It checks the bearer token, times and counts every call, reads the push
header under its own timeout and turns the remaining stream into plain bytes
for the core. No barrier or aggregation logic lives here.
"""

from __future__ import annotations

import asyncio
import functools
import hmac
import time
from typing import AsyncIterator, Iterator

import grpc

from rlps.server import errors
from rlps.server.core import ParameterServerCore
from rlps.server.released import Released
from rlps.v1 import parameter_server_pb2 as pb
from rlps.v1 import parameter_server_pb2_grpc as pb_grpc
from rlps.wire import DEFAULT_CHUNK_BYTES, INLINE_LIMIT, Encoded, chunk_data, chunk_decoder, encode_chunk


def _handled(method: str, streaming_response: bool = False):
    """Wrap a servicer method: auth, metrics, and Refused -> status code."""

    def deco(fn):
        if streaming_response:
            @functools.wraps(fn)
            async def gen_wrapper(self, request, context):
                t0, code = time.monotonic(), grpc.StatusCode.OK
                try:
                    self._authorize(context)
                    async for item in fn(self, request, context):
                        yield item
                except errors.Refused as e:
                    code = e.code
                    self._reject(e, context)
                    await context.abort(e.code, str(e))
                except asyncio.CancelledError:
                    code = grpc.StatusCode.CANCELLED
                    raise
                finally:
                    self._count(method, code, t0)
            return gen_wrapper

        @functools.wraps(fn)
        async def wrapper(self, request, context):
            t0, code = time.monotonic(), grpc.StatusCode.OK
            try:
                self._authorize(context)
                return await fn(self, request, context)
            except errors.Refused as e:
                code = e.code
                self._reject(e, context)
                await context.abort(e.code, str(e))
            except asyncio.CancelledError:
                code = grpc.StatusCode.CANCELLED
                if method == "PushGradient":
                    self._reject(errors.StreamCut("stream cut off mid-push"))
                raise
            finally:
                self._count(method, code, t0)
        return wrapper

    return deco


class ParameterServerServicer(pb_grpc.ParameterServerServicer):
    def __init__(self, core: ParameterServerCore, token: str | None = None,
                 chunk_bytes: int = DEFAULT_CHUNK_BYTES):
        self.core = core
        self.metrics = core.metrics
        self._expected = f"Bearer {token}".encode() if token else None
        self.chunk_bytes = chunk_bytes
        self._children: dict = {}

    # ------------------------------------------------------------------ helpers
    def _authorize(self, context: grpc.aio.ServicerContext) -> None:
        if self._expected is None:
            return
        got = dict(context.invocation_metadata() or ()).get("authorization")
        if got is None:
            raise errors.Unauthenticated("missing bearer token (metadata 'authorization: Bearer <token>')")
        if not hmac.compare_digest(got.encode(), self._expected):
            raise errors.Unauthenticated("wrong bearer token")

    def _reject(self, e: errors.Refused, context=None) -> None:
        self.metrics.rejected.labels(e.reason).inc()
        if context is not None:  # machine-readable reason for clients: trailing metadata rlps-reason
            context.set_trailing_metadata((("rlps-reason", e.reason),))

    def _count(self, method: str, code: grpc.StatusCode, t0: float) -> None:
        key = (method, code)
        children = self._children.get(key)
        if children is None:  # labels() takes a lock and builds a key: once per (method, code)
            children = self._children[key] = (self.metrics.grpc_requests.labels(method, code.name),
                                              self.metrics.grpc_latency.labels(method))
        children[0].inc()
        children[1].observe(time.monotonic() - t0)

    # ------------------------------------------------------------------- calls
    @_handled("Join")
    async def Join(self, request: pb.JoinRequest, context) -> pb.JoinResponse:
        return self.core.join(request.name, request.tensors,
                              request.shm_probe if request.HasField("shm_probe") else None, request.shm_token)

    @_handled("Leave")
    async def Leave(self, request: pb.LeaveRequest, context) -> pb.LeaveResponse:
        self.core.leave(request.worker_id)
        return pb.LeaveResponse()

    @_handled("GetStatus")
    async def GetStatus(self, request: pb.StatusRequest, context) -> pb.StatusResponse:
        return self.core.status()

    @_handled("PushGradient")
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
        if chunk_data(first) is not None or first.WhichOneof("payload") != "header":
            raise errors.InvalidUpdate("the first message of a push must be a PushHeader", "no_header")

        async def data() -> AsyncIterator[memoryview]:
            while (chunk := await self._next_data(stream)) is not None:
                yield chunk

        return await self.core.push(first.header, data())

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
        chunk = chunk_data(msg)
        if chunk is None:
            raise errors.InvalidUpdate("a second header inside one push", "invalid")
        return chunk

    @_handled("PullWeights", streaming_response=True)
    async def PullWeights(self, request: pb.PullRequest, context) -> AsyncIterator[pb.PullChunk]:
        released = await self.core.released_version(request.min_version, request.worker_id)
        for item in self._weights(released, request, _pull_chunk, b"pull"):
            yield item

    def _weights(self, released: Released, request: pb.PullRequest, wrap, key: bytes) -> Iterator:
        """A released version as a header plus data chunks, or one message naming its
        shared-memory slot (worker negotiated shared memory) or carrying it inline.

        `wrap(header)` is the message around the header; `key` names that wrapping.
        Every worker of a version gets the same header, so it is serialized once."""
        ref = released.shm_ref() if request.shm and self.core.uses_shm(request.worker_id) else None
        mode = "shm" if ref else "inline" if request.inline and len(released.view) <= INLINE_LIMIT else "stream"
        if ref is not None:
            self.metrics.shm_bytes.labels("pull").inc(ref.length)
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
        yield encoded
        if mode != "stream":
            return
        released.hold()  # the slot is not reused while this pull streams from it
        try:
            view, step = released.view, self.chunk_bytes
            for pos in range(0, len(view), step):
                yield view[pos:pos + step]  # encode_chunk writes it as a data message
        finally:
            released.drop()

    # ------------------------------------------------------------------ session
    async def Session(self, request_iterator: AsyncIterator, context) -> AsyncIterator:
        """One worker's long-lived stream: pushes, pulls and exchanges, answered in order."""
        t0 = time.monotonic()
        try:
            self._authorize(context)
        except errors.Refused as e:
            self._reject(e, context)
            self._count("Session", e.code, t0)
            await context.abort(e.code, str(e))
        stream = request_iterator.__aiter__()
        code = grpc.StatusCode.OK
        self.metrics.sessions_open.inc()
        try:
            while True:
                try:
                    msg = await stream.__anext__()
                except StopAsyncIteration:
                    return
                kind = msg.WhichOneof("payload") if chunk_data(msg) is None else "data"
                if kind == "push":
                    yield await self._session_push(msg.push, stream)
                elif kind == "exchange":
                    header = msg.exchange
                    answer = await self._session_push(header, stream)
                    accepted = answer.WhichOneof("payload") == "ack"
                    if not accepted:
                        yield answer
                    # The weights come in shared memory when this worker negotiated it.
                    pull = pb.PullRequest(worker_id=header.worker_id, shm=True, inline=True,
                                          min_version=answer.ack.next_version if accepted else 0)
                    if accepted:
                        wrap = functools.partial(_exchanged, answer.ack)
                        key = b"exchanged" + answer.ack.SerializeToString()
                    else:
                        wrap, key = _weights_message, b"weights"
                    async for item in self._session_pull(pull, wrap, key):
                        yield item
                elif kind == "pull":
                    async for item in self._session_pull(msg.pull):
                        yield item
                else:
                    e = errors.InvalidUpdate("a session message must be push, pull or exchange", "invalid")
                    self._reject(e)
                    yield _session_error(e)
        except errors.Refused as e:  # the stream itself broke (a push cut off or stalled)
            code = e.code
            self._reject(e, context)
            await context.abort(e.code, str(e))
        except asyncio.CancelledError:
            code = grpc.StatusCode.CANCELLED
            raise
        finally:
            self.metrics.sessions_open.dec()
            self._count("Session", code, t0)

    async def _session_push(self, header: pb.PushHeader, stream) -> pb.SessionResponse:
        """One push inside a session: exactly total_bytes of data follow (none for shared memory)."""
        t0, code = time.monotonic(), grpc.StatusCode.OK
        expect = 0 if header.HasField("shm") or header.data else header.total_bytes
        got = 0

        async def data() -> AsyncIterator[memoryview]:
            nonlocal got
            while got < expect:
                chunk = await self._next_data(stream)
                if chunk is None:
                    raise errors.StreamCut(f"session ended after {got} of {expect} bytes of a push")
                got += len(chunk)
                yield chunk

        try:
            if not (header.HasField("shm") or header.data or header.total_bytes):
                raise errors.InvalidUpdate("a push in a session must declare total_bytes", "wrong_length")
            answer = pb.SessionResponse(ack=await self.core.push(header, data()))
        except (errors.StreamCut, errors.HeaderTimeout) as e:
            code = e.code
            raise
        except errors.Refused as e:
            code = e.code
            self._reject(e)
            answer = _session_error(e)
        finally:
            self._count("PushGradient", code, t0)
        async for _ in data():  # the rest of a refused push's bytes
            pass
        return answer

    async def _session_pull(self, request: pb.PullRequest, wrap=None, key: bytes = b"weights") -> AsyncIterator:
        t0, code = time.monotonic(), grpc.StatusCode.OK
        try:
            try:
                released = await self.core.released_version(request.min_version, request.worker_id)
            except errors.Refused as e:
                code = e.code
                self._reject(e)
                yield _session_error(e)
                return
            for item in self._weights(released, request, wrap or _weights_message, key):
                yield item
        finally:
            self._count("PullWeights", code, t0)


def _pull_chunk(header: pb.PullHeader) -> pb.PullChunk:
    return pb.PullChunk(header=header)


def _weights_message(header: pb.PullHeader) -> pb.SessionResponse:
    return pb.SessionResponse(weights=header)


def _exchanged(ack: pb.PushResponse, header: pb.PullHeader) -> pb.SessionResponse:
    return pb.SessionResponse(exchanged=pb.Exchanged(ack=ack, weights=header))


def _session_error(e: errors.Refused) -> pb.SessionResponse:
    return pb.SessionResponse(error=pb.SessionError(code=e.code.value[0], message=str(e), reason=e.reason))


def add_to_server(servicer: ParameterServerServicer, server: grpc.aio.Server,
                  methods: dict | None = None) -> None:
    """Register the service (all of `handlers`, or the given subset of them)."""
    name = pb.DESCRIPTOR.services_by_name["ParameterServer"].full_name
    server.add_generic_rpc_handlers(
        (grpc.method_handlers_generic_handler(name, methods if methods is not None else handlers(servicer)),))


def handlers(servicer: ParameterServerServicer) -> dict[str, grpc.RpcMethodHandler]:
    """The service's methods, with the fast chunk codec on the streaming calls.

    Wire-compatible with the generated code: the same method names and message
    encodings, only fewer copies (rlps.wire.encode_chunk / chunk_decoder).
    """
    return {
        "Join": grpc.unary_unary_rpc_method_handler(
            servicer.Join, request_deserializer=pb.JoinRequest.FromString,
            response_serializer=pb.JoinResponse.SerializeToString),
        "Leave": grpc.unary_unary_rpc_method_handler(
            servicer.Leave, request_deserializer=pb.LeaveRequest.FromString,
            response_serializer=pb.LeaveResponse.SerializeToString),
        "GetStatus": grpc.unary_unary_rpc_method_handler(
            servicer.GetStatus, request_deserializer=pb.StatusRequest.FromString,
            response_serializer=pb.StatusResponse.SerializeToString),
        "PushGradient": grpc.stream_unary_rpc_method_handler(
            servicer.PushGradient, request_deserializer=chunk_decoder(pb.PushChunk),
            response_serializer=pb.PushResponse.SerializeToString),
        "PullWeights": grpc.unary_stream_rpc_method_handler(
            servicer.PullWeights, request_deserializer=pb.PullRequest.FromString,
            response_serializer=encode_chunk),
        "Session": grpc.stream_stream_rpc_method_handler(
            servicer.Session, request_deserializer=chunk_decoder(pb.SessionRequest),
            response_serializer=encode_chunk),
    }
