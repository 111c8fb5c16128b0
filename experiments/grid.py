"""The experiment grid: environments x aggregation rules x network sizes x seeds.

A grid is a list of *blocks*; each block is a cartesian product of some
environments, rules, network sizes and seeds. The union of the blocks is the
set of runs (a run that appears in two blocks is run once). The paper's grid is
not one product (the medium and large networks and the softmax variant were
only tried on LunarLander), hence the blocks.

Every run is one local cluster started as a subprocess::

    rlps train --no-progress --run-dir EXP/runs/<env>/<rule>/<net>/seed<k>
               --env ID [--env-kwargs JSON] --aggregator RULE --seed K
               --workers N --net NET --max-rounds R --max-env-steps S
               --target-reward inf [extra]

A grid comes from a preset (``PRESETS``), from a TOML/YAML/JSON file with the
layout of ``Grid.to_dict()`` (see ``docs/results/grid-example.toml``) or from
command-line flags; ``EXP/experiment.json`` keeps the resolved grid so that a
rerun of ``rlps experiment EXP`` resumes it without repeating the flags.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

from rlps.cli.flags import load_mapping

from .paper import check_rule, default_threshold, rule_flags, rule_order

#: `rlps train` stops early once the mean reward of its last rounds reaches the
#: environment's reward_threshold. The tables need every run to use its whole
#: budget (R̄ is a mean over training, the steps table needs the curve beyond the
#: threshold), so the target is switched off.
NO_TARGET = ["--target-reward", "inf"]
#: The paper's PPO settings, whatever `rlps train`'s own default preset is (a grid's or an
#: environment's train_args may name another preset: the last --preset wins).
PAPER_PRESET = ["--preset", "paper"]
NETS = ("small", "medium", "large")


def net_order(net: str) -> tuple[int, str]:
    return (NETS.index(net), net) if net in NETS else (len(NETS), net)


def safe_name(text: str) -> str:
    """A folder or file name: letters, digits and ``._=-`` only."""
    return re.sub(r"[^A-Za-z0-9._=-]+", "-", text).strip("-") or "x"


def default_label(env_id: str, kwargs: Mapping[str, Any]) -> str:
    """``LunarLander-v3`` + ``{"continuous": true}`` -> ``LunarLander-v3-continuous``.

    A boolean kwarg set to true gives its name, anything else ``name=value``.
    """
    parts = [env_id]
    for k in sorted(kwargs):
        v = kwargs[k]
        parts.append(k if v is True else f"{k}={json.dumps(v) if not isinstance(v, str) else v}")
    return safe_name("-".join(parts))


@dataclass(frozen=True)
class EnvSpec:
    """One environment of a grid with its budget.

    ``label`` names the folder under ``runs/`` and the environment in the
    report. ``max_rounds`` / ``max_env_steps`` are handed to ``rlps train``
    (at least one is required; the run stops at whichever comes first).
    ``threshold`` is the reward of the steps-to-threshold table.
    """

    id: str
    label: str = ""
    kwargs: Mapping[str, Any] = field(default_factory=dict)
    max_rounds: int | None = None
    max_env_steps: int | None = None
    threshold: float | None = None
    train_args: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "kwargs", dict(self.kwargs))
        object.__setattr__(self, "train_args", tuple(self.train_args))
        if not self.label:
            object.__setattr__(self, "label", default_label(self.id, self.kwargs))
        elif safe_name(self.label) != self.label:
            raise ValueError(f"environment label {self.label!r} must be a folder name ([A-Za-z0-9._=-])")
        if self.threshold is None:
            object.__setattr__(self, "threshold", default_threshold(self.id))
        for name in ("max_rounds", "max_env_steps"):
            v = getattr(self, name)
            if v is not None and (not isinstance(v, int) or v <= 0):
                raise ValueError(f"{self.label}: {name} must be a positive integer, got {v!r}")

    def budget_args(self) -> list[str]:
        """Both budgets, explicitly (0 = none): `rlps train` defaults to 2000 rounds,
        which would otherwise cut an env-step budget short."""
        return ["--max-rounds", str(self.max_rounds or 0), "--max-env-steps", str(self.max_env_steps or 0)]

    def budget_text(self) -> str:
        parts = []
        if self.max_rounds is not None:
            parts.append(f"{self.max_rounds} rounds")
        if self.max_env_steps is not None:
            parts.append(f"{self.max_env_steps:,} env steps")
        return " or ".join(parts) or "no budget"

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"id": self.id, "label": self.label}
        if self.kwargs:
            d["kwargs"] = dict(self.kwargs)
        for name in ("max_rounds", "max_env_steps", "threshold"):
            if getattr(self, name) is not None:
                d[name] = getattr(self, name)
        if self.train_args:
            d["train_args"] = list(self.train_args)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "EnvSpec":
        known = {"id", "label", "kwargs", "max_rounds", "max_env_steps", "threshold", "train_args"}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown environment field(s) {sorted(unknown)}; known: {sorted(known)}")
        if "id" not in d:
            raise ValueError(f"environment without an id: {dict(d)}")
        thr = d.get("threshold")
        return cls(
            id=str(d["id"]),
            label=str(d.get("label") or ""),
            kwargs=dict(d.get("kwargs") or {}),
            max_rounds=d.get("max_rounds"),
            max_env_steps=d.get("max_env_steps"),
            threshold=None if thr is None else float(thr),
            train_args=tuple(str(a) for a in d.get("train_args") or ()),
        )


@dataclass(frozen=True)
class Block:
    """A cartesian product of environments (by label), rules, nets and seeds."""

    envs: tuple[str, ...]
    rules: tuple[str, ...]
    nets: tuple[str, ...]
    seeds: tuple[int, ...]

    def to_dict(self) -> dict[str, Any]:
        return {"envs": list(self.envs), "rules": list(self.rules), "nets": list(self.nets), "seeds": list(self.seeds)}


@dataclass(frozen=True)
class RunSpec:
    """One training run of the grid."""

    env: EnvSpec
    rule: str
    net: str
    seed: int
    workers: int
    train_args: tuple[str, ...] = ()

    @property
    def key(self) -> str:
        """``<env>/<rule>/<net>/seed<k>``: the run's folder under ``runs/``."""
        return f"{self.env.label}/{self.rule}/{self.net}/seed{self.seed}"

    def run_dir(self, expdir: Path | str) -> Path:
        return Path(expdir) / "runs" / self.key

    def train_argv(self, expdir: Path | str) -> list[str]:
        """The flags after ``rlps train`` (the run's identity, stored in experiment.json)."""
        argv = ["--no-progress", "--run-dir", str(self.run_dir(expdir)), "--env", self.env.id]
        if self.env.kwargs:
            argv += ["--env-kwargs", json.dumps(dict(self.env.kwargs), sort_keys=True)]
        argv += rule_flags(self.rule) + ["--seed", str(self.seed), "--workers", str(self.workers), "--net", self.net]
        argv += self.env.budget_args() + NO_TARGET + PAPER_PRESET
        argv += list(self.train_args) + list(self.env.train_args)
        return argv


@dataclass
class Grid:
    """A named set of blocks over a set of environments."""

    name: str
    envs: list[EnvSpec]
    blocks: list[Block]
    workers: int = 2
    train_args: tuple[str, ...] = ()
    note: str = ""

    def env(self, label: str) -> EnvSpec:
        for e in self.envs:
            if e.label == label:
                return e
        raise KeyError(label)

    def validate(self) -> None:
        labels = [e.label for e in self.envs]
        if len(set(labels)) != len(labels):
            raise ValueError(f"duplicate environment labels in grid {self.name!r}: {labels}")
        if self.workers < 1:
            raise ValueError("workers must be >= 1")
        for e in self.envs:
            if e.max_rounds is None and e.max_env_steps is None:
                raise ValueError(f"{e.label}: give a budget (max_rounds or max_env_steps)")
        for b in self.blocks:
            for lab in b.envs:
                if lab not in labels:
                    raise ValueError(f"block refers to unknown environment {lab!r}; known: {labels}")
            if not (b.rules and b.nets and b.seeds):
                raise ValueError(f"empty block: {b}")
            for r in b.rules:
                check_rule(r)
            for n in b.nets:
                if not re.fullmatch(r"[a-z0-9][a-z0-9_-]*", n):
                    raise ValueError(f"bad net name {n!r}")

    def runs(self) -> list[RunSpec]:
        """All runs, seed-major: every (env, rule, net) cell gets seed 0 before any gets seed 1.

        That order makes a grid cut off midway balanced: each cell has about
        the same number of finished seeds.
        """
        self.validate()
        seen: dict[str, tuple[tuple, RunSpec]] = {}
        order = 0
        for b in self.blocks:
            for lab in b.envs:
                env = self.env(lab)
                for rule in b.rules:
                    for net in b.nets:
                        order += 1
                        for seed in b.seeds:
                            r = RunSpec(env, rule, net, int(seed), self.workers, tuple(self.train_args))
                            if r.key not in seen:
                                seen[r.key] = ((int(seed), order), r)
        return [r for _, r in sorted(seen.values(), key=lambda t: t[0])]

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"name": self.name, "workers": self.workers}
        if self.note:
            d["note"] = self.note
        if self.train_args:
            d["train_args"] = list(self.train_args)
        d["envs"] = [e.to_dict() for e in self.envs]
        d["blocks"] = [b.to_dict() for b in self.blocks]
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "Grid":
        """Read the file layout. Top-level ``rules``/``nets``/``seeds`` are the
        defaults of every block; with no ``blocks`` one block spans all envs."""
        known = {"name", "workers", "train_args", "envs", "env", "blocks", "block", "rules", "nets", "seeds", "note"}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown grid field(s) {sorted(unknown)}; known: {sorted(known)}")
        envs_raw = d.get("envs", d.get("env"))
        if not envs_raw:
            raise ValueError("a grid needs at least one environment ([[envs]])")
        envs = [EnvSpec.from_dict(e) for e in envs_raw]
        labels = [e.label for e in envs]
        default_rules = d.get("rules")
        default_nets = d.get("nets", ["small"])
        default_seeds = d.get("seeds")
        blocks_raw = d.get("blocks", d.get("block")) or [{}]
        blocks = []
        for b in blocks_raw:
            unknown = set(b) - {"envs", "rules", "nets", "seeds"}
            if unknown:
                raise ValueError(f"unknown block field(s) {sorted(unknown)}")
            rules = b.get("rules", default_rules)
            seeds = b.get("seeds", default_seeds)
            if rules is None or seeds is None:
                raise ValueError("every block needs rules and seeds (in the block or at the top level)")
            blocks.append(
                Block(
                    envs=tuple(b.get("envs", labels)),
                    rules=tuple(_as_list(rules)),
                    nets=tuple(_as_list(b.get("nets", default_nets))),
                    seeds=tuple(parse_seeds(seeds)),
                )
            )
        g = cls(
            name=str(d.get("name", "grid")),
            envs=envs,
            blocks=blocks,
            workers=int(d.get("workers", 2)),
            train_args=tuple(str(a) for a in d.get("train_args") or ()),
            note=str(d.get("note", "")),
        )
        g.validate()
        return g


def _as_list(v: Any) -> list:
    if isinstance(v, str):
        return [s.strip() for s in v.split(",") if s.strip()]
    return list(v)


def parse_seeds(v: Any) -> list[int]:
    """``3`` -> [0, 1, 2]; ``"0,4,7"`` -> [0, 4, 7]; ``"2-5"`` -> [2, 3, 4, 5]; a list as is."""
    if isinstance(v, bool):
        raise ValueError(f"bad seeds {v!r}")
    if isinstance(v, int):
        if v < 1:
            raise ValueError("the number of seeds must be >= 1")
        return list(range(v))
    if isinstance(v, str):
        s = v.strip()
        if re.fullmatch(r"\d+", s):
            return parse_seeds(int(s))
        out: list[int] = []
        for part in s.split(","):
            part = part.strip()
            m = re.fullmatch(r"(\d+)-(\d+)", part)
            if m:
                lo, hi = int(m.group(1)), int(m.group(2))
                if hi < lo:
                    raise ValueError(f"bad seed range {part!r}")
                out += range(lo, hi + 1)
            elif re.fullmatch(r"\d+", part):
                out.append(int(part))
            else:
                raise ValueError(f"bad seeds {v!r}: use N, a,b,c or a-b")
        return sorted(dict.fromkeys(out))
    return sorted(dict.fromkeys(int(x) for x in v))


def parse_env_arg(text: str) -> EnvSpec:
    """``--env ID`` or ``--env 'ID:{"continuous": true}'`` (kwargs as a JSON object)."""
    env_id, sep, rest = text.partition(":")
    kwargs: dict[str, Any] = {}
    if sep:
        try:
            kwargs = json.loads(rest)
        except json.JSONDecodeError as e:
            raise ValueError(f"--env {text!r}: the part after ':' must be a JSON object ({e})") from None
        if not isinstance(kwargs, dict):
            raise ValueError(f"--env {text!r}: the part after ':' must be a JSON object")
    return EnvSpec(id=env_id.strip(), kwargs=kwargs)


def load_grid_file(path: Path | str) -> Grid:
    """A grid from a ``.toml``, ``.yaml``/``.yml`` or ``.json`` file."""
    p = Path(path)
    data = load_mapping(p, "grid")
    if "name" not in data:
        data = {**data, "name": p.stem}
    return Grid.from_dict(data)


# --------------------------------------------------------------------------- presets

PAPER_RULES = ("sum", "avg", "r-weighted", "l-weighted", "fedavg")
LUNAR = EnvSpec(id="LunarLander-v3", label="LunarLander-v3-continuous", kwargs={"continuous": True})


def paper_grid() -> Grid:
    """The paper's Results section: five environments x five rules x 10 seeds on
    the small network; medium and large networks on LunarLander; the softmax
    (normalized) R-Weighted against R-Weighted on LunarLander.

    Budgets are in environment steps. The paper gives its training lengths only
    in its own units, and only for three environments (Table "converge":
    LunarLander 150+, BipedalWalker 1500+; Fig. A3CIMPALA: CartPole 200 update
    steps), without the number of agents, so they cannot be turned into
    environment steps. The budgets below are sample sizes at which a single
    PPO agent has been reported to reach (or pass) the paper's thresholds,
    measured as the mean episodic return of the trained agent: CartPole-v1 500
    after 100 k steps, LunarLanderContinuous 271 after 1 M, BipedalWalker-v3
    213 after 5 M and HalfCheetah 5.8 k after 1 M (rl-baselines3-zoo's
    benchmark table: one run each, tuned hyperparameters, deterministic
    policy). Two budgets rest on figures without a recorded source, not
    measured with rlps: HalfCheetah about 1.4 k after 1 M with untuned
    defaults, HumanoidStandup about 1.1e5 after 8 M. The number of agents is
    not stated in the paper either; 4 workers (h = 4).
    """
    envs = [
        EnvSpec(id="CartPole-v1", max_env_steps=500_000),
        replace(LUNAR, max_env_steps=1_000_000),
        EnvSpec(id="BipedalWalker-v3", max_env_steps=5_000_000),
        EnvSpec(id="HalfCheetah-v5", max_env_steps=3_000_000),
        EnvSpec(id="HumanoidStandup-v5", max_env_steps=8_000_000),
    ]
    seeds = tuple(range(10))
    return Grid(
        name="paper",
        envs=envs,
        workers=4,
        blocks=[
            Block(tuple(e.label for e in envs), PAPER_RULES, ("small",), seeds),
            Block((LUNAR.label,), PAPER_RULES, ("medium", "large"), seeds),
            Block((LUNAR.label,), ("r-weighted-normalized",), ("small",), seeds),
        ],
        note=paper_grid.__doc__ or "",
    )


#: Budgets of the quick preset; see ``quick_grid`` for where they come from.
QUICK_CARTPOLE_STEPS = 100_000
QUICK_LUNAR_STEPS = 250_000
QUICK_LUNAR_SEEDS = 3


def quick_grid() -> Grid:
    """About an hour on 2 cores: CartPole x 5 rules x 10 seeds (100k env steps),
    LunarLander (continuous) x 5 rules x 3 seeds (250k env steps), 2 workers per
    run, one run at a time (2 cores // 2 workers).

    From measured single runs of `rlps train` (Baseline-sum, seed 0, 2 workers,
    defaults otherwise: 10 epochs, 2000-step rollouts) on this 2-core machine
    while other jobs kept its load average at 8-15: CartPole 100k steps 47.7 s
    wall (24.3 s CPU), LunarLander 250k steps 94.5 s wall (72.8 s CPU). Grid:
    50 x 47.7 + 15 x 94.5 = 3,800 s, about 63 min at that load; on an idle
    machine at most the CPU time, 50 x 24.3 + 15 x 72.8 = 2,310 s (39 min).
    `rlps experiment EXP --preset quick --estimate` measures again here.
    Details: docs/results/budgets.md.
    """
    envs = [
        EnvSpec(id="CartPole-v1", max_env_steps=QUICK_CARTPOLE_STEPS),
        replace(LUNAR, max_env_steps=QUICK_LUNAR_STEPS),
    ]
    return Grid(
        name="quick",
        envs=envs,
        workers=2,
        blocks=[
            Block(("CartPole-v1",), PAPER_RULES, ("small",), tuple(range(10))),
            Block((LUNAR.label,), PAPER_RULES, ("small",), tuple(range(QUICK_LUNAR_SEEDS))),
        ],
        note=quick_grid.__doc__ or "",
    )


#: The headline claim's budget: with 2 workers, 600k env steps is about 150 rollouts of
#: 2 x 2000 steps, the paper's "150+" update steps for LunarLander (Table converge).
LL_CLAIM_STEPS = 600_000
ALL_RULES = PAPER_RULES + ("r-weighted-normalized", "l-weighted-normalized")


def ll_claim_grid() -> Grid:
    """The paper's headline claim (L-Weighted at 160 % of Baseline-sum's mean reward on
    LunarLander): LunarLander-v3 continuous, small network, all seven rules, seeds 0-9,
    2 workers, 600k env steps per run (about 150 rollouts: the paper's "150+" update
    steps, Table converge, read as rollouts). See docs/results/budgets.md."""
    return Grid(name="ll-claim", envs=[replace(LUNAR, max_env_steps=LL_CLAIM_STEPS)], workers=2,
                blocks=[Block((LUNAR.label,), ALL_RULES, ("small",), tuple(range(10)))],
                note=ll_claim_grid.__doc__ or "")


def ll_nets_grid() -> Grid:
    """The paper's network-size comparison: LunarLander-v3 continuous with the medium
    (~45k) and large (~750k) networks, sum, r-weighted and l-weighted, seeds 0-4, at the
    ll-claim budget (2 workers, 600k env steps)."""
    return Grid(name="ll-nets", envs=[replace(LUNAR, max_env_steps=LL_CLAIM_STEPS)], workers=2,
                blocks=[Block((LUNAR.label,), ("sum", "r-weighted", "l-weighted"), ("medium", "large"),
                              tuple(range(5)))],
                note=ll_nets_grid.__doc__ or "")


#: Budgets of the ``others`` preset in env steps: the whole block fits about 4 hours on an idle
#: 2-core machine, a third of it per environment (the measured per-env-step costs and the sum:
#: docs/results/budgets.md).
OTHERS_STEPS = {"BipedalWalker-v3": 700_000, "HalfCheetah-v5": 1_800_000, "HumanoidStandup-v5": 600_000}
OTHERS_SEEDS = {"BipedalWalker-v3": 5, "HalfCheetah-v5": 5, "HumanoidStandup-v5": 3}


def others_grid() -> Grid:
    """The paper's other three environments at a budget this machine can afford:
    BipedalWalker-v3, HalfCheetah-v5 and HumanoidStandup-v5, small network, sum, avg,
    r-weighted, l-weighted and fedavg, seeds 0-4 (0-2 on HumanoidStandup), 2 workers.
    The budgets (``OTHERS_STEPS``) come from measured per-env-step costs so that the
    block fits about 4 hours on an idle 2-core machine; they are far below the
    paper's training lengths, and none of the paper's thresholds (200, 2500, 1.3e5)
    is expected to be reached. See docs/results/budgets.md."""
    envs = [EnvSpec(id=e, max_env_steps=OTHERS_STEPS[e]) for e in OTHERS_STEPS]
    return Grid(name="others", envs=envs, workers=2,
                blocks=[Block((e.label,), PAPER_RULES, ("small",), tuple(range(OTHERS_SEEDS[e.id]))) for e in envs],
                note=others_grid.__doc__ or "")


#: The a3c-impala preset's budgets: the same env steps AND the same wall time for every run
#: (the paper normalised A3C and IMPALA "by the amount of time it used to run"); a run stops at
#: whichever comes first. Measured here (2 workers): sync PPO on CartPole uses 100k env steps
#: in about 25-45 s; A3C and IMPALA take about 1,000 env steps per second, so 60 s is their
#: binding budget there. HalfCheetah: 3 seeds, 300 s or 1M env steps.
A3C_IMPALA_BUDGETS = {"CartPole-v1": (100_000, 60), "HalfCheetah-v5": (1_000_000, 300)}


def a3c_impala_grid() -> Grid:
    """The paper's Figure A3CIMPALA and its HalfCheetah remarks: synchronous PPO with
    R-Weighted, L-Weighted and Baseline-sum against A3C and IMPALA (workers of the same
    server in async mode, each push applied with weight 1), 2 workers each. CartPole-v1 with
    10 seeds; HalfCheetah-v5 with Baseline-sum, A3C and IMPALA, 3 seeds. Every run of an
    environment has the same env-step budget and the same wall-time budget
    (``A3C_IMPALA_BUDGETS``), so the report's curves against env steps and against wall time
    compare like with like. The wall-time budget makes the runs depend on the machine's
    speed and load: run it on an idle machine."""
    envs = [EnvSpec(id=e, max_env_steps=steps, train_args=("--max-seconds", str(secs)))
            for e, (steps, secs) in A3C_IMPALA_BUDGETS.items()]
    return Grid(name="a3c-impala", envs=envs, workers=2,
                blocks=[Block(("CartPole-v1",), ("r-weighted", "l-weighted", "sum", "a3c", "impala"), ("small",),
                              tuple(range(10))),
                        Block(("HalfCheetah-v5",), ("sum", "a3c", "impala"), ("small",), tuple(range(3)))],
                note=a3c_impala_grid.__doc__ or "")


PRESETS = {"paper": paper_grid, "quick": quick_grid, "ll-claim": ll_claim_grid, "ll-nets": ll_nets_grid,
           "others": others_grid, "a3c-impala": a3c_impala_grid}


def grid_from_args(
    *,
    preset: str | None = None,
    config: str | None = None,
    envs: Sequence[str] | None = None,
    rules: str | None = None,
    seeds: str | None = None,
    nets: str | None = None,
    workers: int | None = None,
    max_rounds: int | None = None,
    max_env_steps: int | None = None,
    train_args: Sequence[str] | None = None,
) -> Grid | None:
    """The grid the command line describes, or None when it describes none.

    ``--preset``/``--config`` give a base grid that the other flags override
    (``--rules``/``--nets``/``--seeds`` replace those of every block, a budget
    flag replaces the budget of every environment, ``--env`` restricts the base
    grid to those environments); without a base, ``--env`` and ``--rules`` and
    a budget build a one-block grid.
    """
    if preset and config:
        raise ValueError("give --preset or --config, not both")
    base: Grid | None = None
    if preset:
        if preset not in PRESETS:
            raise ValueError(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
        base = PRESETS[preset]()
    elif config:
        base = load_grid_file(config)

    budget = {}
    if max_rounds is not None or max_env_steps is not None:
        budget = {"max_rounds": max_rounds, "max_env_steps": max_env_steps}

    if base is None:
        if not (envs or rules or seeds or nets or max_rounds or max_env_steps):
            return None
        if not envs:
            raise ValueError("a grid from flags needs --env (or use --preset/--config)")
        if not rules:
            raise ValueError("a grid from flags needs --rules")
        env_specs = [replace(parse_env_arg(e), **budget) if budget else parse_env_arg(e) for e in envs]
        g = Grid(
            name="cli",
            envs=env_specs,
            workers=workers or 2,
            train_args=tuple(train_args or ()),
            blocks=[
                Block(
                    tuple(e.label for e in env_specs),
                    tuple(_as_list(rules)),
                    tuple(_as_list(nets or "small")),
                    tuple(parse_seeds(seeds or 1)),
                )
            ],
        )
        g.validate()
        return g

    g = base
    if envs:
        wanted = [parse_env_arg(e) for e in envs]
        keep = []
        for w in wanted:
            match = [e for e in g.envs if e.label == w.label or (e.id == w.id and not w.kwargs)]
            if not match:
                raise ValueError(f"--env {w.label}: not in grid {g.name!r} ({', '.join(e.label for e in g.envs)})")
            keep += [m for m in match if m not in keep]
        labels = {e.label for e in keep}
        blocks = [replace(b, envs=tuple(x for x in b.envs if x in labels)) for b in g.blocks]
        g = replace(g, envs=keep, blocks=[b for b in blocks if b.envs])
    if budget:
        g = replace(g, envs=[replace(e, **budget) for e in g.envs])
    if rules or nets or seeds:
        g = replace(
            g,
            blocks=[
                replace(
                    b,
                    rules=tuple(_as_list(rules)) if rules else b.rules,
                    nets=tuple(_as_list(nets)) if nets else b.nets,
                    seeds=tuple(parse_seeds(seeds)) if seeds else b.seeds,
                )
                for b in g.blocks
            ],
        )
    if workers:
        g = replace(g, workers=workers)
    if train_args:
        g = replace(g, train_args=tuple(g.train_args) + tuple(train_args))
    g.validate()
    return g


def describe(runs: Iterable[RunSpec]) -> str:
    runs = list(runs)
    envs = sorted({r.env.label for r in runs})
    rules = sorted({r.rule for r in runs}, key=rule_order)
    nets = sorted({r.net for r in runs}, key=net_order)
    seeds = sorted({r.seed for r in runs})
    return (
        f"{len(runs)} runs: envs {', '.join(envs)}; rules {', '.join(rules)}; "
        f"nets {', '.join(nets)}; seeds {seeds[0]}..{seeds[-1]} ({len(seeds)})"
        if runs
        else "0 runs"
    )
