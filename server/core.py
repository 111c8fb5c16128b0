"""The transport-free core of the parameter server: the run's state and the steps every push takes.

The gRPC servicer is a thin layer over this class; tests drive it directly with asyncio.
Everything runs on one event loop, so state changes between two `await`s are atomic; the
heavy numeric work runs in a thread so that health checks and metrics stay responsive.

One round: a push passes its checks here (its worker, its kind, its tensors: layout.py),
and the policy (policy.py: the synchronous barrier, or the asynchronous apply) takes it into
the open round. Its bytes come in through intake.py (a staging buffer, shared memory, or
inline); when its turn comes it is folded into the round's sums (fold.py). The last fold
schedules the close (close.py: rule, optimizer step, record), and the release wakes every
waiting pull (release.py). Membership and the round's records are in round.py.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from typing import Any, AsyncIterator, Awaitable, Callable, Sequence

from rlps import shm
from rlps.server import errors
from rlps.server.buffer import BufferTooLarge, RoundBuffer
from rlps.server.close import RoundCloser
from rlps.server.fold import Folder
from rlps.server.intake import InlinePayload, Staging, expect_no_data, receive, segment_of, validate
from rlps.server.layout import PushLayouts, check_fits, diff, parse_specs
from rlps.server.metrics import ServerMetrics
from rlps.server.model import Model
from rlps.server.policy import AsyncApply, Policy, SyncBarrier
from rlps.server.records import Ack, Joined, RoundRecord, Status, WorkerStatus, WorkerWeight, check_metrics
from rlps.server.release import AtRelease, Releases
from rlps.server.released import Released
from rlps.server.round import Arrival, Member, Round
from rlps.server.rules import Update, make_rule
from rlps.server.settings import Settings
from rlps.server.sums import RoundSums
from rlps.v1 import parameter_server_pb2 as pb
from rlps.wire import Spec, split

log = logging.getLogger("rlps.server")

_KINDS = {"gradient": pb.GRADIENT, "parameters": pb.PARAMETERS}
_KNOWN_KINDS = frozenset(pb.UpdateKind.values())


class ParameterServerCore:
    def __init__(self, settings: Settings, metrics: ServerMetrics | None = None):
        self.settings = settings
        self.rule = make_rule(settings.aggregator, **settings.rule_options)
        self.clip_norm = settings.clip_norm
        self.h = settings.effective_h
        self.kind = self.rule.update_kind
        self.shm = settings.shm and shm.available()
        if self.shm:
            shm.sweep()
        self.model = Model(settings.optimizer, settings.lr, use_shm=self.shm)
        self.metrics = metrics or ServerMetrics()
        self.members: dict[str, Member] = {}
        self._names: dict[str, Member] = {}
        self.folder = Folder(self.clip_norm, self.metrics, lambda: self.model.nbytes)
        self.closer = RoundCloser(self)
        self.staging = Staging(self._may_fold)
        self._initial_lock = asyncio.Lock()
        self._layouts = PushLayouts([])  # the run's layout (none yet: every tensor is unknown)
        self.releases = Releases(self._released_for, lambda: self.model.released, self.metrics)
        self._start = time.monotonic()
        self.round = Round(opened=self._start)
        self.rounds_completed = 0
        self.stragglers_dropped = 0
        self.env_steps = 0
        self.counters_after_step = (0, 0)
        self.last_round: list[WorkerWeight] = []
        self.last_round_metrics: dict[str, float] = {}
        self.listeners: list[Callable[[RoundRecord], None]] = []
        #: Called in the closing thread after each step; may return a callable
        #: to run afterwards off the event loop (used for checkpoints).
        self.after_step: Callable[["ParameterServerCore"], Callable[[], None] | None] | None = None
        self._background: set[asyncio.Future] = set()
        #: How pushes become rounds: the barrier, or the async apply (policy.py).
        self.policy: Policy = AsyncApply(self) if settings.mode == "async" else SyncBarrier(self)

    @property
    def version(self) -> int:
        return self.model.version

    @property
    def sums(self) -> RoundSums | RoundBuffer | None:
        """The open round's sums (or buffer), the folder's."""
        return self.folder.sums

    # --------------------------------------------------------------- membership
    def join(self, name: str, tensors: Sequence[pb.TensorSpec], shm_probe: pb.ShmRef | None = None,
             shm_token: bytes = b"") -> Joined:
        specs = parse_specs(tensors) if tensors else []
        if specs:
            if self.model.specs is None:
                self.set_layout(specs)
            elif sorted(specs, key=lambda s: s.name) != sorted(self.model.specs, key=lambda s: s.name):
                raise errors.LayoutMismatch(
                    f"tensor layout differs from the run's: {diff(specs, self.model.specs)}")
        member = self._names.get(name) if name else None
        if member is None:
            index = len(self.members)
            wid = name or f"worker-{index}"
            while wid in self.members:
                wid = f"{wid}-{index}"
            member = Member(wid, index, name or wid)
            self.members[wid] = member
            self._names[member.name] = member
        member.active = True
        member.shm = bool(self.shm and shm_probe is not None and shm_probe.name
                          and shm.check_probe(shm_probe.name, shm_token))
        member.segments.close()
        self._update_active_gauge()
        self._wake_turns()
        log.info("join %s (index %d%s)", member.worker_id, member.index, ", shared memory" if member.shm else "")
        return Joined(worker_id=member.worker_id, worker_index=member.index, tensors=list(self.model.specs or ()),
                      needs_initial_weights=not self.model.initialized, version=self.released, shm=member.shm)

    def leave(self, worker_id: str) -> None:
        member = self._member(worker_id)
        member.active = False
        log.info("leave %s", worker_id)
        member.segments.close()
        self._update_active_gauge()
        self._wake_turns()
        self._close_soon()

    # -------------------------------------------------------------------- pulls
    async def released_version(self, min_version: int, worker_id: str = "",
                               at_release: AtRelease | None = None) -> Released:
        """Wait until a version >= min_version is released; return the latest (release.py:
        `at_release` answers the caller at the release itself).

        An unknown (non-empty) worker id is refused: after a server restart the
        version a worker waits for may never come, so it must join again."""
        if worker_id:
            self._member(worker_id)
        return await self.releases.wait(min_version, at_release)

    def _released_for(self, min_version: int) -> bool:
        return self.model.initialized and self.model.version >= min_version and not self.round.closing

    async def pull(self, min_version: int, worker_id: str = "") -> tuple[int, list[Spec], memoryview]:
        """released_version as (version, specs, bytes) for callers that read at once."""
        r = await self.released_version(min_version, worker_id)
        return r.version, r.specs, r.view

    # -------------------------------------------------------------------- pushes
    async def push(self, header: pb.PushHeader, data: AsyncIterator[bytes]) -> Ack:
        """Accept one update; refusals raise errors.Refused and change nothing."""
        member = self._member(header.worker_id)
        for what in ("reward", "loss"):
            if not math.isfinite(getattr(header, what)):
                raise errors.InvalidUpdate(f"{what} is not finite: {getattr(header, what)}", "non_finite")
        metrics = check_metrics(header.metrics) if header.metrics else {}
        if isinstance(metrics, str):
            raise errors.InvalidUpdate(metrics, "invalid_metrics")
        if header.data:
            data = InlinePayload(header.data, data)
        if header.kind not in _KNOWN_KINDS:
            raise errors.InvalidUpdate(f"unknown update kind {header.kind}: GRADIENT, PARAMETERS or INITIAL",
                                       "wrong_kind")
        if header.kind == pb.INITIAL:
            return await self._push_initial(header, data)
        if header.kind != _KINDS[self.kind]:
            raise errors.InvalidUpdate(
                f"rule {self.rule.name} expects {self.kind.upper()} updates, got "
                f"{pb.UpdateKind.Name(header.kind)}", "wrong_kind")
        if not self.model.initialized:
            raise errors.StaleVersion("the server holds no weights yet: push INITIAL first", "not_initialized")
        specs = self._push_specs(header.tensors)
        return await self.policy.push(member, header, data, specs, metrics)

    def count_folded(self, arrival: Arrival, buffer: bytearray | None, version: int) -> None:
        """The bookkeeping of a push that is in the round's sums (its answer is the policy's)."""
        member = arrival.member
        arrival.folded = True
        member.last_push_at = time.monotonic()
        arrival.lag = member.last_push_at - self.round.first_push
        member.last_version = version
        member.pushes += 1
        self.staging.give_back(arrival, buffer)
        self.metrics.observe_push(arrival.lag, arrival.update.reward, arrival.update.loss, arrival.norm,
                                  arrival.clipped)

    def _arrival(self, member: Member, header: pb.PushHeader, metrics: dict[str, float]) -> Arrival:
        update = Update(header.reward, header.loss, header.num_samples)
        return Arrival(member, update, self.rule.score(update), header.env_steps,
                       asyncio.get_running_loop().create_future(), metrics=metrics)

    async def _receive_push(self, arrival: Arrival, header: pb.PushHeader, data: AsyncIterator[bytes],
                            specs: list[Spec], segment, then: Callable[[], Awaitable[Any]] | None = None,
                            ) -> tuple[tuple, bytearray | None]:
        """Take a push's bytes (read in place from its shared-memory segment, or streamed into
        a staging buffer), wait for its turn, then `then` (async mode: the apply lock); returns
        the fold to run and the buffer. Any failure or cancellation abandons the arrival."""
        buffer = None
        try:
            if segment is not None:
                await expect_no_data(data)
                arrival.ready = (specs, segment, True, None)
                await self._wait(arrival.turn)
                work = (self.folder.validate_and_fold, specs, segment, arrival)
            else:
                buffer = None if isinstance(data, InlinePayload) else await self.staging.take(arrival)
                payload = await receive(specs, data, header.total_bytes, buffer)
                arrival.set_norm(await self.folder.checked(specs, payload, self.folder.runs(specs)))
                arrival.ready = (specs, payload, False, buffer)
                await self._wait(arrival.turn)
                work = (self.folder.fold, specs, payload, arrival)
            if then is not None:
                await then()
        except BaseException:
            if not arrival.folded:  # else the push before it folded it: it is in, whatever happens here
                self._abandon(arrival, buffer)
            raise
        return work, buffer

    def _abandon(self, arrival: Arrival, buffer: bytearray | None) -> None:
        """A push that failed or was cut off before its fold: it leaves the round unchanged."""
        if self.round.arrivals.get(arrival.member.worker_id) is arrival:
            del self.round.arrivals[arrival.member.worker_id]
        self.policy.forget(arrival)
        arrival.done.set_result(False)
        self._drop_stragglers_if_due()  # past the timeout, a failed push makes its worker a straggler
        self.staging.give_back(arrival, buffer)
        self._wake_turns()
        self._close_soon()

    async def _push_initial(self, header: pb.PushHeader, data: AsyncIterator[bytes]) -> Ack:
        if header.version != 0:
            raise errors.InvalidUpdate("an INITIAL push must carry version 0", "invalid")
        if self.model.initialized:
            return Ack.of(self.model.version, duplicate=True)
        # Without a layout yet (no Join named tensors) this proposal's specs become it,
        # but only once the proposal itself is complete and valid.
        specs = (self._push_specs(header.tensors) if self.model.specs is not None
                 else parse_specs(header.tensors))
        async with self._initial_lock:
            if self.model.initialized:  # another proposal won while we waited
                return Ack.of(self.model.version, duplicate=True)
            if header.HasField("shm"):
                payload = segment_of(self._member(header.worker_id), header, specs)
                await expect_no_data(data)
                validate(specs, payload)
                self.folder.count_shm_push(specs)
            else:
                buffer = bytearray(sum(s.nbytes for s in specs))
                payload = await receive(specs, data, header.total_bytes, buffer)
                await self.folder.checked(specs, payload)
            if self.model.specs is None:
                self.set_layout(specs)
            self.model.initialize(split(specs, payload))
        self.round.opened = time.monotonic()
        self.metrics.model_version.set(self.model.version)
        self.releases.announce()
        log.info("initial weights from %s: %d tensors, %d bytes", header.worker_id, len(specs), self.model.nbytes)
        return Ack.of(0)

    # ------------------------------------------------------------------- barrier
    @staticmethod
    async def _wait(event: asyncio.Event) -> None:
        if not event.is_set():
            await event.wait()

    def _may_fold(self, arrival: Arrival) -> bool:
        """Fold in the policy's order (worker-index order: every lower active worker is in)."""
        b = self.policy.blocking_index()
        return b is None or arrival.member.index <= b

    def _wake_turns(self) -> None:
        """After any change of the round: let the push(es) whose turn it is fold."""
        b = self.policy.blocking_index()
        for a in self.round.arrivals.values():
            if not a.folded and not a.turn.is_set() and (b is None or a.member.index <= b):
                a.turn.set()
        if self.staging.waiting:
            self.staging.grant()

    def _ready_to_close(self) -> bool:
        if self.round.closing or not self.round.arrivals or any(not a.folded for a in self.round.arrivals.values()):
            return False
        return self.policy.complete()

    def _on_timeout(self, rnd: Round) -> None:
        if rnd is not self.round or rnd.closing:
            return
        self.round.timed_out = True
        self._drop_stragglers_if_due()
        self._wake_turns()
        self._close_soon()

    def _drop_stragglers_if_due(self) -> None:
        """After the timeout, with a quorum in, stop waiting for workers that sent nothing."""
        if not self.round.timed_out or len(self.round.arrivals) < self.settings.min_workers:
            return
        for m in self.members.values():
            if m.active and m.worker_id not in self.round.arrivals:
                m.active = False
                self.round.dropped.append(m.worker_id)
                m.times_dropped += 1
                self.stragglers_dropped += 1
                self.metrics.stragglers_dropped.inc()
                log.warning("round %d: dropped straggler %s", self.model.version, m.worker_id)
        self._update_active_gauge()

    def _close_soon(self) -> None:
        """Schedule the close of a ready round; from now on the round takes no new pushes."""
        if self._ready_to_close():
            self.round.closing, self.round.closes_from = True, self.model.version
            task = self.round.close_task = asyncio.ensure_future(self.closer.close())
            self._background.add(task)
            task.add_done_callback(self._background.discard)

    def _update_active_gauge(self) -> None:
        self.metrics.workers_active.set(sum(m.active for m in self.members.values()))

    # ------------------------------------------------------------------ layout
    def set_layout(self, specs: list[Spec]) -> None:
        """The run's tensors. A buffered rule first checks that the barrier's k updates fit in
        --max-buffer-bytes (refused with reason buffer_too_large; nothing is changed then)."""
        check_fits(specs)
        try:  # nothing is changed when the sums or the buffer cannot be had
            if self.rule.buffered:
                sums = RoundBuffer(specs, self.settings.barrier_size, self.settings.max_buffer_bytes,
                                   self.rule.name)
            else:
                sums = RoundSums(specs, weighted=self.rule.scored, exact=self.settings.sum_dtype == "float64")
        except BufferTooLarge as e:
            raise errors.InvalidUpdate(str(e), "buffer_too_large") from None
        except MemoryError:
            raise errors.InvalidUpdate("the layout's round sums do not fit in this server's memory",
                                       "layout_too_large") from None
        self.model.set_layout(specs)
        self._layouts = PushLayouts(specs)
        self.folder.set_sums(sums)
        self.staging.resize(sum(s.nbytes for s in specs), self.settings.staging_bytes)

    def _push_specs(self, tensors: Sequence[pb.TensorSpec]) -> list[Spec]:
        """The push's specs (in its order), each equal to the run's."""
        return self._layouts.check(tensors)

    def uses_shm(self, worker_id: str) -> bool:
        """Whether this worker negotiated the same-host shared-memory path."""
        m = self.members.get(worker_id)
        return m is not None and m.shm

    def _member(self, worker_id: str) -> Member:
        member = self.members.get(worker_id)
        if member is None:
            raise errors.UnknownWorker(f"unknown worker {worker_id!r}: call Join first")
        return member

    # ------------------------------------------------------------------ status
    @property
    def released(self) -> int:
        """The latest released version (during a close the step thread may be past it)."""
        return self.round.closes_from if self.round.closing else self.model.version

    def status(self) -> Status:
        now = time.monotonic()
        return Status(
            round=self.released, version=self.released,
            active_workers=sum(m.active for m in self.members.values()),
            workers=[WorkerStatus(worker_id=m.worker_id, worker_index=m.index, name=m.name, active=m.active,
                                  last_pushed_version=m.last_version or 0,
                                  seconds_since_push=now - m.last_push_at if m.last_push_at is not None else -1.0,
                                  pushes=m.pushes, times_dropped=m.times_dropped)
                     for m in sorted(self.members.values(), key=lambda m: m.index)],
            last_round=list(self.last_round), last_round_metrics=dict(self.last_round_metrics),
            pushes_in_round=sum(a.folded for a in self.round.arrivals.values()),
            initialized=self.model.initialized, rounds_completed=self.rounds_completed,
            stragglers_dropped=self.stragglers_dropped, uptime_seconds=now - self._start)

    @property
    def arrivals(self) -> dict[str, Arrival]:
        """The open round's pushes, by worker id."""
        return self.round.arrivals

    @property
    def checkpoint_counters(self) -> tuple[int, int]:
        """(rounds_completed, env_steps) a checkpoint must record: inside the closing step
        the round's counters are not released yet."""
        return self.counters_after_step if self.round.closing else (self.rounds_completed, self.env_steps)

    def close(self) -> None:
        """Unmap and remove this server's shared-memory segments."""
        self.model.store.close()
        for m in self.members.values():
            m.segments.close()

    async def drain(self) -> None:
        """Wait for background work (checkpoint writes) to finish."""
        if self._background:
            await asyncio.gather(*list(self._background), return_exceptions=True)
