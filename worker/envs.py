"""Environments and observation normalisation shared through the server.

``make_env`` builds any gymnasium id (the paper's five: CartPole-v1,
LunarLander-v3 with ``continuous=True``, BipedalWalker-v3, HalfCheetah-v5,
HumanoidStandup-v5). A worker runs one environment (``--envs 1``, the paper's
setting: the rollout loop in ``ppo.py`` resets it itself) or ``make_envs``' N of
them as a gymnasium VectorEnv, stepped together with one batched policy forward
(``--vector sync`` in this process, ``async`` in one subprocess each, for
environments whose step costs more than the hand-off). The vector collector
leaves gymnasium's next-step autoreset step out of the rollout (ppo.py).

Observation normalisation rule (shared statistics)
--------------------------------------------------
Per-process running statistics would give every worker, and the evaluation, a
different input scaling for the same weights. Instead the statistics live on
the parameter server as three float64 STATISTIC tensors (TensorRole STATISTIC
in the proto):

* ``obs_norm.count`` shape [1]: number of observations seen by all workers,
* ``obs_norm.sum``   shape [obs_dim]: sum of those observations,
* ``obs_norm.sumsq`` shape [obs_dim]: sum of their squares.

Their initial value (proposed with the initial weights) is zero. Every push
carries, for these tensors, the INCREMENTS of the observations this worker
collected since its last accepted push (so the first push of a rollout carries
the whole rollout, the later epochs/minibatches of the same rollout push zeros;
a refused push keeps them pending for the next one). The server adds the pushed
increments of all workers to the stored values every round, unweighted.
Workers normalise with the GLOBAL values they pulled, never with their own
unpushed observations:

    mean = sum / count,  var = sumsq / count - mean^2,
    obs_n = clip((obs - mean) / sqrt(var + 1e-8), -10, 10)

(identity while count == 0, i.e. during the first rollout of a run). So all
workers and any evaluation that loads the same version agree on one set of
statistics. The rollout stores the normalised observations, so the PPO ratio of
later epochs uses exactly the inputs the old log-probs were computed on.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

#: Names of the STATISTIC tensors in the run's layout (when normalisation is on).
OBS_NORM_COUNT = "obs_norm.count"
OBS_NORM_SUM = "obs_norm.sum"
OBS_NORM_SUMSQ = "obs_norm.sumsq"
OBS_NORM_NAMES = (OBS_NORM_COUNT, OBS_NORM_SUM, OBS_NORM_SUMSQ)

CLIP = 10.0
EPS = 1e-8


def make_env(env_id: str, env_kwargs: dict[str, Any] | None = None, seed: int | None = None) -> gym.Env:
    """One gymnasium env with the standard wrappers of ``gym.make`` (time limit).

    The env is seeded once here (reset and action space); later resets are
    unseeded so episodes differ but follow from this seed.
    """
    env = gym.make(env_id, **(env_kwargs or {}))
    seed_env(env, seed)
    return env



#: ``--vector``: how a worker's N environments are stepped.
VECTOR_MODES = ("sync", "async")


def make_envs(env_id: str, env_kwargs: dict[str, Any] | None, n: int, mode: str = "sync") -> gym.vector.VectorEnv:
    """N environments as one gymnasium VectorEnv (default next-step autoreset); seeded at the
    first reset by ``VectorState.start`` (env i with seed + i)."""
    if mode not in VECTOR_MODES:
        raise ValueError(f"--vector must be one of {', '.join(VECTOR_MODES)}, got {mode!r}")
    return gym.make_vec(env_id, num_envs=int(n), vectorization_mode=mode, **(env_kwargs or {}))


def make_worker_envs(env_id: str, env_kwargs: dict[str, Any] | None, n: int, mode: str = "sync",
                     seed: int | None = None) -> gym.Env | gym.vector.VectorEnv:
    """What a worker steps: one env (``n == 1``, the paper's loop) or a VectorEnv of ``n``."""
    if n == 1:
        return make_env(env_id, env_kwargs, seed)
    envs = make_envs(env_id, env_kwargs, n, mode)
    seed_env(envs, seed)
    return envs


def spaces(env: gym.Env | gym.vector.VectorEnv) -> tuple[gym.Space, gym.Space]:
    """(observation space, action space) of ONE environment, whether ``env`` is one or a vector."""
    return (getattr(env, "single_observation_space", env.observation_space),
            getattr(env, "single_action_space", env.action_space))

def seed_env(env: gym.Env, seed: int | None) -> None:
    """Seed the spaces now and the env at its first reset (``first_reset``)."""
    if seed is not None:
        env.action_space.seed(int(seed))
        env.observation_space.seed(int(seed))
    env._rlps_seed = None if seed is None else int(seed)


def first_reset(env: gym.Env) -> np.ndarray:
    """Reset with the seed given to ``make_env`` (once per process)."""
    obs, _ = env.reset(seed=getattr(env, "_rlps_seed", None))
    return obs


def is_mujoco(env_id: str) -> bool:
    """MuJoCo envs need observation normalisation to learn (``--obs-norm auto``)."""
    try:
        spec = gym.spec(env_id)
    except Exception:
        return False
    entry = spec.entry_point if isinstance(spec.entry_point, str) else getattr(spec.entry_point, "__module__", "")
    return "mujoco" in str(entry)


class ObsNorm:
    """Observation normaliser whose statistics are shared through the server
    (see the module docstring for the rule)."""

    def __init__(self, obs_dim: int) -> None:
        self.obs_dim = int(obs_dim)
        # global statistics as last pulled
        self.count = np.zeros(1, dtype=np.float64)
        self.sum = np.zeros(obs_dim, dtype=np.float64)
        self.sumsq = np.zeros(obs_dim, dtype=np.float64)
        # local increments not yet accepted by the server
        self.d_count = np.zeros(1, dtype=np.float64)
        self.d_sum = np.zeros(obs_dim, dtype=np.float64)
        self.d_sumsq = np.zeros(obs_dim, dtype=np.float64)
        self._refresh()

    def _refresh(self) -> None:
        if self.count[0] > 0:
            mean = self.sum / self.count[0]
            var = np.maximum(self.sumsq / self.count[0] - mean * mean, 0.0)
            self.mean, self.inv_std = mean, 1.0 / np.sqrt(var + EPS)
        else:
            self.mean, self.inv_std = np.zeros(self.obs_dim), np.ones(self.obs_dim)

    def zeros(self) -> dict[str, np.ndarray]:
        """Initial values of the STATISTIC tensors (proposed with the initial weights)."""
        return {
            OBS_NORM_COUNT: np.zeros(1, np.float64),
            OBS_NORM_SUM: np.zeros(self.obs_dim, np.float64),
            OBS_NORM_SUMSQ: np.zeros(self.obs_dim, np.float64),
        }

    def load(self, tensors: dict[str, np.ndarray]) -> None:
        """Take the global statistics from pulled weights."""
        self.count = np.asarray(tensors[OBS_NORM_COUNT], np.float64).reshape(1).copy()
        self.sum = np.asarray(tensors[OBS_NORM_SUM], np.float64).reshape(self.obs_dim).copy()
        self.sumsq = np.asarray(tensors[OBS_NORM_SUMSQ], np.float64).reshape(self.obs_dim).copy()
        self._refresh()

    def observe(self, obs: np.ndarray) -> None:
        """Record one raw observation in the pending increments."""
        o = np.asarray(obs, np.float64).reshape(self.obs_dim)
        self.d_count[0] += 1.0
        self.d_sum += o
        self.d_sumsq += o * o

    def observe_batch(self, obs: np.ndarray) -> None:
        """Record raw observations [B, obs_dim] in the pending increments (a vector env's live rows)."""
        o = np.asarray(obs, np.float64).reshape(-1, self.obs_dim)
        self.d_count[0] += o.shape[0]
        self.d_sum += o.sum(axis=0)
        self.d_sumsq += (o * o).sum(axis=0)

    def increments(self) -> dict[str, np.ndarray]:
        """The pending increments, to push (zeros when nothing new was collected)."""
        return {OBS_NORM_COUNT: self.d_count.copy(), OBS_NORM_SUM: self.d_sum.copy(), OBS_NORM_SUMSQ: self.d_sumsq.copy()}

    def accepted(self) -> None:
        """The server counted the pushed increments: start a new batch of them."""
        self.d_count[:] = 0.0
        self.d_sum[:] = 0.0
        self.d_sumsq[:] = 0.0

    def fold(self) -> None:
        """Add the pending increments to the statistics and start a new batch: what the
        server's round and the pull that follows do, for a single process that is its
        own server (``local.py``)."""
        inc = self.increments()
        self.load({OBS_NORM_COUNT: self.count + inc[OBS_NORM_COUNT], OBS_NORM_SUM: self.sum + inc[OBS_NORM_SUM],
                   OBS_NORM_SUMSQ: self.sumsq + inc[OBS_NORM_SUMSQ]})
        self.accepted()

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """Normalise one observation with the global statistics; float32 for the network."""
        return self.batch(obs)[0]

    def batch(self, obs: np.ndarray) -> np.ndarray:
        """Normalise a batch [B, obs_dim] with the global statistics; float32 for the network."""
        o = (np.asarray(obs, np.float64).reshape(-1, self.obs_dim) - self.mean) * self.inv_std
        return np.clip(o, -CLIP, CLIP).astype(np.float32)
