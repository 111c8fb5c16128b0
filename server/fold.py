"""The fold: a validated push's bytes into the round's sums (or buffer), with --clip-norm.

Numeric work runs inline for small models (a thread hop costs more than the work) and in a
thread for large ones, so that the event loop stays free for the other pushes.
"""

from __future__ import annotations

import asyncio
from typing import TYPE_CHECKING, Any, Callable

from rlps.server import errors
from rlps.server.buffer import BufferTooLarge, RoundBuffer
from rlps.server.intake import norm_in_check, validate
from rlps.server.metrics import ServerMetrics
from rlps.server.numeric import Run, clip_scale, push_norm
from rlps.server.sums import RoundSums
from rlps.tuning import INLINE_BYTES
from rlps.wire import Spec

if TYPE_CHECKING:
    from rlps.server.round import Arrival


class Folder:
    """The round's sums, and how a push gets into them."""

    def __init__(self, clip_norm: float | None, metrics: ServerMetrics, model_bytes: Callable[[], int]):
        self.clip_norm, self.metrics, self._model_bytes = clip_norm, metrics, model_bytes
        #: The running sums (affine rules) or the round's buffer (robust rules); None before a layout.
        self.sums: RoundSums | RoundBuffer | None = None
        self._plans: dict[int, tuple[list[Spec], list[Run]]] = {}

    def set_sums(self, sums: RoundSums | RoundBuffer) -> None:
        self.sums, self._plans = sums, {}

    def runs(self, specs: list[Spec]) -> list[Run]:
        """The fold's plan of a push with these specs (cached: specs lists are kept by
        PushLayouts or built anew)."""
        assert self.sums is not None
        runs = self._plans.get(id(specs))
        if runs is None or runs[0] is not specs:
            runs = self._plans[id(specs)] = (specs, self.sums.plan(specs))
            if len(self._plans) > 32:
                self._plans.pop(next(iter(self._plans)))
        return runs[1]

    async def checked(self, specs: list[Spec], payload: memoryview, runs: list[Run] | None = None) -> float | None:
        """Validate a streamed payload (`intake.validate`) and count its bytes."""
        norm = await self.offload(validate, specs, payload, runs)
        self.metrics.push_bytes.inc(len(payload))
        return norm

    def fold(self, specs: list[Spec], payload: memoryview, arrival: "Arrival") -> None:
        """Fold one validated push (its norm was measured by the check), with --clip-norm
        first measured exactly and scaled down to the bound when above it."""
        assert self.sums is not None
        runs = self.runs(specs)
        scale = None
        if self.clip_norm is not None:
            arrival.norm = push_norm(payload, runs)
            scale = clip_scale(arrival.norm, self.clip_norm)
            arrival.clipped = scale is not None
        measure = scale is None and self.clip_norm is None and not norm_in_check(memoryview(payload).nbytes)
        try:
            out: Any = self.sums.fold_payload(payload, runs, arrival.score, scale, measure=measure)
        except BufferTooLarge as e:  # more pushes than the buffer may hold: refuse this one
            raise errors.InvalidUpdate(str(e), "buffer_full") from None
        if isinstance(self.sums, RoundBuffer):
            arrival.row, out = out
        if out is not None:
            arrival.norm = out

    def validate_and_fold(self, specs: list[Spec], payload: memoryview, arrival: "Arrival") -> None:
        """A shared-memory push: checked where it lies, then folded."""
        arrival.set_norm(validate(specs, payload, self.runs(specs)))
        self.fold(specs, payload, arrival)
        self.count_shm_push(specs)

    def count_shm_push(self, specs: list[Spec]) -> None:
        nbytes = sum(s.nbytes for s in specs)
        self.metrics.push_bytes.inc(nbytes)
        self.metrics.shm_bytes.labels("push").inc(nbytes)

    async def offload(self, fn: Callable[..., Any], *args: Any) -> Any:
        """Run numeric work inline for small models (a thread hop costs more), else in a thread."""
        if self._model_bytes() < INLINE_BYTES:
            return fn(*args)
        return await asyncio.to_thread(fn, *args)
