"""Chaos soak, short version (issue 9, part 2): tests/harness/chaos.py for 150 s.

One real CartPole run (server + 4 `rlps worker` processes) with >= 10 worker kill -9s,
1 server kill -9 (restarted with --resume on the same port) and 1 SIGSTOP stall longer
than the barrier timeout. The harness is run once (module fixture); each test checks
one invariant, reading the round logs itself where it can rather than trusting the
harness's summary. The long run and its figures: docs/chaos.md.

Measured on 2 shared, busy cores: the whole module took 156 s; CartPole's 195
was reached 12-20 s into the run in every run so far (4 runs), so the threshold is asserted.
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
from harness import chaos  # noqa: E402

SECONDS = 150
INTERVAL = 10
ARGS = ["--seconds", str(SECONDS), "--seed", "0", "--worker-kills", "14", "--server-kills", "1", "--stalls", "1",
        "--link-cuts", "1",
        "--checkpoint-interval", str(INTERVAL), "--barrier-timeout", "3", "--rejoin-bound", "60"]

pytestmark = [pytest.mark.slow, pytest.mark.timeout(SECONDS + 240)]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("chaos")
    t0 = time.monotonic()
    p = subprocess.run([sys.executable, str(ROOT / "tests" / "harness" / "chaos.py"), *ARGS, "--out", str(out)],
                       capture_output=True, text=True, timeout=SECONDS + 200, cwd=ROOT)
    took = time.monotonic() - t0
    assert p.stdout.strip(), p.stderr[-3000:]
    summary = json.loads(p.stdout)
    rounds = {int(f.stem.split("-")[1]): [json.loads(line) for line in f.read_text().splitlines() if line.strip()]
              for f in out.glob("rounds-*.jsonl")}
    print(f"chaos run: {took:.1f} s, exit {p.returncode}: {json.dumps(summary)}")
    return {"code": p.returncode, "summary": summary, "out": out, "rounds": [rounds[i] for i in sorted(rounds)],
            "seconds": took}


def test_the_faults_happened(run):
    s = run["summary"]
    assert s["worker_kills"] >= 10, s
    assert s["server_kills"] >= 1 and s["resumes"] >= 1, s
    assert s["stalls"] >= 1, s
    assert len(run["rounds"]) == s["resumes"] + 1  # one round log per server life


def test_versions_strictly_increase_within_each_life(run):
    for life, records in enumerate(run["rounds"]):
        versions = [r["version"] for r in records]
        assert versions, f"life {life} logged no round"
        assert all(b > a for a, b in zip(versions, versions[1:])), (life, versions)


def test_a_resume_redoes_at_most_the_checkpoint_interval(run):
    lives = [records for records in run["rounds"] if records]
    assert len(lives) >= 2
    for before, after in zip(lives, lives[1:]):
        redone = before[-1]["version"] - after[0]["version"] + 1
        assert redone <= INTERVAL, (before[-1]["version"], after[0]["version"])
        assert after[0]["version"] > 0 and after[0]["version"] > before[-1]["version"] - INTERVAL


def test_no_worker_is_counted_twice_in_a_round(run):
    for records in run["rounds"]:
        for r in records:
            ids = [w["id"] for w in r["workers"]]
            assert len(ids) == len(set(ids)), r
    assert run["summary"]["max_members"] <= 4  # stable names: a restart is the same member


def test_every_killed_worker_pushes_again_in_bounded_time(run):
    s = run["summary"]
    assert s["rejoins_measured"] == s["worker_kills"], s
    assert s["rejoin_seconds_max"] <= 60, s


def test_the_stalled_worker_is_dropped_and_comes_back(run):
    for st in run["summary"]["stall_details"]:
        assert st["rounds_during"] >= 1 and st["dropped"], st  # the others went on without it
        assert st["next_push"] is not None and st["next_push"] <= 60, st


def test_a_cut_link_drops_the_worker_and_it_comes_back(run):
    """As root: the last worker runs in its own network namespace behind a veth pair; with the
    link down it pushes nothing, the others go on without it, and it pushes again once the link
    is back. The namespace is gone afterwards."""
    import subprocess as sp

    s = run["summary"]
    if os.geteuid() != 0:
        pytest.skip("link cuts need root (network namespaces)")
    assert s["netns"] and s["link_cuts"] >= 1, s  # root here: the namespace must have been built
    for c in s["link_cut_details"]:
        assert c["pushes_during"] == 0, c
        assert c["rounds_during"] >= 1 and c["dropped"], c
        assert c["next_push"] is not None and c["next_push"] <= 60, c
    assert s["netns_name"] not in sp.run(["ip", "netns", "list"], capture_output=True, text=True).stdout


def test_the_run_still_reaches_cartpoles_threshold(run):
    s = run["summary"]
    assert s["threshold"] == 195 and s["threshold_reached"], s


def test_no_violation_and_exit_status(run):
    assert run["summary"]["violations"] == [] and run["code"] == 0, run["summary"]["violations"]


def test_everything_it_started_has_stopped(run):
    pids = json.loads((run["out"] / "pids.json").read_text())
    assert len(pids) >= 4 + 10 + 2
    for pid in pids:
        try:
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes()
        except OSError:
            continue  # gone
        assert b"rlps.cli" not in cmd, (pid, cmd)


# ------------------------------------------------------------------ the checker itself


def _record(version, ids, wall, steps=2000, reward=10.0):
    return {"round": version - 1, "version": version, "wall": wall, "duration": 0.5, "round_env_steps": steps,
            "reward_mean": reward, "dropped": [], "timed_out": False,
            "workers": [{"id": i, "lag": 0.1} for i in ids]}


def _checker(tmp_path, lives, kills=(), rejoin_bound=60.0, cuts=()):
    a = chaos.parse_args(["--seconds", "100", "--checkpoint-interval", "10", "--out", str(tmp_path),
                          "--rejoin-bound", str(rejoin_bound)])
    c = chaos.Chaos(a)
    for i, records in enumerate(lives):
        c.lives.append(chaos.Life(i, tmp_path / "s.log", tmp_path / f"r{i}.jsonl", None, 1000.0,
                                  killed=2000.0 if i < len(lives) - 1 else None, records=records))
    c.kills = [dict(k) for k in kills]
    c.cuts = [dict(k) for k in cuts]
    c.stop_wall = 1100.0
    return c.analyse({"worker_kill": len(kills), "server_kill": len(lives) - 1, "stall": 0})


def test_the_checker_sees_each_kind_of_violation(tmp_path):
    good = [_record(v, ["a", "b"], 1000 + v, reward=300) for v in range(1, 30)]
    s = _checker(tmp_path, [good[:20], good[12:]], kills=[{"name": "a", "wall": 1010.0, "rejoin": None}])
    assert s["violations"] == [] and s["rounds_redone_max"] == 8 and s["rejoin_seconds_max"] == 0.6, s
    bad = _checker(tmp_path, [good[:20], good[5:]])["violations"]  # 15 rounds redone > 10
    assert any("15 rounds redone" in v for v in bad), bad
    twice = good[:5] + [_record(6, ["a", "b", "a"], 1006, reward=300)] + good[6:]
    assert any("counted twice" in v for v in _checker(tmp_path, [twice])["violations"])
    back = good[:10] + [_record(9, ["a"], 1011, reward=300)] + good[10:]
    assert any("not strictly increasing" in v for v in _checker(tmp_path, [back])["violations"])
    low = [_record(v, ["a"], 1000 + v, reward=100) for v in range(1, 30)]
    assert any("never reached 195" in v for v in _checker(tmp_path, [low])["violations"])
    late = _checker(tmp_path, [good], kills=[{"name": "b", "wall": 1000.0, "rejoin": None}], rejoin_bound=0.1)
    assert any("pushed again only after" in v for v in late["violations"])
    gone = _checker(tmp_path, [good], kills=[{"name": "c", "wall": 1000.0, "rejoin": None}])
    assert any("never pushed again" in v for v in gone["violations"])
    cut = {"name": "a", "wall": 1010.0, "seconds": 6.0, "restored": 1016.0}
    leaky = _checker(tmp_path, [good], cuts=[cut])["violations"]  # "a" pushed in every round meanwhile
    assert any("pushed 5 times while its link was down" in v for v in leaky), leaky
    alone = [r if not 1010 < r["wall"] < 1017 else _record(r["version"], ["b"], r["wall"], reward=300)
             for r in good]
    assert _checker(tmp_path, [alone], cuts=[cut])["violations"] == []
    # a push of "a" that crossed before the cut, folded 3 s after it in a round opened before it
    # (it waited for a lower-index worker's turn): not a push during the cut
    waited = [dict(r, duration=4.0, workers=[{"id": "a", "lag": 3.5}, {"id": "b", "lag": 0.1}]) if r["wall"] == 1013
              else r for r in alone]
    assert _checker(tmp_path, [waited], cuts=[cut])["violations"] == []
    idle = [r for r in alone if not 1010 <= r["wall"] <= 1016]
    assert any("no round closed during" in v for v in _checker(tmp_path, [idle], cuts=[cut])["violations"])


def test_children_die_with_the_harness(tmp_path):
    """with_parent: a child of a process that is kill -9ed gets SIGKILL too."""
    marker = tmp_path / "child.pid"
    code = ("import subprocess, sys, time; sys.path.insert(0, sys.argv[1]); import chaos; "
            "p = subprocess.Popen(chaos.with_parent([sys.executable, '-c', 'import time; time.sleep(60)'])); "
            f"open({str(marker)!r}, 'w').write(str(p.pid)); time.sleep(60)")
    parent = subprocess.Popen([sys.executable, "-c", code, str(ROOT / "tests" / "harness")])
    try:
        deadline = time.monotonic() + 20
        while not (marker.exists() and marker.read_text()) and time.monotonic() < deadline:
            time.sleep(0.05)
        child = int(marker.read_text())
        time.sleep(0.5)  # the child is past its prctl and exec
        os.kill(parent.pid, 9)
        parent.wait()
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            try:
                state = Path(f"/proc/{child}/stat").read_text().rsplit(")", 1)[1].split()[0]
            except OSError:
                break
            if state == "Z":
                break
            time.sleep(0.05)
        else:
            pytest.fail(f"child {child} outlived its killed parent")
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait()
        if marker.exists() and marker.read_text():  # our grandchild, if it survived a failure
            with contextlib.suppress(ProcessLookupError):
                os.kill(int(marker.read_text()), 9)
