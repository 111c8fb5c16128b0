"""Stateful fuzzing of a real rlps server over gRPC (issue 9, part 1).

`Harness` drives one running server (in-process `ServerHandle`, or `rlps server` as a
subprocess) with 5 workers: valid traffic through `rlps.ParameterServerClient`, malformed
traffic through raw stubs and identity-serialized channels. After every step `settle()`
checks the invariants:

* every call ended within its deadline with a status code the .proto documents for its
  method (`DOCUMENTED`), and with the code the test expected for what it sent;
* grpc.health.v1 says SERVING;
* the version advances only when a round closes (one round-log line per version,
  GetStatus.rounds_completed == version, rlps_rounds_total == version);
* the released weights equal a shadow model computed here from the accepted pushes (the
  rule's formula, SGD), see `Shadow`;
* no accepted push is counted twice or lost: each round's log lists exactly the pushes that
  were acknowledged for it, every (worker, version) is acknowledged as new at most once,
  GetStatus's per-worker push counts, rlps_grpc_requests_total{PushGradient,OK} and
  rlps_rejected_requests_total{reason} agree with what the clients saw.

`tests/test_fuzz.py` wraps the same actions in a hypothesis RuleBasedStateMachine; run as a
script this file is the long run:

    .venv/bin/python tests/harness/fuzz.py --calls 10000 --out bench/results/fuzz.json
"""

from __future__ import annotations

import argparse
import json
import os
import random
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
import zlib
from collections import Counter
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import grpc
import numpy as np
from grpc_health.v1 import health_pb2, health_pb2_grpc
from prometheus_client.parser import text_string_to_metric_families

from rlps import ParameterServerClient
from rlps.client import RlpsClientError
from rlps.v1 import parameter_server_pb2 as pb
from rlps.v1 import parameter_server_pb2_grpc as pb_grpc
from rlps.wire import CHUNK_LIMIT, Spec, specs_of, split
from rlps.server import listening_port

C = grpc.StatusCode
SERVICE = "/rlps.v1.ParameterServer/"

# ------------------------------------------------------------------ the contract
#: Status codes the .proto documents, per method. From the comment block "Errors are gRPC
#: status codes" of proto/rlps/v1/parameter_server.proto: INVALID_ARGUMENT (malformed push
#: or pull, data before header), FAILED_PRECONDITION (stale/future version, Join with another
#: layout), NOT_FOUND (unknown worker on a push or a pull), DEADLINE_EXCEEDED (push header or
#: chunk late; a pull waits "within the call's deadline"), CANCELLED (stream cut mid-push),
#: RESOURCE_EXHAUSTED (a message over the receive limit), UNAUTHENTICATED (token). Every call
#: can also end with the caller's own deadline (DEADLINE_EXCEEDED) and be over the receive
#: limit; UNKNOWN and INTERNAL are documented nowhere.
_ANY_CALL = {C.OK, C.UNAUTHENTICATED, C.RESOURCE_EXHAUSTED, C.DEADLINE_EXCEEDED, C.INVALID_ARGUMENT}
DOCUMENTED: dict[str, set[C]] = {
    "Join": _ANY_CALL | {C.FAILED_PRECONDITION},
    "Leave": _ANY_CALL | {C.NOT_FOUND},
    "GetStatus": set(_ANY_CALL),
    "PushGradient": _ANY_CALL | {C.FAILED_PRECONDITION, C.NOT_FOUND, C.CANCELLED},
    "PullWeights": _ANY_CALL | {C.NOT_FOUND, C.CANCELLED},
    "Session": _ANY_CALL | {C.FAILED_PRECONDITION, C.NOT_FOUND, C.CANCELLED},
}
#: Slack over a call's deadline before "did not end within its deadline" is a violation: the
#: deadline is enforced by the client's gRPC core, the slack covers thread scheduling on a
#: machine shared with other jobs.
DEADLINE_SLACK = 2.0

TOKEN = "fuzz-token"
AUTH = (("authorization", f"Bearer {TOKEN}"),)
NAMES = ("w0", "w1", "w2", "w3")  # the valid workers; "z0" is the wire fuzzer's
WIRE_NAME = "z0"
#: The model: two float32 parameters and a float64 statistic (summed, unweighted).
LAYOUT = {"w": ((3, 4), np.float32), "b": ((4,), np.float32), "obs": ((2,), np.float64)}
STATS = ("obs",)
LR = 0.25  # a power of two: lr * g is exact, so the sum rule's shadow is exact

#: Malformed pushes of the raw stub: name -> (expected code, expected rlps-reason).
PUSH_MUTATIONS: dict[str, tuple[C, str | None]] = {
    "wrong_shape": (C.INVALID_ARGUMENT, "wrong_shape"),
    "wrong_dtype": (C.INVALID_ARGUMENT, "wrong_dtype"),
    "wrong_role": (C.INVALID_ARGUMENT, "wrong_role"),
    "bad_dtype_enum": (C.INVALID_ARGUMENT, "invalid_spec"),
    "negative_dim": (C.INVALID_ARGUMENT, "invalid_spec"),
    "missing_tensor": (C.INVALID_ARGUMENT, "missing_tensor"),
    "extra_tensor": (C.INVALID_ARGUMENT, "unknown_tensor"),
    "duplicate_tensor": (C.INVALID_ARGUMENT, "duplicate_tensor"),
    "nan_value": (C.INVALID_ARGUMENT, "non_finite"),
    "inf_value": (C.INVALID_ARGUMENT, "non_finite"),
    "nan_reward": (C.INVALID_ARGUMENT, "non_finite"),
    "inf_loss": (C.INVALID_ARGUMENT, "non_finite"),
    "bad_metrics": (C.INVALID_ARGUMENT, "invalid_metrics"),
    "wrong_kind": (C.INVALID_ARGUMENT, "wrong_kind"),
    "initial_again": (C.OK, None),
    "unknown_worker": (C.NOT_FOUND, "unknown_worker"),
    "stale_version": (C.FAILED_PRECONDITION, "stale_version"),
    "future_version": (C.FAILED_PRECONDITION, "future_version"),
    "over_long": (C.INVALID_ARGUMENT, "wrong_length"),
    "short_undeclared": (C.INVALID_ARGUMENT, "wrong_length"),
    "short_declared": (C.CANCELLED, "stream_cut"),
    "declared_mismatch": (C.INVALID_ARGUMENT, "wrong_length"),
    "data_before_header": (C.INVALID_ARGUMENT, "no_header"),
    "empty_stream": (C.INVALID_ARGUMENT, "no_header"),
    "two_headers": (C.INVALID_ARGUMENT, "invalid"),
    "chunk_over_limit": (C.INVALID_ARGUMENT, "chunk_too_large"),
    "message_over_transport_limit": (C.RESOURCE_EXHAUSTED, None),
    "wrong_token": (C.UNAUTHENTICATED, "unauthenticated"),
    "missing_token": (C.UNAUTHENTICATED, "unauthenticated"),
    "cut_by_client": (C.CANCELLED, None),
    "stall_mid_stream": (C.DEADLINE_EXCEEDED, "header_timeout"),
}
#: Mutations whose check comes after the version check in the server: if the round closed
#: while the call was in flight they are refused as stale instead.
_AFTER_VERSION = {"nan_value", "inf_value", "over_long", "short_undeclared", "short_declared",
                  "declared_mismatch", "two_headers", "chunk_over_limit", "stall_mid_stream",
                  "message_over_transport_limit", "cut_by_client"}
#: Bugs reported (tests/test_fuzz.py has each as a strict xfail): counted apart, not as violations.
KNOWN_BUGS = {"unknown_update_kind": "Enum UpdateKind has no name defined for value"}
WIRE_KINDS = ("push", "pull", "join", "status", "session")


def dyadic(rng: np.random.Generator, shape, dtype) -> np.ndarray:
    """Multiples of 1/8 in [-2, 2]: sums and lr * g are exact in float32."""
    return (rng.integers(-16, 17, size=shape) / 8.0).astype(dtype)


def grads_for(seed: int, worker: str, version: int) -> dict[str, np.ndarray]:
    """The update a worker pushes for a version (the same on every retry)."""
    rng = np.random.default_rng([seed, zlib.crc32(worker.encode()), version])
    return {n: dyadic(rng, s, d) for n, (s, d) in LAYOUT.items()}


def loss_for(seed: int, worker: str, version: int) -> float:
    rng = random.Random(f"{seed}/{worker}/{version}/loss")
    return rng.choice([0.0, 0.5, 1.0, 1.5, 2.0, 3.0, -1.0, -0.25])


def initial_weights(seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng([seed, 1])
    return {n: dyadic(rng, s, d) for n, (s, d) in LAYOUT.items()}


def payload(tensors: dict[str, np.ndarray]) -> bytes:
    return b"".join(np.ascontiguousarray(tensors[n]).tobytes() for n in LAYOUT)


def layout_specs(init) -> list[pb.TensorSpec]:
    return [s.to_proto() for s in specs_of(init, STATS)]


# ------------------------------------------------------------------ shadow model
@dataclass
class Accepted:
    worker_id: str
    version: int
    loss: float
    tensors: dict[str, np.ndarray]
    source: str


class Shadow:
    """The weights the server must hold, computed from the accepted pushes.

    Parameters are kept in float32 and every round is computed in the server's float
    order: the sum of the pushes in worker-index order (float32 for `sum`, which the
    server's default --sum-dtype auto adds in float32; float64 for the scored rules), times
    the rule's weights, cast once to float32 (the merge buffer), then SGD's p + (-lr) * u in
    float32. -lr is a power of two, so that product is exact and whether torch fuses the
    multiply-add does not matter. A round whose update is not finite in its dtype releases
    the weights unchanged (the server's "step_failed" path). Statistics are float64 sums, exact.

    For the `sum` rule (weight 1, float32 additions in order) this is bit-for-bit the
    server's arithmetic, so `bound` stays 0 and weights are compared exactly. For
    `l-weighted` the server folds S1 = sum (a_i - a_1) g_i and merges alpha*S1 + c0*S0
    instead of sum w_i g_i: the float64 results differ by ~1e-16 relative, which can flip
    the float32 rounding of u by one unit in the last place (ulp) and hence the rounding of
    p + (-lr) u by one ulp of p. `bound` adds 2 * (ulp(p_new) + lr * ulp(u)) per round
    (a factor 2 of margin), elementwise; differences propagate unchanged through the later
    additions, so the bound accumulates.
    """

    def __init__(self, init: dict[str, np.ndarray], rule: str, h: float):
        self.rule, self.h = rule, h
        self.values = {n: np.array(v, copy=True) for n, v in init.items()}
        self.bound = {n: np.zeros(v.shape, np.float64) for n, v in init.items() if n not in STATS}
        self.version = 0
        self.skipped = 0

    def weights(self, losses: list[float]) -> np.ndarray:
        k = len(losses)
        if self.rule == "sum":
            return np.ones(k)
        if self.rule == "l-weighted":
            a = np.abs(np.asarray(losses, np.float64))
            total = float(np.sum(a))
            share = a / total if total and np.isfinite(1.0 / total) else np.full(k, 1.0 / k)
            return share + 1.0 / self.h
        raise ValueError(self.rule)

    def apply(self, pushes: list[Accepted]) -> None:
        """One closed round, pushes in worker-index order."""
        w = self.weights([p.loss for p in pushes])
        new, bounds, finite = {}, {}, True
        with np.errstate(over="ignore", invalid="ignore"):
            for name, (shape, dtype) in LAYOUT.items():
                narrow = self.rule == "sum" and name not in STATS  # --sum-dtype auto: float32 sums
                s = np.zeros(shape, np.float32 if narrow else np.float64)
                for i, (p, wi) in enumerate(zip(pushes, w)):
                    g = p.tensors[name].astype(s.dtype)
                    term = g if name in STATS or narrow else wi * g
                    s = term.copy() if i == 0 else s + term
                if name in STATS:
                    finite &= bool(np.isfinite(s).all())
                    new[name] = self.values[name] + s
                    continue
                u = s.astype(np.float32)
                finite &= bool(np.isfinite(u).all())
                p_new = (self.values[name] + np.float32(-LR) * u).astype(np.float32)
                new[name] = p_new
                if self.rule != "sum":
                    bounds[name] = self.bound[name] + 2 * (np.spacing(np.abs(p_new)).astype(np.float64)
                                                           + LR * np.spacing(np.abs(u)).astype(np.float64))
        self.version += 1
        if not finite:
            self.skipped += 1
            return
        self.values = new
        self.bound.update(bounds)

    def mismatch(self, got: dict[str, np.ndarray]) -> str | None:
        """None when `got` equals the shadow (exactly, or within the bound)."""
        for name, want in self.values.items():
            g = np.asarray(got[name])
            if g.shape != want.shape or g.dtype != want.dtype:
                return f"{name}: {g.dtype}{g.shape}, want {want.dtype}{want.shape}"
            same = (g == want) | (np.isnan(g) & np.isnan(want))
            if name in self.bound:
                with np.errstate(invalid="ignore", over="ignore"):
                    same |= np.abs(g.astype(np.float64) - want.astype(np.float64)) <= self.bound[name]
            if not same.all():
                i = np.flatnonzero(~same.reshape(-1))[0]
                return (f"{name}[{i}] = {g.reshape(-1)[i]!r}, shadow {want.reshape(-1)[i]!r} "
                        f"(bound {self.bound[name].reshape(-1)[i] if name in self.bound else 0.0})")
        return None


# ------------------------------------------------------------------ servers
def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class ServerOpts:
    rule: str = "sum"
    workers: int = 3
    barrier_timeout: float = 1.0
    header_timeout: float = 1.0

    def flags(self) -> list[str]:
        return ["--workers", str(self.workers), "--min-workers", "1", "--aggregator", self.rule,
                "--optimizer", "sgd", "--lr", str(LR), "--barrier-timeout", str(self.barrier_timeout),
                "--header-timeout", str(self.header_timeout)]


class InProcessServer:
    """A ServerHandle on loopback (like tests/conftest.py), with a token and a round log."""

    def __init__(self, opts: ServerOpts, folder: str):
        from rlps.server.app import ServerConfig, ServerHandle
        from rlps.server.core import Settings

        self.round_log = os.path.join(folder, "rounds.jsonl")
        settings = Settings(barrier_size=opts.workers, min_workers=1, barrier_timeout=opts.barrier_timeout,
                            aggregator=opts.rule, optimizer="sgd", lr=LR, header_timeout=opts.header_timeout)
        cfg = ServerConfig(settings, host="127.0.0.1", port=0, metrics_port=-1, round_log=self.round_log,
                           token=TOKEN)
        self.handle = ServerHandle(cfg).start()
        self.address = self.handle.address
        self.metrics_url = f"http://127.0.0.1:{self.handle.server.metrics_port}/metrics"
        self.pid = None

    def rss(self) -> int | None:
        return None

    def stop(self) -> None:
        self.handle.stop()


class SubprocessServer:
    """`rlps server --port 0` as a child process; its RSS is read from /proc."""

    def __init__(self, opts: ServerOpts, folder: str):
        self.round_log = os.path.join(folder, "rounds.jsonl")
        mport = free_port()
        cmd = [sys.executable, "-m", "rlps.cli", "server", "--host", "127.0.0.1", "--port", "0",
               "--metrics-port", str(mport), "--token", TOKEN, "--round-log", self.round_log,
               "--no-tensorboard", *opts.flags()]
        self.log = open(os.path.join(folder, "server.log"), "w+")
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=self.log, text=True)
        self.pid = self.proc.pid
        port = listening_port(self._first_line(90))
        self.address = f"127.0.0.1:{port}"
        self.metrics_url = f"http://127.0.0.1:{mport}/metrics"

    def _first_line(self, timeout: float) -> str:
        box: list[str] = []
        t = threading.Thread(target=lambda: box.append(self.proc.stdout.readline()), daemon=True)
        t.start()
        t.join(timeout)
        if not box or listening_port(box[0]) is None:
            self.stop()
            self.log.seek(0)
            raise RuntimeError(f"rlps server did not start: {box} {self.log.read()[-2000:]}")
        return box[0]

    def rss(self) -> int | None:
        try:
            for line in Path(f"/proc/{self.pid}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) * 1024
        except OSError:
            return None
        return None

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        if self.proc.stdout:
            self.proc.stdout.close()
        self.log.close()


# ------------------------------------------------------------------ calls
@dataclass
class Call:
    method: str
    what: str
    future: Future
    t0: float
    deadline: float
    expect: set[C] | None
    on_done: Callable[[C, object, str], None] | None = None
    push: tuple[str, int] | None = None  # (worker id, version) for pushes
    content: "Accepted | None" = None  # what the push carries, when it is a valid update
    uncertain_push: bool = False  # a push whose fate the client may not learn (deadline, cancel)
    #: code -> the rlps-reasons a refusal with that code may carry (codes not listed: any)
    reasons: dict[C, set[str]] | None = None


@dataclass
class Outcome:
    code: C
    value: object = None
    reason: str = ""
    details: str = ""


def _outcome(fn) -> Outcome:
    try:
        return Outcome(C.OK, fn())
    except RlpsClientError as e:
        return Outcome(e.code, getattr(e, "weights", None), e.reason or "", e.details)
    except grpc.FutureCancelledError:
        return Outcome(C.CANCELLED, None, "", "cancelled by the client")
    except grpc.RpcError as e:
        try:
            reason = dict(e.trailing_metadata() or ()).get("rlps-reason", "")
        except Exception:
            reason = ""
        return Outcome(e.code(), None, reason, e.details() or "")


def mutate(rng: random.Random, data: bytes) -> bytes:
    """One to three random byte-level mutations of a serialized message."""
    b = bytearray(data)
    for _ in range(rng.randint(1, 3)):
        op = rng.randrange(8)
        pos = rng.randrange(len(b) + 1) if b else 0
        if op == 0 and b:  # flip a bit
            p = min(pos, len(b) - 1)
            b[p] ^= 1 << rng.randrange(8)
        elif op == 1 and b:  # random byte
            b[min(pos, len(b) - 1)] = rng.randrange(256)
        elif op == 2:  # insert bytes
            b[pos:pos] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 8)))
        elif op == 3 and b:  # delete a run
            del b[pos:pos + rng.randint(1, 8)]
        elif op == 4:  # truncate
            del b[pos:]
        elif op == 5 and b:  # duplicate a slice (repeated fields, two oneof members)
            q = rng.randrange(len(b))
            b[pos:pos] = b[q:q + rng.randint(1, 16)]
        elif op == 6:  # a varint that never ends, or an absurd length
            b[pos:pos] = rng.choice([b"\xff" * 10, b"\x12\xff\xff\xff\xff\x0f", b"\x0a\x80\x80\x80\x80\x10",
                                     b"\x08\xff\xff\xff\xff\xff\xff\xff\xff\xff\x01"])
        else:  # interesting integers in place of a byte
            b[pos:pos] = rng.choice([b"\x00", b"\x7f", b"\x80\x01", b"\xff\xff\xff\xff\x0f"])
    return bytes(b)


class Harness:
    def __init__(self, server, opts: ServerOpts, seed: int = 0, check_every: int = 1):
        self.server, self.opts, self.seed = server, opts, seed
        self.rng = random.Random(seed)
        self.check_every = check_every
        self.pool = ThreadPoolExecutor(max_workers=48, thread_name_prefix="fuzz")
        self.channel = grpc.insecure_channel(server.address)
        self.stub = pb_grpc.ParameterServerStub(self.channel)
        self.health = health_pb2_grpc.HealthStub(self.channel)
        ident = dict(request_serializer=lambda b: b, response_deserializer=lambda b: b)
        self.raw = {
            "PushGradient": self.channel.stream_unary(SERVICE + "PushGradient", **ident),
            "PullWeights": self.channel.unary_stream(SERVICE + "PullWeights", **ident),
            "Join": self.channel.unary_unary(SERVICE + "Join", **ident),
            "GetStatus": self.channel.unary_unary(SERVICE + "GetStatus", **ident),
            "Session": self.channel.stream_stream(SERVICE + "Session", **ident),
        }
        self.init = initial_weights(seed)
        self.specs = layout_specs(self.init)
        self.nbytes = len(payload(self.init))
        self.clients: dict[str, ParameterServerClient] = {}
        self.ids: dict[str, str] = {}  # name -> worker id
        self.index: dict[str, int] = {}  # worker id -> index
        self.pending: list[Call] = []
        self.violations: list[str] = []
        self.codes: Counter = Counter()  # "method code" -> count
        self.calls = 0
        self.check_calls = 0
        self.steps = 0
        # Accounting of pushes and refusals.
        self.accepted: dict[tuple[str, int], Accepted] = {}
        self.absorbed: set[tuple[str, int]] = set()  # in a round log before the client heard its ack
        self.dup_acks: list[tuple[str, int]] = []
        self.rejects: Counter = Counter()  # server-side refusals the callers saw, by reason
        self.maybe_rejects: Counter = Counter()  # refusals the server may or may not have counted
        self._lock = threading.Lock()  # pool threads note client fallbacks (the shm_* keys above)
        self.push_ok = 0
        self.known_bugs: Counter = Counter()
        self.maybe_any_reject = 0
        self.maybe_push_ok = 0
        self.step_failed = 0
        self.wire_joined: set[str] = set()
        #: Valid pushes that ended with the caller's deadline or a cancel: the server may have folded them.
        self.uncertain: dict[tuple[str, int], list[Accepted]] = {}
        # What the server said.
        self.version_seen = 0
        self.log_records: dict[int, dict] = {}
        self._log_pos = 0
        self.observed: list[tuple[int, dict[str, np.ndarray], str]] = []  # pulled weights to compare
        self.history: dict[int, dict[str, np.ndarray]] = {}
        self.shadow: Shadow | None = None
        self.rss: list[tuple[int, int]] = []
        self._start()

    # ---------------------------------------------------------------- setup
    def _client(self, name: str) -> ParameterServerClient:
        c = self.clients.get(name)
        if c is None:
            i = int(name[1:]) if name[1:].isdigit() else 0
            # Variety of paths: session or plain calls, shared memory or byte stream.
            c = ParameterServerClient(self.server.address, name=name, token=TOKEN, timeout=5, push_timeout=5,
                                      pull_timeout=5, retries=0, session=i % 2 == 0, shm=i == 1)
            self.clients[name] = c
        return c

    def _start(self) -> None:
        c = self._client(NAMES[0])
        info = c.join(self.init, statistics=STATS)
        self._joined(NAMES[0], info.worker_id, info.worker_index)
        if not info.needs_initial_weights:
            raise RuntimeError("the server must be fresh")
        self.calls += 2
        if not c.propose_initial(self.init):
            raise RuntimeError("initial proposal refused")
        self.push_ok += 1
        self.codes["Join OK"] += 1
        self.codes["PushGradient OK"] += 1
        self.shadow = Shadow(self.init, self.opts.rule, float(self.opts.workers))
        self.history[0] = {n: v.copy() for n, v in self.shadow.values.items()}
        r = self.stub.Join(pb.JoinRequest(name=WIRE_NAME, tensors=self.specs), timeout=5, metadata=AUTH)
        self.calls += 1
        self.codes["Join OK"] += 1
        self._joined(WIRE_NAME, r.worker_id, r.worker_index)
        self.sample_rss()

    def _joined(self, name: str, wid: str, index: int) -> None:
        if name in self.ids and self.ids[name] != wid:
            self.violations.append(f"re-join of {name} gave id {wid}, before {self.ids[name]}")
        if wid in self.index and self.index[wid] != index:
            self.violations.append(f"re-join of {wid} gave index {index}, before {self.index[wid]}")
        self.ids[name], self.index[wid] = wid, index

    # ---------------------------------------------------------------- calls
    def submit(self, method: str, what: str, fn, deadline: float, expect=None, on_done=None, push=None,
               linger: float | None = None, uncertain_push: bool = False, content=None,
               reasons: dict[C, set[str]] | None = None) -> Call:
        self.calls += 1
        call = Call(method, what, self.pool.submit(_outcome, fn), time.monotonic(), deadline,
                    set(expect) if expect is not None else None, on_done, push, content, uncertain_push, reasons)
        self.pending.append(call)
        try:
            call.future.result(timeout=deadline + DEADLINE_SLACK if linger is None else linger)
        except Exception:
            pass
        return call

    def harvest(self, wait: float = 0.0) -> None:
        end = time.monotonic() + wait
        while True:
            still = []
            for call in self.pending:
                if call.future.done():
                    self._finish(call)
                elif time.monotonic() - call.t0 > call.deadline + DEADLINE_SLACK + 10:
                    self.violations.append(f"{call.what}: no answer {time.monotonic() - call.t0:.1f} s after it "
                                           f"started (deadline {call.deadline} s)")
                    self._finish_abandoned(call)
                else:
                    still.append(call)
            self.pending = still
            if not still or time.monotonic() >= end:
                return
            time.sleep(0.005)

    def _finish_abandoned(self, call: Call) -> None:
        if call.push:
            self.maybe_push_ok += 1
            self.maybe_rejects["stream_cut"] += 1

    def _finish(self, call: Call) -> None:
        out: Outcome = call.future.result()
        elapsed = time.monotonic() - call.t0  # an upper bound of the call's duration
        self.codes[f"{call.method} {out.code.name}"] += 1
        known = next((k for k, text in KNOWN_BUGS.items() if text in out.details), None)
        if known is not None:
            self.known_bugs[known] += 1
        elif out.code not in DOCUMENTED[call.method]:
            self.violations.append(f"{call.what}: {out.code.name} is not documented for {call.method}: "
                                   f"{out.details[:300]}")
        elif call.expect is not None and out.code not in call.expect:
            self.violations.append(f"{call.what}: got {out.code.name} ({out.reason}: {out.details[:200]}), "
                                   f"expected {sorted(c.name for c in call.expect)}")
        elif call.reasons and out.reason not in call.reasons.get(out.code, {out.reason}):
            self.violations.append(f"{call.what}: {out.code.name} with reason {out.reason!r} ({out.details[:200]}), "
                                   f"expected {sorted(call.reasons[out.code])}")
        if elapsed > call.deadline + DEADLINE_SLACK and not call.future.done():
            self.violations.append(f"{call.what}: took {elapsed:.2f} s, deadline {call.deadline} s")
        if out.reason:
            self.rejects[out.reason] += 1
        elif call.push and out.code == C.RESOURCE_EXHAUSTED:
            # Known bug (tests/test_fuzz.py::test_push_that_fails_with_resource_exhausted_is_not_counted):
            # the server may fold the data sent before the oversized message.
            self.maybe_any_reject += 1  # refused by the server for the part it read, under any reason
            if call.content is not None:
                self.uncertain.setdefault(call.push, []).append(call.content)
        elif call.push and out.code in (C.DEADLINE_EXCEEDED, C.CANCELLED):
            self.maybe_rejects["stream_cut"] += 1  # the server saw a cancelled push, if it saw it at all
            if call.content is not None:
                self.uncertain.setdefault(call.push, []).append(call.content)
        if call.push:
            if out.code == C.OK:
                self.push_ok += 1
            elif out.code in (C.DEADLINE_EXCEEDED, C.CANCELLED, C.RESOURCE_EXHAUSTED) or call.uncertain_push:
                self.maybe_push_ok += 1
        if call.on_done is not None:
            try:
                call.on_done(out.code, out.value, out.reason)
            except Exception as e:  # a malformed answer
                self.violations.append(f"{call.what}: answer unusable: {type(e).__name__}: {e}")

    def _ack(self, key: tuple[str, int], content: Accepted | None, what: str):
        """on_done of a push: record an acknowledgement."""
        def done(code, value, reason):
            if code != C.OK:
                return
            ack = value
            if ack.round != key[1] or ack.next_version != key[1] + 1:
                self.violations.append(f"{what}: ack round {ack.round} next {ack.next_version} for version {key[1]}")
            if ack.duplicate:
                self.dup_acks.append(key)
                return
            if key in self.accepted:
                self.violations.append(f"{what}: ({key[0]}, {key[1]}) acknowledged as new twice")
                return
            if key[1] < self.shadow.version and key not in self.absorbed:
                self.violations.append(f"{what}: ({key[0]}, {key[1]}) acknowledged, but round {key[1]} closed "
                                       "without it (lost push)")
            self.accepted[key] = content
        return done

    # ---------------------------------------------------------------- actions
    def join(self, name: str) -> None:
        """Join (a new name or a re-join) with the run's layout."""
        c = self._client(name)

        def done(code, info, reason):
            if code == C.OK:
                self._joined(name, info.worker_id, info.worker_index)
                if info.needs_initial_weights:
                    self.violations.append(f"join {name}: needs_initial_weights on an initialized server")
        self.submit("Join", f"join {name}", lambda: c.join(self.init, statistics=STATS), 5, {C.OK}, done)

    def join_odd(self, variant: str) -> None:
        """Join with another layout, an invalid one, none, or no name (then leave again)."""
        specs = layout_specs(self.init)
        expect, req = {C.OK}, pb.JoinRequest(name=self.rng.choice(NAMES), tensors=specs)
        if variant == "other_layout":
            req.tensors[0].shape[:] = [4, 3]
            expect = {C.FAILED_PRECONDITION}
        elif variant == "invalid_spec":
            req.tensors[1].dtype = 77
            expect = {C.INVALID_ARGUMENT}
        elif variant == "duplicate_names":
            req.tensors.append(req.tensors[0])
            expect = {C.INVALID_ARGUMENT}
        elif variant == "no_tensors":
            del req.tensors[:]
        elif variant == "no_name":
            req.name = ""
        name = req.name

        def done(code, resp, reason):
            if code != C.OK:
                return
            if variant == "no_name":  # a fresh member: leave at once so that rounds do not wait for it
                self.submit("Leave", "leave unnamed", lambda: self.stub.Leave(
                    pb.LeaveRequest(worker_id=resp.worker_id), timeout=5, metadata=AUTH), 5, {C.OK})
            else:
                self._joined(name, resp.worker_id, resp.worker_index)
        self.submit("Join", f"join {variant}", lambda: self.stub.Join(req, timeout=5, metadata=AUTH), 5, expect, done)

    def leave(self, name: str) -> None:
        if name not in self.ids:
            wid = f"ghost-{self.rng.randrange(1000)}"
            self.submit("Leave", "leave unknown", lambda: self.stub.Leave(
                pb.LeaveRequest(worker_id=wid), timeout=5, metadata=AUTH), 5, {C.NOT_FOUND})
            return
        c = self._client(name)
        if c.worker_id is None:  # joined through the raw stub only
            self.join(name)
            return
        self.submit("Leave", f"leave {name}", c.leave, 5, {C.OK})

    def push(self, name: str, offset: int = 0, via: str = "push") -> None:
        """A valid update from a client for the open version + offset (stale, future)."""
        if name not in self.ids or self._client(name).worker_id is None:
            self.join(name)
            return
        wid = self.ids[name]
        v = max(0, self.version_seen + offset)
        g, loss = grads_for(self.seed, wid, v), loss_for(self.seed, wid, v)
        content = Accepted(wid, v, loss, g, via)
        expect = {C.OK, C.FAILED_PRECONDITION}
        c = self._client(name)
        if c.use_shm:
            # Known client bug (tests/test_fuzz.py::test_concurrent_shm_pushes_of_one_client): a
            # second push from the same client overwrites the shared-memory segment that a first
            # push, still waiting for its turn, will be folded from. Not fuzzed here: wait.
            self._wait_pushes_of(wid)
        if via == "exchange":
            expect.add(C.DEADLINE_EXCEEDED)  # the round may not close within the exchange's 1.5 s

            def fn():
                return self._noting_fallback(c, lambda: c.exchange(v, g, reward=1.0, loss=loss, num_samples=1,
                                                                   timeout=1.5))

            def done(code, w, reason):
                if code == C.OK:
                    self._ack((wid, v), content, f"exchange {name} v{v}")(code, w.pushed, reason)
                    self._observe(w.version, w.tensors, f"exchange {name}")
                    if w.version < v + 1:
                        self.violations.append(f"exchange {name} v{v}: weights of version {w.version}")
                elif code == C.FAILED_PRECONDITION and w is not None:
                    self._observe(w.version, w.tensors, f"exchange {name} refused")
            self.submit("PushGradient", f"exchange {name} v{v}", fn, 1.5, expect, done, push=(wid, v), linger=0.05,
                        uncertain_push=True, content=content)
            return
        self.submit("PushGradient", f"push {name} v{v}",
                    lambda: self._noting_fallback(c, lambda: c.push(v, g, reward=1.0, loss=loss, num_samples=1)),
                    5, expect,
                    self._ack((wid, v), content, f"push {name} v{v}"), push=(wid, v), linger=0.05, content=content)

    def _noting_fallback(self, c: ParameterServerClient, call):
        """Run a client call; if the client fell back from shared memory on the way (a Join
        under its name without the probe, from join_odd, took the path away), the server
        counted a refusal that the client answered itself: up to one such reason more."""
        before = c.uses_shm
        try:
            return call()
        finally:
            if before and not c.uses_shm:
                with self._lock:
                    self.maybe_rejects["shm_not_negotiated"] += 1
                    self.maybe_rejects["shm_unavailable"] += 1

    def _wait_pushes_of(self, wid: str) -> None:
        end = time.monotonic() + 15
        while any(p.push and p.push[0] == wid for p in self.pending) and time.monotonic() < end:
            self.harvest(wait=0.02)

    def _push_frames(self, header: pb.PushHeader, data: bytes, chunk: int = 64) -> list[bytes]:
        frames = [pb.PushChunk(header=header).SerializeToString()]
        frames += [pb.PushChunk(data=data[i:i + chunk]).SerializeToString() for i in range(0, len(data), chunk)]
        return frames

    def _raw_push_call(self, frames: list[bytes], metadata, timeout: float, hold: float | None = None,
                       cancel_after: float | None = None):
        """A PushGradient with identity serializers: `hold` keeps the stream open that long
        after the frames (a stall), `cancel_after` cancels the call (a cut)."""
        def fn():
            gate = threading.Event()

            def gen():
                yield from frames
                if hold is not None or cancel_after is not None:
                    gate.wait(hold if hold is not None else 10)
            fut = self.raw["PushGradient"].future(gen(), timeout=timeout, metadata=metadata)
            try:
                if cancel_after is not None:
                    time.sleep(cancel_after)
                    fut.cancel()
                return pb.PushResponse.FromString(fut.result())
            finally:
                gate.set()
        return fn

    def push_malformed(self, name: str, mutation: str) -> None:
        """A malformed push from a joined worker, through the raw stub."""
        if name not in self.ids:
            self.join(name)
            return
        wid = self.ids[name]
        v = self.version_seen
        code, reason = PUSH_MUTATIONS[mutation]
        g = grads_for(self.seed, wid, v)
        loss = loss_for(self.seed, wid, v)
        hdr = pb.PushHeader(worker_id=wid, version=v, reward=1.0, loss=loss, num_samples=1, kind=pb.GRADIENT,
                            tensors=layout_specs(self.init))
        data = payload(g)
        frames, metadata, timeout, hold, cancel = None, AUTH, 5.0, None, None
        expect = {code}
        content = None
        if mutation == "wrong_shape":
            hdr.tensors[0].shape[:] = [2, 6]
        elif mutation == "wrong_dtype":
            hdr.tensors[1].dtype = pb.FLOAT64
        elif mutation == "wrong_role":
            hdr.tensors[0].role = pb.STATISTIC
        elif mutation == "bad_dtype_enum":
            hdr.tensors[0].dtype = 99
        elif mutation == "negative_dim":
            hdr.tensors[1].shape[:] = [-4]
        elif mutation == "missing_tensor":
            del hdr.tensors[1]
            data = payload(g)[:48] + g["obs"].tobytes()
        elif mutation == "extra_tensor":
            hdr.tensors.append(pb.TensorSpec(name="bogus", dtype=pb.FLOAT32, shape=[1]))
            data += b"\0" * 4
        elif mutation == "duplicate_tensor":
            hdr.tensors.append(hdr.tensors[1])
            data += g["b"].tobytes()
        elif mutation in ("nan_value", "inf_value"):
            bad = {k: v.copy() for k, v in g.items()}
            name_ = self.rng.choice(list(LAYOUT))
            bad[name_].reshape(-1)[self.rng.randrange(bad[name_].size)] = np.nan if mutation == "nan_value" else -np.inf
            data = payload(bad)
        elif mutation == "nan_reward":
            hdr.reward = float("nan")
        elif mutation == "inf_loss":
            hdr.loss = float("inf")
        elif mutation == "bad_metrics":
            hdr.metrics.update(self.rng.choice([{"approx_kl": float("nan")}, {"x" * 65: 1.0},
                                                {f"m{i}": 0.0 for i in range(33)}]))
        elif mutation == "wrong_kind":
            hdr.kind = pb.PARAMETERS
        elif mutation == "initial_again":
            hdr.kind, hdr.version = pb.INITIAL, 0
        elif mutation == "unknown_worker":
            hdr.worker_id = f"ghost-{self.rng.randrange(1000)}"
        elif mutation == "stale_version":
            if v == 0:
                mutation, code, reason = "future_version", C.FAILED_PRECONDITION, "future_version"
                expect = {code}
            else:
                hdr.version = v - 1
                expect = {code, C.OK}  # a duplicate of an accepted push is acknowledged again
        if mutation == "future_version":
            hdr.version = v + self.rng.choice([1, 2, 1000, 2 ** 63])
            content = Accepted(wid, hdr.version, loss, grads_for(self.seed, wid, hdr.version), "raw")
            data = payload(content.tensors)
            expect = {code, C.OK}  # OK if the round closed meanwhile (then recorded as accepted)
        elif mutation == "over_long":
            data += bytes(self.rng.randint(1, 64))
        elif mutation == "short_undeclared":
            data = data[:-self.rng.randint(1, 16)]
        elif mutation == "short_declared":
            hdr.total_bytes = len(data)
            data = data[:-self.rng.randint(1, len(data))]
        elif mutation == "declared_mismatch":
            hdr.total_bytes = len(data) + self.rng.choice([-8, 4, 1 << 40])
        elif mutation == "data_before_header":
            frames = [pb.PushChunk(data=data[:16]).SerializeToString()] + self._push_frames(hdr, data)
        elif mutation == "empty_stream":
            frames = []
        elif mutation == "two_headers":
            fr = self._push_frames(hdr, data)
            frames = fr[:2] + [fr[0]] + fr[2:]
        elif mutation == "chunk_over_limit":
            frames = [pb.PushChunk(header=hdr).SerializeToString(),
                      pb.PushChunk(data=bytes(CHUNK_LIMIT + 1)).SerializeToString()]
        elif mutation == "message_over_transport_limit":
            frames = [pb.PushChunk(header=hdr).SerializeToString(),
                      pb.PushChunk(data=bytes(9 << 20)).SerializeToString()]
        elif mutation == "wrong_token":
            metadata = (("authorization", "Bearer " + self.rng.choice(["wrong", "", TOKEN + "x", TOKEN[:-1]])),)
        elif mutation == "missing_token":
            metadata = ()
        elif mutation == "cut_by_client":
            hdr.total_bytes = len(data)
            frames = self._push_frames(hdr, data)[:2]
            cancel = 0.05
        elif mutation == "stall_mid_stream":
            hdr.total_bytes = len(data)
            frames = self._push_frames(hdr, data)[:2]
            hold = self.opts.header_timeout + 1.0
        if frames is None:
            frames = self._push_frames(hdr, data)
        key = (hdr.worker_id, hdr.version)
        busy = any(p.push and p.push[0] == wid for p in self.pending)
        if key in self.accepted or busy:
            # The same (worker, version) was accepted (or is being pushed): the server answers
            # after that attempt, with a duplicate ack for a well-formed header.
            expect |= {C.OK, C.DEADLINE_EXCEEDED}

        def done(c, ack, r):
            if c == C.OK and content is not None:
                self._ack(key, content, f"raw push {mutation}")(c, ack, r)
            elif c == C.OK and not ack.duplicate:
                self.violations.append(f"raw push {mutation}: accepted as a new push")
        # The refusal names the mutation (rlps-reason), except where the round moved meanwhile.
        reasons = {code: {reason}} if reason is not None and code != C.OK else {}
        if mutation in _AFTER_VERSION or mutation in ("future_version", "stale_version"):
            expect |= {C.FAILED_PRECONDITION}  # the round closed while the call was in flight
            reasons[C.FAILED_PRECONDITION] = reasons.get(C.FAILED_PRECONDITION, set()) | {"stale_version",
                                                                                          "future_version"}
        self.submit("PushGradient", f"raw push {mutation} ({wid} v{hdr.version})",
                    self._raw_push_call(frames, metadata, timeout, hold, cancel), timeout, expect, done,
                    push=key, linger=0.3 if busy else None, content=content, reasons=reasons)

    def pull(self, name: str, offset: int, deadline: float = 0.3, raw: bool = False) -> None:
        """A pull for the open version + offset, with a short deadline (future ones time out)."""
        v = max(0, self.version_seen + offset)
        expect = {C.OK} if offset <= 0 else {C.OK, C.DEADLINE_EXCEEDED}
        what = f"pull {name} min_version {v}"
        if name not in self.ids or raw:
            wid = self.ids.get(name, f"ghost-{self.rng.randrange(1000)}")
            if name not in self.ids:
                expect = {C.NOT_FOUND}
            req = pb.PullRequest(worker_id=wid, min_version=v, inline=self.rng.random() < 0.5)

            def fn():
                header, buf = None, bytearray()
                for msg in self.stub.PullWeights(req, timeout=deadline, metadata=AUTH):
                    if msg.WhichOneof("payload") == "header":
                        header = msg.header
                        buf += header.data
                    else:
                        buf += msg.data
                if header is None or len(buf) != header.total_bytes:
                    raise ValueError(f"pull ended after {len(buf)} bytes of {header and header.total_bytes}")
                return header.version, split([Spec.from_proto(t) for t in header.tensors], bytes(buf))
            self.submit("PullWeights", what, fn, deadline, expect, self._pulled(v, what))
            return
        c = self._client(name)
        if c.worker_id is None:
            self.join(name)
            return
        self.submit("PullWeights", what, lambda: (lambda w: (w.version, w.tensors))(c.pull(v, timeout=deadline)),
                    deadline, expect, self._pulled(v, what))

    def _pulled(self, v: int, what: str):
        def done(code, value, reason):
            if code == C.OK:
                version, tensors = value
                if version < v:
                    self.violations.append(f"{what}: got version {version}")
                self._observe(version, tensors, what)
        return done

    def _observe(self, version: int, tensors, what: str) -> None:
        self.observed.append((version, {n: np.array(t, copy=True) for n, t in tensors.items()}, what))

    def status(self) -> None:
        def done(code, st, reason):
            if code == C.OK and st.version < self.version_seen:
                self.violations.append(f"GetStatus: version went back from {self.version_seen} to {st.version}")
        self.submit("GetStatus", "status", lambda: self.stub.GetStatus(pb.StatusRequest(), timeout=5, metadata=AUTH),
                    5, {C.OK}, done)

    def wrong_token(self, method: str, missing: bool) -> None:
        md = () if missing else (("authorization", "Bearer nope"),)
        calls = {
            "Join": lambda: self.stub.Join(pb.JoinRequest(name="w0"), timeout=5, metadata=md),
            "Leave": lambda: self.stub.Leave(pb.LeaveRequest(worker_id=self.ids["w0"]), timeout=5, metadata=md),
            "GetStatus": lambda: self.stub.GetStatus(pb.StatusRequest(), timeout=5, metadata=md),
            "PullWeights": lambda: list(self.stub.PullWeights(pb.PullRequest(min_version=0), timeout=5, metadata=md)),
        }
        self.submit(method, f"{method} with {'no' if missing else 'a wrong'} token", calls[method], 5,
                    {C.UNAUTHENTICATED})

    # ---------------------------------------------------------------- wire fuzzer
    def wire(self, kind: str, seed: int) -> None:
        """Mutated protobuf bytes (or truncated / oversized frames) on an identity-serialized call."""
        rng = random.Random(seed)
        v = self.version_seen
        wid = self.ids[WIRE_NAME]
        if kind == "push":
            g = grads_for(self.seed, wid, v)
            hdr = pb.PushHeader(worker_id=wid, version=v, reward=1.0, loss=loss_for(self.seed, wid, v),
                                num_samples=1, kind=pb.GRADIENT, tensors=self.specs)
            if rng.random() < 0.3:
                hdr.total_bytes = self.nbytes
            if rng.random() < 0.2:
                hdr.metrics["approx_kl"] = 0.01
            frames = self._push_frames(hdr, payload(g), chunk=rng.choice([8, 32, 64, 200]))
            for _ in range(rng.randint(1, 2)):
                i = rng.randrange(len(frames))
                frames[i] = mutate(rng, frames[i])
            r = rng.random()
            big = None
            if r < 0.05:
                big = rng.randrange(len(frames) + 1)
                frames.insert(big, bytes(rng.choice([CHUNK_LIMIT + 64, 9 << 20])))
            elif r < 0.15:
                del frames[rng.randrange(len(frames)):]
            expected, why = self._parse_push(frames)
            if big is not None:  # what the server folds if it takes the frames before it as the push
                expected, why = self._parse_push(frames[:big])

            def done(code, ack, reason):
                if code != C.OK or ack.duplicate:
                    return
                if expected is None:
                    self.violations.append(f"wire push: accepted, but the frames are not a valid push ({why}): "
                                           f"{[f[:120] for f in frames]}")
                    return
                key = (expected.worker_id, expected.version)
                self._ack(key, expected, "wire push")(code, ack, reason)
            key = (expected.worker_id, expected.version) if expected else (wid, v)
            self.submit("PushGradient", f"wire push {key}{'' if expected else ' (invalid)'}",
                        self._raw_push_call(frames, AUTH, 5.0), 5.0, None, done,
                        push=key, linger=0.3, content=expected)
        elif kind == "pull":
            req = pb.PullRequest(worker_id=rng.choice([wid, "", self.ids[NAMES[0]]]), min_version=max(0, v - 1),
                                 inline=rng.random() < 0.5, shm=rng.random() < 0.3).SerializeToString()
            req = mutate(rng, req) if rng.random() < 0.9 else bytes(9 << 20)

            def fn():
                header, buf = None, bytearray()
                for raw in self.raw["PullWeights"](req, timeout=0.5, metadata=AUTH):
                    msg = pb.PullChunk.FromString(raw)
                    if msg.WhichOneof("payload") == "header":
                        header = msg.header
                        buf += header.data
                    else:
                        buf += msg.data
                if header is None:
                    return None
                if header.HasField("shm"):
                    return None  # a slot of the server's shared memory: not read here
                if len(buf) != header.total_bytes:
                    raise ValueError(f"pull ended after {len(buf)} of {header.total_bytes} bytes")
                return header.version, split([Spec.from_proto(t) for t in header.tensors], bytes(buf))

            def done(code, value, reason):
                if code == C.OK and value is not None:
                    self._observe(value[0], value[1], "wire pull")
            self.submit("PullWeights", "wire pull", fn, 0.5, None, done)
        elif kind == "join":
            req = pb.JoinRequest(name=WIRE_NAME, tensors=self.specs)
            if rng.random() < 0.3:
                req.shm_probe.name, req.shm_token = "rlps-probe-none", b"x" * 16
            raw = req.SerializeToString()
            raw = mutate(rng, raw) if rng.random() < 0.9 else bytes(rng.choice([9 << 20, 64]))

            def done(code, resp, reason):
                if code != C.OK:
                    return
                r = pb.JoinResponse.FromString(resp)
                if r.worker_id not in self.index:  # a new member: leave so that rounds do not wait for it
                    self.wire_joined.add(r.worker_id)
                    self.index[r.worker_id] = r.worker_index
                    self.submit("Leave", "leave wire-joined", lambda: self.stub.Leave(
                        pb.LeaveRequest(worker_id=r.worker_id), timeout=5, metadata=AUTH), 5, {C.OK})
            self.submit("Join", "wire join", lambda: self.raw["Join"](raw, timeout=5, metadata=AUTH), 5, None, done)
        elif kind == "status":
            raw = mutate(rng, b"") if rng.random() < 0.8 else bytes(rng.randrange(1, 40))
            self.submit("GetStatus", "wire status", lambda: self.raw["GetStatus"](raw, timeout=5, metadata=AUTH), 5,
                        None)
        elif kind == "session":
            # A pull on a session, mutated; never a push (an accepted session push would need its
            # bytes counted here too).
            msg = pb.SessionRequest(pull=pb.PullRequest(worker_id=wid, min_version=max(0, v - 1), inline=True))
            raw = mutate(rng, msg.SerializeToString())

            def fn():
                reasons = []
                for out in self.raw["Session"](iter([raw]), timeout=0.5, metadata=AUTH):
                    r = pb.SessionResponse.FromString(out)
                    if r.WhichOneof("payload") == "error":
                        reasons.append(r.error.reason)
                return reasons

            def done(code, reasons, reason):
                for r in reasons or ():  # refusals inside the stream (SessionError), counted by the server too
                    self.rejects[r] += 1
            self.submit("Session", "wire session", fn, 0.5, None, done)
        else:
            raise ValueError(kind)

    def _parse_push(self, frames: list[bytes]) -> tuple[Accepted | None, str]:
        """What the server must fold if it accepts these frames (None: not a valid push), and why not."""
        try:
            msgs = [pb.PushChunk.FromString(f) for f in frames]
        except Exception as e:
            return None, f"{type(e).__name__}"
        if not msgs or msgs[0].WhichOneof("payload") != "header":
            return None, "no header first"
        h = msgs[0].header
        if h.kind != pb.GRADIENT:
            return None, f"kind {h.kind}"
        if any(m.WhichOneof("payload") != "data" for m in msgs[1:]):
            return None, "a later message is not data"
        specs = [Spec.from_proto(t) for t in h.tensors]
        want = {s.name: s for s in specs_of(self.init, STATS)}
        if sorted(s.name for s in specs) != sorted(want) or any(s != want[s.name] for s in specs):
            return None, f"specs {specs}"
        if h.data and len(msgs) > 1:
            return None, "inline data and data messages"
        data = h.data + b"".join(m.data for m in msgs[1:])
        if len(data) != self.nbytes or (h.total_bytes and h.total_bytes != self.nbytes):
            return None, f"{len(data)} bytes, total_bytes {h.total_bytes}"
        tensors = {n: np.array(a) for n, a in split(specs, data).items()}
        if not all(np.isfinite(a).all() for a in tensors.values()):
            return None, "non-finite"
        if not (np.isfinite(h.loss) and np.isfinite(h.reward)):
            return None, "non-finite loss or reward"
        return Accepted(h.worker_id, h.version, h.loss, tensors, "wire"), ""

    # ---------------------------------------------------------------- invariants
    def _read_log(self) -> None:
        try:
            with open(self.server.round_log) as f:
                f.seek(self._log_pos)
                text = f.read()
        except FileNotFoundError:
            return
        end = text.rfind("\n") + 1
        self._log_pos += len(text[:end].encode())
        for line in text[:end].splitlines():
            rec = json.loads(line)
            if rec["round"] in self.log_records:
                self.violations.append(f"round {rec['round']} logged twice")
            self.log_records[rec["round"]] = rec

    def scrape(self) -> dict[str, float]:
        text = urllib.request.urlopen(self.server.metrics_url, timeout=10).read().decode()
        out = {}
        for fam in text_string_to_metric_families(text):
            for s in fam.samples:
                labels = ",".join(f"{k}={v}" for k, v in sorted(s.labels.items()))
                out[f"{s.name}{{{labels}}}" if labels else s.name] = s.value
        return out

    def settle(self, final: bool = False) -> None:
        """Check every invariant (after each step)."""
        self.steps += 1
        self.harvest()
        if not final and self.steps % self.check_every:
            return
        self.check_calls += 4
        try:
            resp = self.health.Check(health_pb2.HealthCheckRequest(service=""), timeout=5)
            if resp.status != health_pb2.HealthCheckResponse.SERVING:
                self.violations.append(f"health: {resp.status}")
        except grpc.RpcError as e:
            self.violations.append(f"health check failed: {e.code().name} {e.details()}")
            return
        st = self.stub.GetStatus(pb.StatusRequest(), timeout=10, metadata=AUTH)
        if st.version < self.version_seen:
            self.violations.append(f"version went back from {self.version_seen} to {st.version}")
        if st.rounds_completed != st.version:
            self.violations.append(f"rounds_completed {st.rounds_completed} != version {st.version}")
        for w in st.workers:
            self.index.setdefault(w.worker_id, w.worker_index)
        self.version_seen = max(self.version_seen, st.version)
        deadline = time.monotonic() + 5
        while True:
            self._read_log()
            if all(r in self.log_records for r in range(self.shadow.version, st.version)) or \
                    time.monotonic() > deadline:
                break
            time.sleep(0.01)
        while self.shadow.version < st.version:
            r = self.shadow.version
            rec = self.log_records.get(r)
            if rec is None:
                self.violations.append(f"version {r + 1} released without a round-log line for round {r}")
                self.shadow.version = st.version  # resynchronise below from a pull
                break
            self._close_round(rec)
        self._compare_observed()
        quiet = not self.pending
        if quiet:
            self._check_counts(st)

    def _close_round(self, rec: dict) -> None:
        r = rec["round"]
        if rec["version"] != r + 1:
            self.violations.append(f"round {r} released version {rec['version']}")
        ids = [w["id"] for w in rec["workers"]]
        if len(set(ids)) != len(ids):
            self.violations.append(f"round {r}: a push counted twice: {ids}")
        if not ids:
            self.violations.append(f"round {r} closed without a push")
        pushes = []
        # A folded push's ack may still be on its way: wait for the calls that push for this round.
        end = time.monotonic() + 15
        while any(p.push and p.push[1] <= r for p in self.pending) and time.monotonic() < end:
            self.harvest(wait=0.05)
        for i in ids:
            key = (i, r)
            if key in self.accepted:
                pushes.append(self.accepted[key])
            elif key in self.uncertain and len({payload(c.tensors) + str(c.loss).encode()
                                                 for c in self.uncertain[key]}) == 1:
                # Ended with the caller's deadline, but the server folded it: what it carried.
                pushes.append(self.uncertain[key][0])
                self.absorbed.add(key)
                self.accepted[key] = self.uncertain[key][0]
            else:
                self.violations.append(f"round {r} counts a push of {i} that no client had acknowledged")
        lost = [k for k in self.accepted if k[1] == r and k[0] not in ids]
        for k in lost:
            self.violations.append(f"round {r}: the accepted push of {k[0]} is missing from the round")
        for k in [k for k in self.dup_acks if k[1] == r]:
            if k not in self.accepted:
                self.violations.append(f"round {r}: duplicate ack for {k[0]} that was never accepted")
        pushes.sort(key=lambda p: self.index.get(p.worker_id, 1 << 30))
        if [p.worker_id for p in pushes] != [w["id"] for w in rec["workers"]] and len(pushes) == len(ids):
            self.violations.append(f"round {r}: not folded in worker-index order: {ids}")
        want = self.shadow.weights([p.loss for p in pushes])
        got = np.array([w["weight"] for w in rec["workers"]][:len(pushes)])
        if len(got) == len(want) and not np.allclose(got, want, rtol=1e-9, atol=1e-12):
            self.violations.append(f"round {r}: weights {got.tolist()}, the rule gives {want.tolist()}")
        before = self.shadow.skipped
        self.shadow.apply(pushes)
        self.step_failed += self.shadow.skipped - before
        self.history[self.shadow.version] = {n: v.copy() for n, v in self.shadow.values.items()}
        self.history.pop(self.shadow.version - 16, None)

    def _compare_observed(self) -> None:
        keep = []
        for version, tensors, what in self.observed:
            if version > self.shadow.version:
                keep.append((version, tensors, what))
                continue
            if version == self.shadow.version:
                bad = self.shadow.mismatch(tensors)
            elif version in self.history:
                saved = self.shadow.values
                self.shadow.values = self.history[version]
                bad = self.shadow.mismatch(tensors)
                self.shadow.values = saved
            else:
                continue
            if bad:
                self.violations.append(f"{what}: weights of version {version} differ from the shadow: {bad}")
        self.observed = keep[-32:]

    def _check_counts(self, st) -> None:
        m = self.scrape()
        self.check_calls += 1
        rounds = m.get("rlps_rounds_total", 0)
        if rounds != st.version:
            # A round may close by its timer between the status call and the scrape: the
            # counter must lie between the version before and the version after the scrape.
            after = self.stub.GetStatus(pb.StatusRequest(), timeout=10, metadata=AUTH).version
            if not st.version <= rounds <= after:
                self.violations.append(f"rlps_rounds_total {rounds:g} not within the versions {st.version} "
                                       f"(before the scrape) and {after} (after it)")
        reasons = {k.split("reason=", 1)[1].rstrip("}"): v for k, v in m.items()
                   if k.startswith("rlps_rejected_requests_total{")}
        want = Counter(self.rejects)
        if self.step_failed:
            want["step_failed"] += self.step_failed
        spare = self.maybe_any_reject
        for reason in sorted(set(reasons) | set(want)):
            got, lo = reasons.get(reason, 0), want.get(reason, 0)
            hi = lo + self.maybe_rejects.get(reason, 0)
            if lo <= hi < got and got - hi <= spare:
                spare -= got - hi
                continue
            if not lo <= got <= hi:
                self.violations.append(f"rlps_rejected_requests_total{{reason={reason}}} = {got:g}, the clients "
                                       f"saw {lo}" + (f" to {hi}" if hi != lo else ""))
        ok = m.get("rlps_grpc_requests_total{code=OK,method=PushGradient}", 0)
        if not self.push_ok <= ok <= self.push_ok + self.maybe_push_ok:
            self.violations.append(f"rlps_grpc_requests_total{{PushGradient,OK}} = {ok:g}, the clients saw "
                                   f"{self.push_ok} (+ up to {self.maybe_push_ok} unknown)")
        mine = Counter(k[0] for k in self.accepted)
        for w in st.workers:
            if w.pushes != mine.get(w.worker_id, 0) and not self.maybe_push_ok:
                self.violations.append(f"GetStatus: {w.worker_id} has {w.pushes} pushes, the clients saw "
                                       f"{mine.get(w.worker_id, 0)} accepted")

    def check_weights(self) -> None:
        """Pull the latest weights and compare them with the shadow."""
        self.pull(NAMES[0], 0, deadline=5, raw=True)
        self.settle(final=True)

    def sample_rss(self) -> None:
        rss = self.server.rss()
        if rss is not None:
            self.rss.append((self.calls, rss))

    # ---------------------------------------------------------------- the end
    def valid_round(self) -> None:
        """Every known worker joins again and pushes for the open version: exactly one round
        closes and its weights equal the shadow (the server is still correct)."""
        self.harvest(wait=15)
        self.settle(final=True)
        v0 = self.version_seen
        for name in NAMES:
            self.join(name)
        self.harvest(wait=10)
        self.settle(final=True)
        v = self.version_seen
        for name in NAMES:
            self.push(name, 0)
        # z0 and any wire-joined member is not pushed for: the barrier timeout drops them.
        self.harvest(wait=self.opts.barrier_timeout + 10)
        self.settle(final=True)
        if self.version_seen != v + 1:
            self.violations.append(f"valid round: version {self.version_seen} after a round from {v} (start {v0})")
        self.check_weights()

    def finish(self) -> None:
        self.harvest(wait=20)
        if self.pending:
            self.violations.append(f"{len(self.pending)} calls still running at the end: "
                                   f"{[c.what for c in self.pending][:5]}")
        self.settle(final=True)

    def close(self) -> None:
        for c in self.clients.values():
            try:
                c.close()
            except Exception:
                pass
        self.channel.close()
        self.pool.shutdown(wait=True, cancel_futures=True)

    def report(self) -> dict:
        return {"calls": self.calls, "check_calls": self.check_calls, "steps": self.steps,
                "codes": dict(sorted(self.codes.items())), "violations": len(self.violations),
                "violation_messages": self.violations[:50],
                # each distinct message once, with its count (a check that fails repeats its message)
                "distinct_violations": Counter(self.violations).most_common(50),
                "rounds": self.shadow.version,
                "accepted_pushes": len(self.accepted), "rejections": dict(sorted(self.rejects.items())),
                "rounds_step_failed": self.step_failed, "known_bugs_hit": dict(self.known_bugs),
                "rss_bytes": [{"calls": c, "rss": r} for c, r in self.rss]}


# ------------------------------------------------------------------ the long run
ACTIONS = (("push", 30), ("exchange", 6), ("push_stale", 3), ("push_future", 3), ("malformed", 25),
           ("pull", 10), ("pull_future", 4), ("pull_raw", 4), ("status", 4), ("join", 3), ("join_odd", 2),
           ("leave", 2), ("wrong_token", 2), ("wire", 30))


def step(h: Harness, rng: random.Random, action: str) -> None:
    name = rng.choice(NAMES)
    if action == "push":
        h.push(name, 0)
    elif action == "exchange":
        h.push(name, 0, via="exchange")
    elif action == "push_stale":
        h.push(name, -rng.randint(1, 3))
    elif action == "push_future":
        h.push(name, rng.choice([1, 2, 50]))
    elif action == "malformed":
        # Slow mutations (a stall waits for the server's header timeout) and 9 MiB ones are rarer.
        m = rng.choice(list(PUSH_MUTATIONS))
        if m in ("stall_mid_stream", "message_over_transport_limit", "chunk_over_limit") and rng.random() < 0.8:
            m = "nan_value"
        h.push_malformed(name, m)
    elif action == "pull":
        h.pull(name, rng.choice([0, -1, -5]))
    elif action == "pull_future":
        h.pull(name, rng.choice([1, 2, 1000]), deadline=0.2)
    elif action == "pull_raw":
        h.pull(rng.choice(NAMES + ("nobody",)), rng.choice([0, 1]), deadline=0.3, raw=True)
    elif action == "status":
        h.status()
    elif action == "join":
        h.join(name)
    elif action == "join_odd":
        h.join_odd(rng.choice(["other_layout", "invalid_spec", "duplicate_names", "no_tensors", "no_name"]))
    elif action == "leave":
        h.leave(rng.choice(NAMES + ("nobody",)))
    elif action == "wrong_token":
        h.wrong_token(rng.choice(["Join", "Leave", "GetStatus", "PullWeights"]), rng.random() < 0.5)
    elif action == "wire":
        h.wire(rng.choice(WIRE_KINDS + ("push", "push")), rng.randrange(1 << 30))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--calls", type=int, default=10000, help="fuzz calls to make (checks not counted)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rule", default="sum", choices=["sum", "l-weighted"])
    ap.add_argument("--check-every", type=int, default=1, help="check every invariant after every N steps")
    ap.add_argument("--out", default="bench/results/fuzz.json")
    args = ap.parse_args(argv)
    opts = ServerOpts(rule=args.rule)
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="rlps-fuzz-") as folder:
        server = SubprocessServer(opts, folder)
        h = None
        try:
            h = Harness(server, opts, seed=args.seed, check_every=args.check_every)
            rng = random.Random(args.seed)
            names, weights = zip(*ACTIONS)
            rss_every = max(1, args.calls // 20)
            next_rss = rss_every
            while h.calls < args.calls:
                step(h, rng, rng.choices(names, weights)[0])
                h.settle()
                if h.calls >= next_rss:
                    h.sample_rss()
                    next_rss += rss_every
                    print(f"{h.calls} calls, version {h.version_seen}, {len(h.violations)} violations, "
                          f"rss {h.rss[-1][1] / 2**20:.1f} MiB, {time.monotonic() - t0:.0f} s", flush=True)
            h.finish()
            h.valid_round()
            h.sample_rss()
            report = h.report()
        finally:
            if h is not None:
                h.close()
            server.stop()
    report.update(seed=args.seed, rule=args.rule, seconds=round(time.monotonic() - t0, 1),
                  command=" ".join([Path(sys.executable).name, *sys.argv]),
                  rss_start_mib=round(report["rss_bytes"][0]["rss"] / 2**20, 1),
                  rss_end_mib=round(report["rss_bytes"][-1]["rss"] / 2**20, 1))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(report, indent=1) + "\n")
    print(json.dumps({k: v for k, v in report.items() if k != "rss_bytes"}, indent=1))
    return 1 if report["violations"] else 0


if __name__ == "__main__":
    sys.exit(main())
