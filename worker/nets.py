"""Actor-critic networks of the paper's three sizes.

The paper (Methods, "Neural Network Architecture") gives a small, a medium and
a large network with about 9,000, 45,000 and 750,000 parameters (the count
"varies by environment"). Its small network is described as "a hidden layer with
64 units" with an input-to-hidden block of ``N x 64 x 2``; one hidden layer of
64 would give only ~1.4k parameters on LunarLanderContinuous, so we read the
``x 2`` as two hidden layers of 64 and pick the widths of the other two sizes
so that the counts match the paper's. Actor and critic are separate MLPs with
the same hidden layers (CleanRL's layout):

=========  ======================  ==================================================
``--net``  hidden layers (each)    parameters on LunarLander-v3 continuous (obs 8, act 2)
=========  ======================  ==================================================
small      2 x 64                  9,669   (actor 4,868 incl. 2 log-std, critic 4,801)
medium     4 x 84                  44,609  (actor 22,348, critic 22,261)
large      6 x 272                 748,277 (actor 374,276, critic 374,001)
=========  ======================  ==================================================

(CartPole-v1, obs 4 and 2 discrete actions: 9,155 / 43,935 / 746,099.)

Initialisation follows the PPO implementation details that decide whether it
learns: tanh activations, orthogonal weights with gain sqrt(2) on hidden layers,
0.01 on the policy head and 1.0 on the value head, zero biases, log-std 0.
All of it is drawn from an explicit generator seeded with the RUN seed, so every
worker of a run proposes bit-identical initial weights (whichever proposal the
server takes, the run starts from the same point).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch
from torch import nn

#: Hidden layer widths of the actor and of the critic for each ``--net`` size.
NET_SIZES: dict[str, tuple[int, ...]] = {
    "small": (64, 64),
    "medium": (84,) * 4,
    "large": (272,) * 6,
}


def _mlp(sizes: list[int], out_gain: float, generator: torch.Generator) -> nn.Sequential:
    """tanh MLP with orthogonal init; the last layer gets ``out_gain``."""
    layers: list[nn.Module] = []
    for i, (n_in, n_out) in enumerate(zip(sizes[:-1], sizes[1:])):
        lin = nn.Linear(n_in, n_out)
        last = i == len(sizes) - 2
        nn.init.orthogonal_(lin.weight, gain=out_gain if last else math.sqrt(2.0), generator=generator)
        nn.init.zeros_(lin.bias)
        layers.append(lin)
        if not last:
            layers.append(nn.Tanh())
    return nn.Sequential(*layers)


@dataclass
class PolicyOutput:
    """What one forward pass gives the rollout: sampled actions and their statistics."""

    action: torch.Tensor  # raw sample (not clipped): its log-prob is what PPO's ratio needs
    logprob: torch.Tensor


class ActorCritic(nn.Module):
    """Separate actor and critic MLPs; a Categorical head for Discrete action
    spaces, a diagonal Gaussian with a state-independent log-std for Box ones."""

    def __init__(self, obs_dim: int, action_space: gym.Space, hidden: tuple[int, ...], seed: int) -> None:
        super().__init__()
        gen = torch.Generator().manual_seed(int(seed))
        if isinstance(action_space, gym.spaces.Discrete):
            self.discrete = True
            out = int(action_space.n)
        elif isinstance(action_space, gym.spaces.Box) and len(action_space.shape) == 1:
            self.discrete = False
            out = int(action_space.shape[0])
        else:
            raise ValueError(f"unsupported action space {action_space!r} (Discrete or 1-D Box only)")
        self.obs_dim = int(obs_dim)
        self.act_dim = out
        self.actor = _mlp([obs_dim, *hidden, out], 0.01, gen)
        self.critic = _mlp([obs_dim, *hidden, 1], 1.0, gen)
        if not self.discrete:
            self.actor_logstd = nn.Parameter(torch.zeros(out))

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        return self.critic(obs).squeeze(-1)

    def distribution(self, obs: torch.Tensor) -> torch.distributions.Distribution:
        out = self.actor(obs)
        if self.discrete:
            return torch.distributions.Categorical(logits=out)
        return torch.distributions.Normal(out, self.actor_logstd.exp().expand_as(out))

    def evaluate(self, obs: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(log-prob of ``actions``, entropy, value) under the current weights (for the loss)."""
        dist = self.distribution(obs)
        if self.discrete:
            logprob, entropy = dist.log_prob(actions.long()), dist.entropy()
        else:
            logprob, entropy = dist.log_prob(actions).sum(-1), dist.entropy().sum(-1)
        return logprob, entropy, self.value(obs)

    @torch.no_grad()
    def act(self, obs: torch.Tensor, generator: torch.Generator) -> PolicyOutput:
        """Sample actions with an explicit generator, so that a worker's rollouts
        depend only on its seed and the weights it pulled (reproducible runs).
        The critic is not evaluated here: the rollout computes all values in one
        batched forward pass at its end."""
        out = self.actor(obs)
        if self.discrete:
            logp_all = torch.log_softmax(out, dim=-1)
            action = torch.multinomial(logp_all.exp(), 1, generator=generator).squeeze(-1)
            logprob = logp_all.gather(-1, action.unsqueeze(-1)).squeeze(-1)
        else:
            std = self.actor_logstd.exp()
            noise = torch.randn(out.shape, generator=generator)
            action = out + std * noise
            # log N(a; mu, std) summed over the action dims
            logprob = (-0.5 * noise.pow(2) - self.actor_logstd - 0.5 * math.log(2 * math.pi)).sum(-1)
        return PolicyOutput(action=action, logprob=logprob)


def space_dims(observation_space: gym.Space) -> int:
    if not isinstance(observation_space, gym.spaces.Box):
        raise ValueError(f"unsupported observation space {observation_space!r} (Box only)")
    return int(np.prod(observation_space.shape))


def build_policy(size: str, observation_space: gym.Space, action_space: gym.Space, seed: int) -> ActorCritic:
    """The ``--net`` network for an environment, initialised from ``seed`` (the RUN seed)."""
    if size not in NET_SIZES:
        raise ValueError(f"unknown net size {size!r}; choose from {sorted(NET_SIZES)}")
    return ActorCritic(space_dims(observation_space), action_space, NET_SIZES[size], seed)


def parameter_count(module: nn.Module) -> int:
    """Number of trainable scalars (what the paper's sizes count)."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)
