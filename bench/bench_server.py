"""Parameter-server benchmarks, measured side by side in one run.

    .venv/bin/python bench/bench_server.py                  # throughput, barrier, memory: about 7-10 minutes
    .venv/bin/python bench/bench_server.py --only memory    # one part: throughput, barrier, memory or sweep
    .venv/bin/python bench/bench_server.py --only memory --k 2,256 --option server:grpc.http2.lookahead_bytes=4194304

1. throughput: push and pull payload throughput (GB/s) for 40 and 400 MB models,
   over TCP (on the gRPC Session call and on the server's TCP session port) and
   over same-host shared memory (shm=True), next to raw
   loopback TCP moving the same bytes (the ceiling on this machine) and to gRPC
   alone moving them in rlps's chunks with rlps's options (the ceiling of the
   Python gRPC stack). Pushes twice: a new worker's first push, and a worker's
   push in steady state (the same worker in later rounds).
2. barrier: overhead for the paper's small network (~9k parameters) with 8
   workers, from the moment the last worker starts its push until every worker
   holds the new weights; push + pull and exchange (one Session message each
   way), 8 client threads in one process and 8 worker processes. Every row runs
   --passes times (default 3), the rows interleaved: the median of the passes'
   medians, with their range (the machine's speed moves between runs minutes apart).
3. memory: the server's peak memory (VmHWM) with a 40 MB model for k = 2 ... 256
   workers in ONE round (r-weighted, Adam) over TCP: all k push at once, then
   all k pull the new version at once. The clients run in up to --procs worker
   processes of k/procs threads each; a process holds one gradient array that
   all its clients push, and its clients' pulls land in two shared buffers, so
   256 clients fit on the machine.
4. sweep (only when asked, about 20 minutes): memory (k = 2, 32, 256) and 40 MB
   TCP throughput for each candidate set of gRPC flow-control options (how
   rlps/channel.py's values were chosen).

The server always runs in its own process (`rlps server`), as in production, so
client and server do not share a GIL; every client has its own TCP connection
(rlps/channel.py). `--option [server:|client:]KEY=VALUE` overrides one gRPC
option of rlps/channel.py on one side or, without a prefix, both (VALUE `-`
drops it: gRPC's default); the server then starts through this file's _serve().
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from procstat import cpu_ticks, steal_percent  # bench/procstat.py: this script's folder is on sys.path
from rlps import ParameterServerClient, channel
from rlps.server import listening_port

MB = 1_000_000
KiB, MiB = 1024, 1024 * 1024
HERE = os.path.dirname(os.path.abspath(__file__))


# ------------------------------------------------------------------ gRPC options
#: Options given with --option (or a sweep candidate's), per side, for this process,
#: the server process and the worker processes; a value of None drops the option.
OVERRIDES: dict[str, dict[str, int | None]] = {"server": {}, "client": {}}
_LISTS = {"server": channel.SERVER_OPTIONS, "client": channel.CLIENT_OPTIONS}
_ORIGINAL = {side: list(opts) for side, opts in _LISTS.items()}


def apply_options(overrides: dict[str, dict[str, int | None]]) -> None:
    """rlps.channel's options with `overrides` on top, in place (client.py and app.py hold the same lists)."""
    for side, opts in _LISTS.items():
        over = overrides.get(side, {})
        opts[:] = [o for o in _ORIGINAL[side] if o[0] not in over] + [(k, v) for k, v in over.items() if v is not None]


def set_overrides(options: list[str]) -> None:
    """Replace OVERRIDES by `options`, each [server:|client:]KEY=VALUE (no prefix: both sides;
    VALUE '-': drop the option, i.e. gRPC's default), and apply them."""
    OVERRIDES["server"], OVERRIDES["client"] = {}, {}
    for text in options:
        side, _, rest = text.partition(":")
        if side not in OVERRIDES:
            side, rest = "", text
        key, _, value = rest.partition("=")
        for s in (side,) if side else ("server", "client"):
            OVERRIDES[s][key] = None if value == "-" else int(value)
    apply_options(OVERRIDES)


def _serve() -> None:
    """Entry point of a server process with overridden options: argv = [json overrides, rlps args...]."""
    apply_options(json.loads(sys.argv[1]))
    from rlps.cli import main
    sys.exit(main(sys.argv[2:]))


# ------------------------------------------------------------------ harness
class Server:
    def __init__(self, workers: int, aggregator: str = "sum", optimizer: str = "sgd", barrier_timeout: float = 600,
                 extra: tuple[str, ...] = ()):
        # Port 0: the server binds any free port and prints it ("rlps server listening on
        # 127.0.0.1:PORT"); a port picked here and closed before the server binds could be taken.
        args = ["server", "--host", "127.0.0.1", "--port", "0", "--metrics-port", "0",
                "--workers", str(workers), "--aggregator", aggregator, "--optimizer", optimizer,
                "--barrier-timeout", str(barrier_timeout), *extra]
        if OVERRIDES["server"]:
            boot = f"import sys; sys.path.insert(0, {HERE!r}); import bench_server; bench_server._serve()"
            cmd = [sys.executable, "-c", boot, json.dumps(OVERRIDES)] + args
        else:
            cmd = [sys.executable, "-m", "rlps.cli"] + args
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        line = self.proc.stdout.readline()
        port = listening_port(line)
        if port is None:
            self.close()
            raise RuntimeError(f"rlps server did not start (first line {line!r})")
        self.port = port
        self.address = f"127.0.0.1:{self.port}"

    def _status(self, field: str) -> float:
        for line in open(f"/proc/{self.proc.pid}/status"):
            if line.startswith(field):
                return int(line.split()[1]) / 1024
        return float("nan")

    def peak_rss_mb(self) -> float:
        return self._status("VmHWM:")

    def rss_mb(self) -> float:
        return self._status("VmRSS:")

    def close(self) -> None:
        self.proc.terminate()
        self.proc.wait(30)


#: How a benchmark client reaches the server: over TCP with the session on the server's TCP
#: session port ("tcp", the default without shared memory) or on the gRPC Session call
#: ("tcp-grpc"), or on the same host with shared memory and the local socket ("shm").
PATHS = {"tcp-grpc": dict(shm=False, tcp_session=False), "tcp": dict(shm=False), "shm": dict(shm=True)}


def client(server_address: str, name: str, path: str = "tcp") -> ParameterServerClient:
    """A benchmark client: session on, pulls reuse two buffers, the path of PATHS."""
    return ParameterServerClient(server_address, name=name, recycle=True, **PATHS[path])


def joined(server: Server, prefix: str, k: int, init: dict, path: str = "tcp") -> list[ParameterServerClient]:
    """k joined clients; the first proposes the initial weights."""
    cs = [client(server.address, f"{prefix}{i}", path) for i in range(k)]
    for c in cs:
        c.join(init)
    cs[0].propose_initial(init)
    return cs


def wait_joined(server: Server, k: int, init: dict) -> None:
    """Wait until k workers have joined, then propose the initial weights from a passing client."""
    boot = client(server.address, "boot")
    deadline = time.monotonic() + 300
    while len(boot.status().workers) < k and time.monotonic() < deadline:
        time.sleep(0.05)  # harness only: wait for the worker processes to start and join
    boot.join(init)
    boot.propose_initial(init)
    boot.leave()
    boot.close()


# ------------------------------------------------------------------ throughput
def raw_tcp_gbps(nbytes: int, reps: int) -> float:
    """Loopback TCP: sendall of nbytes into a receiver that reads into a preallocated buffer."""
    payload = np.ones(nbytes, np.uint8).tobytes()
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    times = []

    def receiver():
        conn, _ = srv.accept()
        buf = bytearray(nbytes)
        view = memoryview(buf)
        for _ in range(reps + 1):
            got = 0
            while got < nbytes:
                got += conn.recv_into(view[got:], min(4 << 20, nbytes - got))
            conn.sendall(b"k")
        conn.close()

    t = threading.Thread(target=receiver)
    t.start()
    c = socket.create_connection(srv.getsockname())
    for _ in range(reps + 1):  # the first is a warm-up
        t0 = time.perf_counter()
        c.sendall(payload)
        c.recv(1)
        times.append(time.perf_counter() - t0)
    c.close()
    t.join()
    srv.close()
    return nbytes / statistics.median(times[1:]) / 1e9


def _grpc_only_server(overrides: dict, nbytes: int, chunk: int, port_q) -> None:
    """A bare grpc.aio server with rlps's options: a push copies each message into one buffer,
    a pull sends nbytes in chunk-sized messages (one copy each, as rlps's codec makes)."""
    import asyncio

    import grpc

    apply_options(overrides)

    async def serve() -> None:
        buf = bytearray(nbytes)
        view = memoryview(buf)

        async def push(requests, context):
            pos = 0
            async for m in requests:
                view[pos:pos + len(m)] = m
                pos += len(m)
            return b""

        async def pull(request, context):
            for pos in range(0, nbytes, chunk):
                yield view[pos:pos + chunk]

        handler = grpc.method_handlers_generic_handler("bench.Raw", {
            "Push": grpc.stream_unary_rpc_method_handler(push),
            "Pull": grpc.unary_stream_rpc_method_handler(pull, response_serializer=bytes)})
        server = grpc.aio.server(options=channel.SERVER_OPTIONS)
        server.add_generic_rpc_handlers((handler,))
        port_q.put(server.add_insecure_port("127.0.0.1:0"))
        await server.start()
        await server.wait_for_termination()

    asyncio.run(serve())


def grpc_only_gbps(nbytes: int, reps: int) -> tuple[float, float]:
    """(push, pull) GB/s of gRPC alone with rlps's options and chunk size: a sync client streams
    nbytes to / from a bare grpc.aio server in another process, one copy per side and message."""
    import multiprocessing as mp

    import grpc

    from rlps.wire import DEFAULT_CHUNK_BYTES as chunk

    ctx = mp.get_context("spawn")
    port_q = ctx.Queue()
    proc = ctx.Process(target=_grpc_only_server, args=(OVERRIDES, nbytes, chunk, port_q), daemon=True)
    proc.start()
    try:
        ch = grpc.insecure_channel(f"127.0.0.1:{port_q.get(timeout=60)}", options=channel.CLIENT_OPTIONS)
        push = ch.stream_unary("/bench.Raw/Push", request_serializer=bytes)
        pull = ch.unary_stream("/bench.Raw/Pull")
        data = memoryview(np.ones(nbytes, np.uint8))
        buf = memoryview(bytearray(nbytes))
        push_t, pull_t = [], []
        for _ in range(reps + 1):
            t0 = time.perf_counter()
            push(data[pos:pos + chunk] for pos in range(0, nbytes, chunk))
            push_t.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            pos = 0
            for m in pull(b""):
                buf[pos:pos + len(m)] = m
                pos += len(m)
            pull_t.append(time.perf_counter() - t0)
        ch.close()
        return nbytes / statistics.median(push_t[1:]) / 1e9, nbytes / statistics.median(pull_t[1:]) / 1e9
    finally:
        proc.kill()
        proc.join(10)


def throughput(size_mb: int, reps: int, path: str = "tcp") -> tuple[float, float]:
    """(push GB/s, pull GB/s) for one model of size_mb, median of reps after a warm-up.

    A pull is one client fetching the released version (its two buffers reused);
    a push is counted until the server has validated and folded it. Each push
    comes from its own worker, in join order (folds go in worker-index order), and
    the barrier is never reached (workers = reps + 2), so no optimizer step is timed."""
    n = size_mb * MB // 4
    init = {"w": np.zeros(n, np.float32)}
    grad = {"w": np.ones(n, np.float32)}
    server = Server(workers=reps + 2)
    cs = []
    try:
        cs.append(client(server.address, "p0", path))
        cs[0].join(init)
        cs[0].propose_initial(init)
        pull_t, push_t = [], []
        for i in range(reps + 1):
            t0 = time.perf_counter()
            cs[0].pull(0)
            pull_t.append(time.perf_counter() - t0)
        for i in range(reps + 1):
            if i:
                cs.append(client(server.address, f"p{i}", path))
                cs[-1].join(init)
            t0 = time.perf_counter()
            cs[-1].push(0, grad, reward=0.0, loss=1.0)
            push_t.append(time.perf_counter() - t0)
        nbytes = n * 4
        return nbytes / statistics.median(push_t[1:]) / 1e9, nbytes / statistics.median(pull_t[1:]) / 1e9
    finally:
        for c in cs:
            c.close()
        server.close()


def steady_push(size_mb: int, reps: int, path: str = "tcp") -> float:
    """Push GB/s of a worker in steady state: the same worker, round after round, on its open
    session (and its shared-memory segment, created and faulted in by the first rounds). Two
    workers; each round the timed worker pushes first (its push is counted until the server has
    validated and folded it, as in throughput()), then the other pushes, which closes the round,
    and both pull: no optimizer step or release is inside the timed push."""
    n = size_mb * MB // 4
    init = {"w": np.zeros(n, np.float32)}
    grad = {"w": np.ones(n, np.float32)}
    server = Server(workers=2)
    cs = []
    try:
        cs = joined(server, "s", 2, init, path)
        for c in cs:
            c.pull(0)
        times = []
        for v in range(reps + 2):  # two warm-up rounds
            t0 = time.perf_counter()
            cs[0].push(v, grad, reward=0.0, loss=1.0)
            times.append(time.perf_counter() - t0)
            cs[1].push(v, grad, reward=0.0, loss=1.0)
            for c in cs:
                c.pull(v + 1)
        return n * 4 / statistics.median(times[2:]) / 1e9
    finally:
        for c in cs:
            c.close()
        server.close()


def run_throughput(sizes: list[int], reps: int) -> None:
    print(f"== payload throughput (GB/s, median of {reps} after a warm-up; server in its own process)")
    print("   gRPC only: a bare grpc.aio server and sync client with rlps's options and chunks, one copy per"
          " side and message")
    print("   rlps over TCP on the gRPC Session call (tcp-grpc) and on the server's TCP session port (tcp)")
    print("   push: a new worker's first push (its session and segment set up on the way); steady: the same"
          " worker's push in later rounds")
    print(f"{'model':>8} {'raw TCP':>8} {'gRPC push':>10} {'gRPC pull':>10} | {'rlps gRPC':>10} {'':>6}"
          f" | {'TCP push':>8} {'TCP pull':>8} {'push/raw':>8} {'pull/raw':>8} | {'shm push':>8} {'shm pull':>8}"
          f" | {'steady TCP push':>15} {'steady shm push':>15}")
    for size in sizes:
        tcp = raw_tcp_gbps(size * MB, reps)
        gpush, gpull = grpc_only_gbps(size * MB, reps)
        rpush, rpull = throughput(size, reps, "tcp-grpc")
        push, pull = throughput(size, reps, "tcp")
        spush, spull = throughput(size, reps, "shm")
        steady_tcp, steady_shm = steady_push(size, reps, "tcp"), steady_push(size, reps, "shm")
        print(f"{size:>6}MB {tcp:>8.2f} {gpush:>10.2f} {gpull:>10.2f} | {rpush:>5.2f} {rpull:>5.2f}  "
              f"     | {push:>8.2f} {pull:>8.2f} {push / tcp:>8.0%} {pull / tcp:>8.0%} | {spush:>8.2f} {spull:>8.2f}"
              f" | {steady_tcp:>15.2f} {steady_shm:>15.2f}", flush=True)


# ------------------------------------------------------------------ barrier
def barrier_overhead(workers: int = 8, rounds: int = 200, params: int = 9_000,
                     exchange: bool = False, path: str = "tcp") -> tuple[float, float]:
    """(median, p99) ms from the last worker's push start until all workers hold the next version;
    client threads in this process, each with its own connection (`path` of PATHS)."""
    init = {"w": np.zeros(params, np.float32)}
    server = Server(workers=workers, aggregator="l-weighted", optimizer="adam")
    try:
        cs = joined(server, "b", workers, init, path)
        for c in cs:
            c.pull(0)
        grads = [{"w": np.full(params, i + 1.0, np.float32)} for i in range(workers)]
        overheads = []
        pool = ThreadPoolExecutor(workers)
        for v in range(rounds):
            go = [threading.Event() for _ in cs]
            done_at = [0.0] * workers
            start_of_last = [0.0]

            def one(i):
                go[i].wait()
                if i == workers - 1:
                    start_of_last[0] = time.perf_counter()
                if exchange:
                    cs[i].exchange(v, grads[i], reward=float(i), loss=1.0 + i)
                else:
                    cs[i].push(v, grads[i], reward=float(i), loss=1.0 + i)
                    cs[i].pull(v + 1)
                done_at[i] = time.perf_counter()

            futs = [pool.submit(one, i) for i in range(workers)]
            for i in range(workers - 1):
                go[i].set()
            # The first k-1 pushes are folded before the last one starts.
            deadline = time.perf_counter() + 10
            while cs[0].status().pushes_in_round < workers - 1 and time.perf_counter() < deadline:
                time.sleep(0.001)
            go[-1].set()
            for f in futs:
                f.result()
            overheads.append((max(done_at) - start_of_last[0]) * 1000)
        pool.shutdown()
        for c in cs:
            c.close()
        overheads.sort()
        return statistics.median(overheads), overheads[int(0.99 * (len(overheads) - 1))]
    finally:
        server.close()


def _barrier_proc(address: str, name: str, rounds: int, params: int, value: float, exchange: bool,
                  path: str, overrides: dict, ready, out) -> None:
    """One worker process: push and pull (or exchange), recording (push start, weights held) per round."""
    apply_options(overrides)
    init = {"w": np.zeros(params, np.float32)}
    grad = {"w": np.full(params, value, np.float32)}
    c = client(address, name, path)
    c.join(init)
    ready.wait()
    c.pull(0)
    marks = []
    for v in range(rounds):
        t0 = time.monotonic()  # CLOCK_MONOTONIC: comparable across processes
        if exchange:
            c.exchange(v, grad, reward=value, loss=value)
        else:
            c.push(v, grad, reward=value, loss=value)
            c.pull(v + 1)
        marks.append((t0, time.monotonic()))
    out.put((name, marks))


def barrier_overhead_processes(workers: int = 8, rounds: int = 200, params: int = 9_000,
                               exchange: bool = False, path: str = "tcp") -> tuple[float, float]:
    """Like barrier_overhead, with each worker in its own process (as in a real cluster):
    per round, max(weights held) - max(push start)."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    server = Server(workers=workers, aggregator="l-weighted", optimizer="adam")
    try:
        ready, out = ctx.Event(), ctx.Queue()
        procs = [ctx.Process(target=_barrier_proc, args=(server.address, f"p{i}", rounds, params, i + 1.0,
                                                         exchange, path, OVERRIDES, ready, out))
                 for i in range(workers)]
        for p in procs:
            p.start()
        wait_joined(server, workers, {"w": np.zeros(params, np.float32)})
        ready.set()
        marks = [out.get(timeout=600)[1] for _ in procs]
        for p in procs:
            p.join(30)
        per_round = sorted((max(m[v][1] for m in marks) - max(m[v][0] for m in marks)) * 1000 for v in range(rounds))
        return statistics.median(per_round), per_round[int(0.99 * (len(per_round) - 1))]
    finally:
        server.close()


def run_barrier(rounds: int, passes: int) -> None:
    """Every row `passes` times, the rows interleaved pass after pass: this machine's speed moves
    between runs minutes apart by more than a row's distance to its goal, so each row is the
    median of its passes' medians, beside their range, and every row saw the same phases."""
    print("\n== barrier overhead, 8 workers, 9k parameters, over TCP (the gRPC Session call, the TCP session"
          " port) and over the same-host path (shared memory and the local-session socket; last push starts"
          f" -> all 8 hold the new weights), ms; {rounds} rounds a pass, {passes} passes interleaved:"
          " median of the passes' medians (their range), median of their p99s; steal: the share of the"
          " machine's CPU time the hypervisor took while the row ran (median of its passes)")
    rows = [("8 client threads in one process", barrier_overhead),
            ("8 worker processes", barrier_overhead_processes)]
    got: dict[tuple[str, str, bool], list[tuple[float, float]]] = {}
    steal: dict[tuple[str, str], list[float]] = {}
    for n in range(passes):
        for label, fn in rows:
            for path in PATHS:
                for exchange in (False, True):
                    before = cpu_ticks()
                    got.setdefault((label, path, exchange), []).append(fn(rounds=rounds, exchange=exchange, path=path))
                    steal.setdefault((label, path), []).append(steal_percent(before, cpu_ticks()))
        print(f"  pass {n + 1} of {passes} done", flush=True)
    print(f"  {'':40} {'push + pull':>28} {'exchange':>28}")
    print(f"  {'':40} {'median (range)':>20} {'p99':>7} {'median (range)':>20} {'p99':>7} {'steal':>7}")
    for label, _ in rows:
        for path in PATHS:
            cells = []
            for exchange in (False, True):
                runs = got[(label, path, exchange)]
                meds = [m for m, _ in runs]
                span = f"({min(meds):.2f}-{max(meds):.2f})" if len(meds) > 1 else ""
                cells.append(f"{statistics.median(meds):>7.2f} {span:>12} {statistics.median(p for _, p in runs):>7.2f}")
            print(f"  {label + ', ' + path:40} {cells[0]} {cells[1]} {statistics.median(steal[(label, path)]):>6.1f}%",
                  flush=True)


# ------------------------------------------------------------------ memory
def _memory_proc(address: str, names: list[str], n: int, overrides: dict, joined_q, go, pull_go, out) -> None:
    """One worker process driving len(names) clients from threads: push at once, then pull at once."""
    apply_options(overrides)
    grad = np.ones(n, np.float32)  # one gradient array, pushed by every client of this process
    tensors = {"w": grad}
    cs = [client(address, name) for name in names]
    shared = [bytearray(n * 4), bytearray(n * 4)]
    for c in cs:
        c.join(tensors)
        # Harness only: the clients of this process pull into the same two buffers (the
        # weights are discarded), so 256 clients need 2 x 40 MB per process, not 2 x 40 MB each.
        if not isinstance(getattr(c, "_buffers", None), list):
            raise RuntimeError("ParameterServerClient._buffers (recycled pull buffers) is gone: update the bench")
        c._buffers = list(shared)
    joined_q.put(len(cs))
    go.wait()
    with ThreadPoolExecutor(len(cs)) as ex:
        t0 = time.monotonic()
        list(ex.map(lambda i: cs[i].push(0, tensors, reward=float(i), loss=1.0), range(len(cs))))
        out.put(("pushed", time.monotonic() - t0))
        pull_go.wait()
        t0 = time.monotonic()
        list(ex.map(lambda c: c.pull(1), cs))
        out.put(("pulled", time.monotonic() - t0))
    for c in cs:
        c.close()


def peak_memory(workers: int, size_mb: int = 40, procs: int = 8) -> dict[str, float]:
    """Server memory in one round with `workers` clients: RSS before it (initial weights in), VmHWM
    once every push is acknowledged (the round's close may still be running) and after every pull."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    n = size_mb * MB // 4
    server = Server(workers=workers, aggregator="r-weighted", optimizer="adam")
    try:
        p = min(procs, workers)
        names = [f"m{i}" for i in range(workers)]
        joined_q, out, go, pull_go = ctx.Queue(), ctx.Queue(), ctx.Event(), ctx.Event()
        ps = [ctx.Process(target=_memory_proc, args=(server.address, names[j::p], n, OVERRIDES,
                                                     joined_q, go, pull_go, out)) for j in range(p)]
        for pr in ps:
            pr.start()
        for _ in ps:
            joined_q.get(timeout=300)
        wait_joined(server, workers, {"w": np.zeros(n, np.float32)})
        base = server.rss_mb()
        go.set()
        push_s = max(out.get(timeout=900)[1] for _ in ps)
        after_push = server.peak_rss_mb()
        pull_go.set()
        pull_s = max(out.get(timeout=900)[1] for _ in ps)
        for pr in ps:
            pr.join(60)
        return {"base": base, "push": after_push, "round": server.peak_rss_mb(), "push_s": push_s, "pull_s": pull_s}
    finally:
        server.close()


def run_memory(ks: list[int], procs: int) -> None:
    print("\n== server memory, 40 MB model, one round (r-weighted, Adam), over TCP: all k push at once,"
          " then all k pull at once")
    print(f"  {'k':>4} {'RSS before':>11} {'after pushes':>13} {'VmHWM round':>12} {'vs k=2':>7}"
          f" {'push s':>7} {'pull s':>7}")
    base = None
    for k in ks:
        m = peak_memory(k, procs=procs)
        base = base or m["round"]
        print(f"  {k:>4} {m['base']:>9.0f}MB {m['push']:>11.0f}MB {m['round']:>10.0f}MB {m['round'] / base:>6.2f}x"
              f" {m['push_s']:>7.1f} {m['pull_s']:>7.1f}", flush=True)


# ------------------------------------------------------------------ sweep
#: Candidate flow-control settings, as --option values on top of rlps/channel.py.
_NO_CAP = "grpc.experimental.tcp_max_read_buffer_size=-"
CANDIDATES: list[tuple[str, list[str]]] = [
    ("BDP probing, no read cap (old channel.py)", ["grpc.http2.bdp_probe=1", "grpc.http2.lookahead_bytes=-", _NO_CAP]),
    ("window 64 KiB, no read cap", ["grpc.http2.lookahead_bytes=65536", _NO_CAP]),
    ("window 256 KiB, no read cap", ["grpc.http2.lookahead_bytes=262144", _NO_CAP]),
    ("window 1 MiB, no read cap", ["grpc.http2.lookahead_bytes=1048576", _NO_CAP]),
    ("window 4 MiB, no read cap", ["grpc.http2.lookahead_bytes=4194304", _NO_CAP]),
    ("window 64 KiB, read cap 64 KiB", ["grpc.http2.lookahead_bytes=65536",
                                        "grpc.experimental.tcp_max_read_buffer_size=65536"]),
    ("window 64 KiB, read cap 256 KiB", ["grpc.http2.lookahead_bytes=65536"]),
    ("window 64 KiB, read cap 1 MiB", ["grpc.http2.lookahead_bytes=65536",
                                       "grpc.experimental.tcp_max_read_buffer_size=1048576"]),
    ("server 4 MiB, client 4 MiB, cap 256 KiB", ["server:grpc.http2.lookahead_bytes=4194304"]),
    ("channel.py: server 64 KiB, client 4 MiB", []),
]


def run_sweep(reps: int, procs: int, ks: list[int], base: list[str]) -> None:
    """Each candidate: server VmHWM per k (one round), the push phase alone at the largest k,
    and 40 MB TCP throughput next to raw TCP. Windows without a side prefix apply to both sides."""
    print("\n== flow-control candidates (no BDP probing unless said): server VmHWM in one round"
          " (40 MB model), 40 MB TCP throughput (GB/s)")
    print(f"  {'setting':42} " + " ".join(f"{'k=' + str(k):>7}" for k in ks) + f" {'pushes':>7}"
          + f" {'raw TCP':>8} {'push':>6} {'pull':>6}")
    for label, opts in CANDIDATES:
        set_overrides(base + opts)
        mem = [peak_memory(k, procs=procs) for k in ks]
        raw = raw_tcp_gbps(40 * MB, reps)
        push, pull = throughput(40, reps)
        print(f"  {label:42} " + " ".join(f"{m['round']:>5.0f}MB" for m in mem) + f" {mem[-1]['push']:>5.0f}MB"
              + f" {raw:>8.2f} {push:>6.2f} {pull:>6.2f}", flush=True)
    set_overrides(base)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", default="throughput,memory,barrier",
                    help="comma-separated parts: throughput, memory, barrier, sweep")
    ap.add_argument("--sizes", default="40,400", help="model sizes in MB (throughput)")
    ap.add_argument("--reps", type=int, default=3, help="timed pushes and pulls per figure (throughput)")
    ap.add_argument("--k", default="2,8,32,64,256", help="worker counts (memory; sweep uses 2,32,256)")
    ap.add_argument("--procs", type=int, default=8, help="worker processes that drive the clients (memory)")
    ap.add_argument("--quick", action="store_true", help="fewer barrier rounds and one pass (a smoke run)")
    ap.add_argument("--passes", type=int, default=3, help="interleaved passes over the barrier rows (barrier)")
    ap.add_argument("--option", action="append", default=[], metavar="[server:|client:]KEY=VALUE",
                    help="override a gRPC option of rlps/channel.py (no prefix: both sides; VALUE '-': drop it,"
                         " i.e. gRPC's default)")
    a = ap.parse_args()
    parts = set(a.only.split(","))
    unknown = parts - {"throughput", "memory", "barrier", "sweep"}
    if unknown:
        ap.error(f"unknown part(s): {', '.join(sorted(unknown))}")
    set_overrides(a.option)
    print("gRPC options (server):", {k: v for k, v in channel.SERVER_OPTIONS if "http2" in k or "tcp" in k})
    print("gRPC options (client):", {k: v for k, v in channel.CLIENT_OPTIONS if "http2" in k or "tcp" in k
                                     or "subchannel" in k}, flush=True)
    ks = [int(k) for k in a.k.split(",")]
    if "throughput" in parts:
        run_throughput([int(s) for s in a.sizes.split(",")], a.reps)
    if "barrier" in parts:
        run_barrier(30 if a.quick else 200, 1 if a.quick else a.passes)
    if "memory" in parts:
        run_memory(ks, a.procs)
    if "sweep" in parts:
        run_sweep(a.reps, a.procs, [2, 32, 256] if a.k == ap.get_default("k") else ks, a.option)


if __name__ == "__main__":
    main()
