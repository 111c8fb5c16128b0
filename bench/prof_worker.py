"""Where a round's time goes in a real worker: collect, forward/backward, push + barrier + pull, load.

Starts an rlps server in this process and ``--workers`` worker processes with the tuned
preset of ``--env`` (or ``--preset``), for ``--seconds``. Each worker runs the real
``Worker`` with timers around its parts (the timers are this script's, wrapped around
the worker's functions in the worker process; nothing in rlps is changed):

* collect: ``collect_rollout`` (env steps, the batched policy forward, GAE), per rollout;
* gradient: ``compute_gradients`` (the PPO loss, backward, the grad-norm clip), per round;
* exchange: ``Worker.exchange`` less ``load``: the push, the wait at the barrier and the
  answer with the next weights;
* load: copying the pulled weights into the policy.

The server's round records split the exchange further: the barrier wait of a worker is
the time from its push to the round's close (duration - lag). Prints each part's share of
the workers' wall time and its mean per round.

    .venv/bin/python bench/prof_worker.py [--env CartPole-v1] [--workers 2] [--seconds 20]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

#: Runs in each worker process: the real worker, with perf_counter totals around its parts.
WORKER = r"""
import atexit, json, sys, time
import rlps.worker.ppo as ppo
import rlps.worker.worker as ww
from rlps.worker.cli import main

totals = {"collect": 0.0, "gradient": 0.0, "exchange": 0.0, "load": 0.0, "rounds": 0, "rollouts": 0}
t0 = time.perf_counter()

def timed(fn, key, count=None):
    def wrapper(*a, **k):
        t = time.perf_counter()
        try:
            return fn(*a, **k)
        finally:
            totals[key] += time.perf_counter() - t
            if count:
                totals[count] += 1
    return wrapper

ww.collect_rollout = timed(ww.collect_rollout, "collect", "rollouts")
ppo.compute_gradients = timed(ppo.compute_gradients, "gradient")
ww.Worker.exchange = timed(ww.Worker.exchange, "exchange", "rounds")
ww.Worker.load = timed(ww.Worker.load, "load")

@atexit.register
def report():
    totals["wall"] = time.perf_counter() - t0
    with open(sys.argv[1], "w") as f:
        json.dump(totals, f)

sys.exit(main(sys.argv[2:]))
"""


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env", default="CartPole-v1")
    ap.add_argument("--env-kwargs", default="{}")
    ap.add_argument("--preset", default="tuned")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--warmup", type=float, default=3.0, help="seconds of rounds left out at the start")
    a = ap.parse_args(argv)

    from rlps.cli import _build
    from rlps.server.app import ServerConfig, ServerHandle
    from rlps.server.cli import settings_from

    train_argv = ["train", "--env", a.env, "--env-kwargs", a.env_kwargs, "--preset", a.preset,
                  "--workers", str(a.workers)]
    p, _ = _build(train_argv, "train")
    args = p.parse_args(train_argv)
    from rlps.cli.train import worker_argv

    records: list = []
    server = ServerHandle(ServerConfig(settings_from(args), host="127.0.0.1", port=0, metrics_port=0)).start()
    server.call(lambda: server.core.listeners.append(records.append))
    tmp = Path(tempfile.mkdtemp(prefix="prof_worker-"))
    procs = []
    try:
        for i in range(a.workers):
            cmd = [sys.executable, "-c", WORKER, str(tmp / f"w{i}.json"), "--server", server.address, "--name",
                   f"w{i}", "--quiet", *worker_argv(args)]
            procs.append(subprocess.Popen(cmd, env=dict(os.environ, OMP_NUM_THREADS="1")))
        time.sleep(a.seconds)
    finally:
        for proc in procs:
            proc.terminate()
        for proc in procs:
            proc.wait(30)
        server.stop()
    parts = [json.loads((tmp / f"w{i}.json").read_text()) for i in range(a.workers)]
    t_start = records[0].time + a.warmup if records else 0.0
    kept = [r for r in records if r.time >= t_start]
    waits = [r.duration - w["lag"] for r in kept for w in r.workers]
    round_s = [b.time - r.time for r, b in zip(kept, kept[1:])]
    print(f"{a.env} preset {a.preset} ({args.envs} envs x {args.min_steps // args.envs} steps, "
          f"{args.minibatches} minibatches x {args.epochs} epochs), {a.workers} workers, {a.seconds:g} s")
    print(f"rounds {len(records)}, {statistics.mean(round_s) * 1e3:.2f} ms a round (median "
          f"{statistics.median(round_s) * 1e3:.2f}); barrier wait after a push (server) median "
          f"{statistics.median(waits) * 1e3:.2f} ms")
    print(f"{'part':<10}{'share of wall':>15}{'ms a round':>12}")
    for key in ("collect", "gradient", "exchange", "load"):
        shares = [w[key] / w["wall"] for w in parts]
        per = [w[key] / max(w["rounds"], 1) * 1e3 for w in parts]
        if key == "exchange":  # Worker.exchange's own time includes load
            shares = [(w["exchange"] - w["load"]) / w["wall"] for w in parts]
            per = [(w["exchange"] - w["load"]) / max(w["rounds"], 1) * 1e3 for w in parts]
        print(f"{key:<10}{statistics.mean(shares) * 100:>14.1f}%{statistics.mean(per):>12.3f}")
    rest = [1 - (w["collect"] + w["gradient"] + w["exchange"]) / w["wall"] for w in parts]
    print(f"{'other':<10}{statistics.mean(rest) * 100:>14.1f}%   (start-up, imports, join, the loop itself)")
    print(json.dumps({"env": a.env, "workers": a.workers, "records": len(records), "parts": parts}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
