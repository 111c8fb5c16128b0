"""Every flag of `rlps server`, `rlps worker`, `rlps train` and `rlps status`, defined once.

A flag is a `Flag` (name, default, help, value type); flags come in `Group`s
(server transport, barrier and aggregation, checkpoints and logs, worker
connection, worker training, run, status) and each subcommand adds the groups it
needs. Every flag's default can come from the environment variable
RLPS_<DEST> (containers and manifests configure rlps that way); `rlps train
--config FILE` values sit between those defaults and the command line.

Nothing here imports gymnasium, torch or matplotlib at import time: the server
image has no gymnasium, and `rlps health` must start fast. The worker training
group reads its defaults from `PPOConfig`, so it is built on first use.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
from collections.abc import Callable, Container, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

from rlps.server.rules import rule_options

T = TypeVar("T")

_TRUE = ("1", "true", "yes", "on")
_FALSE = ("0", "false", "no", "off")


class UsageError(Exception):
    """A bad flag value, file or environment id: `rlps` prints the message on one line
    and exits with status 2 (tracebacks only with --debug)."""


class CommandError(Exception):
    """A failure at run time that is not a bug (a port in use, a run folder that cannot be
    written): `rlps` prints the message on one line and exits with status 1."""


def env_default(dest: str, default: T) -> T | str:
    """The default of a flag: RLPS_<DEST> from the environment when set, else `default`.

    For flags defined outside this module; the `Flag`s below read the environment
    themselves (and check the value, naming the variable when it is bad).

    Containers and manifests configure rlps through environment variables; argparse
    converts the string with the flag's type as it does for command-line values.
    Booleans accept 1/true/yes/on.
    """
    value = os.environ.get("RLPS_" + dest.upper())
    if value is None or value == "":  # compose's ${VAR:-} passes empty strings for unset values
        return default
    if isinstance(default, bool):
        return value.strip().lower() in _TRUE
    return value


# --------------------------------------------------------------------------- value types
# argparse shows an ArgumentTypeError's message as "argument --x: <message>".


def _number(kind: type, text: str) -> Any:
    try:
        return kind(text)
    except (TypeError, ValueError):
        raise argparse.ArgumentTypeError(f"expected {'an integer' if kind is int else 'a number'}, "
                                         f"got {text!r}") from None


def positive_int(text: str) -> int:
    value = _number(int, text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def nonneg_int(text: str) -> int:
    value = _number(int, text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be 0 or more, got {value}")
    return value


def positive_float(text: str) -> float:
    value = _number(float, text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {value:g}")
    return value


def nonneg_float(text: str) -> float:
    value = _number(float, text)
    if not value >= 0:
        raise argparse.ArgumentTypeError(f"must be 0 or more, got {value:g}")
    return value


def port(text: str) -> int:
    value = _number(int, text)
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"must be a port number 0..65535, got {value}")
    return value


_BYTE_UNITS = {"": 1, "b": 1, "k": 10**3, "kb": 10**3, "m": 10**6, "mb": 10**6, "g": 10**9, "gb": 10**9,
               "kib": 2**10, "mib": 2**20, "gib": 2**30, "tib": 2**40, "t": 10**12, "tb": 10**12}


def byte_size(text: str) -> int:
    """A number of bytes: 1073741824, 1e9, 512MiB, 1GiB, 2GB (KiB/MiB/GiB powers of 2, kB/MB/GB of 10)."""
    t = str(text).strip().lower().replace(" ", "")
    num = t.rstrip("abcdefghijklmnopqrstuvwxyz")
    unit = t[len(num):]
    if unit not in _BYTE_UNITS or not num:
        raise argparse.ArgumentTypeError(f"expected a size in bytes such as 1073741824, 512MiB or 1GiB, got {text!r}")
    value = int(_number(float, num) * _BYTE_UNITS[unit])
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1 byte, got {text!r}")
    return value


NO_TARGET = "none"


def target_reward(text: str) -> float | str:
    """A reward, or 'none' (also 'off', 'inf') for no early stop."""
    if str(text).strip().lower() in ("none", "off", "inf", "+inf", "infinity"):
        return NO_TARGET
    return _number(float, text)


# --------------------------------------------------------------------------- flags and groups

_UNSET: Any = object()


@dataclasses.dataclass(frozen=True)
class Flag:
    """One command-line flag. `type` None: taken from the default (bool gives --x/--no-x).
    `choices` may be a function, called when the flag is added (it may import heavy modules).
    `env` names the environment variable when RLPS_<DEST> would clash with another flag.
    `off_switch` adds --no-<name>, which sets the value to '' (off)."""

    flag: str
    default: Any
    help: str
    type: Callable[[str], Any] | None = None
    choices: Sequence[Any] | Callable[[], Sequence[Any]] | None = None
    env: str | None = None
    metavar: str | None = None
    off_switch: bool = False

    @property
    def dest(self) -> str:
        return self.flag.lstrip("-").replace("-", "_")

    @property
    def env_var(self) -> str:
        return self.env or "RLPS_" + self.dest.upper()

    @property
    def is_bool(self) -> bool:
        return self.type is None and isinstance(self.default, bool)

    def kind(self) -> Callable[[str], Any]:
        if self.type is not None:
            return self.type
        if self.default is None:
            return str
        base = type(self.default)
        return functools.partial(_number, base) if base in (int, float) else base

    def resolved_choices(self) -> list[Any] | None:
        c = self.choices() if callable(self.choices) else self.choices
        return None if c is None else list(c)

    def convert(self, value: Any, where: str) -> Any:
        """`value` (an environment string or a config-file value) as this flag's type;
        UsageError naming `where` when it does not fit."""
        if value is None:
            return None
        if self.is_bool:
            if isinstance(value, bool):
                return value
            s = str(value).strip().lower()
            if s in _TRUE or s in _FALSE:
                return s in _TRUE
            raise UsageError(f"{where}: {self.flag} takes true or false, got {value!r}")
        if isinstance(value, (dict, list)):
            value = json.dumps(value, sort_keys=True)  # e.g. env-kwargs as a TOML table
        try:
            out = self.kind()(str(value))
        except (argparse.ArgumentTypeError, ValueError, TypeError) as e:
            raise UsageError(f"{where}: {self.flag} {e}") from None
        choices = self.resolved_choices()
        if choices is not None and out not in choices:
            raise UsageError(f"{where}: {self.flag} must be one of {', '.join(map(str, choices))}, got {out!r}")
        return out

    def add(self, parser: Any, default: Any = _UNSET) -> None:
        """Add to `parser` (or an argument group); RLPS_<DEST> from the environment wins over
        `default` (which defaults to this flag's own)."""
        default = self.default if default is _UNSET else default
        text = os.environ.get(self.env_var)
        if text not in (None, ""):  # compose's ${VAR:-} passes empty strings for unset values
            default = self.convert(text, f"{self.env_var}={text!r}")
        kw: dict[str, Any] = {"dest": self.dest, "default": default, "help": f"{self.help} [env {self.env_var}]"}
        if self.is_bool:
            parser.add_argument(self.flag, action=argparse.BooleanOptionalAction, **kw)
            return
        kw.update(type=self.kind(), choices=self.resolved_choices(), metavar=self.metavar)
        parser.add_argument(self.flag, **kw)
        if self.off_switch:
            parser.add_argument("--no-" + self.flag[2:], dest=self.dest, action="store_const", const="",
                                default=argparse.SUPPRESS, help=f"turn {self.flag} off (same as {self.flag} '')")


@dataclasses.dataclass(frozen=True)
class Group:
    """Flags that belong together; a subcommand adds whole groups (or a part, `only`)."""

    title: str
    flags: tuple[Flag, ...]

    def only(self, *names: str) -> "Group":
        missing = set(names) - {f.flag for f in self.flags}
        assert not missing, f"not in {self.title}: {missing}"
        return Group(self.title, tuple(f for f in self.flags if f.flag in names))

    def add(self, parser: argparse.ArgumentParser, overrides: Mapping[str, Any] | None = None,
            exclude: Container[str] = ()) -> None:
        """Add the flags to `parser` under this group's title. `overrides`: dest -> the
        subcommand's own default; `exclude`: flags (or dests) to leave out."""
        overrides = overrides or {}
        g = parser.add_argument_group(self.title)
        for f in self.flags:
            if f.flag not in exclude and f.dest not in exclude:
                f.add(g, overrides.get(f.dest, _UNSET))


def by_dest(groups: Iterable[Group]) -> dict[str, Flag]:
    return {f.dest: f for g in groups for f in g.flags}


def _rules() -> list[str]:
    from rlps.server.rules import RULES

    return sorted(RULES)


def _optimizers() -> list[str]:
    from rlps.server.settings import OPTIMIZERS

    return list(OPTIMIZERS)


def _nets() -> list[str]:
    from rlps.worker.config import NET_SIZES

    return sorted(NET_SIZES)


# Flags that several groups share (one definition, the same meaning everywhere).
TOKEN = Flag("--token", None, "bearer token: the server requires it on every call, clients send it")
#: ``--server -``: the worker reads HOST:PORT from the first line of standard input.
FROM_STDIN = "-"
SERVER_ADDR = Flag("--server", "localhost:50051", "address HOST:PORT of the rlps server; '-': read it from the first "
                   "line of standard input (a launcher that starts its workers before its server)",
                   metavar="HOST:PORT")

SERVER_TRANSPORT = Group("server transport", (
    Flag("--host", "0.0.0.0", "address to bind"),
    Flag("--port", 50051, "gRPC port (0: any free port)", type=port),
    Flag("--metrics-port", 9100, "Prometheus /metrics port (0: off)", type=port),
    Flag("--tcp-session", True, "without TLS: also serve the Session protocol on a plain TCP port (--session-port) "
                                "for workers on other hosts (no gRPC stack on a round's path; a worker that "
                                "cannot connect uses the Session call)"),
    Flag("--session-port", 0, "TCP session port (0: any free port; set one where a Service or firewall must "
                              "name it)", type=port),
    Flag("--tls-cert", None, "server certificate (PEM): enables TLS", metavar="PEM"),
    Flag("--tls-key", None, "server private key (PEM)", metavar="PEM"),
    Flag("--tls-client-ca", None, "CA (PEM) that client certificates must chain to: enables mutual TLS",
         metavar="PEM"),
    TOKEN,
))

BARRIER = Group("barrier and aggregation", (
    Flag("--workers", 4, "barrier size: workers expected in each round (the first round waits for all of them)",
         type=positive_int),
    Flag("--min-workers", 1, "fewest pushes that close a round once --barrier-timeout has passed",
         type=positive_int),
    Flag("--barrier-timeout", 60.0, "seconds after a round's first push before stragglers are dropped",
         type=positive_float),
    Flag("--aggregator", "l-weighted", "aggregation rule", choices=_rules),
    Flag("--h", None, "the paper's h in w_i = ... + 1/h (default: --workers)", type=positive_float),
    Flag("--optimizer", "adam", "server optimizer", choices=_optimizers),
    Flag("--lr", 5e-3, "server optimizer learning rate (5e-3: tuned for CartPole with K=10 full-batch epochs)",
         type=positive_float),
    Flag("--seed", 0, "run seed, handed to every worker", type=nonneg_int),
    Flag("--header-timeout", 30.0, "seconds a push stream may take to send its header", type=positive_float),
    Flag("--shm", True, "offer same-host shared memory to workers whose Join probe finds this server's "
                        "/dev/shm (falls back to the byte stream by itself)"),
    Flag("--local-session", True, "with --shm: also serve the Session protocol on a Unix socket in /dev/shm "
                                  "for same-host workers (a round's control messages skip gRPC; a worker "
                                  "that cannot connect uses the Session call)"),
    Flag("--staging-mb", 64.0, "memory for pushes streaming in at once (at least two of them); the rest wait "
                               "unread in their HTTP/2 flow-control windows or socket buffers", type=positive_float),
    Flag("--clip-norm", None, "scale each push down to this L2 norm (over its parameter tensors) before it is "
                              "folded; off when unset. Bounds what one lying worker can do under any rule",
         type=positive_float, metavar="C"),
    # Each rule's own options, as the rule declares them (server/rules.py: RuleOption).
    *(Flag(o.flag, o.default, o.help, type=o.parse, metavar=o.metavar) for o in rule_options().values()),
    Flag("--max-buffer-bytes", 1 << 30, "memory the robust rules (median, trimmed-mean, krum) may use to hold a "
                                        "round's updates, k x model; e.g. 1GiB, 512MiB. A run that needs more is "
                                        "refused when its model's layout is set", type=byte_size, metavar="BYTES"),
    Flag("--sum-dtype", "auto", "auto: sum and avg add float32 parameters in float32, as an all-reduce does "
                                "(about 3x faster folds for large models); float64: every round sum in float64. "
                                "The score-weighted rules always sum in float64", choices=("auto", "float64")),
))

ASYNC = Group("asynchronous mode", (
    Flag("--mode", "sync", "sync: one round of --workers pushes per version (the barrier); async: every push is "
                           "applied at once, one optimizer step and one version per push (not reproducible "
                           "across runs: the order of pushes is their arrival order)", choices=("sync", "async")),
    Flag("--max-staleness", None, "async: refuse (too_stale) a push computed on a version more than S behind the "
                                  "latest; unbounded when unset", type=nonneg_int, metavar="S"),
    Flag("--async-window", None, "async: the score-weighted rules weigh a push against the scores of the last N "
                                 "pushes, itself included (default: --workers)", type=positive_int, metavar="N"),
))

CHECKPOINTS = Group("checkpoints and logs", (
    Flag("--checkpoint-dir", None, "folder for checkpoints (safetensors); off when unset", metavar="DIR"),
    Flag("--checkpoint-interval", 10, "write a checkpoint every N rounds (and at shutdown)", type=positive_int),
    Flag("--resume", False, "start from the latest checkpoint in --checkpoint-dir, if any"),
    Flag("--round-log", None, "append per-round JSON lines here", metavar="FILE"),
    Flag("--tensorboard", None, "write TensorBoard event files (scalars per round) to this folder ('': off)",
         metavar="DIR", off_switch=True),
))

WORKER_CLIENT = Group("worker connection", (
    SERVER_ADDR,
    Flag("--name", "", "stable worker name; restarting under the same name resumes the same worker id, index "
                       "and seeds. '{hostname}' and '{pid}' are expanded. Empty: the server assigns a fresh one"),
    Flag("--seed", None, "run seed (network init from it, env/sampling from it and the worker index); "
                         "default: the server's seed", type=nonneg_int),
    Flag("--metrics-port", 0, "serve the worker's Prometheus metrics on this port (0: off)", type=port),
    TOKEN,
    Flag("--tls-ca", None, "PEM file of the CA that signed the server's certificate (enables TLS)", metavar="PEM"),
    Flag("--tls-client-cert", None, "PEM certificate chain of this worker (mTLS)", metavar="PEM"),
    Flag("--tls-client-key", None, "PEM private key of this worker (mTLS)", metavar="PEM"),
    Flag("--max-rounds", 0, "stop after this many accepted pushes (0: run until stopped)", type=nonneg_int),
    Flag("--connect-timeout", 10.0, "seconds to wait for the server at start before giving up with exit 1 "
                                    "(0: no check; after the first join the client retries by itself)",
         type=nonneg_float),
    Flag("--timeout", 30.0, "deadline in seconds of short calls (join, leave)", type=positive_float),
    Flag("--pull-timeout", 600.0, "deadline in seconds of one pull (waits for the barrier)", type=positive_float),
    Flag("--push-timeout", 600.0, "deadline in seconds of one push", type=positive_float),
    Flag("--quiet", False, "print only the start line"),
))

def _presets() -> list[str]:
    from rlps.worker.presets import NAMES

    return list(NAMES)


PRESET = Flag("--preset", "paper", "training settings: paper (the paper's PPO), tuned (the tuned family of --env, "
                                   "see the table below) or a family by name; they set defaults, every flag given "
                                   "wins", choices=_presets)

#: PPOConfig field -> (flag, help, type). ``lr`` is --local-lr so that it never clashes
#: with the server's --lr in ``rlps train``.
PPO_FLAGS: dict[str, tuple[str, str, Callable[[str], Any] | None]] = {
    "epochs": ("--epochs", "K: PPO epochs per rollout; each epoch is one server round per minibatch", positive_int),
    "minibatches": ("--minibatches", "M: split each rollout into M minibatches, one push (server round) each",
                    positive_int),
    "min_episodes": ("--min-episodes", "rollout rule: at least this many finished episodes ...", nonneg_int),
    "min_steps": ("--min-steps", "... and at least this many env steps (the paper: whichever happens last)",
                  positive_int),
    "gamma": ("--gamma", "discount factor", nonneg_float),
    "gae_lambda": ("--gae-lambda", "GAE lambda", nonneg_float),
    "clip_coef": ("--clip-coef", "PPO surrogate clipping range", positive_float),
    "vf_coef": ("--vf-coef", "value loss coefficient (value loss = 0.5 * MSE)", nonneg_float),
    "ent_coef": ("--ent-coef", "entropy bonus coefficient", None),
    "max_grad_norm": ("--max-grad-norm", "global gradient-norm clip applied before pushing", positive_float),
    "norm_adv": ("--norm-adv", "normalise advantages per minibatch", None),
    "reward_scale": ("--reward-scale", "multiply rewards by this for GAE/value targets (the pushed reward stays raw)",
                     None),
    "lr": ("--local-lr", "learning rate of the worker's local Adam (FedAvg only; otherwise the server's --lr applies)",
           positive_float),
    "adam_eps": ("--adam-eps", "epsilon of the local Adam (FedAvg)", positive_float),
    "envs": ("--envs", "N environments per worker, stepped together with one batched policy forward (a "
                       "gymnasium VectorEnv; the rollout rule counts over all N)", positive_int),
    "vector": ("--vector", "--envs > 1: sync steps the N envs in the worker's process; async in a subprocess "
                           "each (for envs whose step is expensive, on hosts with spare cores)", None),
}


@functools.lru_cache(maxsize=1)
def worker_training() -> Group:
    """Environment, network and PPO flags: what every worker of a run must agree on, so
    `rlps train` hands exactly these to its workers. Built on first use: the defaults come
    from `PPOConfig`."""
    from rlps.worker.config import PPOConfig

    defaults = PPOConfig()
    ppo = tuple(Flag(flag, getattr(defaults, f.name), help_, type=kind,
                     choices=("sync", "async") if f.name == "vector" else None)
                for f in dataclasses.fields(PPOConfig) for flag, help_, kind in [PPO_FLAGS[f.name]])
    return Group("worker training", (
        PRESET,
        Flag("--env", "CartPole-v1", "gymnasium environment id"),
        Flag("--env-kwargs", "{}", 'JSON object of keyword arguments for gymnasium.make, e.g. \'{"continuous": true}\'',
             metavar="JSON"),
        Flag("--net", "small", "network size: small (~9k params), medium (~45k), large (~750k)", choices=_nets),
        Flag("--obs-norm", "auto", "observation normalisation with statistics shared through the server: "
                                   "auto (on for MuJoCo envs), on, off. All workers of a run must agree",
             choices=["auto", "on", "off"]),
        Flag("--algo", "ppo", "ppo: the paper's synchronous PPO (epochs of rounds per rollout); a3c: n-step "
                              "advantage actor-critic; impala: V-trace actor-critic. a3c and impala push once per "
                              "--n-steps segment and need a server in --mode async (rlps train sets it)",
             choices=("ppo", "a3c", "impala")),
        Flag("--n-steps", 20, "a3c / impala: env steps per segment and environment (one push each)",
             type=positive_int),
        Flag("--rho-bar", 1.0, "impala: V-trace truncation of the importance weight rho_t", type=positive_float),
        Flag("--c-bar", 1.0, "impala: V-trace truncation of the trace coefficients c_i", type=positive_float),
        *ppo,
        Flag("--torch-threads", 1, "torch intra-op threads (1 is best when several workers share a machine)",
             type=positive_int),
    ))


RUN = Group("run", (
    Flag("--config", None, "TOML, YAML or JSON file of flag values (keys as flag names, - or _); flags given on "
                           "the command line win", metavar="FILE"),
    Flag("--name", None, "run name (default <env>-<aggregator>-seed<seed>-<time>)", env="RLPS_RUN_NAME"),
    Flag("--run-dir", None, "run folder (default runs/<name>)", metavar="DIR"),
    Flag("--target-reward", None, "stop when the mean reward over --target-window rounds reaches this "
                                  "(default: the environment's reward_threshold; 'none' never stops early)",
         type=target_reward),
    Flag("--target-window", 5, "rollouts averaged for the stop rule (rounds that carry new env steps; the K epochs "
                               "of one rollout repeat its reward)", type=positive_int),
    Flag("--max-rounds", 2000, "round budget (0: none); with an env-step budget, set it to 0 so it does not cut "
                               "first", type=nonneg_int),
    Flag("--max-env-steps", 0, "environment-step budget over all workers (0: none)", type=nonneg_int),
    Flag("--max-seconds", 0.0, "wall-clock budget (0: none)", type=nonneg_float),
    Flag("--eval-every", 0, "every N env steps (over all workers), pause the run and play --eval-episodes "
                            "deterministic episodes with the current weights on an environment of its own; "
                            "results in evals.jsonl (0: no evaluation)", type=nonneg_int),
    Flag("--eval-episodes", 10, "episodes of one evaluation", type=positive_int),
    Flag("--stop-rule", "train", "what --target-reward is checked against: train (the mean reward of the last "
                                 "--target-window rollouts), eval (an evaluation's mean; needs --eval-every) or "
                                 "both (each has reached it once)", choices=("train", "eval", "both")),
    Flag("--progress", True, "live progress view in the terminal"),
))

#: `rlps train --tensorboard` default: the folder tb/ inside the run folder.
TB_IN_RUN_DIR = "<run-dir>/tb"

#: `rlps train` runs a throw-away local cluster: its server listens on any free port with no
#: metrics endpoint, checkpoints less often, and writes TensorBoard files into the run folder.
#: These are its only defaults that differ from `rlps server`'s (RLPS_<DEST> still wins).
TRAIN_DEFAULTS: dict[str, Any] = {
    "preset": "tuned",
    "port": 0,
    "metrics_port": 0,
    "checkpoint_interval": 50,
    "tensorboard": TB_IN_RUN_DIR,
    "mode": None,  # the algorithm's: sync for ppo, async for a3c and impala (train.resolve_mode)
}

#: The groups of `rlps train`, in help order; its server's host, TLS, token, checkpoint folder
#: and round log are fixed by the run folder and loopback.
TRAIN_SERVER = (SERVER_TRANSPORT.only("--port", "--metrics-port"), BARRIER, ASYNC,
                CHECKPOINTS.only("--checkpoint-interval", "--tensorboard"))

STATUS = Group("status", (
    SERVER_ADDR,
    TOKEN,
    Flag("--timeout", 5.0, "deadline in seconds of one GetStatus call", type=positive_float,
         env="RLPS_STATUS_TIMEOUT"),
    Flag("--watch", False, "live view of the server (rounds, workers, weights, rewards) instead of JSON"),
    Flag("--interval", 1.0, "seconds between two polls of --watch", type=positive_float),
    Flag("--once", False, "with --watch: render one frame and exit (scripts, tests)"),
))

HEALTH = Group("health", (
    Flag("--addr", "localhost:50051", "server HOST:PORT", env="RLPS_HEALTH_ADDR", metavar="HOST:PORT"),
    Flag("--service", "", "service name to check ('' = the whole server)", env="RLPS_HEALTH_SERVICE"),
    Flag("--timeout", 3.0, "deadline in seconds", type=positive_float, env="RLPS_HEALTH_TIMEOUT"),
))


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Flag defaults in the help, and an epilog (a table) printed as written."""


# --------------------------------------------------------------------------- config files


def load_mapping(path: str | os.PathLike, what: str = "settings") -> dict[str, Any]:
    """A mapping from a ``.toml``, ``.yaml``/``.yml`` or ``.json`` file (`rlps train --config`,
    grid files). Raises ValueError with the file name for anything else or a parse error."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as e:
        raise ValueError(f"{p}: cannot read the {what} file ({e.strerror})") from None
    suffix = p.suffix.lower()
    if suffix not in (".toml", ".yaml", ".yml", ".json"):
        raise ValueError(f"{p}: {what} files are .toml, .yaml/.yml or .json")
    try:
        if suffix == ".toml":
            import tomllib

            data = tomllib.loads(text)
        elif suffix == ".json":
            data = json.loads(text)
        else:
            import yaml

            data = yaml.safe_load(text)
    except Exception as e:  # tomllib/yaml/json errors carry the line and column
        raise ValueError(f"{p}: not valid {suffix[1:].upper()}: {e}") from None
    if not isinstance(data, dict):
        raise ValueError(f"{p}: expected a mapping of names to values")
    return data


def config_defaults(path: str, flags: Mapping[str, Flag], what: str = "config") -> dict[str, Any]:
    """The values of a --config file as parser defaults (dest -> value, converted with each
    flag's type). UsageError for an unreadable or invalid file and for unknown keys."""
    try:
        data = load_mapping(path, what)
    except ValueError as e:
        raise UsageError(str(e)) from None
    values = {str(k).replace("-", "_"): (k, v) for k, v in data.items()}
    unknown = sorted(str(k) for d, (k, _) in values.items() if d not in flags or d == "config")
    if unknown:
        raise UsageError(f"{path}: unknown settings {', '.join(unknown)} (keys are flag names, e.g. max-rounds)")
    return {d: flags[d].convert(v, f"{path}: {k}") for d, (k, v) in values.items()}


def preset_defaults(p: argparse.ArgumentParser, argv: Sequence[str], flags: Mapping[str, Flag]) -> None:
    """--preset and --config as the parser's defaults, in this order of precedence: the command
    line, then --config FILE, then RLPS_<FLAG>, then the preset's values for --env's family
    (split over --workers where the parser has that flag: `rlps train`), then the flags' own
    defaults."""
    from rlps.worker.presets import resolve

    pre = argparse.ArgumentParser(add_help=False)
    for f in ("--config", "--preset", "--env", "--workers", "--envs", "--algo"):
        if f.lstrip("-") in flags:
            pre.add_argument(f, default=None)
    given, _ = pre.parse_known_args(list(argv))
    config = config_defaults(given.config, flags) if getattr(given, "config", None) else {}
    pick = lambda dest: getattr(given, dest, None) or config.get(dest) or p.get_default(dest)  # noqa: E731
    values: dict[str, Any] = {}
    if "preset" in flags:
        try:  # the tuned presets are PPO's: a3c and impala keep the settings they were tested with
            name = str(pick("preset"))
            preset = resolve(name if name != "tuned" or (pick("algo") or "ppo") == "ppo" else "paper",
                             str(pick("env") or ""))
        except ValueError as e:
            raise UsageError(f"--preset: {e}") from None
        workers = int(pick("workers") or 1) if "workers" in flags else 1
        envs = getattr(given, "envs", None) or config.get("envs")  # given: per worker, steps follow it
        values = {dest: v for dest, v in preset.split(workers, int(envs) if envs else None).items()
                  if dest in flags and os.environ.get(flags[dest].env_var) in (None, "")}
    p.set_defaults(**{**values, **config})


def one_line(text: str) -> str:
    """Messages from parsers (YAML, gymnasium, gRPC) can span lines; errors print one."""
    return " ".join(str(text).split())
