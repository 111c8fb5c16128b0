"""The image's health check (deploy/healthcheck.py) against a real `rlps server` process: it reads
the process's flags with rlps's own definitions (argv and RLPS_* variables alike)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from conftest import held_port, wait_for_line

CHECK = Path(__file__).resolve().parents[1] / "deploy" / "healthcheck.py"


def check(pid: int) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if not k.startswith("RLPS_")}
    return subprocess.run([sys.executable, str(CHECK)], capture_output=True, text=True, timeout=60,
                          env={**env, "RLPS_HEALTH_PID": str(pid)})


def test_the_health_check_finds_the_servers_port_in_its_environment_and_its_flags(tmp_path):
    base = {k: v for k, v in os.environ.items() if not k.startswith("RLPS_")}
    for how in ("env", "flag"):
        log = tmp_path / f"{how}.log"
        with held_port() as port, open(log, "w") as out:
            args = ["--host", "127.0.0.1", "--metrics-port", "0"] + (["--port", str(port)] if how == "flag" else [])
            env = {**base, **({"RLPS_PORT": str(port)} if how == "env" else {})}
            proc = subprocess.Popen([sys.executable, "-m", "rlps.cli", "server", *args], stdout=out,
                                    stderr=subprocess.STDOUT, env=env)
            try:
                wait_for_line(log, rf"listening on 127\.0\.0\.1:{port}", proc)
                ok = check(proc.pid)
                assert ok.returncode == 0 and "server healthy" in ok.stdout, (ok.stdout, ok.stderr)
            finally:
                proc.terminate()
                proc.wait(30)
        gone = check(proc.pid)
        assert gone.returncode == 1 and "no rlps process" in gone.stderr


def test_a_server_that_does_not_answer_is_unhealthy(tmp_path):
    """A process whose flags name a port nobody serves: the check fails within its timeout."""
    with held_port() as port:
        # A process the check takes for `rlps server` (its third argument ends with rlps.cli),
        # whose port is bound and never listens.
        sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)  # rlps.cli", "server",
                                    "--host", "127.0.0.1", "--port", str(port)])
        try:
            out = subprocess.run([sys.executable, str(CHECK)], capture_output=True, text=True, timeout=60,
                                 env={**os.environ, "RLPS_HEALTH_PID": str(sleeper.pid), "RLPS_HEALTH_TIMEOUT": "2"})
        finally:
            sleeper.terminate()
            sleeper.wait(30)
    assert out.returncode == 1 and "unhealthy" in out.stderr, (out.stdout, out.stderr)
