"""The fast paths through a real server on loopback: the Session stream, exchange(), inline
small payloads, same-host shared memory with its fallbacks, and concurrent staging.

Each must give exactly what the plain PushGradient/PullWeights path gives.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import grpc
import numpy as np
import pytest
from conftest import clients, model, scrape, weights_bytes

from rlps import ParameterServerClient, shm
from rlps.client import RlpsClientError, StalePushError
from rlps.errors import DeadlineExceeded
from rlps.payload import Payloads
from rlps.server.app import ParameterServer, ServerConfig
from rlps.server.core import Settings
from rlps.server.interceptor import ServerInterceptor
from rlps.server.metrics import CallMetrics
from rlps.server.servicer import ParameterServerServicer, add_to_server, handlers
from rlps.v1 import parameter_server_pb2 as pb
from rlps.v1 import parameter_server_pb2_grpc as pb_grpc
from rlps.tuning import INLINE_BYTES, PARALLEL_MIN
from rlps.wire import INLINE_LIMIT, specs_of

PATHS = {
    "unary": dict(session=False, shm=False),
    "session": dict(session=True, shm=False, tcp_session=False),  # the gRPC Session call
    "session+tcp": dict(session=True, shm=False),  # the TCP session port
    "session+shm": dict(session=True, shm=True),  # shared memory and the local socket
}
#: The transport each path's clients end up on.
SESSIONS = {"unary": "unary", "session": "stream", "session+tcp": "tcp",
            "session+shm": "local" if shm.available() else "tcp"}


def wait_until(pred, timeout=10.0, what="condition"):
    """Wait for server state (for arrival order only: the assertions check results)."""
    end = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < end, f"timed out waiting for {what}"
        time.sleep(0.002)


def arrived(s, wid):
    return s.call(lambda: wid in s.core.arrivals)


def rounds_in_order(s, cs, gs, rounds, order, exchange=True, kind="gradient"):
    """Every client pushes each round, arriving in `order` (each waits until the previous one
    is in), and takes the next weights; returns the last Weights of each client."""
    out = [None] * len(cs)

    def one(i, v):
        if exchange:
            out[i] = cs[i].exchange(v, gs[i], reward=float(i) * 3.5 + 1e5, loss=1.0 + i, num_samples=5 + i,
                                    kind=kind)
        else:
            cs[i].push(v, gs[i], reward=float(i) * 3.5 + 1e5, loss=1.0 + i, num_samples=5 + i, kind=kind)
            out[i] = cs[i].pull(v + 1)

    with ThreadPoolExecutor(len(cs)) as ex:
        for v in range(rounds):
            futs = []
            for i in order:
                futs.append(ex.submit(one, i, v))
                wait_until(lambda: arrived(s, cs[i].worker_id) or futs[-1].done(), what=f"w{i} to arrive")
            for f in futs:
                f.result()
    return out


@pytest.mark.parametrize("rule", ["r-weighted", "l-weighted-normalized", "fedavg"])
def test_every_path_gives_bit_identical_weights(make_server, rule):
    """Unary calls, the Session stream and shared memory fold the same bytes in the same order."""
    results = {}
    for name, kw in PATHS.items():
        for order in ([0, 1, 2], [2, 0, 1]):
            s = make_server(workers=3, aggregator=rule, optimizer="adam", lr=1e-2)
            init = model(sizes=((64, 32), (32,), (3000,)))
            cs = clients(s, 3, init, **kw)
            assert [c.info.shm for c in cs] == [kw["shm"] and shm.available()] * 3
            rng = np.random.default_rng(3)
            gs = [{k: rng.standard_normal(v.shape).astype(np.float32) for k, v in init.items()} for _ in cs]
            last = rounds_in_order(s, cs, gs, 3, order, exchange=name != "unary",
                                   kind="parameters" if rule == "fedavg" else "gradient")
            assert {w.version for w in last} == {3}
            assert all(w.tensors["t2"].tobytes() == last[0].tensors["t2"].tobytes() for w in last)
            assert [c.transport for c in cs] == [SESSIONS[name]] * 3
            results[name, tuple(order)] = weights_bytes(s)
            m = scrape(s)
            shm_pushed = m.get("rlps_shm_bytes_total{direction=push}", 0)
            assert (shm_pushed > 0) == (name == "session+shm" and shm.available()), m
    assert len(set(results.values())) == 1, "paths or arrival orders disagree"


#: Large models: 5 MB (chunked on every session, numeric work in a thread above INLINE_BYTES)
#: and 10 MB in one tensor above PARALLEL_MIN elements (the fold and checks split across cores).
LARGE = {"5MB": ((1250, 1000), (32,)), "10MB": ((PARALLEL_MIN + 400_000,), (64,))}


@pytest.mark.parametrize("size", list(LARGE))
@pytest.mark.parametrize("rule", ["r-weighted", "sum"])
def test_every_transport_and_encoding_gives_bit_identical_weights_for_large_models(make_server, rule, size):
    """The same pushes over every transport (unary, gRPC stream, TCP session, local socket) and
    encoding (chunks, shared memory) and in two arrival orders give the same weights, bit for bit."""
    paths = {**PATHS, "unary+shm": dict(session=False, shm=True)}
    results = {}
    for name, kw in paths.items():
        for order in ([0, 1, 2], [2, 0, 1]):
            s = make_server(workers=3, aggregator=rule, optimizer="adam", lr=1e-2)
            init = model(sizes=LARGE[size])
            assert sum(v.nbytes for v in init.values()) > max(INLINE_LIMIT, INLINE_BYTES)
            cs = clients(s, 3, init, **kw)
            rng = np.random.default_rng(5)
            gs = [{k: rng.standard_normal(v.shape).astype(np.float32) for k, v in init.items()} for _ in cs]
            last = rounds_in_order(s, cs, gs, 2, order, exchange=not name.startswith("unary"))
            assert {w.version for w in last} == {2}
            assert [c.transport for c in cs] == [SESSIONS.get(name, "unary")] * 3
            uses_shm = kw["shm"] and shm.available()
            assert (scrape(s).get("rlps_shm_bytes_total{direction=push}", 0) > 0) == uses_shm
            results[name, tuple(order)] = weights_bytes(s)
            for c in cs:
                c.close()
    assert len(set(results.values())) == 1, "transports, encodings or arrival orders disagree"


def test_push_then_pull_still_works_on_the_session(make_server):
    s = make_server(workers=2, aggregator="sum", optimizer="sgd", lr=1.0)
    init = model()
    cs = clients(s, 2, init, shm=False)
    g = {k: np.ones_like(v) for k, v in init.items()}
    rounds_in_order(s, cs, [g, g], 2, [0, 1], exchange=False)
    w = cs[1].pull(2)
    np.testing.assert_array_equal(w.tensors["t0"], init["t0"] - 4.0)
    assert scrape(s)["rlps_sessions_open"] == 2


@pytest.mark.parametrize("path", ["session", "session+tcp", "session+shm"])
def test_one_client_shared_by_threads_pushes_while_another_thread_waits_in_pull(make_server, path):
    """gRPC allows one read in flight per call: a second thread must not use the session
    while a pull waits on it at the barrier (it takes the plain calls instead)."""
    s = make_server(workers=2, aggregator="sum", optimizer="sgd", lr=1.0)
    init = model()
    cs = clients(s, 2, init, **PATHS[path])
    g = {k: np.ones_like(v) for k, v in init.items()}
    want = init["t0"].copy()
    for v in range(3):
        want -= 2.0  # the sum of two unit gradients at lr 1
        with ThreadPoolExecutor(1) as ex:
            waiting = ex.submit(cs[0].pull, v + 1, 10)
            # private: whether the pull holds the transport (no server state shows it on every path)
            wait_until(lambda: cs[0]._lock.locked() or waiting.done(), what="pull on the session")
            assert cs[0].push(v, g).round == v
            assert cs[1].exchange(v, g).version == v + 1
            w = waiting.result(10)
        assert w.version == v + 1
        np.testing.assert_array_equal(w.tensors["t0"], want)


def test_exchange_of_a_stale_push_raises_with_the_latest_weights(make_server):
    s = make_server(workers=2, aggregator="sum", barrier_timeout=0.3, min_workers=1)
    init = model()
    cs = clients(s, 2, init)
    g = {k: np.ones_like(v) for k, v in init.items()}
    assert cs[0].exchange(0, g, loss=1.0).version == 1  # closes at the timeout without w1
    with pytest.raises(StalePushError) as e:
        cs[1].exchange(0, g, loss=1.0)
    assert e.value.reason == "stale_version" and e.value.weights.version == 1
    assert e.value.weights.tensors["t0"].tobytes() == cs[0].pull(1).tensors["t0"].tobytes()


def test_exchange_waits_within_its_deadline_and_the_client_recovers(make_server):
    s = make_server(workers=2, aggregator="sum")
    init = model()
    cs = clients(s, 2, init)
    g = {k: np.ones_like(v) for k, v in init.items()}
    t0 = time.monotonic()
    with pytest.raises(DeadlineExceeded, match="DEADLINE_EXCEEDED"):
        cs[0].exchange(0, g, loss=1.0, timeout=0.5)
    assert time.monotonic() - t0 < 5
    done = {}
    t = threading.Thread(target=lambda: done.setdefault("w", cs[0].exchange(0, g, loss=1.0)))
    t.start()
    w1 = cs[1].exchange(0, g, loss=1.0)
    t.join(10)
    assert w1.version == done["w"].version == 1
    assert done["w"].pushed.duplicate  # the push of the timed-out exchange had been counted
    assert s.call(lambda: s.core.status().rounds_completed) == 1


def session_call(stub, msgs):
    return list(stub.Session(iter(msgs), timeout=10))


def test_refusal_inside_a_session_keeps_the_session_and_the_model(make_server):
    s = make_server(workers=2, aggregator="sum", optimizer="sgd", lr=1.0)
    init = model()
    cs = clients(s, 2, init, session=False)
    before = weights_bytes(s)
    specs = [sp.to_proto() for sp in specs_of(init)]
    good = b"".join(np.ones_like(v).tobytes() for v in init.values())
    bad_specs = [pb.TensorSpec(name=p.name, dtype=p.dtype, shape=list(p.shape)[::-1] + [1], role=p.role)
                 for p in specs]

    def hdr(**kw):
        return pb.PushHeader(worker_id="w0", version=0, loss=1.0, kind=pb.GRADIENT, tensors=specs,
                             total_bytes=len(good), **kw)

    with grpc.insecure_channel(s.address) as ch:
        stub = pb_grpc.ParameterServerStub(ch)
        out = session_call(stub, [
            pb.SessionRequest(push=pb.PushHeader(worker_id="w0", version=0, loss=1.0, kind=pb.GRADIENT,
                                                 tensors=bad_specs, total_bytes=len(good))),
            pb.SessionRequest(data=good),                                      # skipped with its push
            pb.SessionRequest(push=hdr(reward=float("nan"))),                  # refused before any data
            pb.SessionRequest(data=good),
            pb.SessionRequest(push=hdr()), pb.SessionRequest(data=good),        # accepted
            pb.SessionRequest(pull=pb.PullRequest(worker_id="w0", min_version=0)),
        ])
    kinds = [m.WhichOneof("payload") for m in out]
    assert kinds[:4] == ["error", "error", "ack", "weights"], kinds
    assert out[0].error.code == grpc.StatusCode.INVALID_ARGUMENT.value[0] and out[0].error.reason == "wrong_shape"
    assert out[1].error.reason == "non_finite"
    assert b"".join(m.data for m in out[4:]) == before  # the round is still open: the model is unchanged
    assert s.call(lambda: s.core.status().pushes_in_round) == 1
    cs[1].push(0, {k: np.ones_like(v) for k, v in init.items()}, loss=1.0)
    np.testing.assert_array_equal(cs[1].pull(1).tensors["t0"], init["t0"] - 2.0)


def test_client_falls_back_to_plain_calls_on_a_server_without_session():
    """A server that predates Session: the client notices UNIMPLEMENTED and carries on."""
    import asyncio

    cfg = ServerConfig(Settings(barrier_size=1, aggregator="sum", optimizer="sgd", lr=1.0), host="127.0.0.1", port=0)
    loop = asyncio.new_event_loop()
    ps = ParameterServer(cfg)

    async def start():
        calls = CallMetrics(ps.core.metrics)
        server = grpc.aio.server(interceptors=[ServerInterceptor(calls)])
        methods = handlers(ParameterServerServicer(ps.core, calls))
        del methods["Session"]
        add_to_server(None, server, methods)
        port = server.add_insecure_port("127.0.0.1:0")
        await server.start()
        return server, port

    th = threading.Thread(target=loop.run_forever, daemon=True)
    th.start()
    server, port = asyncio.run_coroutine_threadsafe(start(), loop).result(30)
    try:
        init = model()
        c = ParameterServerClient(f"127.0.0.1:{port}", name="old", timeout=10)
        c.join(init)
        c.propose_initial(init)
        w = c.exchange(0, {k: np.ones_like(v) for k, v in init.items()}, loss=1.0)
        assert w.version == 1 and c.transport == "unary"
        np.testing.assert_array_equal(w.tensors["t0"], init["t0"] - 1.0)
        c.close()
    finally:
        asyncio.run_coroutine_threadsafe(server.stop(0), loop).result(30)
        loop.call_soon_threadsafe(loop.stop)
        th.join(10)


@pytest.mark.skipif(not shm.available(), reason="this machine has no writable /dev/shm")
def test_shared_memory_is_not_used_across_ipc_namespaces(tmp_path):
    """A server that sees another shared-memory folder (another host or IPC namespace): the probe
    fails and tensors stream."""
    env = dict(os.environ, RLPS_SHM_DIR=str(tmp_path))
    proc = subprocess.Popen(
        [sys.executable, "-m", "rlps.cli", "server", "--host", "127.0.0.1", "--port", "0", "--metrics-port", "0",
         "--workers", "1", "--aggregator", "sum", "--optimizer", "sgd", "--lr", "1"],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env)
    try:
        port = re.search(r":(\d+)", proc.stdout.readline()).group(1)
        init = model()
        c = ParameterServerClient(f"127.0.0.1:{port}", name="far", timeout=10)
        assert not c.join(init).shm
        c.propose_initial(init)
        w = c.exchange(0, {k: np.ones_like(v) for k, v in init.items()}, loss=1.0)
        np.testing.assert_array_equal(w.tensors["t1"], init["t1"] - 1.0)
        # only the server's own files (its slots and local-session socket) are in its folder
        assert all(n.startswith(("rlps-srv-", "rlps-sock-")) for n in os.listdir(tmp_path)), os.listdir(tmp_path)
        assert c.info.session_socket == "" and c.transport == "tcp"
        c.close()
    finally:
        proc.terminate()
        proc.wait(30)


def test_server_with_shm_off_streams(make_server):
    s = make_server(workers=1, aggregator="sum", shm=False)
    init = model()
    (c,) = clients(s, 1, init)
    assert not c.info.shm
    c.exchange(0, {k: np.ones_like(v) for k, v in init.items()}, loss=1.0)
    assert scrape(s).get("rlps_shm_bytes_total{direction=push}", 0) == 0


@pytest.mark.skipif(not shm.available(), reason="this machine has no writable /dev/shm")
def test_a_reader_notices_a_slot_overwritten_while_it_read(make_server):
    """The seqlock: weights announced for a slot that a newer version has since reused are not
    returned; the client pulls the latest by stream instead."""
    s = make_server(workers=1, aggregator="sum", optimizer="sgd", lr=1.0)
    init = model()
    (c,) = clients(s, 1, init, recycle=True)
    g = {k: np.ones_like(v) for k, v in init.items()}
    stale = s.call(lambda: s.core.model.released)  # version 0, in slot A
    header = pb.PullHeader(version=0, tensors=stale.tensor_protos(), total_bytes=len(stale.view))
    header.shm.CopyFrom(stale.shm_ref())
    reader = Payloads(recycle=True, zero_copy=False)  # the client's pull side
    assert reader.read_shm(header).version == 0
    for v in range(2):  # version 1 goes to slot B, version 2 reuses slot A
        c.exchange(v, g, loss=1.0)
    assert reader.read_shm(header) is None
    reader.close()
    assert c.pull(0).version == 2


@pytest.mark.skipif(not shm.available(), reason="this machine has no writable /dev/shm")
def test_zero_copy_weights_are_views_of_the_slot_until_it_is_reused(make_server):
    """zero_copy: pulled weights are read-only views of the server's slot (no copy); a synchronous
    worker finds them intact until its next-but-one exchange; then intact() says so, and the
    worker's load() pulls and loads the latest weights instead of torn ones."""
    import torch

    from rlps.worker.worker import Worker, WorkerConfig

    s = make_server(workers=1, aggregator="sum", optimizer="sgd", lr=1.0)
    init = model()
    (c,) = clients(s, 1, init, zero_copy=True)
    assert c.info.shm
    g = {k: np.ones_like(v) for k, v in init.items()}
    after = [init["t0"]]  # SGD with lr 1 steps by -1, in float32
    for _ in range(3):
        after.append(after[-1] - np.float32(1.0))
    w1 = c.exchange(0, g, loss=1.0)
    assert w1.version == 1 and w1.intact() and not w1.tensors["t0"].flags.writeable
    np.testing.assert_array_equal(w1.tensors["t0"], after[1])
    w2 = c.exchange(1, g, loss=1.0)  # version 2: the other slot
    assert w1.intact() and w2.intact()
    np.testing.assert_array_equal(w1.tensors["t0"], after[1])
    w3 = c.exchange(2, g, loss=1.0)  # version 3 reuses version 1's slot
    assert not w1.intact() and w2.intact() and w3.intact()
    np.testing.assert_array_equal(w1.tensors["t0"], after[3])  # the view shows the slot's new bytes
    plain = ParameterServerClient(s.address, name="plain", shm=False, timeout=10)
    plain.join(init)
    assert plain.pull(3).tensors["t0"].tobytes() == w3.tensors["t0"].tobytes()

    class Policy(torch.nn.Module):  # the layout of model(): t0 (3, 4), t1 (4,)
        def __init__(self):
            super().__init__()
            self.t0, self.t1 = torch.nn.Parameter(torch.zeros(3, 4)), torch.nn.Parameter(torch.zeros(4))

    worker, policy = Worker(WorkerConfig()), Policy()
    got = worker.load(policy, None, w1, c)  # torn: the latest (3) is pulled and loaded
    assert got.version == 3 and got.intact()
    np.testing.assert_array_equal(policy.t0.detach().numpy(), after[3])
    assert worker.load(policy, None, w2, c) is w2  # intact: loaded as it is
    np.testing.assert_array_equal(policy.t0.detach().numpy(), after[2])
    plain.close()
    c.close()


def test_many_concurrent_pushes_share_a_few_staging_buffers(make_server):
    """12 pushes stream at once through 2 staging buffers, in any arrival order; the sums are
    folded in worker-index order all the same."""
    results = []
    init = model(sizes=((100, 50),))  # 20 kB; staging_bytes below allows two buffers
    rng = np.random.default_rng(1)
    gs = [{"t0": rng.standard_normal((100, 50)).astype(np.float32)} for _ in range(12)]
    for order in (list(range(12)), list(rng.permutation(12))):
        s = make_server(workers=12, aggregator="l-weighted", optimizer="adam", staging_bytes=1)
        assert s.call(lambda: s.core.staging.limit) == 2
        cs = clients(s, 12, init, shm=False)
        with ThreadPoolExecutor(12) as ex:
            futs = [ex.submit(cs[i].exchange, 0, gs[i], loss=1.0 + i) for i in order]
            assert {f.result(30).version for f in futs} == {1}
        results.append(weights_bytes(s))
    assert results[0] == results[1]


@pytest.mark.skipif(not shm.available(), reason="this machine has no writable /dev/shm")
def test_a_segment_the_server_cannot_open_falls_back_to_the_stream(make_server):
    s = make_server(workers=1, aggregator="sum", optimizer="sgd", lr=1.0)
    init = model()
    (c,) = clients(s, 1, init)
    assert c.info.shm
    before = scrape(s)["rlps_shm_bytes_total{direction=push}"]  # the initial weights came this way
    gone = shm.Segment.create("cli", sum(v.nbytes for v in init.values()))
    os.unlink(os.path.join(shm.SHM_DIR, gone.name))  # mapped here, no longer openable by name
    c._payloads._segment = gone  # private: a segment the server cannot open, made on purpose
    w = c.exchange(0, {k: np.ones_like(v) for k, v in init.items()}, loss=1.0)
    np.testing.assert_array_equal(w.tensors["t0"], init["t0"] - 1.0)
    m = scrape(s)
    assert m["rlps_rejected_requests_total{reason=shm_unavailable}"] == 1
    assert m["rlps_shm_bytes_total{direction=push}"] == before and not c.uses_shm


def test_pulls_stream_a_few_at_a_time_and_stalled_readers_cannot_block_the_rest(make_server):
    """PULL_STREAMS pulls stream at once; workers that stop reading hold their turns only
    until the header timeout, then the next pull streams anyway."""
    from rlps.server.servicer import PULL_STREAMS

    s = make_server(workers=1, aggregator="sum", header_timeout=1.0)
    init = {"t0": np.arange(4_000_000, dtype=np.float32)}  # 16 MB: more than the windows hold
    (c,) = clients(s, 1, init, shm=False)
    channel = grpc.insecure_channel(s.address)
    stub = pb_grpc.ParameterServerStub(channel)
    stalled = [stub.PullWeights(pb.PullRequest(worker_id=c.worker_id), timeout=60) for _ in range(PULL_STREAMS)]
    try:
        for call in stalled:
            next(call)  # the header; then this reader stops
        t0 = time.monotonic()
        w = c.pull(0, timeout=20)
        assert time.monotonic() - t0 < 15
        np.testing.assert_array_equal(w.tensors["t0"], init["t0"])
    finally:
        for call in stalled:
            call.cancel()
        channel.close()


def test_a_client_whose_shared_memory_was_dropped_falls_back_even_without_retries(make_server):
    """Another Join under the same name without a probe turns the member's shared memory off;
    the client's next push is refused shm_not_negotiated and must stream instead, also with
    retries=0 (a fallback repeats the call without using a retry)."""
    s = make_server(workers=1, aggregator="sum", optimizer="sgd", lr=1.0)
    init = model()
    c = ParameterServerClient(s.address, name="w1", timeout=10, retries=0, session=False)
    c.join(init)
    assert c.info.shm, "shared memory unavailable here"
    c.propose_initial(init)
    with grpc.insecure_channel(s.address) as ch:
        pb_grpc.ParameterServerStub(ch).Join(pb.JoinRequest(name="w1"), timeout=10)
    assert not s.call(lambda: s.core.uses_shm(c.worker_id))
    g = {k: np.ones_like(v) for k, v in init.items()}
    assert c.push(0, g).round == 0
    np.testing.assert_array_equal(c.pull(1).tensors["t0"], init["t0"] - 1.0)
    c.close()


@pytest.mark.skipif(not shm.available(), reason="this machine has no writable /dev/shm")
@pytest.mark.parametrize("rule", ["sum", "r-weighted"])
def test_a_same_host_push_with_nan_is_refused_by_name_and_the_round_goes_on(make_server, rule):
    """A same-host push is read in place from the worker's segment at its turn: a NaN after good
    pushes of the round is refused with the tensor's name, the others' sums are untouched, and
    the round's weights are those of the good pushes alone (as over TCP)."""
    s = make_server(workers=3, aggregator=rule, optimizer="sgd", lr=1.0)
    init = model(sizes=((300, 300), (5,)))
    cs = clients(s, 3, init, shm=True)
    assert all(c.info.shm for c in cs)
    g = [{k: np.full_like(v, i + 1.0) for k, v in init.items()} for i in range(3)]
    bad = {k: v.copy() for k, v in g[2].items()}
    bad["t0"][7, 7] = np.nan
    cs[0].push(0, g[0], reward=1.0, loss=1.0)
    cs[1].push(0, g[1], reward=2.0, loss=2.0)
    with pytest.raises(RlpsClientError) as e:
        cs[2].push(0, bad, reward=3.0, loss=3.0)
    assert e.value.code == grpc.StatusCode.INVALID_ARGUMENT and e.value.reason == "non_finite"
    assert "tensor 't0' has non-finite values" in e.value.details
    assert s.call(lambda: s.core.status().pushes_in_round) == 2
    w = cs[2].exchange(0, g[2], reward=3.0, loss=3.0)
    ref = make_server(workers=3, aggregator=rule, optimizer="sgd", lr=1.0)
    rs = clients(ref, 3, init, shm=False)
    for c, gi, r in zip(rs, g, (1.0, 2.0, 3.0)):
        c.push(0, gi, reward=r, loss=r)
    want = rs[0].pull(1)
    assert scrape(s)["rlps_shm_bytes_total{direction=push}"] > 0
    for k in init:
        assert w.tensors[k].tobytes() == want.tensors[k].tobytes()


@pytest.mark.skipif(not shm.available(), reason="this machine has no writable /dev/shm")
def test_same_host_pushes_in_before_a_turn_fold_together_and_a_nan_among_them_is_refused(make_server):
    """w1..w3 push from shared memory before w0; w2's push has a NaN. w0's turn folds w1 with
    it in one pass and stops at w2, which is refused by name at its own turn; w3 waits for w2's
    good push and folds with it. The weights are those of the four good pushes folded one by
    one in index order over TCP (the same bytes)."""
    s = make_server(workers=4, aggregator="r-weighted", optimizer="sgd", lr=1.0)
    init = model(sizes=((300, 300), (5,)))
    cs = clients(s, 4, init, shm=True)
    assert all(c.info.shm for c in cs)
    rng = np.random.default_rng(5)
    g = [{k: rng.standard_normal(v.shape).astype(np.float32) for k, v in init.items()} for _ in range(4)]
    bad = {k: v.copy() for k, v in g[2].items()}
    bad["t0"][299, 299] = np.nan

    def ready(workers):  # a bounded wait for each push to be in and waiting for its turn
        deadline = time.monotonic() + 10
        while not s.call(lambda: all(w in s.core.arrivals and s.core.arrivals[w].ready is not None
                                     for w in workers)):
            assert time.monotonic() < deadline, f"pushes of {workers} not in"
            time.sleep(0.01)

    with ThreadPoolExecutor(3) as pool:
        later = {i: pool.submit(cs[i].push, 0, bad if i == 2 else g[i], reward=float(i), loss=1.0) for i in (1, 2, 3)}
        ready(["w1", "w2", "w3"])
        cs[0].push(0, g[0], reward=0.0, loss=1.0)
        assert later[1].result(10).round == 0
        with pytest.raises(RlpsClientError) as e:
            later[2].result(10)
        assert e.value.reason == "non_finite" and "tensor 't0' has non-finite values" in e.value.details
        assert not later[3].done()  # waits for w2, whose turn it still is
        assert scrape(s)["rlps_pushes_folded_together_total"] == 1
        w = cs[2].exchange(0, g[2], reward=2.0, loss=1.0)
        later[3].result(10)
    assert scrape(s)["rlps_pushes_folded_together_total"] == 2
    ref = make_server(workers=4, aggregator="r-weighted", optimizer="sgd", lr=1.0)
    rs = clients(ref, 4, init, shm=False)
    for i, c in enumerate(rs):
        c.push(0, g[i], reward=float(i), loss=1.0)
    want = rs[0].pull(1)
    assert scrape(ref)["rlps_pushes_folded_together_total"] == 0
    for k in init:
        assert w.tensors[k].tobytes() == want.tensors[k].tobytes()


def test_a_pulls_specs_are_parsed_once_per_layout_and_a_new_layout_is_read_again():
    """The client keeps the specs of the last layout it pulled (every pull repeats them); a
    header with other tensors, even of the same names and total size, is parsed again."""
    from rlps.wire import Spec

    c = Payloads(recycle=False, zero_copy=False)  # the client's pull side
    a = [Spec("w", pb.FLOAT32, (6, 4)), Spec("b", pb.FLOAT32, (4,))]
    b = [Spec("w", pb.FLOAT32, (4, 6)), Spec("b", pb.FLOAT32, (4,))]  # same names and bytes, w transposed
    h = lambda specs: pb.PullHeader.FromString(  # noqa: E731 (a fresh parse, as from the wire)
        pb.PullHeader(version=1, tensors=[s.to_proto() for s in specs]).SerializeToString())
    first = c.specs_of(h(a))
    assert first == a and c.specs_of(h(a)) is first
    again = c.specs_of(h(b))
    assert again == b and again is not first
    w = c.weights(h(b), bytearray(28 * 4))
    assert w.tensors["w"].shape == (4, 6) and w.tensors["b"].shape == (4,)
    assert c.specs_of(h(a)) == a
    c.close()


@pytest.mark.parametrize("field", ["push", "exchange"])
@pytest.mark.parametrize("sizes", [(5, 0, 3), (70_000,), ()], ids=["small", "multibyte-lengths", "empty"])
def test_a_push_framed_with_its_data_is_the_message_protobuf_writes(field, sizes):
    """A socket session writes a small push's header and its bytes without joining them
    (session.with_data); the frame must hold exactly the message protobuf would build."""
    from rlps.framing import FRAME, with_data

    arrays = [np.arange(n, dtype=np.float32) + i for i, n in enumerate(sizes)]
    views = [memoryview(a).cast("B") for a in arrays]
    header = pb.PushHeader(worker_id="w7", version=3, reward=1.5, loss=-2.0, num_samples=9, env_steps=11,
                           tensors=[pb.TensorSpec(name=f"t{i}", dtype=pb.FLOAT32, shape=[n])
                                    for i, n in enumerate(sizes)],
                           total_bytes=sum(len(v) for v in views), metrics={"kl": 0.25})
    wire = b"".join(bytes(p) for p in with_data(field, header, views))
    (length,) = FRAME.unpack(wire[:FRAME.size])
    assert length == len(wire) - FRAME.size
    want = pb.SessionRequest(**{field: header})
    getattr(want, field).data = b"".join(views)
    assert pb.SessionRequest.FromString(wire[FRAME.size:]) == want
    assert not header.data  # the caller's header is left as it was


@pytest.mark.parametrize("path", ["session+tcp", "session+shm", "unary"])
def test_default_pulls_reuse_only_buffers_nothing_refers_to(make_server, path):
    """The default client reuses the memory of a pull whose arrays are all gone (the README's
    loop runs on two or three buffers, no allocation a round) and never the memory of weights
    still held: a kept Weights stays as it was, whatever is pulled after it."""
    s = make_server(workers=1, aggregator="sum", optimizer="sgd", lr=1.0)
    init = model(sizes=((256, 64),))
    (c,) = clients(s, 1, init, **PATHS[path])
    g = {k: np.ones_like(v) for k, v in init.items()}

    weights = c.pull(0)
    kept, kept_copy = weights, weights.tensors["t0"].copy()
    for _ in range(12):  # the README's loop: the last weights are held during the exchange
        weights = c.exchange(weights.version, g, loss=1.0)
    want = init["t0"].copy()
    for _ in range(12):
        want -= np.float32(1.0)  # sgd at lr 1, one round at a time in float32
    assert weights.version == 12
    np.testing.assert_array_equal(weights.tensors["t0"], want)
    np.testing.assert_array_equal(kept.tensors["t0"], kept_copy)  # never written over
    assert c.pull_allocations <= 3, c.pull_allocations  # the loop reused its buffers
    held = [c.pull(0) for _ in range(3)]  # weights held at once: each in memory of its own
    assert not any(np.shares_memory(a.tensors["t0"], b.tensors["t0"]) for a in held for b in held if a is not b)
    assert not any(np.shares_memory(w.tensors["t0"], kept.tensors["t0"]) for w in held)
    c.close()
