"""Stopping the processes rlps starts: workers, runs, dockerd.

One place for "is it alive" and "ask, wait, then kill", so that `rlps train`,
`rlps experiment` and the tests stop their children the same way.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import time
from pathlib import Path
from typing import Iterable, Sequence


def pid_alive(pid: int) -> bool:
    """Whether a process exists and is not a zombie (a zombie is dead for our purposes)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        return state != "Z"
    except (OSError, IndexError):
        return True


def _reap(pid: int) -> None:
    with contextlib.suppress(ChildProcessError, OSError):
        os.waitpid(pid, os.WNOHANG)  # a child of ours turns from zombie to gone


def stop_pids(pids: Sequence[int], grace: float = 10.0) -> None:
    """SIGTERM to each pid, SIGKILL to those still alive after `grace` seconds.

    Only for processes this program started (their pids came from our own Popen
    or our own markers)."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        alive = []
        for pid in pids:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.kill(pid, sig)
                alive.append(pid)
        if not alive:
            return
        deadline = time.monotonic() + grace
        while alive and time.monotonic() < deadline:
            for p in alive:
                _reap(p)
            alive = [p for p in alive if pid_alive(p)]
            if alive:
                time.sleep(0.1)
        if not alive:
            return
        pids = alive


def stop_processes(procs: Iterable[subprocess.Popen], grace: float = 15.0,
                   sig: int = signal.SIGTERM) -> None:
    """Send `sig` to every running child, wait up to `grace` seconds in all, then kill."""
    procs = [p for p in procs if p.poll() is None]
    for p in procs:
        with contextlib.suppress(ProcessLookupError):
            p.send_signal(sig)
    deadline = time.monotonic() + grace
    for p in procs:
        try:
            p.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
