"""A3C and IMPALA workers (`rlps worker --algo a3c|impala`) on a server in async mode.

Real `rlps train` runs on CartPole, the IMPALA step checked against A3C's where the two must
agree (on-policy), refusals of a mode that does not fit the algorithm, and a worker killed
in the middle of a push to an async server.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from rlps import ParameterServerClient
from rlps.worker.a3c import a3c_update
from rlps.worker.envs import make_env, seed_env
from rlps.worker.impala import impala_update
from rlps.worker.nets import build_policy
from rlps.worker.ppo import EnvState, PPOConfig, collect_rollout
from conftest import clients, scrape, wait_for_line, weights_bytes


def train(tmp_path: Path, *args: str, timeout: int = 300) -> tuple[Path, dict, subprocess.CompletedProcess]:
    run_dir = tmp_path / "run"
    out = subprocess.run([sys.executable, "-m", "rlps.cli", "train", "--no-progress", "--run-dir", str(run_dir),
                          *args], capture_output=True, text=True, timeout=timeout)
    assert out.returncode == 0, out.stdout + out.stderr
    return run_dir, json.loads((run_dir / "done.json").read_text()), out


@pytest.mark.parametrize("algo", ["a3c", "impala"])
def test_learns_cartpole_in_async_mode(tmp_path, algo):
    """2 workers, n = 20, Adam lr 1e-3, sum: the mean return of 10 consecutive finished
    episodes reaches 195 within 150k env steps. Measured on this machine: 5-10k env steps
    and 8-10 s for both (seed 0, a grid running beside it); the budget leaves a 15x margin
    for the arrival order, which async runs do not fix."""
    run_dir, done, _ = train(tmp_path, "--algo", algo, "--workers", "2", "--seed", "0", "--lr", "1e-3",
                             "--aggregator", "sum", "--n-steps", "20", "--target-reward", "195",
                             "--target-window", "10", "--max-rounds", "0", "--max-env-steps", "150000")
    assert done["solved"], done
    settings = json.loads((run_dir / "settings.json").read_text())
    assert settings["mode"] == "async" and settings["algo"] == algo  # --algo switched the server
    rows = [json.loads(line) for line in (run_dir / "rounds.jsonl").read_text().splitlines()]
    # One line per applied push: one worker, 20 env steps, one new version each.
    assert [r["version"] for r in rows] == list(range(1, len(rows) + 1))
    assert all(len(r["workers"]) == 1 and r["round_env_steps"] == 20 for r in rows)
    assert {r["workers"][0]["index"] for r in rows} == {0, 1}
    assert all(r["workers"][0]["staleness"] >= 0 for r in rows)
    assert any(r["metrics"].get("episodes", 0) > 0 for r in rows)
    if algo == "impala":
        assert all("approx_kl" in r["metrics"] and "clipfrac" in r["metrics"] for r in rows)
    # The stop rule counted finished episodes, not pushes: the last 10 pushes that ended one.
    # Pushes applied while the workers stopped are logged after the verdict's version.
    assert rows[-1]["version"] == done["rounds_applied"] >= done["rounds"]
    fresh = [r["reward_mean"] for r in rows
             if r["metrics"].get("episodes", 0) > 0 and r["version"] <= done["rounds"]][-10:]
    assert np.mean(fresh) == pytest.approx(done["running_reward"]) and np.mean(fresh) >= 195


def segment(n: int, seed: int = 0, env_id: str = "CartPole-v1"):
    env = make_env(env_id, {}, None)
    seed_env(env, seed)
    policy = build_policy("small", env.observation_space, env.action_space, seed)
    cfg = PPOConfig(min_episodes=0, min_steps=n, gamma=0.9, ent_coef=0.01)
    seg = collect_rollout(policy, EnvState.start(env), cfg, np.random.default_rng(seed))
    env.close()
    return policy, seg, cfg


@pytest.mark.parametrize("env_id", ["CartPole-v1", "Pendulum-v1"])
def test_impala_on_policy_is_a3c(env_id):
    """Acting and learning with the same weights, V-trace's targets are the n-step returns and
    its advantages R_s - V(x_s): IMPALA's gradient is A3C's (discrete and continuous; 300 steps
    of CartPole cross several episode ends)."""
    policy, seg, cfg = segment(300, env_id=env_id)
    assert seg.ends.sum() >= 2 if env_id == "CartPole-v1" else seg.ends[-1]
    a = a3c_update(policy, seg, cfg)
    b = impala_update(policy, seg, cfg, rho_bar=1.0, c_bar=1.0)
    assert a.loss == pytest.approx(b.loss, rel=1e-5)
    for k in a.grads:
        torch.testing.assert_close(a.grads[k], b.grads[k], rtol=1e-4, atol=1e-6)
    assert b.info["approx_kl"] == pytest.approx(0.0, abs=1e-6) and b.info["clipfrac"] == 0.0


def test_impala_corrects_for_a_behaviour_policy_that_lags():
    """With weights moved since the segment was acted, IMPALA's gradient differs from the
    on-policy one, its ratios are not all 1, and some exceed rho_bar and are clipped."""
    policy, seg, cfg = segment(200)
    on = impala_update(policy, seg, cfg)
    with torch.no_grad():
        for p in policy.actor.parameters():
            p.add_(0.3 * torch.randn(p.shape, generator=torch.Generator().manual_seed(1)))
    off = impala_update(policy, seg, cfg)
    assert off.info["approx_kl"] > 1e-3 and 0 < off.info["clipfrac"] < 1
    assert any(not torch.allclose(on.grads[k], off.grads[k]) for k in on.grads)


def test_train_refuses_a3c_with_sync_mode(tmp_path):
    out = subprocess.run([sys.executable, "-m", "rlps.cli", "train", "--algo", "a3c", "--mode", "sync",
                          "--run-dir", str(tmp_path / "r")], capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert "--algo a3c pushes once per segment with no barrier: it needs --mode async" in out.stderr
    assert not (tmp_path / "r").exists()


def test_a3c_worker_refuses_a_sync_server(make_server):
    s = make_server(workers=2, aggregator="sum")
    out = subprocess.run([sys.executable, "-m", "rlps.cli", "worker", "--server", s.address, "--algo", "a3c",
                          "--quiet"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 1
    assert "--algo a3c needs a server in async mode (rlps server --mode async); this one runs 'sync'" in out.stderr
    assert s.call(lambda: s.core.model.version) == 0


#: A worker that joins, opens a push for the latest version, sends its header and the first
#: data chunk, says so and then hangs with the stream open (until it is killed).
HALF_PUSH = textwrap.dedent("""
    import sys, threading
    import numpy as np, grpc
    from rlps import ParameterServerClient
    from rlps.v1 import parameter_server_pb2 as pb, parameter_server_pb2_grpc as pb_grpc
    from rlps.wire import specs_of
    addr = sys.argv[1]
    init = {"big": np.zeros(1 << 20, np.float32)}
    c = ParameterServerClient(addr, name="victim", timeout=10)
    info = c.join(init)
    data = np.ones(1 << 20, np.float32).tobytes()
    def chunks():
        yield pb.PushChunk(header=pb.PushHeader(worker_id=c.worker_id, version=info.version, reward=1.0,
            loss=1.0, num_samples=1, kind=pb.GRADIENT, tensors=[s.to_proto() for s in specs_of(init)],
            total_bytes=len(data)))
        yield pb.PushChunk(data=data[:1 << 16])
        print("mid-push", flush=True)
        threading.Event().wait()
    stub = pb_grpc.ParameterServerStub(grpc.insecure_channel(addr))
    stub.PushGradient(chunks(), timeout=600)
""")


def test_worker_killed_mid_push_changes_nothing(make_server, tmp_path):
    """async mode: SIGKILL a worker whose push has its header and part of its data in. The
    server counts a cut stream, applies nothing, keeps serving; the other worker's pushes
    are applied one version each, and the killed worker re-joins under its name and pushes."""
    s = make_server(workers=2, aggregator="sum", optimizer="sgd", lr=1.0, mode="async")
    init = {"big": np.zeros(1 << 20, np.float32)}
    (survivor,) = clients(s, 1, init)
    log = tmp_path / "victim.log"
    with open(log, "w") as f:
        victim = subprocess.Popen([sys.executable, "-c", HALF_PUSH, s.address], stdout=f, stderr=subprocess.STDOUT)
    try:
        wait_for_line(log, "mid-push", victim, timeout=60)
        deadline = time.monotonic() + 10
        while not s.call(lambda: any(a.member.name == "victim" for a in s.core.policy.pending.values())):
            assert time.monotonic() < deadline, "the half push never reached the server"
            time.sleep(0.02)
        before = weights_bytes(s)
        victim.send_signal(signal.SIGKILL)
        victim.wait(10)
        deadline = time.monotonic() + 10
        while scrape(s).get("rlps_rejected_requests_total{reason=stream_cut}", 0) < 1:
            assert time.monotonic() < deadline, "the cut stream was never counted"
            time.sleep(0.05)
        assert weights_bytes(s) == before and s.call(lambda: s.core.model.version) == 0
        assert s.call(lambda: dict(s.core.policy.pending)) == {}
    finally:
        if victim.poll() is None:
            victim.kill()
            victim.wait()
    ones = {"big": np.ones(1 << 20, np.float32)}
    for v in range(3):
        ack = survivor.push(v, ones, reward=1.0, loss=1.0, num_samples=1)
        assert ack.next_version == v + 1
    assert np.array_equal(survivor.pull(3).tensors["big"], np.full(1 << 20, -3.0, np.float32))
    victim2 = ParameterServerClient(s.address, name="victim", timeout=10, push_timeout=30, pull_timeout=30)
    assert victim2.join(init).version == 3
    assert victim2.push(3, ones, reward=1.0, loss=1.0, num_samples=1).next_version == 4
    assert np.array_equal(victim2.pull(4).tensors["big"], np.full(1 << 20, -4.0, np.float32))
    for c in (survivor, victim2):
        c.close()
