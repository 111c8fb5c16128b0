"""The waits for a released version, and their answers at the release itself.

A pull (or the pull half of an exchange) waits until a version at least its min_version is
released. A caller that can answer at the release (a socket session: a slot handle or the
bytes inline) hands ``wait`` an ``at_release``; the release then prepares every such answer
and writes them back to back before any waiting task wakes: each socket write runs the
kernel's network path, after which the next answer's Python and Prometheus code would run
with cold caches again. The others wake on one event, replaced at each release.
"""

from __future__ import annotations

import asyncio
import logging
from dataclasses import dataclass
from typing import Callable

from rlps.server.metrics import ServerMetrics
from rlps.server.released import Released

log = logging.getLogger("rlps.server")

#: At the release: the write to do for this waiter (None: it answers after waking).
AtRelease = Callable[[Released], Callable[[], None] | None]


@dataclass(eq=False)
class _Waiter:
    """A wait for a release whose caller can answer at the release itself."""
    min_version: int
    at_release: AtRelease
    answered: bool = False


class Releases:
    """The waiters for released versions. ``released_for(v)`` says whether version v (or a
    later one) can be read now; ``announce()`` is called after every release."""

    def __init__(self, released_for: Callable[[int], bool], latest: Callable[[], Released],
                 metrics: ServerMetrics):
        self.released_for, self.latest, self.metrics = released_for, latest, metrics
        self._event = asyncio.Event()
        self._waiters: dict[_Waiter, None] = {}  # waits with an at_release, in arrival order

    @property
    def answering(self) -> int:
        """Waits that will be answered at the release (socket sessions' pulls)."""
        return len(self._waiters)

    async def wait(self, min_version: int, at_release: AtRelease | None = None) -> Released:
        """Wait until a version >= min_version is released; return the latest. With
        `at_release` and a wait that is not over at once, the caller's answer is written at
        the release; the wait still returns the version afterwards."""
        waiter = None
        try:
            while not self.released_for(min_version):
                if at_release is not None and waiter is None:
                    waiter = _Waiter(min_version, at_release)
                    self._waiters[waiter] = None
                await self._event.wait()
        finally:
            if waiter is not None:
                self._waiters.pop(waiter, None)
        released = self.latest()
        if waiter is None or not waiter.answered:
            self.metrics.pull_bytes.inc(len(released.view))
        return released

    def announce(self) -> None:
        """Answer the waiters that can answer now, then wake all."""
        released = self.latest()
        sends = []
        for waiter in [w for w in self._waiters if self.released_for(w.min_version)]:
            del self._waiters[waiter]
            try:
                send = waiter.at_release(released)
                if send is not None:
                    waiter.answered = True
                    sends.append(send)
            except Exception:  # never stop a release over one answer
                log.exception("answering a waiter at the release failed")
        if sends:
            self.metrics.pull_bytes.inc(len(sends) * len(released.view))  # counted before they are sent
        for send in sends:
            try:
                send()
            except Exception:
                log.exception("answering a waiter at the release failed")
        event, self._event = self._event, asyncio.Event()
        event.set()
