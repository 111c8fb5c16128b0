"""The server's model: named tensors, their optimizer, and the released version.

The server knows no network architecture. It holds whatever tensors the first
worker (or a checkpoint) proposed, applies merged gradients with a torch
optimizer, and releases the bytes of each version once (server/released.py) so
that any number of pulls read them without touching the live tensors.
"""

from __future__ import annotations

import contextlib
from typing import Iterator, Mapping, Sequence

import numpy as np
import torch
from torch.optim.adam import adam as _adam
from torch.optim.sgd import sgd as _sgd

from rlps.server.numeric import all_finite
from rlps.server.released import Released, ReleasedStore
from rlps.server.settings import OPTIMIZERS
from rlps.v1 import parameter_server_pb2 as pb
from rlps.wire import Spec

_TORCH_DTYPES = {pb.FLOAT32: torch.float32, pb.FLOAT64: torch.float64,
                 pb.FLOAT16: torch.float16, pb.BFLOAT16: torch.bfloat16}


def to_torch(array: np.ndarray, spec: Spec) -> torch.Tensor:
    """A torch tensor (a copy) of a wire array; bfloat16 arrives as uint16 words."""
    if spec.dtype == pb.BFLOAT16:
        return torch.from_numpy(array.view(np.int16).copy()).view(torch.bfloat16).reshape(spec.shape)
    return torch.from_numpy(np.array(array, copy=True)).reshape(spec.shape)


def wire_bytes(t: torch.Tensor) -> memoryview:
    t = t.detach().contiguous()
    if t.dtype == torch.bfloat16:
        t = t.view(torch.int16)
    return t.numpy().data.cast("B")


class Model:
    """Tensors in layout order, an optimizer over the PARAMETER ones, a version."""

    def __init__(self, optimizer: str = "adam", lr: float = 5e-3, use_shm: bool = False):
        if optimizer not in OPTIMIZERS:
            raise ValueError(f"unknown optimizer {optimizer!r}; choose one of {', '.join(OPTIMIZERS)}")
        self.optimizer_name = optimizer
        self.lr = lr
        self.specs: list[Spec] | None = None
        self.tensors: dict[str, torch.Tensor] = {}
        self.optimizer: torch.optim.Optimizer | None = None
        self.version = 0
        self._nbytes = 0
        self.store = ReleasedStore(use_shm)
        #: Per PARAMETER tensor, the merged update in the tensor's dtype, written in place
        #: by RoundSums.merged_into (float32 for bfloat16 tensors: NumPy has no bfloat16).
        self.update_buffers: dict[str, np.ndarray] = {}
        #: What step() and release() reuse every round: the update buffers as torch tensors
        #: (the same memory) and the tensors' wire bytes (the optimizer updates them in place).
        #: Each torch or NumPy call of a round's close runs with cold caches, many times its
        #: cost in a loop, so the close makes as few as it can.
        self._update_tensors: dict[str, torch.Tensor] = {}
        self._wire: list[memoryview] = []
        #: Half the largest finite value of the PARAMETER tensors' narrowest dtype: a merged
        #: update bounded below it cannot overflow (Model.step's `finite`).
        self.update_limit = 0.0

    @property
    def released(self) -> Released:
        assert self.store.current is not None
        return self.store.current

    @property
    def snapshot(self) -> bytes:
        """A copy of the released bytes (for tests and tools)."""
        return bytes(self.store.current.view) if self.store.current else b""

    @property
    def initialized(self) -> bool:
        return bool(self.tensors)

    @property
    def nbytes(self) -> int:
        return self._nbytes

    def parameters(self) -> list[tuple[Spec, torch.Tensor]]:
        return [(s, self.tensors[s.name]) for s in self.specs or () if s.role == pb.PARAMETER]

    def set_layout(self, specs: Sequence[Spec]) -> None:
        self.specs = list(specs)
        self._nbytes = sum(s.nbytes for s in self.specs)

    def initialize(self, arrays: Mapping[str, np.ndarray], version: int = 0) -> None:
        """Take the first proposal (or a checkpoint) as the weights of `version`."""
        assert self.specs is not None
        self.tensors = {s.name: to_torch(arrays[s.name], s) for s in self.specs}
        params = [t.requires_grad_(True) for s, t in self.parameters()]
        if self.optimizer_name == "adam":
            # eps 1e-5: the setting of the PPO implementations followed here (CleanRL,
            # openai/baselines); Adam's default 1e-8 is less stable with PPO's gradients.
            # fused: torch's one-kernel CPU Adam, several times faster than the default per-tensor
            # loop from the small network to 10M parameters (bench/bench_server.py); deterministic
            # like the default (each element on its own), and for every float dtype.
            self.optimizer = torch.optim.Adam(params, lr=self.lr, eps=1e-5, fused=True)
        else:
            self.optimizer = torch.optim.SGD(params, lr=self.lr)
        self.version = version
        self.update_buffers = {  # filled now so that the first merge does not page-fault
            s.name: np.zeros(s.shape, np.float32 if s.dtype == pb.BFLOAT16 else s.numpy_dtype) + 0
            for s, _ in self.parameters()}
        self._update_tensors = {n: torch.from_numpy(b) for n, b in self.update_buffers.items()}
        self._wire = [wire_bytes(self.tensors[s.name]) for s in self.specs]
        self.update_limit = min((torch.finfo(t.dtype).max / 2 for _, t in self.parameters()), default=0.0)
        self.release()

    def step(self, statistics: Mapping[str, np.ndarray], kind: str,
             update: Mapping[str, np.ndarray] | None = None, finite: bool = False) -> None:
        """Apply one round from `update` (default: `update_buffers`): an optimizer step on
        gradients, or new parameters (FedAvg). STATISTIC tensors always get the round's summed
        increments added. `finite`: the caller has proved the PARAMETER update finite (a
        bound below `update_limit`), so only the statistics are checked here.
        """
        assert self.optimizer is not None
        params = self.parameters()
        with torch.no_grad():
            # Check everything before touching the model: each push was finite, but their
            # sum can still overflow the tensor's dtype (float16).
            if update is None:
                merged = {s.name: _as_dtype(self._update_tensors[s.name], t.dtype) for s, t in params}
            else:
                merged = {s.name: _as_dtype(torch.from_numpy(update[s.name]), t.dtype) for s, t in params}
            incs = {n: torch.from_numpy(np.asarray(v)).to(self.tensors[n].dtype).reshape(self.tensors[n].shape)
                    for n, v in statistics.items()}
            bad = [n for n, u in (*(() if finite else merged.items()), *incs.items()) if not _finite(u)]
            if bad:
                raise FloatingPointError(f"merged update of {', '.join(bad)} is not finite in its dtype")
            if kind == "gradient":
                optimizer_step(self.optimizer, [merged[s.name] for s, _ in params])
            else:
                for spec, t in params:
                    t.copy_(merged[spec.name])
            for name, inc in incs.items():
                self.tensors[name].add_(inc)
        self.version += 1

    def release(self) -> Released:
        """Freeze the current tensors as the bytes every pull of this version reads."""
        assert self.specs is not None
        return self.store.write(self.version, self.specs, self._wire)


def optimizer_step(optimizer: torch.optim.Optimizer, grads: Sequence[torch.Tensor]) -> None:
    """One step of `optimizer` (one param group) on `grads`, in the group's order.

    Once the state exists, the kernels Optimizer.step would reach are called with exactly
    the arguments it would pass them, so the bits are the same (tests/test_model.py checks
    that against optimizer.step): a fused Adam whose parameters share one dtype calls
    torch's fused kernel itself (the step count, then _fused_adam_, as torch.optim.adam's
    _fused_adam does), plain SGD adds -lr * grad in place (as its single-tensor loop does
    on the CPU); other Adam and SGD settings go through torch's functional optimizers. What
    is skipped is the Python around the kernels (profiler hooks, the grad-mode switch, the
    lists rebuilt from .grad, the grouping by dtype), which on a small network's round, run
    once with cold caches, costs more than the kernel. The first step (lazy state), amsgrad,
    momentum and anything else take optimizer.step()."""
    (group,) = optimizer.param_groups
    params = group["params"]
    if type(optimizer) is torch.optim.Adam and not group["amsgrad"]:
        states = [optimizer.state.get(p) or {} for p in params]
        if all(states):
            beta1, beta2 = group["betas"]
            exp_avgs, exp_avg_sqs = [st["exp_avg"] for st in states], [st["exp_avg_sq"] for st in states]
            steps = [st["step"] for st in states]
            if group["fused"] and _one_cpu_dtype(params) and not isinstance(group["lr"], torch.Tensor):
                torch._foreach_add_(steps, 1)
                kernel = torch._fused_adamw_ if group["decoupled_weight_decay"] else torch._fused_adam_
                kernel(params, list(grads), exp_avgs, exp_avg_sqs, [], steps, amsgrad=False, lr=group["lr"],
                       beta1=beta1, beta2=beta2, weight_decay=group["weight_decay"], eps=group["eps"],
                       maximize=group["maximize"], grad_scale=None, found_inf=None)
                return
            _adam(params, list(grads), exp_avgs, exp_avg_sqs, [], steps, amsgrad=False, has_complex=False,
                  beta1=beta1, beta2=beta2, lr=group["lr"], weight_decay=group["weight_decay"], eps=group["eps"],
                  maximize=group["maximize"], foreach=group["foreach"], capturable=group["capturable"],
                  differentiable=group["differentiable"], fused=group["fused"], grad_scale=None, found_inf=None,
                  decoupled_weight_decay=group["decoupled_weight_decay"])
            return
    if type(optimizer) is torch.optim.SGD and group["momentum"] == 0:
        if (not group["fused"] and not group["foreach"] and group["weight_decay"] == 0 and not group["maximize"]
                and not isinstance(group["lr"], torch.Tensor) and _one_cpu_dtype(params)):
            for p, g in zip(params, grads):
                p.add_(g, alpha=-group["lr"])
            return
        _sgd(params, list(grads), [None] * len(params), weight_decay=group["weight_decay"], momentum=0.0,
             lr=group["lr"], dampening=group["dampening"], nesterov=group["nesterov"], maximize=group["maximize"],
             has_sparse_grad=False, foreach=group["foreach"], fused=group["fused"], grad_scale=None, found_inf=None)
        return
    for p, g in zip(params, grads):
        p.grad = g
    optimizer.step()
    for p in params:
        p.grad = None


def _as_dtype(t: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """t in `dtype`: itself when it is already (a call through torch's dispatcher saved per round)."""
    return t if t.dtype == dtype else t.to(dtype)


def _one_cpu_dtype(params: Sequence[torch.Tensor]) -> bool:
    """All on the CPU in one dtype: what torch would group into one call of its kernel."""
    return bool(params) and all(p.device.type == "cpu" and p.dtype == params[0].dtype for p in params)


@contextlib.contextmanager
def torch_threads(n: int | None) -> Iterator[None]:
    """torch's intra-op threads set to n for the block (None: unchanged). A small model's step
    on one thread: with the other core busy (the workers), torch's two-thread team waits for
    it (rlps.tuning.ONE_THREAD_STEP_BYTES)."""
    if n is None or n == torch.get_num_threads():
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def warm_up(optimizer: str) -> None:
    """Build and step a throwaway optimizer once, so that torch's lazy imports happen now."""
    m = Model(optimizer)
    spec = Spec("warm_up", pb.FLOAT32, (1,))
    m.set_layout([spec])
    m.initialize({"warm_up": np.zeros(1, np.float32)})
    m.update_buffers["warm_up"][:] = 0.0
    m.step({}, "gradient")
    m.store.close()


def _finite(t: torch.Tensor) -> bool:
    if t.dtype == torch.bfloat16:
        return bool(torch.isfinite(t.sum(dtype=torch.float32)) or torch.isfinite(t).all())
    return all_finite(t.numpy())
