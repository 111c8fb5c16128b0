"""The PPO worker against a real rlps server on loopback (real gymnasium envs, no mocks)."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
import urllib.request

import numpy as np
import pytest
from prometheus_client.parser import text_string_to_metric_families

from rlps import ParameterServerClient
from rlps.worker.envs import OBS_NORM_COUNT, OBS_NORM_SUM, make_env
from rlps.worker.nets import build_policy
from rlps.worker.ppo import DIAGNOSTICS, PPOConfig
from rlps.worker.worker import Worker, WorkerConfig
from conftest import METRICS_ON, wait_for_line

# Short rollouts keep every case to a few seconds; the rule itself (>= 2 episodes
# AND >= min_steps) is unchanged.
FAST = dict(min_steps=200, min_episodes=2, epochs=2)


def run_workers(server, n: int, *, names=None, timeout: float = 120, ppo: dict | None = None, **cfg) -> list[Worker]:
    """n workers in threads of this process, joined one after the other (fixed indices)."""
    ppo_cfg = PPOConfig(**{**FAST, **(ppo or {})})
    workers = [
        Worker(WorkerConfig(server=server.address, name=(names or [f"w{i}" for i in range(n)])[i], ppo=ppo_cfg,
                            quiet=True, pull_timeout=60, push_timeout=60, **cfg))
        for i in range(n)
    ]
    rcs: dict[int, object] = {}

    def go(i: int) -> None:
        try:
            rcs[i] = workers[i].run()
        except BaseException as e:  # surfaced below
            rcs[i] = e

    threads = []
    for i in range(n):
        t = threading.Thread(target=go, args=(i,), daemon=True)
        t.start()
        threads.append(t)
        deadline = time.time() + 30
        while len(server.call(lambda: list(server.core.members))) <= i and time.time() < deadline:
            time.sleep(0.02)
    for t in threads:
        t.join(timeout)
        assert not t.is_alive(), "worker did not finish"
    assert [rcs[i] for i in range(n)] == [0] * n, rcs
    return workers


def final_weights(server, version: int) -> dict[str, np.ndarray]:
    with ParameterServerClient(server.address, name="reader", timeout=10, pull_timeout=30) as c:
        return c.pull(min_version=version).tensors


CASES = [
    # env, kwargs, net, aggregator
    ("CartPole-v1", {}, "small", "l-weighted"),
    ("CartPole-v1", {}, "large", "avg"),
    ("LunarLander-v3", {"continuous": True}, "medium", "r-weighted"),
    ("BipedalWalker-v3", {"max_episode_steps": 200}, "small", "sum"),
    ("HalfCheetah-v5", {"max_episode_steps": 100}, "small", "l-weighted"),
    ("HumanoidStandup-v5", {"max_episode_steps": 100}, "small", "avg"),
]


@pytest.mark.parametrize("env_id,kwargs,net,aggregator", CASES, ids=[f"{c[0]}-{c[2]}" for c in CASES])
def test_environment_runs_rounds(make_server, tmp_path, env_id, kwargs, net, aggregator):
    rounds = 4  # two rollouts x two epochs
    log = tmp_path / "rounds.jsonl"
    s = make_server(workers=2, aggregator=aggregator, seed=3, barrier_timeout=60, round_log=str(log))
    ws = run_workers(s, 2, env_id=env_id, env_kwargs=kwargs, net=net, max_rounds=rounds)
    final = final_weights(s, rounds)  # a push is acknowledged once folded: wait for the release
    st = s.call(s.core.status)
    assert st.rounds_completed == rounds and st.version == rounds
    assert all(w.rounds == rounds for w in ws)

    env = make_env(env_id, kwargs)
    init = build_policy(net, env.observation_space, env.action_space, 3).state_dict()
    env.close()
    assert all(np.isfinite(v).all() for v in final.values())
    assert any(not np.array_equal(final[k], init[k].numpy()) for k in init), "the server never stepped"

    recs = [json.loads(line) for line in log.read_text().splitlines()]
    assert len(recs) == rounds
    # env steps are reported once per rollout (first push), 0 on the later epoch
    assert [r["round_env_steps"] > 0 for r in recs] == [True, False, True, False]
    assert recs[-1]["env_steps"] == sum(w.env_steps for w in ws), [(r["round"], r["env_steps"], [(x["id"], x["env_steps"]) for x in r["workers"]]) for r in recs]
    for r in recs:
        assert all(math.isfinite(x["reward"]) and math.isfinite(x["loss"]) for x in r["workers"])
        # each push carries its update's PPO diagnostics (explained variance only when finite);
        # a rollout's first push also says how many episodes its reward is the mean of
        for x in r["workers"]:
            first = x["env_steps"] > 0
            assert set(DIAGNOSTICS) - {"explained_variance"} <= set(x["metrics"]) - {"episodes"}, x
            assert set(x["metrics"]) <= set(DIAGNOSTICS) | ({"episodes"} if first else set()), x
            if first:
                assert x["metrics"]["episodes"] >= 2  # the paper's rule: at least 2 a rollout
        assert r["metrics"] == pytest.approx(
            {k: np.mean([x["metrics"][k] for x in r["workers"] if k in x["metrics"]]) for k in r["metrics"]})
    # the reward pushed with a rollout is the mean return of its finished episodes
    assert all(len(w.returns) >= 4 for w in ws)

    if env_id.startswith(("HalfCheetah", "HumanoidStandup")):  # obs-norm auto: shared statistics
        assert final[OBS_NORM_COUNT].dtype == np.float64
        assert final[OBS_NORM_COUNT][0] == sum(w.env_steps for w in ws)
        assert np.abs(final[OBS_NORM_SUM]).sum() > 0
    else:
        assert OBS_NORM_COUNT not in final


def test_fedavg_pushes_parameters(make_server, tmp_path):
    log = tmp_path / "rounds.jsonl"
    s = make_server(workers=2, aggregator="fedavg", seed=1, barrier_timeout=60, round_log=str(log))
    ws = run_workers(s, 2, env_id="LunarLander-v3", env_kwargs={"continuous": True}, max_rounds=2,
                     ppo={"lr": 1e-3})
    final_weights(s, 2)  # pushes are acknowledged once folded: wait for the last release
    st = s.call(s.core.status)
    with ParameterServerClient(s.address, name="reader", timeout=10) as c:
        assert c.status().settings.update_kind == 2  # PARAMETERS
    assert st.rounds_completed == 2 and all(w.rounds == 2 for w in ws)
    # one push per rollout, weighted by the rollout's size (= its new env steps)
    recs = [json.loads(line) for line in log.read_text().splitlines()]
    for r in recs:
        assert all(x["samples"] == x["env_steps"] >= 200 for x in r["workers"])
        # the mean diagnostics of the local epochs: after 2 Adam steps the policy has moved
        assert all(x["metrics"]["approx_kl"] > 0 and set(x["metrics"]) <= {*DIAGNOSTICS, "episodes"}
                   for x in r["workers"])
        assert all(x["metrics"]["episodes"] >= 2 for x in r["workers"])  # the rollout's, with its reward
    assert recs[-1]["env_steps"] == sum(w.env_steps for w in ws), [(r["round"], r["env_steps"], [(x["id"], x["env_steps"]) for x in r["workers"]]) for r in recs]


def test_metrics_endpoint(make_server, tmp_path):
    log = tmp_path / "rounds.jsonl"
    s = make_server(workers=1, aggregator="avg", barrier_timeout=60, round_log=str(log))
    (w,) = run_workers(s, 1, env_id="CartPole-v1", metrics_port=-1, max_rounds=2)  # -1: any free port
    assert w.metrics_port and w.metrics_port > 0
    text = urllib.request.urlopen(f"http://127.0.0.1:{w.metrics_port}/metrics", timeout=5).read().decode()
    samples = {x.name: x.value for fam in text_string_to_metric_families(text) for x in fam.samples if not x.labels}
    assert samples["rlps_worker_env_steps_total"] == w.env_steps
    assert samples["rlps_worker_steps_per_second"] > 0
    assert samples["rlps_worker_episode_return_count"] == len(w.returns)
    assert samples["rlps_worker_rollout_seconds_count"] == 1
    assert samples["rlps_worker_exchange_seconds_count"] == 1  # push, then the next weights
    assert samples["rlps_worker_push_seconds_count"] == 1  # the last push waits for nothing
    assert samples["rlps_worker_pull_seconds_count"] == 1  # the first pull
    # one gauge per PPO diagnostic, holding the latest push's value (the round log's)
    final_weights(s, 2)
    last = json.loads(log.read_text().splitlines()[-1])["workers"][0]["metrics"]
    assert set(last) == set(DIAGNOSTICS)
    for name in DIAGNOSTICS:
        assert samples[f"rlps_worker_ppo_{name}"] == pytest.approx(last[name]), name
    assert 0 <= samples["rlps_worker_ppo_entropy"] <= math.log(2) + 1e-6
    assert 0 <= samples["rlps_worker_ppo_clipfrac"] <= 1 and samples["rlps_worker_ppo_explained_variance"] <= 1


def test_same_seed_same_weights(make_server):
    def run(seed: int) -> dict[str, np.ndarray]:
        s = make_server(workers=2, aggregator="l-weighted", seed=seed, barrier_timeout=60)
        run_workers(s, 2, env_id="CartPole-v1", max_rounds=4)
        return final_weights(s, 4)

    a, b, c = run(11), run(11), run(12)
    assert a.keys() == b.keys()
    assert all(np.array_equal(a[k], b[k]) for k in a)
    assert any(not np.array_equal(a[k], c[k]) for k in a)


@pytest.mark.parametrize("slow_rounds", [3, 1])
def test_stale_push_pulls_the_latest_and_goes_on(make_server, slow_rounds):
    # w1's rollouts take far longer than the barrier timeout: rounds close without it,
    # its pushes are refused as stale and it carries on from the latest weights.
    # With one round its first push is also its last (--max-rounds: a push without the
    # wait for the release); a stale one must not end the worker either.
    s = make_server(workers=2, min_workers=1, aggregator="avg", barrier_timeout=0.3)
    slow_cfg = PPOConfig(**{**FAST, "min_steps": 100000})  # ~2.5 s of CartPole: many barrier timeouts
    fast_cfg = PPOConfig(**FAST)
    ws = [Worker(WorkerConfig(server=s.address, name=n, ppo=c, quiet=True, max_rounds=r, pull_timeout=60))
          for n, c, r in (("w0", fast_cfg, 20), ("w1", slow_cfg, slow_rounds))]
    rcs: dict[str, object] = {}
    threads = [threading.Thread(target=lambda w=w: rcs.setdefault(w.cfg.name, w.run()), daemon=True) for w in ws]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert rcs == {"w0": 0, "w1": 0}
    stale = ws[1].metrics.registry.get_sample_value("rlps_worker_stale_pushes_total")
    assert stale >= 1 and ws[1].rounds == slow_rounds
    assert s.call(s.core.status).stragglers_dropped >= 1


def _spawn(address: str, name: str, log, *args: str) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "rlps.worker", "--server", address, "--name", name, "--env", "CartPole-v1",
           "--min-steps", "200", "--epochs", "2", "--pull-timeout", "60", *args]
    return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env={**os.environ, "OMP_NUM_THREADS": "1"})


def _wait(cond, timeout: float, what: str) -> None:
    deadline = time.time() + timeout
    while not cond():
        assert time.time() < deadline, f"timed out waiting for {what}"
        time.sleep(0.1)


def test_killed_worker_restarts_under_its_name_and_the_run_carries_on(make_server, tmp_path):
    rounds = tmp_path / "rounds.jsonl"
    s = make_server(workers=2, aggregator="l-weighted", barrier_timeout=60, round_log=str(rounds))
    status = lambda: s.call(s.core.status)  # noqa: E731
    logs = {n: open(tmp_path / f"{n}.log", "w") for n in ("w0", "w1", "w1b")}
    procs = {"w0": _spawn(s.address, "w0", logs["w0"], "--metrics-port", "-1"), "w1": _spawn(s.address, "w1", logs["w1"])}
    try:
        _wait(lambda: status().rounds_completed >= 4, 60, "4 rounds")
        # `--metrics-port -1`: the worker binds any free port and says which
        port = int(wait_for_line(tmp_path / "w0.log", METRICS_ON, procs["w0"], timeout=10).group(1))
        text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5).read().decode()
        assert "rlps_worker_pushes_total" in text
        index = {w.name: w.worker_index for w in status().workers}
        procs["w1"].send_signal(signal.SIGKILL)
        procs["w1"].wait(10)

        def w0_waits_for_w1() -> int | None:  # the open round holds w0's push and nothing of w1
            c = s.core  # (w0 folds at once or after w1's turn: their indices depend on who joined first)
            return c.version if "w0" in c.arrivals and "w1" not in c.arrivals and not c.round.closing else None

        _wait(lambda: s.call(w0_waits_for_w1) is not None, 60, "w0's push in a round without w1")
        open_round = s.call(w0_waits_for_w1)
        procs["w1"] = _spawn(s.address, "w1", logs["w1b"])
        _wait(lambda: status().rounds_completed >= open_round + 6, 60, "rounds after the restart")
        # the round open while w1 was dead waited for it (still a member, not dropped: 60 s timeout)
        rec = next(r for r in map(json.loads, rounds.read_text().splitlines()) if r["round"] == open_round)
        assert sorted(x["id"] for x in rec["workers"]) == ["w0", "w1"] and not rec["timed_out"], rec
        st = status()
        assert {w.name: w.worker_index for w in st.workers} == index  # same identity, no third member
        assert st.stragglers_dropped == 0
        # SIGTERM: leave the run and exit 0
        for p in procs.values():
            p.send_signal(signal.SIGTERM)
        assert [p.wait(30) for p in procs.values()] == [0, 0]
        assert status().active_workers == 0
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()
        for f in logs.values():
            f.close()
    out = (tmp_path / "w1b.log").read_text()
    assert "9155 parameters" in out  # the start line (CartPole, small)


def test_cli_flags_read_their_defaults_from_the_environment(monkeypatch):
    import argparse

    from rlps.worker.cli import add_arguments, worker_config_from_args

    monkeypatch.setenv("RLPS_SERVER", "ps:6000")
    monkeypatch.setenv("RLPS_ENV", "LunarLander-v3")
    monkeypatch.setenv("RLPS_ENV_KWARGS", '{"continuous": true}')
    monkeypatch.setenv("RLPS_EPOCHS", "3")
    monkeypatch.setenv("RLPS_LOCAL_LR", "0.01")
    monkeypatch.setenv("RLPS_NORM_ADV", "false")
    monkeypatch.setenv("RLPS_SEED", "9")
    p = argparse.ArgumentParser()
    add_arguments(p, exclude={"--metrics-port"})
    cfg = worker_config_from_args(p.parse_args(["--minibatches", "2"]))
    assert (cfg.server, cfg.env_id, cfg.env_kwargs, cfg.seed) == ("ps:6000", "LunarLander-v3", {"continuous": True}, 9)
    assert (cfg.ppo.epochs, cfg.ppo.lr, cfg.ppo.norm_adv, cfg.ppo.minibatches) == (3, 0.01, False, 2)
    assert cfg.metrics_port == 0 and "metrics_port" not in vars(p.parse_args([]))
    # --metrics-port: a port, 0 (off) or -1 / auto (any free port), also from RLPS_METRICS_PORT
    p = argparse.ArgumentParser()
    add_arguments(p)
    for value, port in (("9100", 9100), ("0", 0), ("-1", -1), ("auto", -1), ("AUTO", -1)):
        assert worker_config_from_args(p.parse_args(["--metrics-port", value])).metrics_port == port, value
    with pytest.raises(SystemExit):
        p.parse_args(["--metrics-port", "-2"])
    monkeypatch.setenv("RLPS_METRICS_PORT", "auto")
    p = argparse.ArgumentParser()
    add_arguments(p)
    assert worker_config_from_args(p.parse_args([])).metrics_port == -1
    # the command line wins over the environment
    assert worker_config_from_args(p.parse_args(["--epochs", "5"])).ppo.epochs == 5
    # every flag is documented
    from rlps.cli import build_parser, command_actions

    assert all(a.help for a in command_actions(build_parser(["worker"], "worker")[0], "worker"))
