"""Deterministic evaluation of a run's weights on an environment of its own.

The success rule of ``rlps train --eval-every`` and of bench/bench_solve.py, the same for
every system compared: N episodes with the most likely action (Discrete) or the Gaussian
mean (Box), observations normalised with the run's shared statistics when the run keeps
them, raw (unscaled) returns. The environment is seeded once, so the evaluations of a run
follow from its seed and differ from one another.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from rlps.worker.envs import OBS_NORM_COUNT, ObsNorm, first_reset, make_env
from rlps.worker.nets import build_policy


class Evaluator:
    """Plays ``episodes`` deterministic episodes with the weights it is given."""

    def __init__(self, env_id: str, env_kwargs: dict[str, Any] | None, net: str, seed: int, episodes: int = 10):
        self.env = make_env(env_id, env_kwargs, seed)
        self.policy = build_policy(net, self.env.observation_space, self.env.action_space, 0)
        self.actor = self.policy.sampler()  # views of the policy's parameters
        self.norm = ObsNorm(self.policy.obs_dim)
        self.episodes = int(episodes)
        self.box = isinstance(self.env.action_space, gym.spaces.Box)
        self.started = False  # the first reset takes the seed
        self.normalise = False

    def load(self, tensors: Mapping[str, Any]) -> None:
        """Copy the run's parameters (and observation statistics, if it has them)."""
        with torch.no_grad():
            for name, p in self.policy.named_parameters():
                p.copy_(torch.as_tensor(np.asarray(tensors[name])).reshape(p.shape))
        self.normalise = OBS_NORM_COUNT in tensors
        if self.normalise:
            self.norm.load({k: np.asarray(v) for k, v in tensors.items()})

    def __call__(self, tensors: Mapping[str, Any]) -> list[float]:
        """The returns of ``episodes`` episodes played with ``tensors``."""
        self.load(tensors)
        env, returns = self.env, []
        for _ in range(self.episodes):
            obs = env.reset()[0] if self.started else first_reset(env)
            self.started, total, done = True, 0.0, False
            while not done:
                x = self.norm.batch(obs) if self.normalise else np.asarray(obs, np.float32).reshape(1, -1)
                a = self.actor.mode(x)[0]
                if self.box:
                    a = np.clip(a, env.action_space.low, env.action_space.high)
                obs, reward, terminated, truncated, _ = env.step(a)
                total += float(reward)
                done = bool(terminated or truncated)
            returns.append(total)
        return returns
