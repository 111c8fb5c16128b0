"""V-trace (Espeholt et al. 2018, IMPALA), as the paper's Background section writes it.

For a segment x_s .. x_{s+n} collected with a behaviour policy mu and learned
with the current policy pi:

    v_s      = V(x_s) + sum_{t=s}^{s+n-1} gamma^{t-s} (prod_{i=s}^{t-1} c_i) delta_t V
    delta_tV = rho_t (r_t + gamma V(x_{t+1}) - V(x_t))
    rho_t    = min(rho_bar, pi(a_t|x_t) / mu(a_t|x_t)),   c_i = min(c_bar, pi(a_i|x_i) / mu(a_i|x_i))

computed backwards with the equivalent recursion
v_s - V(x_s) = delta_s V + gamma c_s (v_{s+1} - V(x_{s+1})). The policy-gradient
advantage is rho_s (r_s + gamma v_{s+1} - V(x_s)).

Episode ends inside a segment: `terminated[t]` means the MDP ended after step t
(no bootstrap: gamma_t = 0); `ends[t]` (terminated or truncated) cuts the trace,
so nothing flows from the next episode into this one. `next_values[t]` is
V(x_{t+1}) for the observation that really followed step t (the final
observation of a truncated episode), which is why it is an input of its own.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class VTrace:
    #: v_s, the value targets (no gradient).
    targets: torch.Tensor
    #: rho_s (r_s + gamma v_{s+1} - V(x_s)), the policy-gradient advantages (no gradient).
    advantages: torch.Tensor
    #: the clipped importance weights rho_t and c_t.
    rhos: torch.Tensor
    cs: torch.Tensor


@torch.no_grad()
def vtrace(log_pi: torch.Tensor, log_mu: torch.Tensor, rewards: torch.Tensor, values: torch.Tensor,
           next_values: torch.Tensor, terminated: torch.Tensor, ends: torch.Tensor, *, gamma: float = 0.99,
           rho_bar: float = 1.0, c_bar: float = 1.0) -> VTrace:
    """V-trace targets and advantages of one segment (1-D tensors of length n, time first)."""
    ratio = torch.exp(log_pi - log_mu)
    rhos = torch.clamp(ratio, max=rho_bar)
    cs = torch.clamp(ratio, max=c_bar)
    discounts = gamma * (1.0 - terminated.to(values.dtype))
    deltas = rhos * (rewards + discounts * next_values - values)
    keep = 1.0 - ends.to(values.dtype)  # the trace stops at every episode end
    n = rewards.shape[0]
    diff = torch.zeros_like(values)  # v_s - V(x_s)
    acc = torch.zeros((), dtype=values.dtype)
    for t in range(n - 1, -1, -1):
        acc = deltas[t] + discounts[t] * cs[t] * keep[t] * acc
        diff[t] = acc
    targets = values + diff
    # v_{s+1}: the target of the next state when it is in the same episode, else V(x_{s+1}).
    v_next = next_values.clone()
    if n > 1:
        v_next[:-1] = next_values[:-1] + keep[:-1] * diff[1:]
    advantages = rhos * (rewards + discounts * v_next - values)
    return VTrace(targets, advantages, rhos, cs)
