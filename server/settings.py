"""The server's configuration: the run's Settings (the barrier, the rule, the optimizer) and
the ServerConfig of one process (ports, TLS, checkpoints, logs).

Kept apart from the core and the transport, and free of torch and gRPC, so that the
commands validate their flags in milliseconds (``rlps train`` starts its workers before
it imports the server).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from rlps.server.rules import make_rule, rule_options

#: The server optimizers (``--optimizer``; server/model.py builds them).
OPTIMIZERS = ("adam", "sgd")


@dataclass
class Settings:
    """The run's settings (flags of `rlps server`)."""

    barrier_size: int = 1
    min_workers: int = 1
    barrier_timeout: float = 60.0
    aggregator: str = "l-weighted"
    h: float | None = None
    optimizer: str = "adam"
    lr: float = 5e-3
    seed: int = 0
    header_timeout: float = 30.0
    mode: str = "sync"
    #: Offer the same-host shared-memory path to workers whose Join probe succeeds.
    shm: bool = True
    #: Bytes of staging buffers for pushes streaming at once (at least two buffers).
    staging_bytes: int = 64 << 20
    #: Scale every push down to this L2 norm (over its PARAMETER tensors) before it is folded.
    clip_norm: float | None = None
    #: The rules' options by name (server/rules.py declares them: trim_fraction, krum_f,
    #: krum_m, ...); the ones not given take their declared defaults.
    rule_options: dict[str, Any] = field(default_factory=dict)
    #: The most memory a buffered rule (median, trimmed-mean, krum) may hold for a round's
    #: updates (k rows of the model). 1 GiB: 8 workers of a 32M-parameter float32 model,
    #: or 300 of the 750k "large" network, yet an OOM-safe bound on a small server host.
    max_buffer_bytes: int = 1 << 30
    #: "auto": the unscored rules (sum, avg) add float32 parameters in float32, as an
    #: all-reduce does (faster folds: 12 bytes moved per element, not 20); "float64": every sum in float64.
    #: The scored rules always sum in float64 (sums.RoundSums).
    sum_dtype: str = "auto"
    #: async mode: refuse a push computed on a version more than this behind the latest
    #: (None: unbounded).
    max_staleness: int | None = None
    #: async mode: the score-weighted rules weigh a push against the scores of this many
    #: latest pushes, itself included (None: barrier_size).
    async_window: int | None = None

    def __post_init__(self) -> None:
        if self.barrier_size < 1:
            raise ValueError("--workers must be at least 1")
        if not 1 <= self.min_workers:
            raise ValueError("--min-workers must be at least 1")
        if self.barrier_timeout <= 0:
            raise ValueError("--barrier-timeout must be positive")
        if self.h is not None and self.h <= 0:
            raise ValueError("--h must be positive")
        if self.mode not in ("sync", "async"):
            raise ValueError(f"--mode must be sync or async, got {self.mode!r}")
        if self.max_staleness is not None and self.max_staleness < 0:
            raise ValueError(f"--max-staleness must be 0 or more, got {self.max_staleness}")
        if self.async_window is not None and self.async_window < 1:
            raise ValueError(f"--async-window must be at least 1, got {self.async_window}")
        declared = rule_options()
        for name, value in self.rule_options.items():
            if name not in declared:
                raise ValueError(f"unknown rule option {name!r}; the rules take {', '.join(sorted(declared))}")
            declared[name].check(value)
        rule = make_rule(self.aggregator, **self.rule_options)  # fail early on an unknown rule or option
        rule.check_run(self.barrier_size)
        if self.mode == "async":
            if rule.buffered:
                raise ValueError(
                    f"--aggregator {self.aggregator} is not available with --mode async: it needs a round's "
                    f"k pushes at once; use sum, avg, r-weighted, l-weighted or their -normalized forms")
            if rule.update_kind != "gradient":
                raise ValueError(
                    f"--aggregator {self.aggregator} is not available with --mode async: it averages the "
                    f"parameters of a round's pushes; use sum, avg, r-weighted, l-weighted or their "
                    f"-normalized forms")
        if self.clip_norm is not None and not self.clip_norm > 0:
            raise ValueError(f"--clip-norm must be positive, got {self.clip_norm}")
        if self.clip_norm is not None and rule.update_kind != "gradient":
            raise ValueError(f"--clip-norm clips gradients; --aggregator {self.aggregator} pushes parameters")
        if self.max_buffer_bytes < 1:
            raise ValueError("--max-buffer-bytes must be at least 1")
        if self.sum_dtype not in ("auto", "float64"):
            raise ValueError(f"--sum-dtype must be auto or float64, got {self.sum_dtype!r}")

    @property
    def effective_h(self) -> float:
        return float(self.h if self.h is not None else self.barrier_size)

    @property
    def effective_window(self) -> int:
        return self.async_window if self.async_window is not None else self.barrier_size


@dataclass
class ServerConfig:
    settings: Settings
    host: str = "0.0.0.0"
    port: int = 50051
    metrics_port: int = 0  # 0: no metrics endpoint; -1: any free port
    checkpoint_dir: str | None = None
    checkpoint_interval: int = 10
    resume: bool = False
    round_log: str | None = None
    tensorboard: str | None = None  # folder for TensorBoard event files (scalars per round)
    tls_cert: str | None = None
    tls_key: str | None = None
    tls_client_ca: str | None = None
    token: str | None = None
    #: With shared memory: serve the Session protocol on a Unix socket too (server/socket_sessions.py).
    local_session: bool = True
    #: Without TLS: serve the Session protocol on a TCP port too (server/socket_sessions.py).
    tcp_session: bool = True
    #: Its port (0: any free one; give a fixed one where a Service or firewall must name it).
    session_port: int = 0
