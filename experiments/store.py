"""The experiment folder on disk: what was asked for, what is done, who holds it.

``EXP/experiment.json`` keeps the resolved grid (so ``rlps experiment EXP``
alone resumes it and ``rlps report`` knows what is missing), ``EXP/status.json``
the outcome of every run, ``EXP/.lock`` makes one runner per folder, and a
run's ``done.json`` (written by ``rlps train``) says whether it finished.
Every file is replaced atomically, so a runner killed at any moment leaves
each one either old or new.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Sequence

from .grid import EnvSpec, Grid, RunSpec

DONE_MARKER = "done.json"
ROUND_LOG = "rounds.jsonl"
EXPERIMENT_FILE = "experiment.json"
STATUS_FILE = "status.json"
FORMAT = 1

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


def atomic_write_json(path: Path, data: Any) -> None:
    """Write through a temporary file and rename: readers never see half a file."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=1, sort_keys=False) + "\n")
    os.replace(tmp, path)


def log_path(expdir: Path, run: RunSpec) -> Path:
    """The combined output of every attempt of a run."""
    return expdir / "logs" / f"{run.key}.log"


def pid_path(expdir: Path, run: RunSpec) -> Path:
    """The pid file of a run's current attempt (removed once it is done)."""
    return expdir / "logs" / f"{run.key}.pid"


# --------------------------------------------------------------------------- experiment.json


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


def read_experiment(expdir: Path) -> dict[str, Any] | None:
    """``experiment.json`` as stored, None when the folder holds no experiment yet."""
    p = expdir / EXPERIMENT_FILE
    if not p.exists():
        return None
    data = json.loads(p.read_text())
    if data.get("format") != FORMAT:
        raise ValueError(f"{p}: unknown format {data.get('format')!r}")
    return data


def conflicts(stored: dict[str, Any] | None, new_runs: Sequence[RunSpec]) -> list[str]:
    """Keys whose stored flags differ from the new grid's: the same folder name, another run."""
    if not stored:
        return []
    old = stored.get("runs", {})
    return [r.key for r in new_runs if r.key in old and old[r.key].get("argv") != identity(r)]


def save_experiment(expdir: Path, stored: dict[str, Any] | None, g: Grid | None, runs: Sequence[RunSpec],
                    train_cmd: Sequence[str]) -> None:
    """Add the grid and its runs to ``experiment.json`` (runs already there keep their record)."""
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
    atomic_write_json(expdir / EXPERIMENT_FILE, data)


# --------------------------------------------------------------------------- status.json


@dataclass
class Outcome:
    """How one attempt of a run ended."""

    key: str
    state: str  # done | failed | skipped | interrupted | timeout
    seconds: float = 0.0
    rc: int | None = None
    rounds: int = 0
    detail: str = ""
    cpu_seconds: float | None = None  # user + system time of the run's process tree (reaped children)


def record_outcome(expdir: Path, o: Outcome) -> None:
    """Merge one outcome into ``status.json`` (other runs' entries stay as they are)."""
    entry = {
        "state": o.state,
        "seconds": round(o.seconds, 1),
        "cpu_seconds": None if o.cpu_seconds is None else round(o.cpu_seconds, 1),
        "rc": o.rc,
        "rounds": o.rounds,
        "detail": o.detail,
        "log": str(Path("logs") / f"{o.key}.log"),
        "wall": time.time(),
    }
    p = expdir / STATUS_FILE
    old: dict[str, Any] = {}
    if p.exists():
        with contextlib.suppress(json.JSONDecodeError, OSError):
            old = json.loads(p.read_text())
    old[o.key] = entry
    atomic_write_json(p, old)


# --------------------------------------------------------------------------- the lock


@contextlib.contextmanager
def exclusive_lock(expdir: Path) -> Iterator[None]:
    """One runner per folder: two would launch the same runs and remove each other's folders."""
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
