"""Fault cases driven directly on the transport-free core (no gRPC), with asyncio."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from rlps.server import errors
from rlps.server.core import ParameterServerCore, Settings
from rlps.v1 import parameter_server_pb2 as pb
from rlps.wire import iter_chunks, specs_of


def spec_protos(t):
    return [s.to_proto() for s in specs_of(t)]


async def chunks(tensors, gate: asyncio.Event | None = None):
    for i, c in enumerate(iter_chunks([memoryview(v).cast("B") for v in tensors.values()], 16)):
        if gate is not None and i == 1:
            await gate.wait()
        yield c


def header(wid, version, tensors, kind=pb.GRADIENT, reward=0.0, loss=1.0):
    total = sum(v.nbytes for v in tensors.values())
    return pb.PushHeader(worker_id=wid, version=version, kind=kind, tensors=spec_protos(tensors), reward=reward,
                         loss=loss, num_samples=1, total_bytes=total)


async def started(settings: Settings, n: int, init: dict) -> ParameterServerCore:
    core = ParameterServerCore(settings)
    for i in range(n):
        core.join(f"w{i}", spec_protos(init))
    await core.push(header("w0", 0, init, kind=pb.INITIAL), chunks(init))
    return core


INIT = {"a": np.zeros(8, np.float32)}


def test_cancelled_last_push_does_not_wedge_the_round():
    async def main():
        core = await started(Settings(barrier_size=2, aggregator="sum", optimizer="sgd", lr=1.0), 2, INIT)
        g = {"a": np.ones(8, np.float32)}
        await core.push(header("w0", 0, g), chunks(g))
        task = asyncio.ensure_future(core.push(header("w1", 0, g), chunks(g)))
        await task  # the last push is acknowledged once folded ...
        task.cancel()  # ... and its handler going away cannot stop the close
        v, _, snap = await asyncio.wait_for(core.pull(1), 5)
        assert v == 1 and np.frombuffer(snap, np.float32).tolist() == [-2.0] * 8
        await core.push(header("w0", 1, g), chunks(g))  # the next round opens normally
        assert core.status().pushes_in_round == 1
    asyncio.run(main())


def test_concurrent_retries_of_a_failed_push_fold_once():
    async def main():
        core = await started(Settings(barrier_size=2, aggregator="sum", optimizer="sgd", lr=1.0), 2, INIT)
        g = {"a": np.ones(8, np.float32)}
        gate = asyncio.Event()
        first = asyncio.ensure_future(core.push(header("w0", 0, g), chunks(g, gate)))
        await asyncio.sleep(0.01)
        retries = [asyncio.ensure_future(core.push(header("w0", 0, g), chunks(g))) for _ in range(2)]
        await asyncio.sleep(0.01)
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


def test_overflowing_merge_releases_the_weights_unchanged():
    async def main():
        init = {"h": np.zeros(4, np.float16)}
        core = await started(Settings(barrier_size=2, aggregator="sum", optimizer="sgd", lr=1.0), 2, init)
        g = {"h": np.full(4, 40000, np.float16)}  # each finite; their sum overflows float16
        await core.push(header("w0", 0, g), chunks(g))
        await core.push(header("w1", 0, g), chunks(g))
        v, _, snap = await asyncio.wait_for(core.pull(1), 5)
        assert v == 1 and np.frombuffer(snap, np.float16).tolist() == [0.0] * 4
        assert core.metrics.rejected.labels("step_failed")._value.get() == 1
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
