"""Load test of one `rlps server`: a soak of many workers, and churn (issue 9, part 3).

    .venv/bin/python tests/harness/load.py --workers 256 --seconds 600 --out soak.json           # soak
    .venv/bin/python tests/harness/load.py --workers 256 --seconds 300 --churn --out churn.json  # churn

The server runs as its own process (`rlps server --port 0 --aggregator sum --optimizer sgd
--round-log ...`, port read from its "listening on HOST:PORT" line). The workers are
grpc.aio coroutines, `--procs` processes of workers/procs each, speaking the public contract
rlps.v1 (Join, PushGradient, PullWeights, Leave) over TCP with rlps.channel's client options,
one channel (so one TCP connection) per worker. Why not rlps.ParameterServerClient: it is
synchronous, a worker is a thread with its own receive buffers; 64 coroutines in one event
loop cost one thread and share one gradient array, and pulled weights are counted and dropped,
so 256 workers (2 x 4 MB per worker per round) fit on a 2-core machine.

Each worker loops: push its gradient for version v, pull v + 1 (a stale push, possible only
under churn, pulls the latest and goes on). The model is one float32 tensor of --params
elements (1M: 4 MB). At the end the coordinator picks a stop version every worker still
reaches, so no round is cut short by the shutdown; then every worker leaves and closes.

Measured: the server's VmRSS (/proc/PID/status) and open descriptors (/proc/PID/fd) every
--sample-every seconds; the RSS slope is the least-squares MiB per minute over the second
half of the run (after warm-up). Descriptors: after the coordinator's status channel is up and
before any worker connects, and after every worker process has exited (polled up to --settle
seconds). Rounds: GetStatus's rounds_completed and the round log, where every round must have
all --workers pushes (soak) or no worker twice (churn).

--churn: after each pull a worker leaves with probability --churn-rate, waits U(0, --rejoin-delay) s and
joins again under one of --names-per-slot names of its slot (new the first time, returning
later), so about churn-rate of the workers leave and join per round. The barrier: once
--workers names have joined, the barrier's need() is 1 and a round waits for the *active* workers only,
so a Leave closes the round without the leaver; a worker that joins mid-round is active and
the round waits for its push. --min-workers 1 and a short --barrier-timeout close a round
whose joiner never pushes (dropped as a straggler; it joins again at its next churn or is
re-activated by its next push).

Not a timing benchmark: rounds/s depends on what else the machine runs.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing as mp
import os
import random
import re
import shutil
import subprocess
import sys
import tempfile
import threading
import time

from rlps.server import listening_port

MiB = 1024 * 1024


# ------------------------------------------------------------------ server process
class Server:
    def __init__(self, workers: int, *, min_workers: int, barrier_timeout: float, round_log: str,
                 staging_mb: float | None = None):
        cmd = [sys.executable, "-m", "rlps.cli", "server", "--host", "127.0.0.1", "--port", "0",
               "--metrics-port", "0", "--workers", str(workers), "--min-workers", str(min_workers),
               "--barrier-timeout", str(barrier_timeout), "--aggregator", "sum", "--optimizer", "sgd",
               "--lr", "1e-6", "--no-shm", "--round-log", round_log, "--no-tensorboard"]
        if staging_mb:
            cmd += ["--staging-mb", str(staging_mb)]
        self.err = tempfile.TemporaryFile()
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=self.err, text=True)
        line = self.proc.stdout.readline()
        port = listening_port(line)
        if port is None:
            self.stop()
            self.err.seek(0)
            raise RuntimeError(f"rlps server did not start: {line!r} {self.err.read()[-2000:]!r}")
        self.address = f"127.0.0.1:{port}"
        # Keep reading stdout so that the server never blocks on a full pipe.
        threading.Thread(target=lambda: [None for _ in self.proc.stdout], daemon=True).start()

    @property
    def pid(self) -> int:
        return self.proc.pid

    def rss_mib(self) -> float:
        with open(f"/proc/{self.pid}/status") as f:
            return int(re.search(r"VmRSS:\s+(\d+)", f.read()).group(1)) / 1024

    def fds(self) -> int:
        return len(os.listdir(f"/proc/{self.pid}/fd"))

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


# ------------------------------------------------------------------ worker processes
def _worker_process(address: str, proc_index: int, n: int, params: int, churn: bool, churn_rate: float,
                    names_per_slot: int, seed: int, stop_version, deadline: float, out_q,
                    rejoin_delay: float = 1.0) -> None:
    """One process: n grpc.aio workers; puts one dict of counters on out_q."""
    import grpc
    import numpy as np

    from rlps import channel
    from rlps.framing import chunk_data, chunk_decoder, encode_chunk
    from rlps.v1 import parameter_server_pb2 as pb
    from rlps.wire import iter_chunks

    spec = pb.TensorSpec(name="w", dtype=pb.FLOAT32, shape=[params])
    grad = np.full(params, 1e-3, np.float32)
    views = [memoryview(grad).cast("B")]
    nbytes = grad.nbytes
    counts = {"pushes": 0, "pulls": 0, "stale": 0, "churns": 0, "leaves": 0, "joins": 0, "errors": 0,
              "pulled_bytes": 0, "error_samples": []}

    async def worker(i: int) -> None:
        rng = random.Random(seed * 1_000_003 + proc_index * 1009 + i)
        ch = grpc.aio.insecure_channel(address, options=channel.CLIENT_OPTIONS)
        try:
            stub_join = ch.unary_unary("/rlps.v1.ParameterServer/Join", pb.JoinRequest.SerializeToString,
                                       pb.JoinResponse.FromString)
            stub_leave = ch.unary_unary("/rlps.v1.ParameterServer/Leave", pb.LeaveRequest.SerializeToString,
                                        pb.LeaveResponse.FromString)
            stub_push = ch.stream_unary("/rlps.v1.ParameterServer/PushGradient", encode_chunk,
                                        pb.PushResponse.FromString)
            stub_pull = ch.unary_stream("/rlps.v1.ParameterServer/PullWeights", pb.PullRequest.SerializeToString,
                                        chunk_decoder(pb.PullChunk))
            gen = 0

            async def join() -> pb.JoinResponse:
                name = f"p{proc_index}-w{i}-g{gen}"
                r = await stub_join(pb.JoinRequest(name=name, tensors=[spec]), timeout=60)
                counts["joins"] += 1
                return r

            async def push(wid: str, version: int, kind=pb.GRADIENT) -> pb.PushResponse:
                header = pb.PushHeader(worker_id=wid, version=version, kind=kind, tensors=[spec],
                                       total_bytes=nbytes, num_samples=1)

                async def chunks():
                    yield pb.PushChunk(header=header)
                    for c in iter_chunks(views):
                        yield c

                return await stub_push(chunks(), timeout=300)

            async def pull(wid: str, min_version: int) -> int:
                got, version = 0, -1
                async for msg in stub_pull(pb.PullRequest(worker_id=wid, min_version=min_version), timeout=300):
                    data = chunk_data(msg)
                    if data is None:
                        version = msg.header.version
                    else:
                        got += len(data)
                if got != nbytes:
                    raise RuntimeError(f"pull got {got} of {nbytes} bytes")
                counts["pulls"] += 1
                counts["pulled_bytes"] += got
                return version

            r = await join()
            wid = r.worker_id
            if r.needs_initial_weights and proc_index == 0 and i == 0:
                await push(wid, 0, pb.INITIAL)
            v = await pull(wid, 0)
            while time.time() < deadline:
                sv = stop_version.value
                if sv and v >= sv:
                    break
                if churn and rng.random() < churn_rate:
                    await stub_leave(pb.LeaveRequest(worker_id=wid), timeout=60)
                    counts["leaves"] += 1
                    counts["churns"] += 1
                    await asyncio.sleep(rng.uniform(0.0, rejoin_delay))
                    gen = rng.randrange(names_per_slot)
                    r = await join()
                    wid = r.worker_id
                    v = await pull(wid, 0)
                    continue
                try:
                    ack = await push(wid, v)
                    counts["pushes"] += 1
                    v = await pull(wid, ack.next_version)
                except grpc.aio.AioRpcError as e:
                    if e.code() == grpc.StatusCode.FAILED_PRECONDITION:  # stale: the round closed without us
                        counts["stale"] += 1
                        v = await pull(wid, 0)
                    else:
                        raise
            await stub_leave(pb.LeaveRequest(worker_id=wid), timeout=60)
            counts["leaves"] += 1
        except Exception as e:  # counted and reported, never silent
            counts["errors"] += 1
            if len(counts["error_samples"]) < 5:
                counts["error_samples"].append(f"{type(e).__name__}: {str(e)[:300]}")
        finally:
            await ch.close()

    async def main() -> None:
        await asyncio.gather(*(worker(i) for i in range(n)))

    try:
        asyncio.run(main())
    finally:
        out_q.put(counts)


# ------------------------------------------------------------------ analysis
def slope_mib_per_min(samples: list[tuple[float, float]]) -> float:
    """Least-squares slope of (seconds, MiB) in MiB per minute."""
    if len(samples) < 2:
        return float("nan")
    n = len(samples)
    mt = sum(t for t, _ in samples) / n
    mr = sum(r for _, r in samples) / n
    den = sum((t - mt) ** 2 for t, _ in samples)
    return 60 * sum((t - mt) * (r - mr) for t, r in samples) / den if den else float("nan")


def theil_sen_mib_per_min(samples: list[tuple[float, float]]) -> float:
    """Median of the pairwise slopes of (seconds, MiB), MiB per minute: one RSS spike does not move it."""
    pairs = sorted(60 * (r2 - r1) / (t2 - t1) for i, (t1, r1) in enumerate(samples)
                   for t2, r2 in samples[i + 1:] if t2 > t1)
    if not pairs:
        return float("nan")
    m = len(pairs) // 2
    return pairs[m] if len(pairs) % 2 else (pairs[m - 1] + pairs[m]) / 2


def read_round_log(path: str, workers: int, churn: bool) -> dict:
    rounds = []
    with open(path) as f:
        for line in f:
            if line.strip():
                rounds.append(json.loads(line))
    sizes = [len(r["workers"]) for r in rounds]
    dup = [r["round"] for r in rounds if len({w["id"] for w in r["workers"]}) != len(r["workers"])]
    numbers = [r["round"] for r in rounds]
    gaps = [b - a for a, b in zip(numbers, numbers[1:])]
    secs = [r["round_seconds"] for r in rounds]
    out = {
        "rounds_logged": len(rounds),
        "contiguous": numbers == list(range(numbers[0], numbers[0] + len(numbers))) if numbers else False,
        "max_gap_rounds": max(gaps, default=0),
        "pushes_per_round_min": min(sizes, default=0),
        "pushes_per_round_max": max(sizes, default=0),
        "pushes_per_round_mean": round(sum(sizes) / len(sizes), 2) if sizes else 0,
        "rounds_short_of_all": sum(s != workers for s in sizes),
        "rounds_with_duplicate_worker": len(dup),
        "timed_out_rounds": sum(bool(r.get("timed_out")) for r in rounds),
        "dropped_stragglers": sum(len(r.get("dropped", [])) for r in rounds),
        "round_seconds_median": round(sorted(secs)[len(secs) // 2], 3) if secs else None,
        "round_seconds_max": round(max(secs), 3) if secs else None,
    }
    if churn and rounds:
        # Longest wall-clock stretch without a release (does the run keep closing rounds?).
        walls = [r["wall"] for r in rounds]
        out["longest_gap_between_releases_s"] = round(max((b - a for a, b in zip(walls, walls[1:])), default=0), 3)
    return out


# ------------------------------------------------------------------ the run
def run(workers: int = 256, seconds: float = 60, procs: int = 4, params: int = 1_000_000, churn: bool = False,
        churn_rate: float = 0.1, names_per_slot: int = 4, min_workers: int | None = None,
        barrier_timeout: float | None = None, sample_every: float = 2.0, settle: float = 15.0,
        seed: int = 0, staging_mb: float | None = None, round_log: str | None = None,
        rejoin_delay: float = 1.0) -> dict:
    import grpc

    from rlps import channel
    from rlps.v1 import parameter_server_pb2 as pb

    if min_workers is None:
        min_workers = 1 if churn else workers
    if barrier_timeout is None:
        barrier_timeout = 20.0 if churn else 600.0
    tmp = tempfile.mkdtemp(prefix="rlps-load-")
    round_log = round_log or os.path.join(tmp, "rounds.jsonl")
    server = Server(workers, min_workers=min_workers, barrier_timeout=barrier_timeout, round_log=round_log,
                    staging_mb=staging_mb)
    ctx = mp.get_context("spawn")
    children: list = []
    samples: list[tuple[float, float, int, int]] = []  # (t, rss MiB, fds, rounds_completed)
    status_ch = grpc.insecure_channel(server.address, options=channel.CLIENT_OPTIONS)
    get_status = status_ch.unary_unary("/rlps.v1.ParameterServer/GetStatus", pb.StatusRequest.SerializeToString,
                                       pb.StatusResponse.FromString)
    try:
        get_status(pb.StatusRequest(), timeout=30)
        time.sleep(1.0)
        fds_before, rss_before = server.fds(), server.rss_mib()
        stop_version = ctx.Value("q", 0)
        out_q = ctx.Queue()
        t0 = time.time()
        hard_deadline = t0 + seconds + 600  # workers stop by themselves even if the coordinator is lost
        per = [workers // procs + (1 if p < workers % procs else 0) for p in range(procs)]
        for p, n in enumerate(per):
            c = ctx.Process(target=_worker_process, daemon=True,
                            args=(server.address, p, n, params, churn, churn_rate, names_per_slot, seed,
                                  stop_version, hard_deadline, out_q, rejoin_delay))
            c.start()
            children.append(c)
        stop_set_at = None
        while True:
            now = time.time()
            st = get_status(pb.StatusRequest(), timeout=30)
            samples.append((now - t0, server.rss_mib(), server.fds(), st.rounds_completed))
            if stop_set_at is None and now - t0 >= seconds:
                stop_version.value = st.version + 2  # every worker is at most at st.version (+1 racing)
                stop_set_at = now - t0
            if not any(c.is_alive() for c in children):
                break
            if now > hard_deadline + 60:
                raise RuntimeError("workers did not stop")
            time.sleep(sample_every)
        counts = [out_q.get(timeout=30) for _ in children]
        for c in children:
            c.join(10)
        end = time.time() - t0
        st = get_status(pb.StatusRequest(), timeout=30)
        # Descriptors after every worker disconnected: let the server notice the closed connections.
        fds_after = server.fds()
        settle_end = time.time() + settle
        while fds_after > fds_before and time.time() < settle_end:
            time.sleep(0.5)
            fds_after = server.fds()
        rss_after = server.rss_mib()
        # RSS slope over the second half of the timed run (after warm-up), not the shutdown.
        timed = [(t, r) for t, r, _, _ in samples if t <= (stop_set_at or end)]
        half = [(t, r) for t, r in timed if t >= (stop_set_at or end) / 2]
        rss = [r for _, r, _, _ in samples]
        total = {k: sum(c[k] for c in counts) for k in counts[0] if k != "error_samples"}
        total["error_samples"] = [e for c in counts for e in c["error_samples"]][:5]
        logged = read_round_log(round_log, workers, churn)
        rounds = st.rounds_completed
        rc = [s[3] for s in samples]
        summary = {
            "mode": "churn" if churn else "soak",
            "workers": workers, "procs": procs, "params": params, "model_mb": params * 4 / 1e6,
            "seconds_requested": seconds, "seconds_run": round(end, 1),
            "stop_version": stop_version.value, "stop_set_at_s": round(stop_set_at or end, 1),
            "server": {"min_workers": min_workers, "barrier_timeout": barrier_timeout,
                       "aggregator": "sum", "optimizer": "sgd"},
            "rounds_completed": rounds,
            "rounds_per_s": round(rounds / end, 3),
            "rounds_completed_monotonic": all(b >= a for a, b in zip(rc, rc[1:])),
            "round_log": logged,
            "rss_mib": {"before_workers": round(rss_before, 1), "first_sample": round(rss[0], 1),
                        "last_timed_sample": round(timed[-1][1], 1) if timed else None,
                        "after_disconnect": round(rss_after, 1), "min": round(min(rss), 1),
                        "max": round(max(rss), 1),
                        "min_second_half": round(min(r for _, r in half), 1) if half else None,
                        "max_second_half": round(max(r for _, r in half), 1) if half else None,
                        "slope_mib_per_min_second_half": round(slope_mib_per_min(half), 3),
                        "theil_sen_mib_per_min_second_half": round(theil_sen_mib_per_min(half), 3),
                        "samples_in_slope": len(half)},
            "fds": {"before_workers": fds_before, "after_disconnect": fds_after,
                    "max_during": max(s[2] for s in samples)},
            "clients": total,
            "churn_rate": churn_rate if churn else 0.0,
            "rejoin_delay_max_s": rejoin_delay if churn else None,
            "samples": [[round(t, 1), round(r, 1), f, n] for t, r, f, n in samples],
        }
        if churn:
            summary["members_known"] = len(st.workers)
            summary["churn"] = {"leaves_and_rejoins": total["churns"],
                                "per_round": round(total["churns"] / max(rounds, 1), 2),
                                "stale_pushes": total["stale"]}
        return summary
    finally:
        for c in children:
            if c.is_alive():
                c.terminate()
                c.join(5)
        status_ch.close()
        server.stop()
        shutil.rmtree(tmp, ignore_errors=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--workers", type=int, default=256)
    ap.add_argument("--seconds", type=float, default=60)
    ap.add_argument("--procs", type=int, default=4, help="worker processes (workers are split over them)")
    ap.add_argument("--params", type=int, default=1_000_000, help="float32 elements of the model")
    ap.add_argument("--churn", action="store_true", help="workers leave and join every round")
    ap.add_argument("--churn-rate", type=float, default=0.1, help="per worker and round, chance to leave and rejoin")
    ap.add_argument("--rejoin-delay", type=float, default=1.0, help="churn: a leaver sleeps U(0, this) s before it joins")
    ap.add_argument("--names-per-slot", type=int, default=4, help="names a worker slot joins under (new, then returning)")
    ap.add_argument("--min-workers", type=int, default=None, help="server --min-workers (default: workers; churn: 1)")
    ap.add_argument("--barrier-timeout", type=float, default=None, help="server --barrier-timeout (default 600; churn 20)")
    ap.add_argument("--sample-every", type=float, default=2.0)
    ap.add_argument("--settle", type=float, default=15.0, help="seconds to wait for the descriptors to come back")
    ap.add_argument("--slope-limit", type=float, default=1.0, help="RSS slope threshold, MiB/min")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="write the JSON summary here")
    ap.add_argument("--round-log", default=None, help="keep the server's round log here (default: a temporary file)")
    a = ap.parse_args(argv)
    s = run(a.workers, a.seconds, a.procs, a.params, a.churn, a.churn_rate, a.names_per_slot, a.min_workers,
            a.barrier_timeout, a.sample_every, a.settle, a.seed, round_log=a.round_log, rejoin_delay=a.rejoin_delay)
    checks = {
        "rss_slope_below_limit": s["rss_mib"]["slope_mib_per_min_second_half"] < a.slope_limit,
        "fds_back_to_baseline": s["fds"]["after_disconnect"] <= s["fds"]["before_workers"],
        "rounds_complete": s["rounds_completed"] > 0 and s["round_log"]["contiguous"]
                           and s["round_log"]["rounds_logged"] == s["rounds_completed"],
        "no_duplicate_worker_in_a_round": s["round_log"]["rounds_with_duplicate_worker"] == 0,
        "no_client_errors": s["clients"]["errors"] == 0,
    }
    if not a.churn:
        checks["every_round_had_all_pushes"] = s["round_log"]["rounds_short_of_all"] == 0
    s["slope_limit_mib_per_min"] = a.slope_limit
    s["checks"] = checks
    s["ok"] = all(checks.values())
    text = json.dumps(s, indent=1)
    if a.out:
        with open(a.out, "w") as f:
            f.write(text + "\n")
    print(json.dumps({k: v for k, v in s.items() if k != "samples"}, indent=1))
    return 0 if s["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
