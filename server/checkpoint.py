"""Checkpoints: safetensors files (no pickle), written atomically.

One file per saved version, `ckpt-<version:012d>.safetensors`, holding
  param/<name>       the tensors of the layout (PARAMETER and STATISTIC),
  optim/<i>/<key>    the optimizer's per-parameter state (Adam moments, step),
and in the safetensors metadata (strings): the version, the layout, the
optimizer's param_groups and the run's settings as JSON.

Writing: bytes to `<name>.tmp` in the same folder, fsync, rename over the final
name, fsync the folder. A crash leaves either the old set of files or the new
one, never a torn file. The newest `keep` checkpoints are kept.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import time
from pathlib import Path

import torch
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from rlps.wire import Spec

_NAME = re.compile(r"^ckpt-(\d{12})\.safetensors$")
FORMAT = "rlps-checkpoint-1"


def encode(core) -> bytes:
    """Serialise the core's model, optimizer and settings (call between rounds)."""
    model = core.model
    rounds, env_steps = core.checkpoint_counters
    tensors: dict[str, torch.Tensor] = {f"param/{n}": t.detach().clone() for n, t in model.tensors.items()}
    state = model.optimizer.state_dict()
    for i, entry in state["state"].items():
        for key, value in entry.items():
            if torch.is_tensor(value):
                tensors[f"optim/{i}/{key}"] = value.detach().clone().reshape(value.shape)
    meta = {
        "format": FORMAT,
        "version": str(model.version),
        "optimizer": model.optimizer_name,
        "param_groups": json.dumps(state["param_groups"]),
        "layout": json.dumps([[s.name, s.dtype, list(s.shape), s.role] for s in model.specs]),
        "settings": json.dumps(dataclasses.asdict(core.settings)),
        "rounds_completed": str(rounds),
        "env_steps": str(env_steps),
        # async mode: the scores the score-weighted rules weigh the next push against
        "async_window": json.dumps(list(core.policy.window)),
    }
    return st_save(tensors, metadata=meta)


def write_atomic(directory: str | os.PathLike, version: int, blob: bytes, keep: int = 3) -> Path:
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    final = d / f"ckpt-{version:012d}.safetensors"
    tmp = final.with_suffix(".safetensors.tmp")
    with open(tmp, "wb") as f:
        f.write(blob)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, final)
    fd = os.open(d, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
    for old in list_checkpoints(d)[:-keep]:
        old.unlink(missing_ok=True)
    return final


def list_checkpoints(directory: str | os.PathLike) -> list[Path]:
    d = Path(directory)
    if not d.is_dir():
        return []
    return sorted(p for p in d.iterdir() if _NAME.match(p.name))


def latest(directory: str | os.PathLike) -> Path | None:
    found = list_checkpoints(directory)
    return found[-1] if found else None


def restore(core, path: str | os.PathLike) -> None:
    """Load a checkpoint into a fresh core: weights, optimizer state, version, the async score window."""
    blob = Path(path).read_bytes()
    from safetensors import safe_open  # metadata without a second parse of the tensors

    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata() or {}
    if meta.get("format") != FORMAT:
        raise ValueError(f"{path}: not an rlps checkpoint (format {meta.get('format')!r})")
    tensors = st_load(blob)
    specs = [Spec(n, int(d), tuple(shape), int(r)) for n, d, shape, r in json.loads(meta["layout"])]
    core.set_layout(specs)
    arrays = {}
    for s in specs:
        t = tensors[f"param/{s.name}"]
        arrays[s.name] = (t.view(torch.int16).numpy().view("<u2") if t.dtype == torch.bfloat16 else t.numpy())
    core.model.initialize(arrays, version=int(meta["version"]))
    if meta.get("optimizer") == core.model.optimizer_name:
        state: dict[int, dict] = {}
        for key, value in tensors.items():
            if key.startswith("optim/"):
                _, i, name = key.split("/", 2)
                state.setdefault(int(i), {})[name] = value
        groups = json.loads(meta["param_groups"])
        for g in groups:  # the learning rate of this run wins over the checkpoint's
            g["lr"] = core.model.lr
        core.model.optimizer.load_state_dict({"state": state, "param_groups": groups})
    core.rounds_completed = int(meta.get("rounds_completed", 0))
    core.env_steps = int(meta.get("env_steps", 0))
    core.policy.window.extend(float(x) for x in json.loads(meta.get("async_window", "[]")))  # older checkpoints: none
    core.model.release()


class Checkpointer:
    """Saves every `interval` rounds; encoding happens between rounds, the write off the loop."""

    def __init__(self, directory: str | os.PathLike, interval: int = 10, keep: int = 3):
        self.directory = Path(directory)
        self.interval = max(1, interval)
        self.keep = keep
        self.last_path: Path | None = None

    def __call__(self, core):
        if core.model.version % self.interval:
            return None
        return self.job(core)

    def job(self, core):
        blob, version = encode(core), core.model.version

        def write() -> None:
            t0 = time.monotonic()
            self.last_path = write_atomic(self.directory, version, blob, self.keep)
            core.metrics.checkpoint_seconds.observe(time.monotonic() - t0)
        return write

    def save_now(self, core) -> Path:
        self.last_path = write_atomic(self.directory, core.model.version, encode(core), self.keep)
        return self.last_path

