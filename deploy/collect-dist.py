"""Copies the installed files of one distribution (package, dist-info, entry
points) to DEST, keeping their absolute paths, so that the runtime stage of
deploy/Dockerfile can add just the project on top of the cached dependency
layer:  python collect-dist.py rlps /app-root   then   COPY --from=build /app-root/ /
"""

import shutil
import sys
from importlib.metadata import distribution
from pathlib import Path

name, dest = sys.argv[1], Path(sys.argv[2])
dist = distribution(name)
count = 0
for f in dist.files or []:
    src = Path(dist.locate_file(f)).resolve()
    if not src.is_file():
        continue
    out = dest / src.relative_to("/")
    out.parent.mkdir(parents=True, exist_ok=True)
    shutil.copy2(src, out)
    count += 1
print(f"{name}: {count} files -> {dest}")
if count == 0:
    sys.exit(f"no files of {name}")
