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
    "a3c": "A3C",
    "impala": "IMPALA",
}

BASELINE = "sum"

#: The paper's asynchronous baselines (Figure A3CIMPALA): not aggregation rules but worker
#: algorithms on a server in async mode, where each push is applied with weight 1 (the sum
#: rule). A grid names them like rules; a run gets these `rlps train` flags. The learning
#: rate is the one the CartPole learning tests use (tests/test_async_workers.py): with one
#: optimizer step per 20-step segment, sync PPO's 5e-3 is too large. The entropy bonus
#: beta = 0.01 is A3C's (Mnih et al. 2016) and IMPALA's order of magnitude.
ASYNC_METHODS: dict[str, tuple[str, ...]] = {
    "a3c": ("--aggregator", "sum", "--algo", "a3c", "--lr", "1e-3", "--n-steps", "20", "--ent-coef", "0.01"),
    "impala": ("--aggregator", "sum", "--algo", "impala", "--lr", "1e-3", "--n-steps", "20", "--ent-coef", "0.01"),
}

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
    """A grid may only name rules the server registers (`rlps train --aggregator` would refuse the
    rest) and the asynchronous methods."""
    if rule not in RULES and rule not in ASYNC_METHODS:
        raise ValueError(f"unknown aggregation rule {rule!r}; the server has {', '.join(sorted(RULES))} "
                         f"(and the async methods {', '.join(ASYNC_METHODS)})")


def rule_flags(rule: str) -> list[str]:
    """The `rlps train` flags that select a grid's rule or async method."""
    return list(ASYNC_METHODS.get(rule, ("--aggregator", rule)))


def aggregator_of(rule: str) -> str:
    """The server's --aggregator of a grid's rule (an async method runs with sum)."""
    flags = rule_flags(rule)
    return flags[flags.index("--aggregator") + 1]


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


# --------------------------------------------------------------------------- the paper's figures

#: The paper's per-environment tables (Tables cartpole, lunar, bipedal, halfcheetah,
#: humanoidstandup): (R̄ %, R̄_end %) of Baseline-sum, by family and rule.
PAPER_PERCENT: dict[str, dict[str, tuple[float, float]]] = {
    "CartPole": {"r-weighted": (98.29, 99.37), "l-weighted": (99.92, 100.10), "avg": (97.43, 99.24), "fedavg": (90.30, 94.05)},
    "LunarLander": {"r-weighted": (101.59, 107.85), "l-weighted": (160.24, 137.79), "avg": (0.0, 0.0), "fedavg": (13.82, 0.0)},
    "BipedalWalker": {"r-weighted": (106.32, 105.65), "l-weighted": (93.92, 91.83), "avg": (82.47, 86.97), "fedavg": (0.0, 0.0)},
    "HalfCheetah": {"r-weighted": (99.67, 100.72), "l-weighted": (109.84, 105.36), "avg": (103.5, 101.75)},
    "HumanoidStandup": {"r-weighted": (105.76, 106.97), "l-weighted": (105.29, 106.31)},
}

#: Section "Average reward and end reward": the mean over the five environments of the
#: per-environment percentages, (R̄ %, R̄_end %).
PAPER_AVERAGES: dict[str, tuple[float, float]] = {"r-weighted": (102.33, 104.11), "l-weighted": (113.84, 108.28)}

#: Table converge, the % row: 100 x Baseline-sum's steps / the rule's (above 100 % = faster).
PAPER_STEPS_PERCENT: dict[str, dict[str, float]] = {
    "LunarLander": {"r-weighted": 104.28, "l-weighted": 124.49, "avg": 0.0},
    "CartPole": {"r-weighted": 97.1, "l-weighted": 101.00, "avg": 98.0},
    "BipedalWalker": {"r-weighted": 120.14, "l-weighted": 87.26, "avg": 72.9},
    "HalfCheetah": {"r-weighted": 78.96, "l-weighted": 101.98, "avg": 128.72},
    "HumanoidStandup": {"r-weighted": 132.26, "l-weighted": 130.37},
}

#: Table variance (the paper's "variance"; on the scale of a standard deviation), by family and rule.
PAPER_VARIANCE: dict[str, dict[str, float]] = {
    "CartPole": {"r-weighted": 25.71, "l-weighted": 28.21, "sum": 28.60, "avg": 30.86, "impala": 13.25, "a3c": 118.81},
    "LunarLander": {"r-weighted": 33.37, "l-weighted": 57.37, "sum": 26.92, "avg": 50.87},
    "BipedalWalker": {"r-weighted": 33.57, "l-weighted": 40.26, "sum": 28.77, "avg": 40.66},
    "HalfCheetah": {"r-weighted": 256.32, "l-weighted": 515.75, "sum": 115.75, "avg": 229.85},
    "HumanoidStandup": {"r-weighted": 10652.59, "l-weighted": 5353.33, "sum": 7511.90},
}
