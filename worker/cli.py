"""``rlps worker``: its flag groups (cli/flags.py), the WorkerConfig they make, checks, entry point.

Every flag's default is read from ``RLPS_<FLAG_NAME>`` when that variable is
set (``RLPS_SERVER``, ``RLPS_ENV``, ``RLPS_EPOCHS``, ``RLPS_LOCAL_LR``, ...), so a
container can be configured with environment variables alone. ``rlps.cli``
calls ``add_arguments``, ``check`` and ``run``; ``rlps train`` uses
``check_env`` and the worker training group for the workers it starts.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from collections.abc import Container
from dataclasses import fields
from typing import Any

from rlps.cli.flags import (
    FROM_STDIN,
    PPO_FLAGS,
    WORKER_CLIENT,
    CommandError,
    Group,
    UsageError,
    one_line,
    port,
    worker_training,
)
from rlps.worker.config import PPOConfig, WorkerConfig

#: ``--metrics-port`` values that ask for any free port (the kernel picks it; the worker prints it).
ANY_PORT = ("-1", "auto")


def metrics_port(text: str) -> int:
    """--metrics-port: a port number, 0 (off), or -1 / auto: any free port (returned as -1)."""
    if str(text).strip().lower() in ANY_PORT:
        return -1
    try:
        return port(text)
    except argparse.ArgumentTypeError as e:
        raise argparse.ArgumentTypeError(f"{e} (or -1 / auto: any free port)") from None


#: The worker's connection flags, with --metrics-port taking -1 / auto as well as a port:
#: a test or a host running several workers asks for any free port and reads the one
#: bound from the worker's line ``rlps worker metrics on :PORT``, instead of guessing a
#: free port that another process may bind first.
WORKER_CONNECTION = Group(WORKER_CLIENT.title, tuple(
    dataclasses.replace(f, type=metrics_port, help="serve the worker's Prometheus metrics on this port (0: off; "
                        "-1 or auto: any free port); once bound the worker prints 'rlps worker metrics on :PORT'")
    if f.flag == "--metrics-port" else f for f in WORKER_CLIENT.flags))


def add_arguments(parser: argparse.ArgumentParser, exclude: Container[str] = ()) -> None:
    """Add the worker's flags to ``parser`` (skipping the flags or dests in ``exclude``)."""
    WORKER_CONNECTION.add(parser, exclude=exclude)
    worker_training().add(parser, exclude=exclude)


def prepare(parser: argparse.ArgumentParser, argv: list[str]) -> None:
    """--preset: its values for --env's family become the defaults under the command line."""
    from rlps.cli.flags import HelpFormatter, by_dest, preset_defaults
    from rlps.worker.presets import table

    parser.formatter_class = HelpFormatter
    parser.epilog = "presets (--preset tuned: the family of --env; set the server's --lr to the preset's):\n\n" + table()
    preset_defaults(parser, argv, by_dest((WORKER_CONNECTION, worker_training())))


def ppo_config_from_args(args: argparse.Namespace) -> PPOConfig:
    defaults = PPOConfig()
    values = {}
    for f in fields(PPOConfig):
        dest = PPO_FLAGS[f.name][0].lstrip("-").replace("-", "_")
        values[f.name] = getattr(args, dest, getattr(defaults, f.name))
    return PPOConfig(**values)


def expand_name(name: str) -> str:
    """``{hostname}`` and ``{pid}`` in --name: a container's hostname survives its restarts,
    so ``RLPS_NAME={hostname}`` gives each replica a stable identity without per-replica config."""
    import socket

    host = os.environ.get("HOSTNAME") or socket.gethostname()  # Docker and Kubernetes set HOSTNAME
    return name.replace("{hostname}", host).replace("{pid}", str(os.getpid()))


def parse_env_kwargs(value: Any) -> dict[str, Any]:
    """--env-kwargs as a dict; UsageError saying what is wrong with the JSON."""
    if isinstance(value, dict):
        return value
    try:
        kwargs = json.loads(value or "{}")
    except json.JSONDecodeError as e:
        raise UsageError(f"--env-kwargs {value!r} is not valid JSON ({e}); pass a JSON object such as "
                         "'{\"continuous\": true}'") from None
    if not isinstance(kwargs, dict):
        raise UsageError(f"--env-kwargs {value!r} must be a JSON object such as '{{\"continuous\": true}}'")
    return kwargs


def check_env(env_id: str, env_kwargs: dict[str, Any]) -> None:
    """UsageError unless gymnasium can make `env_id` with `env_kwargs` (checked by making it
    once, before any server or process starts: a typo then costs a second, not a run)."""
    import gymnasium as gym

    try:
        gym.make(env_id, **env_kwargs).close()
    except gym.error.DependencyNotInstalled as e:
        raise UsageError(f"--env {env_id}: {one_line(e)}") from None
    except gym.error.Error as e:  # NameNotFound, VersionNotFound, NamespaceNotFound, ...
        raise UsageError(f"--env {env_id}: {one_line(e)} (see gymnasium.pprint_registry() for the ids; "
                         "'module:Id' imports a module that registers more)") from None
    except ModuleNotFoundError as e:  # 'module:Id' with a module that is not installed
        raise UsageError(f"--env {env_id}: {e}") from None
    except (TypeError, ValueError, AssertionError) as e:  # the environment refused its keyword arguments
        raise UsageError(f"--env {env_id} with --env-kwargs {json.dumps(env_kwargs)}: {one_line(e)}") from None


def worker_config_from_args(args: argparse.Namespace) -> WorkerConfig:
    g = lambda name, default=None: getattr(args, name, default)  # noqa: E731
    return WorkerConfig(
        server=g("server", "localhost:50051"),
        env_id=g("env", "CartPole-v1"),
        env_kwargs=parse_env_kwargs(args.env_kwargs),
        name=expand_name(g("name", "") or ""),
        net=g("net", "small"),
        seed=g("seed"),
        obs_norm=g("obs_norm", "auto"),
        ppo=ppo_config_from_args(args),
        algo=g("algo", "ppo"),
        n_steps=g("n_steps", 20),
        rho_bar=g("rho_bar", 1.0),
        c_bar=g("c_bar", 1.0),
        metrics_port=g("metrics_port", 0) or 0,
        token=g("token"),
        tls_ca=g("tls_ca"),
        tls_cert=g("tls_client_cert"),
        tls_key=g("tls_client_key"),
        max_rounds=g("max_rounds", 0) or 0,
        torch_threads=g("torch_threads", 1),
        timeout=g("timeout", 30.0),
        pull_timeout=g("pull_timeout", 600.0),
        push_timeout=g("push_timeout", 600.0),
        quiet=bool(g("quiet", False)),
    )


def check(args: argparse.Namespace) -> None:
    """Validate the flags, the PEM files and the environment before connecting."""
    cfg = worker_config_from_args(args)
    if cfg.server != FROM_STDIN:
        check_address(cfg.server)
    if bool(cfg.tls_cert) != bool(cfg.tls_key):
        raise UsageError("--tls-client-cert and --tls-client-key go together: give both (or neither)")
    for flag, path in (("--tls-ca", cfg.tls_ca), ("--tls-client-cert", cfg.tls_cert),
                       ("--tls-client-key", cfg.tls_key)):
        if path and not os.access(path, os.R_OK):
            raise UsageError(f"{flag} {path}: no such file or not readable")
    check_env(cfg.env_id, cfg.env_kwargs)


def check_address(text: str) -> None:
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit():
        raise UsageError(f"--server {text!r} must be HOST:PORT, e.g. localhost:50051")


def address_from_stdin() -> str:
    """``--server -``: the first line of standard input. A launcher that starts its workers
    before its server (``rlps train``: their imports overlap its start-up) writes the address
    there once the server listens; the worker blocks on the read until then."""
    line = sys.stdin.readline().strip()
    if not line:
        raise CommandError("--server -: standard input closed before a server address came")
    check_address(line)
    return line


def wait_for_server(cfg: WorkerConfig, seconds: float) -> None:
    """Wait up to `seconds` for a connection to the server (TLS included), else raise
    Unavailable: a wrong address fails in seconds instead of after the client's full retry
    schedule. Later outages are the client's job (retries, re-join)."""
    from rlps import client

    def read(path: str | None) -> bytes | None:
        if not path:
            return None
        with open(path, "rb") as f:
            return f.read()

    try:
        client.wait_for_server(cfg.server, seconds, read(cfg.tls_ca), read(cfg.tls_key), read(cfg.tls_cert))
    except client.Unavailable as e:
        raise client.Unavailable(e.code, f"no connection within --connect-timeout {seconds:g} s") from None


def run(args: argparse.Namespace) -> int:
    """Run one worker until stopped (SIGTERM/SIGINT: leave, exit 0) or --max-rounds."""
    from rlps.worker.worker import Worker  # torch: once the flags are good, before waiting for an address

    cfg = worker_config_from_args(args)
    if cfg.server == FROM_STDIN:
        cfg = dataclasses.replace(cfg, server=address_from_stdin())
    if getattr(args, "connect_timeout", 0):
        wait_for_server(cfg, args.connect_timeout)
    return Worker(cfg).run()


def main(argv: list[str] | None = None) -> int:
    """``python -m rlps.worker``: the same as ``rlps worker`` (errors mapped the same way)."""
    from rlps.cli import main as rlps_main

    return rlps_main(["worker", *(sys.argv[1:] if argv is None else argv)])
