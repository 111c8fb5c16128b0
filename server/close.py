"""The close of a round: the rule's merge, the optimizer step, the round's record, the release.

The last arrival schedules it as a task of its own (so a cancelled handler cannot interrupt
it); the merge and the step run in a thread for large models. A failing step never wedges
the barrier: the next version is released with the weights as they were.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from typing import TYPE_CHECKING, Any, Callable, Sequence

from rlps.server.model import torch_threads
from rlps.server.records import RoundRecord, WorkerWeight, mean_metrics
from rlps.server.round import Arrival, Round
from rlps.server.rules import Robust
from rlps.tuning import ONE_THREAD_STEP_BYTES

if TYPE_CHECKING:
    from rlps.server.core import ParameterServerCore

log = logging.getLogger("rlps.server")


class RoundCloser:
    """Closes the core's open round and opens the next."""

    def __init__(self, core: "ParameterServerCore"):
        self.core = core
        self._robust: Any = None  # a buffered rule's (effective weights, discarded fractions), set by _step

    async def close(self) -> None:
        """Merge, step, release, and wake every waiter (scheduled by the last arrival)."""
        core = self.core
        if core.round.timer is not None:
            core.round.timer.cancel()
        if core.round.timed_out:  # quorum is in: whoever sent nothing is a straggler
            core._drop_stragglers_if_due()
        arrivals = sorted(core.round.arrivals.values(), key=lambda a: a.member.index)
        scores = [a.score for a in arrivals]
        alpha, beta = core.rule.coefficients(core.policy.weighed(scores), core.h)
        weights = [alpha * s + beta for s in scores]  # as NumPy's float64 would compute each
        self._robust = None
        round_steps = sum(a.env_steps for a in arrivals)
        # What a checkpoint written during the step must record (the counters move at release).
        core.counters_after_step = (core.rounds_completed + 1, core.env_steps + round_steps)
        t0 = time.monotonic()
        version = core.model.version
        post = None
        try:
            post = await core.folder.offload(self._step, alpha, beta, arrivals)
        except Exception:  # never wedge the barrier: release the next version with the weights as they are
            log.exception("round %d: merge or step failed; releasing version %d without this update",
                          version, version + 1)
            core.metrics.rejected.labels("step_failed").inc()
            core.model.version = version + 1
            core.model.release()
        now = time.monotonic()
        core.metrics.optimizer_step.observe(now - t0)
        discarded = [0.0] * len(arrivals)
        if self._robust is not None:
            weights, discarded = self._robust
        record = self._record(arrivals, weights, discarded, now, round_steps)
        core.metrics.discarded_pushes.inc(len(record.discarded))
        core.metrics.barrier_wait.observe(now - (core.round.first_push or now))
        core.metrics.round_duration.observe(now - core.round.opened)
        core.metrics.rounds.inc()
        if core.round.timed_out:
            core.metrics.barrier_timeouts.inc()
        core.metrics.model_version.set(core.model.version)
        core.metrics.round_reward.set(record.reward_mean)
        for w in weights:
            core.metrics.aggregation_weight.observe(float(w))
        # Open the next round.
        core.round = Round(opened=now)
        core.folder.sums.reset()
        core.rounds_completed, core.env_steps = core.counters_after_step
        core._update_active_gauge()
        # The listeners (round log, TensorBoard) have the round before any worker has its answer.
        for listener in core.listeners:
            try:
                listener(record)
            except Exception:  # a broken listener must not stop training
                log.exception("round listener failed")
        core.releases.announce()
        if post is not None:
            task = asyncio.ensure_future(asyncio.to_thread(_after_release, post, core.model.version))
            core._background.add(task)
            task.add_done_callback(core._background.discard)

    def _step(self, alpha: float, beta: float, arrivals: list[Arrival]):
        core = self.core
        sums: Any = core.folder.sums
        update, finite = None, False
        if isinstance(core.rule, Robust):
            self._robust = core.rule.merge(sums, [a.row for a in arrivals], core.model.update_buffers)
        else:
            buffers = core.model.update_buffers
            update = sums.merged_views(alpha, beta, {n: b.dtype for n, b in buffers.items()})
            if update is None:
                sums.merged_into(alpha, beta, buffers)
            # Every push was finite; their norms bound the merge, which then needs no check of its own.
            finite = sums.merge_bound(alpha, beta, [a.score for a in arrivals],
                                      [a.norm for a in arrivals]) < core.model.update_limit
        with torch_threads(1 if core.model.nbytes < ONE_THREAD_STEP_BYTES else None):
            core.model.step(sums.statistics(), core.kind, update, finite)
        core.model.release()
        if core.after_step is None:
            return None
        try:
            return core.after_step(core)
        except Exception:  # the step is done: say so, and go on without this checkpoint
            log.exception("version %d: the update was applied and released, but its checkpoint could not "
                          "be prepared; the latest checkpoint on disk is older", core.model.version)
            return None

    def _record(self, arrivals: list[Arrival], weights: Sequence[float], discarded: Sequence[float], now: float,
                round_steps: int) -> RoundRecord:
        core = self.core
        core.last_round = [
            WorkerWeight(worker_id=a.member.worker_id, worker_index=a.member.index, weight=float(w),
                         reward=a.update.reward, loss=a.update.loss, num_samples=a.update.num_samples)
            for a, w in zip(arrivals, weights)]
        core.last_round_metrics = mean_metrics([a.metrics for a in arrivals])
        workers = [{"id": a.member.worker_id, "index": a.member.index, "reward": a.update.reward,
                    "loss": a.update.loss, "weight": float(w), "samples": a.update.num_samples,
                    "env_steps": a.env_steps, "lag": a.lag, "metrics": a.metrics, "norm": a.norm,
                    "clipped": a.clipped, "discarded": float(d)}
                   for a, w, d in zip(arrivals, weights, discarded)]
        if core.policy.asynchronous:
            for entry, a in zip(workers, arrivals):
                entry["staleness"] = a.staleness
        return RoundRecord(
            round=core.model.version - 1, version=core.model.version, time=now - core._start, wall=time.time(),
            env_steps=core.counters_after_step[1], round_env_steps=round_steps,
            reward_mean=_mean([a.update.reward for a in arrivals]),
            loss_mean=_mean([a.update.loss for a in arrivals]), aggregator=core.rule.name,
            workers=workers,
            dropped=list(core.round.dropped), timed_out=core.round.timed_out,
            clipped=[a.member.worker_id for a in arrivals if a.clipped],
            discarded=[a.member.worker_id for a, d in zip(arrivals, discarded) if d >= 1.0],
            duration=now - (core.round.first_push or now), round_seconds=now - core.round.opened,
            metrics=dict(core.last_round_metrics))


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
