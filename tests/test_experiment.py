"""`rlps experiment`: grids, presets, and the runner's resumability.

The runner is driven with a tiny stand-in for `rlps train` (written below into
the test's tmp folder; it only mimics the command's interface: flags, run
folder, rounds.jsonl lines, done.json at the end, a child process like a
worker). Its rounds carry no results. The real end-to-end test runs only where
`rlps train` exists. About 40 s in all.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
try:
    from rlps.experiments import grid as gridmod, paper, scheduler, store

    MODULE = "rlps.experiments"
except ImportError:  # before pyproject maps rlps.experiments -> experiments/
    sys.path.insert(0, str(REPO))
    from experiments import grid as gridmod, paper, scheduler, store  # type: ignore[no-redef]

    MODULE = "experiments"


STANDIN = r'''
"""Stand-in for `rlps train` (interface only): writes a round log, then done.json."""
import argparse, json, os, subprocess, sys, time

p = argparse.ArgumentParser()
p.add_argument("--run-dir", required=True)
p.add_argument("--no-progress", action="store_true")
for flag in ("--env", "--env-kwargs", "--aggregator", "--net", "--preset"):
    p.add_argument(flag)
for flag in ("--seed", "--workers", "--max-rounds", "--max-env-steps"):
    p.add_argument(flag, type=int, default=0)  # budgets: 0 = none, as in rlps train
p.add_argument("--target-reward", type=float)
p.add_argument("--round-sleep", type=float, default=0.05)
p.add_argument("--fail-seed", type=int, default=-1)
p.add_argument("--spawn-child", action="store_true")
a = p.parse_args()
child = None
if a.spawn_child:  # like a worker process that could outlive its parent
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])
with open(os.environ["STANDIN_INVOCATIONS"], "a") as f:
    f.write(json.dumps({"run_dir": os.path.abspath(a.run_dir), "run_dir_arg": a.run_dir, "cwd": os.getcwd(), "pid": os.getpid(), "child": child.pid if child else None,
                        "marker": os.environ.get("RLPSEXP_RUN"), "rlps_env": sorted(k for k in os.environ if k.startswith("RLPS_")),
                        "argv": sys.argv[1:]}) + "\n")
os.makedirs(a.run_dir, exist_ok=True)
with open(os.path.join(a.run_dir, "settings.json"), "w") as f:
    json.dump(vars(a), f)
if a.seed == a.fail_seed:
    sys.exit(3)
t0 = time.monotonic()
i = steps = 0
with open(os.path.join(a.run_dir, "rounds.jsonl"), "a") as f:
    while not ((a.max_rounds and i >= a.max_rounds) or (a.max_env_steps and steps >= a.max_env_steps)):
        time.sleep(a.round_sleep)
        steps += 500 * a.workers
        f.write(json.dumps({"round": i, "version": i + 1, "time": time.monotonic() - t0, "wall": time.time(),
                            "env_steps": steps, "round_env_steps": 500 * a.workers, "reward_mean": 0.0, "loss_mean": 0.0,
                            "aggregator": a.aggregator, "workers": [], "dropped": [], "timed_out": False, "duration": 0.0}) + "\n")
        f.flush()
        i += 1
if child:
    child.terminate()
with open(os.path.join(a.run_dir, "done.json"), "w") as f:
    json.dump({"reason": "round budget used", "complete": True, "rounds": i, "env_steps": steps}, f)
'''


@pytest.fixture
def standin(tmp_path, monkeypatch):
    script = tmp_path / "standin_train.py"
    script.write_text(STANDIN)
    inv = tmp_path / "invocations.jsonl"
    inv.touch()
    monkeypatch.setenv("STANDIN_INVOCATIONS", str(inv))
    return f"{sys.executable} {script}", inv


def cli(args, **kw):
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), env.get("PYTHONPATH", "")) if p)
    return [sys.executable, "-m", MODULE, "experiment", *args], env


def run_cli(args, timeout=120):
    cmd, env = cli(args)
    return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout)


def invocations(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"


def wait_for(cond, timeout, what):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def done_dirs(exp: Path) -> set[str]:
    return {str(p.parent.relative_to(exp / "runs")) for p in (exp / "runs").glob("*/*/*/seed*/done.json")}


# --------------------------------------------------------------------------- grids


def test_parse_seeds_and_env():
    assert gridmod.parse_seeds(3) == [0, 1, 2]
    assert gridmod.parse_seeds("3") == [0, 1, 2]
    assert gridmod.parse_seeds("0,4,7") == [0, 4, 7]
    assert gridmod.parse_seeds("2-4,9") == [2, 3, 4, 9]
    with pytest.raises(ValueError):
        gridmod.parse_seeds("a")
    e = gridmod.parse_env_arg('LunarLander-v3:{"continuous": true}')
    assert e.id == "LunarLander-v3" and e.kwargs == {"continuous": True} and e.label == "LunarLander-v3-continuous"
    assert e.threshold == 80.0
    assert gridmod.parse_env_arg("HumanoidStandup-v5").threshold == 1.3e5


def test_paper_preset_is_the_papers_grid():
    g = gridmod.paper_grid()
    runs = g.runs()
    envs = {r.env.id for r in runs}
    assert envs == {"CartPole-v1", "LunarLander-v3", "BipedalWalker-v3", "HalfCheetah-v5", "HumanoidStandup-v5"}
    lunar = [r for r in runs if r.env.id == "LunarLander-v3"]
    assert all(r.env.kwargs == {"continuous": True} for r in lunar)
    small = [r for r in runs if r.net == "small" and not r.rule.endswith("-normalized")]
    assert len(small) == 5 * 5 * 10
    assert {r.rule for r in small} == {"sum", "avg", "r-weighted", "l-weighted", "fedavg"}
    assert {r.net for r in lunar} == {"small", "medium", "large"} and {r.net for r in runs if r.env.id != "LunarLander-v3"} == {"small"}
    soft = [r for r in runs if r.rule == "r-weighted-normalized"]
    assert len(soft) == 10 and all(r.env.id == "LunarLander-v3" and r.net == "small" for r in soft)
    assert len(runs) == 250 + 2 * 5 * 10 + 10
    assert all(r.env.max_env_steps for r in runs)
    # seed-major order: all cells get seed 0 before any gets seed 1
    seeds = [r.seed for r in runs]
    assert seeds == sorted(seeds)
    argv = runs[0].train_argv("/x")
    assert argv[:3] == ["--no-progress", "--run-dir", "/x/runs/CartPole-v1/sum/small/seed0"]
    lunar_argv = lunar[0].train_argv("/x")
    assert lunar_argv[lunar_argv.index("--env-kwargs") + 1] == '{"continuous": true}'


def test_quick_preset_shape():
    runs = gridmod.quick_grid().runs()
    cart = [r for r in runs if r.env.id == "CartPole-v1"]
    lunar = [r for r in runs if r.env.id == "LunarLander-v3"]
    assert {r.seed for r in cart} == set(range(10)) and len(cart) == 50
    assert 0 < len({r.seed for r in lunar}) < 10
    assert lunar[0].env.max_env_steps < gridmod.paper_grid().env("LunarLander-v3-continuous").max_env_steps


@pytest.mark.parametrize("suffix", ["toml", "yaml", "json"])
def test_grid_files(tmp_path, suffix):
    data = {
        "name": "mine",
        "workers": 3,
        "rules": ["sum", "l-weighted"],
        "seeds": 2,
        "envs": [{"id": "CartPole-v1", "max_rounds": 20}, {"id": "LunarLander-v3", "kwargs": {"continuous": True}, "max_env_steps": 5000}],
        "blocks": [{"envs": ["CartPole-v1"]}, {"envs": ["LunarLander-v3-continuous"], "nets": ["medium"], "seeds": "5-6"}],
    }
    p = tmp_path / f"grid.{suffix}"
    if suffix == "json":
        p.write_text(json.dumps(data))
    elif suffix == "yaml":
        import yaml

        p.write_text(yaml.safe_dump(data))
    else:
        p.write_text(
            'name = "mine"\nworkers = 3\nrules = ["sum", "l-weighted"]\nseeds = 2\n'
            '[[envs]]\nid = "CartPole-v1"\nmax_rounds = 20\n'
            '[[envs]]\nid = "LunarLander-v3"\nkwargs = { continuous = true }\nmax_env_steps = 5000\n'
            '[[blocks]]\nenvs = ["CartPole-v1"]\n'
            '[[blocks]]\nenvs = ["LunarLander-v3-continuous"]\nnets = ["medium"]\nseeds = "5-6"\n'
        )
    g = gridmod.load_grid_file(p)
    keys = [r.key for r in g.runs()]
    assert keys == [
        "CartPole-v1/sum/small/seed0", "CartPole-v1/l-weighted/small/seed0",
        "CartPole-v1/sum/small/seed1", "CartPole-v1/l-weighted/small/seed1",
        "LunarLander-v3-continuous/sum/medium/seed5", "LunarLander-v3-continuous/l-weighted/medium/seed5",
        "LunarLander-v3-continuous/sum/medium/seed6", "LunarLander-v3-continuous/l-weighted/medium/seed6",
    ]
    assert all(r.workers == 3 for r in g.runs())
    # round trip through experiment.json's layout
    assert [r.key for r in gridmod.Grid.from_dict(g.to_dict()).runs()] == keys
    with pytest.raises(ValueError):
        gridmod.Grid.from_dict({**data, "rulez": []})


def test_cli_overrides_of_a_preset():
    g = gridmod.grid_from_args(preset="quick", envs=["CartPole-v1"], rules="sum,avg", seeds="2", max_rounds=7)
    runs = g.runs()
    assert {r.env.id for r in runs} == {"CartPole-v1"} and {r.rule for r in runs} == {"sum", "avg"}
    assert {r.seed for r in runs} == {0, 1} and all(r.env.max_rounds == 7 for r in runs)
    assert gridmod.grid_from_args() is None
    with pytest.raises(ValueError):
        gridmod.grid_from_args(envs=["CartPole-v1"], max_rounds=3)  # no rules
    with pytest.raises(ValueError):
        gridmod.grid_from_args(preset="quick", envs=["Pong-v5"])


def test_rule_names_are_the_servers():
    from rlps.server.rules import RULES

    methods = set(RULES) | set(paper.ASYNC_METHODS)  # the async methods run with the server's sum
    assert set(paper.RULE_LABELS) <= methods
    assert set(gridmod.PAPER_RULES) <= set(RULES)
    for preset in gridmod.PRESETS.values():
        assert {r.rule for r in preset().runs()} <= methods
    assert {paper.aggregator_of(m) for m in paper.ASYNC_METHODS} == {"sum"}


def test_a3c_impala_preset_runs_async_methods_with_the_same_budgets():
    grid = gridmod.PRESETS["a3c-impala"]()
    runs = grid.runs()
    assert len(runs) == 5 * 10 + 3 * 3
    for r in runs:
        argv = r.train_argv("EXP")
        steps, secs = gridmod.A3C_IMPALA_BUDGETS[r.env.id]
        assert argv[argv.index("--max-env-steps") + 1] == str(steps)
        assert argv[argv.index("--max-seconds") + 1] == str(secs)
        assert argv.count("--aggregator") == 1
        if r.rule in ("a3c", "impala"):
            assert argv[argv.index("--algo") + 1] == r.rule and argv[argv.index("--aggregator") + 1] == "sum"
        else:
            assert "--algo" not in argv and argv[argv.index("--aggregator") + 1] == r.rule
    with pytest.raises(ValueError, match="unknown aggregation rule 'l-weigthed'"):
        gridmod.grid_from_args(envs=["CartPole-v1"], rules="sum,l-weigthed", max_rounds=3)


def test_default_parallel():
    cores = scheduler.usable_cores()
    assert scheduler.default_parallel(1) == cores
    assert scheduler.default_parallel(cores) == 1
    assert scheduler.default_parallel(10 * cores) == 1


# --------------------------------------------------------------------------- the runner


def base_args(exp, standin, *more):
    cmd, _ = standin
    return [str(exp), "--env", "CartPole-v1", "--rules", "sum,l-weighted", "--seeds", "3", "--max-rounds", "8",
            "--train-cmd", cmd, "--no-progress", "--parallel", "1", *more]


def test_cut_off_grid_resumes(tmp_path, standin, monkeypatch):
    """SIGKILL the runner midway; the rerun skips finished runs and redoes the cut one from scratch."""
    exp = tmp_path / "exp"
    monkeypatch.setenv("RLPS_TARGET_REWARD", "1")  # must not leak into the runs
    cmd, env = cli(base_args(exp, standin, "--train-args", "--round-sleep 0.12 --spawn-child"))
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    inv = standin[1]
    try:
        def midway():
            done = done_dirs(exp)
            started = invocations(inv)
            if len(done) < 2 or len(started) < 3:
                return False
            cur = Path(started[-1]["run_dir"]) / "rounds.jsonl"
            return cur.exists() and len(cur.read_text().splitlines()) >= 2 and not (cur.parent / "done.json").exists()

        wait_for(midway, 60, "two finished runs and a third one midway")
        proc.kill()
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    first = invocations(inv)
    cut = first[-1]
    # the kernel's parent-death signal stops the cut run's `rlps train`; its "worker" lives on as an orphan
    wait_for(lambda: not alive(cut["pid"]), 10, "the cut run's process to get SIGTERM")
    assert alive(cut["child"])
    assert cut["marker"] == str(Path(cut["run_dir"]).resolve())
    assert all(i["rlps_env"] == [] for i in first)
    before = done_dirs(exp)
    assert len(before) >= 2
    cut_key = str(Path(cut["run_dir"]).relative_to((exp / "runs").resolve()))
    assert cut_key not in before
    mtimes = {k: (exp / "runs" / k / "done.json").stat().st_mtime_ns for k in before}
    stored = json.loads((exp / "experiment.json").read_text())
    assert len(stored["runs"]) == 6

    # rerun without grid flags: the grid comes from experiment.json
    res = run_cli([str(exp), "--train-cmd", standin[0], "--no-progress"])
    assert res.returncode == 0, res.stdout + res.stderr
    assert f"{len(before)} done (skipped), {6 - len(before)} to run" in res.stdout
    assert "leftover process" in res.stdout
    assert not alive(cut["child"]), "the orphan of the cut run was not stopped"
    assert len(done_dirs(exp)) == 6
    for k, m in mtimes.items():
        assert (exp / "runs" / k / "done.json").stat().st_mtime_ns == m, f"{k} was rerun"
    counts: dict[str, int] = {}
    for i in invocations(inv):
        k = str(Path(i["run_dir"]).relative_to((exp / "runs").resolve()))
        counts[k] = counts.get(k, 0) + 1
    assert all(counts[k] == 1 for k in before)
    assert counts[cut_key] == 2
    assert sum(counts.values()) == 6 + 1
    # redone from scratch: one complete log of 8 rounds, numbered from 0, packed once finished
    cut_dir = exp / "runs" / cut_key
    assert not (cut_dir / "rounds.jsonl").exists() and (cut_dir / "rounds.jsonl.gz").exists()
    lines = [json.loads(x) for x in store.read_round_text(store.round_log_path(cut_dir)).splitlines()]
    assert [r["round"] for r in lines] == list(range(8))
    for k in done_dirs(exp):  # every finished run's log is packed, the runs finished before the kill too
        assert store.round_log_path(exp / "runs" / k).name == "rounds.jsonl.gz", k
    # runs start in the experiment folder with a relative --run-dir: nothing records this machine's paths
    assert all(i["run_dir_arg"].startswith("runs/") and i["cwd"] == str(exp.resolve()) for i in invocations(inv))
    assert str(tmp_path) not in (exp / "experiment.json").read_text()
    assert str(tmp_path) not in (exp / "status.json").read_text()
    status = json.loads((exp / "status.json").read_text())
    assert all(status[k]["state"] == "done" for k in counts)
    # a third invocation has nothing left to do
    res = run_cli([str(exp), "--train-cmd", standin[0], "--no-progress"])
    assert res.returncode == 0 and "6 done (skipped), 0 to run" in res.stdout


def test_sigterm_stops_the_runs(tmp_path, standin):
    exp = tmp_path / "exp"
    cmd, env = cli(base_args(exp, standin, "--train-args", "--round-sleep 0.2", "--parallel", "2"))
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    inv = standin[1]
    try:
        wait_for(lambda: len(invocations(inv)) >= 2, 30, "two runs at a time")
        time.sleep(0.3)
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=40)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 128 + signal.SIGTERM, out
    assert "restart from scratch next time" in out
    for i in invocations(inv):
        assert not alive(i["pid"])
    status = json.loads((exp / "status.json").read_text())
    assert "interrupted" in {s["state"] for s in status.values()}
    res = run_cli([str(exp), "--train-cmd", standin[0], "--no-progress", "--parallel", "2"])
    assert res.returncode == 0, res.stdout
    assert len(done_dirs(exp)) == 6


def test_failed_run_is_reported_and_retried(tmp_path, standin):
    exp = tmp_path / "exp"
    res = run_cli(base_args(exp, standin, "--rules", "sum", "--seeds", "2", "--max-rounds", "2", "--train-args", "--fail-seed 1"))
    assert res.returncode == 1, res.stdout
    status = json.loads((exp / "status.json").read_text())
    assert status["CartPole-v1/sum/small/seed0"]["state"] == "done"
    bad = status["CartPole-v1/sum/small/seed1"]
    assert bad["state"] == "failed" and bad["rc"] == 3 and (exp / bad["log"]).exists()
    res = run_cli([str(exp), "--train-cmd", standin[0], "--no-progress"])
    assert res.returncode == 1 and "1 done (skipped), 1 to run" in res.stdout


def test_conflicting_grid_is_refused_and_new_runs_are_added(tmp_path, standin):
    exp = tmp_path / "exp"
    res = run_cli(base_args(exp, standin, "--seeds", "1", "--max-rounds", "2"))
    assert res.returncode == 0, res.stdout + res.stderr
    res = run_cli(base_args(exp, standin, "--seeds", "1", "--max-rounds", "3"))
    assert res.returncode == 2 and "other settings" in res.stderr
    res = run_cli(base_args(exp, standin, "--seeds", "2", "--max-rounds", "2"))
    assert res.returncode == 0 and "2 done (skipped), 2 to run" in res.stdout
    assert len(json.loads((exp / "experiment.json").read_text())["runs"]) == 4
    res = run_cli([str(exp), "--dry-run", "--train-cmd", standin[0]])
    assert res.returncode == 0 and res.stdout.count("done     CartPole-v1/") == 4


def test_dry_run_and_lock(tmp_path, standin):
    exp = tmp_path / "exp"
    res = run_cli(base_args(exp, standin, "--dry-run"))
    assert res.returncode == 0
    assert "6 runs" in res.stdout and res.stdout.count("todo ") == 6
    assert "--aggregator l-weighted --seed 2 --workers 2 --net small --max-rounds 8 --max-env-steps 0 --target-reward inf" in res.stdout
    assert not (exp / "runs").exists()
    with store.exclusive_lock(exp):
        res = run_cli(base_args(exp, standin))
        assert res.returncode == 2 and "another `rlps experiment`" in res.stderr


def test_estimate_measures_a_short_run(tmp_path, standin):
    exp = tmp_path / "exp"
    res = run_cli(base_args(exp, standin, "--max-rounds", "100", "--estimate", "--estimate-rounds", "6", "--train-args", "--round-sleep 0.1"))
    assert res.returncode == 0, res.stdout + res.stderr
    est = json.loads((exp / "estimate.json").read_text())
    cell = est["cells"]["CartPole-v1/small"]
    assert cell["rounds"] == 6 and cell["rollouts"] == 6  # the stand-in reports new env steps every round
    assert 0.09 < cell["seconds_per_round"] < 0.2
    assert est["runs"] == 6 and est["parallel"] == 1
    per_run = cell["wall"] + 94 * cell["seconds_per_round"]
    assert est["total_run_seconds"] == pytest.approx(6 * per_run, rel=1e-6)
    assert 6 * 100 * 0.1 < est["total_run_seconds"] < 6 * (100 * 0.2 + 5)
    assert not (exp / "runs").exists()  # measuring runs live under calibration/


# --------------------------------------------------------------------------- the real thing


def test_tiny_real_grid_and_report(tmp_path):
    exp = tmp_path / "exp"
    res = run_cli([str(exp), "--env", "CartPole-v1", "--rules", "sum,l-weighted", "--seeds", "2", "--max-rounds", "4",
                   "--workers", "2", "--no-progress"], timeout=600)
    assert res.returncode == 0, res.stdout + res.stderr
    assert len(done_dirs(exp)) == 4
    try:
        from rlps.experiments import report
    except ImportError:
        from experiments import report  # type: ignore[no-redef]
    import argparse

    p = argparse.ArgumentParser()
    report.add_arguments(p)
    out = tmp_path / "report"
    assert report.run(p.parse_args([str(exp), "--out", str(out), "--reps", "100"])) == 0
    md = (out / "REPORT.md").read_text()
    assert "| Baseline-sum |" in md and "| L-Weighted |" in md and "| 2/2 |" in md
    assert str(tmp_path) not in md and str(tmp_path.resolve()) not in md  # no path of this machine
    assert (out / "curves_CartPole-v1_small.png").exists()


def test_done_marker_reasons(tmp_path):
    rd = tmp_path / "r"
    rd.mkdir()
    assert store.done_state(rd) == (False, "no done.json")
    (rd / "done.json").write_text("{trunc")
    assert not store.is_done(rd)
    for reason, ok in (("round budget 4 used", True), ("env-step budget 100 used", True), ("interrupted", False),
                       ("every worker exited (see worker-*.log)", False), ("terminated (SIGTERM)", False)):
        (rd / "done.json").write_text(json.dumps({"reason": reason}))  # older done.json: judged by its reason
        assert store.is_done(rd) is ok, reason
        (rd / "done.json").write_text(json.dumps({"reason": reason, "complete": ok}))  # rlps train's field decides
        assert store.is_done(rd) is ok, reason
    (rd / "done.json").write_text(json.dumps({"reason": "round budget 4 used", "complete": False}))
    assert not store.is_done(rd)


def test_sigtermed_run_is_restarted(tmp_path, standin):
    """A run whose done.json says complete false (rlps train after SIGTERM) is redone, not skipped."""
    exp = tmp_path / "exp"
    res = run_cli(base_args(exp, standin, "--seeds", "1", "--rules", "sum", "--max-rounds", "2"))
    assert res.returncode == 0, res.stdout + res.stderr
    rd = exp / "runs" / "CartPole-v1/sum/small/seed0"
    (rd / "done.json").write_text(json.dumps({"reason": "terminated (SIGTERM)", "complete": False}))
    res = run_cli([str(exp), "--train-cmd", standin[0], "--no-progress"])
    assert res.returncode == 0 and "0 done (skipped), 1 to run" in res.stdout, res.stdout
    assert store.is_done(rd) and len(invocations(standin[1])) == 2


def test_finished_runs_with_plain_logs_are_packed_on_resume(tmp_path, standin):
    exp = tmp_path / "exp"
    res = run_cli(base_args(exp, standin, "--seeds", "2", "--rules", "sum", "--max-rounds", "2"))
    assert res.returncode == 0, res.stdout + res.stderr
    rd = exp / "runs" / "CartPole-v1/sum/small/seed0"
    # as left by a runner from before packing: plain log, absolute run_dir in settings.json
    (rd / "rounds.jsonl").write_text(store.read_round_text(rd / "rounds.jsonl.gz"))
    (rd / "rounds.jsonl.gz").unlink()
    s = json.loads((rd / "settings.json").read_text())
    (rd / "settings.json").write_text(json.dumps({**s, "run_dir": str(rd.resolve())}))
    res = run_cli([str(exp), "--train-cmd", standin[0], "--no-progress"])
    assert res.returncode == 0 and "packed the round logs of 1 run(s)" in res.stdout, res.stdout
    assert "2 done (skipped), 0 to run" in res.stdout
    assert (rd / "rounds.jsonl.gz").is_file() and not (rd / "rounds.jsonl").exists()
    assert json.loads((rd / "settings.json").read_text())["run_dir"] == "runs/CartPole-v1/sum/small/seed0"


def test_others_preset():
    g = gridmod.PRESETS["others"]()
    runs = g.runs()
    assert {e.id for e in g.envs} == {"BipedalWalker-v3", "HalfCheetah-v5", "HumanoidStandup-v5"}
    assert {r.rule for r in runs} == set(gridmod.PAPER_RULES) and g.workers == 2
    seeds = {e: sorted({r.seed for r in runs if r.env.id == e}) for e in gridmod.OTHERS_STEPS}
    assert seeds == {"BipedalWalker-v3": list(range(5)), "HalfCheetah-v5": list(range(5)), "HumanoidStandup-v5": [0, 1, 2]}
    assert len(runs) == 65 and all(e.max_env_steps == gridmod.OTHERS_STEPS[e.id] for e in g.envs)
