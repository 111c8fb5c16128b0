"""Reading an experiment folder: the round logs and markers of its runs, nothing else.

Layout (written by ``rlps experiment`` / ``rlps train``)::

    EXP/experiment.json                      the grid (which runs were asked for)
    EXP/runs/<env>/<rule>/<net>/seed<k>/
        rounds.jsonl.gz                      one JSON object per round (docs/round-log.md), packed
                                             once the run finished (rounds.jsonl before; either is read)
        settings.json                        the flags of the run
        done.json                            written when the run stopped; "complete" says whether it finished

A run is used only if it finished by the one rule of ``store.done_state``
(``done.json`` says ``"complete": true``). Any other run folder (no
``done.json``: cut off or still running; or one that says it is not complete:
stopped by a signal, its workers died) is listed as incomplete and left out of
the numbers. A truncated last line of a round log (a run killed while writing)
is ignored.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .grid import EnvSpec
from .paper import ASYNC_METHODS, aggregator_of, default_threshold
from .store import done_state, read_round_text, round_log_path

REQUIRED = ("round", "env_steps", "reward_mean")


@dataclass
class RunLog:
    env: str
    rule: str
    net: str
    seed: int
    path: Path
    done: bool
    rounds: np.ndarray = field(repr=False)
    env_steps: np.ndarray = field(repr=False)
    reward: np.ndarray = field(repr=False)
    time: np.ndarray = field(repr=False)
    settings: dict[str, Any] = field(default_factory=dict, repr=False)
    problems: list[str] = field(default_factory=list)
    why: str = ""  # the done_state reason: why it is (not) finished

    @property
    def key(self) -> str:
        return f"{self.env}/{self.rule}/{self.net}/seed{self.seed}"

    @property
    def n(self) -> int:
        return int(self.reward.size)


@dataclass
class Experiment:
    path: Path
    runs: list[RunLog]
    expected: set[str] | None  # run keys from experiment.json, None without it
    envs: dict[str, EnvSpec]  # by label, from experiment.json or settings.json
    problems: list[str] = field(default_factory=list)

    def complete(self) -> list[RunLog]:
        return [r for r in self.runs if r.done and r.n > 0]

    def incomplete(self) -> list[RunLog]:
        return [r for r in self.runs if not (r.done and r.n > 0)]

    def missing(self) -> list[str]:
        """Expected run keys with no finished run."""
        if self.expected is None:
            return []
        have = {r.key for r in self.complete()}
        return sorted(self.expected - have)

    def threshold(self, env: str) -> float | None:
        spec = self.envs.get(env)
        if spec is not None and spec.threshold is not None:
            return spec.threshold
        return default_threshold(spec.id if spec else env)


def read_round_log(path: Path, name: str | None = None) -> tuple[list[dict[str, Any]], list[str]]:
    """The valid records of a round log, sorted by round, and what was wrong with the others
    (``name``: how the problems call the file, by default its path)."""
    recs: list[dict[str, Any]] = []
    problems: list[str] = []
    name = str(path) if name is None else name
    try:
        lines = read_round_text(path).splitlines()
    except OSError as e:
        return [], [f"{name}: not readable ({e})"]
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            if i == len(lines) - 1:
                problems.append(f"{name}: truncated last line ignored")
            else:
                problems.append(f"{name}:{i + 1}: not JSON, ignored")
            continue
        missing = [k for k in REQUIRED if k not in rec]
        if missing:
            problems.append(f"{name}:{i + 1}: missing {', '.join(missing)}, ignored")
            continue
        if rec["reward_mean"] is None or not np.isfinite(float(rec["reward_mean"])):
            problems.append(f"{name}:{i + 1}: reward_mean {rec['reward_mean']!r}, round ignored")
            continue
        recs.append(rec)
    recs.sort(key=lambda r: int(r["round"]))
    return recs, problems


def episode_rounds(recs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """An asynchronous run's rounds (one per push, with a ``metrics.episodes`` count) reduced to the
    pushes that ended an episode: a push that ended none repeats the previous reward (or 0 before the
    first episode), so counting it would weight each episode by the pushes until the next one ended.
    Synchronous runs (no ``episodes`` metric) are returned as they are."""
    if not any("episodes" in (r.get("metrics") or {}) for r in recs):
        return recs
    return [r for r in recs if (r.get("metrics") or {}).get("episodes", 0) > 0]


def load_run(run_dir: Path, env: str, rule: str, net: str, seed: int, name: str | None = None) -> RunLog:
    """One run folder; ``name`` is how problems call it (the report gives paths relative to the experiment)."""
    problems: list[str] = []
    name = str(run_dir) if name is None else name
    recs: list[dict[str, Any]] = []
    rl = round_log_path(run_dir)
    if rl is not None:
        recs, problems = read_round_log(rl, f"{name}/{rl.name}")
    else:
        problems.append(f"{name}: no rounds.jsonl(.gz)")
    settings: dict[str, Any] = {}
    sp = run_dir / "settings.json"
    if sp.exists():
        try:
            settings = json.loads(sp.read_text())
        except json.JSONDecodeError:
            problems.append(f"{name}/settings.json: not JSON")
    if settings.get("aggregator") not in (None, aggregator_of(rule)):
        problems.append(f"{name}: settings.json says aggregator {settings.get('aggregator')!r}, folder says {rule!r}")
    if rule in ASYNC_METHODS and settings.get("algo") not in (None, rule):
        problems.append(f"{name}: settings.json says algo {settings.get('algo')!r}, folder says {rule!r}")
    recs = episode_rounds(recs)
    done, why = done_state(run_dir)
    return RunLog(
        env=env,
        rule=rule,
        net=net,
        seed=seed,
        path=run_dir,
        done=done,
        rounds=np.array([int(r["round"]) for r in recs], dtype=np.int64),
        env_steps=np.array([float(r["env_steps"]) for r in recs], dtype=np.float64),
        reward=np.array([float(r["reward_mean"]) for r in recs], dtype=np.float64),
        time=np.array([float(r.get("time", np.nan)) for r in recs], dtype=np.float64),
        settings=settings,
        problems=problems,
        why=why,
    )


def load_experiment(expdir: Path | str) -> Experiment:
    exp = Path(expdir)
    if not exp.is_dir():
        raise FileNotFoundError(f"{exp}: no such experiment folder")
    expected: set[str] | None = None
    envs: dict[str, EnvSpec] = {}
    problems: list[str] = []
    ej = exp / "experiment.json"
    if ej.exists():
        data = json.loads(ej.read_text())
        expected = set(data.get("runs", {}))
        for rec in data.get("runs", {}).values():
            spec = EnvSpec.from_dict(rec["env"])
            envs.setdefault(spec.label, spec)
    runs: list[RunLog] = []
    root = exp / "runs"
    if root.is_dir():
        for d in sorted(root.glob("*/*/*/seed*")):
            m = re.fullmatch(r"seed(\d+)", d.name)
            if not d.is_dir() or not m:
                continue
            net, rule, env = d.parent.name, d.parent.parent.name, d.parent.parent.parent.name
            run = load_run(d, env, rule, net, int(m.group(1)), d.relative_to(exp).as_posix())
            runs.append(run)
            problems += run.problems
            if env not in envs and run.settings.get("env"):
                kwargs = run.settings.get("env_kwargs") or {}
                if isinstance(kwargs, str):
                    try:
                        kwargs = json.loads(kwargs)
                    except json.JSONDecodeError:
                        kwargs = {}
                try:
                    envs[env] = EnvSpec(id=str(run.settings["env"]), label=env, kwargs=kwargs)
                except ValueError:
                    pass
    return Experiment(exp, runs, expected, envs, problems)
