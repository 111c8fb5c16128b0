"""The paper's aggregation rules (Methods), each next to its formula.

Every rule here gives worker i a weight that is affine in one score of its
push, w_i = alpha * a_i + beta, where alpha and beta may depend on all the
round's scores. That is what lets the server fold each push into running sums
as it arrives (S0 = sum g_i, S1 = sum a_i g_i) and still apply
sum_i w_i g_i = alpha * S1 + beta * S0 at the barrier: memory stays at a few
copies of the model, whatever the number of workers.

A new rule is one small class: say what its score is and how the round's
scores give (alpha, beta). Register it with @register("name"). Nothing in the
barrier or the servicer changes.

Notation: k = pushes in the round, h = the paper's hyperparameter (the number of
agents by default, `--h`), r_i reward (mean episodic return of the rollout),
l_i loss, n_i samples, g_i the pushed gradient (or parameters for FedAvg).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Callable, ClassVar, Sequence

import numpy as np


@dataclass(frozen=True)
class Update:
    """What a rule may know about one push besides its tensors."""

    reward: float
    loss: float
    num_samples: int


class Rule(ABC):
    """An aggregation rule: sum_i w_i g_i with w_i = alpha * score(u_i) + beta."""

    name: ClassVar[str] = ""
    #: Whether the weights depend on the pushes' scores (False: S1 is never needed).
    scored: ClassVar[bool] = True
    #: What the workers push: "gradient" (an optimizer step follows) or
    #: "parameters" (the merged tensors become the new weights).
    update_kind: ClassVar[str] = "gradient"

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


RULES: dict[str, Callable[[], Rule]] = {}


def register(name: str) -> Callable[[type[Rule]], type[Rule]]:
    def deco(cls: type[Rule]) -> type[Rule]:
        cls.name = name
        RULES[name] = cls
        return cls

    return deco


def make_rule(name: str) -> Rule:
    try:
        return RULES[name]()
    except KeyError:
        raise ValueError(f"unknown aggregator {name!r}; choose one of {', '.join(sorted(RULES))}") from None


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
