"""The numbers of the report, as pure functions of per-round rewards.

Nothing here reads files or draws; ``report.py`` feeds it arrays from the round
logs (``docs/round-log.md``). Definitions, which REPORT.md repeats:

* R̄ (``r_bar``) of a run: the mean over all its rounds of the round's
  ``reward_mean``. The table's R̄ of a rule is the mean of its runs' R̄.
* R̄_end (``r_bar_end``) of a run: the same mean over the last
  ``END_FRACTION`` = 10 % of its rounds (ceil(0.1 n), at least one round).
  The paper calls it the "average end reward" without defining the window.
* % of Baseline-sum: ``percent_of_baseline`` (the paper's rule for negative
  values, quoted there).
* steps to threshold: ``steps_to_threshold`` (running score 0.9 over the
  rollouts, in cumulative env steps); per rule the median over runs
  (``summarize_steps``), '+' where it was not reached.
* variance table: ``mean_seed_std`` (a standard deviation across seeds).
* IQM with 95 % stratified-bootstrap intervals and probability of improvement:
  ``iqm_interval`` / ``improvement_interval`` (the rliable library); across
  environments on scores normalised by ``minmax_normalise``.
* curves: ``mean_curve_ci`` (t interval of the mean over seeds).
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass
from typing import Callable, Iterator, Mapping, Sequence

import numpy as np

END_FRACTION = 0.1
RUNNING_ALPHA = 0.9


# --------------------------------------------------------------------------- R̄ and R̄_end


def r_bar(rewards: Sequence[float]) -> float:
    """Mean over training of the per-round reward_mean."""
    r = np.asarray(rewards, dtype=np.float64)
    if r.size == 0:
        raise ValueError("a run without rounds has no R̄")
    return float(np.mean(r))


def end_window(n_rounds: int, fraction: float = END_FRACTION) -> int:
    """Number of last rounds that make up the "end" of a run of ``n_rounds``: ceil(fraction * n), >= 1."""
    if n_rounds <= 0:
        raise ValueError("a run without rounds has no end")
    if not 0 < fraction <= 1:
        raise ValueError("fraction must be in (0, 1]")
    # round() first so that 0.1 * 100 = 10.000000000000002 does not become 11
    return max(1, min(n_rounds, math.ceil(round(fraction * n_rounds, 9))))


def r_bar_end(rewards: Sequence[float], fraction: float = END_FRACTION) -> float:
    """Mean of reward_mean over the last ``end_window(n)`` rounds."""
    r = np.asarray(rewards, dtype=np.float64)
    return float(np.mean(r[-end_window(r.size, fraction):]))


# --------------------------------------------------------------------------- % of Baseline-sum


@dataclass(frozen=True)
class Percentages:
    """``percent[rule]`` in % of the baseline (None where it is undefined) and how it was made.

    ``mode`` is "ratio" (value / baseline), "shifted" ((value - m) / (baseline - m)
    with m the most negative value) or "undefined" (the baseline is the lowest
    value after the shift, so every ratio would divide by zero).
    """

    percent: dict[str, float | None]
    mode: str
    shift: float = 0.0


def percent_of_baseline(values: Mapping[str, float], baseline: str = "sum") -> Percentages:
    """The paper's "% of Baseline-sum" with its rule for negative values.

    The paper (Results, "Experiments and discussion"): "For the tables, when
    most algorithms have a negative reward, we shift all algorithms by the most
    negative value. However, if one or two algorithms get a negative reward,
    their percent is written as 0%." and in every table caption: "Values lower
    than the baseline, with negative rewards given a highly positive baseline,
    are set to 0.0 in the table."

    Read exactly, with the paper's own tables as the check:

    * "most" = strictly more than half of the rules in the table are negative
      (< 0): every value v becomes v - m, m the most negative value, and the
      percentage is 100 (v - m) / (b - m) for baseline b. The most negative
      rule therefore gets 0 %. LunarLander R̄ (all five negative, m = -132.84
      of Baseline-avg): R-Weighted (-52.69 + 132.84) / (-53.94 + 132.84) =
      101.58 % (paper 101.59 %), FedAvg 13.83 % (13.82 %), Baseline-avg 0.0 %.
    * otherwise ("one or two"; also exactly half, e.g. two of four) every
      negative rule gets 0 % and every other 100 v / b. LunarLander R̄_end
      (two of five negative): R-Weighted 84.55 / 78.39 = 107.86 % (107.85 %),
      Baseline-avg and FedAvg 0.0 %.
    * not covered by the paper, our choice: if the baseline itself is <= 0 while
      most rules are not negative, the ratio has no meaning ("a highly positive
      baseline" is assumed), so we shift as in the first case. If after the
      shift the baseline is 0 (it is the lowest value), the percentages are
      undefined (None, "n/a" in the report).

    Non-finite values (a missing rule) are left out of the count and get None.
    """
    vals = {k: float(v) for k, v in values.items() if v is not None and math.isfinite(float(v))}
    out: dict[str, float | None] = {k: None for k in values}
    if baseline not in vals:
        return Percentages(out, "undefined")
    b = vals[baseline]
    n_negative = sum(v < 0 for v in vals.values())
    if n_negative * 2 > len(vals) or b <= 0:
        m = min(vals.values())
        denom = b - m
        if denom <= 0:
            return Percentages(out, "undefined", m)
        for k, v in vals.items():
            out[k] = 100.0 * (v - m) / denom
        return Percentages(out, "shifted", m)
    for k, v in vals.items():
        out[k] = 0.0 if v < 0 else 100.0 * v / b
    return Percentages(out, "ratio")


# --------------------------------------------------------------------------- steps to threshold


def running_score(rewards: Sequence[float], alpha: float = RUNNING_ALPHA) -> np.ndarray:
    """running_t = alpha * running_{t-1} + (1 - alpha) * reward_t, started at running_0 = reward_0.

    The paper uses "the running score with a value of 0.9"; it does not say how
    the score starts. Starting at the first reward (not at 0) keeps the score
    on the reward's scale from the first round (HumanoidStandup starts near 3e4).
    """
    r = np.asarray(rewards, dtype=np.float64)
    out = np.empty_like(r)
    acc = 0.0
    for i, x in enumerate(r):
        acc = x if i == 0 else alpha * acc + (1.0 - alpha) * x
        out[i] = acc
    return out


def rollout_rounds(env_steps: Sequence[float]) -> np.ndarray:
    """Indices of the rounds that opened a new rollout: the first round and every
    round whose cumulative ``env_steps`` grew.

    `rlps train` runs K PPO epochs x M minibatches per rollout, each a server
    round; only the first round of a rollout reports new environment steps, and
    the others repeat its reward. With one round per rollout every round counts.
    """
    s = np.asarray(env_steps, dtype=np.float64)
    if s.size == 0:
        return np.zeros(0, dtype=np.int64)
    return np.concatenate([[0], np.nonzero(np.diff(s) > 0)[0] + 1]).astype(np.int64)


def steps_to_threshold(env_steps: Sequence[float], rewards: Sequence[float], threshold: float, alpha: float = RUNNING_ALPHA) -> int | None:
    """Environment steps (cumulative, all workers) at the first rollout whose
    running score is >= ``threshold``; None if the run never reached it.

    The running score is updated once per rollout (``rollout_rounds``), i.e. per
    new batch of episodes, as the paper's "episode number at which the running
    score reached the reward threshold" (Table converge) suggests; counting the
    K x M repeated epoch rounds would make the 0.9 score move K x M times faster.
    """
    idx = rollout_rounds(env_steps)
    s = running_score(np.asarray(rewards, dtype=np.float64)[idx], alpha)
    hit = np.nonzero(s >= threshold)[0]
    if hit.size == 0:
        return None
    return int(np.asarray(env_steps)[idx[hit[0]]])


@dataclass(frozen=True)
class StepsSummary:
    """Steps to threshold of one rule over its runs.

    ``steps`` is the median over runs where a run that never reached the
    threshold counts as +infinity; when that median is infinite (at most half of
    the runs reached it) ``steps`` is None and ``length`` (the median training
    length in env steps) is shown with a '+', as the paper's "150+".
    """

    steps: float | None
    length: float
    reached: int
    runs: int

    def text(self) -> str:
        if self.steps is None:
            return f"{self.length:,.0f}+"
        return f"{self.steps:,.0f}"


def summarize_steps(per_run: Sequence[int | None], lengths: Sequence[float]) -> StepsSummary:
    if len(per_run) == 0:
        raise ValueError("no runs")
    x = np.array([np.inf if v is None else float(v) for v in per_run])
    med = float(np.median(x))  # inf as soon as an infinite value enters the middle
    return StepsSummary(None if not math.isfinite(med) else med, float(np.median(lengths)), int(np.isfinite(x).sum()), len(x))


def steps_percent(baseline: StepsSummary | None, rule: StepsSummary | None) -> tuple[float | None, str]:
    """The paper's % row of the steps table: 100 * baseline_steps / rule_steps
    (faster than Baseline-sum -> above 100 %; R-Weighted LunarLander 122 / 117 =
    104.27 %, paper 104.28 %). A rule that never reached it gets 0.0 % (the
    paper's "150+ ... 0.0%"). If only the baseline never reached it, its
    training length stands in and the value is a lower bound (prefix '>');
    if neither did, n/a."""
    if baseline is None or rule is None:
        return None, "n/a"
    if rule.steps is None:
        # neither got there: nothing to compare
        return (0.0, "0.0%") if baseline.steps is not None else (None, "n/a")
    if baseline.steps is None:
        v = 100.0 * baseline.length / rule.steps
        return v, f">{v:.2f}%"
    v = 100.0 * baseline.steps / rule.steps
    return v, f"{v:.2f}%"


# --------------------------------------------------------------------------- variance


def align_rounds(curves: Sequence[Sequence[float]]) -> np.ndarray:
    """Stack curves by round index, cut to the shortest: shape (runs, rounds)."""
    if not curves:
        raise ValueError("no curves")
    n = min(len(c) for c in curves)
    return np.stack([np.asarray(c[:n], dtype=np.float64) for c in curves])


def mean_seed_std(curves: Sequence[Sequence[float]]) -> float | None:
    """The variance table's number: at every round the standard deviation
    (ddof = 1) of reward_mean across the runs (seeds), averaged over rounds
    (up to the shortest run). None with fewer than two runs.

    The paper labels its table "variance" without a definition; its numbers
    (CartPole 25-31 at R̄ ~ 265) are on the scale of a standard deviation of
    the reward, so this reports a standard deviation, and says so.
    """
    if len(curves) < 2:
        return None
    a = align_rounds(curves)
    return float(np.mean(np.std(a, axis=0, ddof=1)))


# --------------------------------------------------------------------------- curves


def common_grid(xs: Sequence[Sequence[float]], points: int = 200) -> np.ndarray:
    """Env-step grid shared by runs: from the latest first point to the earliest last point."""
    lo = max(float(x[0]) for x in xs)
    hi = min(float(x[-1]) for x in xs)
    if hi <= lo:
        return np.array([lo])
    return np.linspace(lo, hi, points)


def mean_curve_ci(xs: Sequence[Sequence[float]], ys: Sequence[Sequence[float]], points: int = 200, level: float = 0.95):
    """Mean reward curve over runs on a common env-step grid, with the t interval
    of the mean (mean +- t_{0.975, n-1} s / sqrt(n)) at every grid point.

    Each run's curve is linearly interpolated at the grid points. Returns
    (grid, mean, lo, hi); lo/hi equal the mean for a single run.
    """
    from scipy import stats as sps

    grid = common_grid(xs, points)
    a = np.stack([np.interp(grid, np.asarray(x, float), np.asarray(y, float)) for x, y in zip(xs, ys)])
    mean = a.mean(axis=0)
    n = a.shape[0]
    if n < 2:
        return grid, mean, mean.copy(), mean.copy()
    half = sps.t.ppf(0.5 + level / 2, n - 1) * a.std(axis=0, ddof=1) / math.sqrt(n)
    return grid, mean, mean - half, mean + half


# --------------------------------------------------------------------------- bootstrap of the % table


def bootstrap_percent_samples(
    per_rule: Mapping[str, Sequence[float]],
    baseline: str = "sum",
    reps: int = 2000,
    seed: int = 0,
) -> dict[str, np.ndarray]:
    """Bootstrap distribution of ``percent_of_baseline`` of the rules' means:
    every rule's runs are resampled with replacement (independently per rule,
    i.e. stratified by rule), the means recomputed and the paper's rule applied
    to them. Returns ``reps`` samples per rule, NaN where undefined."""
    rng = np.random.default_rng(seed)
    rules = [k for k, v in per_rule.items() if len(v) > 0]
    means = {}
    for k in rules:
        v = np.asarray(per_rule[k], dtype=np.float64)
        idx = rng.integers(0, v.size, size=(reps, v.size))
        means[k] = v[idx].mean(axis=1)
    out = {k: np.full(reps, np.nan) for k in per_rule}
    for i in range(reps):
        p = percent_of_baseline({k: means[k][i] for k in rules}, baseline).percent
        for k in rules:
            if p.get(k) is not None:
                out[k][i] = p[k]
    return out


def percentile_interval(samples: np.ndarray, level: float = 0.95, max_undefined: float = 0.05) -> tuple[float, float] | None:
    """Percentile interval of bootstrap samples; None if more than
    ``max_undefined`` of them are NaN (the statistic is too often undefined)."""
    s = np.asarray(samples, dtype=np.float64)
    ok = s[np.isfinite(s)]
    if s.size == 0 or ok.size < (1 - max_undefined) * s.size:
        return None
    return float(np.percentile(ok, (1 - level) / 2 * 100)), float(np.percentile(ok, (1 + level) / 2 * 100))


def bootstrap_percent(
    per_rule: Mapping[str, Sequence[float]],
    baseline: str = "sum",
    reps: int = 2000,
    seed: int = 0,
    level: float = 0.95,
) -> dict[str, tuple[float, float] | None]:
    """95 % percentile intervals of the % of Baseline-sum (see ``bootstrap_percent_samples``)."""
    samples = bootstrap_percent_samples(per_rule, baseline, reps, seed)
    return {k: percentile_interval(v, level) for k, v in samples.items()}


# --------------------------------------------------------------------------- rliable


_RLIABLE_ERROR: str | None = None


def rliable_error() -> str | None:
    """None if rliable imports, else why not (reported instead of its tables)."""
    global _RLIABLE_ERROR
    try:
        from rliable import library, metrics  # noqa: F401
    except Exception as e:  # arch/pandas version clashes raise TypeError at import
        _RLIABLE_ERROR = f"{type(e).__name__}: {e}"
        return _RLIABLE_ERROR
    return None


@contextlib.contextmanager
def _numpy_seed(seed: int) -> Iterator[None]:
    """rliable 1.2 draws its resamples from numpy's global RandomState; seed it
    for reproducible intervals and give the state back afterwards."""
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


@dataclass(frozen=True)
class Interval:
    point: float
    lo: float
    hi: float

    def text(self, fmt: str = "{:.3f}") -> str:
        return f"{fmt.format(self.point)} [{fmt.format(self.lo)}, {fmt.format(self.hi)}]"


def interval_estimate(scores: np.ndarray, func: Callable[[np.ndarray], float], reps: int = 2000, seed: int = 0, level: float = 0.95) -> Interval:
    """Point estimate and stratified-bootstrap percentile interval (rliable) of
    ``func`` on a (runs x tasks) score matrix."""
    from rliable import library

    s = np.asarray(scores, dtype=np.float64)
    if s.ndim != 2 or s.shape[0] < 1:
        raise ValueError("scores must be (runs x tasks)")
    with _numpy_seed(seed):
        pe, ie = library.get_interval_estimates(
            {"x": s}, lambda x: np.array([func(x)]), reps=reps, confidence_interval_size=level
        )
    return Interval(float(pe["x"][0]), float(ie["x"][0][0]), float(ie["x"][1][0]))


def iqm_interval(scores: np.ndarray, reps: int = 2000, seed: int = 0, level: float = 0.95) -> Interval:
    """Interquartile mean (25 % trimmed mean over all runs and tasks) with its
    95 % stratified-bootstrap interval (rliable ``metrics.aggregate_iqm``)."""
    from rliable import metrics

    return interval_estimate(scores, metrics.aggregate_iqm, reps, seed, level)


def improvement_interval(x: np.ndarray, y: np.ndarray, reps: int = 2000, seed: int = 0, level: float = 0.95) -> Interval:
    """P(X > Y): the probability that a run of X scores higher than a run of Y on
    the same task (Mann-Whitney U / (n m), ties count 1/2), averaged over tasks,
    with a 95 % stratified-bootstrap interval (runs of X and Y resampled
    independently within each task; rliable ``probability_of_improvement``)."""
    from rliable import library, metrics

    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if x.ndim != 2 or y.ndim != 2 or x.shape[1] != y.shape[1]:
        raise ValueError("x and y must be (runs x tasks) with the same tasks")
    with _numpy_seed(seed):
        pe, ie = library.get_interval_estimates(
            {"p": [x, y]},
            lambda a, b: np.array([metrics.probability_of_improvement(a, b)]),
            reps=reps,
            confidence_interval_size=level,
        )
    return Interval(float(pe["p"][0]), float(ie["p"][0][0]), float(ie["p"][1][0]))


def minmax_normalise(scores: Mapping[str, Sequence[float]]) -> tuple[dict[str, np.ndarray], float, float]:
    """Per-environment normalisation for aggregating across environments:
    (x - lo) / (hi - lo), lo and hi the lowest and highest score of any run of
    any rule in that environment; 0 = worst run seen there, 1 = best. All
    scores equal: everything is 0. Returns (normalised scores, lo, hi)."""
    allv = np.concatenate([np.asarray(v, dtype=np.float64) for v in scores.values() if len(v)])
    lo, hi = float(allv.min()), float(allv.max())
    span = hi - lo
    out = {k: (np.asarray(v, dtype=np.float64) - lo) / span if span > 0 else np.zeros(len(v)) for k, v in scores.items()}
    return out, lo, hi
