"""What a round's control messages cost on one host, by transport, side by side in one run.

A same-host round moves its tensors through shared memory; what is left per worker and
round is one small message up (the push's header and handle) and one down (the release).
This measures that skeleton alone: k client processes, each looping "send 64 bytes, wait
for the answer", and a server in its own process whose barrier answers all k once the k-th
message is in (the last arrival resolves the waiters' futures, as in rlps). No rlps code
runs in the loop; rlps's gRPC options (rlps/channel.py) are used. Transports:

* grpc-tcp: a grpc.aio server, one bidirectional stream per client, sync clients with a
  request queue, as rlps's Session (proto/rlps/session.py) over loopback TCP;
* grpc-uds: the same over a Unix domain socket (`unix:` address);
* raw-uds: asyncio Unix-socket streams with 4-byte length frames on the server, a blocking
  socket in the client's own thread (no gRPC thread hand-offs).

Prints the median and p90 of ms per round (release to release, slowest client) for each
transport and k, and the ratios to grpc-tcp. It bounds what a same-host control channel
outside gRPC could save per round; it does not measure rlps.

    .venv/bin/python bench/bench_control.py [--k 2 4 8] [--rounds 2000] [--repeats 3]
"""

from __future__ import annotations

import argparse
import asyncio
import multiprocessing as mp
import os
import queue
import socket
import statistics
import struct
import sys
import tempfile
import time
from pathlib import Path

import grpc
import numpy as np

from rlps import channel

sys.path.insert(0, str(Path(__file__).resolve().parent))
from procstat import cpu_seconds  # noqa: E402

METHOD = "/bench.Control/Session"
PAYLOAD = b"x" * 64
_END = object()


class Barrier:
    """k arrivals per round; the last one resolves every waiter's future."""

    def __init__(self, k: int):
        self.k, self.waiters = k, []

    def arrive(self) -> asyncio.Future:
        fut = asyncio.get_running_loop().create_future()
        self.waiters.append(fut)
        if len(self.waiters) == self.k:
            for f in self.waiters:
                f.set_result(None)
            self.waiters = []
        return fut


async def _serve(transport: str, k: int, address: str, ready) -> None:
    barrier = Barrier(k)
    if transport == "raw-uds":
        async def client(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            try:
                while True:
                    n, = struct.unpack("<I", await reader.readexactly(4))
                    await reader.readexactly(n)
                    await barrier.arrive()
                    writer.write(struct.pack("<I", len(PAYLOAD)) + PAYLOAD)
            except asyncio.IncompleteReadError:
                writer.close()

        server = await asyncio.start_unix_server(client, path=address)
        ready.put(address)
        async with server:
            await server.serve_forever()
    else:
        async def session(requests, context):
            async for _ in requests:
                await barrier.arrive()
                await context.write(PAYLOAD)

        server = grpc.aio.server(options=channel.SERVER_OPTIONS)
        server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(
            "bench.Control", {"Session": grpc.stream_stream_rpc_method_handler(session)}),))
        port = server.add_insecure_port(address)
        await server.start()
        ready.put(address.replace(":0", f":{port}") if transport == "grpc-tcp" else address)
        await server.wait_for_termination()


def serve(transport: str, k: int, address: str, ready) -> None:
    asyncio.run(_serve(transport, k, address, ready))


def client(transport: str, address: str, rounds: int, start, out) -> None:
    """Loop send -> wait for the answer; put the wall time of each round."""
    if transport == "raw-uds":
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        sock.connect(address)
        frame = struct.pack("<I", len(PAYLOAD)) + PAYLOAD

        def once() -> None:
            sock.sendall(frame)
            n, = struct.unpack("<I", _read(sock, 4))
            _read(sock, n)
    else:
        ch = grpc.insecure_channel(address, options=channel.CLIENT_OPTIONS)
        q: queue.SimpleQueue = queue.SimpleQueue()
        call = ch.stream_stream(METHOD)(iter(q.get, _END))

        def once() -> None:
            q.put(PAYLOAD)
            next(call)
    once()  # connect and warm up (the barrier needs every client)
    start.wait()
    stamps = np.empty(rounds + 1)
    stamps[0] = time.perf_counter()
    for i in range(rounds):
        once()
        stamps[i + 1] = time.perf_counter()
    out.put(np.diff(stamps).tolist())
    if transport != "raw-uds":
        q.put(_END)
        call.cancel()


def _read(sock: socket.socket, n: int) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        chunk = sock.recv(n - len(buf))
        if not chunk:
            raise ConnectionError("server closed")
        buf += chunk
    return bytes(buf)


def measure(transport: str, k: int, rounds: int, tmp: str) -> tuple[list[float], float]:
    """ms per round of the slowest client, per round (the last 90 % of the rounds), and the
    server's CPU ms per round over all of them."""
    ctx = mp.get_context("spawn")
    ready, out, start = ctx.Queue(), ctx.Queue(), ctx.Event()
    address = {"grpc-tcp": "127.0.0.1:0", "grpc-uds": f"unix:{tmp}/g{k}.sock", "raw-uds": f"{tmp}/r{k}.sock"}[transport]
    for p in Path(tmp).glob("*.sock"):
        p.unlink()
    srv = ctx.Process(target=serve, args=(transport, k, address, ready), daemon=True)
    srv.start()
    try:
        addr = ready.get(timeout=60)
        procs = [ctx.Process(target=client, args=(transport, addr, rounds, start, out), daemon=True) for _ in range(k)]
        for p in procs:
            p.start()
        cpu0 = cpu_seconds(srv.pid)
        start.set()  # each client's warm-up round already waited for all k at the barrier
        per = np.array([out.get(timeout=600) for _ in procs])
        server_ms = (cpu_seconds(srv.pid) - cpu0) * 1e3 / rounds
        for p in procs:
            p.join(30)
    finally:
        srv.terminate()
        srv.join(10)
    slowest = per.max(axis=0) * 1e3
    return slowest[rounds // 10:].tolist(), server_ms


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--k", type=int, nargs="+", default=[2, 4, 8])
    ap.add_argument("--rounds", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=3, help="interleaved repeats of every transport")
    args = ap.parse_args()
    transports = ("grpc-tcp", "grpc-uds", "raw-uds")
    print(f"grpcio {grpc.__version__}, {os.cpu_count()} cores, {args.rounds} rounds x {args.repeats} repeats, "
          f"64-byte messages; ms per round (slowest client), median / p90")
    print(f"{'k':>3} " + " ".join(f"{t:>16}" for t in transports) + "   uds/tcp  raw/tcp")  # then the server's CPU per round, same order
    with tempfile.TemporaryDirectory() as tmp:
        for k in args.k:
            got: dict[str, list[float]] = {t: [] for t in transports}
            cpu: dict[str, list[float]] = {t: [] for t in transports}
            for _ in range(args.repeats):
                for t in transports:
                    ms, server_ms = measure(t, k, args.rounds, tmp)
                    got[t] += ms
                    cpu[t].append(server_ms)
            med = {t: statistics.median(v) for t, v in got.items()}
            p90 = {t: float(np.percentile(v, 90)) for t, v in got.items()}
            print(f"{k:>3} " + " ".join(f"{med[t]:>7.3f} / {p90[t]:>6.3f}" for t in transports)
                  + f"   {med['grpc-uds'] / med['grpc-tcp']:>7.2f}  {med['raw-uds'] / med['grpc-tcp']:>7.2f}"
                  + "   server CPU ms/round " + " / ".join(f"{statistics.median(cpu[t]):.3f}" for t in transports),
                  flush=True)

if __name__ == "__main__":
    main()
