"""The `rlps` command: one entry point, a subcommand per role.

Subcommands import their modules lazily so that `rlps health` (the container
health check) starts in a fraction of a second.
"""

from __future__ import annotations

import argparse
import importlib
import sys

#: subcommand -> (module with add_arguments/run, help)
COMMANDS: dict[str, tuple[str, str]] = {
    "server": ("rlps.server.cli", "run the parameter server"),
    "worker": ("rlps.worker.cli", "run one PPO worker against a server"),
    "train": ("rlps.cli.train", "start a server and N workers on this machine and train"),
    "experiment": ("rlps.experiments.runner", "run a grid of training runs (environments x rules x seeds)"),
    "report": ("rlps.experiments.report", "tables and figures from an experiment's logs"),
    "health": ("rlps.cli.health", "check a server's grpc.health.v1 status (exit 0 when SERVING)"),
    "status": ("rlps.cli.health", "print a server's GetStatus as JSON"),
}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(prog="rlps", description="rlps: a parameter server for distributed RL")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    name = argv[0] if argv and argv[0] in COMMANDS else None
    if name:
        mod = importlib.import_module(COMMANDS[name][0])
        if hasattr(mod, "run_argv"):  # the subcommand parses its own arguments (e.g. --config files)
            return int(mod.run_argv(argv[1:]) or 0)
    for cmd, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(cmd, help=help_text, description=help_text,
                           formatter_class=argparse.ArgumentDefaultsHelpFormatter)
        if cmd == name:  # only the chosen subcommand's module is imported
            mod = importlib.import_module(module)
            (getattr(mod, "add_status_arguments") if cmd == "status" else mod.add_arguments)(p)
    args = parser.parse_args(argv)
    mod = importlib.import_module(COMMANDS[args.command][0])
    return int((mod.run_status if args.command == "status" else mod.run)(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
