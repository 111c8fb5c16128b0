"""Profile 40 MB pushes into a round that does not close (workers=3, two pushes per server).

Per repetition: a fresh `rlps server --workers 3`, a client process that joins as two
workers and proposes the initial weights, then two timed pushes of 10M float32, py-spy
attached (to the server or the client) for each push on its own. Push 1 and push 2 of
all repetitions are merged separately into OUT/first and OUT/second.

    .venv/bin/python bench/prof_push.py --reps 5 --profile server --out prof/push-server
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import shutil
import signal
import statistics
import subprocess
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from bench_server import Server  # noqa: E402
from procstat import cpu_seconds, machine_busy  # noqa: E402

from rlps import ParameterServerClient  # noqa: E402


def client(n, cmds, results):
    init = {"w": np.zeros(n, np.float32)}
    grad = {"w": np.ones(n, np.float32)}
    while (address := cmds.get()) is not None:
        cs = [ParameterServerClient(address, name=f"c{i}") for i in range(2)]
        for c in cs:
            c.join(init)
        cs[0].propose_initial(init)
        for c in cs:
            results.put("ready")
            cmds.get()  # go
            t0 = time.perf_counter()
            c.push(0, grad, reward=0.0, loss=1.0)
            results.put(time.perf_counter() - t0)
        for c in cs:
            c.close()


def attach(pid, rate, out, native):
    pyspy = shutil.which("py-spy", path=os.path.dirname(sys.executable)) or "py-spy"
    cmd = [pyspy, "record", "--pid", str(pid), "-r", str(rate), "-f", "raw", "--threads", "-o", out]
    cmd += ["--native"] if native else ["--nonblocking"]
    spy = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    spy.stdout.readline()  # "py-spy> Sampling process ...": attached
    return spy


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--mb", type=int, default=40)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--profile", choices=("none", "server", "client"), default="server")
    ap.add_argument("--rate", type=int, default=1000)
    ap.add_argument("--native", action="store_true")
    ap.add_argument("--out", default="prof/push")
    a = ap.parse_args()
    os.makedirs(a.out, exist_ok=True)
    n = a.mb * 1_000_000 // 4
    ctx = mp.get_context("spawn")
    cmds, results = ctx.Queue(), ctx.Queue()
    proc = ctx.Process(target=client, args=(n, cmds, results))
    proc.start()
    # Push 1 lands in a fresh server (first touch of the staging buffer and the float64
    # sums); push 2 is the steady state. Each is profiled and reported on its own.
    runs = {which: {"merged": {}, "times": [], "cpu": {"server": 0.0, "client": 0.0}, "others": 0.0}
            for which in ("first", "second")}
    try:
        for rep in range(a.reps):
            server = Server(workers=3, aggregator="sum", optimizer="sgd", barrier_timeout=600)
            try:
                cmds.put(server.address)
                for which, r in runs.items():
                    assert results.get(timeout=300) == "ready"
                    target = {"server": server.proc.pid, "client": proc.pid}.get(a.profile)
                    raw = os.path.join(a.out, f"raw-{rep}-{which}.txt")
                    spy = attach(target, a.rate, raw, a.native) if target else None
                    c0 = {"server": cpu_seconds(server.proc.pid), "client": cpu_seconds(proc.pid)}
                    m0 = machine_busy()
                    cmds.put("go")
                    t = results.get(timeout=300)
                    m1 = machine_busy()
                    ds, dc = cpu_seconds(server.proc.pid) - c0["server"], cpu_seconds(proc.pid) - c0["client"]
                    r["cpu"]["server"] += ds
                    r["cpu"]["client"] += dc
                    r["others"] += (m1[0] - m0[0]) - ds - dc  # includes py-spy and kernel softirq
                    if spy:
                        spy.send_signal(signal.SIGINT)
                        spy.communicate(timeout=60)
                        for line in open(raw):
                            stack, k = line.rstrip("\n").rsplit(" ", 1)
                            r["merged"][stack] = r["merged"].get(stack, 0) + int(k)
                    r["times"].append(t)
                print(f"rep {rep}: push 1 {runs['first']['times'][-1] * 1000:.0f} ms, "
                      f"push 2 {runs['second']['times'][-1] * 1000:.0f} ms", flush=True)
            finally:
                server.close()
    finally:
        cmds.put(None)
        proc.join(30)
    nbytes = n * 4
    for which, r in runs.items():
        d = os.path.join(a.out, which)
        os.makedirs(d, exist_ok=True)
        if r["merged"]:
            with open(os.path.join(d, "raw.txt"), "w") as f:
                for stack, k in r["merged"].items():
                    f.write(f"{stack} {k}\n")
        times, cpu, total = r["times"], r["cpu"], sum(r["times"])
        info = {"profile": a.profile, "rate": a.rate, "native": a.native, "mb": a.mb, "push": which,
                "pushes": len(times), "push_s": times, "window_s": total, "rounds": len(times),
                "median_ms": statistics.median(times) * 1000,
                "median_gbps": nbytes / statistics.median(times) / 1e9,
                "cpu_ms_per_push": {k: v / len(times) * 1000 for k, v in cpu.items()},
                "cpu_frac": {k: v / total for k, v in cpu.items()}, "others_cores": r["others"] / total}
        json.dump(info, open(os.path.join(d, "info.json"), "w"), indent=1)
        print(f"push {1 if which == 'first' else 2} ({which}): {len(times)} x {nbytes / 1e6:.0f} MB, median "
              f"{info['median_ms']:.0f} ms = {info['median_gbps']:.2f} GB/s; CPU per push: server "
              f"{info['cpu_ms_per_push']['server']:.0f} ms, client {info['cpu_ms_per_push']['client']:.0f} ms; "
              f"others (incl. py-spy) {info['others_cores']:.2f} cores")


if __name__ == "__main__":
    main()
