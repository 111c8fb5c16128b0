"""Compare bench_round.py runs of two builds, cell by cell: the ratio of B's median to A's.

Each side may have several runs (alternated with the other side's, same hour); a cell's
figure is the median of its runs' medians. Prints one table per variant and the largest
ratio, so that "within 10 % of before" is read off directly.

    python bench/ab_round.py --a A1.jsonl A2.jsonl --b B1.jsonl B2.jsonl
"""

from __future__ import annotations

import argparse
import json
import statistics
from collections import defaultdict
from pathlib import Path


def cells(paths: list[Path]) -> dict[tuple[str, int, int], list[float]]:
    """(label, P, k) -> the median_ms of every run that measured it."""
    out: dict[tuple[str, int, int], list[float]] = defaultdict(list)
    for path in paths:
        for line in path.read_text().splitlines():
            r = json.loads(line)
            if r.get("status") == "ok" and r.get("median_ms") is not None:
                label = r["system"] + (f" {r['variant']}" if r.get("variant") not in (None, "", "default") else "")
                out[label, r["P"], r["k"]].append(r["median_ms"])
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--a", type=Path, nargs="+", required=True, help="JSON lines of build A (before)")
    ap.add_argument("--b", type=Path, nargs="+", required=True, help="JSON lines of build B (after)")
    args = ap.parse_args()
    a, b = cells(args.a), cells(args.b)
    worst: tuple[float, tuple] | None = None
    for label in sorted({key[0] for key in a} & {key[0] for key in b}):
        print(f"\n{label}: median ms, A (runs) -> B (runs), B / A")
        print(f"{'P':>11} {'k':>3} {'A':>10} {'B':>10} {'B/A':>6}   A runs / B runs")
        for key in sorted(k for k in a if k[0] == label and k in b):
            ma, mb = statistics.median(a[key]), statistics.median(b[key])
            ratio = mb / ma
            if worst is None or ratio > worst[0]:
                worst = (ratio, key)
            runs = f"{', '.join(f'{x:.3g}' for x in a[key])} / {', '.join(f'{x:.3g}' for x in b[key])}"
            print(f"{key[1]:>11,} {key[2]:>3} {ma:>10.3g} {mb:>10.3g} {ratio:>6.2f}   {runs}")
    if worst is not None:
        print(f"\nlargest B / A: {worst[0]:.2f} ({worst[1][0]}, P={worst[1][1]:,}, k={worst[1][2]})")


if __name__ == "__main__":
    main()
