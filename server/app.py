"""Assembles a running parameter server: core, servicer, health, reflection,
TLS, metrics endpoint, checkpoints and the round log.

`ServerHandle` runs the asyncio gRPC server in a background thread so that a
test or `rlps train` can start a real server on loopback in-process and stop it
cleanly; `rlps server` runs the same thing in the foreground.
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import threading
from pathlib import Path
from typing import Any

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection
from prometheus_client import start_http_server

from rlps.channel import SERVER_OPTIONS
from rlps.server import checkpoint
from rlps.server.core import ParameterServerCore, RoundRecord
from rlps.server.interceptor import ServerInterceptor
from rlps.server.metrics import CallMetrics, ServerMetrics
from rlps.server.model import warm_up
from rlps.server.servicer import ParameterServerServicer, add_to_server
from rlps.server.settings import ServerConfig, Settings  # noqa: F401  (Settings: re-exported)
from rlps.server.socket_sessions import SocketSessions
from rlps.v1 import parameter_server_pb2 as pb

log = logging.getLogger("rlps.server")
SERVICE_NAME = pb.DESCRIPTOR.services_by_name["ParameterServer"].full_name



class RoundLog:
    """Appends one JSON line per closed round (docs/round-log.md)."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "a", buffering=1)

    def __call__(self, record: RoundRecord) -> None:
        self._f.write(json.dumps(record.to_dict()) + "\n")

    def close(self) -> None:
        self._f.close()


def _credentials(cfg: ServerConfig) -> grpc.ServerCredentials | None:
    if not cfg.tls_cert:
        return None
    key = Path(cfg.tls_key).read_bytes()
    cert = Path(cfg.tls_cert).read_bytes()
    ca = Path(cfg.tls_client_ca).read_bytes() if cfg.tls_client_ca else None
    return grpc.ssl_server_credentials([(key, cert)], root_certificates=ca, require_client_auth=ca is not None)


class ParameterServer:
    """One server instance on the current event loop."""

    def __init__(self, cfg: ServerConfig):
        self.cfg = cfg
        self.metrics = ServerMetrics()
        self.core = ParameterServerCore(cfg.settings, self.metrics)
        self.checkpointer: checkpoint.Checkpointer | None = None
        if cfg.checkpoint_dir:
            self.checkpointer = checkpoint.Checkpointer(cfg.checkpoint_dir, cfg.checkpoint_interval)
            self.core.after_step = self.checkpointer
            found = checkpoint.latest(cfg.checkpoint_dir) if cfg.resume else None
            if found:
                checkpoint.restore(self.core, found)
                log.info("resumed from %s at version %d", found, self.core.version)
        self.round_log = RoundLog(cfg.round_log) if cfg.round_log else None
        if self.round_log:
            self.core.listeners.append(self.round_log)
        self.tensorboard = None
        if cfg.tensorboard:  # imported only when asked for (torch.utils.tensorboard: ~0.13 s on top of torch)
            from rlps.server.tensorboard import TensorBoardLog

            self.tensorboard = TensorBoardLog(cfg.tensorboard)
            self.core.listeners.append(self.tensorboard)
        self.server: grpc.aio.Server | None = None
        self.port = cfg.port
        self.metrics_port: int | None = None
        self._metrics_http: Any = None
        self.socket_sessions: SocketSessions | None = None

    async def start(self) -> None:
        # torch imports its compiler stack when the first optimizer is built (seconds): do it
        # now, not inside the first INITIAL push on the event loop with workers waiting.
        await asyncio.to_thread(warm_up, self.cfg.settings.optimizer)
        calls = CallMetrics(self.metrics)
        server = grpc.aio.server(options=SERVER_OPTIONS, interceptors=[ServerInterceptor(calls, self.cfg.token)])
        servicer = ParameterServerServicer(self.core, calls)
        add_to_server(servicer, server)
        self.health = health.aio.HealthServicer()
        health_pb2_grpc.add_HealthServicer_to_server(self.health, server)
        reflection.enable_server_reflection(
            (SERVICE_NAME, health.SERVICE_NAME, reflection.SERVICE_NAME), server)
        address = f"{self.cfg.host}:{self.cfg.port}"
        creds = _credentials(self.cfg)
        try:  # grpcio raises RuntimeError where older ones returned 0
            self.port = server.add_secure_port(address, creds) if creds else server.add_insecure_port(address)
        except RuntimeError:
            self.port = 0
        if self.port == 0:
            raise OSError(f"could not bind {address}")
        # Before the first Join can arrive. The TCP port only without TLS: its frames are plaintext.
        local = self.core.shm and self.cfg.local_session
        tcp = self.cfg.tcp_session and creds is None
        if local or tcp:
            sessions = self.socket_sessions = SocketSessions(servicer, calls, self.cfg.token,
                                                             handshake_timeout=self.cfg.settings.header_timeout)
            if local:
                servicer.local_socket = await sessions.start_unix()
            if tcp:
                servicer.session_port = await sessions.start_tcp(self.cfg.host, self.cfg.session_port)
        await server.start()
        for name in ("", SERVICE_NAME):
            await self.health.set(name, health_pb2.HealthCheckResponse.SERVING)
        if self.cfg.metrics_port:
            port = 0 if self.cfg.metrics_port < 0 else self.cfg.metrics_port
            http, _ = start_http_server(port, addr=self.cfg.host, registry=self.metrics.registry)
            self._metrics_http, self.metrics_port = http, http.server_port
        self.server = server
        log.info("rlps server on %s (rule %s, barrier %d)", address, self.cfg.settings.aggregator,
                 self.cfg.settings.barrier_size)

    async def stop(self, grace: float = 2.0) -> None:
        if self.server is None:
            return
        await self.health.enter_graceful_shutdown()
        await self.server.stop(grace)
        if self.socket_sessions is not None:
            await self.socket_sessions.stop()
        await self.core.drain()
        if self.checkpointer and self.core.model.initialized:
            await asyncio.to_thread(self.checkpointer.save_now, self.core)
        self.core.close()
        if self.round_log:
            self.round_log.close()
        if self.tensorboard:
            self.tensorboard.close()
        if self._metrics_http is not None:
            self._metrics_http.shutdown()
        self.server = None


class ServerHandle:
    """A ParameterServer on its own event loop in a daemon thread."""

    def __init__(self, cfg: ServerConfig):
        self.cfg = cfg
        self.loop = asyncio.new_event_loop()
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self.server: ParameterServer | None = None
        self._thread = threading.Thread(target=self._run, name="rlps-server", daemon=True)

    def _run(self) -> None:
        asyncio.set_event_loop(self.loop)
        try:
            self.server = ParameterServer(self.cfg)
            self.loop.run_until_complete(self.server.start())
        except BaseException as e:  # surfaced by start()
            self._error = e
            self._ready.set()
            return
        self._ready.set()
        self.loop.run_forever()

    def start(self) -> "ServerHandle":
        self._thread.start()
        self._ready.wait(60)
        if self._error:
            raise self._error
        return self

    @property
    def running(self) -> ParameterServer:
        assert self.server is not None, "start() first"
        return self.server

    @property
    def core(self) -> ParameterServerCore:
        return self.running.core

    @property
    def address(self) -> str:
        host = "localhost" if self.cfg.host in ("0.0.0.0", "::", "") else self.cfg.host
        return f"{host}:{self.running.port}"

    def call(self, fn, *args):
        """Run fn(*args) on the server's loop (thread-safe access to the core)."""
        async def run():
            return fn(*args)
        return asyncio.run_coroutine_threadsafe(run(), self.loop).result(30)

    def stop(self) -> None:
        if self.server is not None and self._thread.is_alive():
            asyncio.run_coroutine_threadsafe(self.server.stop(), self.loop).result(60)
            self.loop.call_soon_threadsafe(self.loop.stop)
            self._thread.join(30)

    def __enter__(self) -> "ServerHandle":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


async def serve_forever(cfg: ServerConfig) -> None:
    """`rlps server`: run until SIGTERM/SIGINT, then stop gracefully (final checkpoint)."""
    import signal

    server = ParameterServer(cfg)
    await server.start()
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    # rlps.server.LISTENING parses this line: keep the two together
    print(f"rlps server listening on {cfg.host}:{server.port}"
          + (f", metrics on :{server.metrics_port}" if server.metrics_port else ""), flush=True)
    await stop.wait()
    await server.stop()
