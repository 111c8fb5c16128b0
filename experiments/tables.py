"""The report's tables as markdown lines: the paper's tables, rliable's intervals, what is missing.

Pure functions of the cells (no files, no figures), so each table can be
checked on its own and the report only decides their order.
"""

from __future__ import annotations

import json

import numpy as np

from . import stats
from .cells import Cell, is_variant, percents
from .logs import Experiment
from .markdown import fmt, fmt_pct, md_table, mode_note
from .paper import BASELINE, rule_label, rule_order

ROUND_SCORES = ("r_bar", "r_bar_end")
POI_HEADER = ["P(> Baseline-sum) R̄", "P(> Baseline-sum) R̄_end"]


def grid_table(exp: Experiment, cells: list[Cell]) -> list[str]:
    """What the grid asked for and how many runs of each rule finished."""
    rows = []
    for cell in cells:
        spec = exp.envs.get(cell.env)
        counts = ", ".join(
            f"{rule_label(r)} {cell.rules[r].n if r in cell.rules else 0}"
            + (f"/{cell.expected_seeds[r]}" if r in cell.expected_seeds else "")
            for r in cell.ordered_rules()
        )
        rows.append(
            [
                cell.env,
                (spec.id + (f" `{json.dumps(dict(spec.kwargs), sort_keys=True)}`" if spec.kwargs else "")) if spec else "?",
                cell.net,
                spec.budget_text() if spec else "?",
                fmt(cell.threshold, 0) if cell.threshold is not None else "none",
                counts,
            ]
        )
    header = ["environment", "gymnasium id", "net", "budget per run", "threshold", "finished runs (of grid)"]
    return ["## Grid", "", md_table(header, rows), ""]


def paper_table(cell: Cell, rules: list[str], title: str) -> list[str]:
    """R̄ and R̄_end with their % of Baseline-sum, as in the paper's per-environment tables."""
    have = {r: cell.rules[r] for r in rules if r in cell.rules}
    p1, p2 = percents(have, "r_bar"), percents(have, "r_bar_end")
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
    out = [f"### {title}", "", md_table(["Algorithm", "R̄ (%)", "R̄_end (%)", "runs"], rows), ""]
    out += [f"% of R̄: {mode_note(p1)}. % of R̄_end: {mode_note(p2)}.", ""]
    if BASELINE not in have:
        out += ["No finished Baseline-sum runs here: percentages are n/a.", ""]
    return out


def main_rules(cells: list[Cell]) -> list[str]:
    return sorted({r for c in cells for r in c.main_rules()}, key=rule_order)


def steps_table(cells: list[Cell]) -> list[str]:
    rules = main_rules(cells)
    if not cells or not rules:
        return []
    header = ["Algorithm"] + [f"{c.env} ({fmt(c.threshold, 0) if c.threshold is not None else 'no threshold'})" for c in cells]
    rows = []
    for r in rules:
        row_s, row_p = [rule_label(r)], ["%"]
        for c in cells:
            s = c.rules.get(r)
            if s is None:
                row_s.append(c.absent(r))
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
    return [
        "## Steps to the reward threshold (paper Table converge)",
        "",
        f"Environment steps at which the running score ({stats.RUNNING_ALPHA:g}) first reached the threshold: median over runs "
        "(k/n runs reached it; '+' = the median run did not, the number is then the median training length).",
        "",
        md_table(header, rows),
        "",
    ]


def variance_table(cells: list[Cell]) -> list[str]:
    rules = main_rules(cells)
    if not cells or not rules:
        return []
    rows = []
    for r in rules:
        row = [rule_label(r)]
        for c in cells:
            s = c.rules.get(r)
            if s is None:
                row.append(c.absent(r))
            else:
                row.append(fmt(s.seed_std) if s.seed_std is not None else f"n/a ({s.n} run)")
        rows.append(row)
    return [
        "## Spread across seeds (paper Table variance)",
        "",
        "Mean over rounds of the across-seed standard deviation of `reward_mean`.",
        "",
        md_table(["Algorithm"] + [c.env for c in cells], rows),
        "",
    ]


def average_percent(cells: list[Cell]) -> tuple[list[str], list[str]]:
    """(lines, rules): the plain mean over environments of each rule's % of Baseline-sum."""
    rules = sorted({r for c in cells for r in c.main_rules() if r != BASELINE}, key=rule_order)
    rows = []
    for r in rules:
        v1, v2, envs = [], [], []
        for c in cells:
            have = {k: s for k, s in c.rules.items() if not is_variant(k)}
            if r not in have or BASELINE not in have:
                continue
            p1, p2 = percents(have, "r_bar").percent[r], percents(have, "r_bar_end").percent[r]
            if p1 is not None and p2 is not None:
                v1.append(p1)
                v2.append(p2)
                envs.append(c.env)
        rows.append([rule_label(r), fmt_pct(float(np.mean(v1))) if v1 else "n/a", fmt_pct(float(np.mean(v2))) if v2 else "n/a", ", ".join(envs) or "none"])
    if not rows:
        return [], rules
    return [
        "## Average % of Baseline-sum over environments (paper section \"Average reward and end reward\")",
        "",
        "Plain mean of the per-environment percentages above (small network).",
        "",
        md_table(["Algorithm", "mean R̄ %", "mean R̄_end %", "environments"], rows),
        "",
    ], rules


def iqm_table(c: Cell, reps: int, seed: int) -> tuple[list[str], list[tuple[str, str, stats.Interval]]]:
    """(lines, P(> Baseline-sum) on R̄ by rule) of one environment."""
    rows = []
    poi: list[tuple[str, str, stats.Interval]] = []
    base = c.rules.get(BASELINE)
    for r in [r for r in c.ordered_rules() if r in c.rules]:
        s = c.rules[r]
        row = [rule_label(r), str(s.n)]
        for score in ROUND_SCORES:
            row.append(stats.iqm_interval(getattr(s, score)[:, None], reps, seed).text("{:,.2f}"))
        for score in ROUND_SCORES:
            if base is None or r == BASELINE:
                row.append("")
                continue
            iv = stats.improvement_interval(getattr(s, score)[:, None], getattr(base, score)[:, None], reps, seed)
            row.append(iv.text("{:.2f}"))
            if score == "r_bar":
                poi.append((r, c.env, iv))
        rows.append(row)
    header = ["Algorithm", "runs", "IQM R̄ [95% CI]", "IQM R̄_end [95% CI]", *POI_HEADER]
    return [f"### {c.env} ({c.net} network)", "", md_table(header, rows), ""], poi


def iqm_all_envs(cells: list[Cell], reps: int, seed: int) -> tuple[list[str], dict[str, tuple[stats.Interval, list[str]]]]:
    """(lines, P(> Baseline-sum) on R̄ with its environments, by rule) over the environments, normalised."""
    norm = {c.env: {score: stats.minmax_normalise({r: getattr(s, score) for r, s in c.rules.items()})[0]
                    for score in ROUND_SCORES} for c in cells}
    rows = []
    poi: dict[str, tuple[stats.Interval, list[str]]] = {}
    for r in sorted({r for c in cells for r in c.rules}, key=rule_order):
        envs = [c for c in cells if r in c.rules and (r == BASELINE or BASELINE in c.rules)]
        if not envs:
            continue
        n = min(c.rules[r].n for c in envs)
        row = [rule_label(r), ", ".join(c.env for c in envs), str(n)]
        for score in ROUND_SCORES:
            m = np.stack([norm[c.env][score][r][:n] for c in envs], axis=1)
            row.append(stats.iqm_interval(m, reps, seed).text("{:.3f}"))
        for score in ROUND_SCORES:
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
    if not rows:
        return [], poi
    header = ["Algorithm", "envs", "runs per env", "IQM norm. R̄ [95% CI]", "IQM norm. R̄_end [95% CI]", *POI_HEADER]
    return ["### All environments (normalised per environment)", "", md_table(header, rows), ""], poi


def missing_section(exp: Experiment) -> list[str]:
    """Runs the grid asked for that did not finish, folders cut off, and problems reading the logs."""
    out = ["## Missing and incomplete runs", ""]
    miss = exp.missing()
    if exp.expected is None:
        out += ["No experiment.json: the grid is taken to be the runs found, so nothing can be reported missing.", ""]
    elif not miss:
        out += ["None missing: every run of the grid has finished.", ""]
    else:
        groups: dict[str, list[str]] = {}
        for key in miss:
            env, rule, net, seed = key.split("/")
            groups.setdefault(f"{env}/{rule}/{net}", []).append(seed.removeprefix("seed"))
        rows = [[g, ", ".join(sorted(s, key=int))] for g, s in sorted(groups.items())]
        out += [f"{len(miss)} run(s) of the grid have no finished round log; they are left out of every number above.", ""]
        out += [md_table(["env/rule/net", "seeds missing"], rows), ""]
    inc = exp.incomplete()
    if inc:
        out += ["Run folders that did not finish (no `done.json`: cut off or still running; or `done.json` says "
                "not complete: stopped by a signal, or its workers died; not used): "
                + ", ".join(f"`{r.key}` ({r.n} rounds; {r.why})" for r in inc), ""]
    extra = [p for p in exp.problems if "truncated last line" not in p]
    if extra:
        out += ["Problems while reading the logs:", "", *[f"- {p}" for p in extra[:50]], ""]
    return out
