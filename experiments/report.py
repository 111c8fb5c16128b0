"""``rlps report EXPDIR [--out docs/results]``: the paper's tables and figures from the round logs.

Reads only the experiment folder (``logs.py``: round logs, settings, done
markers, experiment.json) and writes ``REPORT.md`` plus PNG figures
(matplotlib, Agg backend) into ``--out``. Every number is computed by
``stats.py``; the definitions written into the report are those of
``stats.py``. Parts of the grid without finished runs are listed as missing.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from . import stats
from .grid import BASELINE, env_family, net_order, rule_label, rule_order
from .logs import Experiment, RunLog, load_experiment

FAMILY_ORDER = ["CartPole", "LunarLander", "BipedalWalker", "HalfCheetah", "HumanoidStandup"]


def is_variant(rule: str) -> bool:
    """The softmax ("normalized") variants are compared in their own section."""
    return rule.endswith("-normalized")


# --------------------------------------------------------------------------- the data of one cell


@dataclass
class RuleStats:
    rule: str
    runs: list[RunLog]
    r_bar: np.ndarray
    r_bar_end: np.ndarray
    steps: stats.StepsSummary | None
    seed_std: float | None

    @property
    def n(self) -> int:
        return len(self.runs)


@dataclass
class Cell:
    """One environment with one network size."""

    env: str
    net: str
    threshold: float | None
    rules: dict[str, RuleStats]
    expected_rules: list[str]
    expected_seeds: dict[str, int] = field(default_factory=dict)

    def main_rules(self) -> list[str]:
        return [r for r in self.ordered_rules() if not is_variant(r)]

    def ordered_rules(self) -> list[str]:
        return sorted(set(self.rules) | set(self.expected_rules), key=rule_order)


def rule_stats(rule: str, runs: list[RunLog], threshold: float | None, end_fraction: float) -> RuleStats:
    runs = sorted(runs, key=lambda r: r.seed)
    rb = np.array([stats.r_bar(r.reward) for r in runs])
    rbe = np.array([stats.r_bar_end(r.reward, end_fraction) for r in runs])
    steps = None
    if threshold is not None:
        per = [stats.steps_to_threshold(r.env_steps, r.reward, threshold) for r in runs]
        steps = stats.summarize_steps(per, [float(r.env_steps[-1]) for r in runs])
    return RuleStats(rule, runs, rb, rbe, steps, stats.mean_seed_std([r.reward for r in runs]))


def build_cells(exp: Experiment, end_fraction: float, thresholds: dict[str, float]) -> dict[tuple[str, str], Cell]:
    groups: dict[tuple[str, str], dict[str, list[RunLog]]] = {}
    for r in exp.complete():
        groups.setdefault((r.env, r.net), {}).setdefault(r.rule, []).append(r)
    expected: dict[tuple[str, str], dict[str, int]] = {}
    for key in exp.expected or ():
        env, rule, net, _ = key.split("/")
        expected.setdefault((env, net), {}).setdefault(rule, 0)
        expected[(env, net)][rule] += 1
    cells = {}
    for k in set(groups) | set(expected):
        env, net = k
        thr = thresholds.get(env, exp.threshold(env))
        rs = {rule: rule_stats(rule, runs, thr, end_fraction) for rule, runs in groups.get(k, {}).items()}
        cells[k] = Cell(env, net, thr, rs, sorted(expected.get(k, {}), key=rule_order), expected.get(k, {}))
    return cells


def env_sort_key(exp: Experiment, env: str) -> tuple:
    spec = exp.envs.get(env)
    fam = env_family(spec.id if spec else env)
    return (FAMILY_ORDER.index(fam) if fam in FAMILY_ORDER else len(FAMILY_ORDER), env)


# --------------------------------------------------------------------------- formatting


def fmt(v: float | None, digits: int = 2) -> str:
    if v is None or not math.isfinite(v):
        return "n/a"
    return f"{v:,.{digits}f}"


def fmt_pct(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.2f}%"


def md_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(out)


def mode_note(p: stats.Percentages) -> str:
    if p.mode == "ratio":
        return "value / Baseline-sum (negative values: 0 %)"
    if p.mode == "shifted":
        return f"shifted by the most negative value ({p.shift:,.2f})"
    return "undefined (no Baseline-sum, or Baseline-sum is the lowest after the shift)"


# --------------------------------------------------------------------------- report


@dataclass
class Options:
    out: Path
    reps: int = 2000
    seed: int = 0
    end_fraction: float = stats.END_FRACTION
    thresholds: dict[str, float] = field(default_factory=dict)
    figures: bool = True


class Report:
    def __init__(self, exp: Experiment, opt: Options):
        self.exp = exp
        self.opt = opt
        self.cells = build_cells(exp, opt.end_fraction, opt.thresholds)
        self.envs = sorted({e for e, _ in self.cells}, key=lambda e: env_sort_key(exp, e))
        self.figures: list[tuple[str, str]] = []  # (file, caption)
        self.lines: list[str] = []
        self.notes: list[str] = []

    # which network is "the" network of an environment's main table
    def main_net(self, env: str) -> str:
        nets = sorted({n for e, n in self.cells if e == env}, key=net_order)
        return "small" if "small" in nets else nets[0]

    def main_cells(self) -> list[Cell]:
        return [self.cells[(e, self.main_net(e))] for e in self.envs]

    def w(self, *lines: str) -> None:
        self.lines.extend(lines)

    # ------------------------------------------------------------------ sections
    def header(self) -> None:
        exp = self.exp
        done = exp.complete()
        self.w(
            "# rlps experiment report",
            "",
            f"Experiment folder: `{exp.path}`. Generated {_dt.datetime.now().strftime('%Y-%m-%d %H:%M')} by `rlps report` "
            "from the round logs only (`runs/*/*/*/seed*/rounds.jsonl`, `done.json`, `settings.json`, `experiment.json`).",
            "",
            f"Finished runs: {len(done)}" + (f" of {len(exp.expected)} in the grid." if exp.expected is not None else "."),
            "",
        )
        rows = []
        for env in self.envs:
            spec = exp.envs.get(env)
            for (e, net), cell in sorted(self.cells.items(), key=lambda kv: net_order(kv[0][1])):
                if e != env:
                    continue
                counts = ", ".join(
                    f"{rule_label(r)} {cell.rules[r].n if r in cell.rules else 0}"
                    + (f"/{cell.expected_seeds[r]}" if r in cell.expected_seeds else "")
                    for r in cell.ordered_rules()
                )
                rows.append(
                    [
                        env,
                        (spec.id + (f" `{json.dumps(dict(spec.kwargs), sort_keys=True)}`" if spec.kwargs else "")) if spec else "?",
                        net,
                        spec.budget_text() if spec else "?",
                        fmt(cell.threshold, 0) if cell.threshold is not None else "none",
                        counts,
                    ]
                )
        self.w("## Grid", "", md_table(["environment", "gymnasium id", "net", "budget per run", "threshold", "finished runs (of grid)"], rows), "")

    def definitions(self) -> None:
        f = self.opt.end_fraction
        self.w(
            "## Definitions",
            "",
            "- **R̄** of a run: the mean over all its rounds of the round's `reward_mean` (the mean, over the workers, "
            "of each worker's mean episodic return of its latest rollout). The R̄ of a rule is the mean over its runs (seeds).",
            f"- **R̄_end** of a run: the same mean over the last {f:.0%} of its rounds (ceil({f:g} n) rounds, at least one). "
            "The paper does not define the window of its \"average end reward\"; this is ours.",
            "- **% of Baseline-sum**, the paper's rule: \"when most algorithms have a negative reward, we shift all "
            "algorithms by the most negative value. However, if one or two algorithms get a negative reward, their percent "
            "is written as 0%.\" Here \"most\" = more than half of the rules in the table are negative; then "
            "% = 100 (v - m) / (b - m) with m the most negative value and b Baseline-sum, otherwise % = 100 v / b and 0 % "
            "for negative v. Our addition: a Baseline-sum <= 0 is always shifted; if Baseline-sum is then the lowest "
            "value, the percentages are n/a. Each table says which case applied. Intervals of the % (figure "
            "`bars_vs_sum.png`) are 95 % percentile intervals of the same rule applied to bootstrap means "
            f"(runs resampled within each rule, {self.opt.reps} resamples).",
            "- **Steps to threshold**: the running score s_t = 0.9 s_(t-1) + 0.1 r_t over the `reward_mean` of the run's "
            "rollouts (s_0 = r_0; a rollout is a round whose cumulative `env_steps` grew: the K epochs x M minibatches "
            "rounds of one rollout repeat its reward and are counted once); a run's value is the cumulative `env_steps` "
            "(all workers) of the first rollout with s_t >= threshold. The table shows the median over runs, a run that never got there counting as infinite; when "
            "that median is infinite the median training length is shown with a '+'. (k/n) = runs that got there. "
            "% = 100 x Baseline-sum steps / rule steps (faster = above 100 %), 0.0 % for a rule that did not get there. "
            "Thresholds are the paper's (LunarLander 80, CartPole 400, BipedalWalker 200, HalfCheetah 2500, "
            "HumanoidStandup 1.3e5).",
            "- **Variance table**: at each round the standard deviation (ddof 1) of `reward_mean` across the runs, "
            "averaged over the rounds (up to the shortest run). The paper calls its table \"variance\" without a "
            "definition; its values are on the scale of a standard deviation, so this is one.",
            "- **IQM**: interquartile mean (25 % trimmed mean over all runs and environments) of a per-run score (R̄ or "
            "R̄_end), with 95 % stratified-bootstrap percentile intervals (runs resampled within each environment), "
            f"{self.opt.reps} resamples, computed with rliable (`metrics.aggregate_iqm`, `library.get_interval_estimates`).",
            "- **P(X > Baseline-sum)**: probability that a run of X has a higher score than a run of Baseline-sum in the "
            "same environment (Mann-Whitney U / (n m), ties 1/2), averaged over environments, with the same kind of "
            "interval (rliable `metrics.probability_of_improvement`).",
            "- **Aggregating across environments**: scores are normalised per environment as (x - lo) / (hi - lo), "
            "lo and hi the lowest and highest score of any run of any rule in that environment (so 0 = worst run, "
            "1 = best run seen there), separately for R̄ and R̄_end. Only environments in which the rule (and, for "
            "P, Baseline-sum) has finished runs enter its row (column `envs`); to keep the run x environment matrix "
            "rectangular, each environment contributes the first n seeds, n the smallest number of runs the rule has in "
            "those environments. P(X > Y) does not depend on the normalisation.",
            "- **Curves**: the mean over runs of `reward_mean` against env steps (one point per rollout), each run "
            "linearly interpolated on a "
            "common grid (from the latest first point to the earliest last point of the runs), with the 95 % t interval "
            "of the mean (mean +- t(0.975, n-1) s / sqrt(n)).",
            "",
        )

    def paper_table(self, cell: Cell, rules: list[str], title: str) -> None:
        have = {r: cell.rules[r] for r in rules if r in cell.rules}
        p1 = stats.percent_of_baseline({r: float(s.r_bar.mean()) for r, s in have.items()}, BASELINE)
        p2 = stats.percent_of_baseline({r: float(s.r_bar_end.mean()) for r, s in have.items()}, BASELINE)
        rows = []
        for r in rules:
            if r not in have:
                rows.append([rule_label(r), "missing", "missing", f"0/{cell.expected_seeds.get(r, '?')}"])
                continue
            s = have[r]
            exp_n = cell.expected_seeds.get(r)
            rows.append(
                [
                    rule_label(r),
                    f"{fmt(float(s.r_bar.mean()))} ({fmt_pct(p1.percent[r])})",
                    f"{fmt(float(s.r_bar_end.mean()))} ({fmt_pct(p2.percent[r])})",
                    f"{s.n}" + (f"/{exp_n}" if exp_n else ""),
                ]
            )
        self.w(f"### {title}", "", md_table(["Algorithm", "R̄ (%)", "R̄_end (%)", "runs"], rows), "")
        self.w(f"% of R̄: {mode_note(p1)}. % of R̄_end: {mode_note(p2)}.", "")
        if BASELINE not in have:
            self.w("No finished Baseline-sum runs here: percentages are n/a.", "")

    def per_environment(self) -> None:
        self.w("## Results per environment (paper Tables cartpole ... humanoidstandup)", "")
        for cell in self.main_cells():
            rules = cell.main_rules()
            if not rules:
                continue
            self.paper_table(cell, rules, f"{cell.env} ({cell.net} network)")
            fig = self.curve_figure(cell, rules, f"curves_{cell.env}_{cell.net}.png")
            if fig:
                self.w(f"![{cell.env} {cell.net}]({fig})", "")

    def steps_table(self) -> None:
        cells = self.main_cells()
        rules = sorted({r for c in cells for r in c.main_rules()}, key=rule_order)
        if not cells or not rules:
            return
        header = ["Algorithm"] + [f"{c.env} ({fmt(c.threshold, 0) if c.threshold is not None else 'no threshold'})" for c in cells]
        rows = []
        for r in rules:
            row_s, row_p = [rule_label(r)], ["%"]
            for c in cells:
                s = c.rules.get(r)
                if s is None:
                    row_s.append("missing" if r in c.expected_rules else "")
                    row_p.append("")
                    continue
                if s.steps is None:
                    row_s.append("no threshold")
                    row_p.append("")
                    continue
                row_s.append(f"{s.steps.text()} ({s.steps.reached}/{s.steps.runs})")
                base = c.rules.get(BASELINE)
                _, txt = stats.steps_percent(base.steps if base else None, s.steps)
                row_p.append(txt)
            rows += [row_s, row_p]
        self.w(
            "## Steps to the reward threshold (paper Table converge)",
            "",
            "Environment steps at which the running score (0.9) first reached the threshold: median over runs "
            "(k/n runs reached it; '+' = the median run did not, the number is then the median training length).",
            "",
            md_table(header, rows),
            "",
        )

    def variance_table(self) -> None:
        cells = self.main_cells()
        rules = sorted({r for c in cells for r in c.main_rules()}, key=rule_order)
        if not cells or not rules:
            return
        rows = []
        for r in rules:
            row = [rule_label(r)]
            for c in cells:
                s = c.rules.get(r)
                if s is None:
                    row.append("missing" if r in c.expected_rules else "")
                else:
                    row.append(fmt(s.seed_std) if s.seed_std is not None else f"n/a ({s.n} run)")
            rows.append(row)
        self.w(
            "## Spread across seeds (paper Table variance)",
            "",
            "Mean over rounds of the across-seed standard deviation of `reward_mean`.",
            "",
            md_table(["Algorithm"] + [c.env for c in cells], rows),
            "",
        )

    def average_percent(self) -> None:
        cells = self.main_cells()
        rules = sorted({r for c in cells for r in c.main_rules() if r != BASELINE}, key=rule_order)
        rows = []
        for r in rules:
            v1, v2, envs = [], [], []
            for c in cells:
                have = {k: s for k, s in c.rules.items() if not is_variant(k)}
                if r not in have or BASELINE not in have:
                    continue
                p1 = stats.percent_of_baseline({k: float(s.r_bar.mean()) for k, s in have.items()}).percent[r]
                p2 = stats.percent_of_baseline({k: float(s.r_bar_end.mean()) for k, s in have.items()}).percent[r]
                if p1 is not None and p2 is not None:
                    v1.append(p1)
                    v2.append(p2)
                    envs.append(c.env)
            rows.append([rule_label(r), fmt_pct(float(np.mean(v1))) if v1 else "n/a", fmt_pct(float(np.mean(v2))) if v2 else "n/a", ", ".join(envs) or "none"])
        if rows:
            self.w(
                "## Average % of Baseline-sum over environments (paper section \"Average reward and end reward\")",
                "",
                "Plain mean of the per-environment percentages above (small network).",
                "",
                md_table(["Algorithm", "mean R̄ %", "mean R̄_end %", "environments"], rows),
                "",
            )
            fig = self.bars_figure(cells, rules)
            if fig:
                self.w(f"![bars]({fig})", "")

    def rliable_section(self) -> None:
        self.w("## Interquartile mean and probability of improvement (rliable)", "")
        err = stats.rliable_error()
        if err:
            self.w(f"rliable could not be imported ({err}); this section is missing.", "")
            self.notes.append(f"rliable unavailable: {err}")
            return
        reps, seed = self.opt.reps, self.opt.seed
        cells = [c for c in self.main_cells() if c.rules]
        per_env_poi: list[tuple[str, str, stats.Interval]] = []
        # per environment
        for c in cells:
            rules = [r for r in c.ordered_rules() if r in c.rules]
            rows = []
            base = c.rules.get(BASELINE)
            for r in rules:
                s = c.rules[r]
                row = [rule_label(r), str(s.n)]
                for score in ("r_bar", "r_bar_end"):
                    x = getattr(s, score)[:, None]
                    row.append(stats.iqm_interval(x, reps, seed).text("{:,.2f}"))
                for score in ("r_bar", "r_bar_end"):
                    if base is None or r == BASELINE:
                        row.append("")
                    else:
                        iv = stats.improvement_interval(getattr(s, score)[:, None], getattr(base, score)[:, None], reps, seed)
                        row.append(iv.text("{:.2f}"))
                        if score == "r_bar":
                            per_env_poi.append((r, c.env, iv))
                rows.append(row)
            self.w(
                f"### {c.env} ({c.net} network)",
                "",
                md_table(["Algorithm", "runs", "IQM R̄ [95% CI]", "IQM R̄_end [95% CI]", "P(> Baseline-sum) R̄", "P(> Baseline-sum) R̄_end"], rows),
                "",
            )
        # aggregate
        rules = sorted({r for c in cells for r in c.rules}, key=rule_order)
        rows = []
        poi: dict[str, tuple[stats.Interval, list[str]]] = {}
        norm: dict[str, dict[str, dict[str, np.ndarray]]] = {}
        for c in cells:
            norm[c.env] = {}
            for score in ("r_bar", "r_bar_end"):
                n, _, _ = stats.minmax_normalise({r: getattr(s, score) for r, s in c.rules.items()})
                norm[c.env][score] = n
        for r in rules:
            envs = [c for c in cells if r in c.rules and (r == BASELINE or BASELINE in c.rules)]
            if not envs:
                continue
            n = min(c.rules[r].n for c in envs)
            row = [rule_label(r), ", ".join(c.env for c in envs), str(n)]
            for score in ("r_bar", "r_bar_end"):
                m = np.stack([norm[c.env][score][r][:n] for c in envs], axis=1)
                row.append(stats.iqm_interval(m, reps, seed).text("{:.3f}"))
            for score in ("r_bar", "r_bar_end"):
                if r == BASELINE:
                    row.append("")
                    continue
                nb = min(c.rules[BASELINE].n for c in envs)
                x = np.stack([getattr(c.rules[r], score)[:n] for c in envs], axis=1)
                y = np.stack([getattr(c.rules[BASELINE], score)[:nb] for c in envs], axis=1)
                iv = stats.improvement_interval(x, y, reps, seed)
                row.append(iv.text("{:.2f}"))
                if score == "r_bar":
                    poi[r] = (iv, [c.env for c in envs])
            rows.append(row)
        if rows:
            self.w(
                "### All environments (normalised per environment)",
                "",
                md_table(["Algorithm", "envs", "runs per env", "IQM norm. R̄ [95% CI]", "IQM norm. R̄_end [95% CI]", "P(> Baseline-sum) R̄", "P(> Baseline-sum) R̄_end"], rows),
                "",
            )
        fig = self.poi_figure(per_env_poi, poi)
        if fig:
            self.w(f"![probability of improvement]({fig})", "")

    def network_sizes(self) -> None:
        envs = [e for e in self.envs if len({n for (x, n) in self.cells if x == e}) > 1]
        if not envs:
            return
        self.w("## Network size (paper Figures LunarMid, LunarLarge)", "")
        for env in envs:
            nets = sorted({n for (x, n) in self.cells if x == env}, key=net_order)
            for net in nets:
                cell = self.cells[(env, net)]
                if cell.main_rules():
                    self.paper_table(cell, cell.main_rules(), f"{env}, {net} network")
            fig = self.netsize_figure(env, nets)
            if fig:
                self.w(f"![{env} network sizes]({fig})", "")

    def softmax(self) -> None:
        pairs = []
        for (env, net), cell in sorted(self.cells.items(), key=lambda kv: (env_sort_key(self.exp, kv[0][0]), net_order(kv[0][1]))):
            for v in cell.ordered_rules():
                if is_variant(v):
                    pairs.append((cell, v.removesuffix("-normalized"), v))
        if not pairs:
            return
        self.w(
            "## Softmax (normalized) weights (paper Figure Softmax)",
            "",
            "The paper's variant with h = number of agents and the final weights divided by 2 (they sum to 1) against "
            "the weights that sum to 2. Percentages against Baseline-sum, computed among the rules of this table.",
            "",
        )
        for cell, base_rule, variant in pairs:
            rules = [r for r in (BASELINE, base_rule, variant) if r in cell.rules or r in cell.expected_rules]
            self.paper_table(cell, sorted(set(rules), key=rule_order), f"{cell.env} ({cell.net} network): {rule_label(base_rule)} vs {rule_label(variant)}")
            fig = self.curve_figure(cell, sorted(set(rules), key=rule_order), f"softmax_{cell.env}_{cell.net}_{base_rule}.png")
            if fig:
                self.w(f"![softmax {cell.env}]({fig})", "")

    def missing(self) -> None:
        exp = self.exp
        self.w("## Missing and incomplete runs", "")
        miss = exp.missing()
        if exp.expected is None:
            self.w("No experiment.json: the grid is taken to be the runs found, so nothing can be reported missing.", "")
        elif not miss:
            self.w("None missing: every run of the grid has finished.", "")
        else:
            groups: dict[str, list[str]] = {}
            for key in miss:
                env, rule, net, seed = key.split("/")
                groups.setdefault(f"{env}/{rule}/{net}", []).append(seed.removeprefix("seed"))
            rows = [[g, ", ".join(sorted(s, key=int))] for g, s in sorted(groups.items())]
            self.w(f"{len(miss)} run(s) of the grid have no finished round log; they are left out of every number above.", "")
            self.w(md_table(["env/rule/net", "seeds missing"], rows), "")
        inc = exp.incomplete()
        if inc:
            self.w("Run folders without `done.json` (cut off or still running; not used): " + ", ".join(f"`{r.key}` ({r.n} rounds)" for r in inc), "")
        extra = [p for p in exp.problems if "truncated last line" not in p]
        if extra:
            self.w("Problems while reading the logs:", "", *[f"- {p}" for p in extra[:50]], "")

    # ------------------------------------------------------------------ figures
    def _plt(self):
        import matplotlib

        matplotlib.use("Agg", force=True)
        import matplotlib.pyplot as plt

        return plt

    def _save(self, fig, name: str, caption: str) -> str:
        self.opt.out.mkdir(parents=True, exist_ok=True)
        fig.savefig(self.opt.out / name, dpi=110, bbox_inches="tight")
        self._plt().close(fig)
        self.figures.append((name, caption))
        return name

    def _curves(self, ax, cell: Cell, rules: Sequence[str]) -> bool:
        drawn = False
        colors = self._colors()
        for r in rules:
            s = cell.rules.get(r)
            if s is None:
                continue
            idx = [stats.rollout_rounds(run.env_steps) for run in s.runs]  # one point per rollout
            xs = [run.env_steps[i] for run, i in zip(s.runs, idx)]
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
        ax.set_xlabel("environment steps")
        ax.set_ylabel("reward_mean")
        ax.grid(alpha=0.3)
        if drawn:
            ax.legend(fontsize=7, loc="best")
        if missing:
            ax.text(0.01, 0.01, "missing: " + ", ".join(missing), transform=ax.transAxes, fontsize=7, color="crimson", va="bottom")
        return drawn

    def _colors(self) -> dict[str, Any]:
        import matplotlib

        cmap = matplotlib.colormaps["tab10"]
        names = ["r-weighted", "l-weighted", "sum", "avg", "fedavg", "r-weighted-normalized", "l-weighted-normalized"]
        return {n: cmap(i) for i, n in enumerate(names)}

    def curve_figure(self, cell: Cell, rules: Sequence[str], name: str) -> str | None:
        if not self.opt.figures or not any(r in cell.rules for r in rules):
            return None
        plt = self._plt()
        fig, ax = plt.subplots(figsize=(7, 4))
        self._curves(ax, cell, rules)
        ax.set_title(f"{cell.env} ({cell.net} network): mean reward, 95% CI of the mean", fontsize=10)
        return self._save(fig, _safe_name(name), f"{cell.env} {cell.net}")

    def netsize_figure(self, env: str, nets: Sequence[str]) -> str | None:
        if not self.opt.figures or not any(self.cells[(env, n)].rules for n in nets):
            return None
        plt = self._plt()
        fig, axes = plt.subplots(1, len(nets), figsize=(5 * len(nets), 4), sharey=True, squeeze=False)
        for ax, net in zip(axes[0], nets):
            cell = self.cells[(env, net)]
            self._curves(ax, cell, cell.main_rules())
            ax.set_title(f"{net} network", fontsize=10)
        fig.suptitle(f"{env}: network sizes (mean reward, 95% CI)", fontsize=11)
        return self._save(fig, _safe_name(f"netsize_{env}.png"), f"{env} network sizes")

    def bars_figure(self, cells: Sequence[Cell], rules: Sequence[str]) -> str | None:
        if not self.opt.figures or not rules or not any(BASELINE in c.rules for c in cells):
            return None
        plt = self._plt()
        from matplotlib.patches import Patch

        colors = self._colors()
        fig, axes = plt.subplots(1, 2, figsize=(12, 4.4), sharey=False)
        groups = [c.env for c in cells] + ["mean over envs"]
        width = 0.8 / max(1, len(rules))
        for ax, score, title in ((axes[0], "r_bar", "R̄"), (axes[1], "r_bar_end", "R̄_end")):
            samples_by_env = {}
            points_by_env = {}
            for k, c in enumerate(cells):
                have = {r: getattr(s, score) for r, s in c.rules.items() if not is_variant(r)}
                if BASELINE not in have:
                    continue
                samples_by_env[c.env] = stats.bootstrap_percent_samples(have, BASELINE, self.opt.reps, self.opt.seed + k)
                points_by_env[c.env] = stats.percent_of_baseline({r: float(v.mean()) for r, v in have.items()}).percent
            for j, r in enumerate(rules):
                for i, g in enumerate(groups):
                    x = i + (j - (len(rules) - 1) / 2) * width
                    label = None
                    if g == "mean over envs":
                        envs = [e for e in points_by_env if points_by_env[e].get(r) is not None]
                        if not envs:
                            ax.text(x, 2, "n/a", ha="center", va="bottom", fontsize=6, rotation=90)
                            continue
                        pt = float(np.mean([points_by_env[e][r] for e in envs]))
                        smp = np.mean(np.stack([samples_by_env[e][r] for e in envs]), axis=0)  # NaN where any env is undefined
                        iv = stats.percentile_interval(smp)
                        label = f"{len(envs)} env" + ("s" if len(envs) > 1 else "")
                    else:
                        cell = next(c for c in cells if c.env == g)
                        if r not in cell.rules:
                            ax.text(x, 2, "missing" if r in cell.expected_rules else "", ha="center", va="bottom", fontsize=6, rotation=90, color="crimson")
                            continue
                        pt = points_by_env.get(g, {}).get(r)
                        if pt is None:
                            ax.text(x, 2, "n/a", ha="center", va="bottom", fontsize=6, rotation=90)
                            continue
                        iv = stats.percentile_interval(samples_by_env[g][r])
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
        handles = [Patch(color=colors.get(r), label=rule_label(r)) for r in rules]
        fig.legend(handles=handles, loc="upper center", ncol=len(handles), fontsize=8, bbox_to_anchor=(0.5, -0.04))
        return self._save(fig, "bars_vs_sum.png", "every rule against Baseline-sum (% of R̄ and R̄_end, 95% bootstrap intervals)")

    def poi_figure(self, per_env: list[tuple[str, str, stats.Interval]], agg: dict[str, tuple[stats.Interval, list[str]]]) -> str | None:
        if not self.opt.figures or not (agg or per_env):
            return None
        plt = self._plt()
        colors = self._colors()
        rows: list[tuple[str, str, stats.Interval]] = list(per_env)
        for r, (iv, envs) in agg.items():
            if len(envs) > 1:
                rows.append((r, "all envs", iv))
        fig, ax = plt.subplots(figsize=(7, 0.35 * len(rows) + 1.3))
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

    # ------------------------------------------------------------------ all
    def write(self) -> Path:
        self.header()
        self.definitions()
        self.per_environment()
        self.steps_table()
        self.variance_table()
        self.average_percent()
        self.rliable_section()
        self.network_sizes()
        self.softmax()
        self.missing()
        if self.figures:
            self.w("## Figures", "", *[f"- `{f}`: {c}" for f, c in self.figures], "")
        out = self.opt.out
        out.mkdir(parents=True, exist_ok=True)
        path = out / "REPORT.md"
        path.write_text("\n".join(self.lines).rstrip() + "\n")
        return path


def _safe_name(name: str) -> str:
    import re

    return re.sub(r"[^A-Za-z0-9._=-]+", "-", name)


# --------------------------------------------------------------------------- command


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Flags of ``rlps report`` (for the lead's rlps.cli)."""
    p.description = "Write REPORT.md and PNG figures (the paper's tables, rliable intervals) from an experiment folder's round logs."
    p.add_argument("expdir", help="experiment folder written by `rlps experiment` (runs/<env>/<rule>/<net>/seed<k>/rounds.jsonl)")
    p.add_argument("--out", default="docs/results", help="output folder")
    p.add_argument("--reps", type=int, default=2000, help="bootstrap resamples")
    p.add_argument("--seed", type=int, default=0, help="seed of the bootstrap")
    p.add_argument("--end-fraction", type=float, default=stats.END_FRACTION, help="share of the last rounds that make R̄_end")
    p.add_argument("--threshold", action="append", default=[], metavar="ENV=VALUE", help="override a reward threshold (repeatable)")
    p.add_argument("--no-figures", action="store_true", help="tables only")


def run(args: argparse.Namespace) -> int:
    try:
        exp = load_experiment(args.expdir)
    except (FileNotFoundError, ValueError) as e:
        print(f"rlps report: {e}", file=sys.stderr)
        return 2
    thresholds = {}
    for t in args.threshold:
        env, sep, val = t.partition("=")
        if not sep:
            print(f"rlps report: --threshold {t!r}: use ENV=VALUE", file=sys.stderr)
            return 2
        thresholds[env] = float(val)
    if not exp.runs and not exp.expected:
        print(f"rlps report: {args.expdir} has no runs", file=sys.stderr)
        return 2
    opt = Options(Path(args.out), args.reps, args.seed, args.end_fraction, thresholds, not args.no_figures)
    path = Report(exp, opt).write()
    print(f"wrote {path} ({len(exp.complete())} finished runs, {len(exp.missing())} missing)")
    return 0
