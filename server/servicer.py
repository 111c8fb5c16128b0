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
from typing import AsyncIterator

import grpc

from rlps.server import errors
from rlps.server.core import ParameterServerCore
from rlps.v1 import parameter_server_pb2 as pb
from rlps.v1 import parameter_server_pb2_grpc as pb_grpc
from rlps.wire import DEFAULT_CHUNK_BYTES, chunk_data, chunk_decoder, encode_chunk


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
        self.metrics.grpc_requests.labels(method, code.name).inc()
        self.metrics.grpc_latency.labels(method).observe(time.monotonic() - t0)

    # ------------------------------------------------------------------- calls
    @_handled("Join")
    async def Join(self, request: pb.JoinRequest, context) -> pb.JoinResponse:
        return self.core.join(request.name, request.tensors)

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
            # A push that stalls mid-stream would hold the barrier's staging buffer and
            # the round: each chunk must arrive within the header timeout, and within
            # the barrier timeout (a stalled push is a straggler).
            limit = min(self.core.settings.header_timeout, self.core.settings.barrier_timeout)
            while True:
                try:
                    msg = await asyncio.wait_for(stream.__anext__(), limit)
                except StopAsyncIteration:
                    return
                except asyncio.TimeoutError:
                    raise errors.HeaderTimeout(f"push stalled: no data for {limit:g} s") from None
                chunk = chunk_data(msg)
                if chunk is None:
                    raise errors.InvalidUpdate("a second PushHeader inside one push", "invalid")
                yield chunk

        return await self.core.push(first.header, data())

    @_handled("PullWeights", streaming_response=True)
    async def PullWeights(self, request: pb.PullRequest, context) -> AsyncIterator[pb.PullChunk]:
        version, specs, snapshot = await self.core.pull(request.min_version, request.worker_id)
        yield pb.PullChunk(header=pb.PullHeader(
            version=version, tensors=[s.to_proto() for s in specs], total_bytes=len(snapshot)))
        view = memoryview(snapshot)
        step = self.chunk_bytes
        for pos in range(0, len(snapshot), step):
            yield view[pos:pos + step]  # encode_chunk writes it as a PullChunk.data


def add_to_server(servicer: ParameterServerServicer, server: grpc.aio.Server) -> None:
    """Register the service with the fast chunk codec on the two streaming calls.

    Wire-compatible with the generated code: the same method names and message
    encodings, only fewer copies (rlps.wire.encode_chunk / chunk_decoder).
    """
    handlers = {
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
    }
    name = pb.DESCRIPTOR.services_by_name["ParameterServer"].full_name
    server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(name, handlers),))
