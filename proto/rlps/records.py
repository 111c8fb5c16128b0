"""The client's plain records of a Join: the run's settings and what the server answered."""

from __future__ import annotations

from dataclasses import dataclass

from rlps.payload import KIND_NAMES
from rlps.v1 import parameter_server_pb2 as pb
from rlps.wire import DTYPE_NAMES, ROLE_NAMES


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
                        KIND_NAMES.get(s.update_kind, "gradient"), s.optimizer, s.learning_rate, s.seed, s.mode)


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
    #: The server's local session socket (same host, with shm) and session port, as offered.
    session_socket: str = ""
    session_port: int = 0

    @staticmethod
    def from_proto(resp: pb.JoinResponse) -> "JoinInfo":
        return JoinInfo(
            resp.worker_id, resp.worker_index, Settings.from_proto(resp.settings),
            [(t.name, DTYPE_NAMES[t.dtype], tuple(t.shape), ROLE_NAMES[t.role]) for t in resp.tensors],
            resp.needs_initial_weights, resp.version, resp.shm,
            resp.session_socket if resp.shm else "", resp.session_port)
