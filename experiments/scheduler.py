"""Running a list of runs, ``parallel`` at a time, until done or told to stop.

A finished run is one whose ``done.json`` says it is complete
(``store.done_state``); its round log is then packed to ``rounds.jsonl.gz``.
Anything else is restarted from scratch next time, so the scheduler never has
to resume a run halfway. On SIGINT/SIGTERM it stops its runs and
returns; the caller turns that into the exit code.
"""

from __future__ import annotations

import contextlib
import os
import signal
import time
from pathlib import Path
from typing import Any, Sequence

from . import procs
from .grid import RunSpec
from .procs import Running
from .store import Outcome, done_state, log_path, pack_run, pid_path, record_outcome
from .views import View


def usable_cores() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def default_parallel(workers: int) -> int:
    """As many runs at a time as the cores allow: each run keeps its workers busy
    (the server mostly waits at the barrier), so cores // workers, at least 1."""
    return max(1, usable_cores() // max(1, workers))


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
        self.stop_requested: int | None = None

    def log_path(self, run: RunSpec) -> Path:
        return log_path(self.expdir, run)

    def launch(self, run: RunSpec) -> Running:
        procs.clear_attempt(self.expdir, run, self.view.message)
        a = procs.start(self.expdir, run, self.train_cmd)
        self.view.started(a)
        return a

    def _finish(self, a: Running, state: str | None = None) -> Outcome:
        """Reap ``a``, decide its state (from ``done.json`` unless given) and record it."""
        procs.reap(a, block=True)
        rc = a.proc.returncode
        a.log.close()
        a.tail.poll()
        secs = time.monotonic() - a.started
        detail = f"see {self.log_path(a.run).relative_to(self.expdir).as_posix()}"
        if state is None:
            ok, why = done_state(a.run_dir)
            state = "done" if ok else "failed"
            detail = f"exit code {rc}, {why}; {detail}"
            procs.stop_marked(a.run_dir)  # workers run in sessions of their own and must not outlive the run
        if state == "done":
            try:
                pack_run(a.run_dir, self.expdir)
            except OSError as e:  # the plain log stays; the next invocation packs it
                self.view.message(f"{a.run.key}: round log not packed ({e})")
            with contextlib.suppress(FileNotFoundError):
                pid_path(self.expdir, a.run).unlink()
            detail = ""
        o = Outcome(a.run.key, state, secs, rc, a.tail.lines, detail, a.cpu_seconds)
        record_outcome(self.expdir, o)
        self.view.finished(a, o)
        return o

    def _on_signal(self, signum: int, frame: Any) -> None:
        self.stop_requested = signum

    def _step(self, active: list[Running], outcomes: list[Outcome]) -> None:
        """Poll every active run once: follow its log, collect it if it ended or ran out of time."""
        for a in list(active):
            a.tail.poll()
            self.view.update(a)
            if procs.reap(a) is not None:
                active.remove(a)
                outcomes.append(self._finish(a))
            elif self.run_timeout and time.monotonic() - a.started > self.run_timeout:
                procs.stop(a)
                active.remove(a)
                outcomes.append(self._finish(a, "timeout"))

    def run(self) -> list[Outcome]:
        pending = list(self.runs)
        active: list[Running] = []
        outcomes: list[Outcome] = []
        old = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            while (pending or active) and self.stop_requested is None:
                while pending and len(active) < self.parallel and self.stop_requested is None:
                    active.append(self.launch(pending.pop(0)))
                self._step(active, outcomes)
                self.view.refresh()
                if active:
                    time.sleep(self.poll)
        finally:
            if active:
                self.view.message(f"stopping {len(active)} running run(s); they restart from scratch next time")
            for a in active:
                procs.stop(a)
                outcomes.append(self._finish(a, "interrupted"))
            for s, h in old.items():
                signal.signal(s, h)
        return outcomes
