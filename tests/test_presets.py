"""Presets and vector environments: the paper's settings pinned bit for bit, the tuned ones
resolved by environment family, and the vector rollout's autoreset and bootstrap rules on
real gymnasium vector envs."""

from __future__ import annotations

import hashlib

import gymnasium as gym
import numpy as np
import pytest
import torch

from rlps.cli import build_parser
from rlps.cli.flags import BARRIER
from rlps.worker.envs import ObsNorm, make_envs
from rlps.worker.nets import ActorCritic, build_policy
from rlps.worker.ppo import PPOConfig, VectorState, collect_rollout, compute_gae
from rlps.worker.presets import PAPER, resolve
from test_worker import final_weights, run_workers


def parse(*argv: str):
    p, _ = build_parser(list(argv), argv[0])
    return p.parse_args(list(argv))


def digest(tensors: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for name in sorted(tensors):
        h.update(name.encode())
        h.update(np.ascontiguousarray(tensors[name]).tobytes())
    return h.hexdigest()


# Taken on the code before presets and vector envs existed (commit 55d7159): 2 workers,
# run seed 5, L-Weighted, 12 rounds of the paper's PPO (one env, >= 2 episodes and 2000
# steps, K = 10 full-batch epochs, the server's Adam at 5e-3).
PINNED = {
    "CartPole-v1": ({}, "off", "2d39a89e7f43914bef378559d41c2b566b52a52d5c2be5fa26590feb0f38b414"),
    "LunarLander-v3": ({"continuous": True}, "on", "4d37a1e08a8eb5366e4b2cba137d79c11f2208ead880160f5a72496b7c5b9056"),
}


def test_the_paper_preset_is_the_flags_defaults(monkeypatch):
    for k in [k for k in __import__("os").environ if k.startswith("RLPS_")]:
        monkeypatch.delenv(k)
    paper, worker, defaults = parse("train", "--preset", "paper"), parse("worker"), PPOConfig()
    for dest, value in PAPER.values.items():
        assert getattr(paper, dest) == value, dest
        if dest != "lr":  # the worker's --local-lr is FedAvg's, not the server's --lr
            assert getattr(worker, dest) == value, dest
            assert getattr(defaults, dest, value) == value, dest
    assert paper.lr == next(f.default for f in BARRIER.flags if f.flag == "--lr")


@pytest.mark.parametrize("env_id", sorted(PINNED))
def test_the_paper_preset_gives_the_pinned_weights(make_server, env_id):
    kwargs, obs_norm, pinned = PINNED[env_id]
    s = make_server(workers=2, aggregator="l-weighted", seed=5, barrier_timeout=60)
    run_workers(s, 2, env_id=env_id, env_kwargs=kwargs, obs_norm=obs_norm, max_rounds=12,
                ppo=dict(vars(PPOConfig())))
    assert digest(final_weights(s, 12)) == pinned


def test_tuned_presets_follow_the_env_family_and_every_flag_given_wins(monkeypatch, tmp_path):
    for k in [k for k in __import__("os").environ if k.startswith("RLPS_")]:
        monkeypatch.delenv(k)
    a = parse("train", "--workers", "1")
    assert (a.preset, a.envs, a.min_steps, a.min_episodes, a.epochs, a.lr) == ("tuned", 16, 512, 0, 5, 3e-3)
    # the run's environments and rollout are split over the workers; a minibatch keeps its size
    ll = parse("train", "--env", "LunarLander-v3", "--epochs", "7", "--workers", "1")
    assert (ll.envs, ll.min_steps, ll.minibatches, ll.epochs, ll.gamma, ll.ent_coef) == (
        16, 16384, 256, 7, 0.999, 0.01)
    ll2 = parse("train", "--env", "LunarLander-v3", "--workers", "2")
    assert (ll2.envs, ll2.min_steps, ll2.minibatches) == (8, 8192, 128)
    cp2 = parse("train", "--workers", "2")
    assert (cp2.envs, cp2.min_steps, cp2.minibatches) == (8, 256, 1)  # a full batch stays one minibatch
    cp = parse("train", "--workers", "2", "--envs", "16")  # --envs given: per worker, the steps follow it
    assert (cp.envs, cp.min_steps) == (16, 512)
    assert parse("train", "--preset", "paper", "--workers", "2").min_steps == 2000  # the paper's is per worker
    assert resolve("tuned", "HalfCheetah-v5").family == "mujoco"
    assert resolve("tuned", "Acrobot-v1").family == "default"
    assert parse("train", "--preset", "lunarlander", "--workers", "1").min_steps == 16 * 1024  # by name, any env
    monkeypatch.setenv("RLPS_LR", "0.01")  # the environment wins over the preset ...
    assert parse("train").lr == 0.01 and parse("train").workers == 4
    cfg = tmp_path / "run.toml"
    cfg.write_text('lr = 0.02\npreset = "paper"\n')
    c = parse("train", "--config", str(cfg))  # ... and a config file over both
    assert (c.preset, c.lr, c.envs, c.min_steps) == ("paper", 0.02, 1, 2000)
    assert parse("train", "--config", str(cfg), "--preset", "cartpole").envs == 4  # the command line over all
    a3c = parse("train", "--algo", "a3c")  # the tuned presets are PPO's
    assert (a3c.envs, a3c.min_steps, a3c.epochs) == (1, 2000, 10)
    w = parse("worker", "--preset", "tuned", "--env", "LunarLander-v3")
    assert (w.envs, w.minibatches) == (16, 256)  # a worker alone takes the run's values


# --------------------------------------------------------------------------- vector rollouts


class Corridor(gym.Env):
    """Observation = steps taken in the episode; reward 1 a step. Ends by termination after
    ``length`` steps, unless the time limit (``limit``) truncates it first."""

    observation_space = gym.spaces.Box(0, 1000, (1,), np.float32)
    action_space = gym.spaces.Discrete(2)

    def __init__(self, length: int):
        self.length, self.t = length, 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.array([0.0], np.float32), {}

    def step(self, action):
        self.t += 1
        return np.array([float(self.t)], np.float32), 1.0, self.t >= self.length, False, {}


def corridors(lengths: list[int], limit: int) -> gym.vector.VectorEnv:
    return gym.vector.SyncVectorEnv([lambda n=n: gym.wrappers.TimeLimit(Corridor(n), limit) for n in lengths])


def test_vector_rollout_leaves_out_the_autoreset_step_and_bootstraps_only_truncations():
    # env 0 terminates every 3 steps, env 1 is truncated every 4 (limit 4 < its length 10)
    envs = corridors([3, 10], limit=4)
    policy = ActorCritic(1, envs.single_action_space, (8,), seed=0)
    cfg = PPOConfig(envs=2, min_steps=20, min_episodes=0)
    ro = collect_rollout(policy, VectorState.start(envs, 0), cfg, np.random.default_rng(0))
    obs = ro.obs[:, 0].numpy()
    assert ro.env_steps == len(ro) >= 20
    # every transition has reward 1 (the reset step's reward 0 is never stored) and starts from
    # a state inside an episode (never from a final observation)
    assert np.all(ro.rewards == 1.0)
    # env-major: env 0's transitions, then env 1's; each env's own sequence is 0,1,2,0,1,2,... / 0..3,0..3
    cut = len(ro) // 2
    env0, env1 = obs[:cut], obs[cut:]
    assert list(env0) == [i % 3 for i in range(cut)]
    assert list(env1) == [i % 4 for i in range(len(ro) - cut)]
    term0, term1 = ro.terminated[:cut], ro.terminated[cut:]
    assert list(np.flatnonzero(term0)) == [i for i in range(cut) if i % 3 == 2]
    assert not term1.any()  # env 1 never terminates: every end of it is a truncation or the cut
    # truncations and the cut bootstrap from V(final observation); terminations from nothing
    boot = dict(zip(ro.boot_steps.tolist(), ro.boot_obs[:, 0].tolist()))
    for i in range(cut, len(ro)):
        if ro.ends[i]:
            assert boot[i] == (4.0 if obs[i] == 3 else obs[i] + 1)
    assert all(i not in boot for i in np.flatnonzero(term0))
    assert ro.ends[cut - 1] and ro.ends[-1]  # each env's last transition ends its segment
    # GAE from the stored pieces agrees with the recursion computed here by hand
    with torch.no_grad():
        v = policy.value(ro.obs).double().numpy()
        vb = {i: float(policy.value(torch.tensor([[o]], dtype=torch.float32))) for i, o in boot.items()}
    nxt = np.array([vb.get(i, v[i + 1] if i + 1 < len(v) else 0.0) for i in range(len(v))])
    adv, _ = compute_gae(ro.rewards, v, nxt, ro.terminated, ro.ends, cfg.gamma, cfg.gae_lambda)
    np.testing.assert_allclose(ro.advantages.numpy(), adv, rtol=1e-5, atol=1e-5)
    last = len(ro) - 1
    expected_tail = 1.0 + cfg.gamma * vb[last] - v[last]
    assert ro.advantages[last].item() == pytest.approx(expected_tail, rel=1e-4, abs=1e-4)
    # episodes: env 0's of length 3 (return 3), env 1's truncated at 4 (return 4)
    assert sorted(set(ro.episode_lengths)) == [3, 4] and sorted(set(ro.episode_returns)) == [3.0, 4.0]


def test_vector_rollout_episodes_continue_across_rollouts_and_the_rule_counts_all_envs():
    envs = corridors([5, 5, 5], limit=100)
    policy = ActorCritic(1, envs.single_action_space, (8,), seed=0)
    state = VectorState.start(envs, 0)
    rng = np.random.default_rng(0)
    a = collect_rollout(policy, state, PPOConfig(envs=3, min_steps=6, min_episodes=0), rng)
    assert a.env_steps == 6 and a.episode_returns == []  # 2 steps each, no episode over yet
    b = collect_rollout(policy, state, PPOConfig(envs=3, min_steps=1, min_episodes=3), rng)
    assert b.episode_returns == [5.0, 5.0, 5.0]  # the episodes begun in the first rollout, whole
    assert b.env_steps == 9 and list(b.obs[:3, 0].numpy()) == [2.0, 3.0, 4.0]


def test_vector_rollout_statistics_count_every_transition_once():
    envs = make_envs("CartPole-v1", {}, 4)
    norm = ObsNorm(4)
    policy = build_policy("small", envs.single_observation_space, envs.single_action_space, 0)
    ro = collect_rollout(policy, VectorState.start(envs, 3), PPOConfig(envs=4, min_steps=300, min_episodes=2),
                         np.random.default_rng(1), norm)
    assert norm.d_count[0] == ro.env_steps == len(ro) and len(ro.episode_returns) >= 2
    inc = norm.increments()
    norm.fold()
    assert np.allclose(norm.sum, inc["obs_norm.sum"])


@pytest.mark.parametrize("env_id,kwargs", [("CartPole-v1", {}), ("LunarLander-v3", {"continuous": True})])
def test_batched_sampler_log_probs_are_the_policys(env_id, kwargs):
    envs = make_envs(env_id, kwargs, 5)
    policy = build_policy("small", envs.single_observation_space, envs.single_action_space, 2)
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(0.3 * torch.randn_like(p))  # away from the near-uniform initial policy
    obs, _ = envs.reset(seed=0)
    x = obs.astype(np.float32)
    actions, logp = policy.sampler().batch(x, np.random.default_rng(0))
    want, _, _ = policy.evaluate(torch.from_numpy(x), torch.as_tensor(actions))
    np.testing.assert_allclose(logp, want.detach().numpy(), rtol=1e-4, atol=1e-4)
    mode = policy.sampler().mode(x)
    out = policy.actor(torch.from_numpy(x)).detach().numpy()
    assert np.array_equal(mode, out.argmax(1)) if policy.discrete else np.allclose(mode, out, atol=1e-5)


def test_the_docs_show_the_presets_table_of_the_code():
    from pathlib import Path

    from rlps.worker.presets import table

    text = (Path(__file__).parents[1] / "docs" / "training.md").read_text()
    block = text.split("<!-- presets table: rlps train --help -->\n```\n", 1)[1].split("```", 1)[0]
    assert block.strip() == table().split("\n\n")[0].strip()


def test_async_vector_envs_collect_the_same_rollout_as_sync():
    """--vector async steps each env in a subprocess of its own: same seeds, same rollout."""
    def rollout(mode: str):
        envs = make_envs("LunarLander-v3", {"continuous": True}, 3, mode)
        try:
            policy = build_policy("small", envs.single_observation_space, envs.single_action_space, 4)
            cfg = PPOConfig(envs=3, min_steps=300, min_episodes=1)
            return collect_rollout(policy, VectorState.start(envs, 9), cfg, np.random.default_rng(2))
        finally:
            envs.close()

    a, b = rollout("sync"), rollout("async")
    assert len(a) == len(b) and a.episode_returns == b.episode_returns
    assert torch.equal(a.obs, b.obs) and torch.equal(a.actions, b.actions) and np.array_equal(a.rewards, b.rewards)
