"""The report's figures (matplotlib, Agg backend): curves, network sizes, % of Baseline-sum, P(improvement).

Kept apart from the markdown so that the tables can be written, and tested,
without drawing anything; each method returns the file name to link, or None
when there is nothing to draw (or figures are off).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np

from . import stats
from .cells import Cell, is_variant, percents
from .grid import safe_name
from .paper import BASELINE, RULE_LABELS, rule_label


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def rule_colors() -> dict[str, Any]:
    """One fixed colour per rule, in the paper's order, the same in every figure."""
    import matplotlib

    cmap = matplotlib.colormaps["tab10"]
    return {n: cmap(i) for i, n in enumerate(RULE_LABELS)}


class Figures:
    """Writes PNGs into ``out`` and remembers (file, caption) of each for the report's list."""

    def __init__(self, out: Path, enabled: bool = True, reps: int = 2000, seed: int = 0):
        self.out = out
        self.enabled = enabled
        self.reps = reps
        self.seed = seed
        self.written: list[tuple[str, str]] = []

    def _save(self, fig: Any, name: str, caption: str) -> str:
        self.out.mkdir(parents=True, exist_ok=True)
        fig.savefig(self.out / name, dpi=110, bbox_inches="tight")
        _plt().close(fig)
        self.written.append((name, caption))
        return name

    def _curves(self, ax: Any, cell: Cell, rules: Sequence[str], axis: str = "env_steps") -> bool:
        """Mean curve and band of each rule against ``axis``: "env_steps", or "time" (seconds since
        the server started: the paper normalised A3C and IMPALA by the time they ran)."""
        drawn = False
        colors = rule_colors()
        for r in rules:
            s = cell.rules.get(r)
            if s is None:
                continue
            idx = [stats.rollout_rounds(run.env_steps) for run in s.runs]  # one point per rollout
            xs = [getattr(run, axis)[i] for run, i in zip(s.runs, idx)]
            ys = [run.reward[i] for run, i in zip(s.runs, idx)]
            grid, mean, lo, hi = stats.mean_curve_ci(xs, ys)
            c = colors.get(r)
            ax.plot(grid, mean, label=f"{rule_label(r)} (n={s.n})", color=c, lw=1.4)
            if s.n > 1:
                ax.fill_between(grid, lo, hi, color=c, alpha=0.18, lw=0)
            drawn = True
        missing = [rule_label(r) for r in rules if r not in cell.rules]
        if cell.threshold is not None and drawn:
            ax.axhline(cell.threshold, color="0.5", ls=":", lw=1, label=f"threshold {cell.threshold:g}")
        ax.set_xlabel("environment steps" if axis == "env_steps" else "wall time since the server started (s)")
        ax.set_ylabel("reward_mean")
        ax.grid(alpha=0.3)
        if drawn:
            ax.legend(fontsize=7, loc="best")
        if missing:
            ax.text(0.01, 0.01, "missing: " + ", ".join(missing), transform=ax.transAxes, fontsize=7, color="crimson", va="bottom")
        return drawn

    def curves(self, cell: Cell, rules: Sequence[str], name: str, axis: str = "env_steps") -> str | None:
        if not self.enabled or not any(r in cell.rules for r in rules):
            return None
        fig, ax = _plt().subplots(figsize=(7, 4))
        self._curves(ax, cell, rules, axis)
        per = "" if axis == "env_steps" else " against wall time"
        ax.set_title(f"{cell.env} ({cell.net} network): mean reward{per}, 95% CI of the mean", fontsize=10)
        return self._save(fig, safe_name(name), f"{cell.env} {cell.net}{per}")

    def netsize(self, env: str, cells: Sequence[Cell]) -> str | None:
        """One panel per network size of ``env``."""
        if not self.enabled or not any(c.rules for c in cells):
            return None
        fig, axes = _plt().subplots(1, len(cells), figsize=(5 * len(cells), 4), sharey=True, squeeze=False)
        for ax, cell in zip(axes[0], cells):
            self._curves(ax, cell, cell.main_rules())
            ax.set_title(f"{cell.net} network", fontsize=10)
        fig.suptitle(f"{env}: network sizes (mean reward, 95% CI)", fontsize=11)
        return self._save(fig, safe_name(f"netsize_{env}.png"), f"{env} network sizes")

    def _percent_samples(self, cells: Sequence[Cell], score: str) -> tuple[dict[str, dict], dict[str, dict]]:
        """Per environment: bootstrap samples and point values of every rule's % of Baseline-sum."""
        samples: dict[str, dict] = {}
        points: dict[str, dict] = {}
        for k, c in enumerate(cells):
            have = {r: s for r, s in c.rules.items() if not is_variant(r)}
            if BASELINE not in have:
                continue
            runs = {r: getattr(s, score) for r, s in have.items()}
            samples[c.env] = stats.bootstrap_percent_samples(runs, BASELINE, self.reps, self.seed + k)
            points[c.env] = percents(have, score).percent
        return samples, points

    def _bar_panel(self, ax: Any, cells: Sequence[Cell], rules: Sequence[str], score: str, title: str) -> None:
        colors = rule_colors()
        samples, points = self._percent_samples(cells, score)
        groups = [c.env for c in cells] + ["mean over envs"]
        width = 0.8 / max(1, len(rules))

        def note(x: float, text: str, color: str | None = None) -> None:
            ax.text(x, 2, text, ha="center", va="bottom", fontsize=6, rotation=90, color=color)

        for j, r in enumerate(rules):
            for i, g in enumerate(groups):
                x = i + (j - (len(rules) - 1) / 2) * width
                label = None
                if g == "mean over envs":
                    envs = [e for e in points if points[e].get(r) is not None]
                    if not envs:
                        note(x, "n/a")
                        continue
                    pt = float(np.mean([points[e][r] for e in envs]))
                    smp = np.mean(np.stack([samples[e][r] for e in envs]), axis=0)  # NaN where any env is undefined
                    iv = stats.percentile_interval(smp)
                    label = f"{len(envs)} env" + ("s" if len(envs) > 1 else "")
                else:
                    cell = next(c for c in cells if c.env == g)
                    if r not in cell.rules:
                        note(x, cell.absent(r), "crimson")
                        continue
                    pt = points.get(g, {}).get(r)
                    if pt is None:
                        note(x, "n/a")
                        continue
                    iv = stats.percentile_interval(samples[g][r])
                err = [[max(0.0, pt - iv[0])], [max(0.0, iv[1] - pt)]] if iv else None
                ax.bar([x], [pt], width, color=colors.get(r), yerr=err, capsize=2, ecolor="0.25")
                if label:
                    ax.text(x, (iv[1] if iv else pt) + 1, label, ha="center", va="bottom", fontsize=6)
        ax.axhline(100, color="k", lw=1, ls="--")
        ax.set_xticks(range(len(groups)))
        ax.set_xticklabels(groups, rotation=20, fontsize=8, ha="right")
        ax.set_ylabel(f"{title} in % of Baseline-sum")
        ax.set_title(f"{title}: % of Baseline-sum (dashed: 100 %), 95% bootstrap interval", fontsize=9)
        ax.grid(axis="y", alpha=0.3)

    def bars(self, cells: Sequence[Cell], rules: Sequence[str]) -> str | None:
        """Every rule's % of Baseline-sum per environment and on average, with bootstrap intervals."""
        if not self.enabled or not rules or not any(BASELINE in c.rules for c in cells):
            return None
        from matplotlib.patches import Patch

        colors = rule_colors()
        fig, axes = _plt().subplots(1, 2, figsize=(12, 4.4), sharey=False)
        for ax, score, title in ((axes[0], "r_bar", "R̄"), (axes[1], "r_bar_end", "R̄_end")):
            self._bar_panel(ax, cells, rules, score, title)
        handles = [Patch(color=colors.get(r), label=rule_label(r)) for r in rules]
        fig.legend(handles=handles, loc="upper center", ncol=len(handles), fontsize=8, bbox_to_anchor=(0.5, -0.04))
        return self._save(fig, "bars_vs_sum.png", "every rule against Baseline-sum (% of R̄ and R̄_end, 95% bootstrap intervals)")

    def improvement(self, per_env: list[tuple[str, str, stats.Interval]],
                    agg: dict[str, tuple[stats.Interval, list[str]]]) -> str | None:
        """P(rule > Baseline-sum) on R̄ per environment, and over environments where there are several."""
        if not self.enabled or not (agg or per_env):
            return None
        colors = rule_colors()
        rows: list[tuple[str, str, stats.Interval]] = list(per_env)
        for r, (iv, envs) in agg.items():
            if len(envs) > 1:
                rows.append((r, "all envs", iv))
        fig, ax = _plt().subplots(figsize=(7, 0.35 * len(rows) + 1.3))
        for i, (r, where, iv) in enumerate(rows):
            ax.errorbar(iv.point, i, xerr=[[iv.point - iv.lo], [iv.hi - iv.point]], fmt="o", color=colors.get(r), ecolor=colors.get(r), capsize=3, lw=2)
        ax.set_yticks(range(len(rows)))
        ax.set_yticklabels([f"{rule_label(r)} ({where})" for r, where, _ in rows], fontsize=8)
        ax.invert_yaxis()
        ax.axvline(0.5, color="k", ls="--", lw=1)
        ax.set_xlim(-0.02, 1.02)
        ax.grid(axis="x", alpha=0.3)
        ax.set_xlabel("P(rule > Baseline-sum) on R̄ (point, 95% stratified bootstrap CI)")
        return self._save(fig, "probability_of_improvement.png", "probability of improvement over Baseline-sum (rliable)")
