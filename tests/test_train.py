"""`rlps train` end to end: a real server, real worker processes, real CartPole."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from safetensors import safe_open


def train(tmp_path: Path, *args: str, timeout: int = 300) -> tuple[Path, dict]:
    run_dir = tmp_path / "run"
    out = subprocess.run([sys.executable, "-m", "rlps.cli", "train", "--no-progress", "--run-dir", str(run_dir),
                          *args], capture_output=True, text=True, timeout=timeout)
    assert out.returncode == 0, out.stdout + out.stderr
    return run_dir, json.loads((run_dir / "done.json").read_text())


def test_run_folder_holds_everything(tmp_path):
    cfg = tmp_path / "run.toml"
    cfg.write_text('workers = 2\naggregator = "r-weighted"\nmax-rounds = 25\nseed = 3\npreset = "paper"\n')
    run_dir, done = train(tmp_path, "--config", str(cfg), "--epochs", "5")
    settings = json.loads((run_dir / "settings.json").read_text())
    # The config file set these; the command line set epochs.
    assert settings["workers"] == 2 and settings["aggregator"] == "r-weighted" and settings["seed"] == 3
    assert settings["epochs"] == 5 and settings["env"] == "CartPole-v1"
    assert settings["preset"] == "paper" and settings["envs"] == 1 and settings["lr"] == 5e-3  # the config's preset
    assert settings["tensorboard"] == str(run_dir / "tb")  # on by default, inside the run folder
    assert settings["port"] == 0 and settings["checkpoint_interval"] == 50  # train's own defaults
    rows = [json.loads(line) for line in (run_dir / "rounds.jsonl").read_text().splitlines()]
    assert [r["round"] for r in rows] == list(range(25)) and rows[-1]["version"] == 25
    for r in rows:
        assert {"round", "version", "time", "env_steps", "reward_mean", "loss_mean", "workers"} <= r.keys()
        assert len(r["workers"]) == 2
        assert {w["index"] for w in r["workers"]} == {0, 1}
        assert sum(w["weight"] for w in r["workers"]) == pytest.approx(2.0)  # r-weighted, h = k
    assert rows[0]["round_env_steps"] >= 2 * 2000 and rows[1]["round_env_steps"] == 0  # K epochs per rollout
    assert rows[-1]["env_steps"] == sum(r["round_env_steps"] for r in rows)
    with safe_open(str(run_dir / "final.safetensors"), framework="pt") as f:
        assert f.metadata()["version"] == "25"
        assert any(k.startswith("param/") for k in f.keys())
    assert (run_dir / "reward_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert done["complete"] and done["reason"] == "round budget 25 used" and done["rounds"] == 25
    assert done["worker_exit_codes"] == [0, 0]
    assert (run_dir / "worker-0.log").read_text().count("rlps worker") == 1


def test_cartpole_learns_through_the_server_with_the_paper_preset(tmp_path):
    """2 workers, seed 0: average return >= 195 within 400 rounds.

    Measured: seeds 0, 1, 2 need 81, 81 and 101 rounds (36k-44k env steps, 6-9 s); 400 leaves a 4x margin.
    """
    run_dir, done = train(tmp_path, "--preset", "paper", "--workers", "2", "--seed", "0", "--target-reward", "195",
                          "--max-rounds", "400")
    assert done["solved"], done
    assert done["running_reward"] >= 195 and done["rounds"] <= 400


def test_the_tuned_preset_solves_cartpole_by_evaluation_and_training(tmp_path):
    """The default (tuned) preset, 2 workers of 8 envs: an evaluation of 10 deterministic episodes
    and the last 10 training episodes both reach 475 within 200k env steps (the issue's bar)."""
    run_dir, done = train(tmp_path, "--workers", "2", "--seed", "0", "--eval-every", "5000", "--stop-rule", "both",
                          "--max-rounds", "0", "--max-env-steps", "200000")
    assert done["solved"] and done["preset"] == "tuned", done
    lines = [json.loads(x) for x in (run_dir / "evals.jsonl").read_text().splitlines()]
    evals = [x for x in lines if "kind" not in x]
    assert [x["kind"] for x in lines if "kind" in x] == ["train10"]
    assert evals[-1]["mean"] >= 475 or any(e["mean"] >= 475 for e in evals)
    assert all(len(e["returns"]) == 10 and e["eval_seconds"] > 0 for e in evals)
    steps = [e["env_steps"] for e in evals]
    assert steps == sorted(steps) and all(b // 5000 > a // 5000 for a, b in zip(steps, steps[1:]))
    assert done["env_steps"] <= 200_000 + 2 * 8 * 32 and done["eval_seconds"] > 0
    rows = [json.loads(line) for line in (run_dir / "rounds.jsonl").read_text().splitlines()]
    # the preset's 16 envs x 32 steps split over 2 workers; steps that only autoreset an env are
    # no transitions, so a rollout takes up to 7 more (one step of the 8) to count 256 of them
    assert 2 * 8 * 32 <= rows[0]["round_env_steps"] < 2 * (8 * 32 + 8)
    assert all(w["metrics"]["episodes"] >= 0 for w in rows[0]["workers"])


def test_the_verdict_is_the_moment_the_run_stopped(tmp_path):
    """Rounds still close while the workers stop (async pushes above all); they are logged and
    applied, but done.json keeps the round, running reward and verdict of the stop."""
    import argparse

    from rlps.cli import train as train_cli
    from rlps.server.records import RoundRecord

    p = argparse.ArgumentParser()
    train_cli.add_arguments(p)
    run = train_cli.Run(p.parse_args(["--run-dir", str(tmp_path / "run"), "--target-reward", "195",
                                      "--target-window", "3", "--no-progress"]))
    run.dir.mkdir(parents=True)

    def rnd(version: int, reward: float) -> RoundRecord:
        return RoundRecord(round=version - 1, version=version, time=0.0, wall=0.0, env_steps=100 * version,
                           round_env_steps=100, reward_mean=reward, loss_mean=0.0, aggregator="sum")

    for v, reward in enumerate([10.0, 190.0, 200.0, 210.0], start=1):
        run.on_round(rnd(v, reward))
    assert run.stop.is_set() and run.reason.startswith("target reward 195")
    for v in (5, 6, 7):  # after the stop: low rewards that would pull the running mean under 195
        run.on_round(rnd(v, 0.0))
    run.finish("interrupted")  # a later reason does not replace the verdict either
    assert run.write_results(None) == 0
    done = json.loads((run.dir / "done.json").read_text())
    assert done["solved"] and done["complete"]
    assert done["running_reward"] == pytest.approx(200.0) and done["rounds"] == 4 and done["env_steps"] == 400
    assert done["final_reward_mean"] == 210.0 and done["rounds_applied"] == 7
