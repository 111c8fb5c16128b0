"""The run's tensor layout: the specs a Join or a push names, parsed and checked.

The first Join (or INITIAL push) that names tensors sets the layout; every later push must
name the same tensors with the same dtypes, shapes and roles. Every push of a run repeats
the same specs, so ``PushLayouts`` keeps the checked specs of the layouts it has seen and
compares a push's field by field with the last one before it parses anything. Refusals are
``errors.InvalidUpdate`` with a reason (invalid_spec, duplicate_tensor, unknown_tensor, ...).
"""

from __future__ import annotations

import collections
import os
from typing import Sequence

from rlps.server import errors
from rlps.v1 import parameter_server_pb2 as pb
from rlps.wire import LayoutError, Spec, check_spec

#: A layout of nbytes holds about this many copies of the model in the server: weights,
#: float64 S0 and S1 (2 x each), two released slots and at least two staging buffers.
COPIES_PER_MODEL = 9
#: Distinct push layouts remembered (a run has one; a few more for pushes in another order).
REMEMBERED_LAYOUTS = 16


def parse_specs(tensors: Sequence[pb.TensorSpec]) -> list[Spec]:
    """The specs as named, each valid, no name twice (in time linear in their number: a Join
    may name any number of tensors)."""
    specs = [Spec.from_proto(t) for t in tensors]
    try:
        for s in specs:
            check_spec(s)
    except LayoutError as e:
        raise errors.InvalidUpdate(str(e), "invalid_spec") from None
    counts = collections.Counter(s.name for s in specs)
    if len(counts) != len(specs):
        dup = sorted(n for n, c in counts.items() if c > 1)
        raise errors.InvalidUpdate(f"duplicate tensor names: {', '.join(dup)}", "duplicate_tensor")
    return specs


def check_fits(specs: list[Spec]) -> None:
    """Refuse a layout this machine cannot hold, before anything is allocated (a Join may
    name any shape; allocating first would fail late or page the host to death)."""
    nbytes = sum(s.nbytes for s in specs)
    try:
        physical = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError):
        return
    if nbytes * COPIES_PER_MODEL > physical:
        raise errors.InvalidUpdate(
            f"a model of {nbytes} bytes needs about {COPIES_PER_MODEL}x that in the server; this machine has "
            f"{physical} bytes of memory", "layout_too_large")


def diff(got: list[Spec], want: list[Spec]) -> str:
    """How a proposed layout differs from the run's, for a refusal's message."""
    g, w = {s.name: s for s in got}, {s.name: s for s in want}
    parts = []
    if g.keys() - w.keys():
        parts.append("unknown " + ", ".join(sorted(g.keys() - w.keys())))
    if w.keys() - g.keys():
        parts.append("missing " + ", ".join(sorted(w.keys() - g.keys())))
    for n in sorted(g.keys() & w.keys()):
        if g[n] != w[n]:
            parts.append(f"{n}: {g[n].dtype_name}{list(g[n].shape)} vs {w[n].dtype_name}{list(w[n].shape)}")
    return "; ".join(parts) or "order"


class PushLayouts:
    """The checked specs of the layouts pushes name, against the run's layout."""

    def __init__(self, run: Sequence[Spec]):
        self.run = {s.name: s for s in run}
        self._accepted: dict[tuple, list[Spec]] = {}
        self._last: tuple[list[pb.TensorSpec], list[Spec]] | None = None

    def check(self, tensors: Sequence[pb.TensorSpec]) -> list[Spec]:
        """The push's specs (in its order), each equal to the run's."""
        last = self._last
        if last is not None and len(last[0]) == len(tensors) and all(a == b for a, b in zip(last[0], tensors)):
            return last[1]  # the same specs as the previous push (compared in C, field by field)
        key = tuple((t.name, t.dtype, tuple(t.shape), t.role) for t in tensors)
        specs = self._accepted.get(key)
        if specs is None:
            specs = self._check_new(tensors)
            if len(self._accepted) < REMEMBERED_LAYOUTS:
                self._accepted[key] = specs
        self._last = ([pb.TensorSpec(name=t.name, dtype=t.dtype, shape=t.shape, role=t.role) for t in tensors],
                      specs)
        return specs

    def _check_new(self, tensors: Sequence[pb.TensorSpec]) -> list[Spec]:
        specs = parse_specs(tensors)
        layout = self.run
        got = {s.name for s in specs}
        unknown = sorted(got - layout.keys())
        if unknown:
            raise errors.InvalidUpdate(f"unknown tensor(s): {', '.join(unknown)}", "unknown_tensor")
        missing = sorted(layout.keys() - got)
        if missing:
            raise errors.InvalidUpdate(f"missing tensor(s): {', '.join(missing)}", "missing_tensor")
        for s in specs:
            want = layout[s.name]
            if s.dtype != want.dtype:
                raise errors.InvalidUpdate(
                    f"tensor {s.name!r}: dtype {s.dtype_name}, the run's is {want.dtype_name}", "wrong_dtype")
            if s.shape != want.shape:
                raise errors.InvalidUpdate(
                    f"tensor {s.name!r}: shape {list(s.shape)}, the run's is {list(want.shape)}", "wrong_shape")
            if s.role != want.role:
                raise errors.InvalidUpdate(f"tensor {s.name!r}: role differs from the run's", "wrong_role")
        return specs
