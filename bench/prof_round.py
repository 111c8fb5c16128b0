"""Profile a small synchronous round: a server process and k worker processes,
each worker looping push(v, grad) -> pull(v + 1). py-spy attaches to the server
or to worker 0 after a warm-up and is stopped (SIGINT) before the end.

    .venv/bin/python bench/prof_round.py --workers 8 --rounds 2000 --profile server --out prof/k8-server
    .venv/bin/python bench/prof_round.py --workers 2 --params 748277 --exchange --rounds 600 --out prof/750k
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from bench_server import Server  # noqa: E402
from procstat import cpu_seconds, machine_busy  # noqa: E402

from rlps import ParameterServerClient  # noqa: E402


def worker(address, name, rounds, params, value, ready, progress, out, exchange=False, zero_copy=False):
    init = {"w": np.zeros(params, np.float32)}
    grad = {"w": np.full(params, value, np.float32)}
    c = ParameterServerClient(address, name=name, recycle=exchange, zero_copy=zero_copy)
    c.join(init)
    ready.wait()
    c.pull(0)
    for v in range(rounds):
        if exchange:  # what rlps workers and bench_round do: one message each way on the session
            c.exchange(v, grad, reward=value, loss=value)
        else:
            c.push(v, grad, reward=value, loss=value)
            c.pull(v + 1)
        if name == "p0":
            progress.value = v + 1
    out.put(name)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--workers", type=int, default=8)
    ap.add_argument("--rounds", type=int, default=2000)
    ap.add_argument("--params", type=int, default=9669)
    ap.add_argument("--profile", choices=("none", "server", "worker"), default="server")
    ap.add_argument("--rate", type=int, default=1000)
    ap.add_argument("--native", action="store_true")
    ap.add_argument("--idle", action="store_true", help="also keep idle samples")
    ap.add_argument("--warmup", type=int, default=100, help="rounds before py-spy attaches")
    ap.add_argument("--tail", type=int, default=50, help="rounds left when py-spy stops")
    ap.add_argument("--out", default="prof/round")
    ap.add_argument("--exchange", action="store_true",
                    help="workers call exchange() (recycling pulled buffers) instead of push() then pull()")
    ap.add_argument("--zero-copy", action="store_true", help="clients take shared-memory weights as views")
    ap.add_argument("--sum-dtype", default="auto", choices=("auto", "float64"), help="the server's --sum-dtype")
    a = ap.parse_args()
    os.makedirs(a.out, exist_ok=True)
    ctx = mp.get_context("spawn")
    server = Server(workers=a.workers, aggregator="sum", optimizer="sgd", barrier_timeout=600,
                    extra=("--sum-dtype", a.sum_dtype))
    try:
        ready, out, progress = ctx.Event(), ctx.Queue(), ctx.Value("i", 0)
        procs = [ctx.Process(target=worker, args=(server.address, f"p{i}", a.rounds, a.params, i + 1.0,
                                                  ready, progress, out, a.exchange, a.zero_copy))
                 for i in range(a.workers)]
        for p in procs:
            p.start()
        init = {"w": np.zeros(a.params, np.float32)}
        boot = ParameterServerClient(server.address, name="boot")
        deadline = time.monotonic() + 120
        while len(boot.status().workers) < a.workers and time.monotonic() < deadline:
            time.sleep(0.05)
        boot.join(init)
        boot.propose_initial(init)
        boot.leave()
        boot.close()
        ready.set()
        while progress.value < a.warmup:
            time.sleep(0.005)
        target = {"server": server.proc.pid, "worker": procs[0].pid}.get(a.profile)
        pids = {"server": server.proc.pid, **{f"p{i}": p.pid for i, p in enumerate(procs)}}
        spy = None
        if target:
            pyspy = shutil.which("py-spy", path=os.path.dirname(sys.executable)) or "py-spy"
            cmd = [pyspy, "record", "--pid", str(target), "-r", str(a.rate), "-f", "raw", "--threads",
                   "-o", os.path.join(a.out, "raw.txt")]
            cmd += ["--native"] if a.native else ["--nonblocking"]  # --native needs blocking sampling
            cmd += ["--idle"] if a.idle else []
            spy = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
            log = [spy.stdout.readline()]  # "py-spy> Sampling process ...": attached
        t0, r0 = time.monotonic(), progress.value
        cpu0 = {k: cpu_seconds(p) for k, p in pids.items()}
        m0 = machine_busy()
        while progress.value < a.rounds - a.tail:
            time.sleep(0.005)
        t1, r1 = time.monotonic(), progress.value
        cpu1 = {k: cpu_seconds(p) for k, p in pids.items()}
        m1 = machine_busy()
        spy_cpu = cpu_seconds(spy.pid) if spy else 0.0  # py-spy's own CPU, whole life (attach is short)
        if spy:
            spy.send_signal(signal.SIGINT)
            log += spy.stdout.readlines()
            spy.wait(60)
            open(os.path.join(a.out, "py-spy.log"), "w").write("".join(log))
        for _ in procs:
            out.get(timeout=600)
        for p in procs:
            p.join(30)
        window = t1 - t0
        info = {"workers": a.workers, "params": a.params, "profile": a.profile, "rate": a.rate,
                "native": a.native, "idle": a.idle, "window_s": window, "rounds": r1 - r0,
                "ms_per_round": window / (r1 - r0) * 1000,
                "cpu_s": {k: cpu1[k] - cpu0[k] for k in pids},
                "cpu_frac": {k: (cpu1[k] - cpu0[k]) / window for k in pids},
                "machine_busy_cores": (m1[0] - m0[0]) / window,
                "pyspy_cores": spy_cpu / window}
        info["others_cores"] = info["machine_busy_cores"] - sum(info["cpu_frac"].values()) - info["pyspy_cores"]
        json.dump(info, open(os.path.join(a.out, "info.json"), "w"), indent=1)
        print(json.dumps({k: info[k] for k in ("workers", "profile", "window_s", "rounds", "ms_per_round")}),
              "cpu server %.2f, p0 %.2f, all workers %.2f, py-spy %.2f, machine %.2f, others %.2f cores" % (
                  info["cpu_frac"]["server"], info["cpu_frac"]["p0"],
                  sum(v for k, v in info["cpu_frac"].items() if k != "server"), info["pyspy_cores"],
                  info["machine_busy_cores"], info["others_cores"]))
    finally:
        server.close()


if __name__ == "__main__":
    main()
