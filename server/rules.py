"""The paper's aggregation rules (Methods), each next to its formula.

Every rule here gives worker i a weight that is affine in one score of its
push, w_i = alpha * a_i + beta, where alpha and beta may depend on all the
round's scores. That is what lets the server fold each push into running sums
as it arrives (S0 = sum g_i, S1 = sum a_i g_i) and still apply
sum_i w_i g_i = alpha * S1 + beta * S0 at the barrier: memory stays at a few
copies of the model, whatever the number of workers.

A new rule is one small class: say what its score is and how the round's
scores give (alpha, beta). Register it with @register("name"). Nothing in the
barrier or the servicer changes. A rule with options declares them (`options`,
RuleOption): the server's flags, its Settings and the docs' flag table come from
that declaration.

The robust rules at the end of this file (coordinate-wise median, trimmed mean,
Krum and multi-Krum) are not affine in one score: they need all k updates of a
round at once. They set ``buffered = True`` and the server holds the round's
updates in a ``buffer.RoundBuffer`` (O(k * model) memory, bounded by
``--max-buffer-bytes``) instead of the running sums; ``merge`` says how the
buffered updates give the aggregate, the buffer does the blocked arithmetic.

Notation: k = pushes in the round, h = the paper's hyperparameter (the number of
agents by default, `--h`), r_i reward (mean episodic return of the rollout),
l_i loss, n_i samples, g_i the pushed gradient (or parameters for FedAvg).
"""

from __future__ import annotations

import argparse
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable, ClassVar, Mapping, Sequence

import numpy as np

if TYPE_CHECKING:  # pragma: no cover
    from rlps.server.buffer import RoundBuffer


@dataclass(frozen=True)
class Update:
    """What a rule may know about one push besides its tensors."""

    reward: float
    loss: float
    num_samples: int


@dataclass(frozen=True)
class RuleOption:
    """One option of a rule: the keyword of its constructor (and the flag --name-with-dashes),
    its default, what it means, and which values it takes."""

    name: str
    default: float | int
    help: str
    metavar: str
    valid: Callable[[Any], bool]
    #: What `valid` asks, for the messages ("in [0, 0.5)").
    requirement: str

    @property
    def flag(self) -> str:
        return "--" + self.name.replace("_", "-")

    def check(self, value: Any) -> None:
        if not self.valid(value):
            raise ValueError(f"{self.flag} must be {self.requirement}, got {value}")

    def parse(self, text: str) -> float | int:
        """The flag's argparse type: a number of the default's type, checked."""
        try:
            value = type(self.default)(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
        if not self.valid(value):
            raise argparse.ArgumentTypeError(f"must be {self.requirement}, got {value}")
        return value


class Rule(ABC):
    """An aggregation rule: sum_i w_i g_i with w_i = alpha * score(u_i) + beta."""

    name: ClassVar[str] = ""
    #: Whether the weights depend on the pushes' scores (False: S1 is never needed).
    scored: ClassVar[bool] = True
    #: What the workers push: "gradient" (an optimizer step follows) or
    #: "parameters" (the merged tensors become the new weights).
    update_kind: ClassVar[str] = "gradient"
    #: Not affine in one score: the round's updates are held whole (buffer.RoundBuffer).
    buffered: ClassVar[bool] = False
    #: The options the rule takes from the server's settings (make_rule passes only these).
    options: ClassVar[tuple[RuleOption, ...]] = ()

    def check_run(self, barrier_size: int) -> None:
        """Refuse (ValueError) a run this rule cannot serve, e.g. too few workers for its options."""

    def score(self, u: Update) -> float:
        """The per-push scalar a_i the weights are affine in (0 for uniform rules)."""
        return 0.0

    @abstractmethod
    def coefficients(self, scores: Sequence[float], h: float) -> tuple[float, float]:
        """(alpha, beta) such that w_i = alpha * scores[i] + beta."""

    def weights(self, scores: Sequence[float], h: float) -> np.ndarray:
        """The weight of every push, for metrics, the round log and tests."""
        alpha, beta = self.coefficients(scores, h)
        return alpha * np.asarray(scores, dtype=np.float64) + beta


RULES: dict[str, type[Rule]] = {}


def register(name: str) -> Callable[[type[Rule]], type[Rule]]:
    def deco(cls: type[Rule]) -> type[Rule]:
        cls.name = name
        RULES[name] = cls
        return cls

    return deco


def rule_options() -> dict[str, RuleOption]:
    """Every option any rule declares, by name (a name two rules share is declared once)."""
    out: dict[str, RuleOption] = {}
    for cls in RULES.values():
        for o in cls.options:
            out.setdefault(o.name, o)
    return out


def make_rule(name: str, **options: Any) -> Rule:
    """The rule called `name`, given the options it takes (the others are ignored, so the
    server can pass all of its rule settings)."""
    try:
        cls = RULES[name]
    except KeyError:
        raise ValueError(f"unknown aggregator {name!r}; choose one of {', '.join(sorted(RULES))}") from None
    mine = {o.name for o in cls.options}
    return cls(**{k: v for k, v in options.items() if k in mine})


def _shares(scores: Sequence[float]) -> tuple[float, float]:
    """(alpha, beta) of a_i / sum(a), with equal shares 1/k when sum(a) == 0.

    A total too small for its reciprocal to be finite (subnormal) counts as zero.
    The equal-share fallback is the limit every weighted rule tends to when the
    scores become equal, so a round of identical rewards (or all-zero losses)
    behaves like Baseline-avg plus the 1/h floor instead of dividing by zero.
    """
    total = float(np.sum(scores, dtype=np.float64))
    with np.errstate(divide="ignore", over="ignore"):
        alpha = np.float64(1.0) / total if total else np.inf
    if not np.isfinite(alpha):  # zero (or subnormal) total: no information in the scores
        return 0.0, 1.0 / len(scores)
    return float(alpha), 0.0


@register("sum")
class BaselineSum(Rule):
    """Baseline-sum: g = sum_i g_i, i.e. w_i = 1."""

    scored = False

    def coefficients(self, scores, h):
        return 0.0, 1.0


@register("avg")
class BaselineAvg(Rule):
    """Baseline-avg: g = (1/k) sum_i g_i, i.e. w_i = 1/k."""

    scored = False

    def coefficients(self, scores, h):
        return 0.0, 1.0 / len(scores)


@register("r-weighted")
class RWeighted(Rule):
    """R-Weighted (Algorithm rweighted): r'_i = r_i - min_j r_j, w_i = r'_i / sum_j r'_j + 1/h.

    Offsetting by the minimum makes negative returns usable; the worst worker of
    the round keeps only the 1/h floor. All rewards equal: r'_i / sum r' := 1/k.
    """

    def score(self, u):
        return u.reward

    def coefficients(self, scores, h):
        r_min = float(np.min(scores))
        alpha, beta = _shares([s - r_min for s in scores])
        # w_i = alpha * (r_i - r_min) + beta + 1/h
        return alpha, beta - alpha * r_min + 1.0 / h


@register("l-weighted")
class LWeighted(Rule):
    """L-Weighted (Algorithm lweighted, Methodology): w_i = |l_i| / sum_j |l_j| + 1/h.

    Zero total loss: |l_i| / sum |l| := 1/k.
    """

    def score(self, u):
        return abs(u.loss)

    def coefficients(self, scores, h):
        alpha, beta = _shares(scores)
        return alpha, beta + 1.0 / h


class _Normalized(Rule):
    """The paper's "softmax" variant: the weighted rule's w_i divided by 2.

    With h = k the weights of R- and L-Weighted sum to 2 (1 from the shares, k/h
    from the floor), so halving them makes them sum to 1.
    """

    base: ClassVar[type[Rule]]

    def score(self, u):
        return self.base().score(u)

    def coefficients(self, scores, h):
        alpha, beta = self.base().coefficients(scores, h)
        return alpha / 2.0, beta / 2.0


@register("r-weighted-normalized")
class RWeightedNormalized(_Normalized):
    base = RWeighted


@register("l-weighted-normalized")
class LWeightedNormalized(_Normalized):
    base = LWeighted


@register("fedavg")
class FedAvg(Rule):
    """FedAvg (eq. fedData): the new weights are sum_i (n_i / sum_j n_j) * theta_i.

    Workers push locally trained parameters; no optimizer step follows. Zero
    samples in total: equal shares.
    """

    update_kind = "parameters"

    def score(self, u):
        return float(u.num_samples)

    def coefficients(self, scores, h):
        return _shares(scores)


# --------------------------------------------------------------------------- robust rules
# Defences against workers that lie (finite but huge, or sign-flipped, gradients). Each
# needs the round's k updates g_1..g_k at once, held by buffer.RoundBuffer in worker-index
# order, and gives the aggregate g together with, per push, an effective weight (its
# share of g averaged over coordinates; the weights sum to 1) and the fraction of
# coordinates in which the rule left it out ("discarded", for the round log).


class Robust(Rule):
    """A rule that is not affine in a score: merge() reads every buffered update."""

    scored = False
    buffered = True

    def coefficients(self, scores, h):
        # Nominal only (the buffered merge does not use them): as if the k pushes were averaged.
        return 0.0, 1.0 / len(scores)

    @abstractmethod
    def merge(self, buffer: "RoundBuffer", rows: Sequence[int], out: Mapping[str, np.ndarray]
              ) -> tuple[np.ndarray, np.ndarray]:
        """Write the aggregate of the buffered updates `rows` (in worker-index order) into
        `out`; return (effective weight, discarded fraction) per push."""


class _TrimmedBase(Robust):
    """Coordinate-wise: per coordinate, sort the k values, drop the t smallest and the
    t largest, average the k - 2t left. Ties are ordered by worker index."""

    def trimmed(self, k: int) -> int:
        raise NotImplementedError

    def merge(self, buffer, rows, out):
        k = len(rows)
        t = self.trimmed(k)
        kept = buffer.trimmed_mean_into(rows, t, out)  # per push: coordinates it was averaged in
        n = max(buffer.numel, 1)
        return kept / (n * (k - 2 * t)), 1.0 - kept / n


@register("median")
class Median(_TrimmedBase):
    """Coordinate-wise median: g[j] = median_i g_i[j] (the mean of the two middle values
    for even k). The trimmed mean with t = floor((k - 1) / 2)."""

    def trimmed(self, k):
        return (k - 1) // 2


@register("trimmed-mean")
class TrimmedMean(_TrimmedBase):
    """Coordinate-wise trimmed mean (Yin et al. 2018): per coordinate drop the t = floor(beta k)
    largest and the t smallest values and average the k - 2t others, beta = --trim-fraction
    in [0, 0.5). At least one value is kept: t <= floor((k - 1) / 2) (then: the median)."""

    options = (RuleOption("trim_fraction", 0.1, "trimmed-mean: per coordinate, drop this fraction beta of the "
                          "largest and of the smallest values (floor(beta k) each, at most (k-1)/2)", "BETA",
                          lambda v: 0.0 <= v < 0.5, "in [0, 0.5)"),)

    def __init__(self, trim_fraction: float = 0.1):
        self.options[0].check(trim_fraction)
        self.trim_fraction = float(trim_fraction)

    def trimmed(self, k):
        return min(int(np.floor(self.trim_fraction * k)), (k - 1) // 2)


def krum_scores(d2: np.ndarray, f: int) -> np.ndarray:
    """Blanchard et al. 2017: score(i) = sum of ||g_i - g_j||^2 over the n - f - 2 updates j != i
    closest to g_i (n = k pushes), here at least 1 (and at most k - 1) neighbours.

    `d2` is the k x k matrix of squared distances."""
    k = d2.shape[0]
    if k == 1:
        return np.zeros(1)
    q = min(max(k - f - 2, 1), k - 1)
    others = np.sort(d2[~np.eye(k, dtype=bool)].reshape(k, k - 1), axis=1)
    return others[:, :q].sum(axis=1)


@register("krum")
class Krum(Robust):
    """Krum (Blanchard et al. 2017): g = g_i* with i* = argmin_i score(i) (krum_scores), for at
    most f = --krum-f liars among n > 2f + 2 workers. Multi-Krum (m = --krum-m > 1): the
    average of the m updates with the lowest scores. Ties go to the lower worker index."""

    options = (RuleOption("krum_f", 1, "krum: number of lying workers tolerated, f (needs --workers >= 2f + 3)",
                          "F", lambda v: v >= 0, "0 or more"),
               RuleOption("krum_m", 1, "krum: average the m best-scored updates (multi-Krum; 1: plain Krum)", "M",
                          lambda v: v >= 1, "at least 1"))

    def __init__(self, krum_f: int = 1, krum_m: int = 1):
        for option, value in zip(self.options, (krum_f, krum_m)):
            option.check(value)
        self.f, self.m = int(krum_f), int(krum_m)

    def check_run(self, barrier_size: int) -> None:
        if barrier_size < 2 * self.f + 3:
            raise ValueError(
                f"krum with --krum-f {self.f} needs --workers >= {2 * self.f + 3} (n > 2f + 2, Blanchard et al. "
                f"2017); got --workers {barrier_size}: add workers or lower --krum-f")
        if self.m > barrier_size - self.f:
            raise ValueError(f"--krum-m {self.m} would average liars in: at most --workers - --krum-f "
                             f"= {barrier_size - self.f}")

    def select(self, d2: np.ndarray) -> np.ndarray:
        """Positions (into the round's pushes) of the m best-scored updates, best first."""
        scores = krum_scores(d2, self.f)
        return np.argsort(scores, kind="stable")[:min(self.m, len(scores))]

    def merge(self, buffer, rows, out):
        k = len(rows)
        chosen = self.select(buffer.sq_distances(rows))
        buffer.mean_into([rows[i] for i in sorted(chosen)], out)
        weights, discarded = np.zeros(k), np.ones(k)
        weights[chosen], discarded[chosen] = 1.0 / len(chosen), 0.0
        return weights, discarded
