"""``python -m rlps.experiments experiment|report ...`` (the same commands as ``rlps experiment|report``)."""

from __future__ import annotations

import argparse
import sys


def main(argv: list[str] | None = None) -> int:
    from . import report, runner

    p = argparse.ArgumentParser(prog="python -m rlps.experiments")
    sub = p.add_subparsers(dest="command", required=True)
    e = sub.add_parser("experiment", help="run a grid of trainings")
    runner.add_arguments(e)
    e.set_defaults(func=runner.run)
    r = sub.add_parser("report", help="write REPORT.md and figures from an experiment folder")
    report.add_arguments(r)
    r.set_defaults(func=report.run)
    args = p.parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
