"""The report's math on inputs with known answers, and the report end to end on
synthetic round logs (docs/round-log.md format). Fast: about 10-20 s."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
try:
    from rlps.experiments import grid as gridmod, logs, markdown, paper, report, stats, store
except ImportError:  # before pyproject maps rlps.experiments -> experiments/
    sys.path.insert(0, str(REPO))
    from experiments import grid as gridmod, logs, markdown, paper, report, stats, store  # type: ignore[no-redef]


# --------------------------------------------------------------------------- R̄ and R̄_end


def test_r_bar_and_end_on_a_ramp():
    r = np.arange(100, dtype=float)
    assert stats.r_bar(r) == pytest.approx(49.5)
    assert stats.end_window(100) == 10
    assert stats.r_bar_end(r) == pytest.approx(np.mean(np.arange(90, 100)))  # 94.5


@pytest.mark.parametrize("n,window", [(1, 1), (5, 1), (10, 1), (11, 2), (15, 2), (20, 2), (101, 11), (1000, 100)])
def test_end_window_is_ceil_of_a_tenth(n, window):
    assert stats.end_window(n) == window


def test_r_bar_end_fraction():
    r = [0.0] * 50 + [1.0] * 50
    assert stats.r_bar_end(r, 0.5) == 1.0
    assert stats.r_bar_end(r, 1.0) == 0.5
    with pytest.raises(ValueError):
        stats.r_bar([])


# --------------------------------------------------------------------------- % of Baseline-sum (the paper's own tables)


def test_percent_lunarlander_r_bar_all_negative_is_shifted():
    # Table lunar, R̄ column: all five negative -> shift by the most negative (-132.84)
    v = {"r-weighted": -52.69, "l-weighted": -6.41, "sum": -53.94, "avg": -132.84, "fedavg": -121.93}
    p = stats.percent_of_baseline(v)
    assert p.mode == "shifted" and p.shift == -132.84
    expected = {"r-weighted": 101.59, "l-weighted": 160.24, "sum": 100.0, "avg": 0.0, "fedavg": 13.82}
    for k, e in expected.items():
        assert p.percent[k] == pytest.approx(e, abs=0.02), k


def test_percent_lunarlander_r_bar_end_two_negative_are_zero():
    # Table lunar, R̄_end column: two of five negative -> plain ratio, negatives 0 %
    v = {"r-weighted": 84.55, "l-weighted": 108.01, "sum": 78.39, "avg": -36.45, "fedavg": -30.28}
    p = stats.percent_of_baseline(v)
    assert p.mode == "ratio"
    expected = {"r-weighted": 107.85, "l-weighted": 137.79, "sum": 100.0, "avg": 0.0, "fedavg": 0.0}
    for k, e in expected.items():
        assert p.percent[k] == pytest.approx(e, abs=0.02), k


def test_percent_cartpole_and_bipedal_rows():
    cart = {"r-weighted": 269.35, "l-weighted": 269.35, "sum": 269.55, "avg": 262.62, "actorsum": -289.98, "actoravg": -346.20}
    p = stats.percent_of_baseline(cart)
    assert p.mode == "ratio"
    assert p.percent["l-weighted"] == pytest.approx(99.92, abs=0.01)
    assert p.percent["avg"] == pytest.approx(97.43, abs=0.01)
    assert p.percent["actorsum"] == 0.0 and p.percent["actoravg"] == 0.0
    bw = {"r-weighted": 156.95, "l-weighted": 138.64, "sum": 147.62, "fedavg": -104.71}
    p = stats.percent_of_baseline(bw)
    assert p.percent["r-weighted"] == pytest.approx(106.32, abs=0.01)
    assert p.percent["l-weighted"] == pytest.approx(93.92, abs=0.01)
    assert p.percent["fedavg"] == 0.0


def test_percent_majority_boundary():
    # two of four negative is "one or two": ratio; three of four is "most": shift
    two = stats.percent_of_baseline({"sum": 10.0, "a": 20.0, "b": -5.0, "c": -1.0})
    assert two.mode == "ratio" and two.percent == {"sum": 100.0, "a": 200.0, "b": 0.0, "c": 0.0}
    three = stats.percent_of_baseline({"sum": 10.0, "a": -20.0, "b": -5.0, "c": -10.0})
    assert three.mode == "shifted" and three.shift == -20.0
    assert three.percent["sum"] == 100.0
    assert three.percent["a"] == 0.0
    assert three.percent["b"] == pytest.approx(100 * 15 / 30)


def test_percent_negative_baseline_and_undefined_cases():
    # baseline is the most negative: after the shift it is 0 -> undefined
    p = stats.percent_of_baseline({"sum": -10.0, "a": -5.0, "b": 30.0})
    assert p.mode == "undefined" and all(v is None for v in p.percent.values())
    # a missing rule (NaN) is left out and gets None
    p = stats.percent_of_baseline({"sum": 10.0, "a": float("nan"), "b": 5.0})
    assert p.percent == {"sum": 100.0, "a": None, "b": 50.0}
    # no baseline at all
    assert stats.percent_of_baseline({"a": 1.0}).mode == "undefined"


def test_percent_negative_baseline_shift_value():
    p = stats.percent_of_baseline({"sum": -10.0, "a": -20.0, "b": 30.0})
    # two of three negative -> "most" -> shift by the most negative, -20
    assert p.mode == "shifted" and p.shift == -20.0
    assert p.percent["b"] == pytest.approx(100 * 50 / 10)
    # the baseline alone is negative: a ratio to it means nothing, so it is shifted too; being the
    # lowest value, it becomes 0 and every percentage is undefined
    p = stats.percent_of_baseline({"sum": -10.0, "a": 20.0, "b": 30.0})
    assert p.mode == "undefined"


# --------------------------------------------------------------------------- running score and steps to threshold


def test_running_score_recursion():
    s = stats.running_score([10.0, 0.0, 0.0])
    assert s.tolist() == pytest.approx([10.0, 9.0, 8.1])


def test_steps_to_threshold_after_a_jump():
    # 5 rounds at 0, then 100 for ever: running = 100 (1 - 0.9^k) >= 80 first at k = 16
    k = math.ceil(math.log(0.2) / math.log(0.9))
    assert k == 16
    rewards = [0.0] * 5 + [100.0] * 40
    steps = [1000 * (i + 1) for i in range(len(rewards))]
    assert stats.steps_to_threshold(steps, rewards, 80.0) == steps[5 + k - 1] == 21_000
    # the raw reward crosses at round 5, the running score much later
    assert stats.steps_to_threshold(steps, rewards, 80.0, alpha=0.0) == steps[5]
    assert stats.steps_to_threshold(steps, rewards, 100.5) is None
    assert stats.steps_to_threshold([7], [90.0], 80.0) == 7  # starts at the first reward


def test_running_score_counts_each_rollout_once():
    # 3 rollouts of 4 rounds (K x M epoch rounds repeat the rollout's reward, report no new env steps)
    steps = [100, 100, 100, 100, 200, 200, 200, 200, 300, 300, 300, 300]
    rewards = [0.0] * 4 + [100.0] * 4 + [100.0] * 4
    assert stats.rollout_rounds(steps).tolist() == [0, 4, 8]
    # per rollout: 0, 10, 19 -> never >= 15 after the 2nd rollout, at the 3rd (19 >= 15)
    assert stats.steps_to_threshold(steps, rewards, 15.0) == 300
    assert stats.steps_to_threshold(steps, rewards, 19.5) is None
    assert stats.rollout_rounds([]).tolist() == []


def test_steps_summary_and_percent():
    s = stats.summarize_steps([100, 200, None], [500, 500, 500])
    assert s.steps == 200 and s.reached == 2 and s.text() == "200"
    never = stats.summarize_steps([None, None, 300], [500, 600, 700])
    assert never.steps is None and never.text() == "600+"
    even = stats.summarize_steps([100, None], [500, 500])  # the median run did not get there
    assert even.steps is None
    base = stats.StepsSummary(122, 150, 10, 10)
    rw = stats.StepsSummary(117, 150, 10, 10)
    assert stats.steps_percent(base, rw)[0] == pytest.approx(104.27, abs=0.01)  # paper 104.28
    assert stats.steps_percent(stats.StepsSummary(829, 1500, 10, 10), stats.StepsSummary(1137, 1500, 10, 10))[0] == pytest.approx(72.9, abs=0.05)
    assert stats.steps_percent(base, never) == (0.0, "0.0%")
    assert stats.steps_percent(never, never) == (None, "n/a")
    lower = stats.steps_percent(never, rw)
    assert lower[1].startswith(">") and lower[0] == pytest.approx(100 * 600 / 117)


# --------------------------------------------------------------------------- spread and curves


def test_mean_seed_std():
    assert stats.mean_seed_std([[0.0] * 10, [2.0] * 10]) == pytest.approx(math.sqrt(2))
    assert stats.mean_seed_std([[1.0, 2.0]]) is None
    # cut to the shortest run
    assert stats.mean_seed_std([[0.0, 0.0, 100.0], [2.0, 2.0]]) == pytest.approx(math.sqrt(2))


def test_mean_curve_ci_is_the_t_interval():
    from scipy import stats as sps

    xs = [np.array([0.0, 10.0]), np.array([0.0, 10.0]), np.array([0.0, 10.0])]
    ys = [np.array([1.0, 1.0]), np.array([2.0, 2.0]), np.array([3.0, 3.0])]
    g, m, lo, hi = stats.mean_curve_ci(xs, ys, points=5)
    assert g.tolist() == [0.0, 2.5, 5.0, 7.5, 10.0]
    half = sps.t.ppf(0.975, 2) * 1.0 / math.sqrt(3)
    assert np.allclose(m, 2.0) and np.allclose(hi - m, half) and np.allclose(m - lo, half)
    # interpolation onto the shared range
    g, m, _, _ = stats.mean_curve_ci([np.array([0.0, 10.0]), np.array([5.0, 20.0])], [np.array([0.0, 10.0]), np.array([0.0, 0.0])], points=2)
    assert g.tolist() == [5.0, 10.0] and m.tolist() == [2.5, 5.0]


def test_minmax_normalise():
    n, lo, hi = stats.minmax_normalise({"a": [0.0, 10.0], "b": [5.0]})
    assert (lo, hi) == (0.0, 10.0) and n["a"].tolist() == [0.0, 1.0] and n["b"].tolist() == [0.5]
    n, _, _ = stats.minmax_normalise({"a": [3.0, 3.0]})
    assert n["a"].tolist() == [0.0, 0.0]


def test_bootstrap_percent_known_cases():
    # constant runs: the interval collapses onto the point
    iv = stats.bootstrap_percent({"sum": [10.0] * 5, "a": [12.0] * 5}, reps=200)
    assert iv["a"] == pytest.approx((120.0, 120.0)) and iv["sum"] == pytest.approx((100.0, 100.0))
    # undefined too often -> None
    iv = stats.bootstrap_percent({"sum": [-10.0] * 3, "a": [5.0] * 3}, reps=100)
    assert iv["a"] is None


# --------------------------------------------------------------------------- rliable


def _need_rliable():
    err = stats.rliable_error()
    if err:
        pytest.fail(f"rliable does not import in this environment ({err}); with pandas 3 arch 7.x breaks: pin pandas<3")


def test_rliable_imports():
    _need_rliable()


def test_iqm_interval_of_constant_scores():
    _need_rliable()
    iv = stats.iqm_interval(np.full((10, 3), 7.5), reps=200)
    assert (iv.point, iv.lo, iv.hi) == pytest.approx((7.5, 7.5, 7.5))


def test_iqm_interval_matches_the_large_sample_analytic_interval():
    """For N(0, 1) the 25 % trimmed mean has asymptotic variance
    [int_{-c}^{c} x^2 phi + 2 a c^2] / (1 - 2a)^2 / n, c = Phi^-1(0.75), a = 0.25."""
    _need_rliable()
    from scipy import stats as sps

    n = 2000
    x = np.random.default_rng(1).standard_normal((n, 1))
    c = sps.norm.ppf(0.75)
    inner = (2 * sps.norm.cdf(c) - 1) - 2 * c * sps.norm.pdf(c)
    var = (inner + 2 * 0.25 * c * c) / (1 - 2 * 0.25) ** 2 / n
    half = 1.959964 * math.sqrt(var)  # ~0.048
    iv = stats.iqm_interval(x, reps=1000, seed=3)
    assert (iv.hi - iv.lo) / 2 == pytest.approx(half, rel=0.15)
    assert iv.lo < iv.point < iv.hi
    assert abs(iv.point) < 3 * math.sqrt(var)
    # reproducible for a given seed, and leaves numpy's global RNG alone
    np.random.seed(123)
    before = np.random.random()
    np.random.seed(123)
    assert stats.iqm_interval(x, reps=1000, seed=3) == iv
    assert np.random.random() == before


def test_probability_of_improvement_fully_separated_is_one():
    _need_rliable()
    x = np.arange(10, 20, dtype=float).reshape(10, 1)
    y = np.arange(0, 10, dtype=float).reshape(10, 1)
    iv = stats.improvement_interval(x, y, reps=200)
    assert (iv.point, iv.lo, iv.hi) == (1.0, 1.0, 1.0)
    assert stats.improvement_interval(y, x, reps=200).point == 0.0
    assert stats.improvement_interval(x, x, reps=200).point == 0.5
    # two tasks, separated on one, reversed on the other -> 0.5 on average
    x2 = np.hstack([x, y])
    y2 = np.hstack([y, x])
    assert stats.improvement_interval(x2, y2, reps=200).point == pytest.approx(0.5)


# --------------------------------------------------------------------------- the report end to end


def write_run(run_dir: Path, rule: str, env_id: str, seed: int, rewards, steps_per_round=2000, workers=2, done=True, net="small"):
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "settings.json").write_text(json.dumps({"env": env_id, "aggregator": rule, "workers": workers, "seed": seed, "net": net}))
    with (run_dir / "rounds.jsonl").open("w") as f:
        for i, r in enumerate(rewards):
            ws = [
                {"id": f"w{j}", "index": j, "reward": float(r), "loss": 0.1, "weight": 1.0, "samples": steps_per_round // workers,
                 "env_steps": steps_per_round // workers, "lag": 0.01}
                for j in range(workers)
            ]
            rec = {"round": i, "version": i + 1, "time": 0.5 * (i + 1), "wall": 1.7e9 + i, "env_steps": steps_per_round * (i + 1),
                   "round_env_steps": steps_per_round, "reward_mean": float(r), "loss_mean": 0.1, "aggregator": rule,
                   "workers": ws, "dropped": [], "timed_out": False, "duration": 0.4}
            f.write(json.dumps(rec) + "\n")
    if done:
        (run_dir / "done.json").write_text(json.dumps({"reason": f"round budget {len(rewards)} used", "complete": True,
                                                       "rounds": len(rewards)}))


def synthetic_experiment(root: Path) -> Path:
    """CartPole: 3 rules x 3 seeds (+ one seed of avg missing); LunarLander (continuous): 3 rules x 3 seeds on
    small, sum and l-weighted on medium, r-weighted-normalized on small; one run cut off."""
    exp = root / "exp"
    g = gridmod.Grid(
        name="synthetic",
        envs=[gridmod.EnvSpec(id="CartPole-v1", max_rounds=100), gridmod.EnvSpec(id="LunarLander-v3", label="LunarLander-v3-continuous", kwargs={"continuous": True}, max_rounds=60)],
        blocks=[
            gridmod.Block(("CartPole-v1",), ("sum", "l-weighted", "avg"), ("small",), (0, 1, 2)),
            gridmod.Block(("LunarLander-v3-continuous",), ("sum", "r-weighted", "l-weighted"), ("small",), (0, 1, 2)),
            gridmod.Block(("LunarLander-v3-continuous",), ("sum", "l-weighted"), ("medium",), (0, 1, 2)),
            gridmod.Block(("LunarLander-v3-continuous",), ("r-weighted-normalized",), ("small",), (0, 1, 2)),
        ],
    )
    runs = g.runs()
    exp.mkdir(parents=True)
    store.save_experiment(exp, None, g, runs, ["rlps", "train"])
    t = np.arange(100, dtype=float)
    tl = np.arange(60, dtype=float)
    for r in runs:
        if r.key == "CartPole-v1/avg/small/seed2":
            continue  # missing
        rd = r.run_dir(exp)
        off = r.seed - 1.0  # cancels in the mean over seeds 0, 1, 2
        if r.env.id == "CartPole-v1":
            slope = {"sum": 4.0, "l-weighted": 4.5, "avg": 3.0}[r.rule]
            rewards = 10.0 + slope * t + off
        else:
            base = {"sum": -200.0, "r-weighted": -180.0, "l-weighted": -150.0, "r-weighted-normalized": -220.0}[r.rule]
            rewards = base + 4.0 * tl + off * 5 + (2.0 if r.net == "medium" else 0.0)
        cut = r.key == "LunarLander-v3-continuous/l-weighted/medium/seed2"
        write_run(rd, r.rule, r.env.id, r.seed, rewards[:30] if cut else rewards, done=not cut, net=r.net)
    # a truncated last line (run killed while writing) must be ignored
    with (exp / "runs/CartPole-v1/sum/small/seed0/rounds.jsonl").open("a") as f:
        f.write('{"round": 100, "env_ste')
    return exp


def test_report_end_to_end(tmp_path):
    exp = synthetic_experiment(tmp_path)
    out = tmp_path / "out"
    import argparse

    p = argparse.ArgumentParser()
    report.add_arguments(p)
    args = p.parse_args([str(exp), "--out", str(out), "--reps", "200"])
    assert report.run(args) == 0
    md = (out / "REPORT.md").read_text()

    # CartPole sum: reward 10 + 4 t (+ seed offsets that cancel): R̄ = 10 + 4 * 49.5 = 208, R̄_end = 10 + 4 * 94.5 = 388
    assert "| Baseline-sum | 208.00 (100.00%) | 388.00 (100.00%) | 3/3 |" in md
    # l-weighted: 10 + 4.5 * 49.5 = 232.75 -> 111.90 %
    assert f"| L-Weighted | 232.75 ({100 * 232.75 / 208:.2f}%) |" in md
    # avg has 2 of 3 seeds (mean of offsets -1, 0 -> -0.5): 10 + 3 * 49.5 - 0.5 = 158
    assert "| Baseline-avg | 158.00" in md and "| 2/3 |" in md
    # LunarLander small: sum -200 + 4 * 29.5 = -82, r-weighted -62, l-weighted -32: all negative -> shifted by -82
    assert "| Baseline-sum | -82.00 (n/a) |" in md  # the baseline is the most negative: undefined
    assert "undefined" in md
    # R̄_end LunarLander: last 6 rounds mean t = 56.5: sum 26, r 46, l 76: positive -> ratio
    assert "| R-Weighted | -62.00 (n/a) | 46.00 (176.92%) |" in md

    # steps to threshold: CartPole threshold 400 is never reached by the running score of sum (max 406 raw,
    # running lags) -> '+', the rest is checked against stats directly
    cp_sum = [10.0 + 4.0 * t + (s - 1.0) for s in range(3) for t in [np.arange(100.0)]]
    per = [stats.steps_to_threshold(2000 * (np.arange(100) + 1), r, 400.0) for r in cp_sum]
    expected = stats.summarize_steps(per, [200_000] * 3).text()
    assert f"{expected} (" in md
    # CartPole l-weighted does reach 400; Baseline-sum does not, so the % is a lower bound (training length / steps)
    cp_l = [10.0 + 4.5 * np.arange(100.0) + (s - 1.0) for s in range(3)]
    per = [stats.steps_to_threshold(2000 * (np.arange(100) + 1), r, 400.0) for r in cp_l]
    assert all(p is not None for p in per)
    lw = stats.summarize_steps(per, [200_000] * 3)
    assert f"| L-Weighted | {lw.text()} (3/3) |" in md
    assert f">{100 * 200_000 / lw.steps:.2f}%" in md
    # LunarLander threshold 80: the running score of l-weighted peaks below it -> training length with '+'
    assert "| L-Weighted | " + lw.text() + " (3/3) | 120,000+ (0/3) |" in md

    # spread table: seeds differ by constant offsets -1, 0, 1 -> std 1 (CartPole), 5 (LunarLander small)
    assert "| Baseline-sum | 1.00 | 5.00 |" in md

    # missing and incomplete are reported, not invented
    assert "CartPole-v1/avg/small" in md and "| CartPole-v1/avg/small | 2 |" in md
    assert "LunarLander-v3-continuous/l-weighted/medium/seed2" in md
    # sections
    for heading in ("## Steps to the reward threshold", "## Spread across seeds", "## Interquartile mean and probability of improvement",
                    "## Network size", "## Softmax (normalized) weights", "## Definitions", "## Missing and incomplete runs"):
        assert heading in md, heading
    figures = ["curves_CartPole-v1_small.png", "curves_LunarLander-v3-continuous_small.png", "netsize_LunarLander-v3-continuous.png",
               "softmax_LunarLander-v3-continuous_small_r-weighted.png", "bars_vs_sum.png"]
    if stats.rliable_error():  # reported as missing (test_rliable_imports fails on its own)
        assert "rliable could not be imported" in md
    else:
        assert "### All environments (normalised per environment)" in md
        # P(l-weighted > sum) on CartPole: fully separated (232 vs 208 +- 1) -> 1.00 [1.00, 1.00]
        cart_rl = md.split("### CartPole-v1 (small network)")[-1].split("###")[0]
        assert "| L-Weighted | 3 |" in cart_rl and "1.00 [1.00, 1.00]" in cart_rl
        figures.append("probability_of_improvement.png")

    pngs = sorted(p.name for p in out.glob("*.png"))
    for name in figures:
        assert name in pngs, (name, pngs)
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
        assert f"]({name})" in md


def test_report_without_experiment_json_and_with_nothing(tmp_path):
    exp = tmp_path / "e"
    write_run(exp / "runs/CartPole-v1/sum/small/seed0", "sum", "CartPole-v1", 0, [1.0, 2.0, 3.0])
    loaded = logs.load_experiment(exp)
    assert loaded.expected is None and len(loaded.complete()) == 1
    assert loaded.envs["CartPole-v1"].id == "CartPole-v1" and loaded.threshold("CartPole-v1") == 400.0
    out = tmp_path / "o"
    path = report.Report(loaded, report.Options(out, reps=50, figures=False)).write()
    md = path.read_text()
    assert "| Baseline-sum | 2.00 (100.00%) | 3.00 (100.00%) | 1 |" in md
    assert "nothing can be reported missing" in md
    (tmp_path / "empty").mkdir()
    import argparse

    p = argparse.ArgumentParser()
    report.add_arguments(p)
    assert report.run(p.parse_args([str(tmp_path / "empty"), "--out", str(out)])) == 2


def test_report_marks_missing_cells_and_invents_nothing(tmp_path):
    import shutil

    exp = synthetic_experiment(tmp_path)
    shutil.rmtree(exp / "runs" / "LunarLander-v3-continuous")
    shutil.rmtree(exp / "runs" / "CartPole-v1" / "sum")
    out = tmp_path / "out"
    md = report.Report(logs.load_experiment(exp), report.Options(out, reps=50)).write().read_text()
    assert "| Baseline-sum | missing | missing | 0/3 |" in md
    assert "| L-Weighted | 232.75 (n/a) | 435.25 (n/a) | 3/3 |" in md  # no baseline: no percentage
    ll = md.split("### LunarLander-v3-continuous (small network)")[1].split("##")[0]
    assert ll.count("| missing | missing | 0/3 |") == 3
    assert "| CartPole-v1/sum/small | 0, 1, 2 |" in md and "| LunarLander-v3-continuous/sum/medium | 0, 1, 2 |" in md
    assert "22 run(s) of the grid have no finished round log" in md
    pngs = {p.name for p in out.glob("*.png")}
    assert pngs == {"curves_CartPole-v1_small.png"}  # nothing drawn for cells without runs


def test_report_names_no_absolute_path_of_the_machine(tmp_path):
    """A committed report must not carry the build machine's folders: the experiment
    folder is written relative to the report, and so are the log problems."""
    exp = synthetic_experiment(tmp_path)
    log = exp / "runs/CartPole-v1/l-weighted/small/seed1/rounds.jsonl"
    lines = log.read_text().splitlines()
    log.write_text("\n".join(lines[:3] + ["{not json"] + lines[3:]) + "\n")  # a problem the report lists
    out = tmp_path / "docs" / "results"
    md = report.Report(logs.load_experiment(exp), report.Options(out, reps=50, figures=False)).write().read_text()
    assert "Experiment folder: `../../exp` (relative to this report's folder)." in md
    assert "- runs/CartPole-v1/l-weighted/small/seed1/rounds.jsonl:4: not JSON, ignored" in md
    for absolute in {str(tmp_path), str(tmp_path.resolve()), str(Path.home()), "/tmp/"}:
        assert absolute not in md, absolute


def test_folder_text_relative_to_the_repository(tmp_path):
    repo = tmp_path / "repo"
    (repo / ".git").mkdir(parents=True)
    out = repo / "docs" / "results"
    assert markdown.folder_text(repo / "exp" / "quick", out) == "`exp/quick` (relative to the repository root)"
    assert markdown.folder_text(tmp_path / "elsewhere" / "exp-quick2", out) == (
        "`exp-quick2` (outside the repository; only its name is given)")
    assert markdown.folder_text(tmp_path / "a" / "exp", tmp_path / "b") == "`../a/exp` (relative to this report's folder)"


def test_threshold_prose_reads_the_papers_thresholds(monkeypatch):
    text = " ".join(markdown.definitions(0.1, 100))
    assert "Thresholds are the paper's (LunarLander 80, CartPole 400, BipedalWalker 200, HalfCheetah 2500, HumanoidStandup 1.3e5)." in text
    monkeypatch.setitem(paper.PAPER_THRESHOLDS, "CartPole", 450.0)
    assert "CartPole 450," in " ".join(markdown.definitions(0.1, 100))
    assert gridmod.EnvSpec(id="CartPole-v1", max_rounds=1).threshold == 450.0  # the grid reads the same table


def test_async_runs_count_only_pushes_that_ended_an_episode():
    from rlps.experiments.logs import episode_rounds

    sync = [{"round": i, "env_steps": 100 * i, "reward_mean": float(i), "metrics": {"approx_kl": 0.1}} for i in range(3)]
    assert episode_rounds(sync) == sync
    pushes = [{"round": 0, "env_steps": 20, "reward_mean": 0.0, "metrics": {"episodes": 0.0}},
              {"round": 1, "env_steps": 40, "reward_mean": 30.0, "metrics": {"episodes": 1.0}},
              {"round": 2, "env_steps": 60, "reward_mean": 30.0, "metrics": {"episodes": 0.0}},
              {"round": 3, "env_steps": 80, "reward_mean": 50.0, "metrics": {"episodes": 2.0}}]
    kept = episode_rounds(pushes)
    assert [r["round"] for r in kept] == [1, 3]
    # R̄ is then the mean over the episode-ending pushes (40), not over all pushes (27.5)
    assert stats.r_bar([r["reward_mean"] for r in kept]) == 40.0
