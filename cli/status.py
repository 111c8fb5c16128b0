"""`rlps status`: a server's GetStatus as JSON, or (`--watch`) a live view in the terminal.

The live view is for people running compose without Grafana: the round, the
version, rounds per second, the workers with their last push, lag, weight and
reward, and the last round's diagnostics. `render` is a pure function of two
successive statuses, so the view is testable without a terminal.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Sequence

from rlps.cli.flags import STATUS


def add_arguments(p: argparse.ArgumentParser) -> None:
    STATUS.add(p)


def check(args: argparse.Namespace) -> None:
    if args.once and not args.watch:
        raise ValueError("--once renders one frame of --watch: give --watch too")


def _uptime(seconds: float) -> str:
    s = int(max(0.0, seconds))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"


def rounds_per_second(prev, cur, elapsed: float) -> tuple[float, bool]:
    """(rate, averaged): from the change of rounds_completed since the previous poll, else
    (first poll, or the server restarted) the average since the server started."""
    if prev is not None and elapsed > 0 and cur.rounds_completed >= prev.rounds_completed:
        return (cur.rounds_completed - prev.rounds_completed) / elapsed, False
    if cur.uptime_seconds > 0:
        return cur.rounds_completed / cur.uptime_seconds, True
    return 0.0, True


def _mean(values: Sequence[float]) -> float | None:
    return sum(values) / len(values) if values else None


def render(prev, cur, elapsed: float, *, title: str = "rlps", note: str = ""):
    """The live view of `cur` (a StatusResponse); `prev` (the poll before, or None) and
    `elapsed` (seconds between them) give the rounds per second. `note`: a warning line."""
    from rich.console import Group
    from rich.panel import Panel
    from rich.table import Table
    from rich.text import Text

    rate, averaged = rounds_per_second(prev, cur, elapsed)
    st = cur.settings
    head = Table.grid(padding=(0, 3))
    for _ in range(4):
        head.add_column()
    head.add_row(f"round [bold]{cur.round}[/]", f"version [bold]{cur.version}[/]",
                 f"rounds/s [bold]{rate:.2f}[/]{' (avg)' if averaged else ''}", f"uptime {_uptime(cur.uptime_seconds)}")
    head.add_row(f"workers [bold]{cur.active_workers}[/]/{st.barrier_size} active",
                 f"pushes in round {cur.pushes_in_round}", f"stragglers dropped {cur.stragglers_dropped}",
                 f"{st.aggregator or '?'}, {st.optimizer or '?'} lr {st.learning_rate:g}")
    if not cur.initialized:
        head.add_row("[yellow]waiting for the initial weights[/]", "", "", "")

    by_id = {w.worker_id: w for w in cur.last_round}
    workers = Table(title="workers", title_justify="left", expand=False)
    for col, justify in (("#", "right"), ("name", "left"), ("state", "left"), ("last push", "right"),
                         ("lag", "right"), ("weight", "right"), ("reward", "right"), ("pushes", "right"),
                         ("dropped", "right")):
        workers.add_column(col, justify=justify)
    for w in sorted(cur.workers, key=lambda w: w.worker_index):
        pushed = w.seconds_since_push >= 0
        last = by_id.get(w.worker_id)
        workers.add_row(
            str(w.worker_index), w.name or w.worker_id, "active" if w.active else "[yellow]dropped[/]",
            f"{w.seconds_since_push:.1f} s ago" if pushed else "-",
            str(cur.version - w.last_pushed_version) if pushed else "-",
            f"{last.weight:.4f}" if last else "-", f"{last.reward:.2f}" if last else "-",
            str(w.pushes), str(w.times_dropped))

    rewards = [w.reward for w in cur.last_round]
    losses = [w.loss for w in cur.last_round]
    last_round = Table.grid(padding=(0, 3))
    last_round.add_column()
    last_round.add_column(justify="right")
    reward, loss = _mean(rewards), _mean(losses)
    last_round.add_row("reward (mean)", "-" if reward is None else f"{reward:.2f}")
    if rewards:
        last_round.add_row("reward (min / max)", f"{min(rewards):.2f} / {max(rewards):.2f}")
    last_round.add_row("loss (mean)", "-" if loss is None else f"{loss:.4g}")
    for key in sorted(cur.last_round_metrics):
        last_round.add_row(key, f"{cur.last_round_metrics[key]:.4g}")

    parts = [head, workers, Panel(last_round, title="last round", title_align="left", expand=False)]
    if note:
        parts.append(Text(note, style="red"))
    return Panel(Group(*parts), title=f"rlps status {title}", title_align="left")


def watch(client, args: argparse.Namespace, console=None) -> int:
    """Poll every --interval seconds and redraw; Ctrl-C ends it (exit 0). The first poll's
    failure propagates (exit 1); later ones are shown in the view and polled again."""
    from rich.console import Console
    from rich.live import Live

    from rlps.client import RlpsClientError

    console = console or Console()
    cur, t = client.status(), time.monotonic()
    if args.once:
        console.print(render(None, cur, 0.0, title=args.server))
        return 0
    client.retries = 0  # the next poll is the retry
    prev, elapsed = None, 0.0
    try:
        with Live(render(prev, cur, elapsed, title=args.server), console=console, refresh_per_second=4) as live:
            while True:
                time.sleep(args.interval)
                try:
                    new = client.status()
                except RlpsClientError as e:
                    live.update(render(prev, cur, elapsed, title=args.server,
                                       note=f"server unreachable ({e.status}); polling again"))
                    continue
                now = time.monotonic()
                prev, cur, elapsed, t = cur, new, now - t, now
                live.update(render(prev, cur, elapsed, title=args.server))
    except KeyboardInterrupt:
        return 0


def run(args: argparse.Namespace) -> int:
    from google.protobuf.json_format import MessageToDict

    from rlps.client import ParameterServerClient

    with ParameterServerClient(args.server, token=args.token, timeout=args.timeout, retries=2) as c:
        if args.watch:
            return watch(c, args)
        print(json.dumps(MessageToDict(c.status(), preserving_proto_field_name=True), indent=2))
    return 0
