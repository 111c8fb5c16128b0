"""Progress of a grid: plain lines (logs, no TTY) or a live rich view.

Both take the same calls from the scheduler, so it never knows which one it
drives.
"""

from __future__ import annotations

import sys
from typing import IO, Any

from .procs import Running
from .store import Outcome


def outcome_text(o: Outcome) -> str:
    """`key (seconds, CPU, rounds) rc: detail` of a finished run."""
    extra = f" rc={o.rc}" if o.rc not in (None, 0) else ""
    cpu = f", {o.cpu_seconds:.0f} s CPU" if o.cpu_seconds is not None else ""
    return f"{o.key} ({o.seconds:.0f} s{cpu}, {o.rounds} rounds){extra}" + (f": {o.detail}" if o.detail else "")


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

    def started(self, a: Running) -> None:
        self.message(f"[{self.done}/{self.total}] start {a.run.key}")

    def update(self, a: Running) -> None:
        pass

    def finished(self, a: Running | None, o: Outcome) -> None:
        if o.state == "done":
            self.done += 1
        self.message(f"[{self.done}/{self.total}] {o.state} {outcome_text(o)}")

    def refresh(self) -> None:
        pass


def progress_of(a: Running) -> tuple[float, str]:
    """(completed, info) of a running run, on the scale of its budget."""
    rec = a.tail.last or {}
    env = a.run.env
    steps = int(rec.get("env_steps") or 0)
    done: float = a.tail.lines if env.max_rounds else steps
    if env.max_rounds and env.max_env_steps:
        done = max(a.tail.lines, steps * env.max_rounds / env.max_env_steps)
    rew = rec.get("reward_mean")
    info = f"round {a.tail.lines}, {steps:,} steps" + (f", reward {rew:.1f}" if isinstance(rew, (int, float)) else "")
    return done, info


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

    def started(self, a: Running) -> None:
        total = a.run.env.max_rounds or a.run.env.max_env_steps or 1
        a.task = self.progress.add_task(f"  {a.run.key}", total=total, completed=0, info="starting")

    def update(self, a: Running) -> None:
        if a.task is None:
            return
        done, info = progress_of(a)
        self.progress.update(a.task, completed=done, info=info)

    def finished(self, a: Running | None, o: Outcome) -> None:
        if a is not None and a.task is not None:
            self.progress.remove_task(a.task)
        if o.state == "done":
            self.done += 1
            self.progress.update(self.grid_task, completed=self.done)
        if o.state != "done" or a is not None:
            style = {"done": "green", "skipped": "dim"}.get(o.state, "red")
            self.message(f"[{style}]{o.state}[/{style}] {outcome_text(o)}")

    def refresh(self) -> None:
        self.progress.refresh()


def make_view(total: int, done: int, rich: bool) -> View:
    return RichView(total, done) if rich else View(total, done)
