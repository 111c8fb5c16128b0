"""Chaos soak of a real rlps training run (issue 9, part 2).

One `rlps server` process and N `rlps worker` processes (CartPole-v1, stable
names `chaos-w<i>`) train for `--seconds`, while a seeded RNG schedules:

  * `kill -9` of a random worker that is up (it has pushed since its last start);
    a supervisor restarts every worker that exits, under the same name;
  * `kill -9` of the server, restarted at once with `--resume` on the SAME port
    (the first life binds port 0 and prints `rlps server listening on HOST:PORT`;
    later lives are started with `--port PORT`, so the workers' address never
    changes and their clients re-join by themselves). Only when that port cannot
    be bound again does the next life bind port 0, and then every worker is
    restarted with the new address (counted as `port_changes`);
  * SIGSTOP of a worker for 1.5-3x the barrier timeout, then SIGCONT;
  * when run as root with `ip netns`: a link cut. The last worker runs in its
    own network namespace `rlps-chaos-<pid>`, joined to this one by a veth pair
    (10.214.x.y/30, nothing else is routed there), with shared memory off so
    that its bytes cross the link; the server listens on the host end of the
    pair and every worker connects there. A cut takes the host end down for
    1.5-3x the barrier timeout, then up again. The namespace (and with it the
    pair) is deleted at the end, whatever happens.

Every server life appends to its own round log (`rounds-<life>.jsonl`) and the
harness polls GetStatus once a second. At the end it checks:

  versions        strictly increasing within each life (round log), the
                  status version never decreasing within a life
  redone          after each resume, (last version logged before the kill) -
                  (first version logged after it) + 1 <= --checkpoint-interval
  unique          no worker id twice in one round; GetStatus never lists more
                  members than there are worker names
  link cuts       rounds go on during each cut without the cut worker, no push of
                  it arrives while its link is down (from 1 s after the cut), and
                  it pushes again within --rejoin-bound seconds of the link
                  coming back
  rejoin          every killed worker has an accepted push within
                  --rejoin-bound seconds of its kill (time = the push's arrival,
                  wall - duration + lag of the round it was folded into)
  threshold       the mean reward of the last --window rollouts (rounds that
                  carry new env steps, the `rlps train` rule) reaches
                  --threshold (195, CartPole's classic "solved" level) at
                  some point (`--no-require-threshold`: reported only)
  server crashes  a server or worker that exits with a traceback on its own is
                  not checked (workers exit when the server is gone for longer
                  than their retries); a server that exits unless killed is a
                  violation

It prints one JSON summary (also written to <out>/summary.json) and exits 1 on
any violation. Everything it starts runs in its own session with
PR_SET_PDEATHSIG=SIGKILL and is stopped in a `finally` (Ctrl-C, SIGTERM,
exceptions); it signals only the PIDs it started.

    .venv/bin/python tests/harness/chaos.py --seconds 300 --seed 0 --out /tmp/chaos
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import random
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from rlps.server import LISTENING



#: Run first in every child: PR_SET_PDEATHSIG=SIGKILL (kept across execve), then exec the real
#: command. Not a preexec_fn: this process holds gRPC threads, and Python code between fork and
#: exec is unsafe with threads.
DIE_WITH_PARENT = (
    "import ctypes, os, signal, sys\n"
    "ctypes.CDLL('libc.so.6').prctl(1, signal.SIGKILL)\n"
    "if os.getppid() != int(sys.argv[1]): os._exit(1)\n"
    "os.execv(sys.argv[2], sys.argv[2:])\n")


def with_parent(cmd: list[str]) -> list[str]:
    """`cmd`, killed (SIGKILL) when this harness dies, whatever the reason (even kill -9)."""
    return [sys.executable, "-c", DIE_WITH_PARENT, str(os.getpid()), *cmd]


def child_env() -> dict[str, str]:
    """This environment without RLPS_* (every flag is passed explicitly), one thread per process."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("RLPS_")}
    env.update(PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    return env


# ----------------------------------------------------------------------------- network

def ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    r = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)
    if check and r.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {r.stderr.strip()}")
    return r


class Net:
    """One network namespace for one worker, joined to this namespace by a veth pair whose
    host end can be taken down (the link cut). Names and the /30 subnet come from the PID."""

    def __init__(self) -> None:
        pid = os.getpid()
        self.ns, self.host_if, self.ns_if = f"rlps-chaos-{pid}", f"rch{pid}", f"rcn{pid}"
        a, b = (pid // 64) % 256, (pid % 64) * 4
        self.host_ip, self.ns_ip = f"10.214.{a}.{b + 1}", f"10.214.{a}.{b + 2}"
        self.built = False

    @staticmethod
    def unavailable() -> str | None:
        """Why link cuts cannot run here (None: they can)."""
        if os.geteuid() != 0:
            return "not root"
        if shutil.which("ip") is None or ip("netns", "list", check=False).returncode != 0:
            return "`ip netns` is not available"
        return None

    def build(self) -> None:
        self.built = True  # from the first command on: close() removes whatever exists
        ip("netns", "add", self.ns)
        ip("-n", self.ns, "link", "set", "lo", "up")
        ip("link", "add", self.host_if, "type", "veth", "peer", "name", self.ns_if)
        ip("link", "set", self.ns_if, "netns", self.ns)
        ip("addr", "add", f"{self.host_ip}/30", "dev", self.host_if)
        ip("-n", self.ns, "addr", "add", f"{self.ns_ip}/30", "dev", self.ns_if)
        ip("link", "set", self.host_if, "up")
        ip("-n", self.ns, "link", "set", self.ns_if, "up")

    def wrap(self, cmd: list[str]) -> list[str]:
        """`cmd` run inside the namespace (`ip netns exec` execs it: the PID stays the same)."""
        return [shutil.which("ip") or "ip", "netns", "exec", self.ns, *cmd]

    def set_link(self, up: bool) -> None:
        ip("link", "set", self.host_if, "up" if up else "down")

    def close(self) -> None:
        if not self.built:
            return
        ip("link", "del", self.host_if, check=False)  # deletes both ends
        ip("netns", "del", self.ns, check=False)
        self.built = False


# ----------------------------------------------------------------------------- processes

@dataclass
class Slot:
    """One worker name and its current process."""

    name: str
    log: Path
    proc: subprocess.Popen | None = None
    started: float = 0.0        # wall time of the current process's start
    up: bool = False            # it has had an accepted push since `started`
    stalled_until: float = 0.0  # monotonic end of a SIGSTOP, 0 when running
    starts: int = 0
    netns: bool = False         # runs in the link-cut namespace (shared memory off)
    cut_until: float = 0.0      # monotonic end of a link cut, 0 when the link is up


@dataclass
class Life:
    """One server process: its round log and what was seen of it."""

    index: int
    log: Path
    rounds_path: Path
    proc: subprocess.Popen
    started: float              # wall
    port: int | None = None
    ready: float | None = None  # wall time its listening line was seen
    killed: float | None = None  # wall time of our kill -9
    records: list[dict] = field(default_factory=list)
    torn_lines: int = 0
    status_versions: list[int] = field(default_factory=list)
    offset: int = 0
    partial: str = ""


class Chaos:
    def __init__(self, a: argparse.Namespace):
        self.a = a
        self.rng = random.Random(a.seed)
        self.out = Path(a.out or tempfile.mkdtemp(prefix="rlps-chaos-"))
        self.out.mkdir(parents=True, exist_ok=True)
        self.ckpt = self.out / "checkpoints"
        self.slots = [Slot(f"chaos-w{i}", self.out / f"worker-{i}.log") for i in range(a.workers)]
        self.net: Net | None = None
        self.netns_note = Net.unavailable() if a.link_cuts else "no link cuts asked for"
        if self.netns_note is None:
            self.net = Net()
            self.slots[-1].netns = True
        self.host = self.net.host_ip if self.net else "127.0.0.1"
        self.cuts: list[dict] = []
        self.lives: list[Life] = []
        self.started_pids: list[int] = []  # every PID this harness started, in order
        self.port: int | None = None
        self.port_changes = 0
        self.t0 = time.monotonic()
        self.events: list[dict] = []       # what was done, with wall times
        self.kills: list[dict] = []        # worker kills: name, wall, rejoin (s) or None
        self.stalls: list[dict] = []
        self.server_kills: list[dict] = []
        self.violations: list[str] = []
        self.skipped = {"worker_kill": 0, "server_kill": 0, "stall": 0, "link_cut": 0}
        self.max_members = 0
        self._status_stub = None
        self._status_channel = None
        self._status_port = None
        self._last_poll = 0.0

    # ------------------------------------------------------------------ schedule
    def schedule(self) -> list[tuple[float, str]]:
        """(seconds after start, kind) of every planned fault, from the seeded RNG."""
        a = self.a
        lo, hi = a.warmup, max(a.warmup + 1.0, a.seconds - a.cooldown)
        plan = [(self.rng.uniform(lo, hi), "worker_kill") for _ in range(a.worker_kills)]
        plan += [(self.rng.uniform(lo, hi), "stall") for _ in range(a.stalls)]
        # server kills spread out: one in each equal slice of the window
        n = a.server_kills
        for i in range(n):
            s0 = lo + (hi - lo) * i / n
            plan.append((self.rng.uniform(s0 + 0.1 * (hi - lo) / n, s0 + 0.9 * (hi - lo) / n), "server_kill"))
        # drawn last, so that the other faults fall where they did before link cuts existed
        plan += [(self.rng.uniform(lo, hi), "link_cut") for _ in range(a.link_cuts if self.net else 0)]
        return sorted(plan)

    # ------------------------------------------------------------------ server
    def server_cmd(self, port: int, resume: bool, rounds: Path) -> list[str]:
        a = self.a
        cmd = [sys.executable, "-m", "rlps.cli", "server", "--host", self.host, "--port", str(port),
               "--metrics-port", "0", "--no-tensorboard", "--workers", str(a.workers),
               "--min-workers", str(a.min_workers), "--barrier-timeout", str(a.barrier_timeout),
               "--aggregator", a.aggregator, "--seed", str(a.seed), "--checkpoint-dir", str(self.ckpt),
               "--checkpoint-interval", str(a.checkpoint_interval), "--round-log", str(rounds)]
        return cmd + (["--resume"] if resume else [])

    def start_server(self, port: int, resume: bool) -> Life:
        i = len(self.lives)
        log = self.out / f"server-{i}.log"
        rounds = self.out / f"rounds-{i}.jsonl"
        f = open(log, "w")
        proc = subprocess.Popen(with_parent(self.server_cmd(port, resume, rounds)), stdout=f,
                                stderr=subprocess.STDOUT, env=child_env(), start_new_session=True)
        f.close()
        self.started_pids.append(proc.pid)
        life = Life(i, log, rounds, proc, time.time())
        self.lives.append(life)
        self.event("server_start", life=i, port=port, resume=resume, pid=proc.pid)
        return life

    @property
    def life(self) -> Life:
        return self.lives[-1]

    def check_server(self) -> None:
        """Notice the listening line; restart a server that died (ours: at once; else: a violation)."""
        life = self.life
        if life.ready is None:
            with contextlib.suppress(OSError):
                m = LISTENING.search(life.log.read_text(errors="replace"))
                if m:
                    life.port, life.ready = int(m.group(2)), time.time()
                    self.event("server_ready", life=life.index, port=life.port,
                               seconds=round(life.ready - life.started, 2))
                    if self.port is None:
                        self.port = life.port
                    elif life.port != self.port:  # fell back to a new port: workers must follow
                        self.port = life.port
                        self.port_changes += 1
                        for s in self.slots:
                            self.kill_worker_proc(s, signal.SIGKILL)
        if life.proc.poll() is None:
            if life.ready is None and time.time() - life.started > self.a.server_start_timeout:
                self.violations.append(f"server life {life.index} did not report its port within "
                                       f"{self.a.server_start_timeout:g} s")
                self.kill_pid(life.proc, signal.SIGKILL)
                life.killed = time.time()
            else:
                return
        if life.killed is None:
            text = life.log.read_text(errors="replace") if life.log.exists() else ""
            if life.ready is not None:
                self.violations.append(f"server life {life.index} exited by itself (code {life.proc.returncode})"
                                       f"; see {life.log}")
            elif "bind" not in text:
                self.violations.append(f"server life {life.index} did not start (code {life.proc.returncode}): "
                                       + (text.strip().splitlines() or [""])[-1][:200])
            self.event("server_exit", life=life.index, code=life.proc.returncode)
        if self.stopping:
            return
        self.read_rounds(life)
        bind_failed = life.ready is None and life.port is None and "bind" in (
            life.log.read_text(errors="replace") if life.log.exists() else "")
        port = 0 if (self.port is None or bind_failed) else self.port
        if len(self.lives) > self.a.max_lives:
            raise RuntimeError(f"more than {self.a.max_lives} server lives: giving up")
        self.start_server(port, resume=True)

    def kill_server(self) -> bool:
        life = self.life
        if life.ready is None or life.proc.poll() is not None or not life.records:
            return False  # not up yet, or no round logged in this life: postpone
        self.read_rounds(life)
        last = life.records[-1]["version"] if life.records else None
        self.kill_pid(life.proc, signal.SIGKILL)
        life.proc.wait()
        life.killed = time.time()
        self.read_rounds(life)
        self.server_kills.append({"life": life.index, "wall": life.killed,
                                  "last_version": life.records[-1]["version"] if life.records else last})
        self.event("server_kill", life=life.index, last_version=self.server_kills[-1]["last_version"])
        self.start_server(self.port, resume=True)
        return True

    # ------------------------------------------------------------------ workers
    def worker_cmd(self, s: Slot) -> list[str]:
        a = self.a
        return [sys.executable, "-m", "rlps.cli", "worker", "--server", f"{self.host}:{self.port}",
                "--name", s.name, "--seed", str(a.seed), "--env", "CartPole-v1", "--metrics-port", "0",
                "--connect-timeout", "60", "--torch-threads", "1"]

    def start_worker(self, s: Slot) -> None:
        f = open(s.log, "a")
        f.write(f"\n--- chaos: start {s.starts} at {time.time():.3f}\n")
        f.flush()
        cmd, env = self.worker_cmd(s), child_env()
        if s.netns:
            cmd = self.net.wrap(cmd)
            env["RLPS_SHM"] = "0"  # its bytes cross the link
        s.proc = subprocess.Popen(with_parent(cmd), stdout=f, stderr=subprocess.STDOUT, env=env,
                                  start_new_session=True)
        f.close()
        self.started_pids.append(s.proc.pid)
        s.started, s.up, s.stalled_until = time.time(), False, 0.0
        s.starts += 1

    def kill_pid(self, proc: subprocess.Popen, sig: int) -> None:
        """Signal a process this harness started (never anything else)."""
        assert proc.pid in self.started_pids
        if proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(proc.pid, sig)

    def kill_worker_proc(self, s: Slot, sig: int) -> None:
        if s.proc is not None:
            if s.stalled_until:
                self.kill_pid(s.proc, signal.SIGCONT)
            self.kill_pid(s.proc, sig)
            s.proc.wait()

    def supervise_workers(self) -> None:
        if self.port is None:
            return
        for s in self.slots:
            if s.proc is None or s.proc.poll() is not None:
                if s.proc is not None:
                    self.event("worker_exit", name=s.name, code=s.proc.returncode)
                self.start_worker(s)

    def eligible(self) -> list[Slot]:
        return [s for s in self.slots if s.proc is not None and s.proc.poll() is None and s.up
                and not s.stalled_until and not s.cut_until]

    def kill_worker(self) -> bool:
        ok = self.eligible()
        if not ok:
            return False
        s = self.rng.choice(ok)
        self.kill_pid(s.proc, signal.SIGKILL)
        s.proc.wait()
        self.kills.append({"name": s.name, "wall": time.time(), "rejoin": None})
        self.event("worker_kill", name=s.name, pid=s.proc.pid)
        self.start_worker(s)
        return True

    def stall(self) -> bool:
        ok = self.eligible()
        if not ok or any(s.stalled_until for s in self.slots) or self.life.ready is None:
            return False
        s = self.rng.choice(ok)
        seconds = self.a.barrier_timeout * self.rng.uniform(1.5, 3.0)
        self.kill_pid(s.proc, signal.SIGSTOP)
        s.stalled_until = time.monotonic() + seconds
        self.stalls.append({"name": s.name, "wall": time.time(), "seconds": round(seconds, 2), "resumed": None,
                            "dropped": False, "rounds_during": 0, "next_push": None})
        self.event("stall", name=s.name, seconds=round(seconds, 2))
        return True

    def end_stalls(self, force: bool = False) -> None:
        for s in self.slots:
            if s.stalled_until and (force or time.monotonic() >= s.stalled_until):
                self.kill_pid(s.proc, signal.SIGCONT)
                s.stalled_until = 0.0
                for st in reversed(self.stalls):
                    if st["name"] == s.name and st["resumed"] is None:
                        st["resumed"] = time.time()
                self.event("cont", name=s.name)

    def link_cut(self) -> bool:
        ok = [s for s in self.eligible() if s.netns]
        if not ok or self.life.ready is None:
            return False
        s = ok[0]
        seconds = self.a.barrier_timeout * self.rng.uniform(1.5, 3.0)
        self.net.set_link(False)
        s.cut_until = time.monotonic() + seconds
        self.cuts.append({"name": s.name, "wall": time.time(), "seconds": round(seconds, 2), "restored": None,
                          "dropped": False, "rounds_during": 0, "pushes_during": 0, "next_push": None})
        self.event("link_cut", name=s.name, seconds=round(seconds, 2))
        return True

    def end_cuts(self, force: bool = False) -> None:
        for s in self.slots:
            if s.cut_until and (force or time.monotonic() >= s.cut_until):
                self.net.set_link(True)
                s.cut_until = 0.0
                self.cuts[-1]["restored"] = time.time()
                self.event("link_up", name=s.name)

    # ------------------------------------------------------------------ observation
    def read_rounds(self, life: Life) -> None:
        """Append the complete new lines of a life's round log (a torn last line is counted)."""
        try:
            with open(life.rounds_path, "rb") as f:
                f.seek(life.offset)
                chunk = f.read()
        except FileNotFoundError:
            return
        life.offset += len(chunk)
        text = life.partial + chunk.decode(errors="replace")
        lines = text.split("\n")
        life.partial = lines.pop()
        for line in lines:
            if not line.strip():
                continue
            try:
                r = json.loads(line)
            except json.JSONDecodeError:
                life.torn_lines += 1
                continue
            life.records.append(r)
            start = r["wall"] - r.get("duration", 0.0)
            for w in r["workers"]:
                pushed = start + w.get("lag", 0.0)
                for s in self.slots:
                    if s.name == w["id"] and pushed >= s.started:
                        s.up = True

    def poll_status(self) -> None:
        life = self.life
        if life.ready is None or life.proc.poll() is not None or time.monotonic() - self._last_poll < 1.0:
            return
        self._last_poll = time.monotonic()
        import grpc

        from rlps.v1 import parameter_server_pb2 as pb
        from rlps.v1 import parameter_server_pb2_grpc as pb_grpc

        if self._status_port != (life.index, life.port):
            if self._status_channel is not None:
                self._status_channel.close()
            self._status_channel = grpc.insecure_channel(f"{self.host}:{life.port}")
            self._status_stub = pb_grpc.ParameterServerStub(self._status_channel)
            self._status_port = (life.index, life.port)
        try:
            st = self._status_stub.GetStatus(pb.StatusRequest(), timeout=2.0)
        except grpc.RpcError:
            return
        life.status_versions.append(int(st.version))
        names = [w.name or w.worker_id for w in st.workers]
        self.max_members = max(self.max_members, len(names))
        if len(names) != len(set(names)) or len(names) > self.a.workers:
            self.violations.append(f"life {life.index}: GetStatus lists members {sorted(names)}")

    def event(self, kind: str, **kw) -> None:
        self.events.append({"t": round(time.monotonic() - self.t0, 3), "wall": time.time(), "event": kind, **kw})

    # ------------------------------------------------------------------ run
    stopping = False
    stop_wall: float | None = None

    def run(self) -> dict:
        a = self.a
        if self.net:
            try:
                self.net.build()
            except RuntimeError as e:  # e.g. no veth in this kernel: run without link cuts, and say so
                self.net.close()
                self.net, self.netns_note, self.host = None, f"cannot build the namespace: {e}", "127.0.0.1"
                self.slots[-1].netns = False
        plan = self.schedule()
        (self.out / "plan.json").write_text(json.dumps(plan))
        done = {"worker_kill": 0, "server_kill": 0, "stall": 0, "link_cut": 0}
        try:
            self.start_server(0, resume=False)
            while time.monotonic() - self.t0 < a.seconds:
                now = time.monotonic() - self.t0
                self.check_server()
                self.read_rounds(self.life)
                self.supervise_workers()
                self.end_stalls()
                self.end_cuts()
                keep = []
                for t, kind in plan:
                    if t > now:
                        keep.append((t, kind))
                        continue
                    act = {"worker_kill": self.kill_worker, "server_kill": self.kill_server, "stall": self.stall,
                           "link_cut": self.link_cut}[kind]
                    if act():
                        done[kind] += 1
                    elif now - t > a.postpone_limit or now > a.seconds - a.cooldown:
                        self.skipped[kind] += 1  # no eligible target for too long
                        self.event("skip", kind=kind, planned=round(t, 2))
                    else:
                        keep.append((t, kind))  # retried on the next tick (0.1 s later)
                plan = keep
                self.poll_status()
                time.sleep(0.1)
        finally:
            self.stopping = True
            self.shutdown()
        for life in self.lives:
            self.read_rounds(life)
        return self.analyse(done)

    def shutdown(self) -> None:
        """SIGCONT, then SIGTERM every live process of ours (workers first), SIGKILL after a grace."""
        self.stop_wall = time.time()
        with contextlib.suppress(Exception):
            self.end_stalls(force=True)
        with contextlib.suppress(Exception):
            self.end_cuts(force=True)
        procs = [s.proc for s in self.slots if s.proc is not None] + [life.proc for life in self.lives]
        for p in procs:
            with contextlib.suppress(Exception):
                self.kill_pid(p, signal.SIGCONT)
        for group in ([s.proc for s in self.slots if s.proc is not None], [life.proc for life in self.lives]):
            for p in group:
                with contextlib.suppress(Exception):
                    self.kill_pid(p, signal.SIGTERM)
            deadline = time.monotonic() + 15
            for p in group:
                try:
                    p.wait(max(0.1, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    self.kill_pid(p, signal.SIGKILL)
                    p.wait()
        if self._status_channel is not None:
            self._status_channel.close()
        if self.net:
            self.net.close()

    # ------------------------------------------------------------------ checks
    def analyse(self, done: dict) -> dict:
        a = self.a
        v = self.violations
        pushes: dict[str, list[float]] = {}
        opened: dict[str, list[float]] = {}  # the opening time of the round of each of those pushes
        merged: list[dict] = []
        for life in self.lives:
            versions = [r["version"] for r in life.records]
            bad = [(x, y) for x, y in zip(versions, versions[1:]) if y <= x]
            if bad:
                v.append(f"life {life.index}: versions not strictly increasing at {bad[:5]}")
            sv = life.status_versions
            if any(y < x for x, y in zip(sv, sv[1:])):
                v.append(f"life {life.index}: GetStatus version went down")
            for r in life.records:
                ids = [w["id"] for w in r["workers"]]
                if len(ids) != len(set(ids)):
                    v.append(f"life {life.index} round {r['round']}: a worker counted twice: {ids}")
                start = r["wall"] - r.get("duration", 0.0)
                for w in r["workers"]:
                    # lag is when the push was folded, after waiting for its turn: it may have
                    # arrived any time after the round opened (start)
                    pushes.setdefault(w["id"], []).append(start + w.get("lag", 0.0))
                    opened.setdefault(w["id"], []).append(start)
                merged.append(r)
        # rounds redone after each resume
        redone = []
        last = None
        for life in self.lives:
            if life.records and last is not None and life.index > 0:
                n = last - life.records[0]["version"] + 1
                redone.append({"life": life.index, "last_before": last, "first_after": life.records[0]["version"],
                               "redone": n})
                if n > a.checkpoint_interval:
                    v.append(f"life {life.index}: {n} rounds redone after the resume (last version before "
                             f"{last}, first after {life.records[0]['version']}; interval {a.checkpoint_interval})")
            if life.records:
                last = life.records[-1]["version"]
        # rejoin times
        end = self.stop_wall or time.time()
        for k in self.kills:
            after = [p for p in pushes.get(k["name"], []) if p > k["wall"]]
            if after:
                k["rejoin"] = min(after) - k["wall"]
                if k["rejoin"] > a.rejoin_bound:
                    v.append(f"{k['name']} killed at t={k['wall'] - self.lives[0].started:.1f} s pushed again "
                             f"only after {k['rejoin']:.1f} s (bound {a.rejoin_bound:g} s)")
            elif end - k["wall"] > a.rejoin_bound:
                v.append(f"{k['name']} killed at t={k['wall'] - self.lives[0].started:.1f} s never pushed again")
        for st in self.stalls:
            hi = st["resumed"] or end
            during = [r for r in merged if st["wall"] <= r["wall"] <= hi]
            st["rounds_during"] = len(during)
            st["dropped"] = any(st["name"] in r.get("dropped", []) for r in during)
            nxt = [p for p in pushes.get(st["name"], []) if p > hi]
            st["next_push"] = round(min(nxt) - hi, 2) if nxt else None
            if st["next_push"] is None and end - hi > a.rejoin_bound:
                v.append(f"{st['name']} never pushed again after its SIGCONT")
            elif st["next_push"] is not None and st["next_push"] > a.rejoin_bound:
                v.append(f"{st['name']} pushed again only {st['next_push']} s after its SIGCONT")
        for cut in self.cuts:
            hi = cut["restored"] or end
            cut["rounds_during"] = sum(1 for r in merged if cut["wall"] <= r["wall"] <= hi)
            cut["dropped"] = any(cut["name"] in r.get("dropped", []) for r in merged if cut["wall"] <= r["wall"])
            # During the cut: folded more than 1 s after it, in a round opened after it. A push
            # that crossed the link before the cut can be folded much later, when it waited for
            # the turn of a lower-index worker that was itself killed or stalled.
            cut["pushes_during"] = sum(1 for p, o in zip(pushes.get(cut["name"], []), opened.get(cut["name"], []))
                                       if cut["wall"] + 1.0 < p < hi and o > cut["wall"])
            nxt = [p for p in pushes.get(cut["name"], []) if p > hi]
            cut["next_push"] = round(min(nxt) - hi, 2) if nxt else None
            if cut["pushes_during"]:
                v.append(f"{cut['name']} pushed {cut['pushes_during']} times while its link was down")
            if cut["rounds_during"] == 0:
                v.append(f"no round closed during the {cut['seconds']} s link cut of {cut['name']}")
            if cut["next_push"] is None and end - hi > a.rejoin_bound:
                v.append(f"{cut['name']} never pushed again after its link came back")
            elif cut["next_push"] is not None and cut["next_push"] > a.rejoin_bound:
                v.append(f"{cut['name']} pushed again only {cut['next_push']} s after its link came back")
        rejoins = [k["rejoin"] for k in self.kills if k["rejoin"] is not None]
        # reward: the `rlps train` rule over rollouts, across lives in wall-time order
        merged.sort(key=lambda r: r["wall"])
        recent: list[float] = []
        best, reached_at, running = None, None, None
        for r in merged:
            if r.get("round_env_steps", 0) > 0 or not recent:
                recent = (recent + [r["reward_mean"]])[-a.window:]
            if len(recent) == a.window:
                running = sum(recent) / len(recent)
                best = running if best is None else max(best, running)
                if reached_at is None and running >= a.threshold:
                    reached_at = r["wall"] - self.lives[0].started
        reached = best is not None and best >= a.threshold
        if not reached and a.require_threshold:
            v.append(f"mean reward over {a.window} rollouts never reached {a.threshold:g} (best {best})")
        stats = lambda xs: (round(statistics.median(xs), 2), round(max(xs), 2)) if xs else (None, None)  # noqa: E731
        med, mx = stats(rejoins)
        summary = {
            "seconds": a.seconds, "seed": a.seed, "out": str(self.out),
            "worker_kills": done["worker_kill"], "server_kills": done["server_kill"], "stalls": done["stall"],
            "link_cuts": done.get("link_cut", 0), "netns": self.net is not None, "netns_note": self.netns_note,
            "netns_name": self.net.ns if self.net else None,
            "link_cut_details": [{k: c[k] for k in ("name", "seconds", "dropped", "rounds_during", "pushes_during",
                                                    "next_push")} for c in self.cuts],
            "resumes": len(self.lives) - 1, "skipped": self.skipped, "port_changes": self.port_changes,
            "worker_starts": sum(s.starts for s in self.slots),
            "rounds": len(merged), "final_version": merged[-1]["version"] if merged else None,
            "env_steps": merged[-1].get("env_steps") if merged else None,
            "rounds_per_life": [len(life.records) for life in self.lives],
            "timed_out_rounds": sum(1 for r in merged if r.get("timed_out")),
            "rounds_redone_max": max((x["redone"] for x in redone), default=None), "redone": redone,
            "rejoin_seconds_median": med, "rejoin_seconds_max": mx, "rejoins_measured": len(rejoins),
            "stall_details": [{k: st[k] for k in ("name", "seconds", "dropped", "rounds_during", "next_push")}
                              for st in self.stalls],
            "server_start_seconds": [round(life.ready - life.started, 2) for life in self.lives if life.ready],
            "max_members": self.max_members, "torn_round_log_lines": sum(life.torn_lines for life in self.lives),
            "threshold": a.threshold, "window": a.window, "threshold_reached": reached,
            "threshold_reached_at_seconds": round(reached_at, 1) if reached_at is not None else None,
            "best_running_reward": round(best, 1) if best is not None else None,
            "final_reward": round(running, 1) if running is not None else None,
            "violations": v,
        }
        (self.out / "events.json").write_text(json.dumps(self.events, indent=1))
        (self.out / "pids.json").write_text(json.dumps(self.started_pids))
        (self.out / "summary.json").write_text(json.dumps(summary, indent=2))
        return summary


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--seconds", type=float, default=600.0, help="length of the run")
    p.add_argument("--seed", type=int, default=0, help="seed of the fault schedule and of the training run")
    p.add_argument("--out", default=None, help="folder for logs, round logs, checkpoints (default: a new temp dir)")
    p.add_argument("--workers", type=int, default=4)
    p.add_argument("--min-workers", type=int, default=2, help="server --min-workers")
    p.add_argument("--barrier-timeout", type=float, default=3.0, help="server --barrier-timeout")
    p.add_argument("--checkpoint-interval", type=int, default=10, help="server --checkpoint-interval")
    p.add_argument("--aggregator", default="l-weighted")
    p.add_argument("--worker-kills", type=int, default=None, help="planned worker kill -9s (default: seconds / 5.5)")
    p.add_argument("--server-kills", type=int, default=None, help="planned server kill -9s (default: seconds / 150, "
                                                                  "at least 1)")
    p.add_argument("--stalls", type=int, default=None, help="planned SIGSTOP stalls (default: seconds / 60, >= 1)")
    p.add_argument("--link-cuts", type=int, default=None,
                   help="planned link cuts of the last worker's network namespace (root only; default: seconds / 75, "
                        ">= 1; 0 turns the namespace off)")
    p.add_argument("--warmup", type=float, default=15.0, help="seconds without faults at the start")
    p.add_argument("--cooldown", type=float, default=None,
                   help="seconds without faults at the end (default: the rejoin bound, at most a quarter of the run)")
    p.add_argument("--postpone-limit", type=float, default=30.0,
                   help="a fault with no eligible target for this long is skipped (counted)")
    p.add_argument("--rejoin-bound", type=float, default=60.0, help="seconds from a kill to the next accepted push")
    p.add_argument("--server-start-timeout", type=float, default=90.0)
    p.add_argument("--max-lives", type=int, default=50)
    p.add_argument("--threshold", type=float, default=195.0, help="CartPole's classic solved level")
    p.add_argument("--window", type=int, default=5, help="rollouts in the running mean")
    p.add_argument("--require-threshold", action=argparse.BooleanOptionalAction, default=True,
                   help="not reaching --threshold is a violation")
    a = p.parse_args(argv)
    if a.worker_kills is None:
        a.worker_kills = int(round(a.seconds / 5.5))
    if a.server_kills is None:
        a.server_kills = max(1, int(a.seconds // 150))
    if a.stalls is None:
        a.stalls = max(1, int(a.seconds // 60))
    if a.link_cuts is None:
        a.link_cuts = max(1, int(a.seconds // 75))
    if a.cooldown is None:
        a.cooldown = min(a.rejoin_bound, a.seconds / 4)
    if a.min_workers > a.workers - 1:
        p.error("--min-workers must leave room for a stalled worker (at most --workers - 1)")
    return a


def main(argv: list[str] | None = None) -> int:
    a = parse_args(argv)
    chaos = Chaos(a)

    def on_term(*_):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_term)
    try:
        summary = chaos.run()
    except KeyboardInterrupt:
        print(json.dumps({"interrupted": True, "out": str(chaos.out)}), flush=True)
        return 130
    print(json.dumps(summary, indent=2), flush=True)
    return 1 if summary["violations"] else 0


if __name__ == "__main__":
    sys.exit(main())
