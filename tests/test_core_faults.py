"""Fault cases driven directly on the transport-free core (no gRPC), with asyncio."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from rlps.server import errors
from rlps.server.core import ParameterServerCore, Settings
from rlps.tuning import INLINE_BYTES
from rlps.v1 import parameter_server_pb2 as pb
from conftest import chunks, header, spec_protos


async def started(settings: Settings, n: int, init: dict) -> ParameterServerCore:
    core = ParameterServerCore(settings)
    for i in range(n):
        core.join(f"w{i}", spec_protos(init))
    await core.push(header("w0", 0, init, kind=pb.INITIAL), chunks(init))
    return core


INIT = {"a": np.zeros(8, np.float32)}


def test_push_cancelled_mid_stream_counts_nothing_and_the_round_goes_on():
    """The last push of a round is cancelled (its handler goes away) while its data is half in."""
    async def main():
        core = await started(Settings(barrier_size=2, aggregator="sum", optimizer="sgd", lr=1.0), 2, INIT)
        g = {"a": np.ones(8, np.float32)}  # 32 bytes: two chunks
        await core.push(header("w0", 0, g), chunks(g))
        gate, waiting = asyncio.Event(), asyncio.Event()
        task = asyncio.ensure_future(core.push(header("w1", 0, g), chunks(g, gate, waiting)))
        await asyncio.wait_for(waiting.wait(), 5)  # the first chunk is in, the second held back
        assert not task.done() and not core.arrivals["w1"].folded
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        # Nothing of w1 counted: the round is open with w0's fold only, the model unchanged.
        assert "w1" not in core.arrivals and core.members["w1"].last_version is None
        st = core.status()
        assert (st.version, st.pushes_in_round, core.round.closing) == (0, 1, False)
        assert np.frombuffer((await core.pull(0))[2], np.float32).tolist() == [0.0] * 8
        # w1 sends the whole push again: folded once, the round closes with 1 + 1.
        ack = await asyncio.wait_for(core.push(header("w1", 0, g), chunks(g)), 5)
        assert not ack.duplicate
        v, _, snap = await asyncio.wait_for(core.pull(1), 5)
        assert v == 1 and np.frombuffer(snap, np.float32).tolist() == [-2.0] * 8
        await core.push(header("w0", 1, g), chunks(g))  # the next round opens normally
        assert core.status().pushes_in_round == 1
    asyncio.run(main())


def test_push_cancelled_while_waiting_for_its_turn_is_waited_for_again():
    """w1's data is all in and validated, but it folds only after w0: cancelled while it waits,
    it is not folded, and w0's fold does not close the round without it."""
    async def main():
        core = await started(Settings(barrier_size=2, aggregator="sum", optimizer="sgd", lr=1.0), 2, INIT)
        g = {"a": np.ones(8, np.float32)}
        consumed = asyncio.Event()
        task = asyncio.ensure_future(core.push(header("w1", 0, g), chunks(g, consumed=consumed)))
        await asyncio.wait_for(consumed.wait(), 5)
        a = core.arrivals["w1"]
        assert not task.done() and not a.folded and not a.turn.is_set()  # waits for w0's fold
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        assert "w1" not in core.arrivals
        await core.push(header("w0", 0, g), chunks(g))
        st = core.status()
        assert (st.version, st.pushes_in_round, core.round.closing) == (0, 1, False)  # w1 is waited for
        await asyncio.wait_for(core.push(header("w1", 0, g), chunks(g)), 5)
        v, _, snap = await asyncio.wait_for(core.pull(1), 5)
        assert v == 1 and np.frombuffer(snap, np.float32).tolist() == [-2.0] * 8  # 1 + 1
    asyncio.run(main())


def test_concurrent_retries_of_a_failed_push_fold_once():
    async def main():
        core = await started(Settings(barrier_size=2, aggregator="sum", optimizer="sgd", lr=1.0), 2, INIT)
        g = {"a": np.ones(8, np.float32)}
        gate, waiting = asyncio.Event(), asyncio.Event()
        first = asyncio.ensure_future(core.push(header("w0", 0, g), chunks(g, gate, waiting)))
        await asyncio.wait_for(waiting.wait(), 5)  # the first attempt is mid-stream
        retries = [asyncio.ensure_future(core.push(header("w0", 0, g), chunks(g))) for _ in range(2)]
        await asyncio.sleep(0)  # one loop pass: each retry runs up to its wait for the first attempt
        assert not any(r.done() for r in retries)
        first.cancel()  # the stream in progress is cut
        results = await asyncio.gather(*retries)
        assert sorted(r.duplicate for r in results) == [False, True]
        await core.push(header("w1", 0, g), chunks(g))
        _, _, snap = await asyncio.wait_for(core.pull(1), 5)
        assert np.frombuffer(snap, np.float32).tolist() == [-2.0] * 8  # 1 + 1, not 1 + 1 + 1
    asyncio.run(main())


def test_silent_reactivated_worker_does_not_block_turns_after_the_timeout():
    async def main():
        core = await started(Settings(barrier_size=3, aggregator="sum", barrier_timeout=0.2), 3, INIT)
        g = {"a": np.ones(8, np.float32)}
        # w0 never pushes: w1 and w2 wait for its turn until the timeout drops it.
        await asyncio.wait_for(asyncio.gather(*(core.push(header(w, 0, g), chunks(g)) for w in ("w1", "w2"))), 5)
        await asyncio.wait_for(core.pull(1), 5)
        assert not core.members["w0"].active and core.members["w2"].active
        core.join("w0", spec_protos(INIT))  # re-joins, then dies without pushing
        await asyncio.wait_for(asyncio.gather(*(core.push(header(w, 1, g), chunks(g)) for w in ("w1", "w2"))), 5)
        v, _, _ = await asyncio.wait_for(core.pull(2), 5)
        assert v == 2 and not core.members["w0"].active
    asyncio.run(main())


@pytest.mark.parametrize("dtype,value,aggregator,k", [
    (np.float16, 40000, "sum", 2),  # each finite; their sum overflows float16
    (np.float32, 3e38, "sum", 2),  # ... float32
    (np.float32, 1e38, "avg", 4),  # the float32 sum overflows before the 1/k
    (np.float32, 3e38, "l-weighted", 2),  # float64 sums; the update overflows float32
])
def test_overflowing_merge_releases_the_weights_unchanged(dtype, value, aggregator, k):
    async def main():
        init = {"h": np.zeros(4, dtype)}
        core = await started(Settings(barrier_size=k, aggregator=aggregator, optimizer="sgd", lr=1.0), k, init)
        g = {"h": np.full(4, value, dtype)}
        for i in range(k):
            await core.push(header(f"w{i}", 0, g), chunks(g))
        v, _, snap = await asyncio.wait_for(core.pull(1), 5)
        assert v == 1 and np.frombuffer(snap, dtype).tolist() == [0.0] * 4
        assert core.metrics.registry.get_sample_value("rlps_rejected_requests_total", {"reason": "step_failed"}) == 1
    asyncio.run(main())


def test_refused_initial_proposal_does_not_fix_the_layout():
    async def main():
        core = ParameterServerCore(Settings(barrier_size=1, aggregator="sum"))
        core.join("w0", [])
        bad = {"a": np.array([np.nan] * 4, np.float32)}
        with pytest.raises(errors.InvalidUpdate, match="non-finite"):
            await core.push(header("w0", 0, bad, kind=pb.INITIAL), chunks(bad))
        assert core.model.specs is None and not core.model.initialized
        good = {"b": np.zeros(3, np.float64)}
        await core.push(header("w0", 0, good, kind=pb.INITIAL), chunks(good))
        assert [s.name for s in core.model.specs] == ["b"]
    asyncio.run(main())


def test_pull_of_an_unknown_worker_is_refused():
    async def main():
        core = await started(Settings(barrier_size=1, aggregator="sum"), 1, INIT)
        with pytest.raises(errors.UnknownWorker):
            await core.pull(0, "ghost")
        assert (await core.pull(0, "w0"))[0] == 0 and (await core.pull(0))[0] == 0
    asyncio.run(main())


def test_push_cancelled_during_a_threaded_fold_is_counted_once():
    """Large models fold in a worker thread; the push's handler is cancelled (its client went
    away) while that thread folds. The thread cannot be stopped, so the push must count as
    in (a retry is a duplicate) or not at all: after the retry the round holds 1 + 1."""
    import threading

    async def main():
        n = 1_200_000  # 4.8 MB, above rlps.tuning.INLINE_BYTES: numeric work runs in threads
        assert n * 4 >= INLINE_BYTES
        init = {"a": np.zeros(n, np.float32)}
        core = await started(Settings(barrier_size=2, aggregator="sum", optimizer="sgd", lr=1.0), 2, init)
        g = {"a": np.ones(n, np.float32)}
        await core.push(header("w0", 0, g), chunks(g, size=1 << 20))
        in_fold, release, done = threading.Event(), threading.Event(), threading.Event()
        fold = core.folder.fold

        def held_fold(*args):  # the fold as it is, held in its thread until the handler is cancelled
            in_fold.set()
            release.wait(10)
            try:
                return fold(*args)
            finally:
                done.set()

        core.folder.fold = held_fold
        task = asyncio.ensure_future(core.push(header("w1", 0, g), chunks(g, size=1 << 20)))
        assert await asyncio.to_thread(in_fold.wait, 10)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        release.set()
        assert await asyncio.to_thread(done.wait, 10)
        core.folder.fold = fold
        await asyncio.wait_for(core.push(header("w1", 0, g), chunks(g, size=1 << 20)), 10)
        v, _, snap = await asyncio.wait_for(core.pull(1), 10)
        assert v == 1 and np.frombuffer(snap, np.float32)[:4].tolist() == [-2.0] * 4  # not -3: folded twice
    asyncio.run(main())


async def _ready(core: ParameterServerCore, workers: list[str]) -> None:
    """Until each of these workers' pushes is all in and waits for its turn (a bounded wait for
    the state the next step needs, not a timing assumption)."""
    async def poll():
        while not all(w in core.arrivals and core.arrivals[w].ready is not None for w in workers):
            await asyncio.sleep(0)
    await asyncio.wait_for(poll(), 5)


@pytest.mark.parametrize("rule", ["sum", "r-weighted"])
def test_pushes_in_before_a_turn_fold_together_as_one_by_one(rule):
    """w1..w3 are all in while w0 has not pushed: when w0's turn comes they fold with it in one
    pass (rlps_pushes_folded_together_total), and the weights, norms and round are those of the
    four pushes folded one by one in index order (the same bytes)."""
    rng = np.random.default_rng(7)
    init = {"a": rng.standard_normal((300, 301)).astype(np.float32), "b": rng.standard_normal(7).astype(np.float32)}
    g = [{k: rng.standard_normal(v.shape).astype(np.float32) for k, v in init.items()} for _ in range(4)]

    async def run(together: bool):
        settings = Settings(barrier_size=4, aggregator=rule, optimizer="adam", lr=0.01)
        core = await started(settings, 4, init)
        records = []
        core.listeners.append(records.append)
        push = [lambda i=i: core.push(header(f"w{i}", 0, g[i], reward=10.0 * i + 1), chunks(g[i], size=1 << 16))
                for i in range(4)]
        if together:
            later = [asyncio.ensure_future(push[i]()) for i in (3, 1, 2)]
            await _ready(core, ["w1", "w2", "w3"])
            assert not any(t.done() for t in later) and not any(a.folded for a in core.arrivals.values())
            acks = [await push[0]()] + list(await asyncio.gather(*later))
        else:
            acks = [await push[i]() for i in range(4)]
        assert [a.duplicate for a in acks] == [False] * 4
        v, _, snap = await asyncio.wait_for(core.pull(1), 5)
        folded = core.metrics.registry.get_sample_value("rlps_pushes_folded_together_total")
        return v, bytes(snap), [(w["id"], w["norm"], w["weight"]) for w in records[0].workers], folded

    v1, w1, rec1, n1 = asyncio.run(run(True))
    v0, w0, rec0, n0 = asyncio.run(run(False))
    assert (v1, v0) == (1, 1) and (n1, n0) == (3, 0)
    assert w1 == w0 and rec1 == rec0


def test_push_folded_by_the_one_before_it_then_cancelled_counts_once():
    """w1 is folded with w0's push; its own handler is cancelled before it answers: it is in
    (the round closes with 1 + 1) and its retry is a duplicate."""
    async def main():
        core = await started(Settings(barrier_size=2, aggregator="sum", optimizer="sgd", lr=1.0), 2, INIT)
        g = {"a": np.ones(8, np.float32)}
        task = asyncio.ensure_future(core.push(header("w1", 0, g), chunks(g)))
        await _ready(core, ["w1"])
        a1, fold_together = core.arrivals["w1"], core.policy.fold_together

        def then_cancel(*args):  # w1's handler is cancelled right after w0's pass folded it
            folded = fold_together(*args)
            assert folded == [a1] and not task.done()
            task.cancel()
            return folded

        core.policy.fold_together = then_cancel
        await core.push(header("w0", 0, g), chunks(g))
        with pytest.raises(asyncio.CancelledError):
            await task
        assert a1.folded
        v, _, snap = await asyncio.wait_for(core.pull(1), 5)
        assert v == 1 and np.frombuffer(snap, np.float32).tolist() == [-2.0] * 8
        assert (await core.push(header("w1", 0, g), chunks(g))).duplicate
    asyncio.run(main())


def test_a_small_models_step_runs_on_one_torch_thread_and_restores_the_count(monkeypatch):
    """A model folded on the event loop steps with one torch thread (a two-thread team waits for
    the core the workers hold); the process's thread count is unchanged afterwards."""
    import torch

    from rlps.server import model

    seen, step = [], model.optimizer_step

    def counting_step(*a, **kw):
        seen.append(torch.get_num_threads())
        return step(*a, **kw)

    monkeypatch.setattr(model, "optimizer_step", counting_step)

    async def main():
        core = await started(Settings(barrier_size=1, aggregator="sum", optimizer="sgd", lr=1.0), 1, INIT)
        await core.push(header("w0", 0, INIT), chunks(INIT))
        await asyncio.wait_for(core.pull(1), 5)
        return seen

    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        assert asyncio.run(main()) == [1] and torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


@pytest.mark.parametrize("n", [1000, 1_200_000])  # measured by the check (small) or by the fold (4.8 MB)
def test_the_round_records_each_pushs_norm_whichever_pass_measures_it(n):
    async def main():
        rng = np.random.default_rng(n)
        init = {"a": np.zeros(n, np.float32)}
        core = await started(Settings(barrier_size=2, aggregator="sum", optimizer="sgd", lr=1.0), 2, init)
        records = []
        core.listeners.append(records.append)
        g = [{"a": rng.standard_normal(n).astype(np.float32) * (i + 1)} for i in range(2)]
        await asyncio.gather(*(core.push(header(f"w{i}", 0, g[i]), chunks(g[i], size=1 << 20)) for i in range(2)))
        await asyncio.wait_for(core.pull(1), 10)
        want = [float(np.sqrt(np.sum(x["a"].astype(np.float64) ** 2))) for x in g]
        assert [w["norm"] for w in records[0].workers] == pytest.approx(want, rel=1e-5)
    asyncio.run(main())


class _Writer:
    """A socket session's write side (servicer.DirectWriter), recording what is written when."""

    def __init__(self, core: ParameterServerCore, writable: bool):
        self.core, self.writable, self.written = core, writable, []

    def writable_now(self) -> bool:
        return self.writable

    def write_now(self, item) -> None:
        self.written.append((self.core.model.version, self.core.round.closing, item.data))


def test_answers_written_at_the_release_are_the_pulls_own_and_counted_once():
    """A session pull waiting at the barrier is answered at the release itself when its socket
    can take the answer now (nothing is yielded then), and in its turn otherwise: the same
    bytes either way, and every pull counted once in the metrics."""
    from rlps.server.servicer import ParameterServerServicer

    async def main():
        core = await started(Settings(barrier_size=2, aggregator="sum", optimizer="sgd", lr=1.0), 2, INIT)
        servicer = ParameterServerServicer(core)
        direct, blocked = _Writer(core, True), _Writer(core, False)
        woke_before_write = []

        async def pull(writer: _Writer, worker: str) -> list[bytes]:
            req = pb.PullRequest(worker_id=worker, min_version=1, inline=True)
            items = [x.data async for x in servicer.session_pull(req, direct=writer)]
            woke_before_write.append(not writer.written and writer.writable)
            return items

        tasks = [asyncio.ensure_future(pull(direct, "w0")), asyncio.ensure_future(pull(blocked, "w1"))]
        for _ in range(1000):  # loop passes until both wait at the barrier (no timing involved)
            if core.releases.answering == 2:
                break
            await asyncio.sleep(0)
        assert core.releases.answering == 2, "the session pulls do not wait with an answer for the release"
        g = {"a": np.ones(8, np.float32)}
        for i in range(2):
            await core.push(header(f"w{i}", 0, g), chunks(g))
        items0, items1 = await asyncio.wait_for(asyncio.gather(*tasks), 5)
        return core, direct, blocked, items0, items1, woke_before_write

    core, direct, blocked, items0, items1, woke_before_write = asyncio.run(main())
    assert items0 == [] and blocked.written == [] and not any(woke_before_write)
    (version, closing, answer), = direct.written
    assert version == 1 and not closing  # at the release of version 1, before the waiter woke
    assert items1 == [answer]  # the same answer, in its turn
    msg = pb.SessionResponse.FromString(answer)
    assert msg.weights.version == 1
    assert np.frombuffer(msg.weights.data, np.float32).tolist() == [-2.0] * 8
    sample = core.metrics.registry.get_sample_value
    assert sample("rlps_pull_bytes_total") == 2 * INIT["a"].nbytes
    assert sample("rlps_grpc_request_duration_seconds_count", {"method": "PullWeights"}) == 2


def test_every_exchange_of_a_round_is_answered_at_the_release_the_last_pushers_too():
    """Socket sessions exchanging at the barrier: the push that closes the round waits for the
    release like the others (a small model folds on the loop), so all k answers are written by
    the release, none in a task's turn afterwards."""
    from rlps.server.servicer import ParameterServerServicer

    async def main():
        core = await started(Settings(barrier_size=3, aggregator="sum", optimizer="sgd", lr=1.0), 3, INIT)
        servicer = ParameterServerServicer(core)
        writers = [_Writer(core, True) for _ in range(3)]
        g = {"a": np.ones(8, np.float32)}

        async def session(i: int) -> list:
            hdr = header(f"w{i}", 0, g)
            hdr.data = g["a"].tobytes()

            async def requests():
                yield pb.SessionRequest(exchange=hdr)

            return [x async for x in servicer.Session(requests(), None, direct=writers[i])]

        yielded = [await asyncio.wait_for(asyncio.gather(*(session(i) for i in range(3))), 5)]
        return writers, yielded

    writers, yielded = asyncio.run(main())
    assert yielded == [[[], [], []]]
    for w in writers:
        (version, closing, answer), = w.written
        msg = pb.SessionResponse.FromString(answer)
        assert version == 1 and not closing and msg.exchanged.ack.next_version == 1
        assert np.frombuffer(msg.exchanged.weights.data, np.float32).tolist() == [-3.0] * 8
