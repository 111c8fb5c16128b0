"""IMPALA's learning step on a parameter server (Espeholt et al. 2018), with V-trace (vtrace.py).

IMPALA splits actors from a central learner: actors act with whatever weights they
last received and send trajectories; the learner corrects for that lag with V-trace
and steps. rlps keeps the parameter server as the only holder of the weights, so the
learner's work moves into the worker, and the server applies every push at once
(``--mode async``):

    behaviour = pull the latest weights
    repeat:
        act n steps with `behaviour`, recording mu(a_t|x_t)   (ppo.collect_rollout)
        current = pull the latest weights                       (other workers may have pushed)
        V-trace targets v_s and advantages rho_s (r_s + gamma v_{s+1} - V(x_s)) under `current`
        gradient at `current` of
            -mean(log pi(a_s|x_s) * advantage) + vf_coef * 0.5 * mean((v_s - V(x_s))^2) - ent_coef * H
        behaviour = exchange(current.version, gradient)       # applied at once; the latest weights

This is a variant of the original, and says so: trajectories do not travel, gradients
do; the policy lag V-trace corrects is the number of versions released between the
behaviour pull and the current pull (0 with a single worker: then it is on-policy,
and V-trace is the n-step return). The gradient is computed at the latest weights,
so its own staleness on arrival is only the time of one backward pass.
"""

from __future__ import annotations

import torch

from rlps.worker.nets import ActorCritic
from rlps.worker.ppo import Minibatch, PPOConfig, Rollout, explained_variance, gradients, next_state_values
from rlps.worker.vtrace import vtrace


def impala_update(policy: ActorCritic, segment: Rollout, cfg: PPOConfig, *, rho_bar: float = 1.0,
                  c_bar: float = 1.0) -> Minibatch:
    """Loss and clipped gradient of one segment at the policy's current weights, with V-trace
    against the behaviour log-probs the segment recorded (``segment.logprobs``). The info has
    entropy, explained_variance and grad_norm, plus approx_kl (behaviour to current, CleanRL's
    estimator) and clipfrac (the share of steps whose ratio rho_bar clipped)."""
    policy.zero_grad(set_to_none=True)
    log_pi, entropy, values = policy.evaluate(segment.obs, segment.actions)
    with torch.no_grad():
        next_values = next_state_values(policy, values.detach(), segment.boot_steps, segment.boot_obs)
        log_mu = segment.logprobs.to(values.dtype)
        vt = vtrace(log_pi.detach(), log_mu, torch.from_numpy(segment.rewards).to(values.dtype), values.detach(),
                    next_values, torch.from_numpy(segment.terminated), torch.from_numpy(segment.ends),
                    gamma=cfg.gamma, rho_bar=rho_bar, c_bar=c_bar)
    pg_loss = -(log_pi * vt.advantages).mean()
    v_loss = 0.5 * (vt.targets - values).pow(2).mean()
    ent = entropy.mean()
    loss = pg_loss + cfg.vf_coef * v_loss - cfg.ent_coef * ent
    grads, grad_norm = gradients(policy, loss, cfg.max_grad_norm)
    with torch.no_grad():
        logratio = log_pi.detach() - log_mu
        info = {"pg_loss": float(pg_loss.detach()), "v_loss": float(v_loss.detach()), "entropy": float(ent.detach()),
                "explained_variance": explained_variance(values, vt.targets), "grad_norm": grad_norm,
                "approx_kl": float(((logratio.exp() - 1) - logratio).mean()),
                "clipfrac": float((logratio.exp() > rho_bar * (1 + 1e-6)).float().mean())}  # not float noise
    return Minibatch(0, len(segment), float(loss.detach()), grads, info)
