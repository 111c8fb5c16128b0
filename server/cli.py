"""`rlps server`: its flag groups (cli/flags.py), the ServerConfig they make, and the entry point."""

from __future__ import annotations

import argparse
import asyncio
import logging
import os

from rlps.cli.flags import ASYNC, BARRIER, CHECKPOINTS, SERVER_TRANSPORT, CommandError, UsageError
from rlps.server import errors
from rlps.server.rules import rule_options
from rlps.server.settings import ServerConfig, Settings


def add_arguments(p: argparse.ArgumentParser) -> None:
    for group in (SERVER_TRANSPORT, BARRIER, ASYNC, CHECKPOINTS):
        group.add(p)


def settings_from(args: argparse.Namespace) -> Settings:
    """The run's settings (shared with `rlps train`); ValueError for inconsistent values."""
    if args.min_workers > args.workers:
        raise ValueError(f"--min-workers ({args.min_workers}) cannot be more than --workers ({args.workers})")
    return Settings(barrier_size=args.workers, min_workers=args.min_workers, barrier_timeout=args.barrier_timeout,
                    aggregator=args.aggregator, h=args.h, optimizer=args.optimizer, lr=args.lr, seed=args.seed,
                    header_timeout=args.header_timeout, shm=args.shm, staging_bytes=int(args.staging_mb * 2**20),
                    clip_norm=args.clip_norm, rule_options={n: getattr(args, n) for n in rule_options()},
                    max_buffer_bytes=args.max_buffer_bytes, sum_dtype=args.sum_dtype,
                    mode=getattr(args, "mode", None) or "sync", max_staleness=getattr(args, "max_staleness", None),
                    async_window=getattr(args, "async_window", None))


def config_from(args: argparse.Namespace) -> ServerConfig:
    return ServerConfig(
        settings=settings_from(args), host=args.host, port=args.port, metrics_port=args.metrics_port,
        checkpoint_dir=args.checkpoint_dir, checkpoint_interval=args.checkpoint_interval, resume=args.resume,
        round_log=args.round_log, tensorboard=args.tensorboard or None, tls_cert=args.tls_cert,
        tls_key=args.tls_key, tls_client_ca=args.tls_client_ca, token=args.token,
        local_session=args.local_session, tcp_session=args.tcp_session, session_port=args.session_port)


def check_readable(**files: str | None) -> None:
    """UsageError naming the flag of a PEM file that cannot be read (before the server starts)."""
    for flag, path in files.items():
        if path and not os.access(path, os.R_OK):
            raise UsageError(f"--{flag.replace('_', '-')} {path}: no such file or not readable")


def check(args: argparse.Namespace) -> None:
    """Validate everything before the server binds a port."""
    config_from(args)
    if bool(args.tls_cert) != bool(args.tls_key):
        raise UsageError("--tls-cert and --tls-key go together: give both (or neither)")
    if args.tls_client_ca and not args.tls_cert:
        raise UsageError("--tls-client-ca needs --tls-cert and --tls-key (mutual TLS is TLS first)")
    check_readable(tls_cert=args.tls_cert, tls_key=args.tls_key, tls_client_ca=args.tls_client_ca)


def run(args: argparse.Namespace) -> int:
    from rlps.server.app import serve_forever  # torch and gRPC: only once the flags are good

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        asyncio.run(serve_forever(config_from(args)))
    except OSError as e:  # e.g. "could not bind 0.0.0.0:50051", an unwritable --checkpoint-dir
        hint = " (is the port in use? choose another with --port)" if "bind" in str(e) else ""
        raise CommandError(f"{e}{hint}") from e
    except errors.Refused as e:  # a checkpoint's layout the settings refuse, e.g. too large for --max-buffer-bytes
        raise CommandError(str(e)) from e
    return 0
