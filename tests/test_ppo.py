"""The PPO algorithm parts of the worker, on real gymnasium environments (no server)."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch

from rlps.worker.envs import OBS_NORM_COUNT, OBS_NORM_SUM, OBS_NORM_SUMSQ, ObsNorm, is_mujoco, make_env
from rlps.worker.local import train_local
from rlps.worker.nets import NET_SIZES, build_policy, parameter_count
from rlps.worker.ppo import (
    DIAGNOSTICS,
    EnvState,
    PPOConfig,
    collect_rollout,
    compute_gae,
    compute_gradients,
    explained_variance,
    minibatch_indices,
    optimizer_step,
    ppo_update,
)


@pytest.fixture(scope="module")
def lunar():
    env = make_env("LunarLander-v3", {"continuous": True}, seed=0)
    yield env
    env.close()


@pytest.fixture(scope="module")
def cartpole():
    env = make_env("CartPole-v1", {}, seed=0)
    yield env
    env.close()


# ------------------------------------------------------------------ networks


def test_parameter_counts_match_the_paper_on_lunarlander_continuous(lunar):
    counts = {s: parameter_count(build_policy(s, lunar.observation_space, lunar.action_space, 0)) for s in NET_SIZES}
    assert counts == {"small": 9_669, "medium": 44_609, "large": 748_277}
    # the paper: "approximations of 9,000 ..., 45,000 ... and 750,000"
    for size, paper in (("small", 9_000), ("medium", 45_000), ("large", 750_000)):
        assert abs(counts[size] - paper) / paper < 0.08
    p = build_policy("medium", lunar.observation_space, lunar.action_space, 0)
    hidden = [m for m in p.actor if isinstance(m, torch.nn.Linear)][:-1]
    assert len(hidden) == 4 and all(m.out_features == 84 for m in hidden)
    p = build_policy("large", lunar.observation_space, lunar.action_space, 0)
    assert len([m for m in p.critic if isinstance(m, torch.nn.Linear)]) == 7  # six hidden + value head


def _sample(p, obs: torch.Tensor, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Actions and log-probs of the rollout's per-step sampler, for a batch of observations."""
    actor, rng = p.sampler(), np.random.default_rng(seed)
    out = [actor(o, rng) for o in obs.numpy()]
    return torch.as_tensor(np.array([a for a, _ in out])), torch.tensor([lp for _, lp in out], dtype=torch.float32)


def test_discrete_head_is_categorical(cartpole):
    p = build_policy("small", cartpole.observation_space, cartpole.action_space, 0)
    obs = torch.randn(400, 4)
    assert isinstance(p.distribution(obs), torch.distributions.Categorical)
    actions, logprobs = _sample(p, obs)
    assert actions.dtype == torch.int64 and set(actions.tolist()) == {0, 1}
    logp, ent, v = p.evaluate(obs, actions)
    torch.testing.assert_close(logp, logprobs, rtol=1e-5, atol=1e-5)  # the sampler's log-prob is the loss's
    assert torch.all(ent <= math.log(2) + 1e-6)
    # sampling follows the policy: skew the logits and count
    with torch.no_grad():
        p.actor[-1].bias.copy_(torch.tensor([0.0, math.log(3.0)]))  # P(1) ~ 0.75, seen by the sampler at once
    actions, _ = _sample(p, torch.zeros(4000, 4))
    assert abs(actions.float().mean().item() - 0.75) < 0.03


def test_continuous_head_is_gaussian_with_state_independent_log_std(lunar):
    p = build_policy("small", lunar.observation_space, lunar.action_space, 0)
    assert p.actor_logstd.shape == (2,) and torch.all(p.actor_logstd == 0)
    obs = torch.randn(2000, 8)
    d = p.distribution(obs)
    assert isinstance(d, torch.distributions.Normal)
    torch.testing.assert_close(d.scale, torch.ones(2000, 2))  # same std for every state
    actions, logprobs = _sample(p, obs)
    assert actions.shape == (2000, 2)
    logp, _, _ = p.evaluate(obs, actions)
    torch.testing.assert_close(logp, logprobs, rtol=1e-5, atol=1e-5)
    noise = actions - d.mean
    assert abs(noise.std().item() - 1.0) < 0.05 and abs(noise.mean().item()) < 0.05


class _RecordActions(gym.ActionWrapper):
    """Records what actually reaches the environment."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.seen: list[np.ndarray] = []

    def action(self, action):
        self.seen.append(np.array(action))
        return action


def test_actions_are_clipped_for_the_env_but_stored_raw():
    env = _RecordActions(gym.make("LunarLander-v3", continuous=True))
    env.reset(seed=0)
    p = build_policy("small", env.observation_space, env.action_space, 0)
    with torch.no_grad():
        p.actor_logstd.fill_(1.0)  # std e: many samples fall outside [-1, 1]
    cfg = PPOConfig(min_steps=200, min_episodes=0)
    ro = collect_rollout(p, EnvState(env=env, obs=env.reset(seed=0)[0]), cfg, np.random.default_rng(0))
    seen = np.stack(env.seen)
    assert np.abs(ro.actions.numpy()).max() > 1.5  # raw samples kept for the log-prob
    assert np.abs(seen).max() <= 1.0  # the env only ever got clipped actions
    np.testing.assert_allclose(seen, np.clip(ro.actions.numpy(), -1, 1))
    logp, _, _ = p.evaluate(ro.obs, ro.actions)
    torch.testing.assert_close(logp, ro.logprobs, rtol=1e-4, atol=1e-4)
    env.close()


def test_initialisation_is_deterministic_from_the_seed(lunar):
    def weights(seed: int, global_seed: int) -> dict[str, torch.Tensor]:
        torch.manual_seed(global_seed)  # must not matter: init uses its own generator
        return build_policy("small", lunar.observation_space, lunar.action_space, seed).state_dict()

    a, b, c = weights(7, 1), weights(7, 2), weights(8, 1)
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert any(not torch.equal(a[k], c[k]) for k in a if k.endswith("weight"))
    # orthogonal init with the PPO gains, zero biases
    w = a["actor.0.weight"]  # 64 x 8: orthonormal columns times sqrt(2)
    torch.testing.assert_close(w.T @ w, 2.0 * torch.eye(8), rtol=1e-4, atol=1e-4)
    head = a["actor.4.weight"]  # 2 x 64: orthonormal rows times 0.01
    torch.testing.assert_close(head @ head.T, 1e-4 * torch.eye(2), rtol=1e-3, atol=1e-7)
    vhead = a["critic.4.weight"]  # 1 x 64: unit norm
    assert abs(float(vhead.norm()) - 1.0) < 1e-5
    assert all(torch.all(a[k] == 0) for k in a if k.endswith("bias"))


# ------------------------------------------------------------------ GAE and the rollout


def test_gae_termination_does_not_bootstrap_truncation_does():
    # t0 -> t1 terminates; t2 -> t3 is truncated with V(final obs) = 2.0
    gamma, lam = 0.9, 0.5
    rewards = np.ones(4)
    values = np.array([0.5, 0.6, 0.7, 0.8])
    next_values = np.array([0.6, 5.0, 0.8, 2.0])  # 5.0 after a termination must be ignored
    terminated = np.array([False, True, False, False])
    ends = np.array([False, True, False, True])
    adv, ret = compute_gae(rewards, values, next_values, terminated, ends, gamma, lam)
    # by hand: d3 = 1 + .9*2 - .8 = 2.0; A2 = (1 + .9*.8 - .7) + .45*2.0 = 1.92
    #          d1 = 1 - .6 = 0.4 (no bootstrap, no carry); A0 = (1 + .9*.6 - .5) + .45*.4 = 1.22
    np.testing.assert_allclose(adv, [1.22, 0.4, 1.92, 2.0])
    np.testing.assert_allclose(ret, [1.72, 1.0, 2.62, 2.8])
    # the same last step as a termination: no bootstrap
    adv_t, _ = compute_gae(rewards, values, next_values, terminated, ends | True, gamma, lam)
    adv_term, _ = compute_gae(rewards, values, next_values, np.array([False, True, False, True]), ends, gamma, lam)
    np.testing.assert_allclose(adv_term, [1.22, 0.4, 1.02 + 0.45 * 0.2, 0.2])
    assert adv_t[2] == pytest.approx(1.02)  # an end stops the recursion


def test_rollout_bootstraps_truncated_steps_from_v_of_the_final_obs():
    env = make_env("CartPole-v1", {"max_episode_steps": 15}, seed=3)
    p = build_policy("small", env.observation_space, env.action_space, 0)
    with torch.no_grad():  # a value function that is far from zero, so bootstraps are visible
        p.critic[-1].bias.fill_(10.0)
    cfg = PPOConfig(min_steps=300, min_episodes=2, gamma=0.99, gae_lambda=0.95)
    ro = collect_rollout(p, EnvState.start(env), cfg, np.random.default_rng(0))
    v = ro.values.double().numpy()
    adv = ro.advantages.double().numpy()
    trunc = ro.ends & ~ro.terminated
    term = ro.terminated
    assert term.any() and trunc.any()
    # termination: A_t = r_t - V(s_t) exactly
    np.testing.assert_allclose(adv[term], 1.0 - v[term], rtol=1e-5, atol=1e-4)
    # truncation (time limit or the cut): A_t = r_t + gamma * V(final obs) - V(s_t), V(final) ~ 10
    boot = (adv[trunc] - 1.0 + v[trunc]) / cfg.gamma
    assert np.all(boot > 9.0)
    env.close()


@pytest.mark.parametrize("min_steps,min_episodes", [(2000, 2), (10, 3)])
def test_rollout_rule_whichever_happens_last(cartpole, min_steps, min_episodes):
    p = build_policy("small", cartpole.observation_space, cartpole.action_space, 0)
    cfg = PPOConfig(min_steps=min_steps, min_episodes=min_episodes)
    state = EnvState.start(cartpole)
    ro = collect_rollout(p, state, cfg, np.random.default_rng(0))
    assert ro.env_steps >= min_steps and len(ro.episode_returns) >= min_episodes
    assert len(ro) == ro.env_steps == ro.advantages.shape[0]
    if min_steps == 2000:  # short random episodes: the step count is reached last
        assert ro.env_steps == 2000
        assert len(ro.episode_returns) > 2
    else:  # episodes (~20 steps) are reached last: stop at the end of the 3rd
        assert ro.env_steps > 10 and len(ro.episode_returns) == 3 and ro.terminated[-1]
    # the reward pushed is the mean of the finished episodes (CartPole: +1 per step)
    assert ro.mean_return == pytest.approx(np.mean(ro.episode_lengths))
    # the unfinished tail continues in the next rollout
    tail = state.episode_length
    ro2 = collect_rollout(p, state, cfg, np.random.default_rng(1))
    assert ro2.episode_lengths[0] >= tail


def test_minibatches_partition_the_rollout():
    parts = minibatch_indices(2001, 4, np.random.default_rng(0))
    assert len(parts) == 4
    assert sorted(torch.cat(parts).tolist()) == list(range(2001))


# ------------------------------------------------------------------ observation normalisation


def test_obs_norm_statistics_are_shared_increments():
    rng = np.random.default_rng(0)
    a = rng.normal(3.0, 2.0, (500, 5))
    b = rng.normal(-1.0, 0.5, (300, 5))
    na, nb = ObsNorm(5), ObsNorm(5)
    # before any statistics: identity (then clipped)
    np.testing.assert_allclose(na(np.array([1.0, -2.0, 0.5, 20.0, -30.0])), [1.0, -2.0, 0.5, 10.0, -10.0])
    for o in a:
        na.observe(o)
    for o in b:
        nb.observe(o)
    # the server adds every worker's increments to the stored values
    server = {k: v.copy() for k, v in na.zeros().items()}
    for n in (na, nb):
        inc = n.increments()
        for k in server:
            server[k] += inc[k]
        n.accepted()
    assert float(server[OBS_NORM_COUNT][0]) == 800
    # later epochs of the same rollout push zeros
    assert all(not v.any() for v in na.increments().values())
    for n in (na, nb):
        n.load(server)
    data = np.concatenate([a, b])
    np.testing.assert_allclose(na.mean, data.mean(0), rtol=1e-10)
    np.testing.assert_allclose(1.0 / na.inv_std**2, data.var(0) + 1e-8, rtol=1e-8)
    x = rng.normal(size=5)
    expect = np.clip((x - data.mean(0)) / np.sqrt(data.var(0) + 1e-8), -10, 10).astype(np.float32)
    np.testing.assert_allclose(na(x), expect, rtol=1e-6)
    np.testing.assert_array_equal(na(x), nb(x))  # both workers agree
    assert np.all(np.abs(na(data.mean(0) + 1e6)) == 10.0)  # clip
    np.testing.assert_allclose(server[OBS_NORM_SUM], data.sum(0))
    np.testing.assert_allclose(server[OBS_NORM_SUMSQ], (data**2).sum(0))


def test_obs_norm_fold_is_what_a_round_and_a_pull_do():
    """local.py folds its own increments with ObsNorm.fold: the same statistics as a
    worker whose increments the server added and that pulled them back."""
    rng = np.random.default_rng(3)
    local, worker = ObsNorm(3), ObsNorm(3)
    server = worker.zeros()
    for batch in (rng.normal(1.0, 2.0, (50, 3)), rng.normal(-2.0, 0.1, (70, 3))):
        for o in batch:
            local.observe(o)
            worker.observe(o)
        local.fold()
        server = {k: server[k] + v for k, v in worker.increments().items()}
        worker.load(server)
        worker.accepted()
        for name in ("count", "sum", "sumsq", "mean", "inv_std"):
            np.testing.assert_array_equal(getattr(local, name), getattr(worker, name))
        assert not any(v.any() for v in local.increments().values())
    assert local.count[0] == 120


def test_obs_norm_is_on_for_mujoco_only():
    assert is_mujoco("HalfCheetah-v5") and is_mujoco("HumanoidStandup-v5")
    assert not is_mujoco("CartPole-v1") and not is_mujoco("LunarLander-v3")


# ------------------------------------------------------------------ loss and gradient


def test_gradients_are_clipped_and_cover_every_parameter(lunar):
    p = build_policy("small", lunar.observation_space, lunar.action_space, 0)
    cfg = PPOConfig(min_steps=300, min_episodes=0)
    ro = collect_rollout(p, EnvState(env=lunar, obs=lunar.reset(seed=1)[0]), cfg, np.random.default_rng(0))
    loss, grads, info = compute_gradients(p, ro, torch.arange(len(ro)), cfg)
    assert set(grads) == {n for n, _ in p.named_parameters()}
    assert math.isfinite(loss) and info["grad_norm"] > cfg.max_grad_norm  # value loss is large at init
    total = math.sqrt(sum(float(g.pow(2).sum()) for g in grads.values()))
    assert total == pytest.approx(cfg.max_grad_norm, rel=1e-4)
    # on the rollout's own weights the ratio is 1: the surrogate is -mean(normalised adv) = 0
    assert abs(info["pg_loss"]) < 1e-5 and info["approx_kl"] < 1e-6 and info["clipfrac"] == 0.0
    assert loss == pytest.approx(info["pg_loss"] + cfg.vf_coef * info["v_loss"] - cfg.ent_coef * info["entropy"], rel=1e-5)


def test_ppo_update_on_cartpole_reports_the_five_diagnostics(cartpole):
    p = build_policy("small", cartpole.observation_space, cartpole.action_space, 0)
    cfg = PPOConfig(min_steps=500, epochs=4, minibatches=2)
    ro = collect_rollout(p, EnvState(env=cartpole, obs=cartpole.reset(seed=2)[0]), cfg, np.random.default_rng(0))
    opt = torch.optim.Adam(p.parameters(), lr=cfg.lr, eps=cfg.adam_eps)
    done = ppo_update(p, ro, cfg, np.random.default_rng(1), optimizer_step(opt))
    assert done.finished and done.steps == len(done.infos) == len(done.losses) == 8
    for info in done.infos:
        d = {k: info[k] for k in DIAGNOSTICS}
        assert all(math.isfinite(v) for v in d.values()), d
        assert 0.0 <= d["entropy"] <= math.log(2) + 1e-6  # a 2-action policy
        assert 0.0 <= d["clipfrac"] <= 1.0
        assert d["approx_kl"] >= -1e-7  # (r - 1) - log r >= 0
        assert d["explained_variance"] <= 1.0
        assert d["grad_norm"] > 0.0
    first, last = done.infos[0], done.infos[-1]
    assert first["approx_kl"] < 1e-6 and first["clipfrac"] == 0.0  # the rollout's own weights
    assert last["approx_kl"] > first["approx_kl"]  # the Adam steps moved the policy
    means = done.mean_diagnostics()
    assert set(means) == set(DIAGNOSTICS)
    assert means["entropy"] == pytest.approx(np.mean([i["entropy"] for i in done.infos]))


def test_explained_variance_of_the_value_function():
    y = torch.tensor([1.0, 2.0, 3.0, 4.0])
    assert explained_variance(y, y) == pytest.approx(1.0)
    assert explained_variance(torch.full((4,), 2.5), y) == pytest.approx(0.0)  # a constant: no better than the mean
    assert explained_variance(-y, y) < 0.0
    assert math.isnan(explained_variance(y, torch.ones(4)))  # constant returns: undefined


def test_ppo_update_is_the_epochs_by_minibatches_loop(cartpole):
    """The one driver draws the same minibatches and takes the same steps as the
    plain loop it replaced (same seed, bit-identical weights), and stops when asked."""
    cfg = PPOConfig(min_steps=300, epochs=3, minibatches=3)

    def setup():
        p = build_policy("small", cartpole.observation_space, cartpole.action_space, 4)
        ro = collect_rollout(p, EnvState(env=cartpole, obs=cartpole.reset(seed=5)[0]), cfg, np.random.default_rng(6))
        return p, ro, torch.optim.Adam(p.parameters(), lr=cfg.lr, eps=cfg.adam_eps), np.random.default_rng(7)

    p1, ro1, opt1, g1 = setup()
    losses = []
    for _ in range(cfg.epochs):
        for idx in minibatch_indices(len(ro1), cfg.minibatches, g1):
            loss, _, _ = compute_gradients(p1, ro1, idx, cfg)
            opt1.step()
            losses.append(loss)
    p2, ro2, opt2, g2 = setup()
    done = ppo_update(p2, ro2, cfg, g2, optimizer_step(opt2))
    assert done.losses == losses
    assert all(torch.equal(a, b) for a, b in zip(p1.parameters(), p2.parameters()))
    assert g1.random() == g2.random()  # the same draws were consumed

    p3, ro3, opt3, g3 = setup()
    seen = []

    def two_then_stop(mb) -> bool:
        seen.append((mb.epoch, mb.samples, set(mb.grads), mb.diagnostics().keys() <= set(DIAGNOSTICS)))
        opt3.step()
        return len(seen) < 2

    done = ppo_update(p3, ro3, cfg, g3, two_then_stop)
    assert not done.finished and done.steps == 2 and done.losses == losses[:2]
    assert [(e, n) for e, n, _, _ in seen] == [(0, 100), (0, 100)]
    assert all(names == {n for n, _ in p3.named_parameters()} and ok for _, _, names, ok in seen)


# ------------------------------------------------------------------ learning


@pytest.mark.slow
def test_local_ppo_learns_cartpole():
    # The defaults (K = 10 full-batch epochs, Adam lr 5e-3). Measured: seed 0 reaches a
    # mean of 195 over the last 20 episodes after 13 rollouts / 120 Adam steps (26k env
    # steps, ~3 s); seeds 0-5 need 70-150 steps. The bound of 300 steps leaves 2.5x headroom.
    torch.set_num_threads(1)
    r = train_local("CartPole-v1", None, PPOConfig(), "small", seed=0, target=195.0, window=20, max_updates=300)
    assert r.solved, r
    assert r.running_return >= 195.0
