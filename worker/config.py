"""What a worker is started with: its WorkerConfig and the PPO hyperparameters.

Free of torch and gymnasium, so that the commands build their flags and check them in
milliseconds (the flag defaults come from these dataclasses; ``rlps train`` starts its
workers before it imports torch).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

#: Hidden layer widths of the actor and of the critic for each ``--net`` size.
NET_SIZES: dict[str, tuple[int, ...]] = {
    "small": (64, 64),
    "medium": (84,) * 4,
    "large": (272,) * 6,
}

#: Worker algorithms that push once per segment and need a server in async mode.
ASYNC_ALGOS = ("a3c", "impala")


@dataclass
class PPOConfig:
    """PPO hyperparameters shared by the distributed worker and ``local.py``.

    ``lr`` is the learning rate of the LOCAL optimizer (FedAvg's local steps and
    the single-process baseline); with gradient aggregation the server's
    ``--lr`` applies and the worker never steps an optimizer itself.
    """

    epochs: int = 10             # K: server rounds (gradient pushes) per rollout
    minibatches: int = 1         # M: rollout split into M minibatches, one push each
    min_episodes: int = 2        # rollout rule: at least this many finished episodes ...
    min_steps: int = 2000        # ... and at least this many env steps
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_coef: float = 0.2
    vf_coef: float = 0.5
    ent_coef: float = 0.0
    max_grad_norm: float = 0.5
    norm_adv: bool = True
    reward_scale: float = 1.0    # rewards are multiplied by this for GAE and the value loss only
    lr: float = 5e-3             # local Adam (FedAvg, local.py); pair with the server's --lr 5e-3 (CartPole)
    adam_eps: float = 1e-5
    envs: int = 1                # N environments per worker (1: the paper's single env; >1: a VectorEnv)
    vector: str = "sync"         # N > 1: sync (this process) or async (a subprocess per env)


@dataclass
class WorkerConfig:
    """Everything ``rlps worker`` is started with (see cli.py for the flags)."""

    server: str = "localhost:50051"
    env_id: str = "CartPole-v1"
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    name: str = ""
    net: str = "small"
    seed: int | None = None          # None: the server's run seed
    obs_norm: str = "auto"           # auto (on for MuJoCo) | on | off
    ppo: PPOConfig = field(default_factory=PPOConfig)
    algo: str = "ppo"                # ppo | a3c | impala (the last two need a server in async mode)
    n_steps: int = 20                # a3c / impala: env steps per segment, one push each
    rho_bar: float = 1.0             # impala: V-trace clip of rho_t
    c_bar: float = 1.0               # impala: V-trace clip of c_i
    metrics_port: int = 0            # 0: no /metrics; -1: any free port (printed once bound)
    token: str | None = None
    tls_ca: str | None = None
    tls_cert: str | None = None
    tls_key: str | None = None
    max_rounds: int = 0              # stop after this many accepted pushes (0: never)
    torch_threads: int = 1
    timeout: float = 30.0
    pull_timeout: float = 600.0
    push_timeout: float = 600.0
    quiet: bool = False

    def use_obs_norm(self) -> bool:
        if self.obs_norm == "auto":
            from rlps.worker.envs import is_mujoco  # gymnasium's registry

            return is_mujoco(self.env_id)
        return self.obs_norm == "on"
