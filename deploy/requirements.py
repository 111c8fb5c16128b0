"""Prints the requirements of pyproject.toml, one a line, for pip install -r / pip download -r.

    python requirements.py PYPROJECT                 the core (the server image)
    python requirements.py PYPROJECT worker          the core and the worker extra
    python requirements.py PYPROJECT --only worker   the worker extra alone (the layer on top of the core)

Extras that name the project itself (dev = ["rlps[worker,experiments]", ...]) are expanded
here, because these lists are installed without the project (its dependency layers are
built before the code is copied in, so that they stay cached when only the code changes).
Standard library only: it runs in the image's build stage with the base image's python.
"""

import re
import sys
import tomllib


def requirements(project: dict, extras: list[str], core: bool = True) -> list[str]:
    name = project["name"].lower()
    optional = project.get("optional-dependencies", {})
    out: list[str] = list(project["dependencies"]) if core else []
    seen: set[str] = set()

    def add(extra: str) -> None:
        if extra in seen:
            return
        if extra not in optional:
            sys.exit(f"pyproject.toml has no extra {extra!r} (has {sorted(optional)})")
        seen.add(extra)
        for req in optional[extra]:
            m = re.fullmatch(r"\s*([A-Za-z0-9_.-]+)\s*\[([^\]]*)\]\s*", req)
            if m and m.group(1).lower() == name:
                for sub in m.group(2).split(","):
                    add(sub.strip())
            elif req not in out:
                out.append(req)

    for extra in extras:
        add(extra)
    return out


def main(argv: list[str]) -> int:
    if len(argv) < 2:
        sys.exit(__doc__)
    with open(argv[1], "rb") as f:
        project = tomllib.load(f)["project"]
    rest = argv[2:]
    only = "--only" in rest
    extras = [a for a in rest if a != "--only"]
    print("\n".join(requirements(project, extras, core=not only)))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
