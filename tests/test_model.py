"""The server's optimizer step through torch's functional optimizers is optimizer.step() to the bit."""

from __future__ import annotations

import copy

import pytest
import torch

from rlps.server.model import optimizer_step

DTYPES = [torch.float32, torch.float64, torch.float16, torch.bfloat16]


def make(kind: str, dtype: torch.dtype | tuple[torch.dtype, ...], seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    dtypes = dtype if isinstance(dtype, tuple) else (dtype,) * 3
    params = [torch.randn(shape, generator=g).to(d).requires_grad_(True)
              for shape, d in zip(((7, 5), (5,), (3, 2, 2)), dtypes)]
    if kind == "adam":
        opt = torch.optim.Adam(params, lr=5e-3, eps=1e-5, fused=True)
    elif kind == "sgd":
        opt = torch.optim.SGD(params, lr=5e-3)
    else:  # not what the server builds: takes optimizer.step() inside optimizer_step
        opt = torch.optim.SGD(params, lr=5e-3, momentum=0.9)
    return params, opt


def grads(params, step: int):
    g = torch.Generator().manual_seed(100 + step)
    return [(torch.randn(p.shape, generator=g) * (step + 1)).to(p.dtype) for p in params]


def reference_step(params, opt, gs) -> None:
    with torch.no_grad():
        for p, gr in zip(params, gs):
            p.grad = gr
        opt.step()
        opt.zero_grad(set_to_none=True)


def state_bytes(opt) -> list[bytes]:
    out = []
    for st in opt.state.values():
        for k in sorted(st):
            t = st[k]
            out.append(t.detach().contiguous().view(torch.uint8).numpy().tobytes() if t.dim() else
                       t.detach().reshape(1).contiguous().view(torch.uint8).numpy().tobytes())
    return out


def raw(params) -> list[bytes]:
    return [p.detach().contiguous().view(torch.uint8).numpy().tobytes() for p in params]


@pytest.mark.parametrize("dtype", DTYPES + [(torch.float32, torch.float16, torch.float64)], ids=str)
@pytest.mark.parametrize("kind", ["adam", "sgd", "sgd-momentum"])
def test_optimizer_step_matches_optimizer_step_bit_for_bit(kind, dtype):
    ours, ours_opt = make(kind, dtype)
    ref, ref_opt = make(kind, dtype)
    assert raw(ours) == raw(ref)
    for step in range(6):  # the first step creates the state lazily; the later ones take the fast path
        gs = grads(ours, step)
        with torch.no_grad():
            optimizer_step(ours_opt, gs)
        reference_step(ref, ref_opt, gs)
        assert raw(ours) == raw(ref), f"step {step}"
        assert state_bytes(ours_opt) == state_bytes(ref_opt), f"step {step}"
        assert all(p.grad is None for p in ours)
    assert raw(ours) != raw(make(kind, dtype)[0])  # the steps moved the weights


def test_optimizer_step_after_a_restored_state():
    """A checkpoint's optimizer state (load_state_dict replaces the state tensors) is the one stepped."""
    a, a_opt = make("adam", torch.float32)
    for step in range(3):
        reference_step(a, a_opt, grads(a, step))
    b, b_opt = make("adam", torch.float32)
    with torch.no_grad():
        for p, q in zip(b, a):
            p.copy_(q)
    b_opt.load_state_dict(copy.deepcopy(a_opt.state_dict()))  # new tensors, as from a checkpoint file
    for step in range(3, 6):
        gs = grads(a, step)
        reference_step(a, a_opt, gs)
        with torch.no_grad():
            optimizer_step(b_opt, gs)
    assert raw(a) == raw(b)
    assert state_bytes(a_opt) == state_bytes(b_opt)
