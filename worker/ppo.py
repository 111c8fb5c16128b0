"""PPO, readable top to bottom (in the spirit of CleanRL's ppo_continuous_action.py).

What a worker does with this file, per the paper's "Parameter worker algorithm
Step": collect a rollout with the weights it pulled (``collect_rollout``), then
run ``ppo_update``: for each of K epochs (and each minibatch) compute the loss
and the gradient with the CURRENT weights on that rollout
(``compute_gradients``) and hand it to a step function. The distributed worker's
step pushes the gradient to the parameter server and loads the next version;
``local.py`` (and FedAvg's local epochs) step a local Adam instead. The PPO
ratio always uses the rollout's old log-probs, so later epochs are the usual
clipped off-policy correction.

Rollout rule (paper: "two episodes or 2000 timesteps, whichever happens last").
  Step ONE environment until at least ``min_episodes`` episodes have finished AND
  at least ``min_steps`` steps were taken; stop at the first step where both
  hold. The episode in progress at that moment is not finished: its tail
  bootstraps from V(obs) and the episode simply continues in the next rollout
  (its return is counted when it ends).

Bootstrapping rule (GAE, gamma 0.99, lambda 0.95).
  delta_t = r_t + gamma * V(s'_t) * (1 - terminated_t) - V(s_t), where s'_t is
  the observation that followed step t (the final observation when an episode
  ended). Termination (the MDP ended) never bootstraps. Truncation (the time
  limit of the env, or the cut at the end of the rollout) bootstraps from V of
  that final observation. The GAE recursion
  A_t = delta_t + gamma * lambda * (1 - end_t) * A_{t+1} stops at every episode
  end (terminated or truncated) and at the rollout's last step.

Loss = clipped surrogate (clip 0.2) + vf_coef * value loss - ent_coef * entropy,
with per-minibatch advantage normalisation, value loss 0.5 * mean squared error
(CleanRL's), and a global gradient-norm clip (0.5) applied before the gradient
leaves the worker.

Reward pushed = mean episodic (undiscounted, unscaled) return of the episodes
that finished during the rollout.

Diagnostics of each minibatch update (``DIAGNOSTICS``, CleanRL's definitions),
computed before the step with the weights the gradient is taken at: approx_kl
(mean of (ratio - 1) - log ratio), clipfrac (share of samples with
|ratio - 1| > clip), entropy (mean policy entropy), explained_variance
(1 - Var[returns - V] / Var[returns] on the minibatch, V under the current
weights; CleanRL uses the rollout's values on the whole batch, which is the
same thing on the first epoch with one minibatch) and grad_norm (global norm
before clipping).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable

import gymnasium as gym
import numpy as np
import torch

from rlps.worker.config import PPOConfig
from rlps.worker.envs import ObsNorm, first_reset
from rlps.worker.nets import ActorCritic

# --------------------------------------------------------------------------- rollout


@dataclass
class EnvState:
    """What survives between two rollouts of one worker: the env, the current
    observation and the unfinished episode's running return."""

    env: gym.Env
    obs: np.ndarray
    episode_return: float = 0.0
    episode_length: int = 0

    @classmethod
    def start(cls, env: gym.Env) -> "EnvState":
        return cls(env=env, obs=first_reset(env))


def start_state(env: "gym.Env | gym.vector.VectorEnv") -> "EnvState | VectorState":
    """The state a worker's first rollout starts from, for one env or a VectorEnv (seeded as
    ``envs.seed_env`` said)."""
    if isinstance(env, gym.vector.VectorEnv):
        return VectorState.start(env, getattr(env, "_rlps_seed", None))
    return EnvState.start(env)


@dataclass
class Rollout:
    """One worker's replay: tensors for the loss plus the finished episodes."""

    obs: torch.Tensor          # [T, obs_dim] float32, as the policy saw them (normalised)
    actions: torch.Tensor      # [T] int64 or [T, act_dim] float32, raw (unclipped) samples
    logprobs: torch.Tensor     # [T] old log-probs
    values: torch.Tensor       # [T] V(s_t) under the rollout's weights
    advantages: torch.Tensor   # [T] GAE
    returns: torch.Tensor      # [T] advantages + values (value targets)
    terminated: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))  # [T] MDP ended after step t
    ends: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))        # [T] segment ended (term/trunc/cut)
    rewards: np.ndarray = field(default_factory=lambda: np.zeros(0))           # [T] float64, times reward_scale
    boot_steps: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # steps whose next obs is ...
    boot_obs: torch.Tensor | None = None       # ... [B, obs_dim] these (truncation, the cut), not obs[t + 1]
    episode_returns: list[float] = field(default_factory=list)
    episode_lengths: list[int] = field(default_factory=list)
    env_steps: int = 0
    seconds: float = 0.0

    @property
    def mean_return(self) -> float:
        """Mean episodic return of the finished episodes (nan when none finished)."""
        return float(np.mean(self.episode_returns)) if self.episode_returns else math.nan

    def __len__(self) -> int:
        return int(self.obs.shape[0])


def compute_gae(
    rewards: np.ndarray,
    values: np.ndarray,
    next_values: np.ndarray,
    terminated: np.ndarray,
    ends: np.ndarray,
    gamma: float,
    lam: float,
) -> tuple[np.ndarray, np.ndarray]:
    """GAE advantages and value targets.

    ``next_values[t]`` is V of the observation that followed step t,
    ``terminated[t]`` marks an MDP termination (no bootstrap), ``ends[t]`` marks
    the end of a trajectory segment (termination, truncation or the rollout cut):
    the recursion does not carry advantages across it.
    """
    T = len(rewards)
    adv = np.zeros(T, dtype=np.float64)
    last = 0.0
    for t in reversed(range(T)):
        nonterminal = 1.0 - float(terminated[t])
        delta = rewards[t] + gamma * next_values[t] * nonterminal - values[t]
        last = delta + gamma * lam * (1.0 - float(ends[t])) * last
        adv[t] = last
    return adv, adv + values


def collect_rollout(
    policy: ActorCritic,
    state: "EnvState | VectorState",
    cfg: PPOConfig,
    rng: np.random.Generator,
    obs_norm: ObsNorm | None = None,
) -> Rollout:
    """Run the rollout rule with the current weights and compute GAE (one env, or a vector of them)."""
    if isinstance(state, VectorState):
        return collect_vector_rollout(policy, state, cfg, rng, obs_norm)
    t0 = time.perf_counter()
    actor = policy.sampler()
    env = state.env
    box = isinstance(env.action_space, gym.spaces.Box)
    low = env.action_space.low if box else None
    high = env.action_space.high if box else None

    def prep(o: np.ndarray) -> np.ndarray:
        return obs_norm(o) if obs_norm is not None else np.asarray(o, np.float32).reshape(-1)

    obs_l, act_l, logp_l, rew_l, term_l, end_l = [], [], [], [], [], []
    boot_obs: dict[int, np.ndarray] = {}  # step -> final obs to bootstrap from (truncation / cut)
    episodes: list[float] = []
    lengths: list[int] = []
    t = 0
    while True:
        x = prep(state.obs)
        if obs_norm is not None:
            obs_norm.observe(state.obs)
        a, logp = actor(x, rng)
        next_obs, reward, terminated, truncated, _ = env.step(np.clip(a, low, high) if box else a)
        obs_l.append(x)
        act_l.append(a)
        logp_l.append(logp)
        rew_l.append(float(reward))
        term_l.append(bool(terminated))
        state.episode_return += float(reward)
        state.episode_length += 1
        t += 1
        done = bool(terminated or truncated)
        end_l.append(done)
        if done:
            episodes.append(state.episode_return)
            lengths.append(state.episode_length)
            if not terminated:
                boot_obs[t - 1] = prep(next_obs)
            state.episode_return, state.episode_length = 0.0, 0
            next_obs, _ = env.reset()
        state.obs = next_obs
        if len(episodes) >= cfg.min_episodes and t >= cfg.min_steps:
            break
    if not end_l[-1]:  # the rollout cut: bootstrap the unfinished tail
        end_l[-1] = True
        boot_obs[t - 1] = prep(state.obs)

    steps = np.asarray(sorted(boot_obs), dtype=np.int64)
    boot = torch.from_numpy(np.stack([boot_obs[s] for s in steps])) if boot_obs else None
    actions = torch.as_tensor(np.asarray(act_l)) if box else torch.as_tensor(np.asarray(act_l), dtype=torch.int64)
    return finish_rollout(policy, cfg, torch.from_numpy(np.stack(obs_l)), actions,
                          torch.tensor(logp_l, dtype=torch.float32), np.asarray(rew_l, dtype=np.float64),
                          np.asarray(term_l), np.asarray(end_l), steps, boot, episodes, lengths, t, t0)


def finish_rollout(policy: ActorCritic, cfg: PPOConfig, obs: torch.Tensor, actions: torch.Tensor,
                   logprobs: torch.Tensor, raw_rewards: np.ndarray, terminated: np.ndarray, ends: np.ndarray,
                   boot_steps: np.ndarray, boot: torch.Tensor | None, episodes: list[float], lengths: list[int],
                   env_steps: int, t0: float) -> Rollout:
    """Values, GAE and the Rollout of collected transitions, one segment after the other
    (``ends`` closes each), whichever collector gathered them."""
    with torch.no_grad():
        v = policy.value(obs)
        values = v.double().numpy()
        next_values = next_state_values(policy, v, boot_steps, boot).double().numpy()
    rewards = raw_rewards * cfg.reward_scale
    adv, ret = compute_gae(rewards, values, next_values, terminated, ends, cfg.gamma, cfg.gae_lambda)
    return Rollout(
        obs=obs,
        actions=actions,
        logprobs=logprobs,
        values=torch.from_numpy(values).float(),
        advantages=torch.from_numpy(adv).float(),
        returns=torch.from_numpy(ret).float(),
        terminated=terminated,
        ends=ends,
        rewards=rewards,
        boot_steps=boot_steps,
        boot_obs=boot,
        episode_returns=episodes,
        episode_lengths=lengths,
        env_steps=env_steps,
        seconds=time.perf_counter() - t0,
    )


@dataclass
class VectorState:
    """What survives between two rollouts of a worker with N environments (a gymnasium
    VectorEnv in its default next-step autoreset mode): the observations, which envs
    reset on their next ``step()`` (that step is no transition), and each unfinished
    episode's running return and length."""

    envs: gym.vector.VectorEnv
    obs: np.ndarray
    resetting: np.ndarray     # [N] bool: the next step() of env i only resets it
    episode_return: np.ndarray  # [N] float64
    episode_length: np.ndarray  # [N] int64

    @classmethod
    def start(cls, envs: gym.vector.VectorEnv, seed: int | None) -> "VectorState":
        n = envs.num_envs
        obs, _ = envs.reset(seed=seed)  # env i gets seed + i
        return cls(envs, obs, np.zeros(n, bool), np.zeros(n), np.zeros(n, np.int64))


def collect_vector_rollout(
    policy: ActorCritic,
    state: VectorState,
    cfg: PPOConfig,
    rng: np.random.Generator,
    obs_norm: ObsNorm | None = None,
) -> Rollout:
    """The rollout rule over N environments stepped together, one batched policy forward a step.

    The rule counts over all N: stop at the first step where at least ``min_episodes``
    episodes have finished AND at least ``min_steps`` transitions were taken in all.

    Gymnasium's autoreset comes on the NEXT ``step()``: an env whose episode ended at
    step t returns its first observation of a new episode at step t + 1, with reward 0
    and the action ignored. That step is no transition: it is left out of the rollout
    (not stored, not counted, not observed by the normaliser), so GAE never crosses an
    episode boundary. The observation returned at step t is the final one: a truncation
    bootstraps from V of it, a termination from nothing (module docstring).

    The rollout holds env 0's transitions, then env 1's, ...; every env's last
    transition ends its segment (the cut bootstraps from V of its current observation).
    """
    t0 = time.perf_counter()
    actor = policy.sampler()
    envs = state.envs
    n = envs.num_envs
    space = envs.single_action_space
    box = isinstance(space, gym.spaces.Box)

    def prep(o: np.ndarray) -> np.ndarray:  # a copy: a VectorEnv may reuse its observation buffer
        o = np.asarray(o).reshape(o.shape[0], -1)
        return obs_norm.batch(o) if obs_norm is not None else o.astype(np.float32)

    xs, acts, logps, rews, terms, ends, lives = [], [], [], [], [], [], []
    finals: dict[tuple[int, int], np.ndarray] = {}  # (step, env) -> normalised final obs of a truncation
    episodes: list[float] = []
    lengths: list[int] = []
    taken = 0
    t = 0
    while True:
        live = ~state.resetting
        x = prep(state.obs)
        if obs_norm is not None:
            obs_norm.observe_batch(np.asarray(state.obs).reshape(n, -1)[live])
        a, logp = actor.batch(x, rng)
        next_obs, reward, terminated, truncated, _ = envs.step(np.clip(a, space.low, space.high) if box else a)
        terminated = np.asarray(terminated, bool) & live
        done = (terminated | np.asarray(truncated, bool)) & live
        reward = np.where(live, np.asarray(reward, np.float64), 0.0)
        state.episode_return += reward
        state.episode_length += live
        for i in np.flatnonzero(done):
            episodes.append(float(state.episode_return[i]))
            lengths.append(int(state.episode_length[i]))
            if not terminated[i]:
                finals[(t, int(i))] = prep(next_obs[i:i + 1])[0]
        state.episode_return[done] = 0.0
        state.episode_length[done] = 0
        xs.append(x), acts.append(a), logps.append(logp), rews.append(reward)
        terms.append(terminated), ends.append(done), lives.append(live)
        state.resetting = done
        state.obs = next_obs
        taken += int(live.sum())
        t += 1
        if len(episodes) >= cfg.min_episodes and taken >= cfg.min_steps:
            break

    # [T, N] -> env-major [N, T], keeping the transitions (not the reset steps).
    keep = np.stack(lives).T
    pos = np.cumsum(keep.ravel()).reshape(keep.shape) - 1  # flat index of (env, step)
    major = lambda rows: np.swapaxes(np.stack(rows), 0, 1)[keep]  # noqa: E731
    end = major(ends)
    for i in range(n):  # the cut: each env's last transition ends its segment
        if keep[i].any():
            last = int(np.flatnonzero(keep[i])[-1])
            if not end[pos[i, last]]:
                end[pos[i, last]] = True
                finals[(last, i)] = prep(np.asarray(state.obs)[i:i + 1])[0]
    boot_at = {int(pos[i, s]): o for (s, i), o in finals.items()}
    steps = np.asarray(sorted(boot_at), dtype=np.int64)
    boot = torch.from_numpy(np.stack([boot_at[s] for s in steps])) if boot_at else None
    actions = torch.as_tensor(major(acts)) if box else torch.as_tensor(major(acts), dtype=torch.int64)
    return finish_rollout(policy, cfg, torch.from_numpy(np.ascontiguousarray(major(xs))), actions,
                          torch.from_numpy(major(logps).astype(np.float32)), major(rews), major(terms), end,
                          steps, boot, episodes, lengths, taken, t0)


def next_state_values(policy: ActorCritic, values: torch.Tensor, boot_steps: np.ndarray,
                      boot_obs: torch.Tensor | None) -> torch.Tensor:
    """V(s'_t) for every step t, given V(s_t) = ``values``: V(s_{t+1}) inside the rollout, V of the
    final observation at a truncation or the cut. (At a termination the value is that of the
    next episode's first state, which every return formula multiplies by 0.)"""
    out = torch.zeros_like(values)
    out[:-1] = values[1:]
    if boot_obs is not None:
        out[torch.from_numpy(boot_steps)] = policy.value(boot_obs).to(values.dtype)
    return out


# --------------------------------------------------------------------------- loss and gradient


def minibatch_indices(n: int, minibatches: int, rng: np.random.Generator) -> list[torch.Tensor]:
    """A fresh random split of the rollout into ``minibatches`` parts (one per push)."""
    if minibatches <= 1:
        return [torch.arange(n)]
    return list(torch.from_numpy(rng.permutation(n)).tensor_split(minibatches))


def ppo_loss(policy: ActorCritic, rollout: Rollout, idx: torch.Tensor, cfg: PPOConfig) -> tuple[torch.Tensor, dict[str, float]]:
    """The PPO loss on ``rollout[idx]`` with the policy's current weights."""
    newlogprob, entropy, newvalue = policy.evaluate(rollout.obs[idx], rollout.actions[idx])
    logratio = newlogprob - rollout.logprobs[idx]
    ratio = logratio.exp()
    adv = rollout.advantages[idx]
    if cfg.norm_adv and adv.numel() > 1:
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    pg_loss = torch.max(-adv * ratio, -adv * ratio.clamp(1.0 - cfg.clip_coef, 1.0 + cfg.clip_coef)).mean()
    v_loss = 0.5 * (newvalue - rollout.returns[idx]).pow(2).mean()
    ent = entropy.mean()
    loss = pg_loss - cfg.ent_coef * ent + cfg.vf_coef * v_loss
    with torch.no_grad():
        info = {
            "pg_loss": float(pg_loss),
            "v_loss": float(v_loss),
            "entropy": float(ent),
            "approx_kl": float(((ratio - 1) - logratio).mean()),
            "clipfrac": float(((ratio - 1.0).abs() > cfg.clip_coef).float().mean()),
            "explained_variance": explained_variance(newvalue, rollout.returns[idx]),
        }
    return loss, info


def explained_variance(values: torch.Tensor, returns: torch.Tensor) -> float:
    """1 - Var[returns - values] / Var[returns]: 1 is a perfect critic, 0 no better
    than a constant, negative worse; nan when the returns do not vary."""
    y, v = returns.detach().double(), values.detach().double()
    var_y = float(y.var(correction=0)) if y.numel() > 1 else 0.0
    if var_y == 0.0:
        return math.nan
    return 1.0 - float((y - v).var(correction=0)) / var_y


def compute_gradients(
    policy: ActorCritic, rollout: Rollout, idx: torch.Tensor, cfg: PPOConfig
) -> tuple[float, dict[str, torch.Tensor], dict[str, float]]:
    """(loss value, gradients name -> tensor after global grad-norm clipping, info).

    Leaves the gradients in ``.grad`` as well, so a local optimizer can step on them.
    """
    policy.zero_grad(set_to_none=True)
    loss, info = ppo_loss(policy, rollout, idx, cfg)
    grads, info["grad_norm"] = gradients(policy, loss, cfg.max_grad_norm)
    return float(loss.detach()), grads, info


def gradients(policy: ActorCritic, loss: torch.Tensor, max_grad_norm: float) -> tuple[dict[str, torch.Tensor], float]:
    """Backpropagate ``loss`` (gradients zeroed before it was built), clip the global norm to
    ``max_grad_norm`` and return (name -> gradient copy, norm before clipping). PPO, A3C and
    IMPALA push what this returns."""
    loss.backward()
    norm = float(torch.nn.utils.clip_grad_norm_(policy.parameters(), max_grad_norm))
    grads = {name: p.grad.detach().clone() if p.grad is not None else torch.zeros_like(p)
             for name, p in policy.named_parameters()}
    return grads, norm


# --------------------------------------------------------------------------- the update

#: The per-update diagnostics a worker reports (Prometheus, PushHeader.metrics, TensorBoard).
DIAGNOSTICS = ("approx_kl", "clipfrac", "entropy", "explained_variance", "grad_norm")


@dataclass
class Minibatch:
    """One minibatch update of ``ppo_update``, as handed to the step function."""

    epoch: int
    samples: int                      # minibatch size
    loss: float
    grads: dict[str, torch.Tensor]    # after the global grad-norm clip (also left in ``.grad``)
    info: dict[str, float]            # pg_loss, v_loss and the DIAGNOSTICS

    def diagnostics(self) -> dict[str, float]:
        """The DIAGNOSTICS of this update that are finite (a push carries finite values only)."""
        return finite_diagnostics(self.info)


#: What ``ppo_update`` calls after each gradient: apply it; False stops the update.
Step = Callable[[Minibatch], bool]


@dataclass
class UpdateResult:
    """What ``ppo_update`` did: the losses and diagnostics of the steps it took."""

    steps: int = 0
    finished: bool = True             # False: the step function asked to stop
    losses: list[float] = field(default_factory=list)
    infos: list[dict[str, float]] = field(default_factory=list)

    def mean_diagnostics(self) -> dict[str, float]:
        """Mean of each diagnostic over the updates where it was finite."""
        out = {}
        for name in DIAGNOSTICS:
            xs = [i[name] for i in self.infos if math.isfinite(i.get(name, math.nan))]
            if xs:
                out[name] = float(np.mean(xs))
        return out


def finite_diagnostics(info: dict[str, float]) -> dict[str, float]:
    return {k: float(info[k]) for k in DIAGNOSTICS if k in info and math.isfinite(info[k])}


def optimizer_step(opt: torch.optim.Optimizer) -> Step:
    """The step of single-process PPO and of FedAvg's local epochs: one optimizer
    step on the gradients ``compute_gradients`` left in ``.grad``."""

    def step(mb: Minibatch) -> bool:
        opt.step()
        return True

    return step


def ppo_update(policy: ActorCritic, rollout: Rollout, cfg: PPOConfig, rng: np.random.Generator,
               step: Step) -> UpdateResult:
    """K epochs x M minibatches of PPO on one rollout; ``step`` applies each gradient.

    Each epoch draws a fresh split of the rollout from ``rng``; each minibatch's
    loss and gradient are computed with the policy's weights as the previous
    step left them (a local optimizer step, or the next version pulled from the
    server). One function for every caller keeps the order of random draws, and
    so the runs of a seed, the same.
    """
    result = UpdateResult()
    for epoch in range(cfg.epochs):
        for idx in minibatch_indices(len(rollout), cfg.minibatches, rng):
            loss, grads, info = compute_gradients(policy, rollout, idx, cfg)
            result.steps += 1
            result.losses.append(loss)
            result.infos.append(info)
            if not step(Minibatch(epoch, len(idx), loss, grads, info)):
                result.finished = False
                return result
    return result
