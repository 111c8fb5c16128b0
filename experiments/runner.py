"""``rlps experiment``: run a grid of real local clusters, resumably.

Each run is ``rlps train ... --run-dir EXP/runs/<env>/<rule>/<net>/seed<k>``
in its own process group. The command

* skips runs whose ``done.json`` says they are complete (``store.done_state``,
  the one rule); packs a finished run's ``rounds.jsonl`` into
  ``rounds.jsonl.gz`` (also for runs finished earlier that still have a
  plain log, when a grid is resumed);
* restarts from scratch every run that was cut off: leftover processes of that
  run are stopped, the folder is removed and the run is launched again
  (``procs``, ``scheduler``);
* runs ``--parallel`` runs at a time (default: the usable cores divided by the
  workers per run, at least 1);
* keeps the resolved grid in ``EXP/experiment.json`` (so ``rlps experiment EXP``
  alone resumes it, and ``rlps report`` knows what is missing), the output of
  each run in ``EXP/logs/<key>.log`` and the state of every run in
  ``EXP/status.json``;
* on SIGINT/SIGTERM stops its runs and exits with 128 + the signal; if the
  runner itself is killed, its children get SIGINT from the kernel, and a
  later rerun stops any straggler by the marker in its environment.

This module only turns the command line into runs and hands them on; the
pieces live in ``store`` (the folder), ``procs`` (one run's processes),
``scheduler``, ``views`` and ``estimate``.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path
from typing import Any, Sequence

from . import grid as gridmod
from .estimate import estimate
from .grid import Grid, RunSpec
from .procs import default_train_cmd, resolve_command
from .scheduler import Scheduler, default_parallel
from .store import (
    EXPERIMENT_FILE,
    STATUS_FILE,
    conflicts,
    exclusive_lock,
    is_done,
    pack_finished,
    read_experiment,
    run_from_record,
    save_experiment,
)
from .views import make_view


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Flags of ``rlps experiment`` (called by the ``rlps`` dispatcher and by ``python -m rlps.experiments``)."""
    p.description = (
        "Run a grid of trainings (environments x aggregation rules x network sizes x seeds), "
        "each a local cluster started by `rlps train`. Resumable: finished runs are skipped, "
        "runs cut off are restarted from scratch. `rlps experiment EXPDIR` alone resumes the stored grid."
    )
    p.add_argument("expdir", help="experiment folder (runs/, logs/, experiment.json, status.json)")
    g = p.add_argument_group("grid (a preset or a file, overridden by the other flags; or flags alone)")
    g.add_argument("--preset", choices=sorted(gridmod.PRESETS), help="paper: the paper's Results grid; quick: about an hour on 2 cores; ll-claim: LunarLander, 7 rules x 10 seeds at 600k steps; ll-nets: the network sizes on LunarLander; others: BipedalWalker, HalfCheetah, HumanoidStandup at about 4 h in all on 2 cores")
    g.add_argument("--config", metavar="FILE", help="grid file (.toml, .yaml/.yml or .json)")
    g.add_argument("--env", action="append", metavar="ID[:JSON]", help='environment, e.g. CartPole-v1 or \'LunarLander-v3:{"continuous": true}\' (repeatable)')
    g.add_argument("--rules", metavar="R1,R2", help="aggregation rules, e.g. sum,avg,r-weighted,l-weighted,fedavg")
    g.add_argument("--seeds", metavar="N|a,b|a-b", help="number of seeds (0..N-1) or a list/range")
    g.add_argument("--nets", metavar="small,medium,large", help="network sizes (default small)")
    g.add_argument("--workers", type=int, help="workers per run (default 2; presets set their own)")
    g.add_argument("--max-rounds", type=int, help="budget of every environment in rounds")
    g.add_argument("--max-env-steps", type=int, help="budget of every environment in environment steps")
    g.add_argument("--train-args", metavar="'FLAGS'", help="extra flags for every `rlps train`, as one string")
    r = p.add_argument_group("running")
    r.add_argument("--parallel", type=int, help="runs at a time (default: usable cores // workers, at least 1)")
    r.add_argument("--train-cmd", metavar="'CMD'", help="command that runs one training (default: rlps train)")
    r.add_argument("--run-timeout", type=float, metavar="S", help="stop a run after S seconds (counted as failed)")
    r.add_argument("--no-progress", action="store_true", help="plain lines instead of the live view")
    r.add_argument("--dry-run", action="store_true", help="list the runs and their state, run nothing")
    r.add_argument("--estimate", action="store_true", help="measure one short real run per environment and network, print the grid's expected duration")
    r.add_argument("--estimate-rounds", type=int, default=31, help="rounds of each measuring run (31: three rollouts at 10 epochs)")


def resolve_runs(args: argparse.Namespace, expdir: Path) -> tuple[list[RunSpec], dict[str, Any] | None, Grid | None]:
    """The runs asked for: the flags' grid, or the stored one when the flags give none."""
    stored = read_experiment(expdir)
    g = gridmod.grid_from_args(
        preset=args.preset,
        config=args.config,
        envs=args.env,
        rules=args.rules,
        seeds=args.seeds,
        nets=args.nets,
        workers=args.workers,
        max_rounds=args.max_rounds,
        max_env_steps=args.max_env_steps,
        train_args=shlex.split(args.train_args) if args.train_args else None,
    )
    if g is None:
        if stored is None:
            raise ValueError(f"{expdir} holds no experiment yet: give --preset, --config or --env/--rules/budget")
        return [run_from_record(rec) for rec in stored["runs"].values()], stored, None
    runs = g.runs()
    clash = conflicts(stored, runs)
    if clash:
        raise ValueError(
            f"{len(clash)} run(s) already in {expdir / EXPERIMENT_FILE} with other settings "
            f"(e.g. {', '.join(clash[:3])}); use a new experiment folder"
        )
    return runs, stored, g


def dry_run(expdir: Path, runs: Sequence[RunSpec], train_cmd: Sequence[str], parallel: int) -> int:
    """List every run with its state and command line; start nothing."""
    state = {}
    for r in runs:
        rd = r.run_dir(expdir)
        state[r.key] = "done" if is_done(rd) else "restart" if rd.exists() else "todo"
    counts = {s: sum(v == s for v in state.values()) for s in ("done", "restart", "todo")}
    print(gridmod.describe(runs))
    print(f"done {counts['done']}, cut off (will restart) {counts['restart']}, to start {counts['todo']}; parallel {parallel}")
    for r in runs:
        print(f"{state[r.key]:8s} {r.key}: {' '.join(shlex.quote(a) for a in list(train_cmd) + r.train_argv('.'))}")
    return 0


def run_grid(args: argparse.Namespace, expdir: Path, runs: Sequence[RunSpec], train_cmd: Sequence[str], parallel: int) -> int:
    """Run what is not done yet, with a progress view; the exit code of ``run``."""
    packed = pack_finished(expdir, runs)
    if packed:
        print(f"packed the round logs of {packed} run(s) finished earlier (rounds.jsonl -> rounds.jsonl.gz)")
    todo = [r for r in runs if not is_done(r.run_dir(expdir))]
    n_done = len(runs) - len(todo)
    view = make_view(len(runs), n_done, rich=not args.no_progress and sys.stdout.isatty())
    with view:
        view.message(
            f"{gridmod.describe(runs)}\n{n_done} done (skipped), {len(todo)} to run, "
            f"{parallel} at a time; train command: {' '.join(train_cmd)}"
        )
        sched = Scheduler(expdir, todo, train_cmd, parallel, view, args.run_timeout)
        outcomes = sched.run()
    failed = [o for o in outcomes if o.state != "done"]
    n_ok = len(outcomes) - len(failed)
    print(f"finished: {n_ok} run(s) done now, {n_done} done before, {len(failed)} not done ({expdir / STATUS_FILE})")
    if sched.stop_requested is not None:
        return 128 + int(sched.stop_requested)
    return 1 if failed else 0


def run(args: argparse.Namespace) -> int:
    """``rlps experiment``; returns the exit code (0: every requested run done, 1: some failed,
    2: bad arguments or folder in use, 128 + signal: interrupted)."""
    expdir = Path(args.expdir)
    try:
        runs, stored, g = resolve_runs(args, expdir)
    except (ValueError, OSError) as e:
        print(f"rlps experiment: {e}", file=sys.stderr)
        return 2
    train_cmd = resolve_command(shlex.split(args.train_cmd)) if args.train_cmd else default_train_cmd()
    workers = max(r.workers for r in runs) if runs else 1
    parallel = args.parallel or default_parallel(workers)
    if args.dry_run:
        return dry_run(expdir, runs, train_cmd, parallel)
    try:
        with exclusive_lock(expdir):
            save_experiment(expdir, stored, g, runs, train_cmd)
            if args.estimate:
                return estimate(expdir, runs, train_cmd, parallel, args.estimate_rounds)
            return run_grid(args, expdir, runs, train_cmd, parallel)
    except RuntimeError as e:
        print(f"rlps experiment: {e}", file=sys.stderr)
        return 2
