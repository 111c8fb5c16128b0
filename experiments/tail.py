"""Following a growing ``rounds.jsonl`` while its run writes it.

Reads only what was appended since the last poll, so watching many long runs
costs nothing; a line still being written waits for its newline.
"""

from __future__ import annotations

import contextlib
import json
from pathlib import Path
from typing import Any


class RoundTail:
    """The number of complete lines of a round log and its last record."""

    def __init__(self, path: Path):
        self.path = path
        self.offset = 0
        self.partial = b""
        self.lines = 0
        self.last: dict[str, Any] | None = None

    def poll(self) -> None:
        try:
            with self.path.open("rb") as f:
                f.seek(self.offset)
                data = f.read()
        except OSError:
            return
        if not data:
            return
        self.offset += len(data)
        *complete, self.partial = (self.partial + data).split(b"\n")
        for line in complete:
            if not line.strip():
                continue
            self.lines += 1
            with contextlib.suppress(json.JSONDecodeError, UnicodeDecodeError):
                self.last = json.loads(line)
