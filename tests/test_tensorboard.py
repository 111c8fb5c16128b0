"""TensorBoard scalars written by a real server on loopback, read back from the event file."""

from __future__ import annotations

import json
import math
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from conftest import clients, model
from rlps.server.app import ServerConfig, ServerHandle
from rlps.server.core import Settings

# Per round: (reward, loss, env_steps, metrics or None) of worker 0 and of worker 1.
ROUNDS = [
    [(1.0, 2.0, 100, {"approx_kl": 0.01, "entropy": 0.6, "clipfrac": 0.1, "custom": 7.0}),
     (3.0, 4.0, 200, {"approx_kl": 0.03, "entropy": 0.5, "clipfrac": 0.3})],
    # the later epoch of the same rollouts: no new env steps; worker 0 sends no metrics
    # (they must not leak from its previous push)
    [(1.0, 1.0, 0, None), (3.0, 3.0, 0, {"approx_kl": 0.05, "explained_variance": -0.5, "grad_norm": 2.0})],
    [(5.0, 0.5, 50, {"approx_kl": 0.02}), (2.0, 0.5, 50, {"approx_kl": 0.04})],
]


def _grads(init: dict[str, np.ndarray], value: float) -> dict[str, np.ndarray]:
    return {k: np.full_like(v, value) for k, v in init.items()}


@pytest.fixture(scope="module")
def tb_run(tmp_path_factory):
    """Three rounds of two clients with metrics; returns (scalars by tag, round-log records)."""
    tmp = tmp_path_factory.mktemp("tensorboard")
    folder, log = tmp / "tb", tmp / "rounds.jsonl"
    cfg = ServerConfig(Settings(barrier_size=2, aggregator="r-weighted", optimizer="sgd", lr=0.1, seed=0,
                                barrier_timeout=60), host="127.0.0.1", port=0, round_log=str(log),
                       tensorboard=str(folder))
    server = ServerHandle(cfg).start()
    try:
        init = model()
        cs = clients(server, 2, init)

        def one(i: int, version: int) -> int:
            reward, loss, steps, metrics = ROUNDS[version][i]
            kw = dict(reward=reward, loss=loss, num_samples=10, env_steps=steps, metrics=metrics)
            if i == 0:  # one exchange
                return cs[0].exchange(version, _grads(init, 1.0), **kw).version
            cs[1].push(version, _grads(init, 2.0), **kw)  # push, then pull
            return cs[1].pull(version + 1).version

        with ThreadPoolExecutor(2) as ex:
            for v in range(len(ROUNDS)):
                assert list(ex.map(one, [0, 1], [v, v])) == [v + 1, v + 1]
        for c in cs:
            c.close()
    finally:
        server.stop()  # closes the writer: everything is on disk
    acc = EventAccumulator(str(folder), size_guidance={"scalars": 0})
    acc.Reload()
    scalars = {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}
    return scalars, [json.loads(line) for line in log.read_text().splitlines()]


def test_scalars_per_round_at_the_env_step(tb_run):
    scalars, recs = tb_run
    steps = [300, 300, 400]  # cumulative env steps: rounds of one rollout share a step
    assert [r["env_steps"] for r in recs] == steps

    def values(tag):
        assert [s for s, _ in scalars[tag]] == steps, tag
        return [v for _, v in scalars[tag]]

    assert values("round/reward_mean") == pytest.approx([2.0, 2.0, 3.5])
    assert values("round/loss_mean") == pytest.approx([3.0, 2.0, 0.5])
    assert values("round/pushes") == [2, 2, 2]
    assert values("round/stragglers") == [0, 0, 0]
    assert values("round/seconds") == pytest.approx([r["round_seconds"] for r in recs], rel=1e-6)
    assert values("round/barrier_wait") == pytest.approx([r["duration"] for r in recs], rel=1e-6)
    assert all(r["round_seconds"] >= r["duration"] >= 0 for r in recs)
    # only rounds that brought env steps have a throughput
    sps = scalars["round/env_steps_per_second"]
    assert [s for s, _ in sps] == [300, 400]
    assert [v for _, v in sps] == pytest.approx([300 / recs[0]["round_seconds"], 100 / recs[2]["round_seconds"]],
                                                rel=1e-6)


def test_weights_follow_the_rule(tb_run):
    scalars, _ = tb_run
    w0 = [v for _, v in scalars["weights/0"]]
    w1 = [v for _, v in scalars["weights/1"]]
    # R-Weighted, h = 2: (r_i - min r) / sum(r_j - min r) + 1/2, so the two sum to 2
    assert w0 == pytest.approx([0.5, 0.5, 1.5])
    assert w1 == pytest.approx([1.5, 1.5, 0.5])
    assert all(a + b == pytest.approx(2.0) for a, b in zip(w0, w1))


def test_ppo_diagnostics_are_round_means(tb_run):
    scalars, recs = tb_run

    def values(tag):
        return [v for _, v in scalars[tag]]

    # mean over the pushes that sent each name; worker 0's round-0 metrics do not leak into round 1
    assert values("ppo/approx_kl") == pytest.approx([0.02, 0.05, 0.03])
    assert values("ppo/entropy") == pytest.approx([0.55])
    assert values("ppo/clipfrac") == pytest.approx([0.2])
    assert values("ppo/explained_variance") == pytest.approx([-0.5])
    assert values("ppo/grad_norm") == pytest.approx([2.0])
    assert values("metrics/custom") == pytest.approx([7.0])  # not a PPO name
    assert recs[1]["metrics"] == {"approx_kl": 0.05, "explained_variance": -0.5, "grad_norm": 2.0}
    assert [w["metrics"] for w in recs[1]["workers"]] == [{}, ROUNDS[1][1][3]]
    assert recs[0]["workers"][0]["metrics"] == ROUNDS[0][0][3]
    assert all(math.isfinite(v) for vs in scalars.values() for _, v in vs)


def test_no_tensorboard_folder_no_listener(make_server, tmp_path):
    s = make_server(workers=1, aggregator="avg")
    assert s.server.tensorboard is None
    assert not any(type(x).__name__ == "TensorBoardLog" for x in s.core.listeners)
