"""The synchronous barrier through a real gRPC server on loopback, with concurrent clients."""

from __future__ import annotations

import asyncio
import itertools
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from rlps.client import StalePushError
from rlps.server.core import ParameterServerCore, Settings
from rlps.v1 import parameter_server_pb2 as pb
from conftest import chunks, clients, header, model, scrape, spec_protos, weights_bytes


def grads(init, value):
    return {k: np.full_like(v, value) for k, v in init.items()}


def push_all(cs, version, init, rewards=None, losses=None):
    """Every client pushes concurrently, then pulls the next version."""
    rewards = rewards or [float(i) for i in range(len(cs))]
    losses = losses or [1.0 + i for i in range(len(cs))]

    def one(i):
        cs[i].push(version, grads(init, i + 1), reward=rewards[i], loss=losses[i], num_samples=10)
        return cs[i].pull(version + 1)

    with ThreadPoolExecutor(len(cs)) as ex:
        return list(ex.map(one, range(len(cs))))


def test_all_arrive_then_release(make_server):
    s = make_server(workers=3, aggregator="sum", optimizer="sgd", lr=0.5)
    init = model()
    cs = clients(s, 3, init)
    for v in range(3):
        out = push_all(cs, v, init)
        assert {w.version for w in out} == {v + 1}
    # sum rule, sgd: each round subtracts lr * (1 + 2 + 3)
    final = cs[0].pull(3).tensors
    for k in init:
        np.testing.assert_allclose(final[k], init[k] - 3 * 0.5 * 6, rtol=1e-6)
    st = cs[0].status()
    assert st.rounds_completed == 3 and st.version == 3 and st.active_workers == 3
    assert [w.weight for w in st.last_round] == [1.0, 1.0, 1.0]


def test_first_round_waits_for_the_whole_barrier(make_server):
    s = make_server(workers=2, aggregator="sum", barrier_timeout=30)
    init = model()
    (c0,) = clients(s, 1, init)
    c0.push(0, grads(init, 1), reward=0, loss=1)  # acknowledged once folded: a close would be scheduled by now
    assert s.call(lambda: (s.core.version, s.core.round.closing, len(s.core.arrivals))) == (0, False, 1), \
        "round closed before the barrier assembled"
    late = clients(s, 1, init)[0].__class__(s.address, name="late", timeout=10)
    late.join(init)
    late.push(0, grads(init, 1), reward=0, loss=1)
    assert c0.pull(1, timeout=10).version == 1


def test_timeout_with_quorum_drops_the_straggler(make_server):
    s = make_server(workers=3, aggregator="avg", barrier_timeout=1.0, min_workers=2)
    init = model()
    cs = clients(s, 3, init)
    t0 = time.monotonic()
    with ThreadPoolExecutor(2) as ex:  # worker 2 never pushes: it "died"
        list(ex.map(lambda i: cs[i].push(0, grads(init, 1), reward=0, loss=1), [0, 1]))
    assert cs[0].pull(1, timeout=10).version == 1
    assert time.monotonic() - t0 >= 0.9
    st = cs[0].status()
    assert st.stragglers_dropped == 1 and st.active_workers == 2
    assert not [w for w in st.workers if w.worker_id == "w2"][0].active
    m = scrape(s)
    assert m["rlps_barrier_timeouts_total"] == 1 and m["rlps_stragglers_dropped_total"] == 1
    # The dropped worker is not waited for again: the next round closes without a timeout.
    push_all(cs[:2], 1, init)
    assert scrape(s)["rlps_barrier_timeouts_total"] == 1
    # ... until it pushes (or joins) again: its late push is refused, but it is waited for again.
    with pytest.raises(StalePushError, match="stale"):
        cs[2].push(0, grads(init, 1), reward=0, loss=1)
    assert cs[0].status().active_workers == 3
    out = push_all(cs, 2, init)
    assert out[0].version == 3 and cs[0].status().active_workers == 3


def test_timeout_without_quorum_keeps_waiting(make_server):
    s = make_server(workers=3, aggregator="sum", barrier_timeout=0.5, min_workers=2)
    init = model()
    cs = clients(s, 3, init)
    cs[0].push(0, grads(init, 1), reward=0, loss=1)
    state = lambda: s.call(lambda: (s.core.version, s.core.round.closing, s.core.round.timed_out))  # noqa: E731
    deadline = time.monotonic() + 30
    while (st := state()) == (0, False, False):  # until the timeout fires (or the round closes)
        assert time.monotonic() < deadline, "the barrier timeout never fired"
        time.sleep(0.05)
    assert st == (0, False, True), f"(version, closing, timed out) = {st}: closed without a quorum"
    assert cs[0].status().version == 0
    cs[1].push(0, grads(init, 1), reward=0, loss=1)  # quorum reached after the timeout
    assert cs[0].pull(1, timeout=10).version == 1


def test_stale_and_future_versions_are_refused(make_server):
    s = make_server(workers=1, aggregator="sum")
    init = model()
    (c,) = clients(s, 1, init)
    c.push(0, grads(init, 1), reward=0, loss=1)
    c.pull(1)
    before = weights_bytes(s)
    other = c.__class__(s.address, name="other", timeout=10)
    other.join(init)
    with pytest.raises(StalePushError, match="stale push: version 0 is closed"):
        other.push(0, grads(init, 1), reward=0, loss=1)
    with pytest.raises(StalePushError, match="from the future"):
        other.push(7, grads(init, 1), reward=0, loss=1)
    assert weights_bytes(s) == before
    m = scrape(s)
    assert m["rlps_rejected_requests_total{reason=stale_version}"] == 1
    assert m["rlps_rejected_requests_total{reason=future_version}"] == 1


def test_duplicate_push_is_acknowledged_not_counted(make_server):
    s = make_server(workers=2, aggregator="sum", optimizer="sgd", lr=1.0)
    init = model()
    cs = clients(s, 2, init)
    r1 = cs[0].push(0, grads(init, 1), reward=0, loss=1)
    r2 = cs[0].push(0, grads(init, 1), reward=0, loss=1)
    assert not r1.duplicate and r2.duplicate and r2.round == 0
    assert cs[0].status().pushes_in_round == 1
    cs[1].push(0, grads(init, 2), reward=0, loss=1)
    w = cs[0].pull(1).tensors
    for k in init:  # 1 + 2, not 1 + 1 + 2
        np.testing.assert_allclose(w[k], init[k] - 3.0, rtol=1e-6)
    # A retry after the round closed is still acknowledged, not refused.
    assert cs[0].push(0, grads(init, 1), reward=0, loss=1).duplicate


def test_worker_leaving_mid_round_does_not_hang_it(make_server):
    s = make_server(workers=3, aggregator="sum", barrier_timeout=60)
    init = model()
    cs = clients(s, 3, init)
    cs[0].push(0, grads(init, 1), reward=0, loss=1)
    cs[1].push(0, grads(init, 1), reward=0, loss=1)
    cs[2].leave()
    assert cs[0].pull(1, timeout=10).version == 1  # the barrier timeout is 60 s
    assert scrape(s)["rlps_barrier_timeouts_total"] == 0  # closed by the leave, not by the timeout
    # It rejoins and is waited for again.
    cs[2].join(init)
    out = push_all(cs, 1, init)
    assert out[0].version == 2 and len(cs[0].status().last_round) == 3


FOLD_INIT = model(sizes=((64, 32), (32,), (1000,)))


def fold_grads() -> list[dict[str, np.ndarray]]:
    """4 pushes whose float64 sums depend on the order they are added in: random values over
    11 decades, and one element per ordered triple (p, q, r) of workers where p pushes 2^60, q
    -2^60 and r 1.0: in float64 the 1.0 survives only when it is added after both."""
    rng = np.random.default_rng(7)
    gs = [{k: (rng.standard_normal(v.shape) * 10.0 ** rng.integers(-8, 3, v.shape)).astype(np.float32)
           for k, v in FOLD_INIT.items()} for _ in range(4)]
    for j, (p, q, r) in enumerate(itertools.permutations(range(4), 3)):
        for i in range(4):
            gs[i]["t2"][j] = {p: 2.0 ** 60, q: -(2.0 ** 60), r: 1.0}.get(i, 0.0)
    return gs


FOLD_GRADS = fold_grads()
FOLD_REWARDS = [1e5 + 0.1, 1e5 + 3.7, 1e5 - 2.2, 1e5 + 0.9]


async def round_in_order(order: list[int], aggregator: str, optimizer: str) -> bytes:
    """One round of the core whose 4 pushes arrive exactly in `order`: their headers in that
    order, and their data held back on one event each, set one by one in that order, each
    once the previous push's data is all in. Returns the released weights."""
    core = ParameterServerCore(Settings(barrier_size=4, aggregator=aggregator, optimizer=optimizer, lr=1e-2))
    for i in range(4):
        core.join(f"w{i}", spec_protos(FOLD_INIT))
    await core.push(header("w0", 0, FOLD_INIT, kind=pb.INITIAL), chunks(FOLD_INIT, size=4096))
    gates = {i: asyncio.Event() for i in order}
    consumed = {i: asyncio.Event() for i in order}
    tasks = []
    for i in order:
        tasks.append(asyncio.ensure_future(core.push(header(f"w{i}", 0, FOLD_GRADS[i], reward=FOLD_REWARDS[i]),
                                                     chunks(FOLD_GRADS[i], gates[i], consumed=consumed[i], size=4096))))
        await asyncio.sleep(0)  # one loop pass: this push's header is in before the next one's
    assert list(core.arrivals) == [f"w{i}" for i in order]
    for n, i in enumerate(order):
        gates[i].set()
        await asyncio.wait_for(consumed[i].wait(), 10)
        if n + 1 < len(order):  # nothing above the lowest push still streaming has folded
            folded = {a.member.index for a in core.arrivals.values() if a.folded}
            assert all(f < min(order[n + 1:]) for f in folded), (order[:n + 1], folded)
    await asyncio.wait_for(asyncio.gather(*tasks), 10)
    version, _, snap = await asyncio.wait_for(core.pull(1), 10)
    assert version == 1
    return bytes(snap)


@pytest.mark.parametrize("aggregator,optimizer", [("sum", "sgd"), ("avg", "sgd"), ("r-weighted", "adam")])
def test_fold_order_makes_weights_reproducible(aggregator, optimizer):
    """The same pushes arriving in different orders give bit-identical weights (the core folds
    in worker-index order); driven through the core, so each arrival order is exactly the one chosen."""
    orders = [[0, 1, 2, 3], [3, 2, 1, 0], [3, 1, 0, 2], [2, 3, 1, 0], [1, 0, 3, 2]]
    results = [asyncio.run(round_in_order(order, aggregator, optimizer)) for order in orders]
    assert [r == results[0] for r in results] == [True] * len(orders)
    assert results[0] != b"".join(v.tobytes() for v in FOLD_INIT.values())  # the round did step


def test_pull_waits_within_its_deadline(make_server):
    s = make_server(workers=2, aggregator="sum")
    init = model()
    cs = clients(s, 2, init)
    from rlps.errors import DeadlineExceeded

    with pytest.raises(DeadlineExceeded, match="DEADLINE_EXCEEDED"):  # a worker catches it without grpc
        cs[0].pull(1, timeout=0.3)
    got = {}
    t = threading.Thread(target=lambda: got.setdefault("w", cs[0].pull(1, timeout=10)))
    t.start()
    push_all(cs, 0, init)
    t.join(10)
    assert got["w"].version == 1
