"""Authentication, request metrics and refusal -> status, once for every call.

A `grpc.aio.ServerInterceptor` over the rlps.v1 ParameterServer methods (health
and reflection are left alone: probes carry no token). Every kind of handler
(unary or streaming, either way) is wrapped by the same `_observed` block, so
the methods cannot drift apart in what they count or how they refuse.
"""

from __future__ import annotations

import asyncio
import hmac
import time
from contextlib import asynccontextmanager
from typing import AsyncIterator

import grpc

from rlps.server import errors
from rlps.server.messages import SERVICE_PREFIX, status_of
from rlps.server.metrics import CallMetrics


def check_token(expected: bytes | None, got: str | None) -> errors.Refused | None:
    """The refusal of a call whose `authorization` value `got` is missing or wrong (None: let it in).
    Shared by the gRPC calls and the local-session socket."""
    if expected is None:
        return None
    if got is None:
        return errors.Unauthenticated("missing bearer token (metadata 'authorization: Bearer <token>')")
    if not hmac.compare_digest(got.encode(), expected):
        return errors.Unauthenticated("wrong bearer token")
    return None


class ServerInterceptor(grpc.aio.ServerInterceptor):
    def __init__(self, calls: CallMetrics, token: str | None = None):
        self.calls = calls
        self._expected = f"Bearer {token}".encode() if token else None

    async def intercept_service(self, continuation, details: grpc.HandlerCallDetails):
        handler = await continuation(details)
        if handler is None or not details.method.startswith(SERVICE_PREFIX):
            return handler
        method = details.method[len(SERVICE_PREFIX):]
        refusal = self._authorize(details.invocation_metadata)
        observed = lambda context: self._observed(method, context, refusal)  # noqa: E731
        kind = ("stream" if handler.request_streaming else "unary") + "_" + \
               ("stream" if handler.response_streaming else "unary")
        behaviour = getattr(handler, kind)
        async def streamed(request, context):
            async with observed(context):
                async for item in behaviour(request, context):
                    yield item

        async def answered(request, context):
            async with observed(context):
                return await behaviour(request, context)

        make = getattr(grpc, f"{kind}_rpc_method_handler")
        return make(streamed if handler.response_streaming else answered, request_deserializer=handler.request_deserializer,
                    response_serializer=handler.response_serializer)

    def _authorize(self, metadata) -> errors.Refused | None:
        return check_token(self._expected, dict(metadata or ()).get("authorization"))

    @asynccontextmanager
    async def _observed(self, method: str, context: grpc.aio.ServicerContext,
                        refusal: errors.Refused | None) -> AsyncIterator[None]:
        t0, code = time.monotonic(), grpc.StatusCode.OK
        try:
            if refusal is not None:
                raise refusal
            yield
        except errors.Refused as e:
            code = status_of(e)
            self.calls.reject(e.reason)
            context.set_trailing_metadata((("rlps-reason", e.reason),))  # machine-readable for clients
            await context.abort(code, str(e))
        except asyncio.CancelledError:
            code = grpc.StatusCode.CANCELLED
            if method == "PushGradient":  # the client went away mid-push: nothing was counted
                self.calls.reject(errors.StreamCut.reason)
            raise
        except grpc.aio.AbortError:
            code = context.code() or grpc.StatusCode.UNKNOWN
            raise
        except Exception:
            code = grpc.StatusCode.UNKNOWN
            raise
        finally:
            self.calls.count(method, code, t0)
