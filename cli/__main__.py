"""`python -m rlps.cli ...` is the `rlps` command."""

import sys

from rlps.cli import main

sys.exit(main())
