"""Single-process PPO: the same ppo.py functions and hyperparameters as the
distributed worker, with a local Adam taking the step the server would take.

Per rollout: ``ppo_update`` (K epochs x M minibatches) with a local Adam step
as its step function (the server does exactly one optimizer step per round),
and the observation statistics folded in as the server would fold them. It is
the wall-clock baseline of the bench and the learning test: a distributed run
with one worker and the server's Adam should follow the same curve.
"""

from __future__ import annotations

import argparse
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
import torch

from rlps.worker.envs import ObsNorm, make_worker_envs, spaces
from rlps.worker.nets import build_policy
from rlps.worker.ppo import PPOConfig, collect_rollout, optimizer_step, ppo_update, start_state


@dataclass
class LocalResult:
    solved: bool
    updates: int              # optimizer steps taken
    rollouts: int
    env_steps: int
    seconds: float
    running_return: float     # mean return of the last ``window`` finished episodes
    history: list[tuple[int, float, float]] = field(default_factory=list)  # (env_steps, rollout mean return, seconds)
    diagnostics: list[dict[str, float]] = field(default_factory=list)  # per rollout: mean over its updates


def train_local(
    env_id: str = "CartPole-v1",
    env_kwargs: dict[str, Any] | None = None,
    cfg: PPOConfig | None = None,
    net: str = "small",
    seed: int = 0,
    obs_norm: bool = False,
    target: float | None = 195.0,
    window: int = 20,
    max_updates: int = 10_000,
    max_env_steps: int | None = None,
    max_seconds: float | None = None,
    log: Callable[[str], None] | None = None,
) -> LocalResult:
    """Train until the mean of the last ``window`` episode returns reaches ``target``
    (or a budget runs out)."""
    cfg = cfg or PPOConfig()
    # Seeds as a worker of index 0 would derive them: net from the run seed, the rest per worker.
    wseed = np.random.SeedSequence([seed, 0]).generate_state(2)
    env = make_worker_envs(env_id, env_kwargs, cfg.envs, cfg.vector, int(wseed[0]))
    policy = build_policy(net, *spaces(env), seed)
    gen = np.random.default_rng(int(wseed[1]))
    norm = ObsNorm(policy.obs_dim) if obs_norm else None
    opt = torch.optim.Adam(policy.parameters(), lr=cfg.lr, eps=cfg.adam_eps)
    step = optimizer_step(opt)
    state = start_state(env)
    recent: deque[float] = deque(maxlen=window)
    hist: list[tuple[int, float, float]] = []
    diagnostics: list[dict[str, float]] = []
    updates = rollouts = steps = 0
    t0 = time.perf_counter()
    solved = False
    while updates < max_updates:
        ro = collect_rollout(policy, state, cfg, gen, norm)
        if norm is not None:
            norm.fold()
        rollouts += 1
        steps += ro.env_steps
        recent.extend(ro.episode_returns)
        hist.append((steps, ro.mean_return, time.perf_counter() - t0))
        running = float(np.mean(recent)) if recent else float("nan")
        if log:
            log(f"rollout {rollouts:4d} steps {steps:7d} updates {updates:5d} return {ro.mean_return:8.1f} running {running:8.1f}")
        if target is not None and len(recent) == window and running >= target:
            solved = True
            break
        if (max_env_steps and steps >= max_env_steps) or (max_seconds and time.perf_counter() - t0 >= max_seconds):
            break
        done = ppo_update(policy, ro, cfg, gen, step)
        updates += done.steps
        diagnostics.append(done.mean_diagnostics())
    env.close()
    return LocalResult(
        solved=solved,
        updates=updates,
        rollouts=rollouts,
        env_steps=steps,
        seconds=time.perf_counter() - t0,
        running_return=float(np.mean(recent)) if recent else float("nan"),
        history=hist,
        diagnostics=diagnostics,
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="single-process PPO baseline (same code as the rlps worker)")
    p.add_argument("--env", default="CartPole-v1")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--net", default="small")
    p.add_argument("--target", type=float, default=195.0)
    p.add_argument("--max-updates", type=int, default=10_000)
    for f, v in vars(PPOConfig()).items():
        p.add_argument("--" + f.replace("_", "-"), type=type(v) if not isinstance(v, bool) else int, default=v)
    a = p.parse_args(argv)
    cfg = PPOConfig(**{f: (bool(getattr(a, f)) if isinstance(v, bool) else getattr(a, f)) for f, v in vars(PPOConfig()).items()})
    torch.set_num_threads(1)
    r = train_local(a.env, None, cfg, a.net, a.seed, target=a.target, max_updates=a.max_updates, log=print)
    print(r.solved, r.updates, r.rollouts, r.env_steps, f"{r.seconds:.1f}s", f"{r.running_return:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
