"""A private Docker engine for the container tests, and the offline image build.

Nothing here touches a system-wide Docker: dockerd runs with its own data root,
exec root, pid file and socket, leaves the host firewall alone
(--iptables=false --ip-masq=false), creates no docker0 bridge (--bridge=none)
and hands out container addresses from RLPS_DOCKER_POOL (default
10.214.0.0/16), so containers only talk to each other and to this host.

The base image is Debian bookworm from debootstrap (no registry is reachable
here), and the wheels of the images (the core and the worker extra) come from a
host folder built with pip download / pip wheel; both are cached under
RLPS_DOCKER_CACHE (default /var/cache/rlps-docker) so that reruns are fast.
deploy/Dockerfile makes one image per role: SERVER_IMAGE and WORKER_IMAGE.

Run by hand:  python tests/_docker_engine.py start|stop|images
"""

from __future__ import annotations

import hashlib
import io
import os
import shutil
import subprocess
import sys
import tarfile
import tempfile
import time
import tomllib
from pathlib import Path
from rlps.cli.procs import pid_alive, stop_pids

REPO = Path(__file__).resolve().parents[1]
CACHE = Path(os.environ.get("RLPS_DOCKER_CACHE", "/var/cache/rlps-docker"))
STATE = Path(os.environ.get("RLPS_DOCKER_STATE", "/var/lib/rlps-docker"))
RUN = Path(os.environ.get("RLPS_DOCKER_RUN", "/tmp/rlps-docker"))
POOL = os.environ.get("RLPS_DOCKER_POOL", "10.214.0.0/16")
SOCKET = RUN / "docker.sock"
PIDFILE = RUN / "dockerd.pid"
DOCKER_HOST = f"unix://{SOCKET}"
BASE_IMAGE = "rlps-base:bookworm-minbase"
SERVER_IMAGE = "rlps-server:test"
WORKER_IMAGE = "rlps-worker:test"
ROLE_IMAGES = {"server": SERVER_IMAGE, "worker": WORKER_IMAGE}
TORCH_WHEEL = Path("/opt/wheels/torch-2.13.0+cpu-cp311-cp311-manylinux_2_28_x86_64.whl")
DEBIAN_MIRROR = os.environ.get("RLPS_DEBIAN_MIRROR", "http://deb.debian.org/debian")

# command -> Debian package that brings it
DEBIAN_TOOLS = {
    "dockerd": "docker.io",
    "docker-compose": "docker-compose",
    "debootstrap": "debootstrap",
    "prometheus": "prometheus",
    "promtool": "prometheus",
}


class Unavailable(RuntimeError):
    """A prerequisite from outside (Debian's packages) cannot be had: skip."""


def log(msg: str) -> None:
    print(f"[docker-engine {time.strftime('%H:%M:%S')}] {msg}", flush=True)


class Timer:
    """Prints how long each part takes; the summary is kept in .parts."""

    def __init__(self) -> None:
        self.parts: list[tuple[str, float]] = []

    def part(self, name: str):
        timer = self

        class _Part:
            def __enter__(self):
                self.t0 = time.monotonic()
                log(f"--> {name}")
                return self

            def __exit__(self, *exc):
                dt = time.monotonic() - self.t0
                timer.parts.append((name, dt))
                log(f"<-- {name}: {dt:.1f} s{' (FAILED)' if exc[0] else ''}")
                return False

        return _Part()

    def summary(self) -> str:
        return "\n".join(f"  {dt:7.1f} s  {name}" for name, dt in self.parts)


# --------------------------------------------------------------------------- packages

_apt_updated = False


def ensure_debian_tools(tools=DEBIAN_TOOLS) -> None:
    missing = sorted({pkg for cmd, pkg in tools.items() if shutil.which(cmd) is None})
    if not missing:
        return
    if os.geteuid() != 0:
        raise Unavailable(f"missing {missing} and not root to apt-get install them")
    global _apt_updated
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    if not _apt_updated:
        log("apt-get update")
        r = subprocess.run(["apt-get", "update", "-qq"], env=env, capture_output=True, text=True,
                           timeout=300)
        if r.returncode != 0:
            raise Unavailable(f"apt-get update failed (Debian's packages unreachable?):\n{r.stderr}")
        _apt_updated = True
    log(f"apt-get install {' '.join(missing)}")
    r = subprocess.run(["apt-get", "install", "-y", "-qq", *missing], env=env,
                       capture_output=True, text=True, timeout=600)
    if r.returncode != 0:
        raise Unavailable(f"apt-get install {missing} failed:\n{r.stdout[-2000:]}\n{r.stderr[-2000:]}")


# --------------------------------------------------------------------------- dockerd

    return True


def _cmdline(pid: int) -> list[str]:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().decode().split("\0")
    except OSError:
        return []


def _our_dockerd_pid() -> int | None:
    """The pid in our pid file, if that process is a dockerd using our socket."""
    try:
        pid = int(PIDFILE.read_text().strip())
    except (OSError, ValueError):
        return None
    cmd = _cmdline(pid)
    if pid_alive(pid) and cmd and "dockerd" in cmd[0] and f"--pidfile={PIDFILE}" in cmd:
        return pid
    return None


class Dockerd:
    """dockerd with its own roots; stop() ends it by its PID whatever happens."""

    def __init__(self) -> None:
        self.proc: subprocess.Popen | None = None
        self.pid: int | None = None
        self.logfile = RUN / "dockerd.log"

    def start(self, timeout: float = 60.0):
        import docker

        RUN.mkdir(parents=True, exist_ok=True)
        (STATE / "data").mkdir(parents=True, exist_ok=True)
        stale = _our_dockerd_pid()
        if stale:
            log(f"stopping a dockerd left over from an earlier run (pid {stale})")
            self.stop_pid(stale)
        cmd = [
            shutil.which("dockerd") or "dockerd",
            f"--data-root={STATE / 'data'}",
            f"--exec-root={RUN / 'exec'}",
            f"--pidfile={PIDFILE}",
            f"--host={DOCKER_HOST}",
            "--iptables=false",
            "--ip-masq=false",
            "--ip6tables=false",
            "--bridge=none",
            f"--default-address-pool=base={POOL},size=24",
            "--storage-driver=overlay2",
            "--log-level=warn",
            # containerd of its own, under our exec root
            "--containerd-namespace=rlps-test",
            "--containerd-plugins-namespace=rlps-test-plugins",
        ]
        log("starting " + " ".join(cmd))
        out = open(self.logfile, "ab")
        self.proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT,
                                     start_new_session=True)
        self.pid = self.proc.pid
        deadline = time.monotonic() + timeout
        last = None
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"dockerd exited with {self.proc.returncode}:\n{self.tail_log()}")
            if SOCKET.exists():
                try:
                    client = docker.DockerClient(base_url=DOCKER_HOST, timeout=600)
                    client.ping()
                    log(f"dockerd up (pid {self.pid}, server {client.version()['Version']})")
                    return client
                except Exception as e:  # noqa: BLE001 - still starting
                    last = e
            time.sleep(0.3)
        self.stop()
        raise RuntimeError(f"dockerd did not answer within {timeout} s ({last}):\n{self.tail_log()}")

    def tail_log(self, n: int = 40) -> str:
        try:
            return "\n".join(self.logfile.read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return ""

    @staticmethod
    def stop_pid(pid: int, timeout: float = 30.0) -> None:
        stop_pids([pid], grace=timeout)

    def stop(self) -> None:
        if self.pid is None:
            return
        log(f"stopping dockerd pid {self.pid}")
        self.stop_pid(self.pid)
        if self.proc is not None:
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                pass
        self.pid = None


# --------------------------------------------------------------------------- base image

def base_rootfs_tar() -> Path:
    """Debian bookworm minbase + python3 + python3-venv as a tarball (cached)."""
    tar = CACHE / "bookworm-minbase-python3.tar"
    if tar.exists():
        return tar
    CACHE.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=CACHE, prefix="rootfs.") as tmp:
        root = Path(tmp) / "rootfs"
        cmd = ["debootstrap", "--variant=minbase", "--include=python3,python3-venv",
               "bookworm", str(root), DEBIAN_MIRROR]
        log(" ".join(cmd))
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
        if r.returncode != 0:
            raise Unavailable(f"debootstrap failed (Debian's packages unreachable?):\n{r.stdout[-3000:]}")
        for junk in ["var/cache/apt/archives", "var/lib/apt/lists", "usr/share/doc",
                     "usr/share/man", "usr/share/info", "usr/share/locale"]:
            p = root / junk
            if p.exists():
                shutil.rmtree(p)
                p.mkdir()
        part = tar.with_suffix(".part")
        subprocess.run(["tar", "--numeric-owner", "-C", str(root), "-cf", str(part), "."], check=True)
        part.rename(tar)
    return tar


def import_base_image(client) -> str:
    """docker import of the cached rootfs (skipped when the image is already there)."""
    import docker

    tar = base_rootfs_tar()
    digest = hashlib.sha256(f"{tar.stat().st_size}-{tar.stat().st_mtime_ns}".encode()).hexdigest()[:12]
    stamp = CACHE / "base-image.digest"
    try:
        client.images.get(BASE_IMAGE)
        if stamp.exists() and stamp.read_text() == digest:
            return BASE_IMAGE
    except docker.errors.ImageNotFound:
        pass
    log(f"docker import {tar} -> {BASE_IMAGE}")
    repo, tag = BASE_IMAGE.split(":")
    client.api.import_image_from_file(str(tar), repository=repo, tag=tag,
                                      changes=['ENV LANG=C.UTF-8',
                                               'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin',
                                               'CMD ["/bin/bash"]'])
    stamp.write_text(digest)
    return BASE_IMAGE


# --------------------------------------------------------------------------- wheels

def project_requirements(extras: tuple[str, ...] = ("worker",)) -> list[str]:
    """What the images install: the core (server image) and the worker extra (worker image),
    as deploy/requirements.py prints them for the Dockerfile."""
    sys.path.insert(0, str(REPO / "deploy"))
    try:
        from requirements import requirements
    finally:
        sys.path.pop(0)
    meta = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    return requirements(meta, list(extras))


def wheel_folder() -> Path:
    """Every wheel the images need (not the project itself), for pip --no-index.

    torch comes from the CPU wheel on this machine's disk; sdists are turned into
    wheels here, so that the image build needs no compiler and no index.
    """
    reqs = project_requirements() + ["pip", "setuptools>=77", "wheel"]  # 77: pyproject.toml's build-system
    key = hashlib.sha256(("\n".join(reqs) + TORCH_WHEEL.name).encode()).hexdigest()[:12]
    folder = CACHE / f"wheels-{key}"
    if (folder / ".complete").exists():
        return folder
    CACHE.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=CACHE, prefix="wheels."))
    try:
        pip = [sys.executable, "-m", "pip"]
        links = ["--find-links", str(TORCH_WHEEL.parent)] if TORCH_WHEEL.exists() else []
        req = tmp / "requirements.txt"
        req.write_text("\n".join(reqs) + "\n")
        log(f"pip download {len(reqs)} requirements -> {folder}")
        r = subprocess.run([*pip, "download", "-q", "-d", str(tmp), *links, "-r", str(req),
                            "--only-binary=torch"], capture_output=True, text=True, timeout=900)
        if r.returncode != 0:
            raise Unavailable(f"pip download failed (PyPI unreachable?):\n{r.stderr[-3000:]}")
        for sdist in [*tmp.glob("*.tar.gz"), *tmp.glob("*.zip")]:
            log(f"pip wheel {sdist.name}")
            subprocess.run([*pip, "wheel", "-q", "--no-deps", "-w", str(tmp), str(sdist)],
                           check=True, capture_output=True, timeout=900)
            sdist.unlink()
        req.unlink()
        (tmp / ".complete").write_text("\n".join(sorted(p.name for p in tmp.glob("*.whl"))))
        if folder.exists():
            shutil.rmtree(folder)
        tmp.rename(folder)
        for old in CACHE.glob("wheels-*"):  # folders of earlier dependency lists
            if old != folder:
                shutil.rmtree(old, ignore_errors=True)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return folder


# --------------------------------------------------------------------------- build

def _context_tar(wheels: Path, out: Path) -> None:
    """The repository (minus deploy/Dockerfile.dockerignore) plus wheels/ as a tar."""
    from docker.utils.build import exclude_paths

    ignore = REPO / "deploy" / "Dockerfile.dockerignore"
    patterns = [ln.strip() for ln in ignore.read_text().splitlines()
                if ln.strip() and not ln.startswith("#")]
    with tarfile.open(out, "w") as tf:
        for rel in sorted(exclude_paths(str(REPO), patterns, dockerfile="deploy/Dockerfile")):
            tf.add(REPO / rel, arcname=rel, recursive=False)
        for whl in sorted(wheels.glob("*.whl")):
            tf.add(whl, arcname=f"wheels/{whl.name}")


def _build(client, ctx: Path, tag: str, base: str, target: str | None = None) -> None:
    log(f"docker build{' --target ' + target if target else ''} -> {tag}")
    with open(ctx, "rb") as f:
        lines = []
        for chunk in client.api.build(fileobj=f, custom_context=True, dockerfile="deploy/Dockerfile",
                                      tag=tag, target=target, rm=True, forcerm=True, decode=True,
                                      network_mode="none", pull=False,
                                      buildargs={"BASE_IMAGE": base, "WHEELS": "wheels"}):
            if "stream" in chunk:
                line = chunk["stream"].rstrip()
                if line:
                    lines.append(line)
                    if line.startswith("Step ") or "Successfully" in line:
                        log("build: " + line[:160])
            if "error" in chunk:
                raise RuntimeError("docker build failed: " + chunk["error"] + "\n" + "\n".join(lines[-40:]))


def build_role_images(client, base: str = BASE_IMAGE) -> dict[str, str]:
    """Builds deploy/Dockerfile's targets worker and server offline: base from debootstrap,
    pip from wheels/. Returns {role: tag}.

    The builds run with network_mode=none, so they cannot reach any index. The
    worker-deps stage is tagged too (WORKER_IMAGE-deps; core-deps is its parent), so
    that pruning the dangling images of earlier builds keeps the layer cache of this one.
    """
    wheels = wheel_folder()
    with tempfile.TemporaryDirectory(prefix="rlps-ctx.") as tmp:
        ctx = Path(tmp) / "context.tar"
        _context_tar(wheels, ctx)
        log(f"build context {ctx.stat().st_size / 1e6:.0f} MB")
        _build(client, ctx, f"{WORKER_IMAGE}-deps", base, target="worker-deps")
        for role, tag in ROLE_IMAGES.items():
            _build(client, ctx, tag, base, target=role)
    freed = client.images.prune(filters={"dangling": True}).get("SpaceReclaimed", 0)
    if freed:
        log(f"pruned dangling images of earlier builds: {freed / 1e9:.1f} GB")
    return dict(ROLE_IMAGES)


def image_size(tag: str) -> int:
    """`docker image inspect --format '{{.Size}}'` on this engine: bytes of all the image's layers."""
    docker = shutil.which("docker")
    if docker is None:  # the API reports the same number
        import docker as docker_py

        return int(docker_py.DockerClient(base_url=DOCKER_HOST).images.get(tag).attrs["Size"])
    r = subprocess.run([docker, "image", "inspect", "--format", "{{.Size}}", tag], capture_output=True, text=True,
                       env=dict(os.environ, DOCKER_HOST=DOCKER_HOST), timeout=60, check=True)
    return int(r.stdout.strip())


def prometheus_image(client, tag: str = "rlps-test-prometheus:local", base: str = BASE_IMAGE) -> str:
    """Debian's prometheus binary in the debootstrap base: stands in for prom/prometheus."""
    binary = shutil.which("prometheus")
    if not binary:
        raise Unavailable("no prometheus binary (Debian package prometheus)")
    dockerfile = (
        f"FROM {base}\n"
        "COPY prometheus /bin/prometheus\n"
        "RUN mkdir -p /prometheus /etc/prometheus && chown 65534:65534 /prometheus\n"
        "USER 65534\n"
        "WORKDIR /prometheus\n"
        'ENTRYPOINT ["/bin/prometheus"]\n'
        'CMD ["--config.file=/etc/prometheus/prometheus.yml", "--storage.tsdb.path=/prometheus"]\n'
    )
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tf:
        data = dockerfile.encode()
        ti = tarfile.TarInfo("Dockerfile")
        ti.size = len(data)
        tf.addfile(ti, io.BytesIO(data))
        tf.add(binary, arcname="prometheus")
    buf.seek(0)
    for chunk in client.api.build(fileobj=buf, custom_context=True, tag=tag, rm=True, decode=True,
                                  network_mode="none", pull=False):
        if "error" in chunk:
            raise RuntimeError("prometheus image build failed: " + chunk["error"])
    return tag


def main(argv: list[str]) -> int:
    what = argv[1] if len(argv) > 1 else "images"
    if what == "stop":
        pid = _our_dockerd_pid()
        if pid:
            Dockerd.stop_pid(pid)
            log(f"stopped dockerd {pid}")
        return 0
    ensure_debian_tools()
    d = Dockerd()
    client = d.start()
    t = Timer()
    with t.part("base image"):
        import_base_image(client)
    if what == "images":
        with t.part("role images"):
            for tag in build_role_images(client).values():
                log(f"{tag}: {image_size(tag) / 1e6:.0f} MB")
        with t.part("prometheus image"):
            prometheus_image(client)
        print(t.summary())
        d.stop()
    else:
        log(f"dockerd left running: DOCKER_HOST={DOCKER_HOST}; stop with: {sys.argv[0]} stop")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
