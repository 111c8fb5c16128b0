"""The asynchronous mode (`--mode async`): every push is applied at once, one version per push.

A real server on loopback (conftest's make_server and clients) and the core driven directly.
"""

from __future__ import annotations

import asyncio
import json
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from rlps.cli import main as rlps_main
from rlps.client import StalePushError
from rlps.server.core import ParameterServerCore, Settings
from rlps.v1 import parameter_server_pb2 as pb
from conftest import chunks, clients, header, model, scrape, spec_protos, weights_bytes


def grads(init, value):
    return {k: np.full_like(v, value) for k, v in init.items()}


def stepped(start, steps):
    """sgd with lr 1 on all-ones gradients, in float32 as the server's optimizer steps."""
    out = {k: v.copy() for k, v in start.items()}
    for w in steps:
        for k in out:
            out[k] = (out[k] - np.float32(w)).astype(np.float32)
    return out


def lines(path):
    return [json.loads(x) for x in path.read_text().splitlines()]


def test_sum_one_push_one_version(make_server, tmp_path):
    log = tmp_path / "r.jsonl"
    s = make_server(workers=2, aggregator="sum", optimizer="sgd", lr=1.0, mode="async", round_log=str(log))
    init = model()
    c0, c1 = clients(s, 2, init)
    r = c0.push(0, grads(init, 1.0), reward=1.0, loss=1.0)  # no barrier: applied without waiting for w1
    assert (r.round, r.next_version, r.duplicate) == (0, 1, False)
    w = c0.pull(r.next_version, timeout=5)
    assert w.version == 1
    for k in init:
        np.testing.assert_array_equal(w.tensors[k], stepped(init, [1.0])[k])
    # w1 pushes on version 0, one behind: still applied (unbounded staleness), version 2.
    r = c1.push(0, grads(init, 1.0), reward=0.0, loss=2.0)
    assert (r.round, r.next_version) == (1, 2)
    for k in init:
        np.testing.assert_array_equal(c1.pull(2).tensors[k], stepped(init, [1.0, 1.0])[k])
    st = c0.status()
    assert st.version == 2 and st.rounds_completed == 2 and st.settings.mode == "async"
    recs = lines(log)
    assert [(x["round"], x["version"], len(x["workers"])) for x in recs] == [(0, 1, 1), (1, 2, 1)]
    assert [(x["workers"][0]["id"], x["workers"][0]["staleness"], x["workers"][0]["weight"]) for x in recs] == \
        [("w0", 0, 1.0), ("w1", 1, 1.0)]


def test_avg_of_one_push_is_the_push(make_server):
    s = make_server(workers=3, aggregator="avg", optimizer="sgd", lr=1.0, mode="async")
    init = model()
    (c0,) = clients(s, 1, init)
    r = c0.push(0, grads(init, 1.0), loss=1.0)
    for k in init:
        np.testing.assert_array_equal(c0.pull(r.next_version).tensors[k], stepped(init, [1.0])[k])
    assert c0.status().last_round[0].weight == 1.0


def test_l_weighted_weighs_against_the_window(make_server, tmp_path):
    """w = |l| / sum of the window's |l| + 1/h, the window the last 2 pushes (this one included), h = 2."""
    log = tmp_path / "r.jsonl"
    s = make_server(workers=2, aggregator="l-weighted", optimizer="sgd", lr=1.0, mode="async", async_window=2,
                    round_log=str(log))
    init = model()
    c0, c1 = clients(s, 2, init)
    pushes = [(c0, 0, 1.0), (c1, 1, 3.0), (c0, 2, 1.0), (c1, 3, 0.0)]
    # window [1] -> 1 + 1/2; [1, 3] -> 3/4 + 1/2; [3, 1] -> 1/4 + 1/2; [1, 0] -> 0 + 1/2
    expected = [1.5, 1.25, 0.75, 0.5]
    for c, v, loss in pushes:
        assert c.push(v, grads(init, 1.0), loss=loss, reward=0.0).next_version == v + 1
    assert [x["workers"][0]["weight"] for x in lines(log)] == expected
    final = c0.pull(4).tensors
    for k in init:
        np.testing.assert_array_equal(final[k], stepped(init, expected)[k])


def test_too_stale_is_refused_and_changes_nothing(make_server, tmp_path):
    log = tmp_path / "r.jsonl"
    s = make_server(workers=2, aggregator="sum", optimizer="sgd", lr=1.0, mode="async", max_staleness=1,
                    round_log=str(log))
    init = model()
    c0, c1 = clients(s, 2, init)
    c0.push(0, grads(init, 1.0), loss=1.0)
    c0.push(1, grads(init, 1.0), loss=1.0)
    before = weights_bytes(s)
    with pytest.raises(StalePushError) as e:  # version 0 is 2 behind the latest (2)
        c1.push(0, grads(init, 5.0), loss=1.0)
    assert e.value.reason == "too_stale"
    assert weights_bytes(s) == before and c1.status().version == 2
    assert scrape(s)["rlps_rejected_requests_total{reason=too_stale}"] == 1
    r = c1.push(1, grads(init, 1.0), loss=1.0)  # 1 behind: within the bound
    assert r.next_version == 3
    assert [x["workers"][0]["staleness"] for x in lines(log)] == [0, 0, 1]
    with pytest.raises(StalePushError) as e:  # the future is refused as in sync mode
        c1.push(7, grads(init, 1.0), loss=1.0)
    assert e.value.reason == "future_version"
    m = scrape(s)
    assert m["rlps_push_staleness_count"] == 3 and m["rlps_push_staleness_sum"] == 1
    assert m["rlps_push_staleness_bucket{le=0.0}"] == 2


def test_duplicate_is_acknowledged_not_applied_twice(make_server, tmp_path):
    log = tmp_path / "r.jsonl"
    s = make_server(workers=2, aggregator="sum", optimizer="sgd", lr=1.0, mode="async", round_log=str(log))
    init = model()
    c0, _ = clients(s, 2, init)
    first = c0.push(0, grads(init, 1.0), loss=1.0)
    again = c0.push(0, grads(init, 1.0), loss=1.0)
    assert again.duplicate and (again.round, again.next_version) == (first.round, first.next_version)
    assert c0.status().version == 1 and len(lines(log)) == 1
    for k in init:
        np.testing.assert_array_equal(c0.pull(1).tensors[k], stepped(init, [1.0])[k])


def test_plain_push_then_pull_worker(make_server):
    """A worker written against the sync contract: push(v), pull(next_version), and exchange()."""
    s = make_server(workers=2, aggregator="avg", optimizer="sgd", lr=1.0, mode="async")
    init = model()
    cs = clients(s, 2, init)

    def work(c):
        w = c.pull(0)
        for _ in range(3):
            r = c.push(w.version, grads(init, 1.0), loss=1.0)
            w = c.pull(r.next_version, timeout=10)
            assert w.version >= r.next_version
        for _ in range(3):
            w = c.exchange(w.version, grads(init, 1.0), loss=1.0)
        return w.version

    with ThreadPoolExecutor(2) as ex:
        list(ex.map(work, cs))
    st = cs[0].status()
    assert st.version == 12 and st.rounds_completed == 12
    for k in init:
        np.testing.assert_array_equal(cs[0].pull(12).tensors[k], stepped(init, [1.0] * 12)[k])


@pytest.mark.parametrize("rule", ["fedavg", "median", "trimmed-mean", "krum"])
def test_rules_refused_in_async_mode(rule):
    with pytest.raises(ValueError, match="not available with --mode async"):
        Settings(mode="async", aggregator=rule, barrier_size=5)
    Settings(mode="sync", aggregator=rule, barrier_size=5)  # fine in sync mode


def test_cli_refuses_a_robust_rule_in_one_line(capsys):
    assert rlps_main(["server", "--mode", "async", "--aggregator", "median", "--port", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("rlps server: error: ") and "--mode async" in err[0]


def test_core_concurrent_pushes_applied_one_at_a_time():
    """Driven directly: pushes held mid-stream all land, each as its own version, in arrival order."""

    async def main():
        core = ParameterServerCore(Settings(barrier_size=3, aggregator="sum", optimizer="sgd", lr=1.0,
                                            mode="async", shm=False))
        init = model()
        ids = [core.join(f"w{i}", spec_protos(init)).worker_id for i in range(3)]
        await core.push(header(ids[0], 0, init, kind=pb.INITIAL), chunks(init))
        gate = asyncio.Event()
        held = asyncio.create_task(core.push(header(ids[0], 0, grads(init, 1.0)), chunks(grads(init, 1.0), gate)))
        acks = [await core.push(header(ids[i], 0, grads(init, 1.0)), chunks(grads(init, 1.0))) for i in (1, 2)]
        assert [a.next_version for a in acks] == [1, 2] and core.version == 2
        gate.set()
        last = await held
        assert (last.round, last.next_version) == (2, 3) and core.version == 3
        assert core.status().rounds_completed == 3

    asyncio.run(main())


def test_core_push_that_goes_stale_while_streaming_is_refused():
    """--max-staleness 0: a push fresh at its header but overtaken while its bytes stream in is
    refused when its turn comes (too_stale), and changes nothing."""
    from rlps.server import errors

    async def main():
        core = ParameterServerCore(Settings(barrier_size=2, aggregator="sum", optimizer="sgd", lr=1.0,
                                            mode="async", max_staleness=0, shm=False))
        init = model()
        a, b = (core.join(f"w{i}", spec_protos(init)).worker_id for i in range(2))
        await core.push(header(a, 0, init, kind=pb.INITIAL), chunks(init))
        gate, waiting = asyncio.Event(), asyncio.Event()
        held = asyncio.create_task(core.push(header(a, 0, grads(init, 5.0)),
                                             chunks(grads(init, 5.0), gate, waiting)))
        await waiting.wait()
        assert (await core.push(header(b, 0, grads(init, 1.0)), chunks(grads(init, 1.0)))).next_version == 1
        before = bytes(core.model.snapshot)
        gate.set()
        with pytest.raises(errors.StaleVersion) as e:
            await held
        assert e.value.reason == "too_stale"
        assert core.version == 1 and bytes(core.model.snapshot) == before and not core.policy.pending
        # The refused worker pulls and pushes again: applied.
        assert (await core.push(header(a, 1, grads(init, 1.0)), chunks(grads(init, 1.0)))).next_version == 2

    asyncio.run(main())


def test_checkpoints_every_n_versions_and_resume(make_server, tmp_path):
    from rlps.server import checkpoint

    ck = tmp_path / "ckpt"
    s = make_server(workers=2, aggregator="sum", optimizer="sgd", lr=1.0, mode="async", checkpoint_dir=str(ck),
                    checkpoint_interval=2)
    init = model()
    c0, _ = clients(s, 2, init)
    for v in range(4):
        c0.push(v, grads(init, 1.0), loss=1.0, env_steps=10)
    final = c0.pull(4).tensors
    s.stop()  # waits for the checkpoint writes
    assert [p.name for p in checkpoint.list_checkpoints(ck)][-2:] == [f"ckpt-{v:012d}.safetensors" for v in (2, 4)]
    r = make_server(workers=2, aggregator="sum", optimizer="sgd", lr=1.0, mode="async", checkpoint_dir=str(ck),
                    resume=True)
    (c,) = clients(r, 1, init)
    w = c.pull(0)
    assert w.version == 4
    for k in init:
        np.testing.assert_array_equal(w.tensors[k], final[k])


def test_resume_keeps_the_score_window(make_server, tmp_path):
    """l-weighted in async mode weighs a push against the last --async-window scores; a resumed
    server weighs its first push against the checkpoint's window, exactly as it would have."""
    ck = tmp_path / "ckpt"
    kw = dict(workers=3, aggregator="l-weighted", optimizer="sgd", lr=1.0, mode="async", checkpoint_dir=str(ck))
    s = make_server(**kw, checkpoint_interval=3)
    init = model()
    (c0,) = clients(s, 1, init)
    for v, loss in enumerate((1.0, 4.0, 9.0)):
        c0.push(v, grads(init, 1.0), loss=loss)
    window = s.call(lambda: list(s.core.policy.window))
    s.stop()
    r = make_server(**kw, resume=True, round_log=str(tmp_path / "r.jsonl"))
    assert r.call(lambda: list(r.core.policy.window)) == window == [1.0, 4.0, 9.0]
    (c,) = clients(r, 1, init)
    c.push(3, grads(init, 1.0), loss=2.0)
    (rec,) = lines(tmp_path / "r.jsonl")
    # the weight of a loss of 2 against the window [4, 9, 2] (the oldest score left), not against [2] alone
    fresh = make_server(**{**kw, "checkpoint_dir": None}, round_log=str(tmp_path / "f.jsonl"))
    (f,) = clients(fresh, 1, init)
    for v, loss in enumerate((4.0, 9.0, 2.0)):
        f.push(v, grads(init, 1.0), loss=loss)
    assert rec["workers"][0]["weight"] == lines(tmp_path / "f.jsonl")[-1]["workers"][0]["weight"]
    assert rec["workers"][0]["weight"] != 1.0
