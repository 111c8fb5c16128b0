"""A server and two workers in three Linux network namespaces (marked `netns`, root).

    rlps-srv-<pid>                       rlps-w1-<pid>          rlps-w2-<pid>
      rlps server 0.0.0.0:50051
      vs1 10.213.1.1/24  <--- veth --->   vw1 10.213.1.2/24
      vs2 10.213.2.1/24  <--- veth --------------------------->  vw2 10.213.2.2/24

The addresses exist only inside those namespaces; the host cannot reach them
and no traffic leaves them. The test trains a few rounds, takes worker 1's link
down mid-round (the round closes at the barrier timeout with worker 2 alone),
brings it back (worker 1 pushes again), and reads everything from the server's
round log (a file: the namespaces share the file system). Shared memory is off
(RLPS_SHM=0) as between machines. The namespaces and the processes are removed
whatever happens.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import pytest

pytestmark = [pytest.mark.netns, pytest.mark.timeout(300)]

from harness.chaos import ip  # noqa: E402  (one helper for `ip`, shared with the chaos soak's link cuts)

RLPS = str(Path(sys.executable).with_name("rlps"))
BARRIER_TIMEOUT = 5.0
PORT = 50051


class Net:
    def __init__(self, tmp: Path):
        tag = os.getpid()
        self.srv, self.w1, self.w2 = f"rlps-srv-{tag}", f"rlps-w1-{tag}", f"rlps-w2-{tag}"
        self.namespaces: list[str] = []
        self.procs: list[tuple[str, subprocess.Popen, Path]] = []
        self.tmp = tmp

    def build(self) -> None:
        for ns in (self.srv, self.w1, self.w2):
            ip("netns", "add", ns)
            self.namespaces.append(ns)
            ip("-n", ns, "link", "set", "lo", "up")
        for i, ns in ((1, self.w1), (2, self.w2)):
            # create the pair in the server namespace, then move one end
            ip("-n", self.srv, "link", "add", f"vs{i}", "type", "veth", "peer", "name", f"vw{i}")
            ip("-n", self.srv, "link", "set", f"vw{i}", "netns", ns)
            ip("-n", self.srv, "addr", "add", f"10.213.{i}.1/24", "dev", f"vs{i}")
            ip("-n", ns, "addr", "add", f"10.213.{i}.2/24", "dev", f"vw{i}")
            ip("-n", self.srv, "link", "set", f"vs{i}", "up")
            ip("-n", ns, "link", "set", f"vw{i}", "up")

    def start(self, name: str, ns: str, *argv: str) -> subprocess.Popen:
        env = {k: v for k, v in os.environ.items() if not k.startswith("RLPS_")}
        # The namespaces share the host's /dev/shm, which separate machines would not: with shared
        # memory the workers would also get the server's local-session socket and reach it
        # through the file system, past the links this test cuts. Off, every byte crosses a veth.
        env["RLPS_SHM"] = "0"
        log = self.tmp / f"{name}.log"
        cmd = ["ip", "netns", "exec", ns, *argv]
        print("start " + " ".join(cmd))
        p = subprocess.Popen(cmd, env=env, stdout=open(log, "wb"), stderr=subprocess.STDOUT, start_new_session=True)
        self.procs.append((name, p, log))
        return p

    def logs(self) -> str:
        return "\n".join(f"--- {n} (rc={p.poll()})\n" + log.read_text(errors="replace")[-1500:]
                         for n, p, log in self.procs)

    def cleanup(self) -> None:
        for _, p, _ in self.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + 10
        for _, p, _ in self.procs:
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        for ns in self.namespaces:
            ip("netns", "del", ns, check=False)  # deletes the veths in it too
        left = [ns for ns in self.namespaces if ns in ip("netns", "list", check=False).stdout]
        assert not left, f"namespaces left behind: {left}"


@pytest.fixture
def net(tmp_path):
    if os.geteuid() != 0:
        pytest.skip("needs root for network namespaces")
    if shutil.which("ip") is None or ip("netns", "list", check=False).returncode != 0:
        pytest.skip("`ip netns` is not available")
    n = Net(tmp_path)
    try:
        try:
            n.build()
        except RuntimeError as e:
            pytest.skip(f"cannot create namespaces/veths here: {e}")
        yield n
    finally:
        n.cleanup()


def read_log(path: Path) -> list[dict]:
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip().endswith("}")]


def wait_for(what: str, pred, net: Net, timeout: float):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for name, p, _ in net.procs:
            assert p.poll() is None, f"{name} exited ({p.returncode})\n{net.logs()}"
        got = pred()
        if got:
            return got
        time.sleep(0.2)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}\n{net.logs()}")


def test_worker_link_down_and_back(net, tmp_path):
    t_start = time.monotonic()
    # the addresses are only inside the namespaces
    assert "10.213." not in ip("-br", "addr").stdout
    assert "10.213.1.2" in ip("-n", net.w1, "-br", "addr").stdout
    rounds = tmp_path / "rounds.jsonl"
    net.start("server", net.srv, RLPS, "server", "--host", "0.0.0.0", "--port", str(PORT), "--metrics-port", "0",
              "--workers", "2", "--min-workers", "1", "--barrier-timeout", str(BARRIER_TIMEOUT),
              "--round-log", str(rounds))
    for i, ns in ((1, net.w1), (2, net.w2)):
        net.start(f"w{i}", ns, RLPS, "worker", "--server", f"10.213.{i}.1:{PORT}", "--name", f"w{i}",
                  "--env", "CartPole-v1", "--metrics-port", "0")

    recs = wait_for("3 rounds with both workers",
                    lambda: (r := read_log(rounds)) and len(r) >= 3 and
                    {w["id"] for w in r[-1]["workers"]} == {"w1", "w2"} and r, net, timeout=120)
    t_trained = time.monotonic()
    print(f"{len(recs)} rounds with w1 and w2 after {t_trained - t_start:.1f} s")
    assert not any(r["timed_out"] for r in recs)

    # worker 1's link goes down mid-round
    ip("-n", net.w1, "link", "set", "vw1", "down")
    t_down, wall_down = time.monotonic(), time.time()

    def after_down():
        return [r for r in read_log(rounds) if r["wall"] > wall_down]

    drop = wait_for("w1 to be dropped at the barrier timeout",
                    lambda: next((r for r in after_down() if "w1" in r["dropped"]), None), net,
                    timeout=BARRIER_TIMEOUT + 60)
    t_dropped = time.monotonic()
    first = next(r for r in after_down() if r["timed_out"])
    for r in after_down():
        if r["round"] >= first["round"]:
            assert [w["id"] for w in r["workers"]] == ["w2"], r
        if r["round"] > drop["round"]:
            break
    print(f"link down: round {first['round']} closed after {first['duration']:.1f} s by the timeout with "
          f"{[w['id'] for w in first['workers']]}, dropped {first['dropped']}; w1 dropped in round {drop['round']} "
          f"({t_dropped - t_down:.1f} s after the link went down)")
    assert first["duration"] >= BARRIER_TIMEOUT - 0.5
    if first["round"] != drop["round"]:
        # w1's push had started (header in) when its link went down: the round
        # waited for that stream until the transport gave up, then closed
        # without listing w1 as dropped; the next round dropped it.
        warnings.warn(f"round {first['round']} waited {first['duration']:.1f} s (barrier timeout {BARRIER_TIMEOUT} s) "
                      f"for a push stalled mid-stream and listed dropped={first['dropped']}; w1 was dropped only in "
                      f"round {drop['round']}")
    # training goes on with w2 alone, without waiting for w1 any more
    later = wait_for("two more rounds with w2 alone",
                     lambda: (r := [x for x in read_log(rounds) if x["round"] > drop["round"]])[1:] and r, net,
                     timeout=60)
    for r in later:
        assert [w["id"] for w in r["workers"]] == ["w2"] and not r["timed_out"], r
    t_alone = time.monotonic()

    # the link comes back: w1 pushes again
    ip("-n", net.w1, "link", "set", "vw1", "up")
    t_up = time.monotonic()
    n_up = len(read_log(rounds))
    back = wait_for("a round with w1 again",
                    lambda: next((r for r in read_log(rounds)[n_up:] if "w1" in {w["id"] for w in r["workers"]}),
                                 None), net, timeout=120)
    t_back = time.monotonic()
    print(f"link up: w1 pushed again in round {back['round']}, {t_back - t_up:.1f} s after the link came back")
    st = subprocess.run(["ip", "netns", "exec", net.srv, RLPS, "status", "--server", f"127.0.0.1:{PORT}"],
                        capture_output=True, text=True, timeout=60)
    assert st.returncode == 0, st.stderr
    status = json.loads(st.stdout)
    active = {w["worker_id"] for w in status["workers"] if w.get("active")}
    assert active == {"w1", "w2"}, status
    print(f"times: train {t_trained - t_start:.1f} s, drop {t_dropped - t_down:.1f} s, "
          f"w2 alone {t_alone - t_dropped:.1f} s, rejoin {t_back - t_up:.1f} s")
