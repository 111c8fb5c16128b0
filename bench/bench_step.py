"""The server's optimizer step: rlps.server.model.optimizer_step (torch's kernels called
directly) against torch's public ``optimizer.step()``, side by side in one run.

A round steps once, with its caches cold from the pushes before it; so each step here
follows a pass over a buffer larger than the last-level cache. Both ways take the same
optimizer with the same state (tests/test_model.py checks that the bits are the same), in
alternation, and the medians and their ratio are printed.

    .venv/bin/python bench/bench_step.py [--sizes 9669 750000 10000000] [--steps 200]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from rlps.server.model import optimizer_step

#: Touched before each step to evict the caches, as a round's pushes do.
EVICT_BYTES = 64 << 20


def layers(n: int) -> list[int]:
    """Tensor sizes of an MLP-like model of about n parameters (weights and biases)."""
    width = max(8, int((n / 4) ** 0.5))
    sizes = [width * width, width] * 3
    sizes.append(max(1, n - sum(sizes)))
    return sizes


def run(n: int, steps: int, optimizer: str, threads: int) -> dict[str, float]:
    torch.set_num_threads(threads)
    gen = torch.Generator().manual_seed(0)
    params = [torch.randn(k, generator=gen).requires_grad_(True) for k in layers(n)]
    grads = [torch.randn(p.shape, generator=gen) for p in params]
    opt = (torch.optim.Adam(params, lr=1e-3, eps=1e-5, fused=True) if optimizer == "adam"
           else torch.optim.SGD(params, lr=1e-3))
    for p, g in zip(params, grads):  # the first step builds the state (optimizer_step takes step() then)
        p.grad = g
    opt.step()
    for p in params:
        p.grad = None
    evict = np.ones(EVICT_BYTES // 8)
    times: dict[str, list[float]] = {"direct": [], "public": []}

    def public() -> None:
        for p, g in zip(params, grads):
            p.grad = g
        opt.step()
        for p in params:
            p.grad = None

    def direct() -> None:
        with torch.no_grad():  # as the server's Model steps
            optimizer_step(opt, grads)

    ways = {"direct": direct, "public": public}
    for i in range(steps):
        for name in (("direct", "public") if i % 2 == 0 else ("public", "direct")):
            evict += 1.0  # cold caches, as in a round
            t0 = time.perf_counter()
            ways[name]()
            times[name].append(time.perf_counter() - t0)
    return {k: statistics.median(v) * 1e6 for k, v in times.items()}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[9_669, 750_000, 10_000_000])
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--threads", type=int, default=1, help="torch threads (the server steps small models on 1)")
    a = p.parse_args(argv)
    print(f"torch {torch.__version__}, {a.threads} thread(s), {a.steps} steps each way, alternated, caches "
          f"evicted before each step; median us per step")
    print(f"{'optimizer':9} {'parameters':>11} {'direct':>10} {'public':>10} {'public/direct':>14}")
    for optimizer in ("adam", "sgd"):
        for n in a.sizes:
            r = run(n, a.steps if n < 5_000_000 else max(20, a.steps // 10), optimizer, a.threads)
            print(f"{optimizer:9} {n:>11,} {r['direct']:>10.1f} {r['public']:>10.1f} {r['public'] / r['direct']:>14.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
