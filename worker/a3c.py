"""A3C's n-step advantage actor-critic loss (Mnih et al. 2016), the paper's A3C equation.

The paper writes the policy update as
    grad log pi(a_t|s_t; theta') (R_t - V(s_t; theta_v)) + beta grad H(pi(s_t; theta'))
with R_t the n-step return. As a loss to minimise over one segment of n steps:

    R_t   = r_t + gamma R_{t+1},  R_{t+n} = V(s_{t+n}) (0 after a terminal step)
    loss  = mean_t [ -log pi(a_t|s_t) (R_t - V(s_t)).detach()
                     + vf_coef (R_t - V(s_t))^2 / 2
                     - beta H(pi(s_t)) ]

Episode ends inside the segment restart the recursion: a terminal step bootstraps
nothing, a truncated one bootstraps from V of its final observation.

What ``rlps worker --algo a3c`` does with this file (the paper's A3C: one push per
segment, no barrier; the server runs ``--mode async`` and steps on every push):

    w = pull the latest weights
    repeat:
        collect n steps with w (a Rollout cut after ``--n-steps`` steps: ppo.collect_rollout)
        gradient of a3c_loss at w (``a3c_update``), global-norm clipped
        w = exchange(w.version, gradient)      # applied at once; returns the latest weights

The gradient is taken at the weights the segment was collected with, as in A3C's
thread-local copy; other workers' pushes since then make it stale by the
difference between the pushed version and the latest (``rlps_push_staleness``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from rlps.worker.nets import ActorCritic
from rlps.worker.ppo import Minibatch, PPOConfig, Rollout, explained_variance, gradients, next_state_values


@torch.no_grad()
def n_step_returns(rewards: torch.Tensor, next_values: torch.Tensor, terminated: torch.Tensor,
                   ends: torch.Tensor, gamma: float) -> torch.Tensor:
    """R_t for one segment (1-D, time first); `next_values[t]` is V of the observation after step t."""
    out = torch.empty_like(rewards)
    running = torch.zeros((), dtype=rewards.dtype)
    for t in range(rewards.shape[0] - 1, -1, -1):
        if ends[t] or t == rewards.shape[0] - 1:  # the recursion restarts from this step's bootstrap
            running = torch.zeros((), dtype=rewards.dtype) if terminated[t] else next_values[t]
        running = rewards[t] + gamma * running
        out[t] = running
    return out


@dataclass
class A3CLoss:
    loss: torch.Tensor
    policy_loss: torch.Tensor
    value_loss: torch.Tensor
    entropy: torch.Tensor


def a3c_loss(logprob: torch.Tensor, entropy: torch.Tensor, values: torch.Tensor, returns: torch.Tensor, *,
             beta: float = 0.01, vf_coef: float = 0.5) -> A3CLoss:
    """The loss of one segment from the current policy's log pi(a_t|s_t), H(pi(s_t)) and V(s_t)."""
    advantages = (returns - values).detach()
    policy_loss = -(logprob * advantages).mean()
    value_loss = 0.5 * ((returns - values) ** 2).mean()
    ent = entropy.mean()
    return A3CLoss(policy_loss + vf_coef * value_loss - beta * ent, policy_loss, value_loss, ent)


def a3c_update(policy: ActorCritic, segment: Rollout, cfg: PPOConfig) -> Minibatch:
    """Loss and clipped gradient of one n-step segment at the policy's current weights (the
    ones that collected it). Uses cfg's gamma, vf_coef, ent_coef (beta) and max_grad_norm;
    the info carries the diagnostics a push reports (entropy, explained_variance, grad_norm)."""
    policy.zero_grad(set_to_none=True)
    logprob, entropy, values = policy.evaluate(segment.obs, segment.actions)
    with torch.no_grad():
        next_values = next_state_values(policy, values.detach(), segment.boot_steps, segment.boot_obs)
    returns = n_step_returns(torch.from_numpy(segment.rewards).to(values.dtype), next_values,
                             torch.from_numpy(segment.terminated), torch.from_numpy(segment.ends), cfg.gamma)
    parts = a3c_loss(logprob, entropy, values, returns, beta=cfg.ent_coef, vf_coef=cfg.vf_coef)
    grads, grad_norm = gradients(policy, parts.loss, cfg.max_grad_norm)
    info = {"pg_loss": float(parts.policy_loss.detach()), "v_loss": float(parts.value_loss.detach()),
            "entropy": float(parts.entropy.detach()),
            "explained_variance": explained_variance(values, returns), "grad_norm": grad_norm}
    return Minibatch(0, len(segment), float(parts.loss.detach()), grads, info)
