"""``rlps report EXPDIR [--out docs/results]``: the paper's tables and figures from the round logs.

Reads only the experiment folder (``logs``: round logs, settings, done
markers, experiment.json) and writes ``REPORT.md`` plus PNG figures into
``--out``. Every number is computed by ``stats``; the definitions written into
the report are those of ``stats`` and ``paper``. Parts of the grid without
finished runs are listed as missing. The report is meant to be committed, so
it names the experiment folder relative to the repository (``markdown``).

This module decides what goes where: the tables are in ``tables``, the
figures in ``figures``, the cells they share in ``cells``.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import sys
from dataclasses import dataclass, field
from pathlib import Path

from . import claims, stats, tables
from .cells import Cell, build_cells, env_sort_key, is_variant
from .figures import Figures
from .grid import net_order
from .logs import Experiment, load_experiment
from .markdown import definitions, folder_text
from .paper import ASYNC_METHODS, BASELINE, env_family, rule_label, rule_order


@dataclass
class Options:
    out: Path
    reps: int = 2000
    seed: int = 0
    end_fraction: float = stats.END_FRACTION
    thresholds: dict[str, float] = field(default_factory=dict)
    figures: bool = True


class Report:
    """One REPORT.md: the sections in the paper's order, each table followed by its figure."""

    def __init__(self, exp: Experiment, opt: Options):
        self.exp = exp
        self.opt = opt
        self.cells = build_cells(exp, opt.end_fraction, opt.thresholds)
        self.envs = sorted({e for e, _ in self.cells}, key=lambda e: env_sort_key(exp, e))
        self.figures = Figures(opt.out, opt.figures, opt.reps, opt.seed)
        self.lines: list[str] = []

    def nets(self, env: str) -> list[str]:
        return sorted({n for e, n in self.cells if e == env}, key=net_order)

    def main_net(self, env: str) -> str:
        """The network of an environment's main table: small when there is one."""
        nets = self.nets(env)
        return "small" if "small" in nets else nets[0]

    def main_cells(self) -> list[Cell]:
        return [self.cells[(e, self.main_net(e))] for e in self.envs]

    def w(self, *lines: str) -> None:
        self.lines.extend(lines)

    def figure(self, name: str | None, alt: str) -> None:
        if name:
            self.w(f"![{alt}]({name})", "")

    # ------------------------------------------------------------------ sections
    def header(self) -> None:
        exp = self.exp
        self.w(
            "# rlps experiment report",
            "",
            f"Experiment folder: {folder_text(exp.path, self.opt.out)}. "
            f"Generated {_dt.datetime.now().strftime('%Y-%m-%d %H:%M')} by `rlps report` "
            "from the round logs only (`runs/*/*/*/seed*/rounds.jsonl.gz` or `rounds.jsonl`, `done.json`, `settings.json`, "
            "`experiment.json`). A run counts only if its `done.json` says `\"complete\": true`.",
            "",
            f"Finished runs: {len(exp.complete())}" + (f" of {len(exp.expected)} in the grid." if exp.expected is not None else "."),
            "",
        )
        self.w(*tables.grid_table(exp, [self.cells[(e, n)] for e in self.envs for n in self.nets(e)]))

    def per_environment(self) -> None:
        self.w("## Results per environment (paper Tables cartpole ... humanoidstandup)", "")
        for cell in self.main_cells():
            rules = cell.main_rules()
            if not rules:
                continue
            self.w(*tables.paper_table(cell, rules, f"{cell.env} ({cell.net} network)"))
            self.figure(self.figures.curves(cell, rules, f"curves_{cell.env}_{cell.net}.png"), f"{cell.env} {cell.net}")
            if any(r in ASYNC_METHODS for r in rules):  # async methods: also against the time they ran
                self.figure(self.figures.curves(cell, rules, f"time_{cell.env}_{cell.net}.png", axis="time"),
                            f"{cell.env} {cell.net} against wall time")

    def average_percent(self) -> None:
        cells = self.main_cells()
        lines, rules = tables.average_percent(cells)
        if lines:
            self.w(*lines)
            self.figure(self.figures.bars(cells, rules), "bars")

    def rliable_section(self) -> None:
        self.w("## Interquartile mean and probability of improvement (rliable)", "")
        err = stats.rliable_error()
        if err:
            self.w(f"rliable could not be imported ({err}); this section is missing.", "")
            return
        reps, seed = self.opt.reps, self.opt.seed
        cells = [c for c in self.main_cells() if c.rules]
        per_env: list[tuple[str, str, stats.Interval]] = []
        for c in cells:
            lines, poi = tables.iqm_table(c, reps, seed)
            self.w(*lines)
            per_env += poi
        lines, agg = tables.iqm_all_envs(cells, reps, seed)
        self.w(*lines)
        self.figure(self.figures.improvement(per_env, agg), "probability of improvement")

    def network_sizes(self) -> None:
        envs = [e for e in self.envs if len(self.nets(e)) > 1]
        if not envs:
            return
        self.w("## Network size (paper Figures LunarMid, LunarLarge)", "")
        for env in envs:
            cells = [self.cells[(env, net)] for net in self.nets(env)]
            for cell in cells:
                if cell.main_rules():
                    self.w(*tables.paper_table(cell, cell.main_rules(), f"{env}, {cell.net} network"))
            self.figure(self.figures.netsize(env, cells), f"{env} network sizes")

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
            rules = sorted({r for r in (BASELINE, base_rule, variant) if r in cell.rules or r in cell.expected_rules}, key=rule_order)
            self.w(*tables.paper_table(cell, rules, f"{cell.env} ({cell.net} network): {rule_label(base_rule)} vs {rule_label(variant)}"))
            self.figure(self.figures.curves(cell, rules, f"softmax_{cell.env}_{cell.net}_{base_rule}.png"), f"softmax {cell.env}")

    def family(self, env: str) -> str:
        spec = self.exp.envs.get(env)
        return env_family(spec.id if spec else env)

    def claims_section(self) -> None:
        main = self.main_cells()
        main_keys = {(c.env, c.net) for c in main}
        other = [c for k, c in sorted(self.cells.items()) if k not in main_keys]
        self.w(*claims.section(claims.Claims(main, other, self.family, self.opt.reps, self.opt.seed).build()))

    # ------------------------------------------------------------------ all
    def write(self) -> Path:
        self.header()
        self.claims_section()
        self.w(*definitions(self.opt.end_fraction, self.opt.reps))
        self.per_environment()
        self.w(*tables.steps_table(self.main_cells()))
        self.w(*tables.variance_table(self.main_cells()))
        self.average_percent()
        self.rliable_section()
        self.network_sizes()
        self.softmax()
        self.w(*tables.missing_section(self.exp))
        if self.figures.written:
            self.w("## Figures", "", *[f"- `{f}`: {c}" for f, c in self.figures.written], "")
        out = self.opt.out
        out.mkdir(parents=True, exist_ok=True)
        path = out / "REPORT.md"
        path.write_text("\n".join(self.lines).rstrip() + "\n")
        return path


# --------------------------------------------------------------------------- command


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Flags of ``rlps report`` (called by the ``rlps`` dispatcher and by ``python -m rlps.experiments``)."""
    p.description = "Write REPORT.md and PNG figures (the paper's tables, rliable intervals) from an experiment folder's round logs."
    p.add_argument("expdir", help="experiment folder written by `rlps experiment` (runs/<env>/<rule>/<net>/seed<k>/rounds.jsonl[.gz])")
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
