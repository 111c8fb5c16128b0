"""The core's records as rlps.v1 messages, the status of each refusal, and tolerant decoders."""

from __future__ import annotations

from dataclasses import asdict
from typing import TYPE_CHECKING

import grpc

from rlps.framing import chunk_decoder
from rlps.server import errors
from rlps.server.records import Ack, Joined, Status
from rlps.v1 import parameter_server_pb2 as pb

if TYPE_CHECKING:
    from rlps.server.core import ParameterServerCore

SERVICE_PREFIX = "/rlps.v1.ParameterServer/"

#: The status code of each refusal of the core.
STATUS: dict[type[errors.Refused], grpc.StatusCode] = {
    errors.InvalidUpdate: grpc.StatusCode.INVALID_ARGUMENT,
    errors.StaleVersion: grpc.StatusCode.FAILED_PRECONDITION,
    errors.LayoutMismatch: grpc.StatusCode.FAILED_PRECONDITION,
    errors.UnknownWorker: grpc.StatusCode.NOT_FOUND,
    errors.StreamCut: grpc.StatusCode.CANCELLED,
    errors.HeaderTimeout: grpc.StatusCode.DEADLINE_EXCEEDED,
    errors.Unauthenticated: grpc.StatusCode.UNAUTHENTICATED,
    errors.MessageTooLarge: grpc.StatusCode.RESOURCE_EXHAUSTED,
}


class Undecodable:
    """A request message whose bytes do not parse. gRPC ends a call whose deserializer
    raises with UNKNOWN, which the contract does not document; the deserializers of
    `handlers` return this instead, and the method refuses it as INVALID_ARGUMENT
    (reason `malformed`) like any other malformed request."""

    __slots__ = ("error",)

    def __init__(self, error: str):
        self.error = error


def tolerant(decode):
    """A request deserializer that returns Undecodable instead of raising."""
    def parse(data: bytes):
        try:
            return decode(data)
        except Exception as e:  # protobuf's DecodeError, and anything a corrupt message may raise
            return Undecodable(f"{type(e).__name__}: {e}")

    return parse


def session_decoder():
    """The Session stream's request deserializer (fast chunk codec, tolerant of bad bytes)."""
    return tolerant(chunk_decoder(pb.SessionRequest))


def decoded(msg):
    """The request itself, or the refusal of one that did not parse."""
    if isinstance(msg, Undecodable):
        raise errors.InvalidUpdate(f"malformed message: {msg.error}", "malformed")
    return msg


def status_of(e: errors.Refused) -> grpc.StatusCode:
    for cls in type(e).__mro__:
        if cls in STATUS:
            return STATUS[cls]
    return grpc.StatusCode.INVALID_ARGUMENT


# ---------------------------------------------------------------- core -> rlps.v1
def ack_proto(a: Ack) -> pb.PushResponse:
    return pb.PushResponse(round=a.round, next_version=a.next_version, duplicate=a.duplicate)


def run_settings(core: "ParameterServerCore") -> pb.RunSettings:
    s = core.settings
    return pb.RunSettings(
        barrier_size=s.barrier_size, min_workers=s.min_workers, barrier_timeout_seconds=s.barrier_timeout,
        aggregator=s.aggregator, h=core.h, update_kind=pb.UpdateKind.Value(core.kind.upper()),
        optimizer=s.optimizer, learning_rate=s.lr, seed=s.seed, mode=s.mode)


def joined_proto(j: Joined, core: "ParameterServerCore") -> pb.JoinResponse:
    return pb.JoinResponse(worker_id=j.worker_id, worker_index=j.worker_index, settings=run_settings(core),
                           tensors=[t.to_proto() for t in j.tensors], needs_initial_weights=j.needs_initial_weights,
                           version=j.version, shm=j.shm)


def status_proto(st: Status, core: "ParameterServerCore") -> pb.StatusResponse:
    return pb.StatusResponse(
        round=st.round, version=st.version, active_workers=st.active_workers, settings=run_settings(core),
        workers=[pb.WorkerInfo(**asdict(w)) for w in st.workers],
        last_round=[pb.WorkerWeight(**asdict(w)) for w in st.last_round], pushes_in_round=st.pushes_in_round,
        initialized=st.initialized, rounds_completed=st.rounds_completed,
        stragglers_dropped=st.stragglers_dropped, uptime_seconds=st.uptime_seconds,
        last_round_metrics=st.last_round_metrics)



def pull_chunk(header: pb.PullHeader) -> pb.PullChunk:
    return pb.PullChunk(header=header)


def weights_message(header: pb.PullHeader) -> pb.SessionResponse:
    return pb.SessionResponse(weights=header)


def exchanged(ack: pb.PushResponse, header: pb.PullHeader) -> pb.SessionResponse:
    return pb.SessionResponse(exchanged=pb.Exchanged(ack=ack, weights=header))


def session_error(e: errors.Refused) -> pb.SessionResponse:
    return pb.SessionResponse(error=pb.SessionError(code=status_of(e).value[0], message=str(e), reason=e.reason))
