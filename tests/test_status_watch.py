"""`rlps status --watch`: the live view of a real server, rendered through rich's console capture."""

from __future__ import annotations

import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from rich.console import Console

from conftest import clients, model
from rlps.cli.status import render, rounds_per_second
from rlps.v1 import parameter_server_pb2 as pb


def text_of(renderable, width: int = 160) -> str:
    console = Console(width=width, color_system=None)
    with console.capture() as captured:
        console.print(renderable)
    return captured.get()


def run_rounds(cs, init, start: int, n: int) -> None:
    for v in range(start, start + n):
        with ThreadPoolExecutor(len(cs)) as ex:
            list(ex.map(lambda i: cs[i].push(v, {k: np.full(x.shape, 0.1 * (i + 1), x.dtype) for k, x in init.items()},
                                             reward=10.0 * (i + 1), loss=1.0), range(len(cs))))
        cs[0].pull(v + 1)


def rlps(*args: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if not k.startswith("RLPS_")}
    env["COLUMNS"] = "160"  # rich's width when stdout is not a terminal
    return subprocess.run([sys.executable, "-m", "rlps.cli", *args], capture_output=True, text=True, timeout=120,
                          env=env)


def test_view_of_a_real_server(make_server):
    s = make_server(workers=2, aggregator="r-weighted")
    init = model()
    cs = clients(s, 2, init)
    run_rounds(cs, init, 0, 1)
    prev = cs[0].status()
    run_rounds(cs, init, 1, 2)
    cur = cs[0].status()
    assert cur.version == 3 and len(cur.last_round) == 2
    out = text_of(render(prev, cur, 2.0, title=s.address))
    assert f"round {cur.round}" in out and "version 3" in out
    assert s.address in out and "r-weighted" in out and "workers 2/2 active" in out
    for w in cur.workers:
        assert w.name in out  # w0, w1
    for w in cur.last_round:
        assert f"{w.weight:.4f}" in out and f"{w.reward:.2f}" in out
    assert "reward (mean)" in out and f"{(10.0 + 20.0) / 2:.2f}" in out
    # rounds/s from the change of rounds_completed between the two polls
    rate, averaged = rounds_per_second(prev, cur, 2.0)
    assert not averaged and rate == (cur.rounds_completed - prev.rounds_completed) / 2.0
    # first frame: no previous poll, the average since the server started
    assert "(avg)" in text_of(render(None, cur, 0.0))


def test_view_of_a_status_message():
    """Every field of the contract, by hand: lag, last push, weight and reward by worker id,
    drops, diagnostics."""
    cur = pb.StatusResponse(
        round=41, version=41, active_workers=1, initialized=True, rounds_completed=41, stragglers_dropped=3,
        uptime_seconds=3725.0, pushes_in_round=1,
        settings=pb.RunSettings(barrier_size=2, aggregator="l-weighted", optimizer="adam", learning_rate=5e-3),
        workers=[pb.WorkerInfo(worker_id="a", worker_index=0, name="alpha", active=True, last_pushed_version=41,
                               seconds_since_push=0.25, pushes=42, times_dropped=0),
                 pb.WorkerInfo(worker_id="b", worker_index=1, name="beta", active=False, last_pushed_version=38,
                               seconds_since_push=12.5, pushes=39, times_dropped=3),
                 pb.WorkerInfo(worker_id="c", worker_index=2, name="gamma", active=True, seconds_since_push=-1)],
        last_round=[pb.WorkerWeight(worker_id="a", worker_index=0, weight=0.75, reward=200.0, loss=0.5)],
        last_round_metrics={"approx_kl": 0.0123, "entropy": 0.61})
    prev = pb.StatusResponse()
    prev.CopyFrom(cur)
    prev.rounds_completed = 37
    out = text_of(render(prev, cur, 2.0))
    assert "round 41" in out and "version 41" in out and "rounds/s 2.00" in out and "uptime 1:02:05" in out
    assert "stragglers dropped 3" in out and "workers 1/2 active" in out
    rows = {name: line for line in out.splitlines() for name in ("alpha", "beta", "gamma") if f" {name} " in line}
    assert "0.2 s ago" in rows["alpha"] and "0.7500" in rows["alpha"] and "200.00" in rows["alpha"]
    assert " 42 " in rows["alpha"]
    assert "dropped" in rows["beta"] and "12.5 s ago" in rows["beta"] and " 3 " in rows["beta"]
    assert " 3 " in rows["beta"].split("ago")[1]  # lag 41 - 38
    assert rows["gamma"].count(" - ") >= 2  # no push yet: no last push, no lag, no weight
    assert "approx_kl" in out and "0.0123" in out and "entropy" in out


def test_watch_once_subprocess(make_server):
    s = make_server(workers=2, aggregator="sum")
    init = model()
    cs = clients(s, 2, init)
    run_rounds(cs, init, 0, 2)
    out = rlps("status", "--watch", "--once", "--server", s.address)
    assert out.returncode == 0, out.stderr
    assert "round 2" in out.stdout and "version 2" in out.stdout and "w0" in out.stdout and "w1" in out.stdout
    assert "Traceback" not in out.stderr


def test_json_status_unchanged(make_server):
    s = make_server(workers=1)
    out = rlps("status", "--server", s.address)
    assert out.returncode == 0, out.stderr
    assert '"barrier_size": 1' in out.stdout


def test_watch_unreachable_server_exits_1_with_one_line():
    out = rlps("status", "--watch", "--server", "127.0.0.1:1")
    assert out.returncode == 1, out.stdout + out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in out.stderr
    assert lines[0].startswith("rlps status: error: cannot reach the server at 127.0.0.1:1")
