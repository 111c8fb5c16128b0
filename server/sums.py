"""Running sums of one round, so the server never holds k updates at once.

With S0 = sum_i g_i and S1 = sum_i (a_i - a_ref) g_i, a rule with weights
w_i = alpha * a_i + beta gives

    sum_i w_i g_i = alpha * S1 + (beta + alpha * a_ref) * S0.

a_ref is the first score of the round: subtracting it keeps S1 small when the
scores are large and close together (HumanoidStandup returns ~1e5), which would
otherwise cancel catastrophically in alpha * S1 - alpha * r_min * S0. Sums are
float64 whatever the tensors' dtype.

STATISTIC tensors are summed without weights: their increments add up.

The hot loops touch each byte once and allocate nothing per push: NumPy's
ufuncs with ``out=`` cast float32 into the float64 sums in small internal
buffers, products go through one reused block, and tensors of millions of
elements are cut into ranges that run on every core at once (NumPy releases
the GIL). Every element is added in the same order whatever the split, so the
sums are bit-for-bit those of one plain loop.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np
import torch

from rlps.parallel import parallel
from rlps.v1 import parameter_server_pb2 as pb
from rlps.wire import Spec

#: Elements per block of a blocked loop: a float64 block stays in the L2 cache.
BLOCK = 1 << 16


def as_numeric(array: np.ndarray, spec: Spec) -> np.ndarray:
    """A wire array as NumPy can compute with it: itself, or float32 values for bfloat16
    (stored as uint16 words; NumPy has no bfloat16)."""
    if spec.dtype == pb.BFLOAT16:
        return torch.from_numpy(array.view(np.int16)).view(torch.bfloat16).to(torch.float32).numpy()
    return array


def all_finite(a: np.ndarray) -> bool:
    """No NaN or inf in `a`, checked on its own dtype without a full-size temporary.

    A sum is finite only if every term is (inf and NaN propagate), so one
    reduction decides the common case; a non-finite sum (overflow of finite
    values, or a real inf/NaN) is settled block by block.
    """
    flat = a.reshape(-1)
    if flat.size == 0 or flat.dtype.kind != "f":
        return True
    acc = np.float32 if flat.dtype.itemsize < 4 else None  # float16 sums overflow at 65504

    def check(lo: int, hi: int) -> bool:
        part = flat[lo:hi]
        if np.isfinite(np.add.reduce(part, dtype=acc)):
            return True
        return all(np.isfinite(part[i:i + BLOCK]).all() for i in range(0, hi - lo, BLOCK))

    return all(parallel(flat.size, check))


@dataclass(frozen=True)
class Run:
    """Consecutive tensors of a push that also lie consecutively in the layout, with one dtype
    and role: folded and checked as one flat array (a network's 13 tensors are one run)."""

    byte_offset: int   # in the push's payload
    elem_offset: int   # in the flat sums (layout order)
    numel: int
    dtype: int
    parameter: bool

    def values(self, payload) -> np.ndarray:
        """This run's elements in the payload, as NumPy can compute with them (no copy, except
        bfloat16, which becomes float32)."""
        spec = Spec("", self.dtype, (self.numel,))
        arr = np.frombuffer(payload, spec.numpy_dtype, self.numel, self.byte_offset)
        return as_numeric(arr, spec)


def plan(specs: Sequence[Spec], offsets: Mapping[str, int] | None = None) -> list[Run]:
    """The runs of a payload with these specs (in its order). With the layout's element
    offsets, a run must also be consecutive there (for folding); without, consecutive tensors
    of one dtype form a run (for checking)."""
    runs: list[Run] = []
    pos = elem = 0
    for sp in specs:
        elem, param = (offsets[sp.name] if offsets is not None else elem), sp.role == pb.PARAMETER
        last = runs[-1] if runs else None
        if last and last.dtype == sp.dtype and (offsets is None or (
                last.parameter == param and last.elem_offset + last.numel == elem)):
            runs[-1] = Run(last.byte_offset, last.elem_offset, last.numel + sp.numel, sp.dtype, last.parameter)
        else:
            runs.append(Run(pos, elem, sp.numel, sp.dtype, param))
        pos += sp.nbytes
        if offsets is None:
            elem += sp.numel
    return runs


class RoundSums:
    def __init__(self, specs: Sequence[Spec], weighted: bool):
        self.specs = list(specs)
        self.weighted = weighted
        self.offsets: dict[str, int] = {}
        total = 0
        for sp in self.specs:
            self.offsets[sp.name] = total
            total += sp.numel
        # Filled now, not np.zeros: zeros are mapped lazily and the first fold would pay a
        # page fault per 4 KiB (0.1-0.3 s for a 40 MB model, measured) inside a round.
        self.s0 = np.full(total, 0.0)
        # S1 over the whole layout (its STATISTIC part stays unused): one flat array like S0.
        self.s1 = np.full(total, 0.0) if weighted else None
        self.a_ref: float | None = None
        self.count = 0

    def reset(self) -> None:
        self.a_ref = None
        self.count = 0  # the next fold overwrites instead of adding: no fill pass needed

    def plan(self, specs: Sequence[Spec]) -> list[Run]:
        """How a push with these specs (in its order) maps onto the sums."""
        return plan(specs, self.offsets)

    def fold_payload(self, payload, runs: Sequence[Run], score: float) -> None:
        """Add one validated push, given as its payload bytes and plan."""
        self._fold([(r.values(payload), r.elem_offset, r.parameter) for r in runs], score)

    def fold(self, values: Mapping[str, np.ndarray], score: float) -> None:
        """Add one validated update given tensor by tensor (float arrays; bfloat16 as float32)."""
        self._fold([(np.asarray(values[sp.name]).reshape(-1), self.offsets[sp.name], sp.role == pb.PARAMETER)
                    for sp in self.specs], score)

    def _fold(self, parts: Sequence[tuple[np.ndarray, int, bool]], score: float) -> None:
        first = self.count == 0
        if first:
            self.a_ref = score
        delta = score - self.a_ref
        for v, off, parameter in parts:
            s0 = self.s0[off:off + v.size]
            s1 = self.s1[off:off + v.size] if self.s1 is not None and parameter else None

            def fold_range(lo: int, hi: int, v=v, s0=s0, s1=s1) -> None:
                if first:
                    np.copyto(s0[lo:hi], v[lo:hi])
                    if s1 is not None:
                        s1[lo:hi].fill(0.0)
                    return
                np.add(s0[lo:hi], v[lo:hi], out=s0[lo:hi])
                if s1 is not None and delta != 0.0:
                    tmp = np.empty(min(BLOCK, hi - lo), np.float64)
                    for i in range(lo, hi, BLOCK):
                        j = min(hi, i + BLOCK)
                        t = tmp[:j - i]
                        # float64 product: a Python float times a float32 array stays float32 (NEP 50)
                        np.multiply(v[i:j], delta, out=t, dtype=np.float64)
                        np.add(s1[i:j], t, out=s1[i:j])

            parallel(v.size, fold_range)
        self.count += 1

    def merged_into(self, alpha: float, beta: float, out: Mapping[str, np.ndarray]) -> None:
        """Write sum_i w_i g_i of every PARAMETER tensor into `out` (in out's dtype)."""
        c0 = beta + alpha * (self.a_ref or 0.0)
        for s in self.specs:
            if s.role != pb.PARAMETER:
                continue
            off = self.offsets[s.name]
            s0, dst = self.s0[off:off + s.numel], out[s.name].reshape(-1)
            s1 = self.s1[off:off + s.numel] if self.s1 is not None and alpha != 0.0 else None

            @np.errstate(over="ignore")  # overflow to inf in a narrow dtype: Model.step refuses it
            def merge_range(lo: int, hi: int, s0=s0, s1=s1, dst=dst) -> None:
                if s1 is None:
                    np.multiply(s0[lo:hi], c0, out=dst[lo:hi], casting="same_kind")
                    return
                tmp, tmp1 = np.empty(min(BLOCK, hi - lo)), np.empty(min(BLOCK, hi - lo))
                for i in range(lo, hi, BLOCK):
                    j = min(hi, i + BLOCK)
                    t, t1 = tmp[:j - i], tmp1[:j - i]
                    np.multiply(s0[i:j], c0, out=t)
                    np.multiply(s1[i:j], alpha, out=t1)
                    np.add(t, t1, out=t)
                    np.copyto(dst[i:j], t, casting="same_kind")

            parallel(s0.size, merge_range)

    def merged(self, alpha: float, beta: float) -> dict[str, np.ndarray]:
        """sum_i w_i g_i for every PARAMETER tensor, as new float64 arrays (tests, tools)."""
        out = {s.name: np.empty(s.shape, np.float64) for s in self.specs if s.role == pb.PARAMETER}
        self.merged_into(alpha, beta, out)
        return out

    def statistics(self) -> dict[str, np.ndarray]:
        return {s.name: self.s0[self.offsets[s.name]:self.offsets[s.name] + s.numel].reshape(s.shape)
                for s in self.specs if s.role == pb.STATISTIC}
