"""`rlps health`: the Docker HEALTHCHECK probe.

A grpc.health.v1 Check with a short deadline, exit 0 when the server answers
SERVING (1 otherwise, with the reason on stderr).
"""

from __future__ import annotations

import argparse
import sys

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc

from rlps.cli.flags import HEALTH


def add_arguments(p: argparse.ArgumentParser) -> None:
    HEALTH.add(p)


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
