"""The round's k updates held whole, for the rules that are not affine in one score."""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

from rlps.server.numeric import Run, chunked, norm_of, plan, sum_sq
from rlps.v1 import parameter_server_pb2 as pb
from rlps.wire import Spec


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
                return sum_sq(v[lo:hi], t) if measure else 0.0

            squares.extend(chunked(v.size, copy))
        self.count += 1
        if scale is not None or not measure:
            return row, None
        return row, norm_of(squares, [v for v, _, parameter in parts if parameter])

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
