"""Round benchmark (issue 8): one synchronous round of k workers, rlps next to Ray and gloo.

    .venv/bin/python bench/bench_round.py                  # full grid + large k, ~22 min
    .venv/bin/python bench/bench_round.py --quick          # 9k and 750k, k = 2 and 4, ~2 min (+ large k)
    .venv/bin/python bench/bench_round.py --sizes 9k,10M --workers 2,8 --rounds 20 \
        --systems rlps,ray --out /tmp/round.jsonl
    .venv/bin/python bench/bench_round.py --only-large-k --systems rlps   # k = 256 only, rlps: ~1 min
    .venv/bin/python bench/bench_round.py --no-large-k ...                # the grid only

Run it on an otherwise idle machine: every system shares the same cores (this
machine has 2), so anything else running shows up in the numbers. The load
average is printed at the start and with every table.

What one round is, for every system (no compute anywhere: the gradients are
precomputed, float32, P parameters, k workers):

* **rlps** (one row per client variant): ``rlps server --aggregator sum
  --optimizer sgd --workers k`` in its own process (as in production) and k
  worker *processes* (multiprocessing, spawn), each with the public
  ``rlps.ParameterServerClient``. A worker joins, pulls version 0, then per round
  pushes its gradient for version v and receives the weights of v + 1: with
  ``client.exchange(v, grad, ...)`` when the client has it, else ``push`` then
  ``pull(v + 1)``. When the client's constructor accepts ``shm`` (same-host shared
  memory), two variants are measured, "tcp" (``shm=False``) and "shm"
  (``shm=True``), and when it accepts ``local_session`` a third, "shm-grpc"
  (``shm=True, local_session=False``: the session on the gRPC stream instead of
  the server's local socket), and when it accepts ``tcp_session`` a fourth,
  "tcp-grpc" (``shm=False, tcp_session=False``: over TCP on the gRPC stream
  instead of the server's TCP session port, which "tcp" then uses); with an
  older client, one variant "default". ``--session
  on|off`` passes ``session=`` too when the constructor accepts it (default:
  the client's own default), ``--client-kwargs JSON`` any other keyword. A
  client that accepts them gets ``recycle=True`` and ``zero_copy=True`` unless
  ``--client-kwargs`` says otherwise (the PPO worker's settings: pulls reuse two
  buffers, same-host weights are views of the server's slot). Shared-memory segments that rlps processes leave in
  /dev/shm after they exit are removed and counted (a note says so). The
  9k/45k/750k sizes use the layout of the worker's small/medium/large
  actor-critic on LunarLander-v3 continuous (13, 21 and 29 tensors); 10M and
  100M are one tensor "w".
* **ray**: the synchronous parameter server of Ray's parameter-server example
  on a local ``ray.init(num_cpus=k + 2)``: a ParameterServer actor holding the
  weights as NumPy float32 arrays whose ``apply_gradients(*grads)`` sums and
  takes an SGD step, k DataWorker actors whose ``compute_gradients(weights)``
  returns the precomputed gradient; per round
  ``grads = [w.compute_gradients.remote(current) for w in workers];
  current = ps.apply_gradients.remote(*grads)`` and ``ray.get(current)``.
  Ray moves the arrays through its shared-memory object store.
* **gloo**: ``torch.distributed`` all-reduce (backend gloo, file:// rendezvous)
  of one P-float32 tensor across k processes, per round one ``all_reduce``.
  This is communication only (each rank would then step its own optimizer).
* **tcp** (the byte bound): loopback TCP moving the bytes of one round one way,
  2·k·P·4 bytes (2k messages of P·4 bytes: k pushes and k pulls, sendall from
  one thread into recv_into of a preallocated buffer in another). Its time is
  the byte bound of a round; the one-way rate (GB/s) is reported with it, and a
  round trip (send P·4 bytes, receive P·4 bytes back).

Per-round duration (the same definition for every system): with done_i[v] the
time (CLOCK_MONOTONIC, comparable across processes) at which worker i holds the
result of round v, the duration of round v is max_i done_i[v] − max_i done_i[v−1],
release to release as seen by the slowest worker. For Ray there is one observer,
the driver (done[v] = when ``ray.get`` of round v's weights returns). The first
``warm-up`` rounds are not counted; the median and p90 (linear interpolation)
of the following rounds are reported, in ms.

Memory: a cell whose estimated peak (calibrated on this machine, see
``estimate_bytes``) exceeds the budget (default 85 % of MemAvailable at that
moment, less 1 GB; ``--mem-budget-gb``) is skipped and printed as "—". The
measured peak (drop of MemAvailable during the cell) is in the JSON.

Large k (after the grid; ``--large-k K``, default 256, ``--no-large-k`` or
``--large-k 0`` skips it, ``--only-large-k`` runs nothing else): K workers on
one small model (``--large-k-size``, default 9k = 9,669 float32 parameters),
3 warm-up and 20 measured rounds (``--large-k-warmup``, ``--large-k-rounds``),
the same round definition as above, only the rlps and ray systems:

* **rlps tcp / rlps shm**: ``rlps server --aggregator sum --optimizer sgd
  --workers K --barrier-timeout 600`` in its own process; K clients
  ``rlps.ParameterServerClient(session=True, shm=False|True, recycle=True,
  zero_copy=True)`` (plus ``--client-kwargs``), each in its own thread, spread over
  ``--large-k-procs`` worker processes (default 8, i.e. 8 × 32 threads). Per
  round each does ``w = client.exchange(v, grad, reward=1.0, loss=1.0, ...)``.
  Before the start signal every client has joined and pulled version 0 (which
  opens its session); the first exchange of every worker (its first push, and
  for shm the first mapping of its segment by the server) is in warm-up round
  0. Each client has its own TCP connection, as K separate workers would:
  without ``grpc.use_local_subchannel_pool`` gRPC core makes the channels of a
  process with equal target and arguments share one subchannel (one
  connection), so the harness adds that channel argument in its own worker
  processes (``--large-k-shared-connections`` keeps the sharing). The
  server's established connections are counted and recorded.
  Why 8 processes × 32 threads: K processes would not fit (each ~90 MB and a
  Python start-up; on 2 cores 256 runnable processes bury the server in
  scheduling), and one process cannot drive K clients (each exchange costs
  the sync gRPC client ~1-1.5 ms of CPU in three threads: the caller, the
  request-iterator consumer and the channel's spin thread, all under one
  GIL). Measured at K = 256 on this (loaded) machine, the clients' CPU per
  round was lowest around 8 processes (2/4/8/16/32 processes: 425/362/317/
  368/398 ms) and the round time with it. Even so the clients need more CPU
  per round than the server (the table prints both), and on 2 cores the two
  share the CPUs: the round time is an upper bound of what the server alone
  needs, and "server CPU/round" (utime + stime of the server process over the
  measured rounds, sampled every 10 ms from /proc) is the server's own cost,
  "busy" that CPU over the wall time of those rounds. Also printed: the
  server's peak RSS (VmHWM from /proc/<pid>/status), the set-up time (spawn,
  K joins, first pulls) and, in the JSON, the worker processes' CPU and RSS.
  RLIMIT_NOFILE is raised towards 4K + 4096 (soft up to hard) for all
  children. ``--large-k-profile DIR`` records the server with py-spy (raw
  format) during each rlps cell.
* **ray**: the same Ray parameter-server example with K DataWorker actors on
  ``ray.init(num_cpus=K + 2)``: one Python process per actor (~43 MB each as
  measured: 2.3 GB at K = 32, 5.0 GB at K = 96, 13.3 GB at 256), started at
  Ray's startup concurrency (the cores: 2 here), 220-260 s for 256 actors on this
  machine. If the actors are not all up within ``--large-k-ray-startup``
  seconds (default 400), or the memory estimate exceeds the budget, the cell is
  skipped and printed as "—" with the reason. The raylet's repeated
  "worker processes have been started" warnings are counted, not printed.

Output: one table per P (printed when its last k is done), and JSON lines, one
record per (system, variant, P, k) with median_ms, p90_ms, rounds and the TCP
figures, written to ``--out`` (default bench/results/round.jsonl, overwritten
at the start, appended to as cells finish); the large-k records carry
``"section": "large_k"`` and the server/worker CPU, RSS and connection figures.
"""

from __future__ import annotations

import argparse
import inspect
import json
import math
import multiprocessing as mp
import os
import queue
import re
import shlex
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rlps.server import listening_port

# Keep this module's top level light: spawned workers import it again.

SIZES = {"9k": 9_669, "45k": 44_609, "750k": 748_277, "10M": 10_000_000, "100M": 100_000_000}
PAPER_NETS = {9_669: (64, 64), 44_609: (84,) * 4, 748_277: (272,) * 6}  # worker/nets.py NET_SIZES
OBS, ACT = 8, 2  # LunarLander-v3 continuous, where the paper's counts hold
GB = 1e9
LR = 1e-3
SYSTEMS = ("tcp", "rlps", "ray", "gloo")
ROOT = Path(__file__).resolve().parent.parent


# ----------------------------------------------------------------------------- helpers
def layout(p: int) -> list[tuple[str, tuple[int, ...]]]:
    """Tensor names and shapes of a P-parameter model."""
    if p not in PAPER_NETS:
        return [("w", (p,))]
    out = []
    for head, n_out in (("actor", ACT), ("critic", 1)):
        sizes = [OBS, *PAPER_NETS[p], n_out]
        for j, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
            out += [(f"{head}.{2 * j}.weight", (b, a)), (f"{head}.{2 * j}.bias", (b,))]
    out.append(("log_std", (ACT,)))
    assert sum(math.prod(s) for _, s in out) == p, p
    return out


def tensors(p: int, value: float) -> dict[str, np.ndarray]:
    if value == 0.0:
        return {n: np.zeros(s, np.float32) for n, s in layout(p)}
    return {n: np.full(s, value, np.float32) for n, s in layout(p)}


def size_name(p: int) -> str:
    for k, v in SIZES.items():
        if v == p:
            return k
    return f"{p:,}"


def parse_size(s: str) -> int:
    s = s.strip()
    return SIZES[s] if s in SIZES else int(s.replace("_", ""))


def mem_available() -> int:
    with open("/proc/meminfo") as f:
        for line in f:
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    return 0


def shm_free() -> int:
    try:
        return shutil.disk_usage("/dev/shm").free
    except OSError:
        return 0


def peak_rss_bytes(pid: int | str = "self") -> int:
    """VmHWM of a process (getrusage's ru_maxrss survives exec, so a spawned child would report its parent's)."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


def loadavg() -> str:
    try:
        return " ".join(open("/proc/loadavg").read().split()[:3])
    except OSError:
        return "?"


class MemWatch:
    """Samples MemAvailable in a thread; .peak is the largest drop since start."""

    def __init__(self, every: float = 0.05):
        self.base = mem_available()
        self.low = self.base
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, args=(every,), daemon=True)
        self._t.start()

    def _run(self, every: float) -> None:
        while not self._stop.wait(every):
            self.low = min(self.low, mem_available())

    def stop(self) -> float:
        self._stop.set()
        self._t.join(2)
        self.low = min(self.low, mem_available())
        return max(0, self.base - self.low) / GB


SHM_DIR = os.environ.get("RLPS_SHM_DIR", "/dev/shm")
SHM_LEFT: list[int] = []  # segments removed after each rlps cell that left some


def remove_shm_left_by(pids: set[int]) -> list[str]:
    """Unlink rlps shared-memory segments (rlps-<kind>-<host>-<pid>-<hex>) whose owner is one of
    our processes and has exited; returns their names (a clean shutdown leaves none)."""
    left = []
    try:
        names = os.listdir(SHM_DIR)
    except OSError:
        return left
    for name in names:
        m = re.match(r"^rlps-[a-z]+-.+-(\d+)-[0-9a-f]+$", name)
        if not m or int(m.group(1)) not in pids or os.path.exists(f"/proc/{m.group(1)}"):
            continue
        try:
            os.unlink(os.path.join(SHM_DIR, name))
            left.append(name)
        except OSError:
            pass
    return left


def stop_processes(procs) -> None:
    """Terminate (then kill) the given multiprocessing children, by their handles."""
    for p in procs:
        if p.is_alive():
            p.terminate()
    for p in procs:
        p.join(5)
        if p.is_alive():
            p.kill()
            p.join(5)


def round_durations(done: list[list[float]], warm: int) -> list[float]:
    """Release to release as seen by the slowest worker, rounds warm.. (ms)."""
    n = min(len(d) for d in done)
    last = [max(d[v] for d in done) for v in range(n)]
    return [(last[v] - last[v - 1]) * 1000 for v in range(max(warm, 1), n)]


def summarize(cell: "Cell", ms: list[float]) -> None:
    cell.median_ms, cell.p90_ms = float(np.median(ms)), float(np.percentile(ms, 90))
    cell.extra["durations_ms"] = [round(x, 3) for x in ms]


@dataclass
class Cell:
    system: str
    variant: str
    p: int
    k: int
    status: str = "ok"  # ok | skipped | error
    median_ms: float = float("nan")
    p90_ms: float = float("nan")
    rounds: int = 0
    warmup: int = 0
    extra: dict = field(default_factory=dict)

    @property
    def label(self) -> str:
        return self.system if self.variant in ("", "default") else f"{self.system} {self.variant}"


# ----------------------------------------------------------------------------- memory
def estimate_bytes(system: str, variant: str, p: int, k: int) -> float:
    """Peak memory of one cell (B = P·4 bytes), calibrated on this machine (VmHWM at 10M).

    rlps: the server peaks at ~10 B over ~0.35 GB at 100M (float64 sums and
    conversions, a staging buffer, the published snapshot; gRPC buffers weigh more
    at 10M), a worker at ~2.8 B over ~60 MB (its gradient, the weights it
    receives, chunks in flight); both rounded up here (measured drops of
    MemAvailable at 100M: tcp 4.9/6.8 GB, shm 3.5/5.6 GB for k = 2/4). ray: k
    gradients in the workers' heaps, up to two rounds of objects in the store,
    the PS's weights and sum, ~150 MB per Ray process. gloo: per rank torch
    (~0.3 GB) and ~3 B.
    """
    b = 4.0 * p
    if system == "rlps":
        return 0.6 * GB + 11 * b + k * (0.1 * GB + 3 * b)
    if system == "ray":
        return (3 * k + 6) * b + (k + 3) * 0.15 * GB + 0.5 * GB
    if system == "gloo":
        return k * (3 * b + 0.3 * GB)
    return 2 * b


# ----------------------------------------------------------------------------- tcp
def tcp_bound(p: int, k: int, min_seconds: float = 0.3, max_reps: int = 200) -> dict:
    """One round's bytes one way (2k messages of P·4 bytes) and a P·4-byte round trip, loopback."""
    nbytes = 4 * p
    count = 2 * k
    payload = np.ones(nbytes, np.uint8)
    pview = memoryview(payload).cast("B")
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    srv.settimeout(30)
    errors: list[BaseException] = []

    def recv_exact(conn, view, n):
        got = 0
        while got < n:
            r = conn.recv_into(view[got:], min(4 << 20, n - got))
            if r == 0:
                raise ConnectionError("peer closed")
            got += r

    def receiver():
        try:
            conn, _ = srv.accept()
            conn.settimeout(120)
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            buf = np.empty(nbytes, np.uint8)
            view = memoryview(buf).cast("B")
            while True:
                op = conn.recv(1)
                if not op or op == b"q":
                    break
                if op == b"o":  # one way: count messages, then an ack
                    for _ in range(count):
                        recv_exact(conn, view, nbytes)
                    conn.sendall(b"k")
                elif op == b"r":  # round trip: one message in, the same bytes back
                    recv_exact(conn, view, nbytes)
                    conn.sendall(view)
            conn.close()
        except BaseException as e:  # noqa: BLE001 - reported by the caller
            errors.append(e)

    t = threading.Thread(target=receiver, daemon=True)
    t.start()
    c = socket.create_connection(srv.getsockname(), timeout=120)
    c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # as gRPC does; else delayed ACKs add 40 ms
    back = np.empty(nbytes, np.uint8)
    bview = memoryview(back).cast("B")
    try:
        def measure(op: bytes) -> list[float]:
            times: list[float] = []
            t_end = time.perf_counter() + min_seconds
            while len(times) < 3 or (time.perf_counter() < t_end and len(times) < max_reps):
                t0 = time.perf_counter()
                c.sendall(op)
                if op == b"o":
                    for _ in range(count):
                        c.sendall(pview)
                    c.recv(1)
                else:
                    c.sendall(pview)
                    recv_exact(c, bview, nbytes)
                times.append(time.perf_counter() - t0)
            return times

        measure(b"o")  # warm the connection
        one = float(np.median(measure(b"o")))
        rt = float(np.median(measure(b"r")))
        c.sendall(b"q")
    finally:
        c.close()
        t.join(10)
        srv.close()
    if errors:
        raise errors[0]
    return {"byte_bound_ms": one * 1000, "tcp_oneway_gbps": count * nbytes / one / GB,
            "tcp_roundtrip_ms": rt * 1000, "round_bytes": count * nbytes}


# ----------------------------------------------------------------------------- rlps
class Server:
    """`rlps server` in its own process; ready once it prints its first line (bounded wait)."""

    def __init__(self, workers: int, aggregator: str = "sum", optimizer: str = "sgd",
                 barrier_timeout: float = 3600, ready_timeout: float = 60):
        # Port 0: the server binds any free port and prints it in its first line ("rlps server
        # listening on 127.0.0.1:PORT"); a port picked here and closed before the server binds could be taken.
        self._err = tempfile.TemporaryFile(mode="w+")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "rlps.cli", "server", "--host", "127.0.0.1", "--port", "0",
             "--metrics-port", "0", "--workers", str(workers), "--aggregator", aggregator,
             "--optimizer", optimizer, "--lr", str(LR), "--barrier-timeout", str(barrier_timeout)],
            stdout=subprocess.PIPE, stderr=self._err, text=True)
        ready = threading.Event()
        first: list[str] = []

        def drain():  # first line = ready; keep reading so that a full pipe never blocks the server
            for i, line in enumerate(self.proc.stdout):
                if i == 0:
                    first.append(line)
                    ready.set()
            ready.set()

        threading.Thread(target=drain, daemon=True).start()
        port = listening_port(first[0]) if ready.wait(ready_timeout) and first else None
        if port is None or self.proc.poll() is not None:
            err = self.stderr_tail()
            self.close()
            raise RuntimeError(f"rlps server did not start: {first[:1]} {err}")
        self.port = port
        self.address = f"127.0.0.1:{self.port}"

    def stderr_tail(self, n: int = 2000) -> str:
        try:
            self._err.seek(0)
            return self._err.read()[-n:]
        except (OSError, ValueError):
            return ""

    def peak_rss(self) -> int:
        return peak_rss_bytes(self.proc.pid)

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self._err.close()


def client_variants(session: str, extra: dict) -> list[tuple[str, dict]]:
    from rlps import ParameterServerClient

    params = inspect.signature(ParameterServerClient.__init__).parameters
    base = {**{k: True for k in ("recycle", "zero_copy") if k in params}, **extra}
    if session != "default" and "session" in params:
        base["session"] = session == "on"
    if "shm" in params:
        out = [("tcp", {**base, "shm": False}), ("shm", {**base, "shm": True})]
        if "local_session" in params:  # shm with the session on the gRPC stream instead of the local socket
            out.append(("shm-grpc", {**base, "shm": True, "local_session": False}))
        if "tcp_session" in params:  # tcp with the session on the gRPC stream instead of the TCP session port
            out.insert(1, ("tcp-grpc", {**base, "shm": False, "tcp_session": False}))
        # The README's custom worker: the client as it comes (no options), and its loop, which
        # holds the last weights while it exchanges for the next (--variants readme,shm,readme-again).
        out += [("readme", {**extra, "hold_last": True}), ("readme-again", {**extra, "hold_last": True})]
        return out
    return [("default", base)]


def _rlps_worker(address: str, i: int, p: int, total: int, kwargs: dict, out, go, wait_s: float) -> None:
    try:
        from rlps import ParameterServerClient

        grad = tensors(p, 1e-4 * (i + 1))
        kwargs = dict(kwargs)
        hold = kwargs.pop("hold_last", False)
        c = ParameterServerClient(address, name=f"bench-{i}", **kwargs)
        exchange = getattr(c, "exchange", None)
        init = tensors(p, 0.0)
        info = c.join(init)
        if i == 0 and info.needs_initial_weights:
            c.propose_initial(init)
        del init
        v = c.pull(0).version
        out.put(("ready", i, exchange is not None))
        if not go.wait(wait_s):
            raise TimeoutError("no start signal")
        start, done = [], []
        for _ in range(total):
            t0 = time.monotonic()
            if exchange is not None:
                w = exchange(v, grad, reward=1.0, loss=1.0, num_samples=1, kind="gradient", env_steps=0)
            else:
                c.push(v, grad, reward=1.0, loss=1.0, num_samples=1)
                w = c.pull(v + 1)
            t1 = time.monotonic()
            if w.version != v + 1:
                raise RuntimeError(f"worker {i}: pushed for {v}, got version {w.version}")
            v = w.version
            if not hold:
                w = None  # noqa: F841 - hold only one copy of the weights
            start.append(t0)
            done.append(t1)
        out.put(("done", i, start, done, peak_rss_bytes()))
        try:
            c.leave()
        finally:
            c.close()
    except BaseException:  # noqa: BLE001 - reported to the harness
        out.put(("error", i, traceback.format_exc()))


def collect(out, procs, want: str, n: int, deadline: float) -> list[tuple]:
    """n messages of kind `want` from out before the deadline; an error message or a dead child fails."""
    got = []
    while len(got) < n:
        left = deadline - time.monotonic()
        if left <= 0:
            raise TimeoutError(f"waited too long for {want} ({len(got)}/{n})")
        try:
            msg = out.get(timeout=min(left, 1.0))
        except queue.Empty:
            dead = [q for q in procs if q.exitcode not in (None, 0)]
            if dead:
                raise RuntimeError(f"a child exited with code {dead[0].exitcode}") from None
            continue
        if msg[0] == "error":
            raise RuntimeError(f"worker {msg[1]} failed:\n{msg[2]}")
        if msg[0] == want:
            got.append(msg)
    return got


def run_rlps(cell: Cell, kwargs: dict, timeout: float) -> None:
    ctx = mp.get_context("spawn")
    server = Server(cell.k)
    procs = []
    try:
        out, go = ctx.Queue(), ctx.Event()
        total = cell.warmup + cell.rounds
        procs = [ctx.Process(target=_rlps_worker, args=(server.address, i, cell.p, total, kwargs, out, go, timeout),
                             daemon=True) for i in range(cell.k)]
        for q in procs:
            q.start()
        deadline = time.monotonic() + timeout
        ready = collect(out, procs, "ready", cell.k, deadline)
        go.set()
        done = collect(out, procs, "done", cell.k, deadline)
        for q in procs:
            q.join(max(1.0, min(30.0, deadline - time.monotonic())))
        summarize(cell, round_durations([m[3] for m in done], cell.warmup))
        cell.extra.update(client_kwargs=kwargs, uses_exchange=all(m[2] for m in ready),
                          server_peak_rss_gb=server.peak_rss() / GB,
                          worker_peak_rss_gb=max(m[4] for m in done) / GB)
    except BaseException as e:
        tail = server.stderr_tail(1500)
        raise RuntimeError(f"{e}\n-- server stderr (tail):\n{tail}" if tail else str(e)) from e
    finally:
        stop_processes(procs)
        server.close()
        left = remove_shm_left_by({server.proc.pid, *(q.pid for q in procs if q.pid)})
        if left:
            cell.extra["shm_segments_left"] = len(left)
            if not SHM_LEFT:
                print(f"  note: {len(left)} shared-memory segment(s) left in {SHM_DIR} after the rlps processes "
                      f"exited ({', '.join(left[:3])}{', ...' if len(left) > 3 else ''}); removed (further "
                      "ones are only counted)", flush=True)
            SHM_LEFT.append(len(left))


# ----------------------------------------------------------------------------- ray
def run_ray(cell: Cell, timeout: float, startup_timeout: float | None = None) -> None:
    import logging

    import ray

    p, k = cell.p, cell.k
    b = 4 * p
    # With many actors the raylet warns, again and again, that it starts more worker processes than
    # its startup concurrency (the cores); the driver prints those from a thread: count them instead.
    import ray._private.worker as ray_worker

    printer = getattr(ray_worker, "print_to_stdstream", None)
    hushed = [0]

    def quiet(data, *args, **kwargs):
        lines = [ln for ln in data.get("lines", []) if "worker processes have been started" not in str(ln)]
        hushed[0] += len(data.get("lines", [])) - len(lines)
        if lines:
            printer({**data, "lines": lines}, *args, **kwargs)

    store = int(max(1 * GB, min(0.6 * shm_free(), (2 * k + 4) * b + 0.5 * GB)))
    ray.init(num_cpus=k + 2, include_dashboard=False, log_to_driver=False, logging_level=logging.WARNING,
             object_store_memory=store)
    if printer is not None:  # looked up at each call: patching after init is in time
        ray_worker.print_to_stdstream = quiet
    try:
        spec = layout(p)

        @ray.remote
        class ParameterServer:
            def __init__(self, spec, lr):
                self.weights = {n: np.zeros(s, np.float32) for n, s in spec}
                self.lr = np.float32(lr)

            def apply_gradients(self, *gradients):
                for n, w in self.weights.items():
                    acc = gradients[0][n].copy()
                    for g in gradients[1:]:
                        acc += g[n]
                    acc *= self.lr
                    w -= acc
                return self.weights

            def get_weights(self):
                return self.weights

        @ray.remote
        class DataWorker:
            def __init__(self, spec, value):
                self.gradient = {n: np.full(s, value, np.float32) for n, s in spec}

            def compute_gradients(self, weights):
                return self.gradient

        ps = ParameterServer.remote(spec, LR)
        workers = [DataWorker.remote(spec, 1e-4 * (i + 1)) for i in range(k)]
        deadline = time.monotonic() + timeout
        current = ps.get_weights.remote()
        t_start = time.monotonic()
        try:
            ray.get([current, *[w.__ray_ready__.remote() for w in workers]],
                    timeout=startup_timeout if startup_timeout is not None else timeout)
        except ray.exceptions.GetTimeoutError:
            cell.status = "skipped"
            ready = len(ray.wait([w.__ray_ready__.remote() for w in workers], num_returns=k, timeout=1)[0])
            cell.extra["reason"] = (f"only {ready} of {k} actors were up after {time.monotonic() - t_start:.0f} s "
                                    f"(startup limit {startup_timeout or timeout:.0f} s)")
            return
        cell.extra["startup_seconds"] = round(time.monotonic() - t_start, 1)
        done = []
        for _ in range(cell.warmup + cell.rounds):
            grads = [w.compute_gradients.remote(current) for w in workers]
            current = ps.apply_gradients.remote(*grads)
            ray.get(current, timeout=max(1.0, deadline - time.monotonic()))
            done.append(time.monotonic())
        summarize(cell, round_durations([done], cell.warmup))
        cell.extra.update(object_store_gb=store / GB, ray_version=ray.__version__)
        del current, grads
    finally:
        ray.shutdown()
        if printer is not None:
            ray_worker.print_to_stdstream = printer
        if hushed[0]:
            cell.extra["raylet_pool_warnings"] = hushed[0]


# ----------------------------------------------------------------------------- gloo
def _gloo_worker(init_file: str, rank: int, k: int, p: int, total: int, out, timeout_s: float) -> None:
    try:
        os.environ.setdefault("GLOO_SOCKET_IFNAME", "lo")
        from datetime import timedelta

        import torch
        import torch.distributed as dist

        torch.set_num_threads(1)
        dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=k,
                                timeout=timedelta(seconds=timeout_s))
        t = torch.zeros(p, dtype=torch.float32)  # zeros: the sums stay finite however many rounds
        dist.barrier()
        done = []
        for _ in range(total):
            dist.all_reduce(t)
            done.append(time.monotonic())
        out.put(("done", rank, None, done, peak_rss_bytes()))
        dist.destroy_process_group()
    except BaseException:  # noqa: BLE001 - reported to the harness
        out.put(("error", rank, traceback.format_exc()))


def run_gloo(cell: Cell, timeout: float) -> None:
    ctx = mp.get_context("spawn")
    tmp = tempfile.mkdtemp(prefix="bench-round-gloo-")
    procs = []
    try:
        out = ctx.Queue()
        init = os.path.join(tmp, "rendezvous")
        total = cell.warmup + cell.rounds
        procs = [ctx.Process(target=_gloo_worker, args=(init, r, cell.k, cell.p, total, out, timeout), daemon=True)
                 for r in range(cell.k)]
        for q in procs:
            q.start()
        done = collect(out, procs, "done", cell.k, time.monotonic() + timeout)
        for q in procs:
            q.join(30)
        summarize(cell, round_durations([m[3] for m in done], cell.warmup))
        cell.extra.update(worker_peak_rss_gb=max(m[4] for m in done) / GB)
    finally:
        stop_processes(procs)
        shutil.rmtree(tmp, ignore_errors=True)


# ----------------------------------------------------------------------------- large k
def proc_cpu_seconds(pid: int) -> float:
    """utime + stime of a process (all its threads), in seconds; 0 once it is gone."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return 0.0


def established(port: int) -> int:
    """Established TCP connections whose local port is `port` (the server's side of each connection)."""
    n = 0
    for path in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            with open(path) as f:
                next(f)
                for line in f:
                    cols = line.split()
                    if cols[3] == "01" and int(cols[1].rsplit(":", 1)[1], 16) == port:
                        n += 1
        except (OSError, StopIteration):
            pass
    return n


def raise_fd_limit(want: int) -> tuple[int, int]:
    """Raise the soft RLIMIT_NOFILE towards `want` (inherited by every child); returns (soft, hard)."""
    import resource

    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft != resource.RLIM_INFINITY and soft < want:
        new = want if hard == resource.RLIM_INFINITY else min(want, hard)
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (new, hard))
        except (ValueError, OSError):
            pass
    return resource.getrlimit(resource.RLIMIT_NOFILE)


class CpuSampler:
    """Samples the CPU seconds of a few processes every `every` s, to read them back at any time."""

    def __init__(self, groups: dict[str, list[int]], every: float = 0.01):
        self.groups = groups
        self.t: list[float] = []
        self.cpu: dict[str, list[float]] = {g: [] for g in groups}
        self._stop = threading.Event()
        self._sample()
        self._th = threading.Thread(target=self._run, args=(every,), daemon=True)
        self._th.start()

    def _sample(self) -> None:
        self.t.append(time.monotonic())
        for g, pids in self.groups.items():
            self.cpu[g].append(sum(proc_cpu_seconds(q) for q in pids))

    def _run(self, every: float) -> None:
        while not self._stop.wait(every):
            self._sample()

    def stop(self) -> None:
        self._stop.set()
        self._th.join(2)
        self._sample()

    def between(self, group: str, t0: float, t1: float) -> float:
        """CPU seconds the group used between t0 and t1 (interpolated; ticks are 10 ms)."""
        t, c = np.asarray(self.t), np.asarray(self.cpu[group])
        return float(np.interp(t1, t, c) - np.interp(t0, t, c))


def _large_k_proc(address: str, first: int, count: int, p: int, total: int, kwargs: dict, local_pool: bool,
                  out, go, wait_s: float) -> None:
    """One worker process holding `count` clients (workers first .. first+count-1), one thread each."""
    try:
        import rlps.client
        from rlps import ParameterServerClient

        if local_pool:
            # gRPC core shares one subchannel (one TCP connection) between the channels of a
            # process that have the same target and arguments: without this, the 32 clients
            # of a process would multiplex one connection, unlike 32 separate workers.
            rlps.client.CLIENT_OPTIONS = [*rlps.client.CLIENT_OPTIONS, ("grpc.use_local_subchannel_pool", 1)]
        start = threading.Event()
        done: dict[int, list[float]] = {}
        setup: dict[int, float] = {}
        lock = threading.Lock()
        ready = threading.Semaphore(0)

        def worker(i: int) -> None:
            c = None
            try:
                t0 = time.monotonic()
                grad = tensors(p, 1e-4 * (i + 1))
                c = ParameterServerClient(address, name=f"bench-{i}", **kwargs)
                init = tensors(p, 0.0)
                info = c.join(init)
                if i == 0 and info.needs_initial_weights:
                    c.propose_initial(init)
                del init
                v = c.pull(0).version  # opens the session (when on): set-up is done before the start
                with lock:
                    setup[i] = time.monotonic() - t0
                ready.release()
                if not start.wait(wait_s):
                    raise TimeoutError("no start signal")
                mine = []
                for _ in range(total):
                    w = c.exchange(v, grad, reward=1.0, loss=1.0, num_samples=1, kind="gradient", env_steps=0)
                    t1 = time.monotonic()
                    if w.version != v + 1:
                        raise RuntimeError(f"worker {i}: pushed for {v}, got version {w.version}")
                    v = w.version
                    mine.append(t1)
                with lock:
                    done[i] = mine
            except BaseException:  # noqa: BLE001 - reported to the harness
                out.put(("error", i, traceback.format_exc()))
                ready.release()
            finally:
                if c is not None:
                    try:
                        if i in done:
                            c.leave()
                    except Exception:  # noqa: BLE001 - the run is over
                        pass
                    c.close()

        threads = [threading.Thread(target=worker, args=(first + j,), name=f"bench-{first + j}", daemon=True)
                   for j in range(count)]
        for t in threads:
            t.start()
        for _ in threads:
            ready.acquire()
        if len(setup) < count:
            return  # a thread reported its error
        out.put(("ready", first, max(setup.values()), threading.active_count()))
        if not go.wait(wait_s):
            raise TimeoutError("no start signal")
        start.set()
        for t in threads:
            t.join()
        if len(done) == count:
            out.put(("done", first, [done[first + j] for j in range(count)], peak_rss_bytes()))
    except BaseException:  # noqa: BLE001 - reported to the harness
        out.put(("error", first, traceback.format_exc()))


def run_rlps_large(cell: Cell, kwargs: dict, procs_n: int, local_pool: bool, setup_timeout: float,
                   timeout: float, profile: str | None = None) -> None:
    """k workers as procs_n processes × k/procs_n threads against one `rlps server` (see the docstring)."""
    ctx = mp.get_context("spawn")
    k = cell.k
    server = Server(k, barrier_timeout=600)
    procs, spy = [], None
    per = [k // procs_n + (1 if j < k % procs_n else 0) for j in range(procs_n)]
    firsts = [sum(per[:j]) for j in range(procs_n)]
    try:
        out, go = ctx.Queue(), ctx.Event()
        total = cell.warmup + cell.rounds
        t0 = time.monotonic()
        procs = [ctx.Process(target=_large_k_proc, args=(server.address, f, n, cell.p, total, kwargs, local_pool,
                                                          out, go, setup_timeout + timeout), daemon=True)
                 for f, n in zip(firsts, per) if n]
        for q in procs:
            q.start()
        ready = collect(out, procs, "ready", len(procs), time.monotonic() + setup_timeout)
        setup_s = time.monotonic() - t0
        conns = established(server.port)
        sampler = CpuSampler({"server": [server.proc.pid], "workers": [q.pid for q in procs]})
        if profile:
            spy = subprocess.Popen([str(Path(sys.executable).with_name("py-spy")), "record", "--pid",
                                    str(server.proc.pid), "--rate", "100", "--format", "raw", "--output", profile,
                                    "--nonblocking"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            time.sleep(1.0)
        go.set()
        done_msgs = collect(out, procs, "done", len(procs), time.monotonic() + timeout)
        sampler.stop()
        done = [d for m in done_msgs for d in m[2]]
        for q in procs:
            q.join(30)
        summarize(cell, round_durations(done, cell.warmup))
        n = min(len(d) for d in done)
        last = [max(d[v] for d in done) for v in range(n)]
        w0, w1 = last[max(cell.warmup, 1) - 1], last[n - 1]
        rounds = n - max(cell.warmup, 1)
        server_cpu = sampler.between("server", w0, w1)
        cell.extra.update(
            section="large_k", client_kwargs=kwargs, procs=len(procs), threads_per_proc=max(per),
            local_subchannel_pool=local_pool, server_connections=conns, setup_seconds=round(setup_s, 1),
            slowest_client_setup_seconds=round(max(m[2] for m in ready), 2),
            worker_threads_per_proc=max(m[3] for m in ready),
            server_peak_rss_gb=server.peak_rss() / GB, worker_peak_rss_gb=max(m[3] for m in done_msgs) / GB,
            server_cpu_ms_per_round=server_cpu / rounds * 1000,
            server_busy=server_cpu / (w1 - w0),
            workers_cpu_ms_per_round=sampler.between("workers", w0, w1) / rounds * 1000)
        if profile:
            cell.extra["py_spy_raw"] = profile
    except BaseException as e:
        tail = server.stderr_tail(1500)
        raise RuntimeError(f"{e}\n-- server stderr (tail):\n{tail}" if tail else str(e)) from e
    finally:
        if spy is not None:
            spy.send_signal(2)
            try:
                spy.wait(20)
            except subprocess.TimeoutExpired:
                spy.kill()
                spy.wait(5)
        stop_processes(procs)
        server.close()
        left = remove_shm_left_by({server.proc.pid, *(q.pid for q in procs if q.pid)})
        if left:
            cell.extra["shm_segments_left"] = len(left)
            SHM_LEFT.append(len(left))


def estimate_large_bytes(system: str, p: int, k: int, procs_n: int) -> float:
    """Peak memory of a large-k cell, rounded up from drops of MemAvailable on this machine: rlps ~0.45 GB
    for the server (VmHWM; torch is imported for the optimizer) and ~90 MB per worker process of 32 clients;
    ray ~0.95 GB plus ~43 MB per actor process (2.3 GB at k = 32, 5.0 GB at k = 96)."""
    b = 4.0 * p
    if system == "rlps":
        return 0.5 * GB + 11 * b + procs_n * 0.15 * GB + k * (3e6 + 3 * b)
    return 1.0 * GB + k * 0.05 * GB + (3 * k + 6) * b


def print_large_table(p: int, k: int, cells: list[Cell], procs_n: int) -> None:
    per = -(-k // procs_n)
    print(f"\n== large k: P = {p:,} ({size_name(p)}), k = {k} ({procs_n} processes × {per} client threads)   "
          f"load average {loadavg()}")
    print("   per round, release to release (ms); server = the rlps server process over the measured rounds")
    cols = ["system", "median ms", "p90 ms", "rounds", "set-up s", "server VmHWM", "server CPU/round", "busy",
            "workers CPU/round"]
    rows = []
    for c in cells:
        ok = c.status == "ok"
        e = c.extra
        rlps = ok and c.system == "rlps"
        rows.append([
            c.label, f"{c.median_ms:.1f}" if ok else fmt(c), f"{c.p90_ms:.1f}" if ok else fmt(c),
            str(len(e.get("durations_ms", []))) if ok else "",
            f"{e.get('setup_seconds', e.get('startup_seconds', float('nan'))):.0f}" if ok else "",
            f"{e['server_peak_rss_gb'] * 1000:.0f} MB" if rlps else "",
            f"{e['server_cpu_ms_per_round']:.1f} ms" if rlps else "",
            f"{100 * e['server_busy']:.0f} %" if rlps else "",
            f"{e['workers_cpu_ms_per_round']:.1f} ms" if rlps else ""])
    widths = [max(len(c), *(len(r[i]) for r in rows)) for i, c in enumerate(cols)]
    print("  " + "  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(cols, widths))))
    for r in rows:
        print("  " + "  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths))))
    for c in cells:
        if c.status != "ok":
            print(f"   {c.label}: {c.status}: {c.extra.get('reason') or c.extra.get('error', '')[-300:]}")
    sys.stdout.flush()



# ----------------------------------------------------------------------------- driver
def default_rounds(p: int) -> tuple[int, int]:
    """(warm-up, measured) rounds for P."""
    if p <= 1_000_000:
        return 5, 50
    if p <= 20_000_000:
        return 2, 10
    return 1, 5


def cell_timeout(p: int, k: int, total: int) -> float:
    """Generous: 100 MB/s for a round's bytes, at least 1 s a round, plus start-up."""
    return 120 + total * max(1.0, 2 * k * 4 * p / (0.1 * GB))


def fmt(c: Cell | None) -> str:
    if c is None:
        return ""
    if c.status == "skipped":
        return "—"
    if c.status == "error":
        return "error"
    return f"{c.median_ms:.2f}/{c.p90_ms:.2f}" if c.median_ms < 100 else f"{c.median_ms:.0f}/{c.p90_ms:.0f}"


def ratio(a: Cell | None, b: Cell | None) -> str:
    if a is None or b is None or a.status != "ok" or b.status != "ok" or not b.median_ms > 0:
        return "—" if (a and b) else ""
    return f"{a.median_ms / b.median_ms:.2f}x"


def print_table(p: int, ks: list[int], cells: dict, labels: list[str], rlps_labels: list[str], tcp: dict,
                systems: list[str]) -> None:
    print(f"\n== P = {p:,} ({size_name(p)}, {4 * p / 1e6:.2f} MB float32)   load average {loadavg()}")
    print("   per round, median/p90 ms; ratios of medians")
    has_tcp, has_ray = "tcp" in systems, "ray" in systems
    cols = ["k", *labels, *(["TCP bound", "TCP GB/s", "RTT ms"] if has_tcp else [])]
    for lab in rlps_labels:
        short = lab.removeprefix("rlps ")
        cols += [*([f"{short}÷ray"] if has_ray else []), *([f"{short}÷bound"] if has_tcp else [])]
    rows = []
    for k in ks:
        t = tcp.get(k)
        row = [str(k), *[fmt(cells.get((lab, k))) for lab in labels]]
        if t and t.status == "ok":
            row += [f"{t.median_ms:.3g}", f"{t.extra['tcp_oneway_gbps']:.2f}", f"{t.extra['tcp_roundtrip_ms']:.3g}"]
        elif has_tcp:
            row += [fmt(t), "", ""]
        for lab in rlps_labels:
            if has_ray:
                row.append(ratio(cells.get((lab, k)), cells.get(("ray", k))))
            if has_tcp:
                row.append(ratio(cells.get((lab, k)), t))
        rows.append(row)
    widths = [max(len(c), *(len(r[i]) for r in rows)) for i, c in enumerate(cols)]
    print("  " + "  ".join(c.rjust(w) for c, w in zip(cols, widths)))
    for r in rows:
        print("  " + "  ".join(c.rjust(w) for c, w in zip(r, widths)))
    sys.stdout.flush()


def run_large_k(a, k: int, systems: list[str], run, record) -> None:
    """The large-k section: rlps tcp, rlps shm and Ray with k workers on one small model."""
    p = parse_size(a.large_k_size)
    procs_n = max(1, min(a.large_k_procs, k))
    warm, rounds = max(1, a.large_k_warmup), a.large_k_rounds
    soft, hard = raise_fd_limit(4 * k + 4096)
    print(f"\n# large k: k = {k}, P = {p:,}, {procs_n} worker processes; RLIMIT_NOFILE {soft}/{hard}, "
          f"threads-max {open('/proc/sys/kernel/threads-max').read().strip()}", flush=True)
    setup_timeout = 120 + 1.0 * k
    timeout = 120 + (warm + rounds) * max(5.0, 0.1 * k)
    cells = []
    if "rlps" in systems:
        base = {"session": True, **client_variants("on", a.client_kwargs)[0][1]}
        if a.large_k_profile:
            Path(a.large_k_profile).mkdir(parents=True, exist_ok=True)
        for variant, shm_on in (("tcp", False), ("shm", True)):
            kw = {**base, "shm": shm_on}
            prof = (os.path.join(a.large_k_profile, f"server-{variant}-k{k}.raw") if a.large_k_profile else None)
            c = run(Cell("rlps", variant, p, k, rounds=rounds, warmup=warm),
                    lambda c, kw=kw, prof=prof: run_rlps_large(c, kw, procs_n, not a.large_k_shared_connections,
                                                                setup_timeout, timeout, prof),
                    est=estimate_large_bytes("rlps", p, k, procs_n))
            if c.status == "ok":
                e = c.extra
                print(f"    server VmHWM {e['server_peak_rss_gb'] * 1000:.0f} MB, CPU "
                      f"{e['server_cpu_ms_per_round']:.1f} ms/round ({100 * e['server_busy']:.0f} % busy), workers CPU "
                      f"{e['workers_cpu_ms_per_round']:.1f} ms/round, {e['server_connections']} connections, "
                      f"set-up {e['setup_seconds']:.0f} s", flush=True)
            cells.append(c)
            record(c, None)
    if "ray" in systems:
        c = run(Cell("ray", "", p, k, rounds=rounds, warmup=warm),
                lambda c: run_ray(c, a.large_k_ray_startup + timeout, startup_timeout=a.large_k_ray_startup),
                est=estimate_large_bytes("ray", p, k, procs_n))
        c.extra["section"] = "large_k"
        cells.append(c)
        record(c, None)
    print_large_table(p, k, cells, procs_n)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", help=f"parameter counts: names {','.join(SIZES)} or integers (default: all)")
    ap.add_argument("--workers", help="worker counts (default 2,4,8)")
    ap.add_argument("--rounds", type=int, help="measured rounds per cell (default: 50 up to 1M parameters, "
                                               "10 up to 20M, 5 above)")
    ap.add_argument("--warmup", type=int, help="warm-up rounds, not counted (default 5 / 2 / 1)")
    ap.add_argument("--systems", default=",".join(SYSTEMS), help="subset of tcp,rlps,ray,gloo")
    ap.add_argument("--session", choices=("default", "on", "off"), default="default",
                    help="pass session= to the rlps client when it accepts it (default: its own default)")
    ap.add_argument("--client-kwargs", type=json.loads, default={}, metavar="JSON",
                    help='more keyword arguments for every rlps client, e.g. \'{"recycle": true}\'')
    ap.add_argument("--variants", default="tcp,tcp-grpc,shm,shm-grpc",
                    help="rlps client variants, in this order (also: readme, readme-again: the README's "
                         "custom worker, the client without options)")
    ap.add_argument("--quick", action="store_true", help="9k and 750k, k = 2,4, 20 rounds (~2 min)")
    ap.add_argument("--mem-budget-gb", type=float, help="skip cells estimated above this (default: 85%% of "
                                                        "MemAvailable less 1 GB, at each cell)")
    lk = ap.add_argument_group("large k (one more section after the grid)")
    lk.add_argument("--large-k", type=int, default=256, metavar="K",
                    help="workers of the large-k section (default 256; 0 skips it)")
    lk.add_argument("--no-large-k", action="store_true", help="skip the large-k section")
    lk.add_argument("--only-large-k", action="store_true", help="run only the large-k section (no grid)")
    lk.add_argument("--large-k-size", default="9k", help="model of the large-k section (default 9k)")
    lk.add_argument("--large-k-procs", type=int, default=8,
                    help="worker processes the K rlps clients are spread over, one thread each (default 8)")
    lk.add_argument("--large-k-rounds", type=int, default=20, help="measured rounds (default 20)")
    lk.add_argument("--large-k-warmup", type=int, default=3, help="warm-up rounds (default 3)")
    lk.add_argument("--large-k-shared-connections", action="store_true",
                    help="let the clients of a process share gRPC's subchannel (one TCP connection per process) "
                         "instead of one connection per client")
    lk.add_argument("--large-k-ray-startup", type=float, default=400,
                    help="seconds Ray may take to start the K actors before its cell is skipped (default 400)")
    lk.add_argument("--large-k-profile", metavar="DIR",
                    help="py-spy record (raw) of the rlps server during each large-k rlps cell, into DIR")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "round.jsonl"), help="JSON lines file")
    a = ap.parse_args()

    sizes = [parse_size(s) for s in (a.sizes or ("9k,750k" if a.quick else ",".join(SIZES))).split(",")]
    ks = [int(s) for s in (a.workers or ("2,4" if a.quick else "2,4,8")).split(",")]
    if a.only_large_k:
        sizes = []
    large_k = 0 if a.no_large_k else a.large_k
    if a.only_large_k and not large_k:
        ap.error("--only-large-k with the large-k section off")
    systems = [s.strip() for s in a.systems.split(",") if s.strip()]
    bad = set(systems) - set(SYSTEMS)
    if bad:
        ap.error(f"unknown systems {sorted(bad)}")
    variants = client_variants(a.session, a.client_kwargs) if "rlps" in systems else []
    chosen = [v.strip() for v in a.variants.split(",") if v.strip()]
    unknown = set(chosen) - {v for v, _ in variants}
    if [v for v, _ in variants] == ["default"]:  # an older client: its one variant
        chosen, unknown = ["default"], set()
    if unknown:
        ap.error(f"unknown variants {sorted(unknown)}: {', '.join(v for v, _ in variants)}")
    variants = sorted((x for x in variants if x[0] in chosen), key=lambda x: chosen.index(x[0]))
    rlps_labels = [f"rlps {v}" if v != "default" else "rlps" for v, _ in variants]
    labels = [*rlps_labels, *(["ray"] if "ray" in systems else []), *(["gloo"] if "gloo" in systems else [])]

    cmd = shlex.join([os.path.relpath(sys.executable), *sys.argv])
    print(f"$ {cmd}")
    print(f"# {time.strftime('%Y-%m-%d %H:%M:%S')}  cores {os.cpu_count()}  MemAvailable "
          f"{mem_available() / GB:.1f} GB  /dev/shm free {shm_free() / GB:.1f} GB  load average {loadavg()}")
    import rlps
    from rlps import ParameterServerClient
    src = Path(rlps.__file__).resolve().parent
    try:
        head = subprocess.run(["git", "-C", str(src), "describe", "--always", "--dirty"], capture_output=True,
                              text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.TimeoutExpired):
        head = ""
    print(f"# rlps from {os.path.relpath(src)}" + (f" (git {head})" if head else ""))  # no machine path
    print(f"# rlps client: exchange={'yes' if hasattr(ParameterServerClient, 'exchange') else 'no (push + pull)'}"
          f", variants {', '.join(f'{v} {kw}' for v, kw in variants) or '-'}")
    if float(loadavg().split()[0] if loadavg() != "?" else 0) > 0.5:
        print("# note: the machine is not idle (load average > 0.5): the numbers are only indicative")
    sys.stdout.flush()

    out_path = Path(a.out)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_file = open(out_path, "w")
    started = time.monotonic()

    def record(c: Cell, tcp: Cell | None) -> None:
        rec = {"system": c.system, "variant": c.variant, "P": c.p, "k": c.k, "status": c.status,
               "median_ms": c.median_ms if c.status == "ok" else None,
               "p90_ms": c.p90_ms if c.status == "ok" else None,
               "rounds": c.rounds, "warmup": c.warmup}
        if tcp is not None and tcp.status == "ok":
            rec.update({x: tcp.extra[x] for x in ("byte_bound_ms", "tcp_oneway_gbps", "tcp_roundtrip_ms",
                                                  "round_bytes")})
        rec.update(c.extra)
        rec.update(time=time.strftime("%Y-%m-%dT%H:%M:%S"), cmd=cmd)
        out_file.write(json.dumps(rec) + "\n")
        out_file.flush()

    def run(c: Cell, fn, est: float | None = None) -> Cell:
        est = estimate_bytes(c.system, c.variant, c.p, c.k) if est is None else est
        budget = a.mem_budget_gb * GB if a.mem_budget_gb else 0.85 * mem_available() - 1 * GB
        c.extra["mem_estimate_gb"] = round(est / GB, 2)
        if est > budget:
            c.status = "skipped"
            c.extra["reason"] = f"estimated {est / GB:.1f} GB > budget {budget / GB:.1f} GB"
            print(f"  {c.label:<9} P={size_name(c.p):<5} k={c.k}: skipped ({c.extra['reason']})", flush=True)
            return c
        watch = MemWatch()
        t0 = time.monotonic()
        try:
            fn(c)
        except BaseException as e:  # noqa: BLE001 - one failed cell does not end the run
            if isinstance(e, KeyboardInterrupt):
                raise
            c.status = "error"
            c.extra["error"] = str(e)[-3000:]
            print(f"  {c.label:<9} P={size_name(c.p):<5} k={c.k}: ERROR {str(e)[-1500:]}", flush=True)
        finally:
            c.extra["mem_peak_gb"] = round(watch.stop(), 2)
            c.extra["cell_seconds"] = round(time.monotonic() - t0, 1)
        if c.status == "skipped":
            print(f"  {c.label:<9} P={size_name(c.p):<5} k={c.k}: skipped ({c.extra.get('reason', '')})", flush=True)
        if c.status == "ok":
            print(f"  {c.label:<9} P={size_name(c.p):<5} k={c.k}: median {c.median_ms:9.2f} ms  p90 "
                  f"{c.p90_ms:9.2f} ms  ({c.rounds} rounds, {c.extra['cell_seconds']:.0f} s, "
                  f"peak +{c.extra['mem_peak_gb']:.1f} GB)", flush=True)
        return c

    try:
        for p in sizes:
            warm, rounds = default_rounds(p)
            if a.quick:
                rounds = min(rounds, 20)
                warm = min(warm, 3)
            rounds = a.rounds or rounds
            warm = a.warmup if a.warmup is not None else warm
            warm = max(1, warm)
            cells: dict[tuple[str, int], Cell] = {}
            tcps: dict[int, Cell] = {}
            for k in ks:
                timeout = cell_timeout(p, k, warm + rounds)
                tcp = None
                if "tcp" in systems:
                    def do_tcp(c):
                        c.extra.update(tcp_bound(p, k))
                        c.median_ms = c.p90_ms = c.extra["byte_bound_ms"]
                    tcp = run(Cell("tcp", "one-way", p, k), do_tcp)
                    tcps[k] = tcp
                    record(tcp, tcp)
                for (v, kw), lab in zip(variants, rlps_labels):
                    c = run(Cell("rlps", v, p, k, rounds=rounds, warmup=warm),
                            lambda c, kw=kw: run_rlps(c, kw, timeout))
                    cells[(lab, k)] = c
                    record(c, tcp)
                if "ray" in systems:
                    c = run(Cell("ray", "", p, k, rounds=rounds, warmup=warm), lambda c: run_ray(c, timeout))
                    cells[("ray", k)] = c
                    record(c, tcp)
                if "gloo" in systems:
                    c = run(Cell("gloo", "", p, k, rounds=rounds, warmup=warm), lambda c: run_gloo(c, timeout))
                    cells[("gloo", k)] = c
                    record(c, tcp)
            print_table(p, ks, cells, labels, rlps_labels, tcps, systems)
        if large_k and ({"rlps", "ray"} & set(systems)):
            run_large_k(a, large_k, systems, run, record)
    finally:
        out_file.close()
    if SHM_LEFT:
        print(f"\n# note: {len(SHM_LEFT)} rlps cell(s) left {sum(SHM_LEFT)} shared-memory segment(s) in {SHM_DIR} "
              "after their processes exited (removed by this benchmark)")
    print(f"\n# done in {time.monotonic() - started:.0f} s; JSON lines in {os.path.relpath(out_path)}")


if __name__ == "__main__":
    main()
