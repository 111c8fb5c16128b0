"""``rlps experiment``: run a grid of real local clusters, resumably.

Each run is ``rlps train ... --run-dir EXP/runs/<env>/<rule>/<net>/seed<k>``
in its own process group. The runner

* skips runs whose folder holds ``done.json`` (the marker ``rlps train`` writes
  when a run has finished);
* restarts from scratch every run that was cut off (a folder without
  ``done.json``): leftover processes of that run are stopped, the folder is
  removed and the run is launched again;
* runs ``--parallel`` runs at a time (default: the usable cores divided by the
  workers per run, at least 1);
* keeps the resolved grid in ``EXP/experiment.json`` (so ``rlps experiment EXP``
  alone resumes it, and ``rlps report`` knows what is missing), the output of
  each run in ``EXP/logs/<key>.log`` and the state of every run in
  ``EXP/status.json``;
* on SIGINT/SIGTERM stops its runs (SIGINT to each run's process group, on
  which `rlps train` stops its workers; SIGKILL after a grace period; then any
  process still marked as the run's) and exits; if the runner itself is
  killed, its children get SIGINT from the kernel (PR_SET_PDEATHSIG), and a
  later rerun stops any straggler by the marker ``RLPSEXP_RUN=<run dir>`` in
  its environment.

Processes are only ever signalled through the process group the runner created
or through that marker, never by name.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import errno
import fcntl
import json
import os
import resource
import shlex
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import IO, Any, Iterator, Sequence

from rlps.cli.procs import stop_pids

from . import grid as gridmod
from .grid import EnvSpec, Grid, RunSpec

DONE_MARKER = "done.json"
ROUND_LOG = "rounds.jsonl"
EXPERIMENT_FILE = "experiment.json"
STATUS_FILE = "status.json"
RUN_ENV_MARKER = "RLPSEXP_RUN"
FORMAT = 1


# --------------------------------------------------------------------------- helpers


def usable_cores() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def default_parallel(workers: int) -> int:
    """As many runs at a time as the cores allow: each run keeps its workers busy
    (the server mostly waits at the barrier), so cores // workers, at least 1."""
    return max(1, usable_cores() // max(1, workers))


def default_train_cmd() -> list[str]:
    """``rlps train``: the ``rlps`` script next to this Python, else on PATH,
    else ``python -m rlps.cli train``."""
    here = Path(sys.executable).with_name("rlps")
    if here.exists():
        return [str(here), "train"]
    found = shutil.which("rlps")
    if found:
        return [found, "train"]
    return [sys.executable, "-m", "rlps.cli", "train"]


#: ``done.json`` reasons of `rlps train` that do not mean a finished run: a run
#: stopped by SIGINT, or one whose workers all died, is redone.
NOT_FINISHED_REASONS = ("interrupted", "every worker exited")


def done_state(run_dir: Path) -> tuple[bool, str]:
    """(finished, why not): ``done.json`` exists, parses, and its ``reason`` is a budget or target."""
    p = run_dir / DONE_MARKER
    if not p.is_file():
        return False, f"no {DONE_MARKER}"
    try:
        data = json.loads(p.read_text() or "{}")
    except (OSError, json.JSONDecodeError):
        return False, f"{DONE_MARKER} is not JSON"
    reason = str(data.get("reason", "")) if isinstance(data, dict) else ""
    if reason.startswith(NOT_FINISHED_REASONS):
        return False, f"{DONE_MARKER} says: {reason}"
    return True, reason


def is_done(run_dir: Path) -> bool:
    return done_state(run_dir)[0]


def _atomic_write_json(path: Path, data: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=1, sort_keys=False) + "\n")
    os.replace(tmp, path)


_PR_SET_PDEATHSIG = 1


def _child_setup() -> None:  # runs in the child between fork and exec
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        # SIGINT: `rlps train` stops its workers on KeyboardInterrupt (and dies at once on SIGTERM)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGINT, 0, 0, 0)
    except Exception:  # not Linux: a killed runner then leaves its runs to the marker scan
        pass


def marked_pids(run_dir: Path) -> list[int]:
    """Processes (of any depth) that carry ``RLPSEXP_RUN=<run_dir>`` in their
    environment, i.e. processes this tool started for that run."""
    needle = f"{RUN_ENV_MARKER}={run_dir.resolve()}".encode()
    out = []
    me = os.getpid()
    for d in Path("/proc").iterdir() if Path("/proc").is_dir() else ():
        if not d.name.isdigit() or int(d.name) == me:
            continue
        try:
            env = (d / "environ").read_bytes()
        except OSError:
            continue
        if needle in env.split(b"\0"):
            out.append(int(d.name))
    return out


def _outcome_text(o: "Outcome") -> str:
    """`key (seconds, CPU, rounds) rc: detail` of a finished run, for either progress view."""
    extra = f" rc={o.rc}" if o.rc not in (None, 0) else ""
    cpu = f", {o.cpu_seconds:.0f} s CPU" if o.cpu_seconds is not None else ""
    return f"{o.key} ({o.seconds:.0f} s{cpu}, {o.rounds} rounds){extra}" + (f": {o.detail}" if o.detail else "")


def stop_group(proc: subprocess.Popen, run_dir: Path | None = None, grace: float = 20.0) -> None:
    """Stop one run: SIGINT to its process group (`rlps train` then stops its
    workers and server), SIGKILL to the group after ``grace`` seconds, and
    finally SIGTERM/SIGKILL to any process still carrying the run's marker
    (`rlps train` starts its workers in sessions of their own)."""
    for sig, wait in ((signal.SIGINT, grace), (signal.SIGKILL, 5.0)):
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, sig)
        try:
            proc.wait(timeout=wait)
            break
        except subprocess.TimeoutExpired:
            continue
    if run_dir is not None:
        left = marked_pids(run_dir)
        if left:
            stop_pids(left)


class _Tail:
    """Follows a growing ``rounds.jsonl``: number of complete lines and the last record."""

    def __init__(self, path: Path):
        self.path = path
        self.offset = 0
        self.partial = b""
        self.lines = 0
        self.last: dict[str, Any] | None = None

    def poll(self) -> None:
        try:
            with self.path.open("rb") as f:
                f.seek(self.offset)
                data = f.read()
        except OSError:
            return
        if not data:
            return
        self.offset += len(data)
        data = self.partial + data
        *complete, self.partial = data.split(b"\n")
        for line in complete:
            if not line.strip():
                continue
            self.lines += 1
            with contextlib.suppress(json.JSONDecodeError, UnicodeDecodeError):
                self.last = json.loads(line)


# --------------------------------------------------------------------------- experiment folder


def identity(run: RunSpec) -> list[str]:
    """What makes a run the same run: its flags, with the folder as ``EXP``."""
    return run.train_argv("EXP")


def run_record(run: RunSpec) -> dict[str, Any]:
    return {
        "env": run.env.to_dict(),
        "rule": run.rule,
        "net": run.net,
        "seed": run.seed,
        "workers": run.workers,
        "train_args": list(run.train_args),
        "argv": identity(run),
    }


def run_from_record(rec: dict[str, Any]) -> RunSpec:
    return RunSpec(
        env=EnvSpec.from_dict(rec["env"]),
        rule=rec["rule"],
        net=rec["net"],
        seed=int(rec["seed"]),
        workers=int(rec["workers"]),
        train_args=tuple(rec.get("train_args") or ()),
    )


def load_experiment(expdir: Path) -> dict[str, Any] | None:
    p = expdir / EXPERIMENT_FILE
    if not p.exists():
        return None
    data = json.loads(p.read_text())
    if data.get("format") != FORMAT:
        raise ValueError(f"{p}: unknown format {data.get('format')!r}")
    return data


def merge_runs(stored: dict[str, Any] | None, new_runs: Sequence[RunSpec]) -> list[str]:
    """Keys whose stored flags differ from the new grid's (a conflict)."""
    if not stored:
        return []
    old = stored.get("runs", {})
    return [r.key for r in new_runs if r.key in old and old[r.key].get("argv") != identity(r)]


@contextlib.contextmanager
def exclusive_lock(expdir: Path) -> Iterator[None]:
    expdir.mkdir(parents=True, exist_ok=True)
    f = (expdir / ".lock").open("a+")
    try:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            if e.errno in (errno.EAGAIN, errno.EACCES):
                raise RuntimeError(f"another `rlps experiment` is running on {expdir}") from None
            raise
        f.truncate(0)
        f.write(f"{os.getpid()}\n")
        f.flush()
        yield
    finally:
        f.close()


# --------------------------------------------------------------------------- the scheduler


@dataclass
class Outcome:
    key: str
    state: str  # done | failed | skipped | interrupted | timeout
    seconds: float = 0.0
    rc: int | None = None
    rounds: int = 0
    detail: str = ""
    cpu_seconds: float | None = None  # user + system time of the run's process tree (reaped children)


@dataclass
class _Active:
    run: RunSpec
    proc: subprocess.Popen
    log: IO[bytes]
    started: float
    tail: _Tail
    task: Any = None
    cpu_seconds: float | None = None


def _children_cpu() -> float:
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def _reap(a: "_Active") -> int | None:
    """Popen.poll(), noting the CPU time the reaped process tree added to RUSAGE_CHILDREN.
    (`rlps train` waits for its workers, so their time is included.)"""
    if a.proc.returncode is not None:  # reaped elsewhere (stop_group): CPU time unknown
        return a.proc.returncode
    before = _children_cpu()
    rc = a.proc.poll()
    if rc is not None:
        a.cpu_seconds = _children_cpu() - before
    return rc


class View:
    """Plain-text progress (no TTY or --no-progress)."""

    def __init__(self, total: int, done: int, stream: IO[str] | None = None):
        self.total = total
        self.done = done
        self.stream = stream or sys.stdout

    def __enter__(self) -> "View":
        return self

    def __exit__(self, *exc: Any) -> None:
        pass

    def message(self, text: str) -> None:
        print(text, file=self.stream, flush=True)

    def started(self, a: _Active) -> None:
        self.message(f"[{self.done}/{self.total}] start {a.run.key}")

    def update(self, a: _Active) -> None:
        pass

    def finished(self, a: _Active | None, o: Outcome) -> None:
        if o.state == "done":
            self.done += 1
        self.message(f"[{self.done}/{self.total}] {o.state} {_outcome_text(o)}")

    def refresh(self) -> None:
        pass


class RichView(View):
    """A rich progress view: the grid as one bar, every running run as another."""

    def __init__(self, total: int, done: int):
        super().__init__(total, done)
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        # auto_refresh=False: no refresh thread, so forking children stays safe.
        self.progress = Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[info]}"),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            auto_refresh=False,
        )
        self.grid_task = self.progress.add_task("grid", total=total, completed=done, info="")

    def __enter__(self) -> "RichView":
        self.progress.__enter__()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.progress.refresh()
        self.progress.__exit__(*exc)

    def message(self, text: str) -> None:
        self.progress.console.print(text, highlight=False)

    def started(self, a: _Active) -> None:
        total = a.run.env.max_rounds or a.run.env.max_env_steps or 1
        a.task = self.progress.add_task(f"  {a.run.key}", total=total, completed=0, info="starting")

    def update(self, a: _Active) -> None:
        if a.task is None:
            return
        rec = a.tail.last or {}
        env = a.run.env
        steps = int(rec.get("env_steps") or 0)
        done = a.tail.lines if env.max_rounds else steps
        if env.max_rounds and env.max_env_steps:
            done = max(a.tail.lines, steps * env.max_rounds / env.max_env_steps)
        rew = rec.get("reward_mean")
        info = f"round {a.tail.lines}, {steps:,} steps" + (f", reward {rew:.1f}" if isinstance(rew, (int, float)) else "")
        self.progress.update(a.task, completed=done, info=info)

    def finished(self, a: _Active | None, o: Outcome) -> None:
        if a is not None and a.task is not None:
            self.progress.remove_task(a.task)
        if o.state == "done":
            self.done += 1
            self.progress.update(self.grid_task, completed=self.done)
        if o.state != "done" or a is not None:
            style = {"done": "green", "skipped": "dim"}.get(o.state, "red")
            self.message(f"[{style}]{o.state}[/{style}] {_outcome_text(o)}")

    def refresh(self) -> None:
        self.progress.refresh()


class Scheduler:
    """Launches and watches the runs of one invocation."""

    def __init__(
        self,
        expdir: Path,
        runs: Sequence[RunSpec],
        train_cmd: Sequence[str],
        parallel: int,
        view: View,
        run_timeout: float | None = None,
        poll: float = 0.5,
    ):
        self.expdir = expdir.resolve()
        self.runs = list(runs)
        self.train_cmd = list(train_cmd)
        self.parallel = max(1, parallel)
        self.view = view
        self.run_timeout = run_timeout
        self.poll = poll
        self.status: dict[str, Any] = {}
        self.stop_requested: int | None = None

    # paths
    def log_path(self, run: RunSpec) -> Path:
        return self.expdir / "logs" / f"{run.key}.log"

    def pid_path(self, run: RunSpec) -> Path:
        return self.expdir / "logs" / f"{run.key}.pid"

    def _record(self, o: Outcome) -> None:
        self.status[o.key] = {
            "state": o.state,
            "seconds": round(o.seconds, 1),
            "cpu_seconds": None if o.cpu_seconds is None else round(o.cpu_seconds, 1),
            "rc": o.rc,
            "rounds": o.rounds,
            "detail": o.detail,
            "log": str(Path("logs") / f"{o.key}.log"),
            "wall": time.time(),
        }
        p = self.expdir / STATUS_FILE
        old = {}
        if p.exists():
            with contextlib.suppress(json.JSONDecodeError, OSError):
                old = json.loads(p.read_text())
        old.update({o.key: self.status[o.key]})
        _atomic_write_json(p, old)

    def prepare(self, run: RunSpec) -> None:
        """Make room for a fresh start: stop stragglers of an earlier attempt, empty the folder."""
        rd = run.run_dir(self.expdir)
        pidf = self.pid_path(run)
        if pidf.exists() or rd.exists():
            left = marked_pids(rd)
            if left:
                self.view.message(f"stopping {len(left)} leftover process(es) of {run.key}")
                stop_pids(left)
        if rd.exists():
            shutil.rmtree(rd)
        with contextlib.suppress(FileNotFoundError):
            pidf.unlink()

    def launch(self, run: RunSpec) -> _Active:
        self.prepare(run)
        rd = run.run_dir(self.expdir)
        rd.parent.mkdir(parents=True, exist_ok=True)
        argv = self.train_cmd + run.train_argv(self.expdir)
        env = {k: v for k, v in os.environ.items() if not k.startswith("RLPS_")}
        env.setdefault("OMP_NUM_THREADS", "1")
        env.setdefault("MKL_NUM_THREADS", "1")
        env[RUN_ENV_MARKER] = str(rd.resolve())
        env["PYTHONUNBUFFERED"] = "1"
        logp = self.log_path(run)
        logp.parent.mkdir(parents=True, exist_ok=True)
        log = logp.open("ab")  # earlier attempts of a restarted run stay above
        stamp = time.strftime("%Y-%m-%d %H:%M:%S")
        log.write((f"=== {stamp} " + " ".join(shlex.quote(a) for a in argv) + "\n").encode())
        log.flush()
        proc = subprocess.Popen(
            argv,
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
            env=env,
            start_new_session=True,
            preexec_fn=_child_setup,
        )
        _atomic_write_json(self.pid_path(run), {"pid": proc.pid, "pgid": proc.pid, "argv": argv, "started": time.time()})
        a = _Active(run, proc, log, time.monotonic(), _Tail(rd / ROUND_LOG))
        self.view.started(a)
        return a

    def _finish(self, a: _Active, state: str | None = None) -> Outcome:
        if _reap(a) is None:
            before = _children_cpu()
            a.proc.wait()
            a.cpu_seconds = _children_cpu() - before
        rc = a.proc.returncode
        a.log.close()
        a.tail.poll()
        secs = time.monotonic() - a.started
        rd = a.run.run_dir(self.expdir)
        if state is None:
            ok, why = done_state(rd)
            if ok:
                state, detail = "done", ""
            else:
                state, detail = "failed", f"exit code {rc}, {why}; see {self.log_path(a.run)}"
            # the run's own processes must not outlive it (workers run in sessions of their own)
            left = marked_pids(rd)
            if left:
                stop_pids(left)
        else:
            detail = f"see {self.log_path(a.run)}"
        if state == "done":
            with contextlib.suppress(FileNotFoundError):
                self.pid_path(a.run).unlink()
        o = Outcome(a.run.key, state, secs, rc, a.tail.lines, detail if state != "done" else "", a.cpu_seconds)
        self._record(o)
        self.view.finished(a, o)
        return o

    def _on_signal(self, signum: int, frame: Any) -> None:
        self.stop_requested = signum

    def run(self) -> list[Outcome]:
        pending = [r for r in self.runs]
        active: list[_Active] = []
        outcomes: list[Outcome] = []
        old = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            while (pending or active) and self.stop_requested is None:
                while pending and len(active) < self.parallel and self.stop_requested is None:
                    active.append(self.launch(pending.pop(0)))
                for a in list(active):
                    a.tail.poll()
                    self.view.update(a)
                    if _reap(a) is not None:
                        active.remove(a)
                        outcomes.append(self._finish(a))
                    elif self.run_timeout and time.monotonic() - a.started > self.run_timeout:
                        stop_group(a.proc, a.run.run_dir(self.expdir))
                        active.remove(a)
                        outcomes.append(self._finish(a, "timeout"))
                self.view.refresh()
                if active:
                    time.sleep(self.poll)
        finally:
            if active:
                self.view.message(f"stopping {len(active)} running run(s); they restart from scratch next time")
            for a in active:
                stop_group(a.proc, a.run.run_dir(self.expdir))
                outcomes.append(self._finish(a, "interrupted"))
            for s, h in old.items():
                signal.signal(s, h)
        return outcomes


# --------------------------------------------------------------------------- the command


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Flags of ``rlps experiment`` (for the lead's rlps.cli)."""
    p.description = (
        "Run a grid of trainings (environments x aggregation rules x network sizes x seeds), "
        "each a local cluster started by `rlps train`. Resumable: finished runs are skipped, "
        "runs cut off are restarted from scratch. `rlps experiment EXPDIR` alone resumes the stored grid."
    )
    p.add_argument("expdir", help="experiment folder (runs/, logs/, experiment.json, status.json)")
    g = p.add_argument_group("grid (a preset or a file, overridden by the other flags; or flags alone)")
    g.add_argument("--preset", choices=sorted(gridmod.PRESETS), help="paper: the paper's Results grid; quick: about an hour on 2 cores")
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


def _resolve_runs(args: argparse.Namespace, expdir: Path) -> tuple[list[RunSpec], dict[str, Any] | None, Grid | None]:
    stored = load_experiment(expdir)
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
    conflicts = merge_runs(stored, runs)
    if conflicts:
        raise ValueError(
            f"{len(conflicts)} run(s) already in {expdir / EXPERIMENT_FILE} with other settings "
            f"(e.g. {', '.join(conflicts[:3])}); use a new experiment folder"
        )
    return runs, stored, g


def _save_experiment(expdir: Path, stored: dict[str, Any] | None, g: Grid | None, runs: Sequence[RunSpec], train_cmd: Sequence[str]) -> None:
    now = time.time()
    data = stored or {"format": FORMAT, "created": now, "grids": [], "runs": {}}
    if g is not None:
        gd = g.to_dict()
        if gd not in data["grids"]:
            data["grids"].append(gd)
    for r in runs:
        data["runs"].setdefault(r.key, run_record(r))
    data["updated"] = now
    data["train_cmd"] = list(train_cmd)
    _atomic_write_json(expdir / EXPERIMENT_FILE, data)


def run(args: argparse.Namespace) -> int:
    """``rlps experiment``; returns the exit code (0: every requested run done, 1: some failed,
    2: bad arguments or folder in use, 128 + signal: interrupted)."""
    expdir = Path(args.expdir)
    try:
        runs, stored, g = _resolve_runs(args, expdir)
    except (ValueError, OSError) as e:
        print(f"rlps experiment: {e}", file=sys.stderr)
        return 2
    train_cmd = shlex.split(args.train_cmd) if args.train_cmd else default_train_cmd()
    workers = max(r.workers for r in runs) if runs else 1
    parallel = args.parallel or default_parallel(workers)

    if args.dry_run:
        done = [r for r in runs if is_done(r.run_dir(expdir))]
        cut = [r for r in runs if not is_done(r.run_dir(expdir)) and r.run_dir(expdir).exists()]
        print(gridmod.describe(runs))
        print(f"done {len(done)}, cut off (will restart) {len(cut)}, to start {len(runs) - len(done) - len(cut)}; parallel {parallel}")
        for r in runs:
            state = "done" if r in done else "restart" if r in cut else "todo"
            print(f"{state:8s} {r.key}: {' '.join(shlex.quote(a) for a in train_cmd + r.train_argv(expdir.resolve()))}")
        return 0

    try:
        with exclusive_lock(expdir):
            _save_experiment(expdir, stored, g, runs, train_cmd)
            if args.estimate:
                return estimate(expdir, runs, train_cmd, parallel, args.estimate_rounds)
            todo = [r for r in runs if not is_done(r.run_dir(expdir))]
            n_done = len(runs) - len(todo)
            use_rich = not args.no_progress and sys.stdout.isatty()
            view: View = RichView(len(runs), n_done) if use_rich else View(len(runs), n_done)
            with view:
                view.message(
                    f"{gridmod.describe(runs)}\n{n_done} done (skipped), {len(todo)} to run, "
                    f"{parallel} at a time; train command: {' '.join(train_cmd)}"
                )
                sched = Scheduler(expdir, todo, train_cmd, parallel, view, args.run_timeout)
                outcomes = sched.run()
            failed = [o for o in outcomes if o.state not in ("done",)]
            n_ok = sum(o.state == "done" for o in outcomes)
            print(f"finished: {n_ok} run(s) done now, {n_done} done before, {len(failed)} not done ({expdir / STATUS_FILE})")
            if sched.stop_requested is not None:
                return 128 + int(sched.stop_requested)
            return 1 if failed else 0
    except RuntimeError as e:
        print(f"rlps experiment: {e}", file=sys.stderr)
        return 2


# --------------------------------------------------------------------------- estimate


def measure_rounds(path: Path) -> dict[str, float] | None:
    """Steady speed of a finished run from its round log: seconds per round and
    per env step between the first and the last rollout start (a round whose
    env_steps grew; `rlps train` runs K x M rounds per rollout), or over all
    rounds when there was only one rollout."""
    from .stats import rollout_rounds

    recs = []
    if not path.exists():
        return None
    for line in path.read_text().splitlines():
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


def estimate(expdir: Path, runs: Sequence[RunSpec], train_cmd: Sequence[str], parallel: int, rounds: int) -> int:
    """Measure one short run per (environment, network) and extrapolate the grid."""
    cells: dict[tuple[str, str], RunSpec] = {}
    for r in runs:
        cells.setdefault((r.env.label, r.net), r)
    results: dict[str, Any] = {}
    calib = expdir / "calibration"
    view = View(len(cells), 0)
    for (label, net), r in cells.items():
        probe = replace(r, rule=gridmod.BASELINE if any(x.rule == gridmod.BASELINE for x in runs) else r.rule, seed=0,
                        env=replace(r.env, max_rounds=rounds, max_env_steps=None))
        sched = Scheduler(calib, [probe], train_cmd, 1, view, None)
        t0 = time.monotonic()
        outcome = sched.run()[0]
        wall = time.monotonic() - t0
        m = measure_rounds(probe.run_dir(calib) / ROUND_LOG)
        if outcome.state != "done" or m is None:
            print(f"estimate: measuring run for {label}/{net} did not finish ({outcome.state}); see {sched.log_path(probe)}")
            return 1
        m["wall"] = wall
        m["cpu_seconds"] = outcome.cpu_seconds
        m["load_average"] = os.getloadavg()[0]
        results[f"{label}/{net}"] = m
    total = 0.0
    lines = []
    per_cell: dict[str, list[float]] = {}
    for r in runs:
        m = results[f"{r.env.label}/{r.net}"]
        secs = run_seconds(m, r.env)
        per_cell.setdefault(f"{r.env.label}/{r.net}", []).append(secs)
        total += secs
    for cell, secs in per_cell.items():
        m = results[cell]
        lines.append(
            f"{cell}: measuring run {m['rounds']} rounds / {m['env_steps']:,.0f} env steps in {m['wall']:.1f} s "
            f"({m['cpu_seconds'] or 0:.1f} s CPU, load average {m['load_average']:.1f}); steady {m['seconds_per_round']:.3f} s/round, "
            f"{1e3 * m['seconds_per_env_step']:.3f} ms/env step -> {len(secs)} runs x {secs[0] / 60:.1f} min"
        )
    wall = total / parallel
    out = {"cells": results, "runs": len(runs), "parallel": parallel, "total_run_seconds": total, "expected_wall_seconds": wall,
           "measured_with": list(train_cmd), "measuring_rounds": rounds, "when": time.time()}
    _atomic_write_json(expdir / "estimate.json", out)
    print("\n".join(lines))
    print(f"grid: {len(runs)} runs, {total / 3600:.2f} h of runs, {parallel} at a time -> about {wall / 3600:.2f} h "
          f"(assumes the measured speed holds at this parallelism); written to {expdir / 'estimate.json'}")
    return 0
