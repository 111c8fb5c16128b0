"""`rlps train`: a parameter server and N worker processes on this machine, trained to a target.

The server runs in this process (its own event-loop thread) so that every
closed round reaches the progress view and the stop rule directly; the workers
are ordinary `rlps worker` processes, exactly as in a cluster. The run folder
`runs/<name>/` receives:

    settings.json      every flag of the run
    rounds.jsonl       one line per round (docs/round-log.md)
    checkpoints/       the server's checkpoints (safetensors)
    final.safetensors  the last weights, optimizer state and settings
    reward_curve.png   mean reward per round against environment steps
    done.json          why and when the run stopped (written last): round, env steps and
                       running reward at the stop; rounds_applied, the last version
                       applied (rounds can close while the workers stop)
    tb/                TensorBoard event files (--tensorboard; '' or --no-tensorboard: none)
    worker-<i>.log     each worker's output

    evals.jsonl        --eval-every: one line per evaluation (env_steps, round, version, wall: the
                       time it started, eval_seconds, mean, std, returns), and one line
                       {"kind": "train10", ...} when the mean of the last 10 finished training
                       episodes first reaches the target

Stop rule (`--stop-rule`): train, the mean of `reward_mean` over the last `--target-window`
rollouts (rounds that carry new environment steps; with a3c/impala, pushes that finished an
episode) reaches `--target-reward` (default: the environment's reward_threshold, 475 for
CartPole-v1); eval, an evaluation's mean reaches it; both, an evaluation has reached it and
so has the mean of the last 10 training episodes. A budget (`--max-rounds`,
`--max-env-steps`, `--max-seconds`) stops the run too. An evaluation pauses the run (it
runs on the server's loop before the round's weights are released), and its time is
reported apart (done.json's eval_seconds), as an evaluation callback pauses a
single-process learner.

The last 10 training episodes: each push of a rollout's first round says how many episodes
the rollout finished ("episodes") and their mean return (the push's reward); the mean is
taken over the latest rollouts that add up to at least 10 episodes.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import json
import os
import shutil
import signal
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING

from rlps.cli import flags
from rlps.cli.flags import NO_TARGET, CommandError
from rlps.cli.procs import stop_processes
from rlps.server.cli import settings_from
from rlps.server.settings import ServerConfig

if TYPE_CHECKING:
    from rlps.server.app import ServerHandle
    from rlps.server.core import RoundRecord


def _worker_cli():
    from rlps.worker import cli as worker_cli  # imports gymnasium: only when training

    return worker_cli


def groups() -> tuple[flags.Group, ...]:
    """The flag groups of `rlps train`: the run, its server's (with TRAIN_DEFAULTS), and the
    worker training flags it hands to every worker."""
    return (flags.RUN, *flags.TRAIN_SERVER, flags.worker_training())


def add_arguments(p: argparse.ArgumentParser) -> None:
    from rlps.worker.presets import table

    for g in groups():
        g.add(p, overrides=flags.TRAIN_DEFAULTS)
    p.formatter_class = flags.HelpFormatter
    p.epilog = "presets (--preset tuned: the family of --env):\n\n" + table()


def prepare(p: argparse.ArgumentParser, argv: list[str]) -> None:
    """--preset and --config FILE: their values become the defaults under the command line."""
    flags.preset_defaults(p, argv, flags.by_dest(groups()))


def resolve_mode(args: argparse.Namespace) -> None:
    """The server's --mode follows the workers' --algo unless given: a3c and impala push once per
    segment with no barrier, so they need async; ppo defaults to sync (async PPO works too)."""
    from rlps.worker.config import ASYNC_ALGOS

    algo = getattr(args, "algo", "ppo")
    if getattr(args, "mode", None) is None:
        args.mode = "async" if algo in ASYNC_ALGOS else "sync"
    elif args.mode == "sync" and algo in ASYNC_ALGOS:
        raise flags.UsageError(f"--algo {algo} pushes once per segment with no barrier: it needs --mode async "
                               "(the default for it), not --mode sync")


def check(args: argparse.Namespace) -> None:
    """Everything that can be wrong with the flags, before the server or a worker starts."""
    resolve_mode(args)
    if args.stop_rule != "train" and not args.eval_every:
        raise flags.UsageError(f"--stop-rule {args.stop_rule} checks evaluations: give --eval-every N")
    settings_from(args)
    worker_cli = _worker_cli()
    worker_cli.ppo_config_from_args(args)
    worker_cli.check_env(args.env, worker_cli.parse_env_kwargs(args.env_kwargs))


def worker_argv(args: argparse.Namespace) -> list[str]:
    """The worker training flags of this run, as `rlps worker` arguments."""
    out: list[str] = []
    for f in flags.worker_training().flags:
        value = getattr(args, f.dest, None)
        if value is None:
            continue
        if f.is_bool:
            out.append(f.flag if value else "--no-" + f.flag[2:])
        else:
            out += [f.flag, str(value)]
    return out


def default_target(env_id: str, env_kwargs: str) -> float | None:
    import gymnasium as gym

    spec = gym.spec(env_id)
    return spec.reward_threshold


class Run:
    """One local training run: server thread, worker processes, stop rule, run folder."""

    def __init__(self, args: argparse.Namespace):
        resolve_mode(args)
        self.args = args
        stamp = time.strftime("%Y%m%d-%H%M%S")
        self.name = args.name or f"{args.env}-{args.aggregator}-seed{args.seed}-{stamp}"
        self.dir = Path(args.run_dir or Path("runs") / self.name)
        tb = args.tensorboard  # '' (--no-tensorboard): off
        self.tensorboard = str(self.dir / "tb") if tb == flags.TB_IN_RUN_DIR else (tb or None)
        if args.target_reward == NO_TARGET:
            self.target = None
        elif args.target_reward is not None:
            self.target = args.target_reward
        else:
            self.target = default_target(args.env, args.env_kwargs)
        self.recent: collections.deque[float] = collections.deque(maxlen=max(1, args.target_window))
        self.stop = threading.Event()
        self.reason = ""
        self.last: RoundRecord | None = None  # the last round applied (rounds close while workers stop)
        self.verdict: tuple[RoundRecord | None, float | None, float] | None = None  # at the stop
        self.t0 = time.monotonic()
        self.procs: list[subprocess.Popen] = []
        self.progress = None
        self.task = None
        self.core = None
        self.evaluator = None
        self.next_eval = args.eval_every
        self.eval_seconds = 0.0
        self.eval_mean: float | None = None
        self.hit = {"eval": False, "train10": False}
        self.episodes: collections.deque[tuple[float, float]] = collections.deque()  # (mean return, count)

    # ------------------------------------------------------------ round events
    def on_round(self, r: RoundRecord) -> None:
        self.last = r
        if self.stop.is_set():  # applied while the workers stop: logged, but the verdict stands
            return
        # One entry per rollout, not per epoch; a3c/impala push per segment and say how many
        # episodes ended in it ("episodes"): a push that finished none repeats the last reward.
        fresh = r.metrics["episodes"] > 0 if "episodes" in r.metrics else r.round_env_steps > 0
        if fresh or not self.recent:
            self.recent.append(r.reward_mean)
        running = sum(self.recent) / len(self.recent)
        a = self.args
        self._count_episodes(r)
        if self.evaluator is not None and r.env_steps >= self.next_eval:
            self._evaluate(r)
        if self.target is not None and self._reached(running):
            self.finish(self._target_reason(running))
        elif a.max_rounds and r.version >= a.max_rounds:
            self.finish(f"round budget {a.max_rounds} used")
        elif a.max_env_steps and r.env_steps >= a.max_env_steps:
            self.finish(f"env-step budget {a.max_env_steps} used")
        if self.progress is not None:
            elapsed = time.monotonic() - self.t0
            self.progress.update(self.task, completed=self._fraction(r, elapsed), round=r.round, version=r.version,
                                 reward=r.reward_mean, running=running, sps=r.env_steps / max(elapsed, 1e-9),
                                 steps=r.env_steps, eval=self._eval_text())

    def _count_episodes(self, r: RoundRecord) -> None:
        """The last-10-episodes mean: record each fresh push's episode count and mean return."""
        for w in r.workers:
            n = float(w.get("metrics", {}).get("episodes", 0.0))
            if n > 0 and (w["env_steps"] > 0 or self.args.algo != "ppo"):
                self.episodes.append((float(w["reward"]), n))
        while len(self.episodes) > 1 and sum(n for _, n in list(self.episodes)[1:]) >= 10:
            self.episodes.popleft()
        total = sum(n for _, n in self.episodes)
        if (self.target is not None and not self.hit["train10"] and total >= 10
                and sum(m * n for m, n in self.episodes) / total >= self.target):
            self.hit["train10"] = True
            self._log_eval({"kind": "train10", "env_steps": r.env_steps, "round": r.round, "version": r.version,
                            "wall": time.time(), "mean": sum(m * n for m, n in self.episodes) / total})

    def _evaluate(self, r: RoundRecord) -> None:
        """Play the evaluation episodes with this round's weights; the run waits meanwhile."""
        t0 = time.time()
        returns = self.evaluator({k: v.detach().numpy() for k, v in self.core.model.tensors.items()})
        seconds = time.time() - t0
        self.eval_seconds += seconds
        every = self.args.eval_every
        self.next_eval = (r.env_steps // every + 1) * every
        self.eval_mean, std = statistics.fmean(returns), statistics.pstdev(returns)
        if self.target is not None and self.eval_mean >= self.target:
            self.hit["eval"] = True
        self._log_eval({"env_steps": r.env_steps, "round": r.round, "version": r.version, "wall": t0,
                        "eval_seconds": seconds, "mean": self.eval_mean, "std": std, "returns": returns})

    def _log_eval(self, line: dict) -> None:
        with open(self.dir / "evals.jsonl", "a") as f:
            f.write(json.dumps(line) + "\n")

    def _reached(self, running: float) -> bool:
        rule = self.args.stop_rule
        if rule == "eval":
            return self.hit["eval"]
        if rule == "both":
            return self.hit["eval"] and self.hit["train10"]
        return len(self.recent) == self.recent.maxlen and running >= self.target

    def _target_reason(self, running: float) -> str:
        rule = self.args.stop_rule
        if rule == "eval":
            return f"target reward {self.target:g} reached by an evaluation (mean {self.eval_mean:.1f})"
        if rule == "both":
            return f"target reward {self.target:g} reached by an evaluation and by the last 10 training episodes"
        return f"target reward {self.target:g} reached (mean {running:.1f} over {len(self.recent)} rollouts)"

    def _eval_text(self) -> str:
        return "" if self.eval_mean is None else f"eval {self.eval_mean:7.1f}"

    def _fraction(self, r: RoundRecord, elapsed: float) -> float:
        """Share of the tightest budget used, for the bar and its time-left estimate."""
        a = self.args
        parts = [r.version / a.max_rounds if a.max_rounds else 0.0,
                 r.env_steps / a.max_env_steps if a.max_env_steps else 0.0,
                 elapsed / a.max_seconds if a.max_seconds else 0.0]
        return min(1.0, max(parts)) * 1000

    def finish(self, reason: str) -> None:
        """Fix the verdict once: the round, running reward and time at which the run stopped."""
        if not self.stop.is_set():
            self.reason = reason
            running = sum(self.recent) / len(self.recent) if self.recent else None
            self.verdict = (self.last, running, time.monotonic() - self.t0)
            self.stop.set()

    # ------------------------------------------------------------------- run
    def run(self) -> int:
        a = self.args
        self.dir.mkdir(parents=True, exist_ok=True)
        (self.dir / "done.json").unlink(missing_ok=True)
        (self.dir / "rounds.jsonl").unlink(missing_ok=True)
        shutil.rmtree(self.dir / "checkpoints", ignore_errors=True)
        settings = {k: v for k, v in vars(a).items() if k != "config"}
        # target None: no early stop
        settings.update(name=self.name, target_reward=self.target, tensorboard=self.tensorboard)
        (self.dir / "settings.json").write_text(json.dumps(settings, indent=2, sort_keys=True))
        cfg = ServerConfig(settings_from(a), host="127.0.0.1", port=a.port, metrics_port=a.metrics_port,
                           checkpoint_dir=str(self.dir / "checkpoints"), checkpoint_interval=a.checkpoint_interval,
                           round_log=str(self.dir / "rounds.jsonl"), tensorboard=self.tensorboard,
                           local_session=a.local_session)
        (self.dir / "evals.jsonl").unlink(missing_ok=True)
        # The workers start first: their imports (torch, ~2 s) overlap this process's and the
        # server's start-up, and each waits for the address on its standard input
        # (`rlps worker --server -`). The flags were checked without torch (`check`).
        self._start_workers()
        server = None
        main = threading.current_thread() is threading.main_thread()
        previous = signal.getsignal(signal.SIGTERM) if main else None
        try:
            from rlps.server.app import ServerHandle

            if a.eval_every:
                from rlps.worker.evaluate import Evaluator

                self.evaluator = Evaluator(a.env, _worker_cli().parse_env_kwargs(a.env_kwargs), a.net,
                                           a.seed + 10_000, a.eval_episodes)
            try:
                server = ServerHandle(cfg).start()
            except OSError as e:  # the port is taken, the run folder is not writable, ...
                raise CommandError(f"the server did not start: {e}") from e
            self.core = server.core
            server.call(lambda: server.core.listeners.append(self.on_round))
            # SIGTERM (a scheduler, `rlps experiment`) stops the run like Ctrl-C: workers leave, results are written.
            if main:
                signal.signal(signal.SIGTERM, lambda *_: self.finish("terminated (SIGTERM)"))
            self._send_address(server.address)
            self._wait()
        finally:
            if main and previous is not None:
                signal.signal(signal.SIGTERM, previous)
            self._stop_workers()  # before the server stops, so that they leave; without a server they read EOF
            if server is not None:
                server.stop()
        return self.write_results(server)

    def _start_workers(self) -> None:
        argv = worker_argv(self.args)
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            env.setdefault(var, "1")  # N workers share this machine's cores: no thread pools each
        for i in range(self.args.workers):
            log = open(self.dir / f"worker-{i}.log", "w")
            cmd = [sys.executable, "-m", "rlps.cli", "worker", "--server", flags.FROM_STDIN, "--name", f"worker-{i}",
                   "--seed", str(self.args.seed), *argv]
            self.procs.append(subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=log, stderr=subprocess.STDOUT,
                                               env=env, start_new_session=True, text=True))

    def _send_address(self, address: str) -> None:
        """The server listens and the round listener is in place: tell every worker where."""
        for p in self.procs:
            with contextlib.suppress(BrokenPipeError):  # it already exited: _wait sees it
                p.stdin.write(address + "\n")
                p.stdin.close()

    def _wait(self) -> None:
        a = self.args
        progress_cm = None
        if a.progress:
            from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

            self.progress = Progress(
                TextColumn("[bold]{task.description}"), BarColumn(),
                TextColumn("round {task.fields[round]:>5} v{task.fields[version]:<5}"),
                TextColumn("reward {task.fields[reward]:8.1f} (running {task.fields[running]:7.1f}"
                           f"{' / ' + format(self.target, 'g') if self.target is not None else ''})"),
                TextColumn("{task.fields[steps]:>9,} steps {task.fields[sps]:7,.0f}/s {task.fields[eval]}"),
                TimeElapsedColumn(), TextColumn("left"), TimeRemainingColumn(), refresh_per_second=4)
            self.task = self.progress.add_task(f"{a.env} {a.aggregator} x{a.workers} [{self.preset_text()}]",
                                               total=1000, round=0, version=0, reward=0.0, running=0.0, sps=0.0,
                                               steps=0, eval="")
            progress_cm = self.progress
            progress_cm.__enter__()
        try:
            while not self.stop.wait(1.0 if not a.max_seconds else min(1.0, a.max_seconds)):
                if a.max_seconds and time.monotonic() - self.t0 >= a.max_seconds:
                    self.finish(f"time budget {a.max_seconds:g} s used")
                dead = [p for p in self.procs if p.poll() is not None]
                if len(dead) == len(self.procs):
                    self.finish("every worker exited (see worker-*.log)")
        except KeyboardInterrupt:
            self.finish("interrupted")
        finally:
            if progress_cm is not None:
                progress_cm.__exit__(None, None, None)

    def preset_text(self) -> str:
        """The preset the run's defaults came from, as the progress view names it."""
        from rlps.worker.presets import resolve

        a = self.args
        return f"preset {a.preset}" if a.preset != "tuned" else f"preset tuned ({resolve(a.preset, a.env).family})"

    def _stop_workers(self) -> None:
        for p in self.procs:  # a worker still waiting for the address reads end-of-file and exits
            with contextlib.suppress(BrokenPipeError):
                p.stdin.close()
        stop_processes(self.procs, grace=15)

    def write_results(self, server: ServerHandle) -> int:
        from rlps.server import checkpoint

        ckpt = checkpoint.latest(self.dir / "checkpoints")
        if ckpt is not None:
            shutil.copyfile(ckpt, self.dir / "final.safetensors")
        try:
            plot_rewards(self.dir / "rounds.jsonl", self.dir / "reward_curve.png", self.target, self.name)
        except Exception as e:  # a plot must never lose the run's data
            print(f"reward curve not written: {e}", file=sys.stderr)
        from rlps.experiments.store import complete_reason  # the one rule of a finished run

        r, running, seconds = self.verdict or (self.last, None, time.monotonic() - self.t0)
        solved = self.reason.startswith("target")
        # complete: the run ended by its own rule (target or a budget), not by a signal or dead
        # workers. `rlps experiment` skips, and `rlps report` uses, only runs whose done.json says so.
        complete = complete_reason(self.reason)
        # rounds, env_steps, rewards, seconds: at the stop. rounds_applied: the last version the
        # server applied (rounds that closed while the workers stopped; final.safetensors may hold it).
        done = {"name": self.name, "reason": self.reason, "complete": complete, "solved": solved,
                "seconds": seconds,
                "rounds": r.version if r else 0, "env_steps": r.env_steps if r else 0,
                "final_reward_mean": r.reward_mean if r else None,
                "running_reward": running,
                "rounds_applied": self.last.version if self.last else 0,
                "eval_seconds": self.eval_seconds, "preset": self.args.preset,
                "target_reward": self.target, "worker_exit_codes": [p.returncode for p in self.procs]}
        tmp = self.dir / "done.json.tmp"  # written last, and atomically: it is the run's verdict
        tmp.write_text(json.dumps(done, indent=2))
        os.replace(tmp, self.dir / "done.json")
        print(f"{self.name}: {self.reason}; {done['rounds']} rounds, {done['env_steps']:,} env steps, "
              f"{done['seconds']:.1f} s -> {self.dir}")
        return 0 if complete else 1


def plot_rewards(rounds_path: Path, out: Path, target: float | None, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [json.loads(line) for line in rounds_path.read_text().splitlines() if line.strip()]
    fig, ax = plt.subplots(figsize=(7, 4))
    if rows:
        steps = [r["env_steps"] for r in rows]
        ax.plot(steps, [r["reward_mean"] for r in rows], lw=0.8, alpha=0.5, label="round mean reward")
        best = [max(w["reward"] for w in r["workers"]) for r in rows]
        ax.plot(steps, best, lw=0.6, alpha=0.4, label="best worker")
    if target is not None:
        ax.axhline(target, ls="--", color="grey", lw=0.8, label=f"target {target:g}")
    ax.set_xlabel("environment steps (all workers)")
    ax.set_ylabel("mean episodic return")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    return Run(args).run()
