"""Stateful fuzzing of a real server (issue 9, part 1): hypothesis drives tests/harness/fuzz.py's Harness.

The harness checks every invariant after every step (documented status codes within the
deadline, SERVING, version == closed rounds, weights == shadow model, no push lost or counted
twice); see tests/harness/fuzz.py. Budget: about a minute in total, seeded, no example database.
The long run is `tests/harness/fuzz.py --calls 10000` (docs/reliability.md).
"""

from __future__ import annotations

import tempfile
import threading
import time

import grpc
import numpy as np
import pytest
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, initialize, invariant, rule, run_state_machine_as_test

from harness import fuzz  # noqa: E402

from rlps import ParameterServerClient  # noqa: E402
from rlps.v1 import parameter_server_pb2 as pb  # noqa: E402
from rlps.v1 import parameter_server_pb2_grpc as pb_grpc  # noqa: E402
from conftest import scrape  # noqa: E402

C = grpc.StatusCode
FUZZ_SETTINGS = settings(max_examples=4, stateful_step_count=30, deadline=None, database=None,
                         derandomize=True, suppress_health_check=list(HealthCheck), print_blob=False)
names = st.sampled_from(fuzz.NAMES)


def machine(rule_name: str):
    class ServerMachine(RuleBasedStateMachine):
        def __init__(self):
            super().__init__()
            self.folder = tempfile.TemporaryDirectory(prefix="rlps-fuzz-")
            self.opts = fuzz.ServerOpts(rule=rule_name)
            self.server = fuzz.InProcessServer(self.opts, self.folder.name)
            self.h = fuzz.Harness(self.server, self.opts, seed=0)

        @initialize()
        def start(self):
            assert not self.h.violations

        @rule(name=names)
        def join(self, name):
            self.h.join(name)

        @rule(variant=st.sampled_from(["other_layout", "invalid_spec", "duplicate_names", "no_tensors", "no_name"]))
        def join_odd(self, variant):
            self.h.join_odd(variant)

        @rule(name=st.sampled_from(fuzz.NAMES + ("nobody",)))
        def leave(self, name):
            self.h.leave(name)

        @rule(name=names, offset=st.sampled_from([0, 0, 0, -1, 1, 3]), via=st.sampled_from(["push", "push", "exchange"]))
        def push(self, name, offset, via):
            self.h.push(name, offset, via)

        @rule(name=names, mutation=st.sampled_from(sorted(fuzz.PUSH_MUTATIONS)))
        def push_malformed(self, name, mutation):
            self.h.push_malformed(name, mutation)

        @rule(name=st.sampled_from(fuzz.NAMES + ("nobody",)), offset=st.sampled_from([0, -1, 1, 2, 1000]),
              raw=st.booleans())
        def pull(self, name, offset, raw):
            self.h.pull(name, offset, deadline=0.3, raw=raw)

        @rule()
        def status(self):
            self.h.status()

        @rule(method=st.sampled_from(["Join", "Leave", "GetStatus", "PullWeights"]), missing=st.booleans())
        def wrong_token(self, method, missing):
            self.h.wrong_token(method, missing)

        @rule(kind=st.sampled_from(fuzz.WIRE_KINDS), s=st.integers(0, 2 ** 30))
        def wire(self, kind, s):
            self.h.wire(kind, s)

        @invariant()
        def invariants(self):
            self.h.settle()
            assert not self.h.violations, self.h.violations[:5]

        def teardown(self):
            try:
                self.h.finish()
                self.h.valid_round()
                assert not self.h.violations, self.h.violations[:5]
            finally:
                self.h.close()
                self.server.stop()
                self.folder.cleanup()

    return ServerMachine




@pytest.mark.parametrize("rule_name", ["sum", "l-weighted"])
def test_stateful_fuzz(rule_name):
    run_state_machine_as_test(machine(rule_name), settings=FUZZ_SETTINGS)


def test_wire_fuzz_keeps_a_subprocess_server_correct_and_its_memory_steady(tmp_path):
    """Mutated PushChunk / PullRequest / JoinRequest bytes against `rlps server` in a child
    process: no crash, SERVING, a correct round afterwards, RSS flat after a warm-up."""
    import random

    opts = fuzz.ServerOpts(rule="sum")
    server = fuzz.SubprocessServer(opts, str(tmp_path))
    h = None
    try:
        h = fuzz.Harness(server, opts, seed=3, check_every=10)
        rng = random.Random(3)
        for i in range(700):
            if i == 200:
                h.harvest(wait=10)
                h.sample_rss()
            h.wire(rng.choice(fuzz.WIRE_KINDS + ("push", "push")), rng.randrange(1 << 30))
            if i % 7 == 0:
                h.push(rng.choice(fuzz.NAMES), 0)  # rounds keep closing meanwhile
            h.settle()
        h.finish()
        h.sample_rss()
        h.valid_round()
        assert not h.violations, h.violations[:5]
        (_, warm), (_, end) = h.rss[1], h.rss[2]
        # 500 calls after the warm-up: a leak of even 10 KiB per call would show as 5 MiB.
        assert end - warm < 24 << 20, h.rss
        assert server.proc.poll() is None
    finally:
        if h is not None:
            h.close()
        server.stop()


# ------------------------------------------------------------------ the bugs it found
@pytest.fixture
def token_server(make_server):
    s = make_server(workers=2, aggregator="sum", token=fuzz.TOKEN, optimizer="sgd", lr=fuzz.LR, header_timeout=1.0)
    ch = grpc.insecure_channel(s.address)
    yield s, ch
    ch.close()


@pytest.mark.parametrize("method,raw", [
    ("Join", b"\x0a\x03\xff\xfe\xfd"),          # a name that is not UTF-8
    ("Join", b"\xff\xff\xff"),                  # not protobuf at all
    ("GetStatus", b"\x0a\x10abc"),              # a length past the end
    ("PullWeights", b"\x08\xff\xff\xff\xff\xff\xff\xff\xff\xff\xff\x01"),  # an endless varint
])
def test_undecodable_messages_are_refused_as_invalid_argument(token_server, method, raw):
    """Fixed in server/servicer.py: a deserializer that raised made gRPC answer UNKNOWN."""
    s, ch = token_server
    ident = dict(request_serializer=lambda b: b, response_deserializer=lambda b: b)
    call = (ch.unary_stream if method == "PullWeights" else ch.unary_unary)(fuzz.SERVICE + method, **ident)
    with pytest.raises(grpc.RpcError) as e:
        out = call(raw, timeout=5, metadata=fuzz.AUTH)
        list(out) if method == "PullWeights" else out
    assert e.value.code() == C.INVALID_ARGUMENT and "malformed message" in e.value.details()
    push = ch.stream_unary(fuzz.SERVICE + "PushGradient", **ident)
    with pytest.raises(grpc.RpcError) as e:
        push(iter([b"\xff\xff"]), timeout=5, metadata=fuzz.AUTH)
    assert e.value.code() == C.INVALID_ARGUMENT
    assert scrape(s)["rlps_rejected_requests_total{reason=malformed}"] == 2


def test_join_with_a_huge_layout_is_refused_and_harmless(make_server):
    s = make_server(workers=1, aggregator="sum")
    stub = pb_grpc.ParameterServerStub(grpc.insecure_channel(s.address))
    with pytest.raises(grpc.RpcError) as e:
        stub.Join(pb.JoinRequest(name="big", tensors=[pb.TensorSpec(name="x", dtype=pb.FLOAT32, shape=[2 ** 40])]),
                  timeout=10)
    assert e.value.code() == C.INVALID_ARGUMENT, e.value.details()
    stub.Join(pb.JoinRequest(name="ok", tensors=[pb.TensorSpec(name="x", dtype=pb.FLOAT32, shape=[3])]), timeout=10)


def test_push_with_an_undefined_update_kind_is_invalid_argument(token_server):
    s, ch = token_server
    stub = pb_grpc.ParameterServerStub(ch)
    init = fuzz.initial_weights(0)
    c = ParameterServerClient(s.address, name="w0", token=fuzz.TOKEN, shm=False)
    c.join(init, statistics=fuzz.STATS)
    c.propose_initial(init)
    hdr = pb.PushHeader(worker_id=c.worker_id, version=0, kind=5, tensors=fuzz.layout_specs(init))
    with pytest.raises(grpc.RpcError) as e:
        stub.PushGradient(iter([pb.PushChunk(header=hdr), pb.PushChunk(data=fuzz.payload(init))]), timeout=5,
                          metadata=fuzz.AUTH)
    c.close()
    assert e.value.code() == C.INVALID_ARGUMENT, e.value.details()


def test_concurrent_shm_pushes_of_one_client(token_server):
    """Two pushes of one shared-memory client in flight at once (a retry from another thread
    while the first waits for its turn): the first must fold its own bytes. The client lets one
    push at a time own its segment; the other streams its bytes."""
    s, ch = token_server
    init = fuzz.initial_weights(0)
    a = ParameterServerClient(s.address, name="a", token=fuzz.TOKEN, shm=False, session=False)
    b = ParameterServerClient(s.address, name="b", token=fuzz.TOKEN, shm=True, session=False)
    a.join(init, statistics=fuzz.STATS)
    b.join(init, statistics=fuzz.STATS)
    a.propose_initial(init)
    assert b.info.shm, "shared memory unavailable here"
    g, other = fuzz.grads_for(0, "b", 0), fuzz.grads_for(0, "b", 7)
    built = threading.Event()
    # private: the moment the client has staged the second push (no outside event shows it)
    header = b._payloads.header

    def header_then_signal(*args, **kw):  # the second push's bytes are staged (or not) once this returns
        h = header(*args, **kw)
        if kw.get("reward") == 2.0:
            built.set()
        return h

    b._payloads.header = header_then_signal
    first = threading.Thread(target=lambda: b.push(0, g))  # index 1: waits for a (index 0) to fold
    first.start()
    wait = time.monotonic() + 10
    while b.worker_id not in s.call(lambda: set(s.core.arrivals)):
        assert time.monotonic() < wait, "the first push never reached the server"
        time.sleep(0.01)
    second = threading.Thread(target=lambda: b.push(0, other, reward=2.0))  # same version: a retry
    second.start()
    assert built.wait(10)
    ga = fuzz.grads_for(0, "a", 0)
    a.push(0, ga)
    first.join(10)
    second.join(10)
    got = a.pull(1).tensors["w"]
    a.close(), b.close()
    want = (init["w"] + np.float32(-fuzz.LR) * (ga["w"].astype(np.float64) + g["w"]).astype(np.float32))
    assert np.array_equal(got, want)


def _client_and_raw_member(s, ch):
    """The initial weights, a client "a" that proposed them, a raw stub and the JoinResponse of
    a second member "b" that the test drives by hand."""
    init = fuzz.initial_weights(0)
    a = ParameterServerClient(s.address, name="a", token=fuzz.TOKEN, shm=False)
    a.join(init, statistics=fuzz.STATS)
    a.propose_initial(init)
    stub = pb_grpc.ParameterServerStub(ch)
    return init, a, stub, stub.Join(pb.JoinRequest(name="b"), timeout=5, metadata=fuzz.AUTH)


def test_a_push_cut_short_by_an_oversized_message_is_refused_and_changes_nothing(token_server):
    """Header, half the data, then a message over gRPC's receive limit: gRPC core fails the
    call with RESOURCE_EXHAUSTED and the server's handler sees its request stream simply end,
    so the server refuses the push as wrong_length (counted in rlps_rejected_requests_total)
    while the client sees RESOURCE_EXHAUSTED. This is why tests/harness/fuzz.py's long run counted
    more wrong_length refusals on the server than its clients saw (docs/reliability.md). The
    push is not counted and the weights do not change."""
    s, ch = token_server
    init, a, stub, b = _client_and_raw_member(s, ch)

    def rejected() -> float:
        return s.core.metrics.registry.get_sample_value("rlps_rejected_requests_total",
                                                        {"reason": "wrong_length"}) or 0.0

    before, weights = rejected(), a.pull(0).tensors["w"].copy()
    payload = fuzz.payload(init)
    hdr = pb.PushHeader(worker_id=b.worker_id, version=0, kind=pb.GRADIENT, tensors=fuzz.layout_specs(init))
    msgs = [pb.PushChunk(header=hdr), pb.PushChunk(data=payload[:len(payload) // 2]),
            pb.PushChunk(data=bytes(9 << 20))]
    with pytest.raises(grpc.RpcError) as e:
        stub.PushGradient(iter(msgs), timeout=5, metadata=fuzz.AUTH)
    assert e.value.code() == C.RESOURCE_EXHAUSTED
    deadline = time.monotonic() + 10  # the handler's refusal follows the client's error
    while rejected() == before and time.monotonic() < deadline:
        time.sleep(0.01)
    st = stub.GetStatus(pb.StatusRequest(), timeout=5, metadata=fuzz.AUTH)
    assert rejected() == before + 1
    assert {w.worker_id: w.pushes for w in st.workers}[b.worker_id] == 0 and st.version == 0
    assert a.pull(0).tensors["w"].tobytes() == weights.tobytes()
    a.close()


@pytest.mark.xfail(strict=True, reason="server/servicer.py + grpc aio: when a message over the receive limit "
                                       "follows a complete push, the request stream just ends; the push is folded "
                                       "although the client got RESOURCE_EXHAUSTED")
def test_push_that_fails_with_resource_exhausted_is_not_counted(token_server):
    s, ch = token_server
    init, a, stub, b = _client_and_raw_member(s, ch)

    def pushes_handled() -> float:  # PushGradient calls the server has finished, any code
        return sum(x.value for m in s.core.metrics.registry.collect() if m.name == "rlps_grpc_requests"
                   for x in m.samples if x.name.endswith("_total") and x.labels.get("method") == "PushGradient")

    a.push(0, fuzz.grads_for(0, "a", 0))
    before = pushes_handled()
    hdr = pb.PushHeader(worker_id=b.worker_id, version=0, kind=pb.GRADIENT, tensors=fuzz.layout_specs(init))
    msgs = [pb.PushChunk(header=hdr), pb.PushChunk(data=fuzz.payload(init)), pb.PushChunk(data=bytes(9 << 20))]
    with pytest.raises(grpc.RpcError) as e:
        stub.PushGradient(iter(msgs), timeout=5, metadata=fuzz.AUTH)
    assert e.value.code() == C.RESOURCE_EXHAUSTED
    deadline = time.monotonic() + 10  # until the server's handler of that call has ended
    while pushes_handled() == before and time.monotonic() < deadline:
        time.sleep(0.01)
    assert pushes_handled() == before + 1
    st = stub.GetStatus(pb.StatusRequest(), timeout=5, metadata=fuzz.AUTH)
    a.close()
    assert {w.worker_id: w.pushes for w in st.workers}[b.worker_id] == 0
