"""CPU accounting from /proc for the profiling scripts: how busy the machine was beside a run."""

from __future__ import annotations

import os


def _machine_ticks() -> list[int]:
    """The machine's CPU ticks since boot by state (the "cpu" line of /proc/stat: user, nice,
    system, idle, iowait, irq, softirq, steal, ...)."""
    with open("/proc/stat") as f:
        return [int(x) for x in f.readline().split()[1:]]


def machine_busy() -> tuple[float, float]:
    """(busy, total) core-seconds of the whole machine so far, from /proc/stat."""
    f = _machine_ticks()
    hz = os.sysconf("SC_CLK_TCK")
    return (sum(f) - f[3] - f[4]) / hz, sum(f) / hz


def cpu_ticks() -> tuple[int, int]:
    """(all, steal) CPU ticks of this machine since boot ((0, 0) where /proc/stat has none).
    Steal is the time the hypervisor ran something else while one of our vCPUs wanted to run."""
    try:
        v = _machine_ticks()[:8]
    except (OSError, ValueError):
        return 0, 0
    return sum(v), v[7] if len(v) > 7 else 0


def steal_percent(before: tuple[int, int], after: tuple[int, int]) -> float:
    """The share of the machine's CPU time between two cpu_ticks() the hypervisor took."""
    total = after[0] - before[0]
    return 100.0 * (after[1] - before[1]) / total if total > 0 else float("nan")


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of one process."""
    f = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")
