"""The experiment folder on disk: what was asked for, what is done, who holds it.

``EXP/experiment.json`` keeps the resolved grid (so ``rlps experiment EXP``
alone resumes it and ``rlps report`` knows what is missing), ``EXP/status.json``
the outcome of every run, ``EXP/.lock`` makes one runner per folder, and a
run's ``done.json`` (written by ``rlps train``) says whether it finished.
Every file is replaced atomically, so a runner killed at any moment leaves
each one either old or new.

One rule decides whether a run finished (``done_state``): its ``done.json``
says ``"complete": true``. `rlps train` sets that field with
``complete_reason`` (the run ended by its own stop rule: the target reward or
a budget), so a run stopped by SIGINT/SIGTERM or by dead workers is not
complete; the runner (skip or restart) and ``rlps report`` (use or leave
out) read the field through ``done_state``. A ``done.json`` without the field
(an older `rlps train`) is judged by ``complete_reason`` of its reason.

A finished run's round log is packed (``pack_round_log``): ``rounds.jsonl``
becomes ``rounds.jsonl.gz`` (the form that is committed); every reader takes
either (``round_log_path``, ``read_round_text``).

Nothing written here names a path of the machine: run folders are relative
to the experiment folder and commands are recorded by program name
(``portable_command``), so a clone elsewhere resumes and reports the same.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import gzip
import json
import os
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Sequence

from .grid import EnvSpec, Grid, RunSpec

DONE_MARKER = "done.json"
ROUND_LOG = "rounds.jsonl"
PACKED_LOG = "rounds.jsonl.gz"
EXPERIMENT_FILE = "experiment.json"
STATUS_FILE = "status.json"
FORMAT = 1

#: The reasons of `rlps train` that mean a complete run: it stopped by its own rule,
#: the target reward or one of its budgets ("target reward 475 reached (...)",
#: "round budget 4 used", "env-step budget 100 used", "time budget 60 s used").
#: Anything else ("interrupted", "terminated (SIGTERM)", "every worker exited ...")
#: is a run cut off, redone from scratch and never reported.
_COMPLETE_REASON = re.compile(r"target reward\b.*\breached|(round|env-step|time) budget\b.*\bused")


def complete_reason(reason: str) -> bool:
    """Whether a stop reason of `rlps train` means a complete run (it writes the answer into
    ``done.json`` as ``complete``)."""
    return bool(_COMPLETE_REASON.match(reason or ""))


def done_state(run_dir: Path) -> tuple[bool, str]:
    """(finished, why): the one rule, used by the runner and the report.

    Finished = ``done.json`` exists, is a JSON object and says ``"complete": true``
    (without that field: its ``reason`` passes ``complete_reason``)."""
    p = Path(run_dir) / DONE_MARKER
    if not p.is_file():
        return False, f"no {DONE_MARKER}"
    try:
        data = json.loads(p.read_text() or "{}")
    except (OSError, json.JSONDecodeError, UnicodeDecodeError):
        return False, f"{DONE_MARKER} is not JSON"
    if not isinstance(data, dict):
        return False, f"{DONE_MARKER} is not a JSON object"
    reason = str(data.get("reason", ""))
    if "complete" in data:
        ok = data["complete"] is True
    else:
        ok = complete_reason(reason)
    if not ok:
        return False, f"{DONE_MARKER} says not complete: {reason or 'no reason'}"
    return True, reason


def is_done(run_dir: Path) -> bool:
    return done_state(run_dir)[0]


# --------------------------------------------------------------------------- round logs


def round_log_path(run_dir: Path) -> Path | None:
    """The run's round log: ``rounds.jsonl`` while it is written (or if it came back
    after packing), else ``rounds.jsonl.gz``; None without either."""
    for name in (ROUND_LOG, PACKED_LOG):
        p = Path(run_dir) / name
        if p.is_file():
            return p
    return None


def read_round_text(path: Path) -> str:
    """The text of a round log in either form (a damaged .gz gives what could be read)."""
    path = Path(path)
    if path.name.endswith(".gz"):
        chunks: list[str] = []
        with gzip.open(path, "rt", errors="replace") as f:
            try:
                for line in f:
                    chunks.append(line)
            except (EOFError, gzip.BadGzipFile, OSError):
                pass  # truncated: the lines read so far (the last one may be cut, as in a plain log)
        return "".join(chunks)
    return path.read_text(errors="replace")


def _fsync_dir(d: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(d, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def pack_round_log(run_dir: Path) -> bool:
    """``rounds.jsonl`` -> ``rounds.jsonl.gz``: written to a temporary file, fsynced,
    renamed over the old .gz, then the plain file removed. Killed at any point, the
    folder holds the plain log, or both (the same lines), or the .gz. Deterministic
    bytes (no name, mtime 0), so packing the same log twice changes nothing in git.
    Returns whether there was a plain log to pack."""
    run_dir = Path(run_dir)
    plain = run_dir / ROUND_LOG
    if not plain.is_file():
        return False
    packed = run_dir / PACKED_LOG
    tmp = packed.with_name(packed.name + ".tmp")
    data = plain.read_bytes()
    with open(tmp, "wb") as f:
        with gzip.GzipFile(filename="", mode="wb", fileobj=f, compresslevel=9, mtime=0) as z:
            z.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, packed)
    _fsync_dir(run_dir)
    plain.unlink()
    return True


def portable_settings(run_dir: Path, expdir: Path) -> bool:
    """Rewrite absolute paths inside the experiment folder in the run's ``settings.json``
    (``run_dir``, ``tensorboard`` of a run started with an absolute ``--run-dir``) as paths
    relative to the experiment folder. Returns whether anything changed."""
    p = Path(run_dir) / "settings.json"
    try:
        data = json.loads(p.read_text())
    except (OSError, json.JSONDecodeError):
        return False
    if not isinstance(data, dict):
        return False
    root = Path(expdir).resolve()
    changed = False
    for k, v in data.items():
        if isinstance(v, str) and os.path.isabs(v) and Path(v).resolve().is_relative_to(root):
            data[k] = Path(v).resolve().relative_to(root).as_posix() or "."
            changed = True
    if changed:
        tmp = p.with_name(p.name + ".tmp")
        tmp.write_text(json.dumps(data, indent=2, sort_keys=True))
        os.replace(tmp, p)
    return changed


def pack_run(run_dir: Path, expdir: Path) -> bool:
    """Everything that makes a finished run's folder ready to commit: the packed round log
    and a settings.json without paths of this machine. Returns whether the log was packed."""
    portable_settings(run_dir, expdir)
    return pack_round_log(run_dir)


def pack_finished(expdir: Path, runs: Sequence[RunSpec]) -> int:
    """Pack every finished run that still has a plain round log (runs finished before
    packing existed, or a runner killed between a run's end and its packing)."""
    n = 0
    for r in runs:
        rd = r.run_dir(expdir)
        if (rd / ROUND_LOG).is_file() and is_done(rd):
            n += pack_run(rd, expdir)
    return n


# --------------------------------------------------------------------------- portable records


def portable_command(cmd: Sequence[str]) -> list[str]:
    """A command as it is recorded in committed files: every absolute path replaced by its
    file name (``/x/.venv/bin/rlps train`` -> ``rlps train``, ``/usr/bin/python3 -m ...``
    -> ``python3 -m ...``). Only a record: the runner always runs the command it was given."""
    return [Path(a).name if os.path.isabs(a) else a for a in cmd]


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
    return [r.key for r in new_runs if r.key in old and not same_flags(old[r.key].get("argv") or [], identity(r))]


def same_flags(stored: list[str], new: list[str]) -> bool:
    """Whether a stored run's flags are the new grid's. Runs stored before `rlps train` had
    presets ran the paper's settings, which the grid now names with `--preset paper`."""
    if "--preset" not in stored and "--preset" in new:
        i = new.index("--preset")
        if new[i + 1] == "paper":
            new = new[:i] + new[i + 2:]
    return stored == new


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
    data["train_cmd"] = portable_command(train_cmd)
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
