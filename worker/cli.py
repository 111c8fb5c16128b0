"""``rlps worker``: flags, environment defaults and the entry point.

Every flag's default is read from ``RLPS_<FLAG_NAME>`` when that variable is
set (``RLPS_SERVER``, ``RLPS_ENV``, ``RLPS_EPOCHS``, ``RLPS_LOCAL_LR``, ...), so a
container can be configured with environment variables alone. ``rlps.cli``
(the lead's dispatcher) calls ``add_arguments`` on its sub-parser and ``run``
with the parsed namespace; ``rlps train`` can pass ``exclude`` for flags its
server part already defines (``--seed``, ``--token``, ``--metrics-port``).
"""

from __future__ import annotations

import argparse
import json
import os
from collections.abc import Container
from dataclasses import fields
from typing import Any

from rlps.cli.flags import env_default
from rlps.worker.nets import NET_SIZES
from rlps.worker.ppo import PPOConfig
from rlps.worker.worker import Worker, WorkerConfig

#: PPOConfig field -> (flag, help). ``lr`` is --local-lr so that it never clashes
#: with the server's --lr in ``rlps train``.
PPO_FLAGS: dict[str, tuple[str, str]] = {
    "epochs": ("--epochs", "K: PPO epochs per rollout; each epoch is one server round per minibatch"),
    "minibatches": ("--minibatches", "M: split each rollout into M minibatches, one push (server round) each"),
    "min_episodes": ("--min-episodes", "rollout rule: at least this many finished episodes ..."),
    "min_steps": ("--min-steps", "... and at least this many env steps (the paper: whichever happens last)"),
    "gamma": ("--gamma", "discount factor"),
    "gae_lambda": ("--gae-lambda", "GAE lambda"),
    "clip_coef": ("--clip-coef", "PPO surrogate clipping range"),
    "vf_coef": ("--vf-coef", "value loss coefficient (value loss = 0.5 * MSE)"),
    "ent_coef": ("--ent-coef", "entropy bonus coefficient"),
    "max_grad_norm": ("--max-grad-norm", "global gradient-norm clip applied before pushing"),
    "norm_adv": ("--norm-adv", "normalise advantages per minibatch"),
    "reward_scale": ("--reward-scale", "multiply rewards by this for GAE/value targets (the pushed reward stays raw)"),
    "lr": ("--local-lr", "learning rate of the worker's local Adam (FedAvg only; otherwise the server's --lr applies)"),
    "adam_eps": ("--adam-eps", "epsilon of the local Adam (FedAvg)"),
}


def env_var(flag: str) -> str:
    """``--env-kwargs`` -> ``RLPS_ENV_KWARGS``."""
    return "RLPS_" + flag.lstrip("-").replace("-", "_").upper()


def _env_default(flag: str, default: Any) -> Any:
    """The flag's default, or RLPS_<FLAG> from the environment (argparse converts it)."""
    return env_default(flag.lstrip("-").replace("-", "_"), default)


def _add(parser: argparse.ArgumentParser, exclude: Container[str], flag: str, kind: type, default: Any, help: str, **kw: Any) -> None:
    dest = kw.pop("dest", flag.lstrip("-").replace("-", "_"))
    if flag in exclude or dest in exclude:
        return
    env = env_var(flag)
    if kind is bool:
        parser.add_argument(
            flag, dest=dest, action=argparse.BooleanOptionalAction, default=_env_default(flag, default),
            help=f"{help} (default %(default)s; env {env})",
        )
        return
    value = _env_default(flag, default)
    parser.add_argument(flag, dest=dest, type=kind, default=value, help=f"{help} (default %(default)r; env {env})", **kw)


def add_arguments(parser: argparse.ArgumentParser, exclude: Container[str] = ()) -> None:
    """Add the worker's flags to ``parser`` (skipping the flags or dests in ``exclude``)."""
    a = lambda *args, **kw: _add(parser, exclude, *args, **kw)  # noqa: E731
    a("--server", str, "localhost:50051", "address HOST:PORT of the rlps server")
    a("--env", str, "CartPole-v1", "gymnasium environment id")
    a("--env-kwargs", str, "{}", 'JSON object of keyword arguments for gymnasium.make, e.g. \'{"continuous": true}\'')
    a("--name", str, "", "stable worker name; restarting under the same name resumes the same worker id, index "
      "and seeds. '{hostname}' and '{pid}' are expanded. Empty: the server assigns a fresh one")
    a("--net", str, "small", "network size: small (~9k params), medium (~45k), large (~750k)", choices=sorted(NET_SIZES))
    a("--seed", int, None, "run seed (network init from it, env/sampling from it and the worker index); "
      "default: the server's seed")
    a("--obs-norm", str, "auto", "observation normalisation with statistics shared through the server: "
      "auto (on for MuJoCo envs), on, off. All workers of a run must agree", choices=["auto", "on", "off"])
    defaults = PPOConfig()
    for f in fields(PPOConfig):
        flag, help_ = PPO_FLAGS[f.name]
        value = getattr(defaults, f.name)
        a(flag, type(value), value, help_, dest=flag.lstrip("-").replace("-", "_"))
    a("--metrics-port", int, 0, "serve the worker's Prometheus metrics on this port (0: off)")
    a("--token", str, None, "bearer token of the server (the client also reads RLPS_TOKEN)")
    a("--tls-ca", str, None, "PEM file of the CA that signed the server's certificate (enables TLS)")
    a("--tls-client-cert", str, None, "PEM certificate chain of this worker (mTLS)")
    a("--tls-client-key", str, None, "PEM private key of this worker (mTLS)")
    a("--max-rounds", int, 0, "stop after this many accepted pushes (0: run until stopped)")
    a("--torch-threads", int, 1, "torch intra-op threads (1 is best when several workers share a machine)")
    a("--timeout", float, 30.0, "deadline in seconds of short calls (join, leave)")
    a("--pull-timeout", float, 600.0, "deadline in seconds of one pull (waits for the barrier)")
    a("--push-timeout", float, 600.0, "deadline in seconds of one push")
    a("--quiet", bool, False, "print only the start line")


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


def worker_config_from_args(args: argparse.Namespace) -> WorkerConfig:
    kwargs = args.env_kwargs
    if isinstance(kwargs, str):
        kwargs = json.loads(kwargs or "{}")
    if not isinstance(kwargs, dict):
        raise SystemExit("--env-kwargs must be a JSON object")
    g = lambda name, default=None: getattr(args, name, default)  # noqa: E731
    return WorkerConfig(
        server=g("server", "localhost:50051"),
        env_id=g("env", "CartPole-v1"),
        env_kwargs=kwargs,
        name=expand_name(g("name", "") or ""),
        net=g("net", "small"),
        seed=g("seed"),
        obs_norm=g("obs_norm", "auto"),
        ppo=ppo_config_from_args(args),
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


def run(args: argparse.Namespace) -> int:
    """Run one worker until stopped (SIGTERM/SIGINT: leave, exit 0) or --max-rounds."""
    return Worker(worker_config_from_args(args)).run()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="rlps worker", description="rlps PPO worker")
    add_arguments(parser)
    return run(parser.parse_args(argv))
