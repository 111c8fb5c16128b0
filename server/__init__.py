"""The rlps parameter-server service (`rlps server`)."""

import re

#: The line `rlps server` prints on stdout once it serves (server/app.py, serve_forever):
#: programs that start a server on port 0 read the bound port from it instead of guessing a
#: free port that another process may take first.
LISTENING = re.compile(r"rlps server listening on ([^\s,]+):(\d+)")


def listening_port(line: str) -> int | None:
    """The port in `rlps server`'s listening line, or None if `line` is not that line."""
    m = LISTENING.search(line)
    return int(m.group(2)) if m else None
