"""Small helpers shared by the subcommands' argument parsers."""

from __future__ import annotations

import os
from typing import TypeVar

T = TypeVar("T")


def env_default(dest: str, default: T) -> T | str:
    """The default of a flag: RLPS_<DEST> from the environment when set, else `default`.

    Containers and manifests configure rlps through environment variables; argparse
    converts the string with the flag's type as it does for command-line values.
    Booleans accept 1/true/yes/on.
    """
    value = os.environ.get("RLPS_" + dest.upper())
    if value is None:
        return default
    if isinstance(default, bool):
        return value.strip().lower() in ("1", "true", "yes", "on")
    return value
