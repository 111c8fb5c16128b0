"""Tensors on the wire: specs, byte layout and chunking, shared by client and server.

A set of tensors travels as a list of TensorSpec (name, dtype, shape, role)
followed by the raw little-endian bytes of every tensor, concatenated in spec
order and cut into chunks. Keeping the codec in one module means the client and
the server cannot disagree about offsets or dtypes.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Iterable, Iterator, Mapping, Sequence

import numpy as np

from rlps.tuning import DEFAULT_CHUNK_BYTES, INLINE_PAYLOAD_BYTES  # noqa: F401  (DEFAULT_CHUNK_BYTES: re-exported)
from rlps.v1 import parameter_server_pb2 as pb

#: Hard limit of one data chunk, as written in the .proto (Limits.CHUNK_LIMIT).
CHUNK_LIMIT: int = pb.CHUNK_LIMIT
#: Payloads up to this size travel inside their header on a Session (rlps.tuning).
INLINE_LIMIT: int = INLINE_PAYLOAD_BYTES

_DTYPES: dict[int, np.dtype] = {
    pb.FLOAT32: np.dtype("<f4"),
    pb.FLOAT64: np.dtype("<f8"),
    pb.FLOAT16: np.dtype("<f2"),
}
# NumPy has no bfloat16: it travels as raw 2-byte words and is converted by torch.
_ITEMSIZE: dict[int, int] = {pb.FLOAT32: 4, pb.FLOAT64: 8, pb.FLOAT16: 2, pb.BFLOAT16: 2}
DTYPE_NAMES: dict[int, str] = {
    pb.FLOAT32: "float32",
    pb.FLOAT64: "float64",
    pb.FLOAT16: "float16",
    pb.BFLOAT16: "bfloat16",
}
_BY_NAME: dict[str, int] = {v: k for k, v in DTYPE_NAMES.items()}
ROLE_NAMES: dict[int, str] = {pb.PARAMETER: "parameter", pb.STATISTIC: "statistic"}


@dataclass(frozen=True)
class Spec:
    """One tensor of a layout, in plain Python types."""

    name: str
    dtype: int
    shape: tuple[int, ...]
    role: int = pb.PARAMETER

    @functools.cached_property
    def numel(self) -> int:
        return math.prod(self.shape)

    @functools.cached_property
    def nbytes(self) -> int:
        return self.numel * _ITEMSIZE[self.dtype]

    @property
    def dtype_name(self) -> str:
        return DTYPE_NAMES[self.dtype]

    @property
    def numpy_dtype(self) -> np.dtype:
        """The storage dtype (bfloat16 is stored as uint16 words)."""
        return _DTYPES.get(self.dtype, np.dtype("<u2"))

    def to_proto(self) -> pb.TensorSpec:
        return pb.TensorSpec(name=self.name, dtype=pb.DType.ValueType(self.dtype), shape=self.shape,
                             role=pb.TensorRole.ValueType(self.role))

    @staticmethod
    def from_proto(msg: pb.TensorSpec) -> "Spec":
        return Spec(msg.name, msg.dtype, tuple(int(d) for d in msg.shape), msg.role)


class LayoutError(ValueError):
    """A tensor spec that cannot be used (unknown dtype, negative dimension...)."""


def check_spec(spec: Spec) -> None:
    if not spec.name:
        raise LayoutError("a tensor has an empty name")
    if spec.dtype not in _ITEMSIZE:
        raise LayoutError(f"tensor {spec.name!r}: unsupported dtype {spec.dtype}")
    if any(d < 0 for d in spec.shape):
        raise LayoutError(f"tensor {spec.name!r}: negative dimension in shape {list(spec.shape)}")
    if spec.role not in ROLE_NAMES:
        raise LayoutError(f"tensor {spec.name!r}: unknown role {spec.role}")


def offsets(specs: Sequence[Spec]) -> list[int]:
    """Start offset of every tensor in the concatenated payload, plus the total."""
    out = [0]
    for s in specs:
        out.append(out[-1] + s.nbytes)
    return out


def dtype_of(array: np.ndarray | object) -> int:
    """Wire dtype of a NumPy array or torch tensor."""
    name = str(getattr(array, "dtype", "")).replace("torch.", "")
    if name not in _BY_NAME:
        raise LayoutError(f"unsupported dtype {name!r}: use float32, float64, float16 or bfloat16")
    return _BY_NAME[name]


def to_numpy(value: object) -> np.ndarray:
    """A C-contiguous little-endian NumPy view of a torch tensor or array (no copy when possible)."""
    if hasattr(value, "detach"):  # torch.Tensor, without importing torch here
        t = value.detach().cpu().contiguous()
        if str(t.dtype) == "torch.bfloat16":
            import torch

            return t.view(torch.int16).numpy().view("<u2")
        return t.numpy()
    arr = np.ascontiguousarray(value)
    if arr.dtype.byteorder == ">":
        arr = arr.astype(arr.dtype.newbyteorder("<"))
    return arr


def specs_of(tensors: Mapping[str, object], statistics: Iterable[str] = ()) -> list[Spec]:
    """Specs for a mapping of tensors, in mapping order."""
    stats = set(statistics)
    return [
        Spec(name, dtype_of(t), tuple(int(d) for d in np.shape(to_numpy(t))),
             pb.STATISTIC if name in stats else pb.PARAMETER)
        for name, t in tensors.items()
    ]


def payload_views(specs: Sequence[Spec], tensors: Mapping[str, object]) -> list[memoryview]:
    """Byte views of the tensors in spec order, checked against the specs."""
    views = []
    for s in specs:
        arr = to_numpy(tensors[s.name])
        if arr.nbytes != s.nbytes:
            raise LayoutError(f"tensor {s.name!r} has {arr.nbytes} bytes, spec says {s.nbytes}")
        views.append(arr.data.cast("B"))
    return views


def iter_chunks(views: Sequence[memoryview | bytes],
                chunk_bytes: int = DEFAULT_CHUNK_BYTES) -> Iterator[bytes | memoryview]:
    """Cut the concatenation of `views` into chunks of exactly chunk_bytes (the last shorter).

    Small tensors are packed together so that a model with many tiny tensors
    still travels in a few large messages; a chunk inside one tensor is a
    zero-copy memoryview (encode_chunk copies it once into the message).
    """
    if not 0 < chunk_bytes <= CHUNK_LIMIT:
        raise ValueError(f"chunk_bytes must be in (0, {CHUNK_LIMIT}]")
    pending: list[memoryview] = []
    size = 0
    for view in views:
        view = memoryview(view).cast("B") if not isinstance(view, memoryview) else view
        pos = 0
        while pos < len(view):
            take = min(chunk_bytes - size, len(view) - pos)
            pending.append(view[pos:pos + take])
            size += take
            pos += take
            if size == chunk_bytes:
                yield pending[0] if len(pending) == 1 else b"".join(pending)
                pending, size = [], 0
    if size:
        yield pending[0] if len(pending) == 1 else b"".join(pending)


def split(specs: Sequence[Spec], buffer: bytes | bytearray | memoryview) -> dict[str, np.ndarray]:
    """NumPy views (shaped, no copy) of every tensor in a concatenated payload."""
    offs = offsets(specs)
    return {
        s.name: np.frombuffer(buffer, dtype=s.numpy_dtype, count=s.numel, offset=offs[i]).reshape(s.shape)
        for i, s in enumerate(specs)
    }
