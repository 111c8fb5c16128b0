"""`rlps health` and `rlps status`: probes for containers and people.

`rlps health` is the Docker HEALTHCHECK: a grpc.health.v1 Check with a short
deadline, exit 0 when the server answers SERVING.
"""

from __future__ import annotations

import argparse
import json
import sys

import grpc
from google.protobuf.json_format import MessageToDict
from grpc_health.v1 import health_pb2, health_pb2_grpc

from rlps.cli.flags import env_default


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--addr", default=env_default("health_addr", "localhost:50051"), help="server HOST:PORT")
    p.add_argument("--service", default="", help="service name to check ('' = the whole server)")
    p.add_argument("--timeout", type=float, default=3.0, help="deadline in seconds")


def run(args: argparse.Namespace) -> int:
    with grpc.insecure_channel(args.addr) as ch:
        try:
            resp = health_pb2_grpc.HealthStub(ch).Check(
                health_pb2.HealthCheckRequest(service=args.service), timeout=args.timeout)
        except grpc.RpcError as e:
            print(f"unhealthy: {e.code().name}: {e.details()}", file=sys.stderr)
            return 1
    status = health_pb2.HealthCheckResponse.ServingStatus.Name(resp.status)
    print(status)
    return 0 if resp.status == health_pb2.HealthCheckResponse.SERVING else 1


def add_status_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--server", default=env_default("server", "localhost:50051"), help="server HOST:PORT")
    p.add_argument("--token", default=env_default("token", None), help="bearer token")


def run_status(args: argparse.Namespace) -> int:
    from rlps.client import ParameterServerClient

    with ParameterServerClient(args.server, token=args.token, retries=2) as c:
        print(json.dumps(MessageToDict(c.status(), preserving_proto_field_name=True), indent=2))
    return 0
