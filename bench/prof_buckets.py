"""Aggregate a py-spy raw (collapsed) profile recorded with --threads into cost buckets.

    .venv/bin/python bench/prof_buckets.py prof/k8-server          # reads raw.txt + info.json
    .venv/bin/python bench/prof_buckets.py prof/push-server --per push --count 1

A sample's bucket is the first rule (in order) whose pattern occurs in its stack
(thread role first). Percentages are of wall time of the window: samples / (rate x window).
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import re

# (bucket, regex over "role|frame;frame;...") -- first match wins.
SERVER = [
    ("idle: event loop in epoll_wait", r"^main\|.*EpollSelector\.select \(selectors\.py:\d+\)(;select_epoll.*|;epoll_wait.*)?$"),
    ("gRPC poller thread (C-core, GIL released)", r"^poller\|"),
    ("fold into float64 sums", r"RoundSums\.fold|core\.py:277\)"),
    ("push check (finite; the norm below 4 MiB)", r"checked_norm|validate \(server/intake\.py"),
    ("snapshot / release", r"Model\.release|wire_bytes"),
    ("merge + optimizer step (torch)", r"Model\.step|RoundSums\.merged|core\.py:420\)|optim"),
    ("_my_turn checks", r"_my_turn"),
    ("Signal / Event wakeups", r"signal\.py|asyncio/locks\.py|<lambda> \(server/core\.py"),
    ("round close bookkeeping (record, metrics, reset)", r"ParameterServerCore\._close"),
    ("metrics (prometheus) per call", r"prometheus_client|_count \(|_observe_push|_update_active_gauge"),
    ("protobuf / spec conversion", r"to_proto|from_proto|parse_specs|PushLayouts\.check|_ack \(|run_settings"
                                   r"|WhichOneof|chunk_data|servicer\.py:14[78]\)"),
    ("chunk codec (decode / encode_chunk)", r"chunk_decoder|encode_chunk"),
    ("asyncio scheduling (wait_for, tasks, call_soon)", r"asyncio/tasks\.py|asyncio/base_events\.py:\d+\);.*"
                                                         r"(create_task|create_future|call_soon|call_later|call_at)"
                                                         r"|BaseEventLoop\.(create_task|create_future|call_soon|call_at|call_later)"),
    ("receive into staging (copy, split)", r"_receive|receive \(server/intake\.py|split \(|offsets \("),
    ("pull handler (PullWeights)", r"PullWeights|gen_wrapper|ParameterServerCore\.pull"),
    ("push handler logic", r"PushGradient|ParameterServerCore\.push|deco\.<locals>\.wrapper"),
    ("gRPC aio in Cython/C-core (call setup, ops, sendmsg)", r"Handle\._run \(asyncio/events\.py:\d+\)(;(?!.*\.py:).*)?$"),
    ("asyncio loop internals", r"asyncio/"),
    ("Spec.numel via np.prod (truncated stacks)", r"Spec\.numel|\|prod \(numpy"),
]

WORKER = [
    ("client: channel-spin thread (one per call; C-core completion queue)", r"^spin\|"),
    ("client: request-iterator thread (one per push; encode + send)", r"^reqiter\|"),
    ("client: per-call threads starting / exiting", r"^newthread\|"),
    ("client: Thread.start of per-call threads", r"Thread\.start"),
    ("client: call creation (C-core integrated_call)", r"_channel_managed_call_management"),
    ("client: wait for push response", r"_MultiThreadedRendezvous\.result|client\.py:281\)"),
    ("client: wait for pull stream message", r"_MultiThreadedRendezvous\._next|_Rendezvous\.__next__"),
    ("client: payload views / specs / protobuf header", r"payload_views|specs_of|to_numpy|to_proto|from_proto"
                                                        r"|client\.py:(269|270|271|272|234|255)\)"),
    ("client: pull buffer copy / split", r"client\.py:24[2-9]\)|split \("),
    ("client: retry wrapper / other client Python", r"rlps/client\.py"),
    ("client: encode_chunk / iter_chunks (main thread)", r"encode_chunk|iter_chunks"),
    ("worker loop", r"prof_round\.py|prof_push\.py"),
]


def role(first: str, stack: str) -> str:
    if "_poll_wrapper" in first or "_poll_wrapper" in stack:
        return "poller"
    if "<locals>.channel_spin" in stack:
        return "spin"
    if "<locals>.consume_request_iterator" in stack:
        return "reqiter"
    if "MainThread" in first:
        return "main"
    if stack.startswith("Thread._bootstrap"):
        return "newthread"  # a thread starting or exiting, before/after its target runs
    return "other"


def cpu_frac(info: dict) -> float:
    fr = info.get("cpu_frac", {})
    return fr.get(info["profile"], fr.get("p0", float("nan")))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("dir")
    ap.add_argument("--kind", choices=("server", "worker"), default=None)
    ap.add_argument("--per", default="round", help="unit for the per-unit column")
    ap.add_argument("--count", type=float, default=None, help="units in the window (default: info.json rounds)")
    ap.add_argument("--window", type=float, default=None)
    ap.add_argument("--unmatched", type=int, default=0, help="print the N most frequent unmatched stacks")
    ap.add_argument("--detail", default=None, help="bucket name prefix: print its most frequent leaf frames")
    ap.add_argument("--depth", type=int, default=3, help="leaf frames shown by --detail")
    a = ap.parse_args()
    info = json.load(open(os.path.join(a.dir, "info.json")))
    kind = a.kind or ("server" if info["profile"] == "server" else "worker")
    rules = [(b, re.compile(p)) for b, p in (SERVER if kind == "server" else WORKER + SERVER)]
    rate, window = info["rate"], a.window or info["window_s"]
    count = a.count if a.count is not None else info["rounds"]
    buckets, roles, unmatched = collections.Counter(), collections.Counter(), collections.Counter()
    detail = collections.Counter()
    for line in open(os.path.join(a.dir, "raw.txt")):
        stack, n = line.rstrip("\n").rsplit(" ", 1)
        frames = stack.split(";")
        first = frames[0]
        rest = ";".join(frames[1:])
        r = role(first, rest)
        key = f"{r}|{rest}"
        roles[r] += int(n)
        for b, rx in rules:
            if rx.search(key):
                buckets[b] += int(n)
                if a.detail and b.startswith(a.detail):
                    leaf = [re.sub(r"0x[0-9a-f]+ \((.*?)\)", r"<\1>", f) for f in frames[1:][-a.depth:]]
                    detail[" ; ".join(leaf)] += int(n)
                break
        else:
            buckets["other / unattributed (" + r + ")"] += int(n)
            unmatched[key[-300:]] += int(n)
    wall = rate * window
    total = sum(buckets.values())
    print(f"{a.dir}: window {window:.2f} s, {count:g} {a.per}s, {wall / rate / count * 1000:.3f} ms per {a.per};"
          f" {total} non-idle samples = {total / wall:.2f} threads busy; process CPU {cpu_frac(info):.2f} cores")
    print("by thread role: " + ", ".join(f"{r} {n / wall:.1%}" for r, n in roles.most_common()))
    print(f"| {'bucket':<62} | % wall | % samples | ms/{a.per} |")
    for b, n in buckets.most_common():
        print(f"| {b:<62} | {n / wall:6.1%} | {n / total:8.1%} | {n / rate / count * 1000:7.3f} |")
    if kind == "server" or True:
        main_n = roles["main"]
        print(f"main thread samples: {main_n / wall:.1%} of wall; idle (not sampled) {1 - main_n / wall:.1%}")
    for s, n in detail.most_common(25):
        print(f"  {n / rate / count * 1000:7.3f} ms/{a.per} {n / wall:6.1%}  {s[:260]}")
    for s, n in unmatched.most_common(a.unmatched):
        print(n, s)


if __name__ == "__main__":
    main()
