"""A broadcast "state changed" signal for asyncio, usable from sync callbacks.

Waiters sleep until some state change wakes them, then re-check their
predicate: the barrier's waiters (pushes waiting for their turn, pulls waiting
for a release) never poll on a timer.
"""

from __future__ import annotations

import asyncio
from typing import Callable


class Signal:
    def __init__(self) -> None:
        self._event: asyncio.Event | None = None

    def notify(self) -> None:
        """Wake every current waiter (safe to call from a timer callback)."""
        if self._event is not None:
            self._event.set()
            self._event = None

    async def wait_for(self, predicate: Callable[[], bool]) -> None:
        while not predicate():
            if self._event is None:
                self._event = asyncio.Event()
            await self._event.wait()
