"""Flag defaults from the environment, and config files, for every subcommand."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")


class UsageError(Exception):
    """A bad flag value, file or environment id: `rlps` prints the message on one line
    and exits with status 2 (tracebacks only with --debug)."""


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


def load_mapping(path: str | os.PathLike, what: str = "settings") -> dict[str, Any]:
    """A mapping from a ``.toml``, ``.yaml``/``.yml`` or ``.json`` file (`rlps train --config`,
    grid files). Raises ValueError with the file name for anything else or a parse error."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as e:
        raise ValueError(f"{p}: cannot read the {what} file ({e.strerror})") from None
    suffix = p.suffix.lower()
    try:
        if suffix == ".toml":
            import tomllib

            data = tomllib.loads(text)
        elif suffix in (".yaml", ".yml"):
            import yaml

            data = yaml.safe_load(text)
        elif suffix == ".json":
            data = json.loads(text)
        else:
            raise ValueError(f"{p}: {what} files are .toml, .yaml/.yml or .json")
    except ValueError:
        raise
    except Exception as e:  # tomllib/yaml/json errors carry the line and column
        raise ValueError(f"{p}: not valid {suffix[1:].upper()}: {e}") from None
    if not isinstance(data, dict):
        raise ValueError(f"{p}: expected a mapping of names to values")
    return data
