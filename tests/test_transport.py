"""Large models through chunks, checkpoint and resume, TLS with a token, health, reflection, metrics."""

from __future__ import annotations

import asyncio
import contextlib
import datetime
import json
import logging
import shutil
import struct
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import grpc
import numpy as np
import pytest
from conftest import clients, held_port, model, scrape, weights_bytes
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

from rlps import ParameterServerClient

ROOT = Path(__file__).resolve().parents[1]


def test_100_mb_model_round_trip(make_server):
    s = make_server(workers=1, aggregator="sum", optimizer="sgd", lr=1.0)
    rng = np.random.default_rng(0)
    init = {"big": rng.standard_normal(25_000_000).astype(np.float32),  # 100 MB
            "small": rng.standard_normal((7, 3)).astype(np.float32)}
    (c,) = clients(s, 1, init)
    w = c.pull(0)
    assert w.tensors["big"].tobytes() == init["big"].tobytes()
    g = {"big": np.full(25_000_000, 0.5, np.float32), "small": np.zeros((7, 3), np.float32)}
    c.push(0, g, reward=1, loss=1)
    w1 = c.pull(1)
    np.testing.assert_array_equal(w1.tensors["big"], init["big"] - np.float32(0.5))
    np.testing.assert_array_equal(w1.tensors["small"], init["small"])
    assert scrape(s)["rlps_push_bytes_total"] >= 2 * 100_000_000


def run_rounds(cs, init, start, n, seed=0):
    for v in range(start, start + n):
        rng = np.random.default_rng([seed, v])
        gs = [{k: rng.standard_normal(x.shape).astype(np.float32) for k, x in init.items()} for _ in cs]
        with ThreadPoolExecutor(len(cs)) as ex:
            list(ex.map(lambda i: cs[i].push(v, gs[i], reward=float(i), loss=1.0 + i), range(len(cs))))
        cs[0].pull(v + 1)


def test_checkpoint_resume_continues_exactly(make_server, tmp_path):
    init = model(sizes=((16, 8), (8,)))
    # Uninterrupted reference: 6 rounds.
    ref = make_server(workers=2, aggregator="r-weighted", lr=1e-2)
    run_rounds(clients(ref, 2, init), init, 0, 6)
    want = weights_bytes(ref)
    # Interrupted: 3 rounds, stop (final checkpoint), resume, 3 more.
    ck = tmp_path / "ckpt"
    a = make_server(workers=2, aggregator="r-weighted", lr=1e-2, checkpoint_dir=str(ck), checkpoint_interval=2)
    run_rounds(clients(a, 2, init), init, 0, 3)
    a.stop()
    files = sorted(p.name for p in ck.iterdir())
    assert files[-1] == "ckpt-000000000003.safetensors" and not [f for f in files if f.endswith(".tmp")]
    # Not pickle: a safetensors file starts with a little-endian header length and a JSON header.
    raw = (ck / files[-1]).read_bytes()
    (n,) = struct.unpack("<Q", raw[:8])
    meta = json.loads(raw[8:8 + n])["__metadata__"]
    assert meta["version"] == "3" and json.loads(meta["settings"])["aggregator"] == "r-weighted"
    b = make_server(workers=2, aggregator="r-weighted", lr=1e-2, checkpoint_dir=str(ck), resume=True)
    cs = [ParameterServerClient(b.address, name=f"w{i}", timeout=10) for i in range(2)]
    infos = [c.join(init) for c in cs]
    assert not infos[0].needs_initial_weights and infos[0].version == 3
    run_rounds(cs, init, 3, 3)
    assert weights_bytes(b) == want  # weights and Adam state restored bit-for-bit


def _pki(tmp: Path) -> dict[str, Path]:
    import ipaddress

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    now = datetime.datetime.now(datetime.timezone.utc)

    def cert(name, key, issuer_name, issuer_key, ca=False, san=None):
        b = (x509.CertificateBuilder().subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
             .issuer_name(issuer_name).public_key(key.public_key()).serial_number(x509.random_serial_number())
             .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=1))
             .add_extension(x509.BasicConstraints(ca=ca, path_length=None), critical=True))
        if san:
            b = b.add_extension(x509.SubjectAlternativeName(san), critical=False)
        return b.sign(issuer_key, hashes.SHA256())

    out = {}

    def save(name, obj):
        p = tmp / name
        if hasattr(obj, "private_bytes"):
            p.write_bytes(obj.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                            serialization.NoEncryption()))
        else:
            p.write_bytes(obj.public_bytes(serialization.Encoding.PEM))
        out[name] = p

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "rlps test CA")])
    ca = cert("rlps test CA", ca_key, ca_name, ca_key, ca=True)
    srv_key, cli_key = ec.generate_private_key(ec.SECP256R1()), ec.generate_private_key(ec.SECP256R1())
    srv = cert("localhost", srv_key, ca_name, ca_key,
               san=[x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))])
    cli = cert("worker", cli_key, ca_name, ca_key)
    for name, obj in [("ca.pem", ca), ("server.pem", srv), ("server.key", srv_key), ("client.pem", cli),
                      ("client.key", cli_key)]:
        save(name, obj)
    return out


def test_mutual_tls_with_token(make_server, tmp_path):
    pki = _pki(tmp_path)
    s = make_server(workers=1, aggregator="sum", token="tok", tls={
        "tls_cert": str(pki["server.pem"]), "tls_key": str(pki["server.key"]),
        "tls_client_ca": str(pki["ca.pem"])})
    target = f"localhost:{s.server.port}"
    init = model()
    ok = ParameterServerClient(target, name="a", token="tok", root_certificates=pki["ca.pem"].read_bytes(),
                               private_key=pki["client.key"].read_bytes(),
                               certificate_chain=pki["client.pem"].read_bytes(), timeout=10)
    ok.join(init)
    ok.propose_initial(init)
    ok.push(0, init, reward=1, loss=1)
    assert ok.pull(1).version == 1
    # No plaintext TCP session port beside a TLS port: the session runs on the TLS channel.
    assert ok.info.session_port == 0 and (s.server.socket_sessions is None or s.server.socket_sessions.port == 0)
    assert ok.pull(1).version == 1 and ok.transport in ("stream", "local")
    # Right certificate, no token: UNAUTHENTICATED.
    no_token = ParameterServerClient(target, name="b", token="", root_certificates=pki["ca.pem"].read_bytes(),
                                     private_key=pki["client.key"].read_bytes(),
                                     certificate_chain=pki["client.pem"].read_bytes(), timeout=10, retries=0)
    with pytest.raises(Exception, match="UNAUTHENTICATED"):
        no_token.status()
    # Token but no client certificate: the TLS handshake fails.
    no_cert = ParameterServerClient(target, name="c", token="tok", root_certificates=pki["ca.pem"].read_bytes(),
                                    timeout=5, retries=0)
    with pytest.raises(Exception, match="UNAVAILABLE"):
        no_cert.status()
    # Plaintext to a TLS port fails too.
    with pytest.raises(Exception, match="UNAVAILABLE"):
        ParameterServerClient(target, name="d", token="tok", timeout=5, retries=0).status()


def test_health_and_reflection(make_server):
    s = make_server(workers=1)
    with grpc.insecure_channel(s.address) as ch:
        for service in ("", "rlps.v1.ParameterServer"):
            r = health_pb2_grpc.HealthStub(ch).Check(health_pb2.HealthCheckRequest(service=service), timeout=5)
            assert r.status == health_pb2.HealthCheckResponse.SERVING
        stub = reflection_pb2_grpc.ServerReflectionStub(ch)
        resp = next(stub.ServerReflectionInfo(iter([reflection_pb2.ServerReflectionRequest(list_services="")]),
                                              timeout=5))
        names = {sv.name for sv in resp.list_services_response.service}
        assert {"rlps.v1.ParameterServer", "grpc.health.v1.Health"} <= names
    out = subprocess.run([sys.executable, "-m", "rlps.cli", "health", "--addr", s.address],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "SERVING" in out.stdout


def test_metrics_after_rounds(make_server):
    s = make_server(workers=3, aggregator="l-weighted")
    init = model()
    cs = clients(s, 3, init)
    nbytes = sum(v.nbytes for v in init.values())
    run_rounds(cs, init, 0, 4)
    m = scrape(s)
    assert m["rlps_rounds_total"] == 4
    assert m["rlps_model_version"] == 4
    assert m["rlps_workers_active"] == 3
    assert m["rlps_push_bytes_total"] == (4 * 3 + 1) * nbytes  # + the initial proposal
    assert m["rlps_pull_bytes_total"] == 4 * nbytes
    assert m["rlps_aggregation_weight_count"] == 12
    # l-weighted with h = 3: weights of a round sum to 2
    assert m["rlps_aggregation_weight_sum"] == pytest.approx(8.0)
    assert m["rlps_worker_reward_count"] == 12 and m["rlps_worker_loss_count"] == 12
    assert m['rlps_worker_loss_bucket{le=3.0}'] == 12 and m['rlps_worker_loss_bucket{le=1.0}'] == 4
    assert m["rlps_round_reward_mean"] == pytest.approx(1.0)  # rewards 0, 1, 2
    assert m["rlps_barrier_wait_seconds_count"] == 4 and m["rlps_round_duration_seconds_count"] == 4
    assert m["rlps_straggler_lag_seconds_count"] == 12 and m["rlps_optimizer_step_seconds_count"] == 4
    assert m["rlps_grpc_requests_total{code=OK,method=PushGradient}"] == 13
    assert m["rlps_grpc_request_duration_seconds_count{method=PullWeights}"] == 4
    assert m["rlps_build_info{version=0.1.0}"] == 1
    assert m["rlps_barrier_timeouts_total"] == 0 and m["rlps_stragglers_dropped_total"] == 0


def test_generated_code_is_current(tmp_path):
    """`make proto` reproduces the committed generated code byte for byte."""
    proto = ROOT / "proto"
    subprocess.run([sys.executable, "-m", "grpc_tools.protoc", f"-I{proto}", f"--python_out={tmp_path}",
                    f"--grpc_python_out={tmp_path}", f"--pyi_out={tmp_path}",
                    str(proto / "rlps/v1/parameter_server.proto")], check=True, timeout=120)
    for name in ("parameter_server_pb2.py", "parameter_server_pb2_grpc.py", "parameter_server_pb2.pyi"):
        assert (tmp_path / "rlps/v1" / name).read_bytes() == (proto / "rlps/v1" / name).read_bytes(), name


def test_fast_chunk_codec_is_wire_compatible(make_server):
    """The hand-written chunk framing equals protobuf's, both ways, and plain generated stubs interoperate."""
    from rlps.framing import chunk_data, chunk_decoder, encode_chunk
    from rlps.v1 import parameter_server_pb2 as pb
    from rlps.v1 import parameter_server_pb2_grpc as pb_grpc

    for n in (0, 1, 127, 128, 300, 70_000):
        raw = bytes(range(256)) * (n // 256) + bytes(n % 256)
        assert encode_chunk(memoryview(raw)) == pb.PushChunk(data=raw).SerializeToString()
        assert bytes(chunk_data(chunk_decoder(pb.PullChunk)(pb.PullChunk(data=raw).SerializeToString()))) == raw
    hdr = pb.PullChunk(header=pb.PullHeader(version=3, total_bytes=9))
    assert chunk_decoder(pb.PullChunk)(hdr.SerializeToString()) == hdr
    s = make_server(workers=1, aggregator="sum")
    init = model(sizes=((700_000,),))  # 2.8 MB: two chunks
    clients(s, 1, init)
    with grpc.insecure_channel(s.address, options=[("grpc.max_receive_message_length", 8 << 20)]) as ch:
        msgs = list(pb_grpc.ParameterServerStub(ch).PullWeights(pb.PullRequest(min_version=0), timeout=10))
    assert msgs[0].header.total_bytes == init["t0"].nbytes
    assert b"".join(m.data for m in msgs[1:]) == init["t0"].tobytes()


def test_client_recovers_when_the_server_resumes_from_an_older_checkpoint(tmp_path):
    """Server restarted from a checkpoint behind the live version: the client re-joins, its
    push is refused as from the future (reason in the status), and a pull takes the latest."""
    from rlps.client import StalePushError
    from rlps.server.app import ServerConfig, ServerHandle
    from rlps.server.core import Settings

    def server(resume: bool, port: int = 0) -> ServerHandle:
        """A server on `port`; a restart on the port of the one just stopped holds that port
        from now until it listens again (its start takes seconds), so nothing else takes it."""
        with held_port(port=port) if port else contextlib.nullcontext():
            return ServerHandle(ServerConfig(Settings(barrier_size=1, aggregator="sum"), host="127.0.0.1",
                                             port=port, checkpoint_dir=str(tmp_path), checkpoint_interval=2,
                                             resume=resume)).start()

    init = model()
    a = server(False)  # port 0: any free port; the restarts below take the same one
    port = a.server.port
    c = ParameterServerClient(a.address, name="w", timeout=10, pull_timeout=10, retries=6)
    c.join(init)
    c.propose_initial(init)
    for v in range(3):
        c.push(v, init, reward=0, loss=1)
        c.pull(v + 1)
    a.server.checkpointer = None  # crash-like stop: no final checkpoint, the latest on disk is version 2
    a.stop()
    b = server(True, port)
    try:
        assert b.call(lambda: b.core.version) == 2
        # Push path: re-joined on NOT_FOUND, then refused with a machine-readable reason.
        with pytest.raises(StalePushError) as e:
            c.push(3, init, reward=0, loss=1)
        assert e.value.reason == "future_version"
        assert c.pull(0).version == 2  # what rlps worker does on that reason
    finally:
        b.server.checkpointer = None
        b.stop()
    d = server(True, port)
    try:
        # Pull path: waiting for a version the resumed server will never reach; the pull
        # is refused as an unknown worker, re-joins and takes the latest.
        assert c.pull(5).version == 2
    finally:
        d.stop()


def test_a_failed_checkpoint_write_says_the_update_was_applied(make_server, tmp_path, caplog):
    """The step is done before the write: the log must not claim the update was lost."""
    ck = tmp_path / "ck"
    s = make_server(workers=1, aggregator="sum", optimizer="sgd", lr=1.0, checkpoint_dir=str(ck),
                    checkpoint_interval=1)
    init = model()
    (c,) = clients(s, 1, init)
    g = {k: np.ones_like(v) for k, v in init.items()}
    c.exchange(0, g)
    asyncio.run_coroutine_threadsafe(s.core.drain(), s.loop).result(30)  # version 1's write is done
    shutil.rmtree(ck)
    ck.write_text("not a folder")  # every later write fails
    with caplog.at_level(logging.ERROR, logger="rlps.server"):
        w = c.exchange(1, g)
        asyncio.run_coroutine_threadsafe(s.core.drain(), s.loop).result(30)
    ck.unlink()
    ck.mkdir()  # the final checkpoint at stop can be written again
    assert w.version == 2
    np.testing.assert_array_equal(w.tensors["t0"], (init["t0"] - 1.0) - 1.0)  # both steps applied
    msgs = [r.getMessage() for r in caplog.records]
    assert any("version 2: the update was applied and released, but writing its checkpoint failed" in m
               for m in msgs), msgs


def test_a_second_server_on_a_busy_port_fails_to_bind_and_a_restart_binds_again():
    """SERVER_OPTIONS turn SO_REUSEPORT off: two servers never share a port silently."""
    from rlps.channel import SERVER_OPTIONS

    async def run():
        first = grpc.aio.server(options=SERVER_OPTIONS)
        port = first.add_insecure_port("127.0.0.1:0")
        await first.start()
        with pytest.raises(RuntimeError, match="Failed to bind"):
            grpc.aio.server(options=SERVER_OPTIONS).add_insecure_port(f"127.0.0.1:{port}")
        await first.stop(0)
        again = grpc.aio.server(options=SERVER_OPTIONS)
        assert again.add_insecure_port(f"127.0.0.1:{port}") == port
        await again.start()
        await again.stop(0)

    asyncio.run(run())
