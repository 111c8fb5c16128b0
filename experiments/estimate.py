"""``rlps experiment --estimate``: how long a grid will take here, from short real runs.

Speed depends on the machine, its load and the environment far more than on
the rule, so one measuring run per (environment, network) is enough; the grid
is extrapolated from each one's steady speed (start-up and the first
rollout, before the first round is logged, are left out of the speed and
counted once, in the measuring run's wall time).
"""

from __future__ import annotations

import contextlib
import json
import os
import time
from dataclasses import replace
from pathlib import Path
from typing import Any, Sequence

from .grid import EnvSpec, RunSpec
from .paper import BASELINE
from .scheduler import Scheduler
from .stats import rollout_rounds
from .store import atomic_write_json, portable_command, read_round_text, round_log_path
from .views import View

ESTIMATE_FILE = "estimate.json"


def measure_rounds(path: Path | None) -> dict[str, float] | None:
    """Steady speed of a finished run from its round log (``rounds.jsonl`` or, packed,
    ``rounds.jsonl.gz``; a run folder is looked into): seconds per round and
    per env step between the first and the last rollout start (a round whose
    env_steps grew; `rlps train` runs K x M rounds per rollout), or over all
    rounds when there was only one rollout."""
    recs = []
    if path is not None and Path(path).is_dir():
        path = round_log_path(Path(path))
    if path is None or not Path(path).exists():
        return None
    for line in read_round_text(Path(path)).splitlines():
        with contextlib.suppress(json.JSONDecodeError):
            recs.append(json.loads(line))
    recs = [r for r in recs if "time" in r and "env_steps" in r]
    if len(recs) < 2:
        return None
    t = [float(r["time"]) for r in recs]
    s = [float(r["env_steps"]) for r in recs]
    idx = rollout_rounds(s)
    a, b = (int(idx[0]), int(idx[-1])) if len(idx) >= 2 else (0, len(recs) - 1)
    steady = t[b] - t[a]
    return {
        "rounds": len(recs),
        "rollouts": int(len(idx)),
        "env_steps": s[-1],
        "steady_seconds": steady,
        "seconds_per_round": steady / max(1, b - a),
        "seconds_per_env_step": steady / max(1.0, s[b] - s[a]),
        "env_steps_per_rollout": (s[b] - s[a]) / max(1, len(idx) - 1) if len(idx) >= 2 else s[-1],
        "first_round_time": t[0],
    }


def run_seconds(m: dict[str, float], env: EnvSpec) -> float:
    """Expected wall time of a run of ``env``'s budget: the measuring run's wall
    time plus the rest of the budget at the measured steady speed."""
    candidates = []
    if env.max_rounds:
        candidates.append(m["wall"] + m["seconds_per_round"] * max(0.0, env.max_rounds - m["rounds"]))
    if env.max_env_steps:
        candidates.append(m["wall"] + m["seconds_per_env_step"] * max(0.0, env.max_env_steps - m["env_steps"]))
    return min(candidates)


def cell_of(r: RunSpec) -> str:
    return f"{r.env.label}/{r.net}"


def measure(expdir: Path, runs: Sequence[RunSpec], train_cmd: Sequence[str], rounds: int) -> dict[str, Any] | None:
    """One measuring run of ``rounds`` rounds per cell, under ``EXP/calibration``; None if one fails."""
    cells: dict[str, RunSpec] = {}
    for r in runs:
        cells.setdefault(cell_of(r), r)
    rule = BASELINE if any(x.rule == BASELINE for x in runs) else None
    calib = expdir / "calibration"
    view = View(len(cells), 0)
    results: dict[str, Any] = {}
    for cell, r in cells.items():
        probe = replace(r, rule=rule or r.rule, seed=0, env=replace(r.env, max_rounds=rounds, max_env_steps=None))
        sched = Scheduler(calib, [probe], train_cmd, 1, view, None)
        t0 = time.monotonic()
        outcome = sched.run()[0]
        wall = time.monotonic() - t0
        m = measure_rounds(probe.run_dir(calib))
        if outcome.state != "done" or m is None:
            print(f"estimate: measuring run for {cell} did not finish ({outcome.state}); see {sched.log_path(probe)}")
            return None
        m["wall"] = wall
        m["cpu_seconds"] = outcome.cpu_seconds
        m["load_average"] = os.getloadavg()[0]
        results[cell] = m
    return results


def estimate(expdir: Path, runs: Sequence[RunSpec], train_cmd: Sequence[str], parallel: int, rounds: int) -> int:
    """Measure one short run per (environment, network), extrapolate the grid, write ``estimate.json``."""
    results = measure(expdir, runs, train_cmd, rounds)
    if results is None:
        return 1
    per_cell: dict[str, list[float]] = {}
    for r in runs:
        per_cell.setdefault(cell_of(r), []).append(run_seconds(results[cell_of(r)], r.env))
    total = sum(sum(v) for v in per_cell.values())
    lines = []
    for cell, secs in per_cell.items():
        m = results[cell]
        lines.append(
            f"{cell}: measuring run {m['rounds']} rounds / {m['env_steps']:,.0f} env steps in {m['wall']:.1f} s "
            f"({m['cpu_seconds'] or 0:.1f} s CPU, load average {m['load_average']:.1f}); steady {m['seconds_per_round']:.3f} s/round, "
            f"{1e3 * m['seconds_per_env_step']:.3f} ms/env step -> {len(secs)} runs x {secs[0] / 60:.1f} min"
        )
    wall = total / parallel
    out = {"cells": results, "runs": len(runs), "parallel": parallel, "total_run_seconds": total, "expected_wall_seconds": wall,
           "measured_with": portable_command(train_cmd), "measuring_rounds": rounds, "when": time.time()}
    atomic_write_json(expdir / ESTIMATE_FILE, out)
    print("\n".join(lines))
    print(f"grid: {len(runs)} runs, {total / 3600:.2f} h of runs, {parallel} at a time -> about {wall / 3600:.2f} h "
          f"(assumes the measured speed holds at this parallelism); written to {expdir / ESTIMATE_FILE}")
    return 0
