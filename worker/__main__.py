"""``python -m rlps.worker``: the same as ``rlps worker``."""

from rlps.worker.cli import main

raise SystemExit(main())
