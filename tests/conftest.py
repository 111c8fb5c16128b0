"""Shared fixtures: a real rlps server on loopback, started in-process; port helpers.

Ports: a process the tests start binds port 0 and reports the port it got (`rlps server
--port 0` prints "listening on HOST:PORT", `rlps worker --metrics-port -1` prints
"metrics on :PORT", ServerHandle has .port); the tests read it with `wait_for_line`.
Picking a "free" port in the test and closing it before the child binds is a race (another
port-0 bind may get it first). For the few that cannot report, `held_port` keeps the port
bound until the child listens on it.
"""

from __future__ import annotations

import asyncio
import contextlib
import re
import socket
import subprocess
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from prometheus_client.parser import text_string_to_metric_families

from rlps import ParameterServerClient
from rlps.server.app import ServerConfig, ServerHandle
from rlps.server.core import Settings
from rlps.v1 import parameter_server_pb2 as pb
from rlps.wire import iter_chunks, specs_of


@pytest.fixture
def make_server():
    """make_server(workers=2, aggregator="sum", ...) -> a started ServerHandle on 127.0.0.1."""
    handles: list[ServerHandle] = []

    def make(*, checkpoint_dir=None, checkpoint_interval=10, resume=False, round_log=None, token=None,
             tls=None, **settings) -> ServerHandle:
        settings.setdefault("barrier_size", settings.pop("workers", 2))
        cfg = ServerConfig(Settings(**settings), host="127.0.0.1", port=0, metrics_port=-1,
                           checkpoint_dir=checkpoint_dir, checkpoint_interval=checkpoint_interval, resume=resume,
                           round_log=round_log, token=token, **(tls or {}))
        h = ServerHandle(cfg).start()
        handles.append(h)
        return h

    yield make
    for h in handles:
        h.stop()


def model(seed: int = 0, sizes=((3, 4), (4,))) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {f"t{i}": rng.standard_normal(s).astype(np.float32) for i, s in enumerate(sizes)}


def clients(server: ServerHandle, n: int, init: dict[str, np.ndarray], **kw) -> list[ParameterServerClient]:
    """n joined clients; the first proposes `init` as the initial weights."""
    cs = [ParameterServerClient(server.address, name=f"w{i}", timeout=10, push_timeout=30, pull_timeout=30, **kw)
          for i in range(n)]
    for c in cs:
        c.join(init)
    cs[0].propose_initial(init)
    return cs


def scrape(server: ServerHandle) -> dict[str, float]:
    """Every sample of the server's /metrics, fetched over HTTP, keyed 'name{labels}'."""
    text = urllib.request.urlopen(f"http://127.0.0.1:{server.server.metrics_port}/metrics", timeout=5).read()
    out = {}
    for fam in text_string_to_metric_families(text.decode()):
        for s in fam.samples:
            labels = ",".join(f"{k}={v}" for k, v in sorted(s.labels.items()))
            out[f"{s.name}{{{labels}}}" if labels else s.name] = s.value
    return out


def weights_bytes(server: ServerHandle) -> bytes:
    return server.call(lambda: server.core.model.snapshot)


# --------------------------------------------------------------------------- the core, driven directly

def spec_protos(t):
    return [s.to_proto() for s in specs_of(t)]


async def chunks(tensors, gate: asyncio.Event | None = None, waiting: asyncio.Event | None = None,
                 consumed: asyncio.Event | None = None, size: int = 16):
    """A push's data in chunks of `size` bytes, for driving the core directly. `gate`: hold
    back the second chunk until set, and set `waiting` once the core has taken the first one
    and asks for the next (the push is provably mid-stream). `consumed`: set when the core
    asks past the last chunk (all of the data is in)."""
    for i, c in enumerate(iter_chunks([memoryview(v).cast("B") for v in tensors.values()], size)):
        if gate is not None and i == 1:
            if waiting is not None:
                waiting.set()
            await gate.wait()
        yield c
    if consumed is not None:
        consumed.set()


def header(wid, version, tensors, kind=pb.GRADIENT, reward=0.0, loss=1.0):
    total = sum(v.nbytes for v in tensors.values())
    return pb.PushHeader(worker_id=wid, version=version, kind=kind, tensors=spec_protos(tensors), reward=reward,
                         loss=loss, num_samples=1, total_bytes=total)


@contextlib.contextmanager
def held_port(host: str = "127.0.0.1", port: int = 0) -> Iterator[int]:
    """A port for a child that cannot bind port 0 and report the port (`rlps server
    --metrics-port` takes 0 as "off"), held for the whole `with` block: bound with
    SO_REUSEADDR and never listening, so no other bind (port-0 binds included) can take
    it, while the child, whose listener sets SO_REUSEADDR as prometheus_client's and
    gRPC's do, binds it and listens (Linux refuses such a bind only next to a LISTENING
    socket). Leave the block once the child listens. `port`: hold that one (a server about
    to restart on the port it had), else any free port."""
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind((host, port))
        yield s.getsockname()[1]


def wait_for_line(path: Path, pattern: str, proc: subprocess.Popen | None = None, timeout: float = 120) -> re.Match:
    """The first match of `pattern` in the log file `path`, waiting for it (a start line
    such as "listening on 127.0.0.1:PORT"); fails when `proc` exits first or at `timeout`."""
    rx = re.compile(pattern)
    deadline = time.monotonic() + timeout
    while True:
        exited = proc is not None and proc.poll() is not None  # before reading: its last words count
        text = path.read_text(errors="replace") if path.exists() else ""
        m = rx.search(text)
        if m:
            return m
        assert not exited, f"{path.name}: exited {proc.returncode} before {pattern!r}:\n{text[-3000:]}"
        assert time.monotonic() < deadline, f"{path.name}: no {pattern!r} in {timeout} s:\n{text[-3000:]}"
        time.sleep(0.05)


#: The start lines' ports: `rlps server` "listening on HOST:PORT[, metrics on :M]", `rlps worker` "metrics on :M".
LISTENING = r"rlps server listening on [^\s,]+:(\d+)"
METRICS_ON = r"metrics on :(\d+)"
