"""Time to solve: `rlps train` with 1 and 2 workers beside Stable-Baselines3 PPO (Zoo hyperparameters).

All systems are judged by one rule. Every E env steps, training pauses for a 10-episode
deterministic evaluation (argmax for Discrete, the Gaussian mean for Box) on an env of its
own. Time to solve is the training wall time at the first evaluation whose mean reaches the
threshold. Each run is a subprocess of its own, so start-up and imports count:

    time_to_solve = (wall at the start of the solving eval - t_launch)
                    - (eval_seconds of the evaluations before it)

t_launch is time.time() just before Popen. Also reported: when the mean of the last 10
training episodes first reaches the threshold (same clock), the eval time that was left
out, and env steps. A run that does not solve within its budget is reported as not
solved; the medians are over the solved runs and say how many there were.

Runs are interleaved (seed 1: sb3, rlps-1w, rlps-2w; seed 2: ...) so that drift in machine
speed hits every system alike. Both sides write evals.jsonl in one format (see
bench/sb3_solve.py), which read_run() parses for both.

    .venv/bin/python bench/bench_solve.py [--task cartpole|lunarlander|halfcheetah|all]
        [--seeds 1 2 3] [--systems sb3 rlps-2w] [--out runs.jsonl] [--max-seconds 300]

Each run gets --max-seconds of wall time (evaluations included: both systems stop on that
clock), and a solve counts only if its time to solve is within it. halfcheetah is a fixed
budget instead: the return of the last evaluation within the budget (default 900 s, i.e. 15
minutes a run, 45 minutes a seed). It is not part of `all`.

The SB3 run keeps torch's default thread count (2 on 2 cores), as the Zoo does; the rlps
workers run one thread each. --sb3-threads 1 pins SB3 to one. On a machine that is busy
with other work, SB3's two threads slow it down many times over, so run this on an idle
machine. Each JSON line records the load average at launch.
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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

SB3_SCRIPT = Path(__file__).with_name("sb3_solve.py")
SYSTEMS = ("sb3", "rlps-1w", "rlps-2w")


@dataclass(frozen=True)
class Task:
    env: str
    env_kwargs: dict[str, Any]
    seeds: int
    threshold: float | None  # None: a fixed budget, scored by the last evaluation's return
    eval_every: int
    max_env_steps: int
    max_seconds: float
    stop: str = "both"  # both: until the eval and the last-10 mean reached the threshold; eval: the eval


TASKS: dict[str, Task] = {
    # SB3 also stops at the Zoo's n_timesteps (1e5 and 1e6), the horizon of its schedules.
    "cartpole": Task("CartPole-v1", {}, 5, 475.0, 5_000, 500_000, 300.0),
    # The last-10 training mean of LunarLander can take far longer than the evaluation (SB3's had
    # not reached 200 after 25 minutes here): its runs stop at the solving evaluation, and
    # report the last-10 mean only where it came first.
    "lunarlander": Task("LunarLander-v3", {"continuous": True}, 3, 200.0, 25_000, 1_000_000, 1200.0, "eval"),
    "halfcheetah": Task("HalfCheetah-v5", {}, 1, None, 50_000, 10**9, 900.0),
}
ALL = ("cartpole", "lunarlander")
NEVER = 1e9  # the "threshold" of a fixed-budget run: train until the budget ends


def command(system: str, task: Task, seed: int, max_seconds: float, run_dir: Path,
            sb3_threads: int = 0) -> list[str]:
    """The command line of one run. Both sides get the same evaluation and budget flags."""
    threshold = NEVER if task.threshold is None else task.threshold
    common = ["--env", task.env, "--env-kwargs", json.dumps(task.env_kwargs), "--seed", str(seed),
              "--eval-every", str(task.eval_every), "--eval-episodes", "10",
              "--max-env-steps", str(task.max_env_steps), "--max-seconds", str(max_seconds)]
    if system == "sb3":
        return [sys.executable, str(SB3_SCRIPT), *common, "--threshold", str(threshold),
                "--torch-threads", str(sb3_threads), "--stop", task.stop, "--out", str(run_dir)]
    workers = system.removeprefix("rlps-").removesuffix("w")
    return [sys.executable, "-m", "rlps.cli", "train", *common, "--workers", workers,
            "--target-reward", str(threshold), "--stop-rule", task.stop, "--max-rounds", "0",
            "--no-progress", "--run-dir", str(run_dir)]


@dataclass
class RunLog:
    """What a run left in its folder: evaluation lines, the train10 line, done.json."""
    evals: list[dict[str, Any]] = field(default_factory=list)
    train10: dict[str, Any] | None = None
    done: dict[str, Any] | None = None


def read_run(run_dir: Path) -> RunLog:
    """Parse DIR/evals.jsonl and DIR/done.json, the format both systems write. A missing
    file or a torn last line (a killed run) leaves what was read so far."""
    log = RunLog()
    path = run_dir / "evals.jsonl"
    lines = path.read_text().splitlines() if path.exists() else []
    for line in lines:
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        if rec.get("kind") == "train10":
            log.train10 = log.train10 or rec
        elif "mean" in rec:
            log.evals.append(rec)
    log.evals.sort(key=lambda r: r["wall"])
    if (run_dir / "done.json").exists():
        try:
            log.done = json.loads((run_dir / "done.json").read_text())
        except json.JSONDecodeError:
            pass
    return log


def train_time(log: RunLog, wall: float, t_launch: float) -> tuple[float, float]:
    """(training seconds at `wall`, eval seconds before it): the wall time since launch
    minus the evaluations that started earlier."""
    before = sum(e["eval_seconds"] for e in log.evals if e["wall"] < wall)
    return wall - t_launch - before, before


def score(log: RunLog, t_launch: float, task: Task, max_seconds: float) -> dict[str, Any]:
    """The one success rule, applied to one run's log."""
    out: dict[str, Any] = {"solved": False, "time_to_solve": None, "env_steps_to_solve": None,
                           "eval_seconds_before_solve": None, "train10_time": None,
                           "train10_env_steps": None, "n_evals": len(log.evals),
                           "eval_seconds_total": sum(e["eval_seconds"] for e in log.evals)}
    if task.threshold is None:  # fixed budget: the last evaluation inside it
        inside = [e for e in log.evals if train_time(log, e["wall"], t_launch)[0] <= max_seconds]
        if inside:
            last = inside[-1]
            out.update(final_mean=last["mean"], final_env_steps=last["env_steps"],
                       final_time=train_time(log, last["wall"], t_launch)[0])
        return out
    for e in log.evals:
        t, before = train_time(log, e["wall"], t_launch)
        if e["mean"] >= task.threshold and t <= max_seconds:
            out.update(solved=True, time_to_solve=t, env_steps_to_solve=e["env_steps"],
                       eval_seconds_before_solve=before)
            break
    if log.train10 is not None:
        t, _ = train_time(log, log.train10["wall"], t_launch)
        if t <= max_seconds:
            out.update(train10_time=t, train10_env_steps=log.train10["env_steps"])
    return out


def run_one(system: str, task: Task, seed: int, max_seconds: float, run_dir: Path,
            sb3_threads: int = 0) -> dict[str, Any]:
    """Launch one run, wait for it, and score it. Its output goes to run_dir/output.log. The
    hard timeout only catches a run that ignores its own budget."""
    run_dir.mkdir(parents=True, exist_ok=True)
    argv = command(system, task, seed, max_seconds, run_dir, sb3_threads)
    load = os.getloadavg()[0]
    with open(run_dir / "output.log", "w") as logf, tempfile.TemporaryDirectory() as cwd:
        t_launch = time.time()
        proc = subprocess.Popen(argv, cwd=cwd, stdout=logf, stderr=subprocess.STDOUT,
                                start_new_session=True)
        try:
            rc = proc.wait(timeout=2 * max_seconds + 120)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, 9)  # its own session: the run and its workers, nothing else
            rc = proc.wait()
        wall_total = time.time() - t_launch
    log = read_run(run_dir)
    done = log.done or {}
    return {"task": task.env, "env_kwargs": task.env_kwargs, "system": system, "seed": seed,
            "threshold": task.threshold, "eval_every": task.eval_every, "max_seconds": max_seconds,
            **score(log, t_launch, task, max_seconds),
            "wall_total": wall_total, "env_steps_total": done.get("env_steps"),
            "reason": done.get("reason", f"no done.json (exit {rc})"), "returncode": rc,
            "torch_threads": done.get("torch_threads"), "load_at_launch": load,
            "run_dir": "/".join(run_dir.parts[-2:]), "argv": portable(argv, run_dir)}


def portable(argv: list[str], run_dir: Path) -> list[str]:
    """The command as a reader can run it: no path of this machine (python, the run folder,
    the repository) in the JSON lines that docs/results/bench keeps."""
    repo = str(Path(__file__).resolve().parents[1]) + "/"
    base = str(run_dir.parents[1]) + "/"
    return ["python", *(a.replace(base, "").replace(repo, "") for a in argv[1:])]


def fmt(xs: list[float], digits: int = 1) -> str:
    """Median [min-max] of the values there are."""
    if not xs:
        return "-"
    return f"{statistics.median(xs):.{digits}f} [{min(xs):.{digits}f}-{max(xs):.{digits}f}]"


def med(rows: list[dict[str, Any]], key: str) -> float | None:
    xs = [r[key] for r in rows if r.get(key) is not None]
    return statistics.median(xs) if xs else None


def ratio(a: float | None, b: float | None) -> str:
    return f"{a / b:.2f}" if a is not None and b else "-"


def table(task: Task, rows: list[dict[str, Any]], systems: list[str]) -> str:
    """Per system: medians and ranges, then the ratios of medians."""
    by = {s: [r for r in rows if r["system"] == s] for s in systems}
    lines = [f"== {task.env} {json.dumps(task.env_kwargs) if task.env_kwargs else ''}"]
    if task.threshold is None:
        lines.append(f"fixed budget: return of the last evaluation within {rows[0]['max_seconds']:.0f} s"
                     f" of training (eval every {task.eval_every} env steps)")
        lines.append(f"{'system':9} {'runs':>4}  {'return':>26}  {'env steps':>30}  {'eval s':>20}")
        for s, rs in by.items():
            got = [r for r in rs if r.get("final_mean") is not None]
            lines.append(f"{s:9} {len(got)}/{len(rs)}  {fmt([r['final_mean'] for r in got]):>26}  "
                         f"{fmt([r['final_env_steps'] for r in got], 0):>30}  "
                         f"{fmt([r['eval_seconds_total'] for r in rs]):>20}")
        key = "final_mean"
    else:
        lines.append(f"threshold {task.threshold:g}, 10-episode deterministic eval every "
                     f"{task.eval_every} env steps; median [min-max] over the solved runs")
        lines.append(f"{'system':9} {'solved':>6}  {'time to solve s':>22}  {'env steps to solve':>26}  "
                     f"{'eval s left out':>18}  {'last-10 s (reached)':>26}  {'last-10 env steps':>26}")
        for s, rs in by.items():
            ok = [r for r in rs if r["solved"]]
            t10 = [r for r in rs if r["train10_time"] is not None]
            lines.append(
                f"{s:9} {len(ok)}/{len(rs):<4}  {fmt([r['time_to_solve'] for r in ok]):>22}  "
                f"{fmt([r['env_steps_to_solve'] for r in ok], 0):>26}  "
                f"{fmt([r['eval_seconds_before_solve'] for r in ok]):>18}  "
                f"{fmt([r['train10_time'] for r in t10]) + f' ({len(t10)}/{len(rs)})':>26}  "
                f"{fmt([r['train10_env_steps'] for r in t10], 0):>26}")
        key = "time_to_solve"
    m = {s: med(rs, key) for s, rs in by.items()}
    steps = {s: med(rs, "env_steps_to_solve") for s, rs in by.items()}
    what = "return" if task.threshold is None else "time"
    pairs = [("rlps-2w", "sb3"), ("rlps-1w", "sb3"), ("rlps-2w", "rlps-1w")]
    parts = [f"{a} / {b}: {what} {ratio(m.get(a), m.get(b))}"
             + ("" if task.threshold is None else f", env steps {ratio(steps.get(a), steps.get(b))}")
             for a, b in pairs if a in by and b in by]
    if parts:
        lines.append("ratios of medians: " + "; ".join(parts))
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--task", choices=[*TASKS, "all"], default="all")
    p.add_argument("--seeds", type=int, nargs="+", help="default: the task's (5 cartpole, 3 lunarlander)")
    p.add_argument("--systems", nargs="+", choices=SYSTEMS, default=list(SYSTEMS))
    p.add_argument("--max-seconds", type=float,
                   help="wall-time budget per run, as both systems apply it (default: the task's)")
    p.add_argument("--sb3-threads", type=int, default=0,
                   help="torch threads of the SB3 run; 0 (default) leaves torch's default, as the Zoo does")
    p.add_argument("--out", type=Path, help="JSON lines of every run (default: WORK_DIR/runs.jsonl)")
    p.add_argument("--work-dir", type=Path, help="run folders (default: a new temp dir, kept)")
    a = p.parse_args()
    work = a.work_dir or Path(tempfile.mkdtemp(prefix="bench_solve_"))
    out = a.out or work / "runs.jsonl"
    out.parent.mkdir(parents=True, exist_ok=True)
    names = list(ALL) if a.task == "all" else [a.task]
    print(f"{os.cpu_count()} CPUs; run folders and JSON lines (--work-dir, --out) as given", flush=True)
    tables = []
    for name in names:
        task = TASKS[name]
        seeds = a.seeds or list(range(1, task.seeds + 1))
        budget = a.max_seconds or task.max_seconds
        rows = []
        for seed in seeds:  # interleaved: every system once per seed
            for system in a.systems:
                r = run_one(system, task, seed, budget, work / name / f"{system}-s{seed}", a.sb3_threads)
                rows.append(r)
                with out.open("a") as f:
                    f.write(json.dumps(r) + "\n")
                got = (f"final {r.get('final_mean')}" if task.threshold is None else
                       f"solved in {r['time_to_solve']:.1f} s, {r['env_steps_to_solve']} steps"
                       if r["solved"] else "NOT solved")
                t10 = ("last-10 not reached" if r["train10_time"] is None else
                       f"last-10 at {r['train10_time']:.1f} s, {r['train10_env_steps']} steps")
                print(f"{name} seed {seed} {system}: {got}; {t10} ({r['reason']}, "
                      f"wall {r['wall_total']:.1f} s)", flush=True)
        tables.append(table(task, rows, a.systems))
        print("\n" + tables[-1] + "\n", flush=True)
    if len(tables) > 1:
        print("\n\n".join(tables))


if __name__ == "__main__":
    main()
