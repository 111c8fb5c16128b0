"""`rlps server`: flags, each also read from RLPS_<FLAG> in the environment."""

from __future__ import annotations

import argparse
import asyncio
import logging

from rlps.cli.flags import env_default
from rlps.server.app import ServerConfig, serve_forever
from rlps.server.core import Settings
from rlps.server.model import OPTIMIZERS
from rlps.server.rules import RULES


def add_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("server")
    g.add_argument("--host", default=env_default("host", "0.0.0.0"), help="address to bind (default 0.0.0.0)")
    g.add_argument("--port", type=int, default=env_default("port", 50051), help="gRPC port (0: any free port)")
    g.add_argument("--metrics-port", type=int, default=env_default("metrics_port", 9100),
                   help="Prometheus /metrics port (0: off)")
    add_barrier_arguments(p)
    g.add_argument("--checkpoint-dir", default=env_default("checkpoint_dir", None),
                   help="folder for checkpoints (safetensors); off when unset")
    g.add_argument("--checkpoint-interval", type=int, default=env_default("checkpoint_interval", 10),
                   help="write a checkpoint every N rounds (and at shutdown)")
    g.add_argument("--resume", action=argparse.BooleanOptionalAction, default=env_default("resume", False),
                   help="start from the latest checkpoint in --checkpoint-dir, if any")
    g.add_argument("--round-log", default=env_default("round_log", None), help="append per-round JSON lines here")
    g.add_argument("--tls-cert", default=env_default("tls_cert", None), help="server certificate (PEM): enables TLS")
    g.add_argument("--tls-key", default=env_default("tls_key", None), help="server private key (PEM)")
    g.add_argument("--tls-client-ca", default=env_default("tls_client_ca", None),
                   help="CA (PEM) that client certificates must chain to: enables mutual TLS")
    g.add_argument("--token", default=env_default("token", None),
                   help="bearer token every call must carry (also RLPS_TOKEN)")


def add_barrier_arguments(p: argparse.ArgumentParser) -> None:
    """The run's settings, shared by `rlps server` and `rlps train`."""
    g = p.add_argument_group("barrier and aggregation")
    g.add_argument("--workers", type=int, default=env_default("workers", 4),
                   help="barrier size: workers expected in each round (the first round waits for all of them)")
    g.add_argument("--min-workers", type=int, default=env_default("min_workers", 1),
                   help="fewest pushes that close a round once --barrier-timeout has passed")
    g.add_argument("--barrier-timeout", type=float, default=env_default("barrier_timeout", 60.0),
                   help="seconds after a round's first push before stragglers are dropped")
    g.add_argument("--aggregator", choices=sorted(RULES), default=env_default("aggregator", "l-weighted"),
                   help="aggregation rule (default l-weighted)")
    g.add_argument("--h", type=float, default=env_default("h", None),
                   help="the paper's h in w_i = ... + 1/h (default: --workers)")
    g.add_argument("--optimizer", choices=OPTIMIZERS, default=env_default("optimizer", "adam"))
    g.add_argument("--lr", type=float, default=env_default("lr", 5e-3),
                   help="server optimizer learning rate (5e-3: tuned for CartPole with K=10 full-batch epochs)")
    g.add_argument("--seed", type=int, default=env_default("seed", 0), help="run seed, handed to every worker")
    g.add_argument("--header-timeout", type=float, default=env_default("header_timeout", 30.0),
                   help="seconds a push stream may take to send its header")
    g.add_argument("--shm", action=argparse.BooleanOptionalAction, default=env_default("shm", True),
                   help="offer same-host shared memory to workers whose Join probe finds this server's "
                        "/dev/shm (default on; falls back to the byte stream by itself)")
    g.add_argument("--staging-mb", type=float, default=env_default("staging_mb", 64.0),
                   help="memory for pushes streaming in at once (at least two of them); the rest wait "
                        "in HTTP/2 flow control")


def settings_from(args: argparse.Namespace) -> Settings:
    return Settings(barrier_size=args.workers, min_workers=args.min_workers, barrier_timeout=args.barrier_timeout,
                    aggregator=args.aggregator, h=args.h, optimizer=args.optimizer, lr=args.lr, seed=args.seed,
                    header_timeout=args.header_timeout, shm=args.shm, staging_bytes=int(args.staging_mb * 2**20))


def config_from(args: argparse.Namespace) -> ServerConfig:
    return ServerConfig(
        settings=settings_from(args), host=args.host, port=args.port, metrics_port=args.metrics_port,
        checkpoint_dir=args.checkpoint_dir, checkpoint_interval=args.checkpoint_interval, resume=args.resume,
        round_log=args.round_log, tls_cert=args.tls_cert, tls_key=args.tls_key, tls_client_ca=args.tls_client_ca,
        token=args.token)


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    asyncio.run(serve_forever(config_from(args)))
    return 0
