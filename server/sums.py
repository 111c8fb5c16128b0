"""Running sums of one round, so the server never holds k updates at once.

With S0 = sum_i g_i and S1 = sum_i (a_i - a_ref) g_i, a rule with weights
w_i = alpha * a_i + beta gives

    sum_i w_i g_i = alpha * S1 + (beta + alpha * a_ref) * S0.

a_ref is the first score of the round: subtracting it keeps S1 small when the
scores are large and close together (HumanoidStandup returns ~1e5), which would
otherwise cancel catastrophically in alpha * S1 - alpha * r_min * S0. Sums are
float64 whatever the tensors' dtype.

STATISTIC tensors are summed without weights: their increments add up.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

from rlps.v1 import parameter_server_pb2 as pb
from rlps.wire import Spec


class RoundSums:
    def __init__(self, specs: Sequence[Spec], weighted: bool):
        self.specs = list(specs)
        self.weighted = weighted
        self.s0 = {s.name: np.zeros(s.shape, np.float64) for s in specs}
        self.s1 = {s.name: np.zeros(s.shape, np.float64) for s in specs
                   if weighted and s.role == pb.PARAMETER}
        self.a_ref: float | None = None
        self.count = 0

    def reset(self) -> None:
        for arr in (*self.s0.values(), *self.s1.values()):
            arr.fill(0.0)
        self.a_ref = None
        self.count = 0

    def fold(self, values: Mapping[str, np.ndarray], score: float) -> None:
        """Add one validated update (values as float64-castable arrays)."""
        if self.a_ref is None:
            self.a_ref = score
        delta = score - self.a_ref
        for s in self.specs:
            v = values[s.name]
            self.s0[s.name] += v
            if s.name in self.s1 and delta != 0.0:
                # float64 product: a Python float times a float32 array stays float32 (NEP 50)
                self.s1[s.name] += np.multiply(v, delta, dtype=np.float64)
        self.count += 1

    def merged(self, alpha: float, beta: float) -> dict[str, np.ndarray]:
        """sum_i w_i g_i for every PARAMETER tensor."""
        a_ref = self.a_ref or 0.0
        out = {}
        for s in self.specs:
            if s.role != pb.PARAMETER:
                continue
            m = (beta + alpha * a_ref) * self.s0[s.name]
            if s.name in self.s1 and alpha != 0.0:
                m += alpha * self.s1[s.name]
            out[s.name] = m
        return out

    def statistics(self) -> dict[str, np.ndarray]:
        return {s.name: self.s0[s.name] for s in self.specs if s.role == pb.STATISTIC}
