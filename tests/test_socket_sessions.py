"""Socket sessions: the Session protocol on the server's Unix socket (same-host workers)
and on its TCP session port (the others), without gRPC.

A real server (in this process, on its own loop) and real clients, on both sockets
(`kind`: "unix" for a client with shared memory, "tcp" for one without). Checked:
clients take the socket and end with the weights the Session call gives, bit for bit,
also with pushes and pulls streamed in many frames; a client that cannot reach the
socket uses the Session call; refusals on the socket (a wrong token, a frame longer
than the limit, bytes that do not parse) are answered with a SessionError and change
nothing; a wait at the barrier ends at its deadline and on cancel(); a worker that
closes its socket mid-wait is cancelled like a gRPC call; after a server restart the
client moves to the new server's socket.
"""

from __future__ import annotations

import os
import socket
import threading
import time

import grpc
import numpy as np
import pytest
from conftest import model

from rlps import ParameterServerClient, shm
from rlps.channel import MAX_MESSAGE_BYTES
from rlps.client import RlpsClientError
from rlps.errors import DeadlineExceeded
from rlps.framing import FRAME, data_header, frame
from rlps.server.app import ServerConfig, ServerHandle
from rlps.server.core import Settings
from rlps.session import LocalSession, SocketSession, TcpSession, Watchdog
from rlps.v1 import parameter_server_pb2 as pb
from rlps.wire import specs_of

#: The session a client of each kind ends up on.
SESSION = {"unix": "local", "tcp": "tcp"}


@pytest.fixture(params=["unix", "tcp"])
def kind(request) -> str:
    if request.param == "unix" and not shm.available():
        pytest.skip("this machine has no writable /dev/shm")  # the platform's, not our module's
    return request.param


def client(address: str, kind: str, **kw) -> ParameterServerClient:
    """A client that reaches the server's socket of `kind`: with shared memory the Unix
    socket, without it the TCP session port."""
    return ParameterServerClient(address, timeout=10, shm=kind == "unix", **kw)


def server(workers: int = 2, token: str | None = None, **kw) -> ServerHandle:
    return ServerHandle(ServerConfig(Settings(barrier_size=workers, aggregator="sum", optimizer="sgd", lr=0.5,
                                              seed=0, **kw), host="127.0.0.1", port=0, token=token))


def gradient(worker: int, rnd: int, like: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(1000 * worker + rnd)
    return {k: rng.standard_normal(v.shape).astype(v.dtype) for k, v in like.items()}


def train(address: str, rounds: int, init: dict[str, np.ndarray] | None = None,
          **kw) -> tuple[list[type], dict[str, np.ndarray]]:
    """Two clients in threads exchange `rounds` rounds of seeded gradients; (session types, weights)."""
    init = init if init is not None else model()
    clients = [ParameterServerClient(address, name=f"w{i}", timeout=10, **kw) for i in range(2)]
    for c in clients:
        c.join(init)
    clients[0].propose_initial(init)
    out: dict[int, object] = {}

    def loop(i: int) -> None:
        w = clients[i].pull(0)
        for r in range(rounds):
            w = clients[i].exchange(w.version, gradient(i, r, init), loss=1.0 + i)
        out[i] = w

    threads = [threading.Thread(target=loop, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    kinds = [c.transport for c in clients]
    weights = {k: np.array(v) for k, v in out[0].tensors.items()}
    for c in clients:
        c.close()
    return kinds, weights


def read_frame(sock: socket.socket) -> bytes:
    def exactly(n: int) -> bytes:
        buf = b""
        while len(buf) < n:
            chunk = sock.recv(n - len(buf))
            if not chunk:
                raise EOFError(f"closed after {len(buf)} of {n} bytes")
            buf += chunk
        return buf

    n, = FRAME.unpack(exactly(FRAME.size))
    return exactly(n)


def raw(c: ParameterServerClient, token: str = "") -> socket.socket:
    """A bare connection to the socket the server offered client c, with the token frame sent."""
    if c.info.session_socket:
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.settimeout(10)
        s.connect(c.info.session_socket)
    else:
        assert c.info.session_port
        s = socket.create_connection(("127.0.0.1", c.info.session_port), timeout=10)
    s.sendall(frame(token.encode()))
    return s


def one(h: ServerHandle, kind: str, **kw) -> tuple[dict[str, np.ndarray], ParameterServerClient]:
    """The initial weights and a joined client of server h that proposed them."""
    init = model()
    c = client(h.address, kind, name="w", **kw)
    c.join(init)
    c.propose_initial(init)
    return init, c


def pair(h: ServerHandle, kind: str) -> tuple[dict[str, np.ndarray], ParameterServerClient, ParameterServerClient]:
    """The initial weights and two joined clients a and b of server h; a proposed the weights."""
    init = model()
    a, b = (client(h.address, kind, name=n) for n in "ab")
    for c in (a, b):
        c.join(init)
    a.propose_initial(init)
    return init, a, b


def waiting_exchange(h: ServerHandle, c: ParameterServerClient, g) -> tuple[threading.Thread, list]:
    """c.exchange(0, g) in a thread, returned once its push is at the barrier (the round waits for
    another worker); the list receives the exception the exchange ends with."""
    err: list[BaseException] = []

    def wait() -> None:
        try:
            c.exchange(0, g)
        except BaseException as e:  # noqa: BLE001 - the test reads it
            err.append(e)

    t = threading.Thread(target=wait)
    t.start()
    deadline = time.monotonic() + 10
    while h.call(lambda: h.core.status().pushes_in_round) < 1 and time.monotonic() < deadline:
        time.sleep(0.01)  # until the push is in (the condition, not the sleep, decides)
    assert h.call(lambda: h.core.status().pushes_in_round) == 1
    return t, err


def assert_cancelled(t: threading.Thread, err: list) -> None:
    """The waiting exchange of ``waiting_exchange`` ended at once with CANCELLED."""
    t.join(10)
    assert not t.is_alive() and err and isinstance(err[0], RlpsClientError), err
    assert err[0].code == grpc.StatusCode.CANCELLED


def sample(h: ServerHandle, name: str, labels: dict[str, str] | None = None) -> float:
    return h.call(lambda: h.core.metrics.registry.get_sample_value(name, labels or {})) or 0.0


def closed(sock: socket.socket) -> bool:
    return sock.recv(1) == b""


def test_clients_take_their_socket_and_end_with_the_session_calls_weights():
    runs = {"unix": dict(shm=True), "tcp": dict(shm=False),
            "grpc": dict(shm=False, local_session=False, tcp_session=False)}
    if not shm.available():
        del runs["unix"]
    got = {}
    for name, kw in runs.items():
        with server() as h:
            kinds, weights = train(h.address, 12, **kw)
            assert h.core.model.version == 12
        assert kinds == [SESSION.get(name, "stream")] * 2, name
        got[name] = weights
    for name, w in got.items():
        assert w.keys() == got["grpc"].keys()
        for k in w:
            np.testing.assert_array_equal(w[k], got["grpc"][k], err_msg=name)


@pytest.mark.parametrize("chunk_bytes", [1000, 100_000])
def test_streamed_pushes_and_pulls_on_the_tcp_port_give_the_session_calls_weights(chunk_bytes):
    """Without shared memory the bytes travel in data frames both ways: many small ones
    (parsed out of the server's read buffer) or ones larger than it (read straight into
    their own), and a pull of 1.2 MB."""
    rng = np.random.default_rng(5)
    init = {"a": rng.standard_normal((300, 1000)).astype(np.float32), "b": rng.standard_normal(7).astype(np.float32)}
    got = {}
    for name, kw in {"tcp": {}, "grpc": dict(tcp_session=False)}.items():
        with server() as h:
            kinds, got[name] = train(h.address, 3, init, shm=False, chunk_bytes=chunk_bytes, **kw)
        assert kinds == ["tcp" if name == "tcp" else "stream"] * 2
    for k in init:
        np.testing.assert_array_equal(got["tcp"][k], got["grpc"][k])
        assert not np.array_equal(got["tcp"][k], init[k])


def test_a_client_that_cannot_reach_the_socket_takes_the_next_way(kind):
    with server(workers=1) as h:
        init = model()
        c = client(h.address, kind, name="w")
        c.join(init)
        if kind == "unix":
            path = c.info.session_socket
            assert path and os.path.exists(path)
            os.unlink(path)  # as if the worker saw another mount namespace's /dev/shm
        else:
            port = c.info.session_port
            assert port
            # private: closing the TCP listener alone, as a port that is not published
            h.call(lambda: [s.close() for s in h.server.socket_sessions._servers
                            if s.sockets and s.sockets[0].family == socket.AF_INET])
            with pytest.raises(OSError):
                socket.create_connection(("127.0.0.1", port), timeout=5)
        c.propose_initial(init)
        w = c.exchange(0, {k: np.ones_like(v) for k, v in init.items()})
        np.testing.assert_array_equal(w.tensors["t1"], init["t1"] - 0.5)
        if kind == "unix":  # the next way: the TCP session port
            assert c.transport == "tcp"
        else:
            assert c.transport == "stream"
        c.close()


def test_the_socket_refuses_a_wrong_token_and_lets_the_right_one_in(kind):
    with server(workers=1, token="s3cret") as h:
        init, c = one(h, kind, token="s3cret")
        s = raw(c, "wrong")
        err = pb.SessionResponse.FromString(read_frame(s)).error
        assert err.code == grpc.StatusCode.UNAUTHENTICATED.value[0] and err.reason == "unauthenticated"
        assert closed(s)
        s.close()
        s = raw(c)  # no token at all
        assert pb.SessionResponse.FromString(read_frame(s)).error.reason == "unauthenticated"
        s.close()
        w = c.exchange(0, {k: np.ones_like(v) for k, v in init.items()})
        assert c.transport == SESSION[kind] and w.version == 1
        c.close()


def test_a_frame_longer_than_the_limit_is_refused_and_changes_nothing(kind):
    with server(workers=1) as h:
        init, c = one(h, kind)
        before = {k: np.array(v) for k, v in c.pull(0).tensors.items()}
        s = raw(c)
        s.sendall(FRAME.pack(MAX_MESSAGE_BYTES + 1))
        err = pb.SessionResponse.FromString(read_frame(s)).error
        assert err.code == grpc.StatusCode.RESOURCE_EXHAUSTED.value[0] and err.reason == "message_too_large"
        assert closed(s)
        s.close()
        after = c.pull(0)
        assert after.version == 0
        for k in before:
            np.testing.assert_array_equal(after.tensors[k], before[k])
        c.close()


def test_bytes_that_do_not_parse_are_answered_and_the_session_goes_on(kind):
    with server(workers=1) as h:
        init, c = one(h, kind)
        s = raw(c)
        s.sendall(frame(b"\x0a\xff\xff\xff"))  # a header field whose length runs past the end
        err = pb.SessionResponse.FromString(read_frame(s)).error
        assert err.code == grpc.StatusCode.INVALID_ARGUMENT.value[0] and err.reason == "malformed"
        s.sendall(frame(pb.SessionRequest(pull=pb.PullRequest(worker_id=c.worker_id)).SerializeToString()))
        header = pb.SessionResponse.FromString(read_frame(s)).weights
        assert header.version == 0 and [t.name for t in header.tensors] == sorted(init)
        s.close()
        c.close()


def test_a_push_cut_short_on_the_tcp_port_counts_nothing():
    """A raw TCP session pushes half of its declared bytes and closes: nothing is folded,
    the round still waits for a whole push, and the next client push completes it."""
    with server(workers=1) as h:
        init, c = one(h, "tcp")
        s = raw(c)
        total = sum(v.nbytes for v in init.values())
        header = pb.PushHeader(worker_id=c.worker_id, version=0, total_bytes=total,
                               tensors=[t.to_proto() for t in specs_of(init)])
        s.sendall(frame(pb.SessionRequest(push=header).SerializeToString()))
        s.sendall(frame(data_header(total // 2) + b"\0" * (total // 2)))
        s.close()
        deadline = time.monotonic() + 10
        cancelled = {"method": "Session", "code": "CANCELLED"}
        while sample(h, "rlps_grpc_requests_total", cancelled) < 1 and time.monotonic() < deadline:
            time.sleep(0.01)  # until the server saw the socket close (the condition decides)
        assert sample(h, "rlps_grpc_requests_total", cancelled) == 1
        assert h.core.model.version == 0 and h.core.status().pushes_in_round == 0
        w = c.exchange(0, {k: np.ones_like(v) for k, v in init.items()})
        assert w.version == 1
        np.testing.assert_array_equal(w.tensors["t1"], init["t1"] - 0.5)
        c.close()


def test_a_wait_at_the_barrier_ends_at_its_deadline_and_the_retry_completes_the_round(kind):
    with server(workers=2) as h:
        init, a, b = pair(h, kind)
        g = {k: np.ones_like(v) for k, v in init.items()}
        t0 = time.monotonic()
        with pytest.raises(DeadlineExceeded) as e:
            a.exchange(0, g, timeout=0.5)  # b never pushes: the barrier cannot close
        assert e.value.code == grpc.StatusCode.DEADLINE_EXCEEDED and e.value.status == "DEADLINE_EXCEEDED"
        assert time.monotonic() - t0 < 5
        assert h.core.model.version == 0
        got = {}
        t = threading.Thread(target=lambda: got.setdefault("a", a.exchange(0, g)))  # the retry: a duplicate
        t.start()
        wb = b.exchange(0, g)
        t.join(30)
        assert wb.version == got["a"].version == 1
        assert got["a"].pushed.duplicate and a.transport == SESSION[kind]
        np.testing.assert_array_equal(wb.tensors["t1"], init["t1"] - 0.5 * 2)  # a counted once
        for c in (a, b):
            c.close()


def test_cancel_ends_a_wait_on_the_socket_and_the_server_goes_on(kind):
    with server(workers=2) as h:
        init, a, b = pair(h, kind)
        g = {k: np.ones_like(v) for k, v in init.items()}
        t, err = waiting_exchange(h, a, g)
        a.cancel()
        assert_cancelled(t, err)
        # a's push was counted before it went away; b's push completes the round
        assert b.exchange(0, g).version == 1
        for c in (a, b):
            c.close()


def test_a_worker_that_closes_its_socket_mid_wait_is_cancelled_like_a_grpc_call(kind):
    with server(workers=2) as h:
        init, a, b = pair(h, kind)
        open0 = sample(h, "rlps_sessions_open")  # a's own session, opened by its initial push
        s = raw(a)
        s.sendall(frame(pb.SessionRequest(pull=pb.PullRequest(worker_id=a.worker_id, min_version=1)).SerializeToString()))
        deadline = time.monotonic() + 10
        while sample(h, "rlps_sessions_open") == open0 and time.monotonic() < deadline:
            time.sleep(0.01)  # until the session runs (the condition, not the sleep, decides)
        cancelled = {"method": "Session", "code": "CANCELLED"}
        before = sample(h, "rlps_grpc_requests_total", cancelled)
        s.close()  # the round cannot close (b has not pushed): only the closed socket can end the wait
        deadline = time.monotonic() + 10
        while sample(h, "rlps_grpc_requests_total", cancelled) == before and time.monotonic() < deadline:
            time.sleep(0.01)
        assert sample(h, "rlps_grpc_requests_total", cancelled) == before + 1
        assert sample(h, "rlps_sessions_open") == open0 and h.core.model.version == 0
        g = {k: np.ones_like(v) for k, v in init.items()}
        got = {}
        t = threading.Thread(target=lambda: got.setdefault("a", a.exchange(0, g)))
        t.start()
        assert b.exchange(0, g).version == 1
        t.join(30)
        assert got["a"].version == 1
        for c in (a, b):
            c.close()


def test_after_a_server_restart_the_client_finds_the_new_socket(kind):
    """The old socket is gone: the client falls back to the Session call, re-joins the new server
    (which offers its own socket) and moves back to a socket session."""
    init = model()
    first = server(workers=1).start()
    port = first.server.port
    c = client(first.address, kind, name="w")
    c.join(init)
    c.propose_initial(init)
    c.exchange(0, {k: np.ones_like(v) for k, v in init.items()})
    old = c.info.session_socket or c.info.session_port
    assert c.transport == SESSION[kind]
    first.stop()
    if kind == "unix":
        assert not os.path.exists(old)  # a stopped server removes its socket
    second = ServerHandle(ServerConfig(first.cfg.settings, host="127.0.0.1", port=port)).start()
    try:
        d = client(second.address, kind, name="d")
        d.join(init)
        d.propose_initial(init)
        w = c.pull(0)  # the old session breaks, the old socket is gone, the server forgot c: re-join
        assert w.version == 0
        now = c.info.session_socket or c.info.session_port
        assert now not in ("", 0, old) and c.transport == SESSION[kind]
        assert now == (second.server.socket_sessions.path if kind == "unix" else second.server.socket_sessions.port)
        for x in (c, d):
            x.close()
    finally:
        second.stop()


def test_a_refusal_that_ends_the_socket_session_raises_like_the_failed_call(kind):
    """A wrong token ends the session: the client's socket session raises the client's error with
    the status and reason a failed gRPC call would carry, and is closed (the next operation opens a new session)."""
    with server(workers=1, token="s3cret") as h:
        init, c = one(h, kind, token="s3cret")
        if kind == "unix":
            s = LocalSession(c.info.session_socket, "wrong", 10, Watchdog())
        else:
            s = TcpSession("127.0.0.1", c.info.session_port, "wrong", 10, Watchdog())
        with pytest.raises(RlpsClientError) as e:
            s.recv()
        assert e.value.code == grpc.StatusCode.UNAUTHENTICATED
        assert e.value.reason == "unauthenticated" and s.closed
        c.close()


def test_close_from_another_thread_ends_a_wait_with_cancelled_and_no_retry(kind):
    with server(workers=2) as h:
        init, a, b = pair(h, kind)
        g = {k: np.ones_like(v) for k, v in init.items()}
        t, err = waiting_exchange(h, a, g)
        opened = sample(h, "rlps_sessions_open")
        a.close()
        assert_cancelled(t, err)
        # no retry opened a new session after the close
        deadline = time.monotonic() + 10
        while sample(h, "rlps_sessions_open") >= opened and time.monotonic() < deadline:
            time.sleep(0.01)
        assert sample(h, "rlps_sessions_open") == opened - 1
        b.close()


def test_a_large_frame_nobody_asked_for_parks_no_buffer_and_arrives_whole_when_asked():
    """A push that waits for staging memory does not read its data: the server's reader keeps a
    large frame's first bytes in its 64 KiB read buffer, allocates nothing for the rest and
    pauses the socket (the kernel's buffers hold it), whatever the number of such pushes. Asked
    for, the frame arrives byte for byte. The first large frame is read at once; three small ones
    and the second large one arrive unasked: the small ones are taken without waking the socket
    (which would read the parked frame into the scratch buffer until it is full, and a read into
    a full buffer is a fatal error of the transport: seen with 24 pushes of 40 MB), then the
    parked one."""
    import asyncio

    from rlps.server.frames import SCRATCH_BYTES, FrameReader

    first = np.random.default_rng(1).integers(0, 256, 3 << 20, dtype=np.uint8).tobytes()
    second = np.random.default_rng(2).integers(0, 256, 3 << 20, dtype=np.uint8).tobytes()

    async def scenario() -> None:
        loop = asyncio.get_running_loop()
        readers: list[FrameReader] = []
        server = await loop.create_server(lambda: FrameReader(MAX_MESSAGE_BYTES, readers.append), "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        sock = socket.create_connection(("127.0.0.1", port), timeout=30)
        smalls = [b"s1", b"s2", b"s3"]
        sender = loop.run_in_executor(None, sock.sendall,
                                      frame(first) + b"".join(frame(x) for x in smalls) + frame(second))
        deadline = loop.time() + 20
        while not readers and loop.time() < deadline:
            await asyncio.sleep(0.01)
        r = readers[0]
        assert bytes(await asyncio.wait_for(r.read(), 20)) == first
        while not r.parked and loop.time() < deadline:
            await asyncio.sleep(0.01)  # until the second frame's header is in (the condition decides)
        assert r.parked and r.receiving[0] is None and not r.transport.is_reading()
        assert r.unparsed <= SCRATCH_BYTES
        for x in smalls:
            assert bytes(await asyncio.wait_for(r.read(), 20)) == x
            await asyncio.sleep(0.05)  # the loop may serve the socket (it must not be reading)
            assert r.parked and r.receiving[0] is None and not r.transport.is_reading()
        assert bytes(await asyncio.wait_for(r.read(), 20)) == second
        await asyncio.wait_for(sender, 20)
        sock.close()
        server.close()

    asyncio.run(scenario())


async def _reader_and_socket():
    """A FrameReader on a loopback listener and the client socket connected to it."""
    import asyncio

    from rlps.server.frames import FrameReader

    loop = asyncio.get_running_loop()
    readers: list = []
    server = await loop.create_server(lambda: FrameReader(MAX_MESSAGE_BYTES, readers.append), "127.0.0.1", 0)
    sock = socket.create_connection(("127.0.0.1", server.sockets[0].getsockname()[1]), timeout=30)
    deadline = loop.time() + 20
    while not readers and loop.time() < deadline:
        await asyncio.sleep(0.01)
    return server, sock, readers[0]


def test_a_data_chunk_lands_in_the_buffer_the_session_names_and_nothing_else_does():
    """A push's large data chunk is read straight into the staging buffer `land` names (no copy
    after the kernel's): delivered as its payload, a view of that buffer. Not landed, and
    delivered as the frame it is: a large frame that is no data chunk, a chunk larger than the
    place named, any frame after the one that landed."""
    import asyncio

    from rlps.server.frames import Landed

    rng = np.random.default_rng(3)
    one, two, other = (rng.integers(0, 256, n, dtype=np.uint8).tobytes() for n in (3 << 20, 2 << 20, 1 << 20))
    not_data = b"\x0a" + other  # a large frame whose first byte is no data chunk's tag

    async def scenario() -> None:
        loop = asyncio.get_running_loop()
        server, sock, r = await _reader_and_socket()
        staging = bytearray(4 << 20)
        view = memoryview(staging)
        sender = loop.run_in_executor(None, sock.sendall, b"".join(
            frame(data_header(len(x)) + x) for x in (one, two)) + frame(not_data) + frame(data_header(len(two)) + two))
        r.land(view[100:])
        got = await asyncio.wait_for(r.read(), 20)
        assert type(got) is Landed and got.view.obj is staging and bytes(got.view) == one
        assert staging[100:100 + len(one)] == one and not any(staging[:100])
        r.land(view[100 + len(one):])  # 1 MiB left: the 2 MiB chunk does not fit
        got = await asyncio.wait_for(r.read(), 20)
        assert type(got) is not Landed and bytes(got) == data_header(len(two)) + two
        assert not any(staging[100 + len(one):])
        r.land(view[:])
        got = await asyncio.wait_for(r.read(), 20)
        assert type(got) is not Landed and bytes(got) == not_data
        got = await asyncio.wait_for(r.read(), 20)  # the place was taken by the frame before
        assert type(got) is Landed and got.view.obj is staging and bytes(got.view) == two
        r.land(None)
        before = bytes(staging)
        sock.sendall(frame(data_header(len(two)) + two))  # nothing named: a frame of its own
        got = await asyncio.wait_for(r.read(), 20)
        assert type(got) is not Landed and bytes(got) == data_header(len(two)) + two and bytes(staging) == before
        await asyncio.wait_for(sender, 20)
        sock.close()
        server.close()

    asyncio.run(scenario())


def test_a_chunk_still_arriving_when_its_place_is_withdrawn_goes_on_in_memory_of_its_own():
    """A push given up mid-chunk (refused, cancelled) returns its staging buffer, which the next
    push may take at once: the chunk's remaining bytes must not land there. Withdrawn halfway,
    the rest is read elsewhere, the buffer keeps what was put in it after, and the chunk is
    delivered whole."""
    import asyncio

    from rlps.server.frames import Landed

    payload = np.random.default_rng(4).integers(0, 256, 4 << 20, dtype=np.uint8).tobytes()
    wire = frame(data_header(len(payload)) + payload)
    half = len(wire) // 2

    async def scenario() -> None:
        loop = asyncio.get_running_loop()
        server, sock, r = await _reader_and_socket()
        staging = bytearray(len(payload))
        r.land(memoryview(staging))
        pending = asyncio.ensure_future(r.read())
        await loop.run_in_executor(None, sock.sendall, wire[:half])
        deadline = loop.time() + 20
        while r.receiving[1] < half - 64 and loop.time() < deadline:
            await asyncio.sleep(0.01)
        assert r.receiving[0] is staging
        r.land(None)
        staging[:] = b"\xaa" * len(staging)  # the next push's bytes
        await loop.run_in_executor(None, sock.sendall, wire[half:])
        got = await asyncio.wait_for(pending, 20)
        assert type(got) is Landed and got.view.obj is not staging and bytes(got.view) == payload
        assert staging == b"\xaa" * len(staging)
        sock.close()
        server.close()

    asyncio.run(scenario())


def test_a_connection_that_never_sends_its_token_is_closed_at_the_header_timeout(kind):
    with server(workers=1, header_timeout=0.5) as h:
        init, c = one(h, kind)
        s = socket.create_connection(("127.0.0.1", c.info.session_port), timeout=10) if kind == "tcp" else None
        if s is None:
            s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            s.settimeout(10)
            s.connect(c.info.session_socket)
        err = pb.SessionResponse.FromString(read_frame(s)).error  # nothing sent: the server gives up
        assert err.code == grpc.StatusCode.DEADLINE_EXCEEDED.value[0] and err.reason == "header_timeout"
        assert closed(s)
        s.close()
        assert c.exchange(0, {k: np.ones_like(v) for k, v in init.items()}).version == 1  # the others go on
        c.close()


def test_tcp_session_sockets_have_no_delay_and_keepalive_on_both_ends():
    """A session between hosts idles at the barrier for minutes: keepalive finds a vanished peer
    (and keeps a NAT's state) on both ends, as gRPC's pings do for the gRPC stream."""
    from rlps import channel

    with server(workers=1) as h:
        init, c = one(h, "tcp")
        c.exchange(0, {k: np.ones_like(v) for k, v in init.items()})
        assert c.transport == "tcp"
        ends = [c._transport.session._sock]  # private: the options of the client's own socket
        conns = h.call(lambda: [r.transport.get_extra_info("socket") for r in _readers(h)])
        ends += conns
        assert len(ends) >= 2
        for sock in ends:
            assert sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY)
            assert sock.getsockopt(socket.SOL_SOCKET, socket.SO_KEEPALIVE)
            if hasattr(socket, "TCP_KEEPIDLE"):
                assert sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_KEEPIDLE) == channel.SESSION_KEEPALIVE_IDLE_S
                assert sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_KEEPCNT) == channel.SESSION_KEEPALIVE_PROBES
        c.close()


def _readers(h: ServerHandle) -> list:
    """The server's open TCP session connections (their FrameReaders)."""
    return [r for r in h.server.socket_sessions.connections
            if (sk := r.transport.get_extra_info("socket")) is not None and sk.family == socket.AF_INET]


@pytest.mark.parametrize("target, host", [
    ("localhost:50051", "localhost"), ("10.0.0.1:80", "10.0.0.1"), ("server", "server"),
    ("dns:///server:50051", "server"), ("dns://8.8.8.8/host:5", "host"), ("dns:server:5", "server"),
    ("ipv4:127.0.0.1:5,127.0.0.2:6", "127.0.0.1"), ("[::1]:50051", "::1"), ("ipv6:[::1]:5", "::1"),
    ("ipv6:::1", None), ("unix:/tmp/x", None), ("unix:///tmp/x", None), ("unix-abstract:x", None),
])
def test_the_tcp_session_host_is_read_from_the_grpc_target(target, host):
    """The session port is reached on the host the channel dials; a target whose host cannot be
    read (a Unix socket, a bare IPv6 address) gets no TCP session (the Session call serves)."""
    from rlps.channel import tcp_host

    assert tcp_host(target) == host


@pytest.mark.parametrize("op", ["recv", "send"])
def test_a_peer_that_stops_answering_or_reading_ends_the_operation_at_its_deadline(op):
    """The session socket blocks (no per-call timeout); the watchdog shuts it down at the
    operation's deadline, so a read with no answer and a write into full socket buffers both
    end with DEADLINE_EXCEEDED, and the session is closed (the next operation opens a new one)."""
    listener = socket.create_server(("127.0.0.1", 0))  # bound before use: no free-port race
    accepted = []
    t = threading.Thread(target=lambda: accepted.append(listener.accept()[0]), daemon=True)
    t.start()
    s = TcpSession("127.0.0.1", listener.getsockname()[1], None, 5, Watchdog())
    t.join(10)
    try:
        assert s._sock.gettimeout() is None  # private: the session's own socket blocks (no per-call timeout)
        s.arm(0.4)
        t0 = time.monotonic()
        with pytest.raises(DeadlineExceeded) as e:
            if op == "recv":
                s.recv()  # the peer never answers
            else:
                s.send(memoryview(bytearray(256 << 20)))  # the peer never reads: buffers fill, sendmsg blocks
        took = time.monotonic() - t0
        s.disarm()
        assert e.value.code == grpc.StatusCode.DEADLINE_EXCEEDED
        assert 0.35 <= took < 5
        assert s.closed
    finally:
        s.close()
        listener.close()
        for c in accepted:
            c.close()


def test_the_read_ahead_gives_every_frame_exactly_whatever_the_sizes_and_the_pieces():
    """The client reads ahead of the frame it asks for (one recv for a small answer) and reads
    long frames straight into their buffer: frames of every size around the buffer's, sent in
    pieces of random sizes, come out byte for byte, in order."""
    from rlps.session import READ_AHEAD

    a, b = socket.socketpair()
    s = SocketSession(a, None, Watchdog())
    try:
        assert b.recv(FRAME.size) == FRAME.pack(0)  # the (empty) token frame
        rng = np.random.default_rng(3)
        sizes = [0, 1, 3, 11, 4096, READ_AHEAD // 2 - 1, READ_AHEAD // 2, READ_AHEAD - 5, READ_AHEAD,
                 READ_AHEAD + 7, 300_000, 5, 2, READ_AHEAD * 3 + 1, 1]
        frames = [rng.bytes(n) for n in sizes]
        wire = b"".join(frame(data_header(len(f)) + f) for f in frames)  # data messages

        def send():
            pos = 0
            while pos < len(wire):
                step = int(rng.integers(1, 70_000))
                b.sendall(wire[pos:pos + step])
                pos += step

        t = threading.Thread(target=send, daemon=True)
        t.start()
        s.arm(30)
        for i, f in enumerate(frames):
            if i % 2:  # straight into a buffer of the caller's
                got = bytearray(len(f))
                assert s.recv_into(memoryview(got)) == len(f)
            else:
                got = s.recv()
            assert bytes(got) == f, f"frame {i} of {len(f)} bytes"
        s.disarm()
        t.join(10)
    finally:
        s.close()
        b.close()


def test_a_session_reads_any_sequence_of_frames_whatever_the_reads_return():
    """Answers of every size (inside the read-ahead buffer, across its end, longer than it) and
    data messages, written in pieces of awkward sizes: each comes back whole and in order, a
    data message's bytes intact after the next read (the buffer they were read into is reused)."""
    ours, theirs = socket.socketpair()
    sess = SocketSession(ours, None, Watchdog())
    assert read_frame(theirs) == b""  # the token frame
    sizes = [10, 40_000, 70_000, 5, 65_530, 3, 0, 65_536, 1]
    wants, wire = [], b""
    for i, n in enumerate(sizes):
        msg = pb.SessionResponse(weights=pb.PullHeader(version=i, data=bytes([i % 251]) * n))
        wants.append(msg)
        wire += frame(msg.SerializeToString())
        payload = bytes(range(256)) * (n // 256 + 1)
        wants.append(payload[:n + 1])
        wire += frame(data_header(n + 1) + payload[:n + 1])

    def write():
        for pos in range(0, len(wire), 9_999):
            theirs.sendall(wire[pos:pos + 9_999])

    writer = threading.Thread(target=write)
    writer.start()
    got = [sess.recv() for _ in wants]
    writer.join()
    for g, w in zip(got, wants):
        assert (bytes(g) == w) if isinstance(w, bytes) else (g == w)
    sess.close()
    theirs.close()
