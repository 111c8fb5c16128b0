"""V-trace against a direct, loop-by-loop reading of the paper's three equations."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rlps.worker.vtrace import vtrace


def reference(log_pi, log_mu, r, values, next_values, terminated, ends, gamma, rho_bar, c_bar):
    """v_s = V(x_s) + sum_t gamma^(t-s) (prod_{i<t} c_i) delta_t V, term by term, within the
    episode of s; delta_t V = rho_t (r_t + gamma V(x_{t+1}) - V(x_t))."""
    n = len(r)
    ratio = np.exp(np.asarray(log_pi, np.float64) - np.asarray(log_mu, np.float64))
    rho = np.minimum(rho_bar, ratio)
    c = np.minimum(c_bar, ratio)

    def delta(t):
        boot = 0.0 if terminated[t] else gamma * next_values[t]
        return rho[t] * (r[t] + boot - values[t])

    def target(s):
        v = values[s]
        for t in range(s, n):
            prod = 1.0
            for i in range(s, t):
                prod *= c[i]
            v += gamma ** (t - s) * prod * delta(t)
            if ends[t]:  # the episode of s ends at t: later steps belong to another one
                break
        return v

    vs = np.array([target(s) for s in range(n)])
    adv = np.empty(n)
    for s in range(n):
        if terminated[s]:
            v_next = 0.0
        elif ends[s] or s == n - 1:
            v_next = gamma * next_values[s]
        else:
            v_next = gamma * vs[s + 1]
        adv[s] = rho[s] * (r[s] + v_next - values[s])
    return vs, adv


def segment(rng, n, off_policy, end_at=(), truncate_at=()):
    log_mu = rng.normal(-0.7, 0.3, n)
    log_pi = log_mu + (rng.normal(0, 1.0, n) if off_policy else 0.0)
    r = rng.normal(0, 1, n)
    values = rng.normal(0, 1, n)
    next_values = np.append(values[1:], rng.normal())
    terminated = np.zeros(n, bool)
    ends = np.zeros(n, bool)
    for t in end_at:
        terminated[t] = ends[t] = True
    for t in truncate_at:
        ends[t] = True
        next_values[t] = rng.normal()  # V of the truncated episode's final observation
    return log_pi, log_mu, r, values, next_values, terminated, ends


def run(args, **kw):
    t = [torch.as_tensor(a, dtype=torch.float64) for a in args[:5]]
    out = vtrace(*t, torch.as_tensor(args[5]), torch.as_tensor(args[6]), **kw)
    return out.targets.numpy(), out.advantages.numpy()


@pytest.mark.parametrize("seed", range(5))
@pytest.mark.parametrize("rho_bar, c_bar", [(1.0, 1.0), (0.5, 0.9), (2.0, 1.0), (1e9, 1e9)])
@pytest.mark.parametrize("ends", [dict(), dict(end_at=(3,)), dict(truncate_at=(2,)),
                                  dict(end_at=(1, 6), truncate_at=(4,)), dict(end_at=(7,))])
def test_vtrace_matches_the_equations(seed, rho_bar, c_bar, ends):
    rng = np.random.default_rng(seed)
    args = segment(rng, 8, off_policy=True, **ends)
    got_v, got_a = run(args, gamma=0.9, rho_bar=rho_bar, c_bar=c_bar)
    want_v, want_a = reference(*args, gamma=0.9, rho_bar=rho_bar, c_bar=c_bar)
    np.testing.assert_allclose(got_v, want_v, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(got_a, want_a, rtol=1e-12, atol=1e-12)


def test_off_policy_ratios_are_clipped():
    rng = np.random.default_rng(0)
    args = segment(rng, 6, off_policy=True)
    t = [torch.as_tensor(a, dtype=torch.float64) for a in args[:5]]
    out = vtrace(*t, torch.as_tensor(args[5]), torch.as_tensor(args[6]), rho_bar=0.8, c_bar=0.5)
    ratio = np.exp(args[0] - args[1])
    assert (ratio > 0.8).any() and (ratio < 0.5).any()  # the case really clips
    np.testing.assert_allclose(out.rhos.numpy(), np.minimum(0.8, ratio))
    np.testing.assert_allclose(out.cs.numpy(), np.minimum(0.5, ratio))


@pytest.mark.parametrize("end_at", [(), (4,)])
def test_on_policy_vtrace_is_the_n_step_return(end_at):
    """pi = mu and rho_bar, c_bar >= 1: v_s = sum_t gamma^(t-s) r_t + gamma^n V(x_{s+n})."""
    rng = np.random.default_rng(3)
    n, gamma = 7, 0.95
    args = segment(rng, n, off_policy=False, end_at=end_at)
    _, _, r, values, next_values, terminated, ends = args
    got_v, _ = run(args, gamma=gamma)
    for s in range(n):
        ret, k = 0.0, s
        while True:
            ret += gamma ** (k - s) * r[k]
            if terminated[k]:
                break
            if k == n - 1:
                ret += gamma ** (k - s + 1) * next_values[k]
                break
            k += 1
        assert got_v[s] == pytest.approx(ret, rel=1e-12, abs=1e-12)
