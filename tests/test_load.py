"""A short load run of one `rlps server` (tests/harness/load.py; docs/load.md has the long runs).

64 grpc.aio workers in 2 processes against a real server process, a 1M-parameter float32
model (4 MB), sum rule, sgd: a 30 s soak in which every round must have all 64 pushes, then
20 s of churn (about 10 % of the workers leave and join again per round) in which rounds
must keep closing with no worker counted twice. In both, the server's open descriptors
must come back to their count before the workers connected, and its RSS must not climb:
the Theil-Sen slope (robust to one spike) over the second half of the run stays below
SLOPE_LIMIT MiB/min. Both runs last 30 s, so that the second half starts after the warm-up.
In full-suite fresh-clone runs a leak-free server (code unchanged) measured 121, 200 (churn,
20 s) and 127 (soak, 30 s) MiB/min, while each test passed alone: the limit sits between those
and a model-sized leak, which makes this a coarse check; docs/load.md's long runs are the
real one.
That bound is generous because a short window is noisy; it still catches a model-sized
(4 MB) leak per round, which at about one round per second is ~240 MiB/min. The runs are 30 s
because the server's RSS climbs about 150 MB while its buffers and the 64 connections warm
up (measured: 315 -> 460 MB, flat from about 8 s on); over the 7 s second half of a 15 s soak the
slope of a leak-free server measured -73 to +184 MiB/min (the last on a loaded CI machine).
"""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
from harness import load  # noqa: E402

WORKERS = 64
SLOPE_LIMIT = 220.0  # MiB per minute: leak-free full-suite runs measured up to 200; a 4 MB leak a round is ~240

pytestmark = pytest.mark.timeout(150)


def _common(s: dict) -> None:
    assert s["clients"]["errors"] == 0, s["clients"]["error_samples"]
    assert s["rounds_completed"] >= 3, s
    assert s["rounds_completed_monotonic"]
    log = s["round_log"]
    assert log["contiguous"] and log["rounds_logged"] == s["rounds_completed"], log
    assert log["rounds_with_duplicate_worker"] == 0, log
    assert s["fds"]["after_disconnect"] <= s["fds"]["before_workers"], s["fds"]
    # Theil-Sen (median of pairwise slopes): in a 10 s window one allocator spike of 30 MiB
    # would move a least-squares slope by hundreds of MiB/min.
    assert s["rss_mib"]["theil_sen_mib_per_min_second_half"] < SLOPE_LIMIT, s["rss_mib"]


def test_soak_every_round_has_every_push():
    s = load.run(workers=WORKERS, seconds=30, procs=2, sample_every=0.5, settle=10.0)
    _common(s)
    log = s["round_log"]
    assert log["rounds_short_of_all"] == 0 and log["pushes_per_round_min"] == WORKERS, log
    assert log["timed_out_rounds"] == 0 and log["dropped_stragglers"] == 0, log


def test_churn_rounds_keep_closing():
    s = load.run(workers=WORKERS, seconds=30, procs=2, churn=True, churn_rate=0.1, sample_every=0.5,
                 settle=10.0, barrier_timeout=10.0)
    _common(s)
    assert s["churn"]["leaves_and_rejoins"] > 0, s["churn"]
    # Rounds kept closing: no stretch as long as the barrier timeout without a release.
    assert s["round_log"]["longest_gap_between_releases_s"] < 10.0, s["round_log"]
