"""Small helpers shared by the subcommands' argument parsers."""

from __future__ import annotations

import os
from pathlib import Path
from typing import TypeVar

T = TypeVar("T")


def env_default(dest: str, default: T) -> T | str:
    """The default of a flag: RLPS_<DEST> from the environment when set, else `default`.

    Containers and manifests configure rlps through environment variables; argparse
    converts the string with the flag's type as it does for command-line values.
    Booleans accept 1/true/yes/on.
    """
    value = os.environ.get("RLPS_" + dest.upper())
    if value is None or value == "":  # compose's ${VAR:-} passes empty strings for unset values
        return default
    if isinstance(default, bool):
        return value.strip().lower() in ("1", "true", "yes", "on")
    return value


def pid_alive(pid: int) -> bool:
    """Whether a process exists and is not a zombie (a zombie is dead for our purposes)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        return state != "Z"
    except (OSError, IndexError):
        return True
