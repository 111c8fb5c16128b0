"""What the core returns: plain dataclasses, no protobuf.

The servicer turns them into rlps.v1 messages (`rlps.server.servicer`); tests
and listeners (round log, TensorBoard, checkpoints) read them directly.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

from rlps.wire import Spec

#: Limits on PushHeader.metrics (diagnostics a worker attaches to a push).
MAX_METRICS = 32
MAX_METRIC_NAME = 64


@dataclass(frozen=True)
class Ack:
    """A push was accepted (or was a duplicate of one that was) for `round`."""

    round: int
    next_version: int
    duplicate: bool = False

    @staticmethod
    def of(version: int, duplicate: bool = False) -> "Ack":
        """The answer to a push for `version`: the round it closed in, and the next version."""
        return Ack(round=version, next_version=version + 1, duplicate=duplicate)


@dataclass(frozen=True)
class Joined:
    worker_id: str
    worker_index: int
    #: The run's tensor layout ([] until a Join or the initial push names one).
    tensors: list[Spec]
    needs_initial_weights: bool
    version: int
    shm: bool


@dataclass(frozen=True)
class WorkerWeight:
    """One push of the last closed round and the weight w_i the rule gave it."""

    worker_id: str
    worker_index: int
    weight: float
    reward: float
    loss: float
    num_samples: int


@dataclass(frozen=True)
class WorkerStatus:
    worker_id: str
    worker_index: int
    name: str
    active: bool
    last_pushed_version: int
    seconds_since_push: float  # -1 before its first accepted push
    pushes: int
    times_dropped: int


@dataclass(frozen=True)
class Status:
    round: int
    version: int
    active_workers: int
    workers: list[WorkerStatus]
    last_round: list[WorkerWeight]
    last_round_metrics: dict[str, float]
    pushes_in_round: int
    initialized: bool
    rounds_completed: int
    stragglers_dropped: int
    uptime_seconds: float


@dataclass
class RoundRecord:
    """One closed round, as the round log writes it (docs/round-log.md)."""

    round: int
    version: int
    time: float
    wall: float
    env_steps: int
    round_env_steps: int
    reward_mean: float
    loss_mean: float
    aggregator: str
    workers: list[dict] = field(default_factory=list)
    dropped: list[str] = field(default_factory=list)
    timed_out: bool = False
    #: Seconds from the round's first push to its release (the barrier wait).
    duration: float = 0.0
    #: Seconds from the round's opening (the previous release) to its release.
    round_seconds: float = 0.0
    #: Mean of each diagnostic over the pushes that sent it (PushHeader.metrics).
    metrics: dict[str, float] = field(default_factory=dict)
    #: Ids of the pushes --clip-norm scaled down.
    clipped: list[str] = field(default_factory=list)
    #: Ids of the pushes a robust rule left out entirely (Krum's unselected; a coordinate-wise
    #: rule's pushes dropped in every coordinate). Per push: workers[i].discarded.
    discarded: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return asdict(self)


def check_metrics(metrics) -> dict[str, float] | str:
    """The push's diagnostics as a dict, or what is wrong with them."""
    if len(metrics) > MAX_METRICS:
        return f"{len(metrics)} metrics; at most {MAX_METRICS} per push"
    out = {}
    for name, value in metrics.items():
        if not name or len(name) > MAX_METRIC_NAME:
            return f"metric name {name[:MAX_METRIC_NAME]!r}...: 1 to {MAX_METRIC_NAME} characters"
        if not math.isfinite(value):
            return f"metric {name!r} is not finite: {value}"
        out[name] = float(value)
    return out


def mean_metrics(per_push: list[dict[str, float]]) -> dict[str, float]:
    """Per name, the mean over the pushes that sent it."""
    sums: dict[str, list[float]] = {}
    for m in per_push:
        for k, v in m.items():
            sums.setdefault(k, []).append(v)
    return {k: math.fsum(v) / len(v) for k, v in sorted(sums.items())}
