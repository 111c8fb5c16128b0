"""Training presets: the paper's settings, and tuned ones per environment family.

``--preset paper`` is the paper's PPO (Methods): one environment per worker, rollouts of
at least 2 episodes and 2,000 steps, K = 10 full-batch epochs, the server's Adam at 5e-3.
``rlps experiment``'s grids use it, so their runs stay what they were.

``--preset tuned`` (``rlps train``'s default) picks the family of ``--env`` below. Each
starts from the RL Baselines3 Zoo's published PPO hyperparameters (``hyperparams/ppo.yml``
of DLR-RM/rl-baselines3-zoo at commit 22e3ff2) and maps them onto this
design: the run steps ``envs`` environments for ``n_steps`` each (the rollout), every
minibatch is one round at the barrier, and ``rlps train --workers k`` splits the
environments and the rollout over the k workers (``Preset.split``), each worker cutting
its share into minibatches of the preset's size.
Where a row differs from the Zoo it says so and why (measured with ``rlps train``).

The tuned presets are PPO's: ``--algo a3c|impala`` with ``--preset tuned`` takes the paper's
settings, which those algorithms were tested with.

A preset sets flag defaults only: a flag on the command line, in ``--config`` or in
``RLPS_<FLAG>`` wins. ``rlps train --help`` prints ``table()``.

This module imports nothing heavy: ``rlps train --help`` shows the table without torch.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

ZOO = "RL Zoo hyperparams/ppo.yml"


@dataclass(frozen=True)
class Preset:
    """Flag defaults (dest -> value) for one family of environments."""

    family: str
    prefixes: tuple[str, ...]      # env ids starting with one of these belong to the family
    source: str                    # where the values come from
    values: Mapping[str, Any]

    def split(self, workers: int, envs: int | None = None) -> dict[str, Any]:
        """The values for one of ``workers`` workers. A tuned preset's environments and rollout
        steps are the run's: k workers share them (each steps envs/k environments, or
        ``envs`` when that is given, for the preset's steps each), and each cuts its share
        into minibatches of the preset's size, or takes it whole when it is smaller
        (CartPole's full batch). So more workers collect the same rollout k times faster,
        and a round merges the preset's batch (full-batch presets) or k of its minibatches
        (half the rounds a rollout with 2 workers). The paper's rollout rule is per worker
        (each at least 2 episodes and 2,000 steps), as in the paper."""
        v = dict(self.values)
        if v["min_episodes"] == 0:
            steps, batch = v["min_steps"] // v["envs"], v["min_steps"] // v["minibatches"]
            n = int(envs) if envs else max(1, v["envs"] // max(1, int(workers)))
            v.update(envs=n, min_steps=n * steps, minibatches=max(1, n * steps // batch))
        return v

    def rollout(self) -> str:
        v = self.values
        return f"{v['envs']} x {v['min_steps'] // v['envs']}"


#: The paper's settings (what the flags' own defaults are).
PAPER = Preset("paper", (), "the paper, Methods; tuned for CartPole with K=10 full-batch epochs", {
    "envs": 1, "min_steps": 2000, "min_episodes": 2, "epochs": 10, "minibatches": 1, "lr": 5e-3,
    "gamma": 0.99, "gae_lambda": 0.95, "ent_coef": 0.0, "clip_coef": 0.2, "obs_norm": "auto",
})

#: Tuned families; the first whose prefix matches the env id wins, the last is the fallback.
TUNED: tuple[Preset, ...] = (
    Preset("cartpole", ("CartPole",),
           f"{ZOO} CartPole-v1 (8 envs x 32 steps, gamma 0.98, lambda 0.8); 16 envs, 5 epochs and a constant "
           "lr 3e-3 in place of 20 epochs at lr 1e-3 falling to 0: a third of the rounds to solve (local PPO, "
           "seeds 1-5: median 425 updates against 1,260-2,400 for the Zoo's settings on seeds 1-3)",
           {"envs": 16, "min_steps": 16 * 32, "min_episodes": 0, "epochs": 5, "minibatches": 1, "lr": 3e-3,
            "gamma": 0.98, "gae_lambda": 0.8, "ent_coef": 0.0, "clip_coef": 0.2, "obs_norm": "off"}),
    Preset("lunarlander", ("LunarLander",),
           f"{ZOO} LunarLanderContinuous-v3 (16 envs x 1024 steps, batch 64, 4 epochs, lr 3e-4, gamma 0.999, "
           "lambda 0.98, entropy 0.01)",
           {"envs": 16, "min_steps": 16 * 1024, "min_episodes": 0, "epochs": 4, "minibatches": 256, "lr": 3e-4,
            "gamma": 0.999, "gae_lambda": 0.98, "ent_coef": 0.01, "clip_coef": 0.2, "obs_norm": "off"}),
    Preset("bipedalwalker", ("BipedalWalker",),
           f"{ZOO} BipedalWalker-v3 (32 envs x 2048 steps, batch 64, 10 epochs, lr 3e-4, gamma 0.999, clip 0.18, "
           "observations normalised); 16 envs x 1024 and batch 256: a quarter of the rounds a rollout",
           {"envs": 16, "min_steps": 16 * 1024, "min_episodes": 0, "epochs": 10, "minibatches": 64, "lr": 3e-4,
            "gamma": 0.999, "gae_lambda": 0.95, "ent_coef": 0.0, "clip_coef": 0.18, "obs_norm": "on"}),
    Preset("mujoco", ("HalfCheetah", "Hopper", "Walker2d", "Ant", "Humanoid", "Swimmer", "Reacher",
                      "InvertedPendulum", "InvertedDoublePendulum", "Pusher"),
           f"{ZOO} defaults for MuJoCo (SB3's PPO defaults: 2048 steps, batch 64, 10 epochs, lr 3e-4, "
           "observations normalised), as 8 envs x 256 steps",
           {"envs": 8, "min_steps": 8 * 256, "min_episodes": 0, "epochs": 10, "minibatches": 32, "lr": 3e-4,
            "gamma": 0.99, "gae_lambda": 0.95, "ent_coef": 0.0, "clip_coef": 0.2, "obs_norm": "on"}),
    Preset("default", ("",),
           "Stable-Baselines3's PPO defaults (2048 steps, batch 64, 10 epochs, lr 3e-4), as 8 envs x 256 steps",
           {"envs": 8, "min_steps": 8 * 256, "min_episodes": 0, "epochs": 10, "minibatches": 32, "lr": 3e-4,
            "gamma": 0.99, "gae_lambda": 0.95, "ent_coef": 0.0, "clip_coef": 0.2, "obs_norm": "auto"}),
)

#: ``--preset`` choices: the paper's, the tuned family of --env, or a family by name.
NAMES = ("paper", "tuned", *(p.family for p in TUNED))


def resolve(name: str, env_id: str) -> Preset:
    """The preset ``--preset name`` means for ``--env env_id``."""
    if name == "paper":
        return PAPER
    if name == "tuned":
        bare = env_id.split(":")[-1]  # 'module:Id'
        return next(p for p in TUNED if bare.startswith(p.prefixes))
    for p in TUNED:
        if p.family == name:
            return p
    raise ValueError(f"unknown preset {name!r}; choose one of {', '.join(NAMES)}")


def table() -> str:
    """The presets as a plain-text table (``rlps train --help``, docs/presets.md)."""
    cols = ("family", "envs x steps", "minibatches", "epochs", "lr", "gamma", "lambda", "ent", "clip", "obs-norm")
    rows = [(p.family, p.rollout() if p.values["min_episodes"] == 0 else "1, >= 2 episodes and 2000 steps",
             str(p.values["minibatches"]), str(p.values["epochs"]), f"{p.values['lr']:g}", f"{p.values['gamma']:g}",
             f"{p.values['gae_lambda']:g}", f"{p.values['ent_coef']:g}", f"{p.values['clip_coef']:g}",
             str(p.values["obs_norm"])) for p in (PAPER, *TUNED)]
    widths = [max(len(c), *(len(r[i]) for r in rows)) for i, c in enumerate(cols)]
    line = lambda cells: "  ".join(c.ljust(w) for c, w in zip(cells, widths)).rstrip()  # noqa: E731
    out = [line(cols), line(["-" * w for w in widths]), *map(line, rows), ""]
    out += [f"{p.family}: {p.source}" for p in (PAPER, *TUNED)]
    return "\n".join(out)
