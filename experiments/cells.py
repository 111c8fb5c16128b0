"""The numbers of the report, grouped as its tables need them: one cell per (environment, network).

Computed once from the finished runs, then read by the tables and the figures
alike, so a figure can never show other numbers than the table beside it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import stats
from .logs import Experiment, RunLog
from .paper import BASELINE, FAMILY_ORDER, env_family, rule_order


def is_variant(rule: str) -> bool:
    """The softmax ("normalized") variants are compared in their own section."""
    return rule.endswith("-normalized")


@dataclass
class RuleStats:
    """One rule's finished runs in one cell and their per-run scores."""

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

    def absent(self, rule: str) -> str:
        """The entry of a rule without finished runs: "missing" if the grid asked for it."""
        return "missing" if rule in self.expected_rules else ""


def percents(have: dict[str, RuleStats], score: str) -> stats.Percentages:
    """The paper's % of Baseline-sum of the rules' mean ``score`` ("r_bar" or "r_bar_end"), among ``have``."""
    return stats.percent_of_baseline({r: float(getattr(s, score).mean()) for r, s in have.items()}, BASELINE)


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
    """Every cell with finished runs or expected by the grid (an expected cell without runs shows as missing)."""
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


def env_sort_key(exp: Experiment, env: str) -> tuple[int, str]:
    """The paper's order of environments, unknown ones after them by name."""
    spec = exp.envs.get(env)
    fam = env_family(spec.id if spec else env)
    return (FAMILY_ORDER.index(fam) if fam in FAMILY_ORDER else len(FAMILY_ORDER), env)
