"""Process control of one run: start ``rlps train``, reap it, stop it and whatever it left.

A run is started in a process group of its own, with the marker
``RLPSEXP_RUN=<run dir>`` in its environment and the kernel asked to send it
SIGINT if the runner dies (PR_SET_PDEATHSIG). Processes are only ever
signalled through that group or that marker, never by name: `rlps train`
starts its workers in sessions of their own, so the marker is what finds them
once the group is gone.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import resource
import shlex
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Callable, Sequence

from rlps.cli.procs import stop_pids

from .grid import RunSpec
from .store import ROUND_LOG, atomic_write_json, log_path, pid_path
from .tail import RoundTail

RUN_ENV_MARKER = "RLPSEXP_RUN"
_PR_SET_PDEATHSIG = 1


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


def resolve_command(cmd: Sequence[str]) -> list[str]:
    """``--train-cmd`` with every argument that names an existing file relative to here made
    absolute: runs start in the experiment folder, where a relative path would miss."""
    out = []
    for a in cmd:
        p = Path(a)
        out.append(str(p.resolve()) if not p.is_absolute() and ("/" in a or p.suffix) and p.exists() else a)
    return out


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


def stop_marked(run_dir: Path, say: Callable[[str], None] | None = None, what: str = "") -> int:
    """Stop every process still marked as the run's; returns how many there were."""
    left = marked_pids(run_dir)
    if left:
        if say is not None:
            say(f"stopping {len(left)} leftover process(es) of {what or run_dir}")
        stop_pids(left)
    return len(left)


def clear_attempt(expdir: Path, run: RunSpec, say: Callable[[str], None]) -> None:
    """Make room for a fresh start: stop stragglers of an earlier attempt, empty the folder."""
    rd = run.run_dir(expdir)
    pidf = pid_path(expdir, run)
    if pidf.exists() or rd.exists():
        stop_marked(rd, say, run.key)
    if rd.exists():
        shutil.rmtree(rd)
    with contextlib.suppress(FileNotFoundError):
        pidf.unlink()


@dataclass
class Running:
    """One started run: its process, its log file, and what the views follow."""

    run: RunSpec
    run_dir: Path
    proc: subprocess.Popen
    log: IO[bytes]
    started: float
    tail: RoundTail
    task: Any = None  # the progress view's handle
    cpu_seconds: float | None = None


def run_env(run_dir: Path) -> dict[str, str]:
    """The run's environment: no ``RLPS_*`` of ours (they would override the run's
    flags), one thread per BLAS, unbuffered output, and the marker."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("RLPS_")}
    env.setdefault("OMP_NUM_THREADS", "1")
    env.setdefault("MKL_NUM_THREADS", "1")
    env[RUN_ENV_MARKER] = str(run_dir.resolve())
    env["PYTHONUNBUFFERED"] = "1"
    return env


def start(expdir: Path, run: RunSpec, train_cmd: Sequence[str]) -> Running:
    """Launch ``train_cmd`` for ``run`` in a new session, its output appended to the run's log.

    The run starts in the experiment folder with ``--run-dir runs/<key>``, so that what
    `rlps train` records (settings.json's run_dir and tensorboard folder) is relative
    to the experiment folder, the same on every machine the folder is cloned to."""
    rd = run.run_dir(expdir)
    rd.parent.mkdir(parents=True, exist_ok=True)
    argv = list(train_cmd) + run.train_argv(".")
    logp = log_path(expdir, run)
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
        env=run_env(rd),
        cwd=expdir,
        start_new_session=True,
        preexec_fn=_child_setup,
    )
    atomic_write_json(pid_path(expdir, run), {"pid": proc.pid, "pgid": proc.pid, "argv": argv, "started": time.time()})
    return Running(run, rd, proc, log, time.monotonic(), RoundTail(rd / ROUND_LOG))


def _children_cpu() -> float:
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def reap(a: Running, block: bool = False) -> int | None:
    """Popen.poll() (or wait() with ``block``), noting the CPU time the reaped process
    tree added to RUSAGE_CHILDREN (`rlps train` waits for its workers, so theirs is included)."""
    if a.proc.returncode is not None:  # reaped elsewhere (stop): CPU time unknown
        return a.proc.returncode
    before = _children_cpu()
    rc = a.proc.wait() if block else a.proc.poll()
    if rc is not None:
        a.cpu_seconds = _children_cpu() - before
    return rc


def stop(a: Running, grace: float = 20.0) -> None:
    """Stop one run: SIGINT to its process group (`rlps train` then stops its
    workers and server), SIGKILL to the group after ``grace`` seconds, and
    finally SIGTERM/SIGKILL to any process still carrying the run's marker."""
    for sig, wait in ((signal.SIGINT, grace), (signal.SIGKILL, 5.0)):
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(a.proc.pid, sig)
        try:
            a.proc.wait(timeout=wait)
            break
        except subprocess.TimeoutExpired:
            continue
    stop_marked(a.run_dir)
