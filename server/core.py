"""The transport-free core of the parameter server: membership, the open round, folding
pushes into running sums, the close (rule, step) and releasing versions.

The gRPC servicer is a thin layer over this class; tests drive it directly
with asyncio. Everything runs on one event loop, so state changes between two
`await`s are atomic; the heavy numeric work (merge, optimizer step) runs in a
thread so that health checks and metrics stay responsive.

The synchronous round (one per version):
  * A round opens when version v is released. Pushes for v are accepted from
    joined workers; each push first sends its header, then waits for its *turn*
    (all active workers with a lower index have been folded), then streams its
    bytes into a staging buffer, is validated and folded into the sums. Folding
    in worker-index order makes the float sums, hence the weights, identical for
    the same seed and worker count (bit-for-bit reproducible), while the server
    holds one staging buffer however many workers push: the others wait in
    their own gRPC flow-control windows.
  * The round closes when every active worker has been folded (until
    `barrier_size` workers have joined, also at least that many), or once
    `barrier_timeout` has passed since the round's first push and at least
    `min_workers` pushes are in: the active workers that did not push are
    dropped (not waited for again until they push or join again).
  * The last arrival freezes the round and schedules its close as a task of its
    own (so a cancelled handler cannot interrupt it): merge (rule), optimizer
    step, release of v + 1, and every waiting pull wakes. Pushes are
    acknowledged once folded, not when the round closes.

How pushes become rounds is the policy's (policy.py): the synchronous barrier above, or
the asynchronous apply (`--mode async`), where every accepted push is a one-push round
closed through the same `_close`. A push's bytes reach the fold through intake.py, its
tensors are checked by layout.py.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any, AsyncIterator, Awaitable, Callable, Sequence

import numpy as np

from rlps import shm
from rlps.server import errors
from rlps.server.intake import InlinePayload, Staging, expect_no_data, norm_in_check, receive, segment_of, validate
from rlps.server.layout import PushLayouts, check_fits, diff, parse_specs
from rlps.server.metrics import ServerMetrics
from rlps.server.model import Model, torch_threads
from rlps.server.policy import AsyncApply, Policy, SyncBarrier
from rlps.server.records import (
    Ack,
    Joined,
    RoundRecord,
    Status,
    WorkerStatus,
    WorkerWeight,
    check_metrics,
    mean_metrics,
)
from rlps.server.release import AtRelease, Releases
from rlps.server.released import Released
from rlps.server.rules import Robust, Update, make_rule
from rlps.server.settings import Settings
from rlps.server.sums import BufferTooLarge, RoundBuffer, RoundSums, Run, clip_scale, push_norm
from rlps.tuning import INLINE_BYTES, ONE_THREAD_STEP_BYTES
from rlps.v1 import parameter_server_pb2 as pb
from rlps.wire import Spec, split

log = logging.getLogger("rlps.server")

_KINDS = {"gradient": pb.GRADIENT, "parameters": pb.PARAMETERS}
_KNOWN_KINDS = frozenset(pb.UpdateKind.values())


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
    segments: shm.Attached = field(default_factory=lambda: shm.Attached(limit=2))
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
        self.sums: RoundSums | RoundBuffer | None = None
        self.staging = Staging(self._may_fold)
        self._initial_lock = asyncio.Lock()
        self._layouts = PushLayouts([])  # the run's layout (none yet: every tensor is unknown)
        self._plans: dict[tuple, list] = {}
        self.releases = Releases(self._released_for, lambda: self.model.released, self.metrics)
        self._start = time.monotonic()
        self.round = Round(opened=self._start)
        self.rounds_completed = 0
        self.stragglers_dropped = 0
        self.env_steps = 0
        self.counters_after_step = (0, 0)
        self.last_round: list[WorkerWeight] = []
        self.last_round_metrics: dict[str, float] = {}
        self._robust: tuple[np.ndarray, np.ndarray] | None = None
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
        self._observe_push(arrival)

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
                work = (self._validate_and_fold, specs, segment, arrival)
            else:
                buffer = None if isinstance(data, InlinePayload) else await self.staging.take(arrival)
                payload = await receive(specs, data, header.total_bytes, buffer)
                arrival.set_norm(await self._checked(specs, payload, self._runs(specs)))
                arrival.ready = (specs, payload, False, buffer)
                await self._wait(arrival.turn)
                work = (self._fold, specs, payload, arrival)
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
            return self._ack(self.model.version, duplicate=True)
        # Without a layout yet (no Join named tensors) this proposal's specs become it,
        # but only once the proposal itself is complete and valid.
        specs = (self._push_specs(header.tensors) if self.model.specs is not None
                 else parse_specs(header.tensors))
        async with self._initial_lock:
            if self.model.initialized:  # another proposal won while we waited
                return self._ack(self.model.version, duplicate=True)
            if header.HasField("shm"):
                payload = segment_of(self._member(header.worker_id), header, specs)
                await expect_no_data(data)
                validate(specs, payload)
                self._count_shm_push(specs)
            else:
                buffer = bytearray(sum(s.nbytes for s in specs))
                payload = await receive(specs, data, header.total_bytes, buffer)
                await self._checked(specs, payload)
            if self.model.specs is None:
                self.set_layout(specs)
            self.model.initialize(split(specs, payload))
        self.round.opened = time.monotonic()
        self.metrics.model_version.set(self.model.version)
        self.releases.announce()
        log.info("initial weights from %s: %d tensors, %d bytes", header.worker_id, len(specs), self.model.nbytes)
        return self._ack(0)

    def _ack(self, version: int, duplicate: bool = False) -> Ack:
        return Ack(round=version, next_version=version + 1, duplicate=duplicate)

    # ------------------------------------------------------------- data path
    async def _checked(self, specs: list[Spec], payload: memoryview, runs: list[Run] | None = None) -> float | None:
        """Validate a streamed payload (`intake.validate`) and count its bytes."""
        norm = await self._offload(validate, specs, payload, runs)
        self.metrics.push_bytes.inc(len(payload))
        return norm

    def _runs(self, specs: list[Spec]) -> list[Run]:
        """The fold's plan of a push with these specs (cached: specs lists are kept by
        PushLayouts or built anew)."""
        runs = self._plans.get(id(specs))
        if runs is None or runs[0] is not specs:
            runs = self._plans[id(specs)] = (specs, self.sums.plan(specs))
            if len(self._plans) > 32:
                self._plans.pop(next(iter(self._plans)))
        return runs[1]

    def _fold(self, specs: list[Spec], payload: memoryview, arrival: Arrival) -> None:
        """Fold one validated push (its norm was measured by the check), with --clip-norm
        first measured exactly and scaled down to the bound when above it."""
        runs = self._runs(specs)
        scale = None
        if self.clip_norm is not None:
            arrival.norm = push_norm(payload, runs)
            scale = clip_scale(arrival.norm, self.clip_norm)
            arrival.clipped = scale is not None
        measure = scale is None and self.clip_norm is None and not norm_in_check(memoryview(payload).nbytes)
        try:
            out = self.sums.fold_payload(payload, runs, arrival.score, scale, measure=measure)
        except BufferTooLarge as e:  # more pushes than the buffer may hold: refuse this one
            raise errors.InvalidUpdate(str(e), "buffer_full") from None
        if isinstance(self.sums, RoundBuffer):
            arrival.row, out = out
        if out is not None:
            arrival.norm = out

    def _validate_and_fold(self, specs: list[Spec], payload: memoryview, arrival: Arrival) -> None:
        arrival.set_norm(validate(specs, payload, self._runs(specs)))
        self._fold(specs, payload, arrival)
        self._count_shm_push(specs)

    def _count_shm_push(self, specs: list[Spec]) -> None:
        nbytes = sum(s.nbytes for s in specs)
        self.metrics.push_bytes.inc(nbytes)
        self.metrics.shm_bytes.labels("push").inc(nbytes)

    async def _offload(self, fn, *args):
        """Run numeric work inline for small models (a thread hop costs more), else in a thread."""
        if self.model.nbytes < INLINE_BYTES:
            return fn(*args)
        return await asyncio.to_thread(fn, *args)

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
            task = self.round.close_task = asyncio.ensure_future(self._close())
            self._background.add(task)
            task.add_done_callback(self._background.discard)

    async def _close(self) -> None:
        """Merge, step, release, and wake every waiter (scheduled by the last arrival)."""
        if self.round.timer is not None:
            self.round.timer.cancel()
        if self.round.timed_out:  # quorum is in: whoever sent nothing is a straggler
            self._drop_stragglers_if_due()
        arrivals = sorted(self.round.arrivals.values(), key=lambda a: a.member.index)
        scores = [a.score for a in arrivals]
        alpha, beta = self.rule.coefficients(self.policy.weighed(scores), self.h)
        weights = [alpha * s + beta for s in scores]  # as NumPy's float64 would compute each
        # A buffered rule's (effective weights, discarded fractions), set by _step.
        self._robust = None
        round_steps = sum(a.env_steps for a in arrivals)
        # What a checkpoint written during the step must record (the counters move at release).
        self.counters_after_step = (self.rounds_completed + 1, self.env_steps + round_steps)
        t0 = time.monotonic()
        version = self.model.version
        post = None
        try:
            post = await self._offload(self._step, alpha, beta, arrivals)
        except Exception:  # never wedge the barrier: release the next version with the weights as they are
            log.exception("round %d: merge or step failed; releasing version %d without this update",
                          version, version + 1)
            self.metrics.rejected.labels("step_failed").inc()
            self.model.version = version + 1
            self.model.release()
        now = time.monotonic()
        self.metrics.optimizer_step.observe(now - t0)
        discarded = [0.0] * len(arrivals)
        if self._robust is not None:
            weights, discarded = self._robust
        record = self._record(arrivals, weights, discarded, now, round_steps)
        self.metrics.discarded_pushes.inc(len(record.discarded))
        self.metrics.barrier_wait.observe(now - (self.round.first_push or now))
        self.metrics.round_duration.observe(now - self.round.opened)
        self.metrics.rounds.inc()
        if self.round.timed_out:
            self.metrics.barrier_timeouts.inc()
        self.metrics.model_version.set(self.model.version)
        self.metrics.round_reward.set(record.reward_mean)
        for w in weights:
            self.metrics.aggregation_weight.observe(float(w))
        # Open the next round.
        self.round = Round(opened=now)
        self.sums.reset()
        self.rounds_completed, self.env_steps = self.counters_after_step
        self._update_active_gauge()
        # The listeners (round log, TensorBoard) have the round before any worker has its answer.
        for listener in self.listeners:
            try:
                listener(record)
            except Exception:  # a broken listener must not stop training
                log.exception("round listener failed")
        self.releases.announce()
        if post is not None:
            task = asyncio.ensure_future(asyncio.to_thread(_after_release, post, self.model.version))
            self._background.add(task)
            task.add_done_callback(self._background.discard)

    def _step(self, alpha: float, beta: float, arrivals: list[Arrival]):
        update, finite = None, False
        if isinstance(self.rule, Robust):
            self._robust = self.rule.merge(self.sums, [a.row for a in arrivals], self.model.update_buffers)
        else:
            buffers = self.model.update_buffers
            update = self.sums.merged_views(alpha, beta, {n: b.dtype for n, b in buffers.items()})
            if update is None:
                self.sums.merged_into(alpha, beta, buffers)
            # Every push was finite; their norms bound the merge, which then needs no check of its own.
            finite = self.sums.merge_bound(alpha, beta, [a.score for a in arrivals],
                                           [a.norm for a in arrivals]) < self.model.update_limit
        with torch_threads(1 if self.model.nbytes < ONE_THREAD_STEP_BYTES else None):
            self.model.step(self.sums.statistics(), self.kind, update, finite)
        self.model.release()
        if self.after_step is None:
            return None
        try:
            return self.after_step(self)
        except Exception:  # the step is done: say so, and go on without this checkpoint
            log.exception("version %d: the update was applied and released, but its checkpoint could not "
                          "be prepared; the latest checkpoint on disk is older", self.model.version)
            return None

    def _record(self, arrivals: list[Arrival], weights: Sequence[float], discarded: Sequence[float], now: float,
                round_steps: int) -> RoundRecord:
        self.last_round = [
            WorkerWeight(worker_id=a.member.worker_id, worker_index=a.member.index, weight=float(w),
                         reward=a.update.reward, loss=a.update.loss, num_samples=a.update.num_samples)
            for a, w in zip(arrivals, weights)]
        self.last_round_metrics = mean_metrics([a.metrics for a in arrivals])
        workers = [{"id": a.member.worker_id, "index": a.member.index, "reward": a.update.reward,
                    "loss": a.update.loss, "weight": float(w), "samples": a.update.num_samples,
                    "env_steps": a.env_steps, "lag": a.lag, "metrics": a.metrics, "norm": a.norm,
                    "clipped": a.clipped, "discarded": float(d)}
                   for a, w, d in zip(arrivals, weights, discarded)]
        if self.policy.asynchronous:
            for entry, a in zip(workers, arrivals):
                entry["staleness"] = a.staleness
        return RoundRecord(
            round=self.model.version - 1, version=self.model.version, time=now - self._start, wall=time.time(),
            env_steps=self.counters_after_step[1], round_env_steps=round_steps,
            reward_mean=_mean([a.update.reward for a in arrivals]),
            loss_mean=_mean([a.update.loss for a in arrivals]), aggregator=self.rule.name,
            workers=workers,
            dropped=list(self.round.dropped), timed_out=self.round.timed_out,
            clipped=[a.member.worker_id for a in arrivals if a.clipped],
            discarded=[a.member.worker_id for a, d in zip(arrivals, discarded) if d >= 1.0],
            duration=now - (self.round.first_push or now), round_seconds=now - self.round.opened,
            metrics=dict(self.last_round_metrics))

    def _observe_push(self, a: Arrival) -> None:
        self.metrics.straggler_lag.observe(a.lag)
        self.metrics.worker_reward.observe(a.update.reward)
        self.metrics.worker_loss.observe(a.update.loss)
        self.metrics.push_norm.observe(a.norm)
        if a.clipped:
            self.metrics.clipped_pushes.inc()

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
        self._plans: dict[tuple, list] = {}
        self.sums = sums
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


def _mean(values: list[float]) -> float:
    """The exactly rounded mean (math.fsum; a tenth of np.mean's cost on a round's few values)."""
    return math.fsum(values) / len(values)


def _after_release(job: Callable[[], None], version: int) -> None:
    """Run a post-release job (a checkpoint write) and report its failure truthfully."""
    try:
        job()
    except Exception:
        log.exception("version %d: the update was applied and released, but writing its checkpoint failed; "
                      "training goes on and the latest checkpoint on disk is older", version)
