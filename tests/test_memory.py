"""The server's memory does not grow with the number of workers pushing at once.

A real `rlps server` process (so that its peak RSS is its own), a 40 MB model, one
round over TCP: the peak with 24 workers pushing at the same time must stay within
1.25x of the peak with 2. Pushes beyond the staging buffers wait unread in their
HTTP/2 streams, whose windows are fixed (rlps.channel), instead of being buffered.
"""

from __future__ import annotations

import re
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from rlps import ParameterServerClient

N = 10_000_000  # float32: 40 MB


def peak_rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        return int(re.search(r"VmHWM:\s+(\d+)", f.read()).group(1)) / 1024


def one_round(k: int, grad: np.ndarray) -> float:
    proc = subprocess.Popen(
        [sys.executable, "-m", "rlps.cli", "server", "--host", "127.0.0.1", "--port", "0", "--metrics-port", "0",
         "--workers", str(k), "--aggregator", "r-weighted", "--optimizer", "adam", "--no-shm"],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        address = "127.0.0.1:" + re.search(r":(\d+)", proc.stdout.readline()).group(1)
        init = {"w": np.zeros(N, np.float32)}
        cs = [ParameterServerClient(address, name=f"m{i}", shm=False, timeout=30, push_timeout=120,
                                    pull_timeout=120, recycle=True) for i in range(k)]
        for c in cs:
            c.join(init)
        cs[0].propose_initial(init)
        with ThreadPoolExecutor(k) as ex:
            got = list(ex.map(lambda i: cs[i].exchange(0, {"w": grad}, reward=float(i), loss=1.0).version, range(k)))
        assert got == [1] * k
        peak = peak_rss_mb(proc.pid)
        for c in cs:
            c.close()
        return peak
    finally:
        proc.terminate()
        proc.wait(30)


def test_peak_memory_is_flat_in_the_number_of_workers():
    grad = np.full(N, 1e-3, np.float32)  # one array shared by every client of this process
    two = one_round(2, grad)
    many = one_round(24, grad)
    assert many <= 1.25 * two, f"peak RSS {many:.0f} MB with 24 workers vs {two:.0f} MB with 2"
