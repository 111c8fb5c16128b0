"""Stable-Baselines3 PPO with the RL Baselines3 Zoo's hyperparameters, trained until solved.

The SB3 side of bench/bench_solve.py. bench_solve.py runs it as a subprocess of its own, so
its time counts the whole command, imports included, just as `rlps train` is counted:

    python bench/sb3_solve.py --env CartPole-v1 --seed 1 --eval-every 5000 \
        --eval-episodes 10 --threshold 475 --max-env-steps 100000 --max-seconds 300 --out DIR

Every --eval-every env steps, training pauses for a deterministic evaluation (argmax for
Discrete, the Gaussian mean for Box) on an env of its own, seeded seed+10000 once at its
first reset (it is not reseeded at every evaluation, as in SB3's EvalCallback). Under
VecNormalize the evaluation uses the current training statistics without updating them,
and it scores raw rewards. The Monitor returns of the training episodes give the last-10 mean.

DIR/evals.jsonl gets one line per evaluation, {"env_steps", "wall" (time.time() at eval
start), "eval_seconds", "mean", "std"}, and one {"kind": "train10", "env_steps", "wall"}
line when the mean of the last 10 training episodes first reaches the threshold. `rlps train
--run-dir` writes the same format. The run stops when both have happened (--stop eval: when
an evaluation has), or when it runs out of budget. DIR/done.json holds the totals.

Budgets: --max-seconds is wall time since start-up, evaluations included, the same budget
`rlps train --max-seconds` applies. --max-env-steps counts env steps.
SB3 also stops at the Zoo's n_timesteps, because learn() is given that horizon so that
the `lin_` schedules match the Zoo's.

Torch threads: left at torch's default, as rl_zoo3/train.py does (--num-threads -1). It
is written to done.json. --torch-threads N sets it.
"""

from __future__ import annotations

import time

T0 = time.time()  # before the heavy imports, so start-up counts in "seconds"

import argparse
import json
from collections import deque
from pathlib import Path
from typing import Any, Callable

import gymnasium as gym
import numpy as np
import stable_baselines3
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize
from torch import nn

# From hyperparams/ppo.yml of github:DLR-RM/rl-baselines3-zoo at commit
# 22e3ff2450fd92033f7f032915e1f64894a09584 (the file was last changed in eec15dc). Keys
# that are not given take SB3's PPO defaults, as in the Zoo. "lin_X" means linear from X
# to 0 over the progress (rl_zoo3.utils.SimpleLinearSchedule). normalize=True means
# VecNormalize(gamma=gamma) with norm_obs and norm_reward on (rl_zoo3/exp_manager.py).
ZOO: dict[str, dict[str, Any]] = {
    "CartPole-v1": dict(  # "# Tuned"
        n_envs=8, n_timesteps=1e5, policy="MlpPolicy", n_steps=32, batch_size=256,
        gae_lambda=0.8, gamma=0.98, n_epochs=20, ent_coef=0.0,
        learning_rate="lin_0.001", clip_range="lin_0.2",
    ),
    "LunarLanderContinuous-v3": dict(
        n_envs=16, n_timesteps=1e6, policy="MlpPolicy", n_steps=1024, batch_size=64,
        gae_lambda=0.98, gamma=0.999, n_epochs=4, ent_coef=0.01,
    ),
    "BipedalWalker-v3": dict(
        normalize=True, n_envs=32, n_timesteps=5e6, policy="MlpPolicy", n_steps=2048,
        batch_size=64, gae_lambda=0.95, gamma=0.999, n_epochs=10, ent_coef=0.0,
        learning_rate=3e-4, clip_range=0.18,
    ),
    "HalfCheetah-v4": dict(  # "# Tuned"; the Zoo has no v5 entry, so v5 uses this one
        normalize=True, n_envs=1, policy="MlpPolicy", n_timesteps=1e6, batch_size=64,
        n_steps=512, gamma=0.98, learning_rate=2.0633e-05, ent_coef=0.000401762,
        clip_range=0.1, n_epochs=20, gae_lambda=0.92, max_grad_norm=0.8, vf_coef=0.58096,
        policy_kwargs=dict(log_std_init=-2, ortho_init=False, activation_fn=nn.ReLU,
                           net_arch=dict(pi=[256, 256], vf=[256, 256])),
    ),
}


def zoo_key(env_id: str, env_kwargs: dict[str, Any]) -> str:
    """The Zoo's entry for an env: LunarLander-v3 with continuous=True is the Zoo's
    LunarLanderContinuous-v3, and HalfCheetah-v5 falls back to the tuned v4 entry."""
    if env_id == "LunarLander-v3" and env_kwargs.get("continuous"):
        return "LunarLanderContinuous-v3"
    if env_id == "HalfCheetah-v5":
        return "HalfCheetah-v4"
    if env_id not in ZOO:
        raise SystemExit(f"no Zoo hyperparameters here for {env_id}; known: {sorted(ZOO)}")
    return env_id


def schedule(value: float | str) -> float | Callable[[float], float]:
    """The Zoo's "lin_X" becomes progress_remaining * X. A plain number stays a constant."""
    if isinstance(value, str):
        kind, x = value.split("_")
        assert kind == "lin", value
        x0 = float(x)
        return lambda progress_remaining: progress_remaining * x0
    return float(value)


def jsonable(d: dict[str, Any]) -> dict[str, Any]:
    """Hyperparameters for done.json, with nn.ReLU and friends as their names."""
    return json.loads(json.dumps(d, default=lambda o: getattr(o, "__name__", repr(o))))


class SolveCallback(BaseCallback):
    """Runs the evaluations, tracks the last-10 training mean, and stops the run."""

    def __init__(self, args: argparse.Namespace, env_kwargs: dict[str, Any], log: Path):
        super().__init__()
        self.a = args
        self.eval_env = gym.make(args.env, **env_kwargs)
        self.first_reset = True
        self.next_eval = args.eval_every
        self.log = log.open("a")
        self.returns: deque[float] = deque(maxlen=10)
        self.eval_seconds = 0.0
        self.n_evals = 0
        self.solved_at: int | None = None  # env steps of the first eval that reached the threshold
        self.train10_at: int | None = None
        self.reason = "zoo_n_timesteps"  # learn() ran to its horizon unless told otherwise
        self.last_mean: float | None = None

    def write(self, line: dict[str, Any]) -> None:
        self.log.write(json.dumps(line) + "\n")
        self.log.flush()

    def evaluate(self) -> list[float]:
        """Deterministic episodes on the eval env. predict(deterministic=True) gives the argmax
        or the Gaussian mean. Under VecNormalize the observations are normalised with the
        training statistics, which this does not update."""
        vecnorm = self.model.get_vec_normalize_env()
        out = []
        for _ in range(self.a.eval_episodes):
            if self.first_reset:
                obs, _ = self.eval_env.reset(seed=self.a.seed + 10_000)
                self.first_reset = False
            else:
                obs, _ = self.eval_env.reset()
            total, done = 0.0, False
            while not done:
                if vecnorm is not None:
                    obs = vecnorm.normalize_obs(obs)
                action, _ = self.model.predict(obs, deterministic=True)
                obs, r, term, trunc, _ = self.eval_env.step(action)
                total += float(r)
                done = term or trunc
            out.append(total)
        return out

    def _on_step(self) -> bool:
        steps = self.num_timesteps
        for info in self.locals["infos"]:
            if "episode" in info:  # Monitor: the raw return of a finished training episode
                self.returns.append(float(info["episode"]["r"]))
        if (self.train10_at is None and len(self.returns) == 10
                and np.mean(self.returns) >= self.a.threshold):
            self.train10_at = steps
            self.write({"kind": "train10", "env_steps": steps, "wall": time.time()})
        if steps >= self.next_eval:
            while self.next_eval <= steps:
                self.next_eval += self.a.eval_every
            start = time.time()
            rets = self.evaluate()
            secs = time.time() - start
            self.eval_seconds += secs
            self.n_evals += 1
            self.last_mean = float(np.mean(rets))
            self.write({"env_steps": steps, "wall": start, "eval_seconds": secs,
                        "mean": self.last_mean, "std": float(np.std(rets))})
            if self.solved_at is None and self.last_mean >= self.a.threshold:
                self.solved_at = steps
        if self.solved_at is not None and (self.train10_at is not None or self.a.stop == "eval"):
            self.reason = "solved"
        elif steps >= self.a.max_env_steps:
            self.reason = "max_env_steps"
        elif time.time() - T0 >= self.a.max_seconds:
            self.reason = "max_seconds"
        else:
            return True
        return False


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--env", required=True)
    p.add_argument("--env-kwargs", default="{}", help="JSON, e.g. '{\"continuous\": true}'")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--eval-every", type=int, required=True, help="env steps between evaluations")
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--threshold", type=float, required=True)
    p.add_argument("--max-env-steps", type=int, default=10**9)
    p.add_argument("--max-seconds", type=float, default=float("inf"),
                   help="wall seconds since start-up, evaluations included")
    p.add_argument("--torch-threads", type=int, default=0, help="0: torch's default")
    p.add_argument("--stop", choices=("both", "eval"), default="both",
                   help="both: stop once an evaluation and the last-10 mean have reached the threshold; "
                        "eval: once an evaluation has")
    p.add_argument("--out", type=Path, required=True)
    a = p.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    if a.torch_threads > 0:
        torch.set_num_threads(a.torch_threads)
    env_kwargs = json.loads(a.env_kwargs)
    key = zoo_key(a.env, env_kwargs)
    hp = dict(ZOO[key])
    n_envs, n_timesteps = int(hp.pop("n_envs", 1)), int(hp.pop("n_timesteps"))
    policy, normalize = hp.pop("policy"), hp.pop("normalize", False)
    for k in ("learning_rate", "clip_range"):
        if k in hp:
            hp[k] = schedule(hp[k])

    env = make_vec_env(a.env, n_envs=n_envs, seed=a.seed, env_kwargs=env_kwargs,
                       vec_env_cls=DummyVecEnv)  # make_vec_env wraps each env in Monitor
    if normalize:
        env = VecNormalize(env, gamma=hp.get("gamma", 0.99))
    model = PPO(policy, env, seed=a.seed, device="cpu", verbose=0, **hp)
    cb = SolveCallback(a, env_kwargs, a.out / "evals.jsonl")
    model.learn(total_timesteps=n_timesteps, callback=cb)

    now = time.time()
    done = {
        "system": "sb3", "env": a.env, "env_kwargs": env_kwargs, "seed": a.seed,
        "reason": cb.reason, "env_steps": int(model.num_timesteps),
        "seconds": now - T0, "train_seconds": now - T0 - cb.eval_seconds,
        "eval_seconds": cb.eval_seconds, "n_evals": cb.n_evals,
        "solved_env_steps": cb.solved_at, "train10_env_steps": cb.train10_at,
        "last_eval_mean": cb.last_mean,
        "zoo_entry": key, "zoo_commit": "22e3ff2450fd92033f7f032915e1f64894a09584",
        "hyperparams": jsonable(ZOO[key]), "vec_env": "DummyVecEnv", "normalize": bool(normalize),
        "torch_threads": torch.get_num_threads(), "torch_threads_set": a.torch_threads > 0,
        "torch": torch.__version__, "sb3": stable_baselines3.__version__, "gymnasium": gym.__version__,
    }
    (a.out / "done.json").write_text(json.dumps(done, indent=1) + "\n")
    print(json.dumps({k: done[k] for k in ("reason", "env_steps", "seconds", "eval_seconds",
                                           "solved_env_steps", "train10_env_steps")}))


if __name__ == "__main__":
    main()
