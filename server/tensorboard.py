"""TensorBoard scalars of a run, one set per closed round (``--tensorboard DIR``).

A round listener (``ParameterServerCore.listeners``) like the round log: it sees
the same ``RoundRecord`` and writes the same numbers as TensorBoard scalars, so
a run can be watched the way CleanRL and Stable-Baselines3 runs are.

Global step = cumulative environment steps at the round's release
(``RoundRecord.env_steps``), the RL convention, so that curves of runs with
different worker counts, epochs or minibatches line up on sample count. The K x M
rounds of one rollout report their new env steps on the first push only, so
they share one step (TensorBoard draws them at the same x); wall time is the
record's release time. Tags:

==============================  =====================================================
``round/reward_mean``           mean reward of the round's pushes (mean episodic return)
``round/loss_mean``             mean loss of the round's pushes
``round/seconds``               round open -> release (``round_seconds``)
``round/barrier_wait``          first push -> release (``duration``)
``round/stragglers``            workers dropped by the barrier timeout in this round
``round/pushes``                pushes folded in the round
``round/env_steps_per_second``  ``round_env_steps / round_seconds``, on rounds that
                                brought new env steps (the later epochs of a rollout
                                bring none)
``weights/<worker index>``      the rule's weight w_i of each push
``ppo/<name>``                  round mean of a PPO diagnostic the workers sent
                                (approx_kl, clipfrac, entropy, explained_variance,
                                grad_norm); other names go to ``metrics/<name>``
==============================  =====================================================
"""

from __future__ import annotations

import os
from typing import Any

#: Diagnostics written under ``ppo/`` (the names the rlps PPO worker pushes).
PPO_NAMES = frozenset({"approx_kl", "clipfrac", "entropy", "explained_variance", "grad_norm"})


class TensorBoardLog:
    """Round listener writing scalars with ``torch.utils.tensorboard``'s ``FileWriter``.

    One event per round holds all of its scalars (``SummaryWriter.add_scalar`` writes one event
    per scalar: 14 per round, each CRC'd in pure Python by tensorboard's record writer on the
    writer thread, which cost the server a quarter of its CPU in a `rlps train` profile). The
    queue to the writer thread is long, so the event loop never waits for the disk."""

    def __init__(self, folder: str | os.PathLike, flush_secs: float = 10.0, max_queue: int = 1000) -> None:
        # Imported here: loading torch.utils.tensorboard costs ~0.13 s on top of torch (measured on a
        # 2-core VM); a server without --tensorboard does not pay it.
        from tensorboard.compat.proto.summary_pb2 import Summary
        from torch.utils.tensorboard.writer import FileWriter

        self.folder = str(folder)
        self._summary = Summary
        self.writer = FileWriter(self.folder, max_queue=max_queue, flush_secs=flush_secs)

    def __call__(self, record: Any) -> None:
        """Write one closed round (a ``RoundRecord``)."""
        values = []

        def scalar(tag: str, value: float) -> None:
            values.append(self._summary.Value(tag=tag, simple_value=float(value)))

        scalar("round/reward_mean", record.reward_mean)
        scalar("round/loss_mean", record.loss_mean)
        scalar("round/seconds", record.round_seconds)
        scalar("round/barrier_wait", record.duration)
        scalar("round/stragglers", len(record.dropped))
        scalar("round/pushes", len(record.workers))
        if record.round_env_steps > 0 and record.round_seconds > 0:
            scalar("round/env_steps_per_second", record.round_env_steps / record.round_seconds)
        for w in record.workers:
            scalar(f"weights/{w['index']}", w["weight"])
        for name, value in sorted(record.metrics.items()):
            scalar(("ppo/" if name in PPO_NAMES else "metrics/") + name, value)
        self.writer.add_summary(self._summary(value=values), int(record.env_steps), float(record.wall))

    def flush(self) -> None:
        self.writer.flush()

    def close(self) -> None:
        """Flush and close the event file (the server's stop)."""
        self.writer.close()
