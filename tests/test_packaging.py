"""The split of the dependencies (pyproject.toml): the core runs the server, the client
and the contract without the `worker` and `experiments` extras.

* pyproject.toml: the core names none of the extras' packages, the pins stay, `dev`
  pulls in both extras (so `make test` has everything);
* in subprocesses whose imports of the extras' packages fail (a sys.meta_path hook, as
  if they were not installed): every module of the server, client, contract and the
  health/status commands imports, `rlps server --help` works, and a server started that
  way serves health, status and training rounds from a client under the same hook.

The server image (deploy/Dockerfile, target server) is built from the core alone;
tests/test_compose_docker.py checks there that the extras are really absent.
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import sys
import textwrap
import time
import tomllib
import urllib.request
from pathlib import Path

import pytest

from conftest import LISTENING, METRICS_ON, held_port, wait_for_line

REPO = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())
PROJECT = PYPROJECT["project"]

# top-level import names of the extras' packages and of what they pull in
BLOCKED = ["gymnasium", "mujoco", "Box2D", "pygame", "matplotlib", "scipy", "rliable", "arch", "pandas",
           "statsmodels", "seaborn", "ray"]

# distribution names of the extras (pyproject spellings, lower case)
WORKER_DISTS = {"gymnasium", "mujoco"}
EXPERIMENT_DISTS = {"matplotlib", "scipy", "rliable", "arch", "pandas"}

# The server's side of the package: everything but the workers (rlps.worker, and
# rlps.cli.train which runs them) and the experiments.
SERVER_SIDE = ["rlps", "rlps.v1", "rlps.server", "rlps.cli"]
NOT_SERVER_SIDE = {"rlps.worker", "rlps.experiments", "rlps.cli.train"}

# Every finder on sys.meta_path is wrapped so that it does not find the blocked names:
# `import pandas` raises ModuleNotFoundError and importlib.util.find_spec("pandas") is None,
# exactly as when pandas is not installed (torch probes optional modules that way).
PRELUDE = textwrap.dedent(f"""
    import atexit, sys

    BLOCKED = {BLOCKED!r}
    looked_up = []

    class HideExtras:
        def __init__(self, finder):
            self._finder = finder

        def find_spec(self, name, path=None, target=None):
            if name.partition(".")[0] in BLOCKED:
                looked_up.append(name)
                return None
            find = getattr(self._finder, "find_spec", None)
            return find(name, path, target) if find else None

        def __getattr__(self, attr):  # find_distributions, invalidate_caches, ...
            return getattr(self._finder, attr)

    assert not [m for m in sys.modules if m.partition(".")[0] in BLOCKED]
    sys.meta_path[:] = [HideExtras(f) for f in sys.meta_path]
    atexit.register(lambda: looked_up and print("blocked names looked up:", sorted(set(looked_up)),
                                                file=sys.stderr))
""")


def dist_name(req: str) -> str:
    return re.match(r"\s*([A-Za-z0-9_.-]+)", req).group(1).lower().replace("_", "-")


def run_blocked(code: str, *, timeout: float = 120, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", PRELUDE + textwrap.dedent(code)], capture_output=True, text=True,
                          timeout=timeout, cwd=REPO, **kw)


# --------------------------------------------------------------------------- pyproject.toml


def test_core_has_none_of_the_extras():
    core = {dist_name(r) for r in PROJECT["dependencies"]}
    extras = PROJECT["optional-dependencies"]
    assert not core & (WORKER_DISTS | EXPERIMENT_DISTS), core & (WORKER_DISTS | EXPERIMENT_DISTS)
    for need in ("torch", "numpy", "grpcio", "grpcio-health-checking", "grpcio-reflection", "protobuf",
                 "prometheus-client", "safetensors", "rich", "pyyaml", "tensorboard"):
        assert need in core, need
    # the CPU wheel on disk; any other spec resolves a CUDA build
    assert "torch==2.13.0" in PROJECT["dependencies"]
    assert {dist_name(r) for r in extras["worker"]} == WORKER_DISTS
    assert "mujoco==4.0.1" in extras["worker"]
    assert {dist_name(r) for r in extras["experiments"]} == EXPERIMENT_DISTS
    assert "arch>=7,<8" in extras["experiments"] and "pandas<3" in extras["experiments"]
    assert {dist_name(r) for r in extras["bench"]} == {"ray", "py-spy", "stable-baselines3"}


def test_dev_and_all_pull_in_worker_and_experiments():
    sys.path.insert(0, str(REPO / "deploy"))
    try:
        from requirements import requirements
    finally:
        sys.path.pop(0)
    for extra in ("dev", "all"):
        names = {dist_name(r) for r in requirements(PROJECT, [extra], core=False)}
        assert WORKER_DISTS | EXPERIMENT_DISTS <= names, (extra, names)
    assert requirements(PROJECT, []) == PROJECT["dependencies"]
    assert requirements(PROJECT, ["worker"], core=False) == PROJECT["optional-dependencies"]["worker"]
    # make test / make train install the dev extra
    assert "-e '.[dev]'" in (REPO / "Makefile").read_text()


# --------------------------------------------------------------------------- the import closure


def test_server_side_imports_without_the_extras():
    r = run_blocked(f"""
        import importlib, pkgutil
        done = []
        for pkg in {SERVER_SIDE!r}:
            mod = importlib.import_module(pkg)
            done.append(pkg)
            for info in pkgutil.iter_modules(mod.__path__, pkg + "."):
                if info.name in {sorted(NOT_SERVER_SIDE)!r} or info.name.endswith("__main__"):
                    continue
                importlib.import_module(info.name)
                done.append(info.name)
        from rlps import ParameterServerClient
        import rlps.server.app, rlps.server.cli, rlps.cli.health
        print(" ".join(done))
        # the extras really are unreachable in here
        for name in BLOCKED:
            try:
                importlib.import_module(name)
            except ImportError:
                continue
            raise SystemExit(f"{{name}} imported despite the block")
    """)
    assert r.returncode == 0, r.stdout + r.stderr
    done = r.stdout.split()
    print(f"imported {len(done)} modules without the extras: {' '.join(done)}")
    for mod in ("rlps.client", "rlps.server.app", "rlps.server.servicer", "rlps.server.cli", "rlps.cli.health"):
        assert mod in done, mod


@pytest.mark.parametrize("argv", [["--help"], ["server", "--help"], ["health", "--help"], ["status", "--help"]])
def test_cli_help_without_the_extras(argv):
    r = run_blocked(f"""
        from rlps.cli import main
        try:
            main({argv!r})
        except SystemExit as e:
            sys.exit(e.code)
    """)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "usage: rlps" in r.stdout


@pytest.mark.timeout(180)
def test_server_runs_rounds_without_the_extras(tmp_path):
    """A server, `rlps health`, `rlps status` and a client (linear regression) with the extras blocked."""
    # Ports: gRPC on port 0, read from the server's start line; --metrics-port takes no "any
    # port" (0 is off), so that one is held (conftest.held_port) until the server listens on it.
    hold = contextlib.ExitStack()
    metrics = hold.enter_context(held_port())
    argv = ["server", "--host", "127.0.0.1", "--port", "0", "--metrics-port", str(metrics),
            "--workers", "1", "--aggregator", "avg", "--optimizer", "sgd", "--lr", "0.1",
            "--checkpoint-dir", str(tmp_path / "ckpt"), "--checkpoint-interval", "1", "--round-log", str(tmp_path / "rounds.jsonl")]
    helptext = run_blocked("from rlps.cli import main\ntry:\n    main(['server', '--help'])\nexcept SystemExit:\n"
                           "    pass\n").stdout
    if "--tensorboard" in helptext:  # TensorBoard scalars are part of the core
        argv += ["--tensorboard", str(tmp_path / "tb")]
    env = {k: v for k, v in os.environ.items() if not k.startswith("RLPS_")}
    log = open(tmp_path / "server.log", "w+")
    server = subprocess.Popen([sys.executable, "-c", PRELUDE + f"from rlps.cli import main\nsys.exit(main({argv!r}))"],
                              stdout=log, stderr=subprocess.STDOUT, env=env, cwd=tmp_path, start_new_session=True)
    try:
        with hold:
            started = wait_for_line(tmp_path / "server.log", LISTENING + ", " + METRICS_ON, server, timeout=60)
        port = int(started.group(1))
        assert int(started.group(2)) == metrics
        deadline = time.monotonic() + 60
        while True:
            h = run_blocked(f"from rlps.cli import main\nsys.exit(main(['health', '--addr', '127.0.0.1:{port}']))",
                            env=env)
            if h.returncode == 0:
                break
            assert server.poll() is None, f"server exited {server.returncode}:\n{(tmp_path / 'server.log').read_text()}"
            assert time.monotonic() < deadline, h.stdout + h.stderr
            time.sleep(0.5)
        assert "SERVING" in h.stdout
        c = run_blocked(f"""
            import numpy as np
            from rlps import ParameterServerClient
            rng = np.random.default_rng(0)
            X = rng.standard_normal((64, 2)).astype(np.float32)
            y = X @ np.array([1.0, -2.0], np.float32)
            with ParameterServerClient("127.0.0.1:{port}", name="core-only", timeout=10) as client:
                init = {{"w": np.zeros(2, np.float32)}}
                if client.join(init).needs_initial_weights:
                    client.propose_initial(init)
                weights = client.pull(min_version=0)
                for _ in range(5):
                    err = X @ weights.tensors["w"] - y
                    loss = float(np.mean(err ** 2))
                    weights = client.exchange(weights.version, {{"w": 2 * X.T @ err / len(y)}},
                                              reward=-loss, loss=loss, num_samples=len(y))
                print("version", weights.version, "loss", loss)
                client.leave()
        """, env=env)
        assert c.returncode == 0, c.stdout + c.stderr
        assert "version 5" in c.stdout, c.stdout
        s = run_blocked(f"from rlps.cli import main\nsys.exit(main(['status', '--server', '127.0.0.1:{port}']))",
                        env=env)
        assert s.returncode == 0 and '"barrier_size": 1' in s.stdout, s.stdout + s.stderr
        assert list((tmp_path / "ckpt").glob("*.safetensors")), "no checkpoint written"
        text = urllib.request.urlopen(f"http://127.0.0.1:{metrics}/metrics", timeout=5).read().decode()
        assert "rlps_rounds_total 5.0" in text, text[-2000:]  # prometheus-client is part of the core
        assert (tmp_path / "rounds.jsonl").read_text().count("\n") >= 5
        for p in (h, c, s):  # the client and the CLI's health/status do not even look
            assert "blocked names looked up" not in p.stderr, p.stderr
    finally:
        if server.poll() is None:
            os.killpg(server.pid, signal.SIGTERM)
            try:
                server.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(server.pid, signal.SIGKILL)
                server.wait()
        log.close()
    out = (tmp_path / "server.log").read_text()
    print(out[-2000:])
    assert "Traceback" not in out, out
    tried = re.findall(r"blocked names looked up: (.*)", out)
    print(f"names of the extras the server looked up (and did without): {tried or 'none'}")


def test_no_worker_module_imports_grpc():
    """A worker handles the client's errors by their classes (rlps.errors): gRPC stays a
    detail of the client."""
    worker = Path(__file__).resolve().parents[1] / "worker"
    found = [f"{p.name}:{i}" for p in sorted(worker.glob("*.py"))
             for i, line in enumerate(p.read_text().splitlines(), 1)
             if line.strip().startswith(("import grpc", "from grpc"))]
    assert sorted(worker.glob("*.py")) and not found, found
