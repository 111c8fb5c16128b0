"""Worker rollout throughput vs the raw env + policy-forward rate, side by side.

For each environment, in one process and interleaved (raw, worker, raw, worker,
...) so that machine noise hits both alike:

* env+torch: env.step + one actor forward in torch (no grad) + sampling per
          step, reset on episode end, nothing stored (the obvious way to act);
* env+numpy: the same with the worker's own per-step sampler (NumpyActor:
          NumPy forward on views of the torch weights), nothing stored;
* worker: ``ppo.collect_rollout`` (what the worker runs between pulls: the same
          per-step forward plus storage, episode bookkeeping, one batched critic
          pass and GAE at the end).

Prints the median steps/s of each and the ratios: worker/env+numpy is the cost
of the rollout's bookkeeping, worker/env+torch what the NumPy sampler buys.
Also the env alone with random actions, for context.

    .venv/bin/python bench/bench_worker.py [--steps 20000] [--repeats 3] [--net small]

With ``--learn``: wall-clock to the CartPole thresholds (mean return of the
last 5 rollouts >= 195 and >= 450) of the single-process PPO (``local.py``)
against the distributed loop (an in-process rlps server, ``--workers`` worker
processes), same hyperparameters and the same Adam learning rate (``--lr``).
Distributed times count from the moment the worker processes are spawned
(their ~2 s start-up included).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from rlps.worker.envs import make_env
from rlps.worker.local import train_local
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


def raw_env_numpy_policy(env: gym.Env, policy, steps: int, rng: np.random.Generator) -> float:
    """The worker's own per-step sampler (NumpyActor), nothing stored."""
    box = isinstance(env.action_space, gym.spaces.Box)
    actor = policy.sampler()
    obs, _ = env.reset(seed=0)
    t0 = time.perf_counter()
    for _ in range(steps):
        a, _ = actor(np.asarray(obs, np.float32), rng)
        obs, _, term, trunc, _ = env.step(np.clip(a, -1.0, 1.0) if box else a)
        if term or trunc:
            obs, _ = env.reset()
    return steps / (time.perf_counter() - t0)


def worker_rollout(env: gym.Env, policy, steps: int, rng: np.random.Generator) -> float:
    cfg = PPOConfig(min_steps=steps, min_episodes=0)
    state = EnvState(env=env, obs=env.reset(seed=0)[0])
    ro = collect_rollout(policy, state, cfg, rng)
    return ro.env_steps / ro.seconds


THRESHOLDS = (195.0, 450.0)
WINDOW = 5  # rollouts


def _first_hits(rows: list[tuple[float, int, float]]) -> dict[float, tuple[float, int] | None]:
    """rows of (seconds, env_steps, rollout mean return) -> threshold -> (seconds, env_steps) of the first hit."""
    out: dict[float, tuple[float, int] | None] = {t: None for t in THRESHOLDS}
    for i in range(WINDOW - 1, len(rows)):
        m = statistics.mean(r for _, _, r in rows[i - WINDOW + 1:i + 1])
        for t in THRESHOLDS:
            if out[t] is None and m >= t:
                out[t] = (rows[i][0], rows[i][1])
    return out


def learn_local(seed: int, lr: float, budget: float) -> dict:
    cfg = PPOConfig(lr=lr)
    r = train_local("CartPole-v1", None, cfg, "small", seed, target=None, max_seconds=budget, max_env_steps=400_000)
    rows, hits = [(t, st, ret) for st, ret, t in r.history], None
    hits = _first_hits(rows)
    return hits


def split_rollout(workers: int) -> list[str]:
    """Worker flags that split the single process's rollout over the workers (strong scaling):
    each collects 1/k of its env steps and of its finished episodes, so that one round merges
    as many samples as one step of the single process takes."""
    cfg = PPOConfig()
    return ["--min-steps", str(-(-cfg.min_steps // workers)), "--min-episodes", str(-(-cfg.min_episodes // workers))]


def learn_distributed(workers: int, seed: int, lr: float, budget: float, split: bool = False) -> dict:
    """Time to the thresholds of the distributed loop, counted like the local one: from the
    moment training starts (the run's initial weights are on the server, every worker process
    has imported its stack and joined) to the round whose window reaches the threshold,
    using the round log's wall clock. Process start-up (about 2 s of imports) is reported
    apart, as it is a cost of the worker processes, not of a round.

    ``split``: each worker collects 1/k of the single process's rollout (``split_rollout``)
    instead of a whole one; the window then spans 5 merged rounds either way."""
    from rlps.server.app import ServerConfig, ServerHandle
    from rlps.server.core import Settings

    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "rounds.jsonl"
        cfg = ServerConfig(Settings(barrier_size=workers, aggregator="l-weighted", lr=lr, seed=seed),
                           host="127.0.0.1", port=0, metrics_port=0, round_log=str(log))
        with ServerHandle(cfg) as server:
            env = {**os.environ, "OMP_NUM_THREADS": "1"}
            spawned = time.time()
            procs = [subprocess.Popen([sys.executable, "-m", "rlps.worker", "--server", server.address,
                                       "--name", f"w{i}", "--quiet", *(split_rollout(workers) if split else [])],
                                      env=env,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                     for i in range(workers)]
            hits: dict = {t: None for t in THRESHOLDS}
            start = None
            try:
                while time.time() - spawned < budget and hits[THRESHOLDS[-1]] is None:
                    if start is None:
                        # harness: note when training starts (all joined, weights initialised)
                        st = server.call(server.core.status)
                        if st.initialized and sum(w.active for w in st.workers) >= workers:
                            start = time.time()
                        time.sleep(0.005)
                        continue
                    time.sleep(0.25)
                    if not log.exists():
                        continue
                    # complete lines only: the server may be writing the last one right now
                    recs = [json.loads(x) for x in log.read_text().split("\n")[:-1] if x.strip()]
                    rows = [(r["wall"] - start, r["env_steps"], r["reward_mean"]) for r in recs
                            if r["round_env_steps"] > 0]
                    hits = _first_hits(rows)
            finally:
                for p in procs:
                    p.terminate()
                for p in procs:
                    p.wait(30)
    hits["startup"] = (start - spawned) if start else None
    return hits


def _fmt(h) -> str:
    return "not reached" if h is None else f"{h[0]:6.1f} s ({h[1] / 1000:.0f}k steps)"


def learn(args: argparse.Namespace) -> None:
    print(f"\nCartPole-v1 time to threshold (mean of the last {WINDOW} rollouts), K=10 full-batch epochs, "
          f"Adam lr {args.lr}, budget {args.budget:.0f} s")
    for seed in args.seeds:
        rows = [("local (1 process)", learn_local(seed, args.lr, args.budget))]
        for n in args.workers:
            rows.append((f"rlps, {n} workers", learn_distributed(n, seed, args.lr, args.budget)))
            if args.split:
                rows.append((f"rlps, {n} split", learn_distributed(n, seed, args.lr, args.budget, split=True)))
        base = rows[0][1][THRESHOLDS[-1]]
        for name, hits in rows:
            h = hits[THRESHOLDS[-1]]
            ratio = f"   {h[0] / base[0]:.2f}x local" if h and base else ""
            up = f"   (+{hits['startup']:.1f} s process start-up)" if hits.get("startup") else ""
            print(f"seed {seed}  {name:<18} " + "   ".join(f">= {t:.0f}: {_fmt(hits[t])}" for t in THRESHOLDS)
                  + ratio + up, flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=20_000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--net", default="small")
    ap.add_argument("--learn", action="store_true", help="also time local vs distributed PPO to the CartPole thresholds")
    ap.add_argument("--workers", type=int, nargs="+", default=[2, 4])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1])
    ap.add_argument("--split", action=argparse.BooleanOptionalAction, default=True,
                    help="also run each worker count with the single process's rollout split over the workers")
    ap.add_argument("--lr", type=float, default=PPOConfig().lr)
    ap.add_argument("--budget", type=float, default=90.0, help="seconds per run")
    args = ap.parse_args()
    torch.set_num_threads(1)
    print(f"torch {torch.__version__}, gymnasium {gym.__version__}, 1 torch thread, net {args.net}, "
          f"{args.steps} steps x {args.repeats} repeats (median)")
    print(f"{'env':<16} {'env only':>9} {'env+torch':>10} {'env+numpy':>10} {'worker':>8} "
          f"{'worker/env+numpy':>17} {'worker/env+torch':>17}")
    for env_id, kw in ENVS:
        env = make_env(env_id, kw, seed=0)
        policy = build_policy(args.net, env.observation_space, env.action_space, 0)
        gen = torch.Generator().manual_seed(0)
        raw_env_policy(env, policy, 500, gen)  # warm-up
        only, raw, rawnp, work = [], [], [], []
        for _ in range(args.repeats):
            only.append(raw_env_only(env, args.steps))
            raw.append(raw_env_policy(env, policy, args.steps, gen))
            rawnp.append(raw_env_numpy_policy(env, policy, args.steps, np.random.default_rng(0)))
            work.append(worker_rollout(env, policy, args.steps, np.random.default_rng(0)))
        o, r, n, w = (statistics.median(x) for x in (only, raw, rawnp, work))
        print(f"{env_id:<16} {o:>9.0f} {r:>10.0f} {n:>10.0f} {w:>8.0f} {w / n:>17.2f} {w / r:>17.2f}")
        env.close()
    if args.learn:
        learn(args)


if __name__ == "__main__":
    main()
