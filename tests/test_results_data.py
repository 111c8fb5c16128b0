"""The experiment data in the repository (docs/results/data/<preset>/): committed files only,
no paths of the machine, reports regenerate from them alone; the one rule of a finished run.

* every committed experiment folder: its committed files (the .gitignore whitelist) are copied
  into a tmp folder and `rlps report` runs on the copy; without any folder yet, a tiny synthetic
  one stands in, so the test always checks something;
* a tiny real grid (`rlps experiment` with the real `rlps train`): packed logs, portable
  records, report from the committed files alone;
* a SIGTERMed `rlps train` run: not complete, restarted by the runner, never reported.
"""

from __future__ import annotations

import argparse
import fnmatch
import gzip
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "docs" / "results" / "data"
try:
    from rlps.experiments import grid as gridmod, logs, procs, report, store
except ImportError:  # pragma: no cover
    sys.path.insert(0, str(REPO))
    from experiments import grid as gridmod, logs, procs, report, store  # type: ignore[no-redef]

#: What docs/results/data/.gitignore keeps, relative to an experiment folder.
COMMITTED = ("experiment.json", "status.json", "estimate.json", "runs/*/*/*/seed*/rounds.jsonl.gz",
             "runs/*/*/*/seed*/settings.json", "runs/*/*/*/seed*/done.json")


def committed_files(exp: Path) -> list[Path]:
    out = []
    for p in sorted(exp.rglob("*")):
        rel = p.relative_to(exp).as_posix()
        if p.is_file() and not rel.startswith("calibration/") and any(
                fnmatch.fnmatch(rel, pat) and rel.count("/") == pat.count("/") for pat in COMMITTED):
            out.append(p)
    return out


def copy_committed(exp: Path, dest: Path) -> Path:
    """The folder as a clone would have it: only the files the .gitignore keeps."""
    for p in committed_files(exp):
        q = dest / p.relative_to(exp)
        q.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(p, q)
    return dest


def machine_paths(*extra: Path) -> list[str]:
    paths = {str(REPO), str(REPO.resolve()), sys.prefix, str(Path(sys.executable).parent)}
    for e in extra:
        paths |= {str(e), str(Path(e).resolve())}
    return sorted(p for p in paths if len(p) > 1)


def assert_no_machine_paths(folder: Path, *extra: Path) -> None:
    needles = machine_paths(*extra)
    for p in committed_files(folder):
        text = gzip.decompress(p.read_bytes()).decode() if p.name.endswith(".gz") else p.read_text()
        for n in needles:
            assert n not in text, f"{p.relative_to(folder)} names {n}"


def run_report(exp: Path, out: Path, *more: str) -> str:
    p = argparse.ArgumentParser()
    report.add_arguments(p)
    assert report.run(p.parse_args([str(exp), "--out", str(out), "--reps", "200", *more])) == 0
    return (out / "REPORT.md").read_text()


def synthetic_folder(root: Path) -> Path:
    """A tiny packed experiment folder: CartPole, sum and l-weighted, 3 seeds, finished runs only."""
    exp = root / "synthetic"
    g = gridmod.Grid(name="synthetic", envs=[gridmod.EnvSpec(id="CartPole-v1", max_rounds=40)],
                     blocks=[gridmod.Block(("CartPole-v1",), ("sum", "l-weighted"), ("small",), (0, 1, 2))])
    runs = g.runs()
    exp.mkdir(parents=True)
    store.save_experiment(exp, None, g, runs, [sys.executable, "-m", "rlps.cli", "train"])
    for r in runs:
        rd = r.run_dir(exp)
        rd.mkdir(parents=True)
        (rd / "settings.json").write_text(json.dumps({"env": "CartPole-v1", "aggregator": r.rule, "seed": r.seed,
                                                      "run_dir": str((rd).resolve())}))
        with (rd / "rounds.jsonl").open("w") as f:
            for i in range(40):
                rew = 10 + (5 if r.rule == "l-weighted" else 4) * i + r.seed
                f.write(json.dumps({"round": i, "env_steps": 1000 * (i + 1), "reward_mean": rew, "time": i}) + "\n")
        (rd / "done.json").write_text(json.dumps({"reason": "round budget 40 used", "complete": True}))
    assert store.pack_finished(exp, runs) == len(runs)
    return exp


def data_folders() -> list[Path]:
    return sorted(d for d in DATA.glob("*/") if (d / "experiment.json").is_file()) if DATA.is_dir() else []


@pytest.mark.parametrize("folder", data_folders() or [None], ids=lambda d: d.name if d else "synthetic")
def test_every_data_folder_reports_from_its_committed_files(folder, tmp_path):
    """`rlps report` on the committed files of each docs/results/data/<preset>/ (a synthetic folder
    when none is there yet): tables produced, nothing of this machine named."""
    src = folder if folder is not None else synthetic_folder(tmp_path / "made")
    clone = copy_committed(src, tmp_path / "clone" / src.name)
    assert (clone / "experiment.json").is_file()
    assert_no_machine_paths(clone, tmp_path)
    assert not list(clone.rglob("rounds.jsonl")), "a plain round log would be committed"
    md = run_report(clone, tmp_path / "out")
    for section in ("## Grid", "## The paper's claims", "## Results per environment", "## Missing and incomplete runs"):
        assert section in md
    exp = logs.load_experiment(clone)
    finished = exp.complete()
    if folder is None:
        assert len(finished) == 6 and "| Baseline-sum |" in md and "| L-Weighted |" in md
    for r in finished:  # every finished run's log is there, packed
        assert (r.path / "rounds.jsonl.gz").is_file() and r.n > 0
    if finished:
        assert "## Steps to the reward threshold" in md and "## Spread across seeds" in md
        assert list((tmp_path / "out").glob("curves_*.png")), "no curve figure"


def test_packing_is_atomic_deterministic_and_read_back(tmp_path):
    rd = tmp_path / "r"
    rd.mkdir()
    lines = [json.dumps({"round": i, "env_steps": 10 * (i + 1), "reward_mean": float(i)}) for i in range(50)]
    (rd / "rounds.jsonl").write_text("\n".join(lines) + "\n")
    assert store.pack_round_log(rd)
    first = (rd / "rounds.jsonl.gz").read_bytes()
    assert not (rd / "rounds.jsonl").exists() and not (rd / "rounds.jsonl.gz.tmp").exists()
    assert store.read_round_text(store.round_log_path(rd)).splitlines() == lines
    recs, problems = logs.read_round_log(store.round_log_path(rd))
    assert [r["round"] for r in recs] == list(range(50)) and problems == []
    # packing the same log again gives the same bytes (no name, no time in the gzip header)
    (rd / "rounds.jsonl").write_text("\n".join(lines) + "\n")
    assert store.round_log_path(rd).name == "rounds.jsonl"  # a plain log (written again) wins
    assert store.pack_round_log(rd) and (rd / "rounds.jsonl.gz").read_bytes() == first
    assert not store.pack_round_log(rd)  # nothing left to pack
    # a .gz cut short reads as far as it goes, like a plain log with a truncated last line
    (rd / "rounds.jsonl.gz").write_bytes(first[: len(first) // 2])
    recs, _ = logs.read_round_log(store.round_log_path(rd))
    assert 0 < len(recs) < 50


def test_settings_made_portable(tmp_path):
    exp = tmp_path / "exp"
    rd = exp / "runs" / "E" / "sum" / "small" / "seed0"
    rd.mkdir(parents=True)
    (rd / "settings.json").write_text(json.dumps({"run_dir": str(rd), "tensorboard": str(rd / "tb"), "env": "E",
                                                  "other": "/somewhere/else"}))
    assert store.portable_settings(rd, exp)
    s = json.loads((rd / "settings.json").read_text())
    assert s["run_dir"] == "runs/E/sum/small/seed0" and s["tensorboard"] == "runs/E/sum/small/seed0/tb"
    assert s["other"] == "/somewhere/else"  # outside the folder: left as given
    assert store.portable_command(["/x/y/.venv/bin/rlps", "train"]) == ["rlps", "train"]
    assert store.portable_command(["/usr/bin/python3", "-m", "rlps.cli", "train"]) == ["python3", "-m", "rlps.cli", "train"]


def test_one_rule_of_a_finished_run(tmp_path):
    rd = tmp_path / "r"
    rd.mkdir()
    cases = [({"reason": "round budget 4 used", "complete": True}, True),
             ({"reason": "terminated (SIGTERM)", "complete": False}, False),
             ({"reason": "interrupted", "complete": False}, False),
             ({"reason": "env-step budget 100 used", "complete": False}, False),  # the field decides
             ({"reason": "terminated (SIGTERM)"}, False),  # older done.json: the reason, by the same rule
             ({"reason": "every worker exited (see worker-*.log)"}, False),
             ({"reason": "target reward 475 reached (mean 480.0 over 5 rollouts)"}, True),
             ({"reason": "time budget 60 s used"}, True),
             ([1, 2], False)]
    for data, ok in cases:
        (rd / "done.json").write_text(json.dumps(data))
        assert store.is_done(rd) is ok, data


# --------------------------------------------------------------------------- with the real `rlps train`


def experiment_cli(args, timeout=600):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH", "")) if p))
    return subprocess.run([sys.executable, "-m", "rlps.experiments", "experiment", *args], env=env,
                          capture_output=True, text=True, timeout=timeout)


def test_tiny_real_grid_is_portable_and_reports_from_a_clone(tmp_path):
    """A real 2-run grid: logs packed, nothing of this machine recorded, the committed files of the
    folder moved elsewhere still report, and the runner there finds every run done."""
    exp = tmp_path / "exp"
    res = experiment_cli([str(exp), "--env", "CartPole-v1", "--rules", "sum,l-weighted", "--seeds", "1",
                          "--max-rounds", "3", "--no-progress"])
    assert res.returncode == 0, res.stdout + res.stderr
    for key in ("CartPole-v1/sum/small/seed0", "CartPole-v1/l-weighted/small/seed0"):
        rd = exp / "runs" / key
        assert (rd / "rounds.jsonl.gz").is_file() and not (rd / "rounds.jsonl").exists()
        assert json.loads((rd / "settings.json").read_text())["run_dir"] == f"runs/{key}"
    assert json.loads((exp / "experiment.json").read_text())["train_cmd"][-1] == "train"
    assert_no_machine_paths(exp, tmp_path)
    clone = copy_committed(exp, tmp_path / "elsewhere" / "exp")
    md = run_report(clone, tmp_path / "out", "--no-figures")
    assert "| Baseline-sum |" in md and "| L-Weighted |" in md and str(tmp_path) not in md
    res = experiment_cli([str(clone), "--dry-run"])
    assert res.returncode == 0 and "done 2, cut off (will restart) 0, to start 0" in res.stdout, res.stdout


def test_sigtermed_run_is_not_complete_and_never_reported(tmp_path):
    """`rlps train` stopped by SIGTERM writes done.json with complete false: the runner restarts it,
    the report leaves it out (and says so)."""
    g = gridmod.Grid(name="t", envs=[gridmod.EnvSpec(id="CartPole-v1", max_rounds=100_000)],
                     blocks=[gridmod.Block(("CartPole-v1",), ("sum",), ("small",), (0,))])
    (run,) = g.runs()
    exp = tmp_path / "exp"
    exp.mkdir()
    store.save_experiment(exp, None, g, [run], ["rlps", "train"])
    rd = run.run_dir(exp)
    rd.parent.mkdir(parents=True)
    proc = subprocess.Popen(procs.default_train_cmd() + run.train_argv("."), cwd=exp, start_new_session=True,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 180
        while not ((rd / "rounds.jsonl").is_file() and (rd / "rounds.jsonl").read_text().count("\n") >= 2):
            assert proc.poll() is None and time.monotonic() < deadline, "the run did not get going"
            time.sleep(0.2)
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    done = json.loads((rd / "done.json").read_text())
    assert proc.returncode != 0 and done["complete"] is False and "SIGTERM" in done["reason"], out
    assert store.done_state(rd) == (False, f"done.json says not complete: {done['reason']}")
    assert store.pack_finished(exp, [run]) == 0 and (rd / "rounds.jsonl").exists()  # not packed: not finished
    exp_logs = logs.load_experiment(exp)
    assert exp_logs.complete() == [] and [r.key for r in exp_logs.incomplete()] == [run.key]
    md = run_report(exp, tmp_path / "out", "--no-figures")
    assert "0 of 1 in the grid" in md and "terminated (SIGTERM)" in md
    res = experiment_cli([str(exp), "--dry-run"])
    assert res.returncode == 0 and "done 0, cut off (will restart) 1" in res.stdout, res.stdout


def test_decide_known_answers():
    from rlps.experiments import claims

    # a clear effect the paper claims (160 %): interval above 100 and around 160
    assert claims.decide(130.0, 190.0, 100.0, paper=160.0).label == claims.SUPPORTED
    # a clear contradiction: the paper claims a gain, our interval is wholly below 100
    v = claims.decide(60.0, 95.0, 100.0, paper=160.0)
    assert v.label == claims.CONTRADICTED
    # undecided: the interval holds both no effect and the paper's figure
    assert claims.decide(80.0, 170.0, 100.0, paper=160.0).label == claims.UNDECIDED
    # direction confirmed but the paper's size is outside: not supported, not contradicted
    v = claims.decide(105.0, 120.0, 100.0, paper=160.0)
    assert v.label == claims.UNDECIDED and "above our interval" in v.why
    # a claimed loss (BipedalWalker L-Weighted 93.92 %), and the opposite finding
    assert claims.decide(85.0, 97.0, 100.0, paper=93.92).label == claims.SUPPORTED
    assert claims.decide(101.0, 110.0, 100.0, paper=93.92).label == claims.CONTRADICTED
    # a claim of no difference (CartPole L-Weighted 99.92 %): margin 2 percentage points
    assert claims.decide(98.5, 101.5, 100.0, paper=99.92).label == claims.SUPPORTED
    assert claims.decide(90.0, 110.0, 100.0, paper=99.92).label == claims.UNDECIDED
    assert claims.decide(105.0, 112.0, 100.0, paper=99.92).label == claims.CONTRADICTED
    # a sentence without a figure (softmax "worse"): direction only; P(X > Y) against 0.5
    assert claims.decide(-30.0, -5.0, 0.0, direction=-1).label == claims.SUPPORTED
    v = claims.decide(-30.0, 5.0, 0.0, direction=-1)  # no paper figure: only "no effect" can be in it
    assert v.label == claims.UNDECIDED and v.why == "interval contains no effect"
    assert claims.decide(0.62, 0.9, 0.5, direction=1, margin=0.05).label == claims.SUPPORTED
    assert claims.decide(0.1, 0.5, 0.5, direction=1, margin=0.05).label == claims.CONTRADICTED
    # no interval: never decided
    assert claims.decide(None, None, 100.0, paper=160.0).label == claims.UNDECIDED


def synthetic_runs(exp: Path, g, level: dict[str, float], seed: int, round_noise: float = 0.0) -> None:
    """Every run of grid ``g`` as a complete 50-round log at its rule's ``level`` plus a per-run
    offset of seed noise (sd 20) and per-round noise (sd ``round_noise``), saved as an
    experiment in ``exp``."""
    runs = g.runs()
    exp.mkdir()
    store.save_experiment(exp, None, g, runs, ["rlps", "train"])
    rng = np.random.default_rng(seed)
    for r in runs:
        rd = r.run_dir(exp)
        rd.mkdir(parents=True)
        noise = rng.normal(0, 20)
        with (rd / "rounds.jsonl").open("w") as f:
            for i in range(50):
                reward = level[r.rule] + noise + (rng.normal(0, round_noise) if round_noise else 0.0)
                f.write(json.dumps({"round": i, "env_steps": 1000 * (i + 1), "reward_mean": reward}) + "\n")
        (rd / "done.json").write_text(json.dumps({"reason": "round budget 50 used", "complete": True}))


def test_claims_on_synthetic_runs_of_known_answers(tmp_path):
    """Ten seeds each on a LunarLander-like cell: L-Weighted clearly ahead of Baseline-sum (positive
    rewards, so % = ratio): the claimed direction is supported, and the smallest detectable
    difference is the interval's half-width."""
    exp = tmp_path / "exp"
    g = gridmod.Grid(name="k", envs=[gridmod.EnvSpec(id="HalfCheetah-v5", max_rounds=50)],
                     blocks=[gridmod.Block(("HalfCheetah-v5",), ("sum", "r-weighted", "l-weighted"), ("small",), tuple(range(10)))])
    # paper: L 109.84 %, R 99.67 %
    synthetic_runs(exp, g, {"sum": 1000.0, "r-weighted": 1000.0, "l-weighted": 1100.0}, seed=0)
    md = run_report(exp, tmp_path / "out", "--no-figures")
    claims_part = md[md.index("## The paper's claims"):md.index("## Definitions")]
    row = next(line for line in claims_part.splitlines() if line.startswith("| HalfCheetah-v5: L-Weighted R̄ %"))
    assert "**supported**" in row, row
    row = next(line for line in claims_part.splitlines() if line.startswith("| HalfCheetah-v5: R-Weighted R̄ %"))
    assert "**supported**" in row or "**undecided at this power**" in row, row  # 99.67 %: a no-difference claim
    row = next(line for line in claims_part.splitlines() if "P(L-Weighted > Baseline-sum)" in line)
    assert "**supported**" in row, row
    # the same claim in reward units: +100 with seed noise of 20, so an interval well above 0
    row = next(line for line in claims_part.splitlines() if line.startswith("| HalfCheetah-v5: L-Weighted R̄ - Baseline-sum R̄ |"))
    assert "**supported**" in row and "higher (109.84 %)" in row, row
    point = float(row.split("|")[3].split("[")[0].replace(",", ""))
    assert 60 < point < 140, row


def test_network_claims_in_reward_units_where_the_percent_is_undefined(tmp_path):
    """The large-network case: Baseline-sum's mean reward is negative, so the paper's % of it is
    undefined, but the difference of means in reward units is not. L-Weighted 150 above
    Baseline-sum with seed noise 20 gives a supported "higher" row; R-Weighted at the same level
    as Baseline-sum cannot contradict "about equal"."""
    exp = tmp_path / "exp"
    g = gridmod.Grid(name="n", envs=[replace(gridmod.LUNAR, max_rounds=50)],
                     blocks=[gridmod.Block((gridmod.LUNAR.label,), ("sum", "r-weighted", "l-weighted"), ("small", "large"),
                                           tuple(range(5)))])
    synthetic_runs(exp, g, {"sum": -400.0, "r-weighted": -400.0, "l-weighted": -250.0}, seed=1)
    md = run_report(exp, tmp_path / "out", "--no-figures")
    lines = md[md.index("## The paper's claims"):md.index("## Definitions")].splitlines()
    label = f"| {gridmod.LUNAR.label} (large network):"
    row = next(x for x in lines if x.startswith(f"{label} L-Weighted R̄ - Baseline-sum R̄ |"))
    assert "**supported**" in row and "higher (no figure)" in row, row
    point = float(row.split("|")[3].split("[")[0].replace(",", ""))
    assert 100 < point < 200, row
    row = next(x for x in lines if x.startswith(f"{label} R-Weighted R̄ - Baseline-sum R̄ |"))
    assert "equal (no figure)" in row and "**contradicted**" not in row, row


def test_spread_across_seeds_has_no_interval_when_resamples_draw_a_single_run(tmp_path):
    """With 3 seeds, one resample in nine draws the same run three times on one side: no spread
    across seeds. Those are undefined, not ratios of rounding residues (which gave intervals up
    to 1e18 %), so the row has no interval; with 10 seeds it has a finite one."""
    for seeds, want_interval in ((3, False), (10, True)):
        exp = tmp_path / f"exp{seeds}"
        g = gridmod.Grid(name="s", envs=[gridmod.EnvSpec(id="HalfCheetah-v5", max_rounds=50)],
                         blocks=[gridmod.Block(("HalfCheetah-v5",), ("sum", "r-weighted"), ("small",), tuple(range(seeds)))])
        synthetic_runs(exp, g, {"sum": 1000.0, "r-weighted": 1000.0}, seed=2, round_noise=5.0)
        md = run_report(exp, tmp_path / f"out{seeds}", "--no-figures")
        lines = md[md.index("## The paper's claims"):md.index("## Definitions")].splitlines()
        row = next(x for x in lines if x.startswith("| HalfCheetah-v5: R-Weighted spread across seeds"))
        ours = row.split("|")[3]
        if want_interval:
            lo, hi = (float(v.replace(",", "")) for v in ours.split("[")[1].split("]")[0].split(","))
            assert 0 < lo < hi < 1000, row
        else:
            assert "[" not in ours and "no interval" in row, row
