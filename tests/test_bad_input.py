"""Every bad input gets its own status and message, is counted, and leaves the weights bit-for-bit unchanged."""

from __future__ import annotations

import threading
import time

import grpc
import numpy as np
import pytest

from rlps.v1 import parameter_server_pb2 as pb
from rlps.v1 import parameter_server_pb2_grpc as pb_grpc
from rlps.wire import CHUNK_LIMIT, specs_of
from conftest import clients, model, scrape, weights_bytes

C = grpc.StatusCode


@pytest.fixture
def setup(make_server):
    s = make_server(workers=2, aggregator="l-weighted", header_timeout=1.0)
    init = model()
    cs = clients(s, 2, init)
    channel = grpc.insecure_channel(s.address)
    yield s, init, cs, pb_grpc.ParameterServerStub(channel)
    channel.close()


def header(init, worker="w0", version=0, reward=1.0, loss=1.0, specs=None, kind=pb.GRADIENT, total=0):
    specs = specs if specs is not None else [sp.to_proto() for sp in specs_of(init)]
    return pb.PushHeader(worker_id=worker, version=version, reward=reward, loss=loss, num_samples=1,
                         kind=kind, tensors=specs, total_bytes=total)


def payload(init, fill=None):
    return b"".join((np.full_like(v, fill) if fill is not None else v).tobytes() for v in init.values())


def push(stub, hdr, data: bytes | list[bytes], timeout=10):
    chunks = data if isinstance(data, list) else [data]
    msgs = [pb.PushChunk(header=hdr)] + [pb.PushChunk(data=c) for c in chunks]
    return stub.PushGradient(iter(msgs), timeout=timeout)


def refused(setup, code, match, reason, send):
    s, init, cs, stub = setup
    before = weights_bytes(s)
    with pytest.raises(grpc.RpcError) as e:
        send()
    assert e.value.code() == code, e.value.details()
    assert match in e.value.details()
    assert weights_bytes(s) == before
    assert s.call(lambda: s.core.status().pushes_in_round) == 0
    if reason:
        assert scrape(s)[f"rlps_rejected_requests_total{{reason={reason}}}"] >= 1


def spec_with(init, name, **change):
    out = []
    for sp in specs_of(init):
        p = sp.to_proto()
        if p.name == name:
            for k, v in change.items():
                if k == "shape":
                    del p.shape[:]
                    p.shape.extend(v)
                else:
                    setattr(p, k, v)
        out.append(p)
    return out


def test_wrong_shape(setup):
    s, init, cs, stub = setup
    specs = spec_with(init, "t0", shape=[4, 3])
    refused(setup, C.INVALID_ARGUMENT, "tensor 't0': shape [4, 3], the run's is [3, 4]", "wrong_shape",
            lambda: push(stub, header(init, specs=specs), payload(init)))


def test_wrong_dtype(setup):
    s, init, cs, stub = setup
    specs = spec_with(init, "t1", dtype=pb.FLOAT64)
    refused(setup, C.INVALID_ARGUMENT, "dtype float64, the run's is float32", "wrong_dtype",
            lambda: push(stub, header(init, specs=specs), payload(init)))


@pytest.mark.parametrize("cut", [-4, +4])
def test_byte_length_does_not_match_shapes(setup, cut):
    s, init, cs, stub = setup
    data = payload(init)
    data = data[:cut] if cut < 0 else data + b"\0" * cut
    refused(setup, C.INVALID_ARGUMENT, "stream ended after" if cut < 0 else "payload longer", "wrong_length",
            lambda: push(stub, header(init), data))


def test_declared_length_does_not_match_shapes(setup):
    s, init, cs, stub = setup
    n = len(payload(init))
    refused(setup, C.INVALID_ARGUMENT, f"total_bytes {n - 4} does not match the tensors' shapes ({n} bytes)",
            "wrong_length", lambda: push(stub, header(init, total=n - 4), payload(init)[:-4]))


def test_unknown_tensor(setup):
    s, init, cs, stub = setup
    specs = [sp.to_proto() for sp in specs_of(init)] + [pb.TensorSpec(name="bogus", dtype=pb.FLOAT32, shape=[1])]
    refused(setup, C.INVALID_ARGUMENT, "unknown tensor(s): bogus", "unknown_tensor",
            lambda: push(stub, header(init, specs=specs), payload(init) + b"\0" * 4))


def test_missing_tensor(setup):
    s, init, cs, stub = setup
    specs = [sp.to_proto() for sp in specs_of(init)][:1]
    refused(setup, C.INVALID_ARGUMENT, "missing tensor(s): t1", "missing_tensor",
            lambda: push(stub, header(init, specs=specs), init["t0"].tobytes()))


def test_duplicate_tensor(setup):
    s, init, cs, stub = setup
    specs = [sp.to_proto() for sp in specs_of(init)]
    refused(setup, C.INVALID_ARGUMENT, "duplicate tensor names: t1", "duplicate_tensor",
            lambda: push(stub, header(init, specs=specs + specs[1:]), payload(init) + init["t1"].tobytes()))


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_values(setup, bad):
    s, init, cs, stub = setup
    g = {k: v.copy() for k, v in init.items()}
    g["t1"][2] = bad
    refused(setup, C.INVALID_ARGUMENT, "tensor 't1' has non-finite values", "non_finite",
            lambda: push(stub, header(init), payload(g)))


@pytest.mark.parametrize("field", ["reward", "loss"])
def test_non_finite_reward_or_loss(setup, field):
    s, init, cs, stub = setup
    refused(setup, C.INVALID_ARGUMENT, f"{field} is not finite", "non_finite",
            lambda: push(stub, header(init, **{field: float("nan")}), payload(init)))


def test_unknown_worker(setup):
    s, init, cs, stub = setup
    refused(setup, C.NOT_FOUND, "unknown worker 'ghost': call Join first", "unknown_worker",
            lambda: push(stub, header(init, worker="ghost"), payload(init)))


def test_stale_version(setup):
    s, init, cs, stub = setup
    refused(setup, C.FAILED_PRECONDITION, "from the future", "future_version",
            lambda: push(stub, header(init, version=3), payload(init)))


def test_wrong_update_kind(setup):
    s, init, cs, stub = setup
    refused(setup, C.INVALID_ARGUMENT, "expects GRADIENT updates, got PARAMETERS", "wrong_kind",
            lambda: push(stub, header(init, kind=pb.PARAMETERS), payload(init)))


def test_data_before_header(setup):
    s, init, cs, stub = setup
    refused(setup, C.INVALID_ARGUMENT, "first message of a push must be a PushHeader", "no_header",
            lambda: stub.PushGradient(iter([pb.PushChunk(data=b"1234")]), timeout=10))


def test_header_that_never_comes(setup):
    s, init, cs, stub = setup

    def silent():
        time.sleep(3)  # longer than the server's 1 s header timeout
        return
        yield

    refused(setup, C.DEADLINE_EXCEEDED, "no push header within 1 s", "header_timeout",
            lambda: stub.PushGradient(silent(), timeout=10))


def test_push_that_stalls_mid_stream(setup):
    s, init, cs, stub = setup
    data = payload(init)

    def stall():
        yield pb.PushChunk(header=header(init, total=len(data)))
        yield pb.PushChunk(data=data[:8])
        time.sleep(3)  # longer than the server's 1 s limit

    refused(setup, C.DEADLINE_EXCEEDED, "push stalled: no data for 1 s", "header_timeout",
            lambda: stub.PushGradient(stall(), timeout=10))


def test_chunk_over_the_protocol_limit(setup):
    s, init, cs, stub = setup
    big = b"\0" * (CHUNK_LIMIT + 1)
    refused(setup, C.INVALID_ARGUMENT, "exceeds the 4194304-byte limit", "chunk_too_large",
            lambda: push(stub, header(init), big))


def test_message_over_the_transport_limit(setup):
    s, init, cs, stub = setup
    huge = b"\0" * (16 * 1024 * 1024)
    refused(setup, C.RESOURCE_EXHAUSTED, "", None, lambda: push(stub, header(init), huge))


def test_stream_cut_off_mid_push(setup):
    s, init, cs, stub = setup
    before = weights_bytes(s)
    gate = threading.Event()
    data = payload(init)

    def cut():
        yield pb.PushChunk(header=header(init, total=len(data)))
        yield pb.PushChunk(data=data[:8])
        gate.wait(10)  # hold the stream open, then the call is cancelled

    fut = stub.PushGradient.future(cut(), timeout=10)
    deadline = time.monotonic() + 5
    while s.call(lambda: "w0" not in s.core.arrivals) and time.monotonic() < deadline:
        time.sleep(0.02)
    fut.cancel()
    gate.set()
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline:
        if scrape(s).get("rlps_rejected_requests_total{reason=stream_cut}", 0) >= 1:
            break
        time.sleep(0.05)
    assert scrape(s)["rlps_rejected_requests_total{reason=stream_cut}"] == 1
    assert weights_bytes(s) == before
    assert s.call(lambda: dict(s.core.arrivals)) == {}
    # The same worker can push again and the round completes normally.
    cs[0].push(0, {k: np.ones_like(v) for k, v in init.items()}, reward=1, loss=1)
    cs[1].push(0, {k: np.ones_like(v) for k, v in init.items()}, reward=1, loss=1)
    assert cs[0].pull(1).version == 1


def test_join_with_a_different_layout(setup):
    s, init, cs, stub = setup
    other = {"t0": np.zeros((2, 2), np.float32)}
    with pytest.raises(grpc.RpcError) as e:
        stub.Join(pb.JoinRequest(name="odd", tensors=[sp.to_proto() for sp in specs_of(other)]), timeout=5)
    assert e.value.code() == C.FAILED_PRECONDITION
    assert "missing t1" in e.value.details() and "t0: float32[2, 2] vs float32[3, 4]" in e.value.details()


@pytest.fixture
def token_server(make_server):
    s = make_server(workers=1, aggregator="sum", token="s3cret")
    channel = grpc.insecure_channel(s.address)
    yield s, pb_grpc.ParameterServerStub(channel)
    channel.close()


@pytest.mark.parametrize("metadata,match", [
    ((), "missing bearer token"),
    ((("authorization", "Bearer wrong"),), "wrong bearer token"),
])
def test_missing_or_wrong_token(token_server, metadata, match):
    s, stub = token_server
    for call in (lambda: stub.GetStatus(pb.StatusRequest(), timeout=5, metadata=metadata),
                 lambda: stub.Join(pb.JoinRequest(name="x"), timeout=5, metadata=metadata)):
        with pytest.raises(grpc.RpcError) as e:
            call()
        assert e.value.code() == C.UNAUTHENTICATED and match in e.value.details()
    assert scrape(s)["rlps_rejected_requests_total{reason=unauthenticated}"] == 2
    ok = stub.GetStatus(pb.StatusRequest(), timeout=5, metadata=(("authorization", "Bearer s3cret"),))
    assert ok.settings.aggregator == "sum"


@pytest.mark.parametrize("metrics, match", [
    ({f"m{i}": 1.0 for i in range(33)}, "33 metrics; at most 32 per push"),
    ({"approx_kl": float("nan")}, "metric 'approx_kl' is not finite: nan"),
    ({"x" * 65: 1.0}, "1 to 64 characters"),
])
def test_bad_diagnostics(setup, metrics, match):
    s, init, cs, stub = setup
    hdr = header(init)
    hdr.metrics.update(metrics)
    refused(setup, C.INVALID_ARGUMENT, match, "invalid_metrics", lambda: push(stub, hdr, payload(init)))


def test_diagnostics_are_averaged_into_the_round_and_the_status(setup):
    s, init, cs, stub = setup
    records = []
    s.call(lambda: s.core.listeners.append(records.append))
    for i, kl in enumerate((0.01, 0.03)):
        hdr = header(init, worker=cs[i].worker_id, loss=1.0 + i)
        hdr.metrics.update({"approx_kl": kl, **({"entropy": 0.5} if i else {})})
        push(stub, hdr, payload(init, 0.5))
    cs[0].pull(1)
    st = cs[0].status()
    assert st.last_round_metrics["approx_kl"] == pytest.approx(0.02)
    assert st.last_round_metrics["entropy"] == 0.5  # the mean over the pushes that sent it
    rec = s.call(lambda: records[-1])
    assert rec.metrics == dict(st.last_round_metrics)
    assert [w["metrics"] for w in rec.workers] == [{"approx_kl": 0.01}, {"approx_kl": 0.03, "entropy": 0.5}]
    assert 0 <= rec.duration <= rec.round_seconds
    workers = {w.worker_id: w for w in st.workers}
    assert all(w.pushes == 1 and w.times_dropped == 0 and 0 <= w.seconds_since_push < 60 for w in workers.values())
    assert st.uptime_seconds > 0


@pytest.mark.parametrize("where", [0, 1_300_000, -1])
@pytest.mark.parametrize("path", ["session", "grpc"])
def test_a_large_push_with_a_bad_value_anywhere_is_refused_by_name(make_server, where, path):
    """A push of 10 MB (streamed in chunks; above 4 MiB the check does not measure the norm): a
    NaN in its first chunk, a middle one or its last value, over the TCP session or the gRPC
    call, is refused by name, counted, and leaves the weights as they were; the same push made
    good is taken."""
    from rlps.client import RlpsClientError

    s = make_server(workers=2)
    init = {"w": np.zeros(2_500_000, np.float32), "b": np.zeros(3, np.float32)}
    cs = clients(s, 2, init, shm=False)
    before = weights_bytes(s)
    bad = {"w": np.ones(2_500_000, np.float32), "b": np.ones(3, np.float32)}
    bad["w"][where] = np.nan
    if path == "session":
        with pytest.raises(RlpsClientError) as e:
            cs[0].push(0, bad)
        code, details = e.value.code, e.value.details
    else:
        channel = grpc.insecure_channel(s.address)
        stub = pb_grpc.ParameterServerStub(channel)
        data = payload(bad)
        with pytest.raises(grpc.RpcError) as e:
            push(stub, header(init, worker=cs[0].worker_id), [data[i:i + (1 << 20)] for i in range(0, len(data), 1 << 20)])
        code, details = e.value.code(), e.value.details()
        channel.close()
    assert code == C.INVALID_ARGUMENT and "tensor 'w' has non-finite values" in details
    assert weights_bytes(s) == before
    assert s.call(lambda: s.core.status().pushes_in_round) == 0
    assert scrape(s)["rlps_rejected_requests_total{reason=non_finite}"] >= 1
    bad["w"][where] = 1.0
    assert not cs[0].push(0, bad).duplicate
    assert s.call(lambda: s.core.status().pushes_in_round) == 1
