"""Worker rollout throughput vs the raw env + policy-forward rate, side by side.

For each environment, in one process and interleaved (raw, worker, raw, worker,
...) so that machine noise hits both alike:

* raw:    env.step + one actor forward (torch, no grad) + sampling per step,
          reset on episode end, nothing stored;
* worker: ``ppo.collect_rollout`` (what the worker runs between pulls: the same
          per-step forward plus storage, episode bookkeeping, one batched critic
          pass and GAE at the end).

Prints the median steps/s of each, and worker/raw. Also the env alone with
random actions, for context.

    .venv/bin/python bench/bench_worker.py [--steps 20000] [--repeats 3] [--net small]
"""

from __future__ import annotations

import argparse
import statistics
import time

import gymnasium as gym
import numpy as np
import torch

from rlps.worker.envs import make_env
from rlps.worker.nets import build_policy
from rlps.worker.ppo import EnvState, PPOConfig, collect_rollout

ENVS = [("CartPole-v1", {}), ("LunarLander-v3", {"continuous": True})]


def raw_env_only(env: gym.Env, steps: int) -> float:
    env.reset(seed=0)
    t0 = time.perf_counter()
    for _ in range(steps):
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        if term or trunc:
            env.reset()
    return steps / (time.perf_counter() - t0)


def raw_env_policy(env: gym.Env, policy, steps: int, gen: torch.Generator) -> float:
    box = isinstance(env.action_space, gym.spaces.Box)
    obs, _ = env.reset(seed=0)
    t0 = time.perf_counter()
    with torch.no_grad():
        for _ in range(steps):
            out = policy.actor(torch.as_tensor(obs, dtype=torch.float32))
            if box:
                a = np.clip((out + torch.randn(out.shape, generator=gen)).numpy(), -1.0, 1.0)
            else:
                a = int(torch.multinomial(torch.softmax(out, -1), 1, generator=gen))
            obs, _, term, trunc, _ = env.step(a)
            if term or trunc:
                obs, _ = env.reset()
    return steps / (time.perf_counter() - t0)


def worker_rollout(env: gym.Env, policy, steps: int, gen: torch.Generator) -> float:
    cfg = PPOConfig(min_steps=steps, min_episodes=0)
    state = EnvState(env=env, obs=env.reset(seed=0)[0])
    ro = collect_rollout(policy, state, cfg, gen)
    return ro.env_steps / ro.seconds


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=20_000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--net", default="small")
    args = ap.parse_args()
    torch.set_num_threads(1)
    print(f"torch {torch.__version__}, gymnasium {gym.__version__}, 1 torch thread, net {args.net}, "
          f"{args.steps} steps x {args.repeats} repeats (median)")
    print(f"{'env':<16} {'env only':>10} {'raw env+fwd':>12} {'worker':>10} {'worker/raw':>11}")
    for env_id, kw in ENVS:
        env = make_env(env_id, kw, seed=0)
        policy = build_policy(args.net, env.observation_space, env.action_space, 0)
        gen = torch.Generator().manual_seed(0)
        raw_env_policy(env, policy, 500, gen)  # warm-up
        only, raw, work = [], [], []
        for _ in range(args.repeats):
            only.append(raw_env_only(env, args.steps))
            raw.append(raw_env_policy(env, policy, args.steps, gen))
            work.append(worker_rollout(env, policy, args.steps, gen))
        o, r, w = (statistics.median(x) for x in (only, raw, work))
        print(f"{env_id:<16} {o:>10.0f} {r:>12.0f} {w:>10.0f} {w / r:>11.2f}")
        env.close()


if __name__ == "__main__":
    main()
