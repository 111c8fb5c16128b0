"""The records of a run's members and of its open round: who joined, and what each push brought."""

from __future__ import annotations

import asyncio
from dataclasses import dataclass, field

from rlps.server.records import Ack
from rlps.server.rules import Update
from rlps.shm import Attached
from rlps.wire import Spec


@dataclass
class Member:
    worker_id: str
    index: int
    name: str
    active: bool = True
    last_version: int | None = None  # last version whose push was accepted
    last_push_at: float | None = None  # monotonic time of that push
    pushes: int = 0
    times_dropped: int = 0
    #: Same-host shared memory was negotiated at Join; the segments it pushes from.
    shm: bool = False
    segments: Attached = field(default_factory=lambda: Attached(limit=2))
    #: async mode: the answer to its last applied push (repeated, as a duplicate, to a retry).
    last_ack: Ack | None = None


@dataclass
class Arrival:
    """One push in the open round."""

    member: Member
    update: Update
    score: float
    env_steps: int
    done: asyncio.Future
    #: The push's diagnostics (PushHeader.metrics), for the round log and TensorBoard.
    metrics: dict[str, float] = field(default_factory=dict)
    folded: bool = False
    lag: float = 0.0
    #: L2 norm of the pushed PARAMETER values (before clipping), whether it was clipped,
    #: and its row in a RoundBuffer (buffered rules).
    norm: float = 0.0
    clipped: bool = False
    row: int = -1
    #: Set when this push may fold (every lower active worker is in), or when the push
    #: before it folded this one with its own (`folded` is then already true).
    turn: asyncio.Event = field(default_factory=asyncio.Event)
    #: Once its bytes are in and it waits for its turn: what the fold needs (its specs, its
    #: payload, whether that is a shared-memory segment still to be checked, its staging
    #: buffer), so that the push whose turn comes first can fold it too.
    ready: tuple[list[Spec], memoryview, bool, bytearray | None] | None = None
    #: Resolved when a staging buffer is granted to a waiting push.
    stage: asyncio.Future | None = None
    staged: bool = False
    #: async mode: latest version minus the pushed one, when the push was applied.
    staleness: int = 0

    def set_norm(self, norm: float | None) -> None:
        """The push's norm, when its check measured it (None: its fold will)."""
        if norm is not None:
            self.norm = norm


@dataclass
class Round:
    """The open round: replaced whole when it closes, so nothing is reset by hand."""

    opened: float
    arrivals: dict[str, Arrival] = field(default_factory=dict)
    timer: asyncio.TimerHandle | None = None
    timed_out: bool = False
    #: Frozen: the close is scheduled and no new push is taken.
    closing: bool = False
    #: The version this round closes from: the latest released one until its step is done.
    closes_from: int = 0
    dropped: list[str] = field(default_factory=list)
    first_push: float | None = None
    #: The scheduled close (async pushes wait for it before they answer).
    close_task: asyncio.Future | None = None
