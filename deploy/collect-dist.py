"""Copies the installed files of distributions (package, dist-info, entry points) to
DEST, keeping their absolute paths, so that a runtime stage of deploy/Dockerfile can
add them as one layer on top of another:

    python collect-dist.py DEST NAME...              these distributions (the project: rlps)
    python collect-dist.py DEST --except LISTFILE    every distribution not named in LISTFILE
                                                     (the worker extra, installed on top of the
                                                     core whose names LISTFILE holds)
    python collect-dist.py --names                   prints the installed distributions' names

then  COPY --from=STAGE DEST/ /
"""

import shutil
import sys
from importlib.metadata import distributions
from pathlib import Path


def norm(name: str) -> str:
    return name.lower().replace("_", "-").replace(".", "-")


def installed() -> dict[str, object]:
    return {norm(d.metadata["Name"]): d for d in distributions()}


def copy(dist, dest: Path) -> int:
    count = 0
    for f in dist.files or []:
        src = Path(dist.locate_file(f)).resolve()
        if not src.is_file():
            continue
        out = dest / src.relative_to("/")
        out.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src, out)
        count += 1
    return count


def main(argv: list[str]) -> int:
    dists = installed()
    if argv[1:] == ["--names"]:
        print("\n".join(sorted(dists)))
        return 0
    dest, rest = Path(argv[1]), argv[2:]
    if rest[:1] == ["--except"]:
        keep = {norm(line.strip()) for line in Path(rest[1]).read_text().splitlines() if line.strip()}
        names = sorted(n for n in dists if n not in keep)
    else:
        names = [norm(n) for n in rest]
    missing = [n for n in names if n not in dists]
    if missing or not names:
        sys.exit(f"not installed: {missing}" if missing else "no distribution to collect")
    total = 0
    for n in names:
        count = copy(dists[n], dest)
        if count == 0:
            sys.exit(f"no files of {n}")
        total += count
    print(f"{len(names)} distributions ({', '.join(names)}): {total} files -> {dest}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
