"""Shared fixtures: a real rlps server on loopback, started in-process."""

from __future__ import annotations

import urllib.request

import numpy as np
import pytest
from prometheus_client.parser import text_string_to_metric_families

from rlps import ParameterServerClient
from rlps.server.app import ServerConfig, ServerHandle
from rlps.server.core import Settings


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
