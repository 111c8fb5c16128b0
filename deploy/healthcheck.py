#!/usr/bin/env python3
"""Container health check of the rlps image (Docker HEALTHCHECK).

Finds the `rlps` process of the container (or the one RLPS_HEALTH_PID names) and checks it
by its role:
  server  grpc.health.v1 Check(service="") on the gRPC port must answer SERVING
          (the health service needs no token; with TLS the port must accept TCP);
  worker  GET /metrics on --metrics-port answers 200, or, without a metrics
          port, the worker process is alive;
  other   the process is alive.
The process's argv and RLPS_* environment are parsed by rlps's own flag definitions
(rlps.cli.build_parser: the same flags, defaults and environment variables as the command),
so the check follows whatever the container was started with. RLPS_HEALTH_ADDR
(host:port) overrides the server address. Exit 0 healthy, 1 unhealthy.
"""

from __future__ import annotations

import argparse
import os
import socket
import sys
import urllib.request
from pathlib import Path

TIMEOUT = float(os.environ.get("RLPS_HEALTH_TIMEOUT", "4"))


def _rlps_argv(proc: Path) -> tuple[str, list[str], dict[str, str]] | None:
    try:
        argv = (proc / "cmdline").read_bytes().decode(errors="replace").split("\0")
    except OSError:
        return None
    for i, arg in enumerate(argv[:3]):
        if os.path.basename(arg) == "rlps" or arg.endswith("rlps.cli"):
            rest = [a for a in argv[i + 1:] if a]
            role = rest[0] if rest and not rest[0].startswith("-") else ""
            try:
                raw = (proc / "environ").read_bytes().decode(errors="replace").split("\0")
                env = dict(kv.split("=", 1) for kv in raw if "=" in kv)
            except OSError:
                env = {}
            return role, rest[1:], env
    return None


def find_rlps() -> tuple[str, list[str], dict[str, str]] | None:
    pid = os.environ.get("RLPS_HEALTH_PID")
    if pid:
        return _rlps_argv(Path("/proc") / pid)
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit() and int(proc.name) != os.getpid():
            found = _rlps_argv(proc)
            if found is not None:
                return found
    return None


def parsed(role: str, args: list[str], env: dict[str, str]) -> argparse.Namespace:
    """The process's flags as `rlps ROLE` parsed them: its argv, and its RLPS_* variables as
    the flags' defaults (read from the environment when the parser is built)."""
    from rlps.cli import build_parser

    saved = dict(os.environ)
    os.environ.update({k: v for k, v in env.items() if k.startswith("RLPS_")})
    try:
        parser, _ = build_parser([role, *args], role)
        ns, _ = parser.parse_known_args([role, *args])
    finally:
        os.environ.clear()
        os.environ.update(saved)
    return ns


def local_host(host: str | None) -> str:
    return "127.0.0.1" if host in (None, "", "0.0.0.0", "::", "[::]") else host


def check_server(ns: argparse.Namespace) -> bool:
    addr = os.environ.get("RLPS_HEALTH_ADDR") or f"{local_host(ns.host)}:{ns.port}"
    if ns.tls_cert:
        host, port = addr.rsplit(":", 1)
        with socket.create_connection((host, int(port)), timeout=TIMEOUT):
            return True
    import grpc
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    with grpc.insecure_channel(addr) as ch:
        reply = health_pb2_grpc.HealthStub(ch).Check(health_pb2.HealthCheckRequest(service=""),
                                                     timeout=TIMEOUT)
    return reply.status == health_pb2.HealthCheckResponse.SERVING


def check_metrics(port: int) -> bool:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=TIMEOUT) as r:
        return r.status == 200


def main() -> int:
    found = find_rlps()
    if found is None:
        print("no rlps process", file=sys.stderr)
        return 1
    role, args, env = found
    try:
        if role == "server":
            ok = check_server(parsed(role, args, env))
        elif role == "worker":
            port = parsed(role, args, env).metrics_port
            ok = check_metrics(port) if port and port > 0 else True
        else:
            ok = True
    except (Exception, SystemExit) as e:  # noqa: BLE001 - any failure (flags that do not parse too) is "unhealthy"
        print(f"{role or 'rlps'} unhealthy: {e}", file=sys.stderr)
        return 1
    print(f"{role or 'rlps'} {'healthy' if ok else 'unhealthy'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
