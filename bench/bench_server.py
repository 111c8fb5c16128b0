"""Parameter-server benchmarks, measured side by side in one run.

    .venv/bin/python bench/bench_server.py [--sizes 4,40,400] [--quick]

1. Push and pull payload throughput for 4, 40 and 400 MB models, next to raw
   loopback TCP moving the same bytes (the ceiling on this machine).
2. Barrier overhead for the paper's small network (~9k parameters) with 8
   workers: from the moment the last worker starts its push until every
   worker holds the new weights.
3. The server's peak memory (VmHWM) for 2, 8 and 32 workers pushing a 40 MB
   model in one round.

The server always runs in its own process (`rlps server`), as in production,
so client and server do not share a GIL.
"""

from __future__ import annotations

import argparse
import socket
import statistics
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from rlps import ParameterServerClient

MB = 1_000_000


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    def __init__(self, workers: int, aggregator: str = "sum", optimizer: str = "sgd", barrier_timeout: float = 600):
        self.port = free_port()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "rlps.cli", "server", "--host", "127.0.0.1", "--port", str(self.port),
             "--metrics-port", "0", "--workers", str(workers), "--aggregator", aggregator,
             "--optimizer", optimizer, "--barrier-timeout", str(barrier_timeout)],
            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        self.proc.stdout.readline()  # "rlps server listening on ..."
        self.address = f"127.0.0.1:{self.port}"

    def peak_rss_mb(self) -> float:
        for line in open(f"/proc/{self.proc.pid}/status"):
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
        return float("nan")

    def close(self) -> None:
        self.proc.terminate()
        self.proc.wait(30)


def joined(server: Server, prefix: str, k: int, init: dict) -> list[ParameterServerClient]:
    """k joined clients; the first proposes the initial weights."""
    cs = [ParameterServerClient(server.address, name=f"{prefix}{i}") for i in range(k)]
    for c in cs:
        c.join(init)
    cs[0].propose_initial(init)
    return cs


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
        for _ in range(reps):
            got = 0
            while got < nbytes:
                got += conn.recv_into(view[got:], min(4 << 20, nbytes - got))
            conn.sendall(b"k")
        conn.close()

    t = threading.Thread(target=receiver)
    t.start()
    c = socket.create_connection(srv.getsockname())
    for _ in range(reps):
        t0 = time.perf_counter()
        c.sendall(payload)
        c.recv(1)
        times.append(time.perf_counter() - t0)
    c.close()
    t.join()
    srv.close()
    return nbytes / statistics.median(times) / 1e9


def throughput(size_mb: int, reps: int) -> tuple[float, float]:
    """(push GB/s, pull GB/s) for one model of size_mb, median of reps."""
    n = size_mb * MB // 4
    init = {"w": np.zeros(n, np.float32)}
    grad = {"w": np.ones(n, np.float32)}
    # workers = reps + 1: the round never closes, so each push is payload + fold, not an optimizer step.
    server = Server(workers=reps + 1)
    try:
        first = ParameterServerClient(server.address, name="p0")
        first.join(init)
        first.propose_initial(init)
        pull_t, push_t = [], []
        for i in range(reps):
            c = ParameterServerClient(server.address, name=f"p{i}") if i else first
            if i:
                c.join(init)
            t0 = time.perf_counter()
            c.pull(0)
            pull_t.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            c.push(0, grad, reward=0.0, loss=1.0)
            push_t.append(time.perf_counter() - t0)
        nbytes = n * 4
        return nbytes / statistics.median(push_t) / 1e9, nbytes / statistics.median(pull_t) / 1e9
    finally:
        server.close()


def barrier_overhead(workers: int = 8, rounds: int = 200, params: int = 9_000) -> tuple[float, float]:
    """(median, p99) ms from the last worker's push start until all workers hold the next version."""
    init = {"w": np.zeros(params, np.float32)}
    server = Server(workers=workers, aggregator="l-weighted", optimizer="adam")
    try:
        cs = joined(server, "b", workers, init)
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
        overheads.sort()
        return statistics.median(overheads), overheads[int(0.99 * (len(overheads) - 1))]
    finally:
        server.close()


def _barrier_proc(address: str, name: str, rounds: int, params: int, value: float, ready, out) -> None:
    """One worker process: push, pull the next version, record (push start, pull done) per round."""
    init = {"w": np.zeros(params, np.float32)}
    grad = {"w": np.full(params, value, np.float32)}
    c = ParameterServerClient(address, name=name)
    c.join(init)
    ready.wait()
    c.pull(0)
    marks = []
    for v in range(rounds):
        t0 = time.monotonic()  # CLOCK_MONOTONIC: comparable across processes
        c.push(v, grad, reward=value, loss=value)
        c.pull(v + 1)
        marks.append((t0, time.monotonic()))
    out.put((name, marks))


def barrier_overhead_processes(workers: int = 8, rounds: int = 200, params: int = 9_000) -> tuple[float, float]:
    """Like barrier_overhead, with each worker in its own process (as in a real cluster):
    per round, max(pull done) - max(push start)."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    server = Server(workers=workers, aggregator="l-weighted", optimizer="adam")
    try:
        ready, out = ctx.Event(), ctx.Queue()
        procs = [ctx.Process(target=_barrier_proc, args=(server.address, f"p{i}", rounds, params, i + 1.0, ready, out))
                 for i in range(workers)]
        for p in procs:
            p.start()
        init = {"w": np.zeros(params, np.float32)}
        boot = ParameterServerClient(server.address, name="boot")
        deadline = time.monotonic() + 120
        while len(boot.status().workers) < workers and time.monotonic() < deadline:
            time.sleep(0.05)  # harness only: wait for the processes to start
        boot.join(init)
        boot.propose_initial(init)
        boot.leave()
        ready.set()
        marks = [out.get(timeout=600)[1] for _ in procs]
        for p in procs:
            p.join(30)
        per_round = sorted((max(m[v][1] for m in marks) - max(m[v][0] for m in marks)) * 1000 for v in range(rounds))
        return statistics.median(per_round), per_round[int(0.99 * (len(per_round) - 1))]
    finally:
        server.close()


def peak_memory(workers: int, size_mb: int = 40) -> float:
    n = size_mb * MB // 4
    init = {"w": np.zeros(n, np.float32)}
    grad = {"w": np.ones(n, np.float32)}
    server = Server(workers=workers, aggregator="r-weighted", optimizer="adam")
    try:
        cs = joined(server, "m", workers, init)
        with ThreadPoolExecutor(workers) as ex:
            list(ex.map(lambda i: (cs[i].push(0, grad, reward=float(i), loss=1.0), cs[i].pull(1)), range(workers)))
        return server.peak_rss_mb()
    finally:
        server.close()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="4,40,400", help="model sizes in MB")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="fewer rounds (a smoke run)")
    a = ap.parse_args()
    print("== payload throughput (GB/s, median of", a.reps, "runs; server in its own process)")
    print(f"{'model':>8} {'raw TCP':>9} {'push':>7} {'pull':>7} {'push/TCP':>9} {'pull/TCP':>9}")
    for size in [int(s) for s in a.sizes.split(",")]:
        tcp = raw_tcp_gbps(size * MB, a.reps)
        push, pull = throughput(size, a.reps)
        print(f"{size:>6}MB {tcp:>9.2f} {push:>7.2f} {pull:>7.2f} {push / tcp:>8.0%} {pull / tcp:>8.0%}", flush=True)
    med, p99 = barrier_overhead(rounds=30 if a.quick else 200)
    print(f"\n== barrier overhead, 8 workers, 9k parameters (last push starts -> all 8 hold the new weights)")
    print(f"  8 client threads in one process: median {med:.2f} ms, p99 {p99:.2f} ms")
    med, p99 = barrier_overhead_processes(rounds=30 if a.quick else 200)
    print(f"  8 worker processes:               median {med:.2f} ms, p99 {p99:.2f} ms")
    print("\n== server peak memory (VmHWM), 40 MB model, one round")
    base = None
    for k in (2, 8, 32):
        mb = peak_memory(k)
        base = base or mb
        print(f"  {k:>2} workers: {mb:7.0f} MB  ({mb / base:.2f}x of 2 workers; model = 40 MB)", flush=True)


if __name__ == "__main__":
    main()
