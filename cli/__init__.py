"""The `rlps` command: one entry point, a subcommand per role.

Subcommands import their modules lazily so that `rlps health` (the container
health check) starts in a fraction of a second. A subcommand module has
`add_arguments(parser)` and `run(args)`, and optionally `prepare(parser, argv)`
(defaults from a --config file) and `check(args)` (validation before anything
starts; a ValueError there is a usage error).

Errors are mapped here, once: a usage error (bad flag, value, file or
environment id) prints one line `rlps <cmd>: error: ...` and exits 2; a runtime
failure (server unreachable, port in use) prints one line and exits 1;
`--debug` (before or after the subcommand) prints the traceback instead.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import traceback
from typing import Any, NoReturn

from rlps.cli.flags import CommandError, UsageError, one_line

#: subcommand -> (module with add_arguments/run, help)
COMMANDS: dict[str, tuple[str, str]] = {
    "server": ("rlps.server.cli", "run the parameter server"),
    "worker": ("rlps.worker.cli", "run one PPO worker against a server"),
    "train": ("rlps.cli.train", "start a server and N workers on this machine and train"),
    "experiment": ("rlps.experiments.runner", "run a grid of training runs (environments x rules x seeds)"),
    "report": ("rlps.experiments.report", "tables and figures from an experiment's logs"),
    "health": ("rlps.cli.health", "check a server's grpc.health.v1 status (exit 0 when SERVING)"),
    "status": ("rlps.cli.status", "print a server's GetStatus as JSON, or --watch it live"),
}

USAGE, FAILURE = 2, 1
_DEBUG_HELP = "show the full traceback of an error"


class Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors become UsageError (one line, exit 2) instead of
    usage text and SystemExit."""

    def error(self, message: str) -> NoReturn:
        raise UsageError(f"{message} (see {self.prog} --help)")


def classify(e: BaseException, args: argparse.Namespace | None) -> tuple[int, str] | None:
    """(exit status, message) for the errors `rlps` reports on one line; None: a bug (traceback)."""
    if isinstance(e, UsageError):
        return USAGE, str(e)
    if isinstance(e, CommandError):
        return FAILURE, str(e)
    from rlps import errors

    if isinstance(e, errors.RlpsClientError):
        if isinstance(e, (errors.Unavailable, errors.DeadlineExceeded)):
            where = getattr(args, "server", None) or getattr(e, "target", None)
            at = f" at {where}" if where else ""
            return FAILURE, (f"cannot reach the server{at} ({e.status}: {e.details}); is it running? "
                             f"check the address (--server or RLPS_SERVER)")
        return FAILURE, f"the server refused the call ({e.status}: {e.details})"
    return None


def build_parser(argv: list[str], name: str | None) -> tuple[argparse.ArgumentParser, Any]:
    """The `rlps` parser with the flags of command `name` (only its module is imported), and that module."""
    parser = Parser(prog="rlps", description="rlps: a parameter server for distributed RL")
    parser.add_argument("--debug", action="store_true", help=_DEBUG_HELP)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    mod = None
    for cmd, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(cmd, help=help_text, description=help_text,
                           formatter_class=argparse.ArgumentDefaultsHelpFormatter)
        if cmd == name:  # only the chosen subcommand's module is imported
            p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help=_DEBUG_HELP)
            mod = importlib.import_module(module)
            mod.add_arguments(p)
            if hasattr(mod, "prepare"):
                mod.prepare(p, argv[argv.index(cmd) + 1:])
    return parser, mod


def command_actions(parser: argparse.ArgumentParser, name: str) -> list[argparse.Action]:
    """The flags of subcommand `name` of a build_parser() parser (argparse keeps them private)."""
    sub = parser._subparsers._group_actions[0].choices[name]  # type: ignore[union-attr]
    return list(sub._actions)


def dispatch(argv: list[str], name: str | None, holder: dict[str, Any]) -> int:
    parser, mod = build_parser(argv, name)
    args = parser.parse_args(argv)
    holder["args"] = args
    if mod is None:
        parser.error(f"unknown command {args.command!r}")
    if hasattr(mod, "check"):
        try:
            mod.check(args)
        except ValueError as e:  # e.g. Settings.__post_init__: "--workers must be at least 1"
            raise UsageError(str(e)) from e
    return int(mod.run(args) or 0)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    head = argv[:argv.index("--")] if "--" in argv else argv
    debug = "--debug" in head
    name = next((a for a in head if not a.startswith("-")), None)
    name = name if name in COMMANDS else None
    prog = f"rlps {name}" if name else "rlps"
    holder: dict[str, Any] = {}
    try:
        return dispatch(argv, name, holder)
    except KeyboardInterrupt:
        return 130
    except Exception as e:  # noqa: BLE001 - mapped or re-raised below
        mapped = classify(e, holder.get("args"))
        if mapped is None:
            raise
        status, message = mapped
        if debug:
            traceback.print_exc()
        print(f"{prog}: error: {one_line(message)}", file=sys.stderr)
        return status


if __name__ == "__main__":
    sys.exit(main())
