"""docker-compose.yml end to end on a private Docker engine (marked `docker`).

Parts, each timed:
  prerequisites  docker.io, docker-compose, debootstrap, prometheus from Debian
                 (skipped, loudly, when Debian's packages cannot be reached);
                 the debootstrap base rootfs and the wheel folder (cached)
  engine         dockerd with its own roots, --iptables=false --ip-masq=false,
                 stopped by its PID at the end whatever happens
  images         base image (docker import), the server and worker images
                 (deploy/Dockerfile targets) built OFFLINE (network none, pip
                 --no-index), their sizes (docker image inspect), a Prometheus
                 image made of Debian's prometheus binary standing in for
                 prom/prometheus
  up             parameter-server + 3 workers + prometheus from docker-compose.yml
  rounds         GetStatus and /metrics: rounds advance with 3 workers at the barrier
  prometheus     the real deploy/prometheus/prometheus.yml (Docker DNS discovery)
                 sees the server and all 3 workers up; every dashboard query answers
  kill worker    a worker's process is SIGKILLed: the round closes at the barrier
                 timeout with the other two; the engine restarts the container and
                 its worker pushes again
  restart server the server container restarts, resumes from its checkpoint (version
                 does not go back) and the workers reconnect on their own
  down           docker-compose down -v
Everything after the engine is up fails the test when it goes wrong.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
import urllib.parse
import urllib.request
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
import _docker_engine as de  # noqa: E402

pytestmark = [pytest.mark.docker, pytest.mark.timeout(900)]

REPO = Path(__file__).resolve().parents[1]
PROJECT = "rlpstest"
WORKERS = 3
BARRIER_TIMEOUT = 6.0
DASHBOARD = REPO / "deploy" / "grafana" / "dashboards" / "rlps.json"


class Stack:
    """The compose project on the private engine, and what the parts share."""

    def __init__(self, client, timer: de.Timer):
        self.client = client
        self.timer = timer
        self.env = {k: v for k, v in os.environ.items() if not k.startswith(("RLPS_", "COMPOSE_", "DOCKER_"))}
        self.env.update({
            "DOCKER_HOST": de.DOCKER_HOST,
            "COMPOSE_PROJECT_NAME": PROJECT,
            "RLPS_SERVER_IMAGE": de.SERVER_IMAGE,
            "RLPS_WORKER_IMAGE": de.WORKER_IMAGE,
            "PROMETHEUS_IMAGE": "rlps-test-prometheus:local",
            # Host port 0: the engine publishes each port on a free loopback port of its own
            # choosing, read back from the container (host_port); nothing is guessed here.
            "RLPS_PUBLISH_ADDR": "127.0.0.1",
            "RLPS_GRPC_HOST_PORT": "0",
            "RLPS_SESSION_HOST_PORT": "0",
            "RLPS_METRICS_HOST_PORT": "0",
            "PROMETHEUS_HOST_PORT": "0",
            "RLPS_WORKERS": str(WORKERS),
            "RLPS_BARRIER_TIMEOUT": str(BARRIER_TIMEOUT),
        })
        self._client = None
        self._client_addr = ""
        self.image_sizes = ""

    # -- compose
    def compose(self, *args: str, timeout: float = 300) -> str:
        cmd = [shutil.which("docker-compose"), "-f", str(REPO / "docker-compose.yml"), "--profile", "monitoring", *args]
        de.log("$ " + " ".join(cmd[1:]))
        r = subprocess.run(cmd, env=self.env, capture_output=True, text=True, timeout=timeout, cwd=REPO)
        if r.returncode != 0:
            raise AssertionError(f"docker-compose {' '.join(args)} failed ({r.returncode}):\n{r.stdout}\n{r.stderr}")
        return r.stdout

    def containers(self, service: str):
        return sorted(self.client.containers.list(all=True, filters={
            "label": [f"com.docker.compose.project={PROJECT}", f"com.docker.compose.service={service}"]}),
            key=lambda c: c.name)

    def logs(self, tail: int = 30) -> str:
        out = []
        for c in self.client.containers.list(all=True, filters={"label": f"com.docker.compose.project={PROJECT}"}):
            c.reload()
            out.append(f"--- {c.name} ({c.status}, restarts {c.attrs['RestartCount']})\n"
                       + c.logs(tail=tail).decode(errors="replace"))
        return "\n".join(out)

    def host_port(self, service: str, port: int) -> int:
        """The loopback host port the engine published `service`'s container `port` on. Read
        each time: a restarted container is published again, perhaps on another port."""
        c = self.containers(service)[0]
        c.reload()
        bound = (c.attrs["NetworkSettings"]["Ports"] or {}).get(f"{port}/tcp") or []
        ports = [int(b["HostPort"]) for b in bound if b.get("HostIp") == "127.0.0.1" and b.get("HostPort")]
        assert ports, f"{c.name} ({c.status}) publishes no 127.0.0.1 port for {port}: {bound}"
        return ports[0]

    # -- the server, from the host, through the published loopback ports
    @property
    def rlps(self):
        addr = f"127.0.0.1:{self.host_port('parameter-server', 50051)}"
        if self._client is None or addr != self._client_addr:
            from rlps import ParameterServerClient

            if self._client is not None:
                self._client.close()
            self._client, self._client_addr = ParameterServerClient(addr, timeout=5, retries=2), addr
        return self._client

    def close_client(self) -> None:
        if self._client is not None:
            self._client.close()
            self._client = None

    def status(self):
        return self.rlps.status()

    def metrics(self) -> dict[str, float]:
        from prometheus_client.parser import text_string_to_metric_families

        port = self.host_port("parameter-server", 9100)
        text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5).read().decode()
        return {s.name + "".join(f"{{{k}={v}}}" for k, v in sorted(s.labels.items())): s.value
                for f in text_string_to_metric_families(text) for s in f.samples}

    def wait(self, what: str, pred, timeout: float, every: float = 0.5):
        deadline = time.monotonic() + timeout
        last = err = None
        while time.monotonic() < deadline:
            try:
                last = pred()
                if last:
                    return last
            except Exception as e:  # noqa: BLE001 - retried until the deadline
                err = e
            time.sleep(every)
        raise AssertionError(f"timed out after {timeout} s waiting for {what} (last {last!r}, error {err!r})\n"
                             + self.logs())

    def prom(self, path: str, **params) -> dict:
        url = f"http://127.0.0.1:{self.host_port('prometheus', 9090)}/api/v1/{path}"
        if params:
            url += "?" + urllib.parse.urlencode(params)
        return json.loads(urllib.request.urlopen(url, timeout=5).read())


@pytest.fixture(scope="module")
def stack():
    if os.geteuid() != 0:
        pytest.skip("needs root to install packages and run dockerd")
    timer = de.Timer()
    try:
        with timer.part("prerequisites: Debian packages"):
            de.ensure_debian_tools()
        with timer.part("prerequisites: debootstrap base rootfs (cached)"):
            de.base_rootfs_tar()
        with timer.part("prerequisites: wheel folder (cached)"):
            de.wheel_folder()
    except de.Unavailable as e:
        msg = f"SKIPPING the Docker end-to-end test: {e}"
        print("\n" + "!" * 78 + "\n" + msg + "\n" + "!" * 78, file=sys.stderr)
        pytest.skip(msg)
    engine = de.Dockerd()
    s = None
    try:
        with timer.part("engine: start dockerd"):
            client = engine.start()
        s = Stack(client, timer)
        with timer.part("cleanup of an earlier run"):
            s.compose("down", "-v", "--remove-orphans", "-t", "2")
        yield s
    finally:
        try:
            if s is not None:
                with timer.part("down"):
                    try:
                        s.compose("down", "-v", "--remove-orphans", "-t", "5")
                    except Exception as e:  # noqa: BLE001 - the engine is stopped anyway
                        print(f"docker-compose down failed: {e}")
                s.close_client()
        finally:
            with timer.part("engine: stop dockerd"):
                engine.stop()
            print("\ntime of each part:\n" + timer.summary())
            if s is not None and s.image_sizes:
                print(s.image_sizes)


# the one image (server and worker) before deploy/Dockerfile had a target per role: rlps:test
# as the test built it just before the split (pyproject.toml of 11c911a, everything in one image),
# `docker image inspect --format "{{.Size}}"` on this engine
SINGLE_IMAGE_BYTES = 1_645_410_890
# importable in the worker image only
EXTRAS = ("gymnasium", "mujoco", "Box2D")
NOT_IN_IMAGES = ("matplotlib", "scipy", "pandas", "rliable", "arch")  # the experiments extra


def test_01_images_build_offline(stack, record_testsuite_property):
    with stack.timer.part("images: base image (docker import)"):
        de.import_base_image(stack.client)
    with stack.timer.part("images: server and worker images, offline build"):
        tags = de.build_role_images(stack.client)
    with stack.timer.part("images: prometheus image (Debian's binary)"):
        de.prometheus_image(stack.client)
    sizes = {role: de.image_size(tag) for role, tag in tags.items()}
    lines = [f"{tags[r]:<18} {sizes[r] / 1e6:7.0f} MB ({sizes[r] / SINGLE_IMAGE_BYTES:.0%} of the single "
             f"{SINGLE_IMAGE_BYTES / 1e9:.2f} GB image)" for r in tags]
    lines.append(f"the worker image adds {(sizes['worker'] - sizes['server']) / 1e6:.0f} MB to the server's layers")
    stack.image_sizes = "image sizes (docker image inspect --format '{{.Size}}'):\n  " + "\n  ".join(lines)
    print(stack.image_sizes)
    for role, size in sizes.items():  # in --junitxml's report
        record_testsuite_property(f"image_size_{role}_bytes", size)
    assert sizes["server"] < sizes["worker"] < SINGLE_IMAGE_BYTES
    layers = {r: stack.client.images.get(t).attrs["RootFS"]["Layers"] for r, t in tags.items()}
    shared = len([a for a, b in zip(layers["server"], layers["worker"]) if a == b])
    assert shared >= 3, "the worker image does not share the base and core layers of the server image"
    for role, tag in tags.items():
        img = stack.client.images.get(tag)
        cfg = img.attrs["Config"]
        print(f"{tag}: user {cfg['User']}, entrypoint {cfg['Entrypoint']}, cmd {cfg['Cmd']}, "
              f"{shared} of {len(layers[role])} layers shared")
        assert cfg["Entrypoint"] == ["rlps"] and cfg["Cmd"] == [role]
        assert cfg["User"].split(":")[0] not in ("", "0", "root")
        assert cfg["Healthcheck"]["Test"][1:] == ["/opt/rlps/bin/python", "/opt/rlps/bin/rlps-healthcheck"]
        out = stack.client.containers.run(tag, ["--help"], remove=True, network_mode="none")
        assert b"server" in out and b"worker" in out
        # CPU torch, non-root at run time; the extras only where they belong
        probe = ("import importlib.util as u, os, torch; "
                 f"print(os.getuid(), torch.__version__, torch.cuda.is_available(), "
                 f"*[m for m in {EXTRAS + NOT_IN_IMAGES!r} if u.find_spec(m)])")
        out = stack.client.containers.run(tag, ["-c", probe], entrypoint=["python"], remove=True,
                                          network_mode="none").decode()
        uid, version, cuda, *found = out.split()
        assert uid != "0" and version.endswith("+cpu") and cuda == "False", out
        assert found == ([] if role == "server" else list(EXTRAS)), (role, found)
    out = stack.client.containers.run(tags["server"], ["server", "--help"], remove=True, network_mode="none")
    assert b"--aggregator" in out


def test_02_up_and_rounds_advance_with_three_workers(stack):
    with stack.timer.part("up: parameter-server, 3 workers, prometheus"):
        stack.compose("up", "-d", "--no-build", "parameter-server", "worker", "prometheus", timeout=600)
    server = stack.containers("parameter-server")[0]
    server.reload()
    assert server.attrs["State"]["Health"]["Status"] == "healthy"
    assert len(stack.containers("worker")) == WORKERS
    with stack.timer.part("rounds: 3 rounds with 3 workers at the barrier"):
        def three_at_barrier():
            st = stack.status()
            return st if (st.rounds_completed >= 3 and st.active_workers == WORKERS
                          and len(st.last_round) == WORKERS) else None

        st = stack.wait("3 rounds with 3 workers", three_at_barrier, timeout=240)
    print(f"status: round {st.round}, version {st.version}, active {st.active_workers}, "
          f"last round weights {[round(w.weight, 3) for w in st.last_round]}")
    assert st.settings.barrier_size == WORKERS and st.settings.aggregator == "l-weighted"
    m1 = stack.metrics()
    assert m1["rlps_workers_active"] == WORKERS
    stack.wait("rounds_total to advance", lambda: stack.metrics()["rlps_rounds_total"] > m1["rlps_rounds_total"],
               timeout=60)
    assert m1["rlps_push_bytes_total"] > 0 and m1["rlps_pull_bytes_total"] > 0
    # the workers share the server's IPC namespace (compose `ipc:`): tensors go through /dev/shm
    assert m1["rlps_shm_bytes_total{direction=push}"] > 0 and m1["rlps_shm_bytes_total{direction=pull}"] > 0
    stack.round0 = st


def test_03_prometheus_sees_server_and_every_worker(stack):
    workers = stack.containers("worker")
    addrs = {c.attrs["NetworkSettings"]["Networks"][f"{PROJECT}_default"]["IPAddress"] for c in workers}

    def all_up():
        targets = stack.prom("targets")["data"]["activeTargets"]
        up = {(t["labels"]["job"], t["labels"]["instance"]) for t in targets if t["health"] == "up"}
        server_up = any(job == "rlps-server" for job, _ in up)
        worker_up = {inst.rsplit(":", 1)[0] for job, inst in up if job == "rlps-worker"}
        return (targets, up) if server_up and worker_up == addrs else None

    with stack.timer.part("prometheus: server and 3 workers up"):
        targets, up = stack.wait("Prometheus to see its targets up", all_up, timeout=90, every=1)
    print("prometheus targets up: " + ", ".join(sorted(f"{j} {i}" for j, i in up)))
    assert len([1 for j, _ in up if j == "rlps-worker"]) == WORKERS
    # the dashboard's queries answer from what Prometheus scraped
    with stack.timer.part("prometheus: dashboard queries"):
        exprs = [t["expr"] for p in json.loads(DASHBOARD.read_text())["panels"] for t in p.get("targets", [])]
        empty = []
        for expr in exprs:
            q = expr.replace("$__rate_interval", "30s")
            res = stack.wait(f"query {q}", lambda q=q: stack.prom("query", query=q)["data"]["result"] or None,
                             timeout=60, every=2)
            if not res:
                empty.append(q)
        assert not empty, empty
        stack.wait("Prometheus to have scraped 3 rounds", lambda: float(
            stack.prom("query", query="rlps_rounds_total")["data"]["result"][0]["value"][1]) >= 3, timeout=30)
        steps = stack.prom("query", query="rlps_worker_env_steps_total")["data"]["result"]
        assert len(steps) == WORKERS, steps
    # the image's HEALTHCHECK (deploy/healthcheck.py) also judges workers: by their /metrics
    with stack.timer.part("health: every worker container healthy"):
        def healthy():
            states = []
            for c in stack.containers("worker"):
                c.reload()
                states.append(c.attrs["State"].get("Health", {}).get("Status"))
            return states if states == ["healthy"] * WORKERS else None

        stack.wait("worker containers to report healthy", healthy, timeout=90, every=1)


def round_log(stack) -> list[dict]:
    server = stack.containers("parameter-server")[0]
    rc, out = server.exec_run(["cat", "/var/lib/rlps/checkpoints/rounds.jsonl"])
    assert rc == 0, out
    return [json.loads(line) for line in out.decode().splitlines() if line.strip()]


def test_04_frozen_worker_dropped_at_timeout_then_rejoins(stack):
    """A worker that stops answering (container paused) is dropped when the barrier times out:
    the round completes with the other two. Unpaused, it is waited for again."""
    victim = stack.containers("worker")[-1]
    before = stack.status()
    original = {w.worker_id for w in before.workers if w.active}
    assert len(original) == WORKERS
    with stack.timer.part("freeze worker: round closes at the barrier timeout with 2"):
        t0 = time.monotonic()
        victim.pause()
        try:
            st = stack.wait("a straggler to be dropped",
                            lambda: (s := stack.status()).stragglers_dropped > before.stragglers_dropped and s,
                            timeout=BARRIER_TIMEOUT + 60, every=0.2)
            dropped_after = time.monotonic() - t0
            timed_out = [r for r in round_log(stack) if r["timed_out"] and r["dropped"] and r["round"] >= before.round]
        finally:
            victim.unpause()
    assert timed_out, "no round closed by the barrier timeout"
    rec = timed_out[0]
    assert len(rec["dropped"]) == 1 and rec["dropped"][0] in original, rec
    victim_id = rec["dropped"][0]
    survivors = original - {victim_id}
    assert survivors <= {w["id"] for w in rec["workers"]}, (survivors, rec)
    assert rec["duration"] >= BARRIER_TIMEOUT - 0.5
    assert stack.metrics()["rlps_stragglers_dropped_total"] >= st.stragglers_dropped
    print(f"straggler {victim_id} dropped {dropped_after:.1f} s after the freeze (barrier timeout "
          f"{BARRIER_TIMEOUT} s): round {rec['round']} closed after {rec['duration']:.1f} s with the other two")
    with stack.timer.part("unfreeze: the worker is waited for again"):
        def back(last_round):
            s = stack.status()
            active = {w.worker_id: w for w in s.workers if w.active}
            return s if (len(active) == WORKERS and victim_id in active and len(s.last_round) == WORKERS
                         and active[victim_id].last_pushed_version > last_round) else None

        stack.wait("3 workers at the barrier again", lambda: back(rec["round"]), timeout=120)


def test_05_crashed_worker_container_restarts_and_rejoins_as_itself(stack):
    """SIGKILL a worker's process: the engine restarts the container, and the worker
    (RLPS_NAME={hostname}) joins again under its own id and pushes."""
    victim = stack.containers("worker")[0]
    victim.reload()
    restarts0 = victim.attrs["RestartCount"]
    host = victim.attrs["Config"]["Hostname"]
    before = stack.status()
    ids = {w.name: w.worker_id for w in before.workers}
    assert host in ids, (host, ids)
    # A crash, not `docker kill` (the engine treats that as a manual stop and would
    # not apply the restart policy): SIGKILL the container's process tree.
    with stack.timer.part("crash worker: container restarts, rejoins under its name, pushes"):
        os.kill(victim.attrs["State"]["Pid"], signal.SIGKILL)

        def restarted():
            victim.reload()
            return victim.attrs["RestartCount"] > restarts0 and victim.status == "running"

        stack.wait("the engine to restart the killed worker", restarted, timeout=60)
        started = victim.attrs["State"]["StartedAt"]
        v0 = stack.status().version

        def pushed_again():
            s = stack.status()
            me = [w for w in s.workers if w.worker_id == ids[host]]
            return s if me and me[0].active and me[0].last_pushed_version > v0 else None

        st = stack.wait("the restarted worker to push again", pushed_again, timeout=180)
        logs = victim.logs(since=_parse_ts(started)).decode(errors="replace")
    assert "rollout" in logs, logs
    assert len(st.workers) == len(before.workers), "the restarted worker joined as a new member"
    print(f"{host} rejoined as {ids[host]} and pushed; status version {st.version}, active {st.active_workers}")


def _parse_ts(ts: str) -> int:
    from datetime import datetime

    return int(datetime.fromisoformat(ts[:26].rstrip("Z") + "+00:00").timestamp())


def test_06_server_restart_resumes_from_checkpoint(stack):
    server = stack.containers("parameter-server")[0]
    before = stack.status()
    assert before.version > 0
    with stack.timer.part("restart server: container restart"):
        server.restart(timeout=20)
        st = stack.wait("the server to answer again", lambda: stack.status(), timeout=120)
    print(f"version before restart {before.version}, right after {st.version}")
    assert st.version >= before.version, "the server did not resume from its checkpoint"
    with stack.timer.part("restart server: workers reconnect, rounds advance"):
        def advancing():
            s = stack.status()
            return s if (s.version >= st.version + 2 and s.active_workers == WORKERS
                         and len(s.last_round) == WORKERS) else None

        st2 = stack.wait("rounds with 3 reconnected workers", advancing, timeout=240)
    print(f"after restart: version {st2.version}, active {st2.active_workers}")
    logs = server.logs(tail=300).decode(errors="replace")
    assert "resumed from" in logs, logs[-3000:]
