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

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from rlps.worker.config import NET_SIZES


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

    def sampler(self) -> "NumpyActor":
        """The per-step action sampler of the rollout (see NumpyActor)."""
        return NumpyActor(self)


class NumpyActor:
    """Samples one action per env step with a NumPy forward pass of the actor.

    Why NumPy: for networks this small a torch call costs more than the env
    step. bench/bench_worker.py measured CartPole + small net at ~15k steps/s
    with a torch forward and sampling per step, ~50k steps/s with this one
    (torch.multinomial alone is ~50 us a call). The arrays are views of the
    torch parameters (shared memory), so weights loaded or stepped in place on
    the module are seen here at once. Sampling uses an explicit NumPy
    generator, so a worker's rollouts depend only on its seed and the weights it
    pulled. The log-prob is the one ``ActorCritic.evaluate`` computes (float32
    rounding aside).
    """

    def __init__(self, policy: ActorCritic) -> None:
        linears = [m for m in policy.actor if isinstance(m, nn.Linear)]
        self.layers = [(m.weight.detach().numpy(), m.bias.detach().numpy()) for m in linears]
        self.discrete = policy.discrete
        self.logstd = None if policy.discrete else policy.actor_logstd.detach().numpy()

    def __call__(self, obs: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray | int, float]:
        """(raw action, its log-prob) for one float32 observation."""
        h = obs
        for w, b in self.layers[:-1]:
            h = np.tanh(w @ h + b)
        w, b = self.layers[-1]
        out = w @ h + b
        if self.discrete:
            z = out - out.max()
            cdf = np.cumsum(np.exp(z))
            a = min(int(np.searchsorted(cdf, rng.random() * cdf[-1], side="right")), len(out) - 1)
            return a, float(z[a]) - math.log(float(cdf[-1]))
        noise = rng.standard_normal(out.shape[0]).astype(np.float32)
        action = out + np.exp(self.logstd) * noise
        logp = float(np.sum(-0.5 * noise.astype(np.float64) ** 2 - self.logstd - 0.5 * math.log(2 * math.pi)))
        return action, logp


    def forward(self, obs: np.ndarray) -> np.ndarray:
        """The actor's output (logits or Gaussian means) for a batch [N, obs_dim] of observations."""
        h = obs
        for w, b in self.layers[:-1]:
            h = np.tanh(h @ w.T + b)
        w, b = self.layers[-1]
        return h @ w.T + b

    def batch(self, obs: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """(raw actions [N] or [N, act_dim], their log-probs [N] float64) for N observations at once:
        one forward for all of a worker's environments."""
        out = self.forward(obs)
        if self.discrete:
            z = out - out.max(axis=1, keepdims=True)
            cdf = np.cumsum(np.exp(z), axis=1)
            u = rng.random(out.shape[0]) * cdf[:, -1]
            a = np.minimum((cdf <= u[:, None]).sum(axis=1), out.shape[1] - 1)
            return a, z[np.arange(len(a)), a].astype(np.float64) - np.log(cdf[:, -1].astype(np.float64))
        noise = rng.standard_normal(out.shape).astype(np.float32)
        action = out + np.exp(self.logstd) * noise
        logp = np.sum(-0.5 * noise.astype(np.float64) ** 2 - self.logstd - 0.5 * math.log(2 * math.pi), axis=1)
        return action, logp

    def mode(self, obs: np.ndarray) -> np.ndarray:
        """The deterministic actions of an evaluation: the most likely (Discrete) or the mean (Box)."""
        out = self.forward(obs)
        return out.argmax(axis=1) if self.discrete else out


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
