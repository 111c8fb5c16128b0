"""What the paper fixes, written once: its names for the rules, its reward thresholds, its table order.

The grid, the report's tables and the report's prose all read these, so a
threshold changed here changes every place that states it.
"""

from __future__ import annotations

import re

from rlps.server.rules import RULES

#: Display names: the paper's name of each rule the server registers
#: (``rlps.server.rules.RULES``, the only list of rules; a test checks that every
#: key here is registered), in the order of the paper's tables.
RULE_LABELS: dict[str, str] = {
    "r-weighted": "R-Weighted",
    "l-weighted": "L-Weighted",
    "sum": "Baseline-sum",
    "avg": "Baseline-avg",
    "fedavg": "FedAvg",
    "r-weighted-normalized": "R-Weighted (softmax)",
    "l-weighted-normalized": "L-Weighted (softmax)",
}

BASELINE = "sum"

#: The paper's reward thresholds of the steps-to-threshold table (Table
#: "converge"), by environment family (the gymnasium id without its version),
#: in the order of that table.
PAPER_THRESHOLDS: dict[str, float] = {
    "LunarLander": 80.0,
    "CartPole": 400.0,
    "BipedalWalker": 200.0,
    "HalfCheetah": 2500.0,
    "HumanoidStandup": 1.3e5,
}

#: Environment families in the order of the paper's per-environment tables.
FAMILY_ORDER = ["CartPole", "LunarLander", "BipedalWalker", "HalfCheetah", "HumanoidStandup"]


def rule_label(rule: str) -> str:
    return RULE_LABELS.get(rule, rule)


def rule_order(rule: str) -> tuple[int, str]:
    """Sort key: the paper's order first, other registered rules after, by name."""
    names = list(RULE_LABELS)
    return (names.index(rule), rule) if rule in names else (len(names), rule)


def check_rule(rule: str) -> None:
    """A grid may only name rules the server registers (`rlps train --aggregator` would refuse the rest)."""
    if rule not in RULES:
        raise ValueError(f"unknown aggregation rule {rule!r}; the server has {', '.join(sorted(RULES))}")


def env_family(env_id: str) -> str:
    """``LunarLander-v3`` -> ``LunarLander``."""
    return re.sub(r"-v\d+$", "", env_id)


def default_threshold(env_id: str) -> float | None:
    return PAPER_THRESHOLDS.get(env_family(env_id))


def number_text(v: float) -> str:
    """``80`` for 80.0, ``1.3e5`` for 130000: how the paper writes its thresholds."""
    if abs(v) < 1e5:
        return f"{v:g}"
    mantissa, exponent = f"{v:e}".split("e")
    return f"{mantissa.rstrip('0').rstrip('.')}e{int(exponent)}"


def thresholds_text() -> str:
    """``LunarLander 80, CartPole 400, ...`` for the report's definitions."""
    return ", ".join(f"{fam} {number_text(v)}" for fam, v in PAPER_THRESHOLDS.items())
