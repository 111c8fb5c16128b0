#!/usr/bin/env python3
"""Container health check of the rlps image (Docker HEALTHCHECK).

Finds the `rlps` process of the container and checks it by its role:
  server  grpc.health.v1 Check(service="") on the gRPC port must answer SERVING
          (the health service needs no token; with TLS the port must accept TCP);
  worker  GET /metrics on --metrics-port answers 200, or, without a metrics
          port, the worker process is alive;
  other   the process is alive.
The port and flags are read from that process's own argv and RLPS_* environment,
so the check follows whatever the container was started with. RLPS_HEALTH_ADDR
(host:port) overrides the server address. Exit 0 healthy, 1 unhealthy.
"""

from __future__ import annotations

import os
import socket
import sys
import urllib.request
from pathlib import Path

TIMEOUT = float(os.environ.get("RLPS_HEALTH_TIMEOUT", "4"))


def find_rlps() -> tuple[str, list[str], dict[str, str]] | None:
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit() or int(proc.name) == os.getpid():
            continue
        try:
            argv = (proc / "cmdline").read_bytes().decode(errors="replace").split("\0")
        except OSError:
            continue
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


def flag(args: list[str], env: dict[str, str], name: str, default: str | None = None) -> str | None:
    opt = "--" + name
    for i, a in enumerate(args):
        if a == opt and i + 1 < len(args):
            return args[i + 1]
        if a.startswith(opt + "="):
            return a.split("=", 1)[1]
    return env.get("RLPS_" + name.upper().replace("-", "_"), default)


def local_host(host: str | None) -> str:
    return "127.0.0.1" if host in (None, "", "0.0.0.0", "::", "[::]") else host


def check_server(args: list[str], env: dict[str, str]) -> bool:
    addr = os.environ.get("RLPS_HEALTH_ADDR") or (
        f"{local_host(flag(args, env, 'host'))}:{flag(args, env, 'port', '50051')}")
    if flag(args, env, "tls-cert"):
        host, port = addr.rsplit(":", 1)
        with socket.create_connection((host, int(port)), timeout=TIMEOUT):
            return True
    import grpc
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    with grpc.insecure_channel(addr) as ch:
        reply = health_pb2_grpc.HealthStub(ch).Check(health_pb2.HealthCheckRequest(service=""),
                                                     timeout=TIMEOUT)
    return reply.status == health_pb2.HealthCheckResponse.SERVING


def check_metrics(port: str) -> bool:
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
            ok = check_server(args, env)
        elif role == "worker":
            port = flag(args, env, "metrics-port")
            ok = check_metrics(port) if port and port != "0" else True
        else:
            ok = True
    except Exception as e:  # noqa: BLE001 - any failure is "unhealthy"
        print(f"{role or 'rlps'} unhealthy: {e}", file=sys.stderr)
        return 1
    print(f"{role or 'rlps'} {'healthy' if ok else 'unhealthy'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
