"""How pushes become rounds: the synchronous barrier, or the asynchronous apply.

The core (core.py) owns the state (members, the open round, the sums, the model) and the
steps every push takes whatever the mode: its checks, its intake (intake.py), its fold, the
close (rule, step, release). A policy decides how a push that passed the checks enters a
round, in what order pushes fold, when a round may close, and which scores the rule weighs:

- ``SyncBarrier`` (``--mode sync``, the paper's): one round per version; pushes fold in
  worker-index order, so the weights are bit-for-bit the same for the same seed and worker
  count whatever the arrival order; the round closes when every active worker is in (or at
  the barrier timeout with a quorum, dropping the stragglers). Pushes that are in before
  their turn fold together with the one whose turn it is, in one pass.
- ``AsyncApply`` (``--mode async``): every push is a one-push round, applied one at a time in
  the order its bytes finished arriving; a push more than ``--max-staleness`` versions
  behind is refused, and the score-weighted rules weigh a push against the scores of the
  last ``--async-window`` pushes.
"""

from __future__ import annotations

import asyncio
import itertools
import time
from collections import deque
from dataclasses import replace
from typing import TYPE_CHECKING, AsyncIterator

from rlps.server import errors
from rlps.server.intake import segment_of, validate
from rlps.server.records import Ack
from rlps.server.sums import RoundSums
from rlps.tuning import INLINE_BYTES
from rlps.v1 import parameter_server_pb2 as pb
from rlps.wire import Spec

if TYPE_CHECKING:
    from rlps.server.core import ParameterServerCore
    from rlps.server.round import Arrival, Member


class Policy:
    """What differs between the modes; the core calls these and nothing else of the mode."""

    #: Whether each push is its own round (the round log then records its staleness).
    asynchronous = False

    def __init__(self, core: "ParameterServerCore"):
        self.core = core
        #: The scores the score-weighted rules weigh the next push against (async; kept in
        #: checkpoints so that a resumed run weighs as the stopped one would have).
        self.window: deque[float] = deque(maxlen=core.settings.effective_window)

    async def push(self, member: "Member", header: pb.PushHeader, data: AsyncIterator[bytes],
                   specs: list[Spec], metrics: dict[str, float]) -> Ack:
        raise NotImplementedError

    def blocking_index(self) -> int | None:
        """The lowest worker index whose fold the round waits for (None: no order)."""
        return None

    def complete(self) -> bool:
        """Whether the open round, every push of it folded, may close."""
        raise NotImplementedError

    def weighed(self, scores: list[float]) -> list[float]:
        """The scores the rule's coefficients come from, given the round's own."""
        return scores

    def forget(self, arrival: "Arrival") -> None:
        """A push that was abandoned before its fold."""


class SyncBarrier(Policy):
    """The synchronous barrier: one round per version, folds in worker-index order."""

    async def push(self, member: "Member", header: pb.PushHeader, data: AsyncIterator[bytes],
                   specs: list[Spec], metrics: dict[str, float]) -> Ack:
        """Take the push into the open round: its bytes are received at once, its fold waits
        for its turn (every lower-index active worker folded); the last fold closes the round."""
        core = self.core
        version = header.version
        # A retry while an earlier attempt still streams: that attempt's outcome decides.
        while (previous := core.round.arrivals.get(member.worker_id)) is not None and not previous.folded:
            await asyncio.shield(previous.done)
        if member.last_version == version:
            return Ack.of(version, duplicate=True)
        if version != core.model.version or core.round.closing:
            if not member.active:
                # A dropped straggler that pushes late is alive: wait for it again.
                member.active = True
                core._update_active_gauge()
            if version > core.model.version:
                raise errors.StaleVersion(
                    f"version {version} is from the future: the open round is {core.model.version}",
                    "future_version")
            raise errors.StaleVersion(
                f"stale push: version {version} is closed, the open round is "
                f"{core.model.version + (1 if core.round.closing else 0)}; pull the latest weights")
        segment = segment_of(member, header, specs) if header.HasField("shm") else None
        arrival = core._arrival(member, header, metrics)
        core.round.arrivals[member.worker_id] = arrival
        member.active = True
        now = time.monotonic()
        if core.round.first_push is None:
            core.round.first_push = now
            core.round.timer = asyncio.get_running_loop().call_later(
                core.settings.barrier_timeout, core._on_timeout, core.round)
        core._drop_stragglers_if_due()
        core._wake_turns()
        work, buffer = await core._receive_push(arrival, header, data, specs, segment)
        if arrival.folded:  # folded with the pushes before it, in one pass: committed already
            return Ack.of(version)
        if core.model.nbytes < INLINE_BYTES:
            # Folded on the event loop: nothing in _commit suspends, so no cancel can land
            # midway, and this push waits for the release (released_version) before the close
            # runs: the round's last pusher is answered with the others at the release.
            return await self._commit(work, arrival, buffer, version)
        # From here the push is committed: a fold in a thread cannot be stopped, so the fold
        # and its bookkeeping run to the end even if this handler is cancelled (a retry then
        # finds the push in and is acknowledged as a duplicate, never folded twice).
        commit = asyncio.ensure_future(self._commit(work, arrival, buffer, version))
        commit.add_done_callback(_retrieved)
        return await asyncio.shield(commit)

    async def _commit(self, work: tuple, arrival: "Arrival", buffer: bytearray | None, version: int) -> Ack:
        core = self.core
        followers = self._followers(arrival)
        try:
            if followers:
                followers = self.fold_together(arrival, followers)
            else:
                await core.folder.offload(*work)
        except BaseException:
            core._abandon(arrival, buffer)
            raise
        self._folded(arrival, buffer, version)
        for a in followers:
            self._folded(a, a.ready[3], version)
            a.turn.set()  # its handler answers it
        core._wake_turns()
        core._close_soon()
        return Ack.of(version)

    def _folded(self, arrival: "Arrival", buffer: bytearray | None, version: int) -> None:
        """A push is in the round's sums: count it, and answer its handler."""
        self.core.count_folded(arrival, buffer, version)
        arrival.done.set_result(True)

    def _followers(self, arrival: "Arrival") -> list["Arrival"]:
        """The pushes whose turns come right after this one's and that are in already, when
        they can fold with it in one pass (`fold_together`): small models (folded on the
        event loop, so nothing can happen to them meanwhile), sums (not a buffered rule),
        no clipping, the same plan. In worker-index order, as the turns would go."""
        core = self.core
        if (core.model.nbytes >= INLINE_BYTES or core.clip_norm is not None
                or not isinstance(core.sums, RoundSums) or arrival.ready is None):
            return []
        runs, out = core.folder.runs(arrival.ready[0]), []
        # members are in index order (a member's index is its place): the ones after this push's
        for m in itertools.islice(core.members.values(), arrival.member.index + 1, None):
            if not m.active:
                continue
            a = core.round.arrivals.get(m.worker_id)
            if a is None and core.round.timed_out:
                continue  # not waited for: the turns skip it too
            # A push whose turn is set already is its own handler's to fold (an inactive
            # leader's turn can come with the next one's): taking it too would fold it twice.
            if (a is None or a.folded or a.ready is None or a.turn.is_set()
                    or core.folder.runs(a.ready[0]) is not runs):
                break
            out.append(a)
        return out

    def fold_together(self, leader: "Arrival", followers: list["Arrival"]) -> list["Arrival"]:
        """Check the shared-memory pushes among them, then fold the leader and the followers
        up to the first that fails its check with RoundSums.fold_many: the sums of folding
        them one by one, bit for bit. Returns the followers folded (one that failed is refused
        at its own turn, which comes next); the leader's own refusal raises, folding none."""
        core = self.core
        group = []
        for a in (leader, *followers):
            specs, payload, in_shm, _ = a.ready
            if in_shm:
                try:
                    a.set_norm(validate(specs, payload, core.folder.runs(specs)))
                except errors.Refused:
                    if a is leader:
                        raise
                    break
            group.append(a)
        core.sums.fold_many([a.ready[1] for a in group], core.folder.runs(leader.ready[0]), [a.score for a in group])
        for a in group:
            if a.ready[2]:
                core.folder.count_shm_push(a.ready[0])
        core.metrics.folded_together.inc(len(group) - 1)
        return group[1:]

    def blocking_index(self) -> int | None:
        """The lowest index whose fold the round waits for: active, not folded, and
        (before the timeout) whether or not it has pushed yet."""
        core = self.core
        best = None
        for m in core.members.values():
            if not m.active or (best is not None and m.index >= best):
                continue
            a = core.round.arrivals.get(m.worker_id)
            if (a is not None and a.folded) or (a is None and core.round.timed_out):
                continue
            best = m.index
        return best

    def need(self) -> int:
        """Until `barrier_size` workers have joined, a round waits for that many pushes (the
        barrier assembles); afterwards it waits for the active workers (a dropped straggler
        or a worker that left is not waited for)."""
        size = self.core.settings.barrier_size
        return size if len(self.core.members) < size else 1

    def complete(self) -> bool:
        core = self.core
        active = {m.worker_id for m in core.members.values() if m.active}
        if active <= core.round.arrivals.keys() and len(core.round.arrivals) >= self.need():
            return True
        return core.round.timed_out and len(core.round.arrivals) >= core.settings.min_workers


class AsyncApply(Policy):
    """Every push a one-push round, applied at once under a lock, in arrival order."""

    asynchronous = True

    def __init__(self, core: "ParameterServerCore"):
        super().__init__(core)
        #: Pushes between their header and their answer, by worker id.
        self.pending: dict[str, "Arrival"] = {}
        self._apply_lock = asyncio.Lock()

    def complete(self) -> bool:
        return True  # a one-push round

    def weighed(self, scores: list[float]) -> list[float]:
        # A scored rule weighs the push against the window of the latest pushes' scores.
        return list(self.window) if self.core.rule.scored else scores

    def forget(self, arrival: "Arrival") -> None:
        wid = arrival.member.worker_id
        if self.pending.get(wid) is arrival:
            del self.pending[wid]

    async def push(self, member: "Member", header: pb.PushHeader, data: AsyncIterator[bytes],
                   specs: list[Spec], metrics: dict[str, float]) -> Ack:
        """One push applied at once (async mode): staged and validated as in sync mode, then
        folded and closed as a one-push round under the apply lock (arrival order)."""
        core = self.core
        version = header.version
        # A retry while an earlier attempt is still in flight: that attempt's outcome decides.
        while (previous := self.pending.get(member.worker_id)) is not None:
            await asyncio.shield(previous.done)
        if member.last_version == version:
            return replace(member.last_ack, duplicate=True) if member.last_ack else Ack.of(version, True)
        self._check_staleness(version, core.released)
        segment = segment_of(member, header, specs) if header.HasField("shm") else None
        arrival = core._arrival(member, header, metrics)
        arrival.turn.set()  # no barrier order: the apply lock serialises
        self.pending[member.worker_id] = arrival
        member.active = True
        work, buffer = await core._receive_push(arrival, header, data, specs, segment, then=self._apply_lock.acquire)
        # Committed as in sync mode: the fold and the close run to the end even if this
        # handler is cancelled (a retry then gets the answer as a duplicate).
        commit = asyncio.ensure_future(self._commit_async(work, arrival, buffer, version))
        commit.add_done_callback(_retrieved)
        return await asyncio.shield(commit)

    def _check_staleness(self, version: int, latest: int) -> None:
        core = self.core
        if version > latest:
            raise errors.StaleVersion(f"version {version} is from the future: the latest is {latest}",
                                      "future_version")
        limit = core.settings.max_staleness
        if limit is not None and latest - version > limit:
            raise errors.StaleVersion(
                f"too stale: version {version} is {latest - version} behind the latest ({latest}), "
                f"more than --max-staleness {limit}; pull the latest weights", "too_stale")

    async def _commit_async(self, work: tuple, arrival: "Arrival", buffer: bytearray | None, version: int) -> Ack:
        """Under the apply lock: fold into the empty sums and close the one-push round."""
        core = self.core
        member = arrival.member
        try:
            try:
                # No close is running (the lock's previous holder waited for its own).
                self._check_staleness(version, core.model.version)
                arrival.staleness = core.model.version - version
                core.round.arrivals[member.worker_id] = arrival
                core.round.first_push = time.monotonic()
                await core.folder.offload(*work)
            except BaseException:
                core._abandon(arrival, buffer)
                raise
            core.count_folded(arrival, buffer, version)
            core.metrics.push_staleness.observe(arrival.staleness)
            self.window.append(arrival.score)
            core._close_soon()
            await core.round.close_task
            member.last_ack = ack = Ack(round=core.model.version - 1, next_version=core.model.version)
            self.forget(arrival)
            arrival.done.set_result(True)
            return ack
        finally:
            if not arrival.done.done():  # an unexpected failure after the fold: never wedge a retry
                self.forget(arrival)
                arrival.done.set_result(False)
            self._apply_lock.release()


def _retrieved(task: asyncio.Future) -> None:
    """Mark a commit's outcome as seen: its handler may have gone (the refusal it raised was
    for that handler alone, and the round has been cleaned up)."""
    if not task.cancelled():
        task.exception()
