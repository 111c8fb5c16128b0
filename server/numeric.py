"""The numeric checks of a push's bytes: finiteness, norms and the clip, over the runs of a layout.

Every check reads the payload where it lies (a staging buffer, shared memory), in ranges
of BLOCK elements that run on every core at once for large tensors (NumPy releases the
GIL), and allocates nothing per push beyond one reused block.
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


def sum_sq(v: np.ndarray, t: np.ndarray) -> float:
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
    finite only if every value is, so one in-precision reduction (as in `sum_sq`, faster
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
        parts = chunked(v.size, functools.partial(_checked_range, v))
        if any(x is None for x in parts):
            return None
        if r.parameter:
            squares.extend(x for x in parts if x is not None)
            arrays.append(v)
    return norm_of(squares, arrays)


def norm_of(squares: Sequence[float], arrays: Sequence[np.ndarray]) -> float:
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

    rest = math.fsum(x for a in arrays for x in chunked(a.size, functools.partial(_swap_last, scaled, a)))
    return big * math.sqrt(rest)


def push_norm(payload, runs: Sequence["Run"]) -> float:
    """L2 norm of a push's PARAMETER values (statistics left out), from exact float64 squares:
    the same bits on every path and core count (the --clip-norm scale depends on it)."""
    arrays = [r.values(payload) for r in runs if r.parameter]

    def sq(lo: int, hi: int, tmp: np.ndarray, a) -> float:
        t = tmp[:hi - lo]
        np.multiply(a[lo:hi], a[lo:hi], out=t, dtype=np.float64)
        return float(np.add.reduce(t))

    return norm_of([x for a in arrays for x in chunked(a.size, functools.partial(_swap_last, sq, a))], arrays)


def _checked_range(v: np.ndarray, lo: int, hi: int, tmp: np.ndarray) -> float | None:
    return _checked_sq(v[lo:hi], tmp)


def _swap_last(fn: Callable[[int, int, np.ndarray, np.ndarray], float], a: np.ndarray, lo: int, hi: int,
               tmp: np.ndarray) -> float:
    """fn(lo, hi, tmp, a) as a `chunked` callback bound to the array `a`."""
    return fn(lo, hi, tmp, a)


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
