"""A3C's n-step returns and loss against a hand-computed example."""

from __future__ import annotations

import math

import pytest
import torch

from rlps.worker.a3c import a3c_loss, n_step_returns


def t(*xs):
    return torch.tensor(xs, dtype=torch.float64)


def test_n_step_returns_by_hand():
    # gamma 0.5; rewards 1, 2, 3; V(s_3) = 4; no episode end:
    # R_2 = 3 + 0.5*4 = 5, R_1 = 2 + 0.5*5 = 4.5, R_0 = 1 + 0.5*4.5 = 3.25
    r = n_step_returns(t(1, 2, 3), t(9, 9, 4), t(0, 0, 0).bool(), t(0, 0, 0).bool(), gamma=0.5)
    assert r.tolist() == [3.25, 4.5, 5.0]


def test_n_step_returns_restart_at_episode_ends():
    # step 1 terminates (no bootstrap), step 3 is truncated with V(final obs) = 10, V(s_5) = 2:
    # R_4 = 5 + 0.5*2 = 6; R_3 = 4 + 0.5*10 = 9; R_2 = 3 + 0.5*9 = 7.5; R_1 = 2; R_0 = 1 + 0.5*2 = 2
    term = t(0, 1, 0, 0, 0).bool()
    ends = t(0, 1, 0, 1, 0).bool()
    r = n_step_returns(t(1, 2, 3, 4, 5), t(7, 7, 7, 10, 2), term, ends, gamma=0.5)
    assert r.tolist() == [2.0, 2.0, 7.5, 9.0, 6.0]


def test_a3c_loss_by_hand():
    logp = t(math.log(0.5), math.log(0.25)).requires_grad_(True)
    values = t(1.0, 2.0).requires_grad_(True)
    ent = t(0.6, 0.4)
    returns = t(3.0, 1.0)
    out = a3c_loss(logp, ent, values, returns, beta=0.1, vf_coef=0.5)
    # advantages 2 and -1: policy = -(log .5 * 2 + log .25 * -1)/2 = -(-1.3863 + 1.3863)/2 = 0
    assert out.policy_loss.item() == pytest.approx(-(math.log(0.5) * 2 - math.log(0.25)) / 2)
    assert out.value_loss.item() == pytest.approx(0.5 * (4 + 1) / 2)
    assert out.entropy.item() == pytest.approx(0.5)
    assert out.loss.item() == pytest.approx(out.policy_loss.item() + 0.5 * 1.25 - 0.1 * 0.5)
    out.loss.backward()
    # d/dlogp = -adv / n; d/dV = vf_coef * (V - R) / n (advantage is detached in the policy term)
    assert logp.grad.tolist() == pytest.approx([-1.0, 0.5])
    assert values.grad.tolist() == pytest.approx([0.5 * (1 - 3) / 2, 0.5 * (2 - 1) / 2])
