"""Running sums of one round, so the server never holds k updates at once.

With S0 = sum_i g_i and S1 = sum_i (a_i - a_ref) g_i, a rule with weights
w_i = alpha * a_i + beta gives

    sum_i w_i g_i = alpha * S1 + (beta + alpha * a_ref) * S0.

a_ref is the first score of the round: subtracting it keeps S1 small when the
scores are large and close together (HumanoidStandup returns ~1e5), which would
otherwise cancel catastrophically in alpha * S1 - alpha * r_min * S0. The scored
rules sum in float64 whatever the tensors' dtype. The unscored ones (sum, avg: every
weight is the same) add float32 parameters in float32 (`exact=False`, the server's
`--sum-dtype auto`), as an all-reduce does: a fold then moves 12 bytes per element
instead of 20 (bench/bench_server.py measures the fold), and the sum is still bit-for-bit
the same for the same pushes in the same order. `--sum-dtype float64` keeps float64.

STATISTIC tensors are summed without weights: their increments add up.

The hot loops touch each byte once and allocate nothing per push: NumPy's
ufuncs with ``out=`` cast float32 into the float64 sums in small internal
buffers, products go through one reused block, and tensors of millions of
elements are cut into ranges that run on every core at once (NumPy releases
the GIL). Every element is added in the same order whatever the split, so the
sums are bit-for-bit those of one plain loop.
"""

from __future__ import annotations

import math
from typing import Mapping, Sequence

import numpy as np

from rlps.parallel import parallel
from rlps.server.numeric import Run, chunked, norm_of, plan, sum_sq
from rlps.tuning import BLOCK
from rlps.v1 import parameter_server_pb2 as pb
from rlps.wire import Spec


class RoundSums:
    def __init__(self, specs: Sequence[Spec], weighted: bool, exact: bool = True):
        """`weighted`: the rule's weights depend on the scores (S1 is kept). `exact`: every
        sum in float64; otherwise (unweighted rules only) float32, float16 and bfloat16
        PARAMETER tensors are summed in float32 (statistics and float64 tensors stay float64)."""
        self.specs = list(specs)
        self.weighted = weighted
        narrow = self._narrow = not (exact or weighted)
        self.offsets: dict[str, int] = {}  # in the layout's element order (runs are contiguous here)
        # Each tensor's sums live in one of two lanes, float64 (0) or float32 (1), at its own
        # offset there; a run (one dtype and role) never crosses lanes.
        self._local: dict[tuple[int, int], int] = {}
        sizes, total = [0, 0], 0
        for sp in self.specs:
            lane = int(narrow and sp.role == pb.PARAMETER and sp.dtype != pb.FLOAT64)
            self.offsets[sp.name] = total
            self._local[(total, lane)] = sizes[lane]
            sizes[lane] += sp.numel
            total += sp.numel
        # Filled now, not np.zeros: zeros are mapped lazily and the first fold would pay a
        # page fault per 4 KiB inside a round.
        self.s0 = np.full(sizes[0], 0.0)
        self.s0_narrow = np.full(sizes[1], 0.0, np.float32)
        # S1 over the whole layout (its STATISTIC part stays unused): one flat array like S0
        # (weighted rules are exact: everything is in lane 0).
        self.s1 = np.full(total, 0.0) if weighted else None
        self.a_ref: float | None = None
        self.count = 0

    def _lane(self, parameter: bool, dtype: int) -> int:
        return int(self._narrow and parameter and dtype != pb.FLOAT64)  # as assigned in __init__

    def _s0(self, off: int, n: int, parameter: bool, dtype: int) -> np.ndarray:
        """The S0 elements of the n layout elements from `off` (one run or tensor)."""
        lane = self._lane(parameter, dtype)
        lo = self._local[(off, lane)]
        return (self.s0_narrow if lane else self.s0)[lo:lo + n]

    def reset(self) -> None:
        self.a_ref = None
        self.count = 0  # the next fold overwrites instead of adding: no fill pass needed

    def plan(self, specs: Sequence[Spec]) -> list[Run]:
        """How a push with these specs (in its order) maps onto the sums."""
        return plan(specs, self.offsets)

    def fold_payload(self, payload, runs: Sequence[Run], score: float, scale: float | None = None,
                     measure: bool = True) -> float | None:
        """Add one validated push, given as its payload bytes and plan. Returns the L2 norm of
        its PARAMETER values, measured while folding (None with measure=False). With `scale`
        (clipping: the caller has measured the norm already) the PARAMETER values are
        multiplied by it, and nothing is measured."""
        metas = [(r.elem_offset, r.parameter, r.dtype) for r in runs]
        return self._fold(metas, [[r.values(payload) for r in runs]], [score], [scale], measure)[0]

    def fold_many(self, payloads: Sequence[object], runs: Sequence[Run], scores: Sequence[float]) -> None:
        """Add several validated pushes with one plan, in order, as fold_payload(measure=False)
        one by one would, bit for bit: block by block, every push's values in turn, so a block
        of the sums stays in the cache for all of them instead of streaming through memory
        once per push (the pushes of a round that are in when one gets its turn)."""
        metas = [(r.elem_offset, r.parameter, r.dtype) for r in runs]
        self._fold(metas, [[r.values(p) for r in runs] for p in payloads], list(scores), [None] * len(payloads),
                   False)

    def fold(self, values: Mapping[str, np.ndarray], score: float, scale: float | None = None,
             measure: bool = True) -> float | None:
        """Add one validated update given tensor by tensor (float arrays; bfloat16 as float32)."""
        metas = [(self.offsets[sp.name], sp.role == pb.PARAMETER, sp.dtype) for sp in self.specs]
        arrays = [np.asarray(values[sp.name]).reshape(-1) for sp in self.specs]
        return self._fold(metas, [arrays], [score], [scale], measure)[0]

    def _fold(self, metas: Sequence[tuple[int, bool, int]], pushes: Sequence[Sequence[np.ndarray]],
              scores: Sequence[float], scales: Sequence[float | None], measure_norm: bool) -> list[float | None]:
        """Fold pushes (each one array per part of `metas`: layout offset, role, dtype) in order,
        part by part and chunk by chunk; in a chunk each push adds in turn, exactly the
        operations of folding it alone. Returns each push's norm (None when not measured)."""
        first = self.count == 0
        if first:
            self.a_ref = scores[0]
        ref = self.a_ref
        assert ref is not None  # set by the round's first push
        deltas = [sc - ref for sc in scores]
        squares: list[list[float]] = [[] for _ in pushes]
        for j, (off, parameter, dtype) in enumerate(metas):
            vs = [p[j] for p in pushes]
            s0 = self._s0(off, vs[0].size, parameter, dtype)
            s1 = self.s1[off:off + vs[0].size] if self.s1 is not None and parameter else None
            measure = [parameter and sc is None and measure_norm for sc in scales]
            scaled = [sc if parameter else None for sc in scales]

            def fold_chunk(lo: int, hi: int, tmp: np.ndarray, vs=vs, s0=s0, s1=s1, measure=measure,
                           scaled=scaled) -> list[float]:
                t, d0 = tmp[:hi - lo], s0[lo:hi]
                d1 = s1[lo:hi] if s1 is not None else None
                out = []
                for i, v in enumerate(vs):
                    c, delta, copy = v[lo:hi], deltas[i], first and i == 0
                    if scaled[i] is not None:  # clipped: g * scale in float64, then as below
                        np.multiply(c, scaled[i], out=t, dtype=np.float64)
                        c = t
                    if copy:
                        np.copyto(d0, c)
                        if d1 is not None:
                            d1.fill(0.0)
                    else:
                        np.add(d0, c, out=d0)
                        if d1 is not None and delta != 0.0:
                            if c is t:
                                np.multiply(t, delta, out=t)
                            else:  # float64 product: a Python float times float32 stays float32 (NEP 50)
                                np.multiply(c, delta, out=t, dtype=np.float64)
                            np.add(d1, t, out=d1)
                    out.append(sum_sq(v[lo:hi], t) if measure[i] else 0.0)
                return out

            for chunk in chunked(vs[0].size, fold_chunk):
                for i, sq in enumerate(chunk):
                    if measure[i]:
                        squares[i].append(sq)
        self.count += len(pushes)
        return [norm_of(squares[i], [a for a, m in zip(p, metas) if m[1]])
                if measure_norm and scales[i] is None else None for i, p in enumerate(pushes)]

    def merged_into(self, alpha: float, beta: float, out: Mapping[str, np.ndarray]) -> None:
        """Write sum_i w_i g_i of every PARAMETER tensor into `out` (in out's dtype)."""
        c0 = beta + alpha * (self.a_ref or 0.0)
        for s in self.specs:
            if s.role != pb.PARAMETER:
                continue
            off = self.offsets[s.name]
            s0, dst = self._s0(off, s.numel, True, s.dtype), out[s.name].reshape(-1)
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

    def merge_bound(self, alpha: float, beta: float, scores: Sequence[float], norms: Sequence[float]) -> float:
        """A bound on the magnitude of every value the round's sums and merge hold: S0, S1,
        alpha * S1, c0 * S0 and the merged update, from the pushes' scores and L2 norms (no
        element of a push exceeds its norm). Rounding adds at most a factor 1 + 2^-24 per
        addition, about 1.06 after a million pushes: a bound below half a dtype's largest
        value (Model.update_limit) proves the merge finite in it without reading it."""
        if not norms:
            return 0.0
        ref = self.a_ref if self.a_ref is not None else scores[0]
        c0 = beta + alpha * ref
        s0 = math.fsum(norms)
        s1 = math.fsum(abs(a - ref) * n for a, n in zip(scores, norms)) if self.s1 is not None else 0.0
        return max(s0, s1, abs(c0) * s0 + abs(alpha) * s1)

    def merged_views(self, alpha: float, beta: float, dtypes: Mapping[str, np.dtype]) -> dict[str, np.ndarray] | None:
        """sum_i w_i g_i as views of the sums, shaped like the tensors, when that is what
        merged_into would write into arrays of these dtypes: the coefficient of S0 is exactly 1
        and S1 plays no part (Baseline-sum), and every PARAMETER tensor is summed in `dtypes`.
        Saves the step a pass over the model; None when a merge must be computed."""
        if beta + alpha * (self.a_ref or 0.0) != 1.0 or (self.s1 is not None and alpha != 0.0):
            return None
        out = {}
        for s in self.specs:
            if s.role != pb.PARAMETER:
                continue
            view = self._s0(self.offsets[s.name], s.numel, True, s.dtype)
            if view.dtype != dtypes[s.name]:
                return None
            out[s.name] = view.reshape(s.shape)
        return out

    def merged(self, alpha: float, beta: float) -> dict[str, np.ndarray]:
        """sum_i w_i g_i for every PARAMETER tensor, as new float64 arrays (tests, tools)."""
        out = {s.name: np.empty(s.shape, np.float64) for s in self.specs if s.role == pb.PARAMETER}
        self.merged_into(alpha, beta, out)
        return out

    def statistics(self) -> dict[str, np.ndarray]:
        return {s.name: self._s0(self.offsets[s.name], s.numel, False, s.dtype).reshape(s.shape)
                for s in self.specs if s.role == pb.STATISTIC}
