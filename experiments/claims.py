"""The report's section "The paper's claims": one row per claim, our 95 % interval, a verdict.

Every claim is a number of the paper's Results (``paper.PAPER_*``) or one of
its sentences, set against the same statistic computed from our finished runs
with a 95 % bootstrap interval over seeds (runs resampled with replacement
within each rule, ``stats.bootstrap_percent_samples`` and the helpers below;
P(X > Y) with rliable's stratified bootstrap). ``decide`` is the one decision
rule; REPORT.md prints ``RULE_TEXT``, which says the same in words.

A claim is about an effect against a *null* (100 % of Baseline-sum, a
difference of 0, P = 0.5) in a *direction*: the sign of the paper's figure
minus the null, or, when the paper's figure is within ``EQUIVALENCE_MARGIN``
of the null (the paper's own "almost identically", "within 2 %"), a claim of
no difference.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from . import stats
from .cells import Cell, RuleStats, is_variant, percents
from .markdown import md_table
from .paper import BASELINE, PAPER_AVERAGES, PAPER_PERCENT, PAPER_STEPS_PERCENT, PAPER_VARIANCE, rule_label

SUPPORTED = "supported"
CONTRADICTED = "contradicted"
UNDECIDED = "undecided at this power"

#: A paper figure within this many percentage points of 100 % is a claim of no difference
#: (for P(X > Y) the margin is ``P_MARGIN`` around 0.5).
EQUIVALENCE_MARGIN = 2.0
P_MARGIN = 0.05
SCORES = (("r_bar", "R̄"), ("r_bar_end", "R̄_end"))

RULE_TEXT = (
    "**Decision rule** (`experiments/claims.py: decide`). For each claim: the paper's figure p (if it gives one), "
    "our estimate with its 95 % bootstrap interval [lo, hi] over seeds, the null value n0 of no effect (100 % of "
    "Baseline-sum, a difference of 0, P = 0.5) and the claimed direction (the sign of p - n0, or the sentence's; "
    f"a p within {EQUIVALENCE_MARGIN:g} percentage points of 100 % (P within {P_MARGIN:g} of 0.5) is a claim of "
    "*no difference*, margin m). "
    "A directional claim is **supported** if the interval excludes n0 on the claimed side and contains p (when "
    "there is one); **contradicted** if the interval holds no value on the claimed side of n0 (hi <= n0 for a "
    "claimed gain, lo >= n0 for a claimed loss); otherwise **undecided at this power** (the note says whether the "
    "direction is confirmed but p lies outside the interval, or p lies outside but no effect is not excluded). A "
    "no-difference claim is **supported** if the interval lies inside [n0 - m, n0 + m], **contradicted** if it lies "
    "entirely outside, otherwise undecided. The half-width (hi - lo) / 2 is the smallest difference these runs could "
    "have told from no effect: \"undecided\" with a wide interval means *not shown*, not *no effect*. With fewer than "
    "two runs of a rule, or a statistic undefined in more than 5 % of the resamples, there is no interval and the "
    "claim is undecided. With 3 to 5 seeds the percentile bootstrap is too narrow rather than too wide; read those "
    "rows with care."
)


@dataclass(frozen=True)
class Verdict:
    label: str
    why: str = ""


def decide(lo: float | None, hi: float | None, null: float, paper: float | None = None,
           direction: int | None = None, margin: float = EQUIVALENCE_MARGIN) -> Verdict:
    """The decision rule (see ``RULE_TEXT``). ``direction`` +1 / -1 / 0 (no difference); when None
    it is derived from ``paper`` and ``margin``."""
    if lo is None or hi is None or not (math.isfinite(lo) and math.isfinite(hi)):
        return Verdict(UNDECIDED, "no interval")
    if direction is None:
        if paper is None:
            raise ValueError("a claim needs the paper's figure or a direction")
        direction = 0 if abs(paper - null) <= margin else (1 if paper > null else -1)
    if direction == 0:
        if null - margin <= lo and hi <= null + margin:
            return Verdict(SUPPORTED, f"interval inside no-difference band [{null - margin:g}, {null + margin:g}]")
        if hi < null - margin or lo > null + margin:
            return Verdict(CONTRADICTED, "interval outside the no-difference band")
        return Verdict(UNDECIDED, "interval wider than the no-difference band")
    gain = direction > 0
    excludes_null = lo > null if gain else hi < null
    against = hi <= null if gain else lo >= null
    has_paper = paper is None or lo <= paper <= hi
    if excludes_null and has_paper:
        return Verdict(SUPPORTED, "")
    if against:
        return Verdict(CONTRADICTED, "no value of the interval on the claimed side")
    if excludes_null:
        side = "above" if paper > hi else "below"
        return Verdict(UNDECIDED, f"direction confirmed, but the paper's figure is {side} our interval")
    if not has_paper:
        return Verdict(UNDECIDED, "paper's figure outside our interval, but no effect not excluded")
    if paper is None:
        return Verdict(UNDECIDED, "interval contains no effect")
    return Verdict(UNDECIDED, "interval contains both no effect and the paper's figure")


@dataclass(frozen=True)
class ClaimRow:
    claim: str
    paper: float | None
    paper_text: str
    point: float | None
    lo: float | None
    hi: float | None
    null: float
    verdict: Verdict
    unit: str = "%"  # "%", "" (a difference in reward units) or "P"
    note: str = ""

    @property
    def half_width(self) -> float | None:
        if self.lo is None or self.hi is None:
            return None
        return (self.hi - self.lo) / 2

    def cells(self) -> list[str]:
        def f(v: float | None) -> str:
            if v is None or not math.isfinite(v):
                return "n/a"
            return f"{v:.2f}" if self.unit == "P" else f"{v:,.1f}"

        unit = " %" if self.unit == "%" else ""
        ours = "n/a" if self.point is None else f"{f(self.point)}{unit}"
        if self.lo is not None and self.hi is not None:
            ours += f" [{f(self.lo)}, {f(self.hi)}]"
        hw = self.half_width
        hw_text = "n/a" if hw is None else f"±{f(hw)}" + (" pp" if self.unit == "%" else "")
        why = "; ".join(x for x in (self.verdict.why, self.note) if x)
        return [self.claim, self.paper_text, ours, hw_text, f"**{self.verdict.label}**" + (f" ({why})" if why else "")]


# --------------------------------------------------------------------------- bootstrap helpers


def _interval(samples: np.ndarray) -> tuple[float | None, float | None]:
    iv = stats.percentile_interval(samples)
    return (None, None) if iv is None else iv


def _enough(*rs: RuleStats | None) -> bool:
    return all(r is not None and r.n >= 2 for r in rs)


def diff_samples(x: np.ndarray, y: np.ndarray, reps: int, seed: int) -> np.ndarray:
    """Bootstrap of mean(x) - mean(y), x and y resampled independently."""
    rng = np.random.default_rng(seed)
    xi = rng.integers(0, x.size, size=(reps, x.size))
    yi = rng.integers(0, y.size, size=(reps, y.size))
    return x[xi].mean(axis=1) - y[yi].mean(axis=1)


def steps_percent_samples(rule: RuleStats, base: RuleStats, threshold: float, reps: int, seed: int) -> np.ndarray:
    """Bootstrap of the steps table's % (``stats.steps_percent``), runs resampled within each rule; NaN where n/a."""
    def per_run(s: RuleStats) -> tuple[list[int | None], list[float]]:
        return ([stats.steps_to_threshold(r.env_steps, r.reward, threshold) for r in s.runs],
                [float(r.env_steps[-1]) for r in s.runs])

    (ps, pl), (bs, bl) = per_run(rule), per_run(base)
    rng = np.random.default_rng(seed)
    out = np.full(reps, np.nan)
    for i in range(reps):
        a = rng.integers(0, len(ps), len(ps))
        b = rng.integers(0, len(bs), len(bs))
        v, _ = stats.steps_percent(stats.summarize_steps([bs[j] for j in b], [bl[j] for j in b]),
                                   stats.summarize_steps([ps[j] for j in a], [pl[j] for j in a]))
        if v is not None:
            out[i] = v
    return out


def spread_ratio_samples(rule: RuleStats, base: RuleStats, reps: int, seed: int) -> np.ndarray:
    """Bootstrap of 100 x seed-std(rule) / seed-std(Baseline-sum) (``stats.mean_seed_std``).

    A resample that draws one run only, on either side, has no spread across seeds: it is
    undefined (NaN), not a ratio of rounding residues (which reached 1e18 % with 3 seeds).
    With few seeds such draws are common, and the row then has no interval."""
    a = stats.align_rounds([r.reward for r in rule.runs])
    b = stats.align_rounds([r.reward for r in base.runs])
    rng = np.random.default_rng(seed)
    out = np.full(reps, np.nan)
    for i in range(reps):
        ia, ib = rng.integers(0, a.shape[0], a.shape[0]), rng.integers(0, b.shape[0], b.shape[0])
        if np.unique(ia).size < 2 or np.unique(ib).size < 2:
            continue
        sa = np.std(a[ia], axis=0, ddof=1).mean()
        sb = np.std(b[ib], axis=0, ddof=1).mean()
        if sb > 0:
            out[i] = 100.0 * sa / sb
    return out


# --------------------------------------------------------------------------- the claims


class Claims:
    """Builds the rows from the report's cells; ``family(env label)`` gives the paper's environment family."""

    def __init__(self, main_cells: Sequence[Cell], other_cells: Sequence[Cell], family: Callable[[str], str],
                 reps: int = 2000, seed: int = 0):
        self.main = [c for c in main_cells if c.rules]
        self.other = [c for c in other_cells if c.rules]
        self.family = family
        self.reps = reps
        self.seed = seed
        self.rows: list[ClaimRow] = []

    def _seed(self) -> int:
        return self.seed + len(self.rows)

    def _row(self, claim: str, paper: float | None, paper_text: str, point: float | None,
             iv: tuple[float | None, float | None], null: float, direction: int | None = None, unit: str = "%",
             note: str = "", margin: float | None = None) -> None:
        lo, hi = iv
        m = (P_MARGIN if unit == "P" else EQUIVALENCE_MARGIN) if margin is None else margin
        v = decide(lo, hi, null, paper, direction, m)
        if point is None and v.label != UNDECIDED:
            v = Verdict(UNDECIDED, "no estimate")
        self.rows.append(ClaimRow(claim, paper, paper_text, point, lo, hi, null, v, unit, note))

    @staticmethod
    def _have(cell: Cell) -> dict[str, RuleStats]:
        return {r: s for r, s in cell.rules.items() if not is_variant(r)}

    def percent_rows(self) -> None:
        """Per environment: each rule's R̄ and R̄_end in % of Baseline-sum against the paper's table."""
        for c in self.main:
            fam = self.family(c.env)
            have = self._have(c)
            for rule, figures in PAPER_PERCENT.get(fam, {}).items():
                if rule not in have:
                    continue
                for (score, name), paper in zip(SCORES, figures):
                    point = percents(have, score).percent.get(rule) if BASELINE in have else None
                    iv: tuple[float | None, float | None] = (None, None)
                    if _enough(have.get(rule), have.get(BASELINE)):
                        smp = stats.bootstrap_percent_samples({r: getattr(s, score) for r, s in have.items()},
                                                              BASELINE, self.reps, self._seed())
                        iv = _interval(smp[rule])
                    self._row(f"{c.env}: {rule_label(rule)} {name} % of Baseline-sum", paper, f"{paper:.2f} %",
                              point, iv, 100.0)
                    d = 0 if abs(paper - 100.0) <= EQUIVALENCE_MARGIN else (1 if paper > 100.0 else -1)
                    self._difference_row(c.env, c, rule, score, name, d, f"{paper:.2f} %")

    def _difference_row(self, label: str, c: Cell, rule: str, score: str, name: str, d: int, paper_text: str) -> None:
        """The same claim as a difference of means in reward units, rule minus Baseline-sum: always
        defined (the paper's % is not when Baseline-sum is near or below the other rules' rewards),
        so its half-width is the smallest difference these seeds could detect. ``d``: the claimed
        direction (+1 higher, -1 lower, 0 no difference, whose margin is 2 % of |Baseline-sum's mean|)."""
        s, b = c.rules.get(rule), c.rules.get(BASELINE)
        if s is None or b is None:
            return
        x, y = getattr(s, score), getattr(b, score)
        iv = _interval(diff_samples(x, y, self.reps, self._seed())) if _enough(s, b) else (None, None)
        margin = EQUIVALENCE_MARGIN / 100.0 * abs(float(y.mean()))
        self._row(f"{label}: {rule_label(rule)} {name} - Baseline-sum {name}", None,
                  f"{'higher' if d > 0 else 'lower' if d < 0 else 'equal'} ({paper_text})", float(x.mean() - y.mean()),
                  iv, 0.0, d, unit="", note="reward units" + (f"; margin ±{margin:.2f}" if d == 0 else ""),
                  margin=margin if d == 0 else None)

    def average_rows(self) -> None:
        """The averages over environments (paper: over its five) of R-/L-Weighted's percentages."""
        for rule, figures in PAPER_AVERAGES.items():
            for k, ((score, name), paper) in enumerate(zip(SCORES, figures)):
                points, samples, envs = [], [], []
                for j, c in enumerate(self.main):
                    have = self._have(c)
                    if rule not in have or BASELINE not in have:
                        continue
                    p = percents(have, score).percent.get(rule)
                    if p is None:
                        continue
                    envs.append(c.env)
                    points.append(p)
                    if _enough(have[rule], have[BASELINE]):
                        smp = stats.bootstrap_percent_samples({r: getattr(s, score) for r, s in have.items()},
                                                              BASELINE, self.reps, self.seed + 1000 * (j + 1) + k)
                        samples.append(smp[rule])
                if not envs:
                    continue
                iv = _interval(np.mean(np.stack(samples), axis=0)) if len(samples) == len(envs) else (None, None)
                note = f"mean over {len(envs)} env(s): {', '.join(envs)}; the paper's is over 5"
                self._row(f"{rule_label(rule)}: mean {name} % over environments", paper, f"{paper:.2f} %",
                          float(np.mean(points)), iv, 100.0, note=note)

    def improvement_rows(self) -> None:
        """P(L-Weighted > Baseline-sum) on R̄ per environment and over environments."""
        rule = "l-weighted"
        used = []
        for c in self.main:
            s, b = c.rules.get(rule), c.rules.get(BASELINE)
            if s is None or b is None:
                continue
            used.append(c)
            fam = self.family(c.env)
            paper_pct = PAPER_PERCENT.get(fam, {}).get(rule, (None,))[0]
            iv: tuple[float | None, float | None] = (None, None)
            point = None
            if _enough(s, b) and not stats.rliable_error():
                r = stats.improvement_interval(s.r_bar[:, None], b.r_bar[:, None], self.reps, self._seed())
                point, iv = r.point, (r.lo, r.hi)
            d = None if paper_pct is None else (0 if abs(paper_pct - 100) <= EQUIVALENCE_MARGIN else (1 if paper_pct > 100 else -1))
            txt = "no figure" if paper_pct is None else f"direction of R̄ {paper_pct:.2f} %"
            if d is None:
                continue
            self._row(f"{c.env}: P(L-Weighted > Baseline-sum) on R̄", None, txt, point, iv, 0.5, d, unit="P")
        if len(used) > 1 and not stats.rliable_error() and all(_enough(c.rules[rule], c.rules[BASELINE]) for c in used):
            n = min(c.rules[rule].n for c in used)
            nb = min(c.rules[BASELINE].n for c in used)
            x = np.stack([c.rules[rule].r_bar[:n] for c in used], axis=1)
            y = np.stack([c.rules[BASELINE].r_bar[:nb] for c in used], axis=1)
            r = stats.improvement_interval(x, y, self.reps, self._seed())
            self._row("all environments: P(L-Weighted > Baseline-sum) on R̄", None,
                      f"direction of the mean R̄ {PAPER_AVERAGES[rule][0]:.2f} %", r.point, (r.lo, r.hi), 0.5, 1,
                      unit="P", note=f"{len(used)} envs, first {n} seeds each")

    def softmax_rows(self) -> None:
        """The paper: the softmax weights (h = number of agents, weights / 2) "performed worse in most
        environments" than the weights summing to 2: mean R̄ of the variant minus the rule's."""
        for c in [*self.main, *self.other]:
            for v in [r for r in c.rules if is_variant(r)]:
                base = v.removesuffix("-normalized")
                s, b = c.rules.get(v), c.rules.get(base)
                if s is None or b is None:
                    continue
                for score, name in SCORES:
                    x, y = getattr(s, score), getattr(b, score)
                    iv = _interval(diff_samples(x, y, self.reps, self._seed())) if _enough(s, b) else (None, None)
                    self._row(f"{c.env} ({c.net}): {rule_label(v)} - {rule_label(base)}, {name}", None,
                              "worse (no figure)", float(x.mean() - y.mean()), iv, 0.0, -1, unit="",
                              note="reward units")

    def network_rows(self) -> None:
        """Figures LunarMid / LunarLarge: L-Weighted above Baseline-sum, R-Weighted "very similar",
        as % of Baseline-sum and as differences in reward units (the % is undefined when
        Baseline-sum's mean is near zero or negative, as for the large network here)."""
        for c in self.other:
            have = self._have(c)
            if BASELINE not in have:
                continue
            for rule, d, txt in (("l-weighted", 1, "above 100 % (no figure)"), ("r-weighted", 0, "about 100 % (no figure)")):
                if rule not in have:
                    continue
                for score, name in SCORES:
                    point = percents(have, score).percent.get(rule)
                    iv: tuple[float | None, float | None] = (None, None)
                    if _enough(have[rule], have[BASELINE]):
                        smp = stats.bootstrap_percent_samples({r: getattr(s, score) for r, s in have.items()},
                                                              BASELINE, self.reps, self._seed())
                        iv = _interval(smp[rule])
                    self._row(f"{c.env} ({c.net} network): {rule_label(rule)} {name} % of Baseline-sum", None, txt,
                              point, iv, 100.0, d)
                    self._difference_row(f"{c.env} ({c.net} network)", c, rule, score, name, d, "no figure")

    def steps_rows(self) -> None:
        """Table converge: 100 x Baseline-sum's steps to the threshold / the rule's."""
        for c in self.main:
            fam = self.family(c.env)
            b = c.rules.get(BASELINE)
            if c.threshold is None or b is None or b.steps is None:
                continue
            for rule, paper in PAPER_STEPS_PERCENT.get(fam, {}).items():
                s = c.rules.get(rule)
                if s is None or s.steps is None:
                    continue
                point, _ = stats.steps_percent(b.steps, s.steps)
                iv: tuple[float | None, float | None] = (None, None)
                if _enough(s, b):
                    iv = _interval(steps_percent_samples(s, b, c.threshold, self.reps, self._seed()))
                note = f"threshold {c.threshold:g} reached by {s.steps.reached}/{s.steps.runs} runs, Baseline-sum {b.steps.reached}/{b.steps.runs}"
                if b.steps.steps is None and s.steps.steps is not None:
                    note += "; a lower bound: Baseline-sum's median run did not reach it (its length stands in)"
                self._row(f"{c.env}: {rule_label(rule)} speed to threshold, % of Baseline-sum", paper,
                          f"{paper:.2f} %", point, iv, 100.0, note=note)

    def spread_rows(self) -> None:
        """Table variance: each rule's across-seed spread in % of Baseline-sum's (paper: Baseline-sum lowest)."""
        for c in self.main:
            fam = self.family(c.env)
            figs = PAPER_VARIANCE.get(fam, {})
            b = c.rules.get(BASELINE)
            if b is None or "sum" not in figs:
                continue
            for rule, v in figs.items():
                s = c.rules.get(rule)
                if rule == BASELINE or s is None:
                    continue
                paper = 100.0 * v / figs["sum"]
                point = None
                if s.seed_std is not None and b.seed_std:
                    point = 100.0 * s.seed_std / b.seed_std
                iv = _interval(spread_ratio_samples(s, b, self.reps, self._seed())) if _enough(s, b) else (None, None)
                self._row(f"{c.env}: {rule_label(rule)} spread across seeds, % of Baseline-sum's", paper,
                          f"{paper:.1f} % ({v:g} / {figs['sum']:g})", point, iv, 100.0)

    def build(self) -> list[ClaimRow]:
        self.rows = []
        self.percent_rows()
        self.average_rows()
        self.improvement_rows()
        self.network_rows()
        self.softmax_rows()
        self.steps_rows()
        self.spread_rows()
        return self.rows


def section(rows: Sequence[ClaimRow]) -> list[str]:
    out = ["## The paper's claims", "", RULE_TEXT, ""]
    if not rows:
        return out + ["No claim of the paper can be checked with the finished runs of this experiment.", ""]
    counts = {k: sum(r.verdict.label == k for r in rows) for k in (SUPPORTED, CONTRADICTED, UNDECIDED)}
    out += [f"{len(rows)} claims: {counts[SUPPORTED]} supported, {counts[CONTRADICTED]} contradicted, "
            f"{counts[UNDECIDED]} undecided at this power.", ""]
    header = ["claim", "paper", "ours [95 % CI]", "half-width (smallest detectable difference)", "verdict"]
    out += [md_table(header, [r.cells() for r in rows]), ""]
    return out
