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

import functools
import math
from dataclasses import dataclass
from typing import Callable, Mapping, Sequence, TypeVar

import numpy as np

from rlps.parallel import PARALLEL_MIN, parallel
from rlps.tuning import BLOCK
from rlps.v1 import parameter_server_pb2 as pb
from rlps.wire import Spec

T = TypeVar("T")


def as_numeric(array: np.ndarray, spec: Spec) -> np.ndarray:
    """A wire array as NumPy can compute with it: itself, or float32 values for bfloat16
    (stored as uint16 words; NumPy has no bfloat16). A bfloat16 is the upper half of a
    float32, so the widening is exact; read-only payloads need no copy first."""
    if spec.dtype == pb.BFLOAT16:
        return (array.view(np.uint16).astype(np.uint32) << 16).view(np.float32)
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
    # float32/64 below the size split across cores: the sum of squares (vecdot, faster than a
    # pairwise sum on data not in the cache; squares overflow sooner, which only sends more
    # arrays to the blocks). Larger arrays: the plain sum on every core, faster there.
    squares = acc is None and flat.size < PARALLEL_MIN
    if squares:  # one range: no split to arrange
        return _finite_range(flat, acc, squares, 0, flat.size)
    return all(parallel(flat.size, functools.partial(_finite_range, flat, acc, squares)))


@np.errstate(over="ignore", invalid="ignore")
def _finite_range(flat: np.ndarray, acc, squares: bool, lo: int, hi: int) -> bool:
    part = flat[lo:hi]
    total = np.vecdot(part, part) if squares else np.add.reduce(part, dtype=acc)
    if np.isfinite(total):
        return True
    return all(np.isfinite(part[i:i + BLOCK]).all() for i in range(0, hi - lo, BLOCK))


def chunked(n: int, fn: Callable[[int, int, np.ndarray], T]) -> list[T]:
    """fn(lo, hi, tmp) over [0, n) in chunks of BLOCK elements aligned to multiples of BLOCK,
    spread over the cores; the results in chunk order. `tmp` is a float64 scratch block of
    the calling thread.

    Each chunk is computed whole by one call whatever the split across cores (a chunk
    belongs to the range its first element falls in), so a reduction per chunk (a sum of
    squares, a distance) combined in chunk order does not depend on the number of cores:
    norms, clipping and Krum stay bit-for-bit reproducible like the sums."""

    def run(lo: int, hi: int) -> list[T]:
        c0, c1 = -(-lo // BLOCK), -(-hi // BLOCK)
        if c0 >= c1:
            return []
        tmp = np.empty(min(BLOCK, n), np.float64)
        with np.errstate(over="ignore", invalid="ignore"):  # overflowing squares are handled, not warned
            return [fn(c * BLOCK, min(n, (c + 1) * BLOCK), tmp) for c in range(c0, c1)]

    return [r for part in parallel(n, run) for r in part]


def _sum_sq(v: np.ndarray, t: np.ndarray) -> float:
    """Sum of squares of one chunk that a fold has just read (it is in the cache): the push's
    norm for the metric and the round log at the cost of about a third of the fold.

    float32 and float64 chunks are reduced in their own precision with vecdot (no float64
    temporary: relative error ~1e-7 for float32, far below what a norm is read for; NumPy's
    own loop on one thread, unlike np.dot's BLAS, whose threads would make the bits depend
    on the core count, and faster than einsum on data not in the cache); a chunk
    whose squares overflow that (a liar's 1e30) and narrower dtypes go through exact float64
    squares. --clip-norm, whose bound changes the weights, measures with push_norm instead."""
    if v.dtype.itemsize >= 4:
        sq = float(np.vecdot(v, v))
        if math.isfinite(sq):
            return sq
    return _exact_sq(v, t)


def _exact_sq(v: np.ndarray, t: np.ndarray) -> float:
    """Sum of squares through float64 squares in the scratch block `t` (narrow dtypes, and
    chunks whose squares overflow their own precision)."""
    t = t[:v.size]
    np.multiply(v, v, out=t, dtype=np.float64)
    return float(np.add.reduce(t))


def _checked_sq(v: np.ndarray, t: np.ndarray) -> float | None:
    """Sum of squares of one chunk, or None if it holds a NaN or inf. A sum of squares is
    finite only if every value is, so one in-precision reduction (as in `_sum_sq`, faster
    than the pairwise sum of a plain check) both validates the chunk and measures its norm; only a
    non-finite sum (a real NaN/inf, or finite values whose squares overflow) looks closer."""
    if v.dtype.itemsize >= 4:
        sq = float(np.vecdot(v, v))
        if math.isfinite(sq):
            return sq
    if not np.isfinite(v).all():
        return None
    return _exact_sq(v, t)


def checked_norm(payload, runs: Sequence["Run"]) -> float | None:
    """Validate a push and measure it in one pass: None if any value is NaN or inf, else the
    L2 norm of its PARAMETER values (statistics are checked, not measured). The chunks are
    those of the fold (`chunked` over the same runs), so the norm is the same bits as one
    measured while folding, on every path and core count."""
    squares: list[float] = []
    arrays = []
    for r in runs:
        v = r.values(payload)
        parts = chunked(v.size, lambda lo, hi, tmp, v=v: _checked_sq(v[lo:hi], tmp))
        if any(x is None for x in parts):
            return None
        if r.parameter:
            squares.extend(parts)
            arrays.append(v)
    return _norm_of(squares, arrays)


def _norm_of(squares: Sequence[float], arrays: Sequence[np.ndarray]) -> float:
    """sqrt of the sum of per-chunk sums of squares (math.fsum: exactly rounded, so it does not
    depend on their order); float64 values above ~1e154 overflow the squares: then scaled by
    the largest magnitude first."""
    total = math.fsum(squares)
    if math.isfinite(total):
        return math.sqrt(total)
    big = max((float(np.max(np.abs(a))) for a in arrays if a.size), default=0.0)

    def scaled(lo: int, hi: int, tmp: np.ndarray, a) -> float:
        t = tmp[:hi - lo]
        np.divide(a[lo:hi], big, out=t, dtype=np.float64)
        np.multiply(t, t, out=t)
        return float(np.add.reduce(t))

    rest = math.fsum(x for a in arrays for x in chunked(a.size, lambda lo, hi, tmp, a=a: scaled(lo, hi, tmp, a)))
    return big * math.sqrt(rest)


def push_norm(payload, runs: Sequence["Run"]) -> float:
    """L2 norm of a push's PARAMETER values (statistics left out), from exact float64 squares:
    the same bits on every path and core count (the --clip-norm scale depends on it)."""
    arrays = [r.values(payload) for r in runs if r.parameter]

    def sq(lo: int, hi: int, tmp: np.ndarray, a) -> float:
        t = tmp[:hi - lo]
        np.multiply(a[lo:hi], a[lo:hi], out=t, dtype=np.float64)
        return float(np.add.reduce(t))

    return _norm_of([x for a in arrays for x in chunked(a.size, lambda lo, hi, tmp, a=a: sq(lo, hi, tmp, a))],
                    arrays)


def clip_scale(norm: float, clip: float | None) -> float | None:
    """The factor that brings a push of this norm down to `clip` (None: no clipping needed)."""
    if clip is None or not norm > clip:
        return None
    return clip / norm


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
        deltas = [sc - self.a_ref for sc in scores]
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
                    out.append(_sum_sq(v[lo:hi], t) if measure[i] else 0.0)
                return out

            for chunk in chunked(vs[0].size, fold_chunk):
                for i, sq in enumerate(chunk):
                    if measure[i]:
                        squares[i].append(sq)
        self.count += len(pushes)
        return [_norm_of(squares[i], [a for a, m in zip(p, metas) if m[1]])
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


class BufferTooLarge(ValueError):
    """A buffered (robust) rule would need more memory than --max-buffer-bytes."""


class RoundBuffer:
    """The round's k updates held whole, for the rules that are not affine in one score
    (median, trimmed mean, Krum: `rules.Robust`).

    Memory is O(k * model): one row of the PARAMETER values per push (float32, or float64
    when a parameter tensor is float64; float16 and bfloat16 values are held as float32),
    plus a float64 sum of the STATISTIC increments, which add up as in RoundSums. Rows are
    allocated (and filled, so that no page faults land inside a round) for the barrier
    size up front and added one by one when more workers push; all of them together may
    not exceed `max_bytes` (--max-buffer-bytes).

    A row is written in the push's fold turn (worker-index order), so the rows, and
    every aggregate, are the same for the same seed and worker count. The merges go
    chunk by chunk (BLOCK coordinates of every row at a time, spread over the cores), so
    their scratch memory stays O(k * BLOCK).
    """

    def __init__(self, specs: Sequence[Spec], capacity: int, max_bytes: int, rule: str = "this rule"):
        self.specs = list(specs)
        params = [s for s in self.specs if s.role == pb.PARAMETER]
        self.dtype = np.dtype(np.float64 if any(s.dtype == pb.FLOAT64 for s in params) else np.float32)
        self.offsets: dict[str, int] = {}
        p = q = 0
        for s in self.specs:  # PARAMETER offsets index the rows, STATISTIC ones the sums
            if s.role == pb.PARAMETER:
                self.offsets[s.name], p = p, p + s.numel
            else:
                self.offsets[s.name], q = q, q + s.numel
        self.numel = p
        self.row_bytes = p * self.dtype.itemsize
        self.max_bytes = int(max_bytes)
        self.rule = rule
        self.check(capacity)
        self.rows = [np.full(p, 0.0, self.dtype) for _ in range(capacity)]
        self.s0 = np.full(q, 0.0)
        self.count = 0

    def check(self, k: int) -> None:
        need = k * self.row_bytes
        if need > self.max_bytes:
            raise BufferTooLarge(
                f"--aggregator {self.rule} holds every update of a round: {k} x {_mib(self.row_bytes)} "
                f"= {_mib(need)}, more than --max-buffer-bytes {self.max_bytes} ({_mib(self.max_bytes)}); "
                f"raise --max-buffer-bytes, run fewer workers, or use an affine rule (sum, avg, ...)")

    @property
    def nbytes(self) -> int:
        return len(self.rows) * self.row_bytes

    def reset(self) -> None:
        self.count = 0

    def plan(self, specs: Sequence[Spec]) -> list[Run]:
        return plan(specs, self.offsets)

    def fold_payload(self, payload, runs: Sequence[Run], score: float = 0.0, scale: float | None = None,
                     measure: bool = True) -> tuple[int, float | None]:
        """Store one validated push in the next row: (its row, the L2 norm of its PARAMETER
        values measured while copying; None with `scale`, which multiplies them, or without
        `measure`)."""
        return self._fold([(r.values(payload), r.elem_offset, r.parameter) for r in runs], scale, measure)

    def fold(self, values: Mapping[str, np.ndarray], score: float = 0.0, scale: float | None = None,
             measure: bool = True) -> tuple[int, float | None]:
        return self._fold([(np.asarray(values[sp.name]).reshape(-1), self.offsets[sp.name], sp.role == pb.PARAMETER)
                           for sp in self.specs], scale, measure)

    def _fold(self, parts, scale: float | None, measure: bool = True) -> tuple[int, float | None]:
        row = self.count
        if row == len(self.rows):
            self.check(row + 1)  # more pushes than the barrier size: one more row, within the bound
            self.rows.append(np.full(self.numel, 0.0, self.dtype))
        dst_row, first = self.rows[row], self.count == 0
        squares: list[float] = []
        for v, off, parameter in parts:
            if not parameter:  # statistics: summed as in RoundSums
                s0 = self.s0[off:off + v.size]

                def add(lo, hi, tmp, v=v, s0=s0):
                    if first:
                        np.copyto(s0[lo:hi], v[lo:hi])
                    else:
                        np.add(s0[lo:hi], v[lo:hi], out=s0[lo:hi])

                chunked(v.size, add)
                continue
            dst = dst_row[off:off + v.size]

            def copy(lo, hi, tmp, v=v, dst=dst) -> float:
                t = tmp[:hi - lo]
                if scale is not None:
                    np.multiply(v[lo:hi], scale, out=t, dtype=np.float64)
                    np.copyto(dst[lo:hi], t, casting="same_kind")
                    return 0.0
                np.copyto(dst[lo:hi], v[lo:hi], casting="same_kind")
                return _sum_sq(v[lo:hi], t) if measure else 0.0

            squares.extend(chunked(v.size, copy))
        self.count += 1
        if scale is not None or not measure:
            return row, None
        return row, _norm_of(squares, [v for v, _, parameter in parts if parameter])

    def statistics(self) -> dict[str, np.ndarray]:
        return {s.name: self.s0[self.offsets[s.name]:self.offsets[s.name] + s.numel].reshape(s.shape)
                for s in self.specs if s.role == pb.STATISTIC}

    # ------------------------------------------------------------------ merges
    def _params(self):
        return [(s, self.offsets[s.name]) for s in self.specs if s.role == pb.PARAMETER]

    def trimmed_mean_into(self, rows: Sequence[int], t: int, out: Mapping[str, np.ndarray]) -> np.ndarray:
        """Per coordinate: the mean of the values of `rows` left after dropping the t smallest
        and t largest (a stable sort: equal values keep the rows' order), written into `out`
        in its dtype. Returns, per row, in how many coordinates it was averaged."""
        k = len(rows)
        assert 0 <= t and k - 2 * t >= 1
        kept = np.zeros(k, np.int64)
        for s, off in self._params():
            dst = out[s.name].reshape(-1)
            srcs = [self.rows[r][off:off + s.numel] for r in rows]

            @np.errstate(over="ignore")  # overflow to inf in a narrow dtype: Model.step refuses it
            def merge(lo, hi, tmp, srcs=srcs, dst=dst) -> np.ndarray:
                block = np.stack([x[lo:hi] for x in srcs])            # k x B, rows' dtype
                if k == 1:
                    np.copyto(dst[lo:hi], block[0], casting="same_kind")
                    return np.ones(1, np.int64) * (hi - lo)
                order = np.argsort(block, axis=0, kind="stable")[t:k - t]  # rows kept, per coordinate
                vals = np.take_along_axis(block, order, axis=0)
                acc = tmp[:hi - lo]
                np.copyto(acc, vals[0])
                for r in range(1, k - 2 * t):
                    np.add(acc, vals[r], out=acc)
                if k - 2 * t > 1:
                    np.divide(acc, k - 2 * t, out=acc)
                np.copyto(dst[lo:hi], acc, casting="same_kind")
                return np.bincount(order.reshape(-1), minlength=k)

            for c in chunked(s.numel, merge):
                kept += c
        return kept

    def sq_distances(self, rows: Sequence[int]) -> np.ndarray:
        """The k x k matrix of ||g_i - g_j||^2 between the updates `rows`, in float64, summed
        chunk by chunk in chunk order (reproducible whatever the number of cores)."""
        k = len(rows)
        parts: list[np.ndarray] = []
        for s, off in self._params():
            srcs = [self.rows[r][off:off + s.numel] for r in rows]

            def dist(lo, hi, tmp, srcs=srcs) -> np.ndarray:
                block = np.stack([x[lo:hi] for x in srcs]).astype(np.float64)
                d = np.zeros((k, k))
                for i in range(k - 1):
                    diff = block[i + 1:] - block[i]
                    np.multiply(diff, diff, out=diff)
                    d[i, i + 1:] = d[i + 1:, i] = np.add.reduce(diff, axis=1)
                return d

            parts.extend(chunked(s.numel, dist))
        return np.add.reduce(np.stack(parts), axis=0) if parts else np.zeros((k, k))

    def mean_into(self, rows: Sequence[int], out: Mapping[str, np.ndarray]) -> None:
        """(1/m) sum of the updates `rows` (added in the order given), into `out` in its dtype."""
        m = len(rows)
        for s, off in self._params():
            dst = out[s.name].reshape(-1)
            srcs = [self.rows[r][off:off + s.numel] for r in rows]

            @np.errstate(over="ignore")
            def merge(lo, hi, tmp, srcs=srcs, dst=dst) -> None:
                acc = tmp[:hi - lo]
                np.copyto(acc, srcs[0][lo:hi])
                for x in srcs[1:]:
                    np.add(acc, x[lo:hi], out=acc)
                if m > 1:
                    np.divide(acc, m, out=acc)
                np.copyto(dst[lo:hi], acc, casting="same_kind")

            chunked(s.numel, merge)


def _mib(n: int) -> str:
    return f"{n / 2**20:.1f} MiB" if n < 2**30 else f"{n / 2**30:.2f} GiB"
