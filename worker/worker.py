"""The rlps PPO worker: the paper's "Parameter worker algorithm Step" as a loop.

    join -> (propose initial weights if the server holds none) -> pull
    repeat:
        collect a rollout with the pulled weights
        ppo_update: for each of K epochs, for each of M minibatches:
            loss, gradient = PPO on the rollout with the CURRENT weights
            step = push(version pulled, reward = mean episodic return of the rollout,
                        loss, num_samples, env_steps = new env steps on the first push
                        of the rollout and 0 after, metrics = that update's diagnostics)
                   pull(min_version = version + 1)      # waits at the server's barrier
                   load the new weights

A3C and IMPALA (``--algo a3c|impala``, a server in ``--mode async``): the same loop
with a "rollout" of exactly ``--n-steps`` env steps and ONE push per segment, applied
at once by the server (a3c.py and impala.py say what each computes).

FedAvg (the server's ``update_kind`` is "parameters"): ``ppo_update`` with K x M
local Adam steps (the worker's ``lr``) on the rollout starting from the pulled
weights, then ONE push of the resulting parameters weighted by ``num_samples``,
whose metrics are the MEAN of the diagnostics over those local updates.

PPO diagnostics (``ppo.DIAGNOSTICS``) go to the push's ``metrics`` (the server
averages them per round into the round log and TensorBoard) and to one
Prometheus gauge each, ``rlps_worker_ppo_<name>`` (approx_kl, clipfrac, entropy,
explained_variance, grad_norm), holding the values of the latest push. Separate
gauges rather than one gauge with a ``name`` label: the five have different
units, and a sum or mean over a label must make sense (Prometheus' naming
guidance). A diagnostic that is not finite (explained variance of constant
returns) is left out of the push and leaves its gauge as it was.

The worker is stateless: everything it needs is on the server. Killed and
restarted under the same ``--name`` it joins again (same id and index, hence
the same seeds), pulls the latest weights and carries on. A push refused as
stale (the round moved on without it) is dropped: pull the latest and go on
with the next epoch of the same rollout (PPO's ratio and clip keep that
sound). SIGTERM / SIGINT: leave the run (the barrier stops waiting for it) and
exit 0.

Metrics: ``metrics_port`` > 0 serves ``/metrics`` on that port, -1 on any free port
the kernel picks (tests, several workers on one host), 0 not at all. Once bound,
the worker prints ``rlps worker metrics on :PORT`` (also with ``quiet``; the bound
port is ``Worker.metrics_port``), so whoever started it reads the port instead of
guessing a free one.

Seeds: the network is initialised from the RUN seed (every worker proposes the
same initial weights); the environment and the sampling/minibatch generator are
seeded from ``numpy.random.SeedSequence([run_seed, worker_index])``.
"""

from __future__ import annotations

import dataclasses
import math
import signal
import sys
import threading
import time
from typing import Any, Callable

import numpy as np
import torch

from rlps.worker.config import ASYNC_ALGOS, WorkerConfig  # noqa: F401  (re-exported)
from rlps.worker.envs import OBS_NORM_NAMES, ObsNorm, make_worker_envs, seed_env, spaces
from rlps.worker.nets import ActorCritic, build_policy, parameter_count
from rlps.worker.ppo import (
    DIAGNOSTICS,
    Minibatch,
    PPOConfig,
    Rollout,
    collect_rollout,
    optimizer_step,
    ppo_update,
    start_state,
)

RETURN_BUCKETS = (-1000, -300, -100, -30, 0, 30, 100, 200, 300, 500, 1000, 3000, 1e4, 3e4, 1e5, 3e5)
SECONDS_BUCKETS = (0.001, 0.003, 0.01, 0.03, 0.1, 0.3, 1, 3, 10, 30, 100, 300)
PPO_HELP = {
    "approx_kl": "approximate KL divergence between the rollout's policy and the current one",
    "clipfrac": "fraction of samples whose probability ratio was clipped",
    "entropy": "mean policy entropy",
    "explained_variance": "explained variance of the value function (1 - Var[returns - V] / Var[returns])",
    "grad_norm": "global gradient norm before clipping",
}


class WorkerMetrics:
    """Prometheus metrics of one worker, on its own registry (not the global one)."""

    def __init__(self) -> None:
        from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

        self.registry = CollectorRegistry()
        r = self.registry
        self.env_steps = Counter("rlps_worker_env_steps", "Environment steps taken by this worker", registry=r)
        self.steps_per_second = Gauge(
            "rlps_worker_steps_per_second", "Env steps per second during the latest rollout", registry=r
        )
        self.episode_return = Histogram(
            "rlps_worker_episode_return", "Return of each finished episode", buckets=RETURN_BUCKETS, registry=r
        )
        self.rollout_seconds = Histogram(
            "rlps_worker_rollout_seconds", "Time to collect one rollout", buckets=SECONDS_BUCKETS, registry=r
        )
        self.push_seconds = Histogram(
            "rlps_worker_push_seconds", "Duration of one PushGradient call", buckets=SECONDS_BUCKETS, registry=r
        )
        self.pull_seconds = Histogram(
            "rlps_worker_pull_seconds",
            "Duration of one PullWeights call (includes waiting at the barrier)",
            buckets=SECONDS_BUCKETS,
            registry=r,
        )
        self.exchange_seconds = Histogram(
            "rlps_worker_exchange_seconds",
            "Duration of one exchange: push, wait at the barrier, receive the next weights",
            buckets=SECONDS_BUCKETS,
            registry=r,
        )
        self.pushes = Counter("rlps_worker_pushes", "Pushes accepted by the server", registry=r)
        self.stale_pushes = Counter("rlps_worker_stale_pushes", "Pushes refused as stale", registry=r)
        self.ppo = {
            name: Gauge(f"rlps_worker_ppo_{name}", f"PPO {PPO_HELP[name]} of the latest pushed update", registry=r)
            for name in DIAGNOSTICS
        }

    def diagnostics(self, values: dict[str, float]) -> None:
        """Set the PPO gauges from one push's diagnostics."""
        for name, v in values.items():
            if name in self.ppo:
                self.ppo[name].set(v)

    def serve(self, port: int) -> int:
        """Serve /metrics on `port` (0: any free port); return the port bound."""
        from prometheus_client import start_http_server

        server, _ = start_http_server(port, registry=self.registry)
        return server.server_port


def worker_seeds(run_seed: int, index: int) -> tuple[int, int]:
    """(env seed, sampling seed) of worker ``index`` in a run."""
    env_seed, sample_seed = np.random.SeedSequence([int(run_seed), int(index)]).generate_state(2)
    return int(env_seed), int(sample_seed)


class Worker:
    def __init__(self, cfg: WorkerConfig, log: Callable[[str], None] | None = None) -> None:
        self.cfg = cfg
        self.log = log or (lambda s: None if cfg.quiet else print(s, flush=True))
        self.metrics = WorkerMetrics()
        self.metrics_port: int | None = None  # the port /metrics is served on, once bound
        self.rounds = 0
        self.last_reward = 0.0       # reported when a rollout finished no episode
        self.pending_steps = 0       # env steps not yet reported in an accepted push
        self.env_steps = 0           # env steps taken by this process
        self.returns: list[float] = []  # every finished episode's return, in order

    # ----------------------------------------------------------------- tensors

    def layout(self, policy: ActorCritic, norm: ObsNorm | None) -> dict[str, Any]:
        """The run's tensors: parameters (float32) then statistics (float64)."""
        tensors: dict[str, Any] = {n: p.detach() for n, p in policy.named_parameters()}
        if norm is not None:
            tensors.update(norm.zeros())
        return tensors

    def load(self, policy: ActorCritic, norm: ObsNorm | None, w, client=None):
        """Copy weights `w` into the policy (and the observation statistics) and return them.
        Zero-copy weights are views of the server's slot: should the server have reused the
        slot while we copied (async mode, or we were dropped as a straggler), the latest
        weights are pulled and loaded instead."""
        while True:
            for n, p in policy.named_parameters():  # CPU parameters: .numpy() shares their memory
                np.copyto(p.detach().numpy(), np.asarray(w.tensors[n]).reshape(p.shape))
            if norm is not None:
                norm.load(w.tensors)
            if client is None or w.intact():
                return w
            w = self.pull(client, 0)

    def with_statistics(self, update: dict[str, Any], norm: ObsNorm | None) -> dict[str, Any]:
        if norm is not None:
            update = {**update, **norm.increments()}
        return update

    # ----------------------------------------------------------------- main loop

    def run(self) -> int:
        from rlps import ParameterServerClient
        from rlps.cli.flags import CommandError
        from rlps.errors import RlpsClientError

        cfg = self.cfg
        torch.set_num_threads(max(1, cfg.torch_threads))
        stop = {"flag": False}

        def handler(signum: int, frame: Any) -> None:
            # Never raise inside gRPC's wait (it can leave the channel hung): cancel the
            # call in flight instead; the loop sees the flag and leaves.
            if not stop["flag"]:
                stop["flag"] = True
                client.cancel()

        if cfg.metrics_port:
            self.metrics_port = self.metrics.serve(max(cfg.metrics_port, 0))  # -1: the kernel picks
            # One parseable line, whatever cfg.quiet: the port may have been picked just now.
            print(f"rlps worker metrics on :{self.metrics_port}", flush=True)

        n = cfg.ppo.envs
        env = make_worker_envs(cfg.env_id, cfg.env_kwargs, n, cfg.ppo.vector)
        obs_space, act_space = spaces(env)
        norm = ObsNorm(int(np.prod(obs_space.shape))) if cfg.use_obs_norm() else None
        shape_policy = build_policy(cfg.net, obs_space, act_space, 0)
        client = ParameterServerClient(
            cfg.server,
            name=cfg.name,
            token=cfg.token,
            root_certificates=_read(cfg.tls_ca),
            private_key=_read(cfg.tls_key),
            certificate_chain=_read(cfg.tls_cert),
            timeout=cfg.timeout,
            push_timeout=cfg.push_timeout,
            pull_timeout=cfg.pull_timeout,
            recycle=True,  # pulled weights are copied into the policy at once
            zero_copy=True,  # on one host: straight from the server's slot into the policy (load())
        )
        old = {}
        if threading.current_thread() is threading.main_thread():  # signals reach the main thread only
            old = {s: signal.signal(s, handler) for s in (signal.SIGTERM, signal.SIGINT)}
        try:
            info = client.join(
                tensors=self.layout(shape_policy, norm), statistics=set(OBS_NORM_NAMES) if norm else set()
            )
            run_seed = cfg.seed if cfg.seed is not None else int(info.settings.seed)
            env_seed, sample_seed = worker_seeds(run_seed, info.worker_index)
            policy = build_policy(cfg.net, obs_space, act_space, run_seed)
            print(
                f"rlps worker {cfg.name or info.worker_id} (index {info.worker_index}): {cfg.env_id} x{n}, "
                f"net {cfg.net} with {parameter_count(policy)} parameters, run seed {run_seed}, "
                f"algo {cfg.algo}, update {info.settings.update_kind}, obs-norm {'on' if norm else 'off'}",
                flush=True,
            )
            if info.needs_initial_weights:
                client.propose_initial(self.layout(policy, norm))

            def rejoined(again) -> None:  # a restarted server without a checkpoint: go on from ours
                if again.needs_initial_weights:
                    client.propose_initial(self.layout(policy, norm))

            client.on_rejoin = rejoined
            seed_env(env, env_seed)
            gen = np.random.default_rng(sample_seed)
            fedavg = str(info.settings.update_kind).lower().endswith("parameters")
            if cfg.algo in ASYNC_ALGOS:
                if info.settings.mode != "async":
                    raise CommandError(f"--algo {cfg.algo} needs a server in async mode (rlps server --mode "
                                       f"async); this one runs {info.settings.mode!r}")
                # exactly n steps per environment
                segments = dataclasses.replace(cfg.ppo, min_episodes=0, min_steps=cfg.n_steps * n)
                self.loop(client, env, policy, norm, gen, segments, self.segment_round)
            else:
                self.loop(client, env, policy, norm, gen, cfg.ppo, self.fedavg_round if fedavg else self.gradient_rounds)
        except RlpsClientError as e:
            if not stop["flag"]:
                print(f"rlps worker: {e}", file=sys.stderr, flush=True)
                return 1
            self.log("signal received: leaving the run")
        finally:
            try:
                client.retries = min(client.retries, 1)  # a gone server must not delay the exit
                client.leave()
            except BaseException:
                pass
            try:
                client.close()
            except BaseException:
                pass
            env.close()
            for s, h in old.items():
                signal.signal(s, h)
        return 0

    def loop(self, client: Any, env: Any, policy: ActorCritic, norm: ObsNorm | None, gen: np.random.Generator,
             rule: PPOConfig, learn: Callable[..., Any]) -> None:
        """Pull, then forever: collect a rollout by `rule`, and `learn` from it (one or more
        pushes; it returns the weights to go on with, None to stop)."""
        w = self.load(policy, norm, self.pull(client, 0), client)
        state = start_state(env)
        while True:
            ro = collect_rollout(policy, state, rule, gen, norm)
            reward = self.collected(ro)
            if ro.episode_returns:  # a short segment (a3c, impala) often finishes none
                self.log(f"version {w.version}: rollout {ro.env_steps} steps, {len(ro.episode_returns)} episodes, "
                         f"return {reward:.2f}, {ro.env_steps / max(ro.seconds, 1e-9):.0f} steps/s")
            w = learn(client, policy, norm, ro, gen, w, reward)
            if w is None:
                return

    def collected(self, ro: Rollout) -> float:
        """Count a rollout or segment (metrics, pending env steps); the reward its push carries:
        the mean return of the episodes it finished, else the previous push's."""
        m = self.metrics
        self.pending_steps += ro.env_steps
        self.env_steps += ro.env_steps
        self.returns.extend(ro.episode_returns)
        m.env_steps.inc(ro.env_steps)
        m.rollout_seconds.observe(ro.seconds)
        m.steps_per_second.set(ro.env_steps / max(ro.seconds, 1e-9))
        for r in ro.episode_returns:
            m.episode_return.observe(r)
        reward = ro.mean_return
        if math.isnan(reward):
            reward = self.last_reward
        self.last_reward = reward
        return reward

    def segment_round(self, client, policy, norm, seg: Rollout, gen, w, reward):
        """A3C and IMPALA (a3c.py, impala.py): one push for a segment of --n-steps env steps,
        applied at once by the async server. IMPALA pulls the latest weights between acting
        and learning, so its gradient is taken at the current weights with V-trace
        correcting for the behaviour policy's lag; A3C learns at the weights it acted with."""
        from rlps.worker.a3c import a3c_update
        from rlps.worker.impala import impala_update

        cfg = self.cfg
        if cfg.algo == "impala":
            w = self.load(policy, norm, self.pull(client, 0), client)  # the learner's current weights
            mb = impala_update(policy, seg, cfg.ppo, rho_bar=cfg.rho_bar, c_bar=cfg.c_bar)
        else:
            mb = a3c_update(policy, seg, cfg.ppo)
        # "episodes": how many episodes this push's reward is the mean of (0: it repeats the previous
        # one), so that a stop rule or a report can count each finished episode once.
        metrics = {**mb.diagnostics(), "episodes": float(len(seg.episode_returns))}
        return self.exchange(client, policy, norm, w, mb.grads, reward, mb.loss, mb.samples, "gradient", metrics)

    def gradient_rounds(self, client, policy, norm, ro: Rollout, gen, w, reward):
        """``ppo_update`` whose step is a push-and-pull: one gradient push (one server
        round) per minibatch update, carrying that update's diagnostics."""

        first = {"episodes": float(len(ro.episode_returns))}  # the rollout's first push says how many

        def push_and_pull(mb: Minibatch) -> bool:
            nonlocal w, first
            w = self.exchange(client, policy, norm, w, mb.grads, reward, mb.loss, mb.samples, "gradient",
                              {**mb.diagnostics(), **first})
            first = {}
            return w is not None

        ppo_update(policy, ro, self.cfg.ppo, gen, push_and_pull)
        return w

    def fedavg_round(self, client, policy, norm, ro: Rollout, gen, w, reward):
        """FedAvg: ``ppo_update`` with local Adam steps, then one push of the parameters
        carrying the mean diagnostics of those steps."""
        ppo = self.cfg.ppo
        opt = torch.optim.Adam(policy.parameters(), lr=ppo.lr, eps=ppo.adam_eps)
        done = ppo_update(policy, ro, ppo, gen, optimizer_step(opt))
        params = {n: p.detach().clone() for n, p in policy.named_parameters()}
        return self.exchange(client, policy, norm, w, params, reward, float(np.mean(done.losses)), len(ro),
                             "parameters", {**done.mean_diagnostics(), "episodes": float(len(ro.episode_returns))})

    def exchange(self, client, policy, norm, w, update, reward, loss, samples, kind, metrics=None):
        """Push one update for w.version and load the next version, in one exchange.

        A stale push (the round closed without us) loads the latest weights that came
        with the refusal (or pulls them) and does not count as a round. Returns the new
        weights, or None when --max-rounds is reached (that last update is pushed
        without waiting for the round to close; if it is stale, the worker goes on).
        """
        from rlps.errors import DeadlineExceeded, StalePushError

        tensors = self.with_statistics(update, norm)
        metrics = dict(metrics or {})
        self.metrics.diagnostics(metrics)
        if self.cfg.max_rounds and self.rounds + 1 >= self.cfg.max_rounds:
            try:
                self.accepted(norm, self.push(client, w.version, tensors, reward, loss, samples, kind, metrics))
                return None
            except StalePushError as e:
                return self.go_on_from_latest(client, policy, norm, e)
        t0 = time.perf_counter()
        try:
            while True:
                try:
                    new = client.exchange(w.version, tensors, reward=float(reward), loss=float(loss),
                                          num_samples=int(samples), kind=kind, env_steps=int(self.pending_steps),
                                          metrics=metrics)
                    break
                except DeadlineExceeded:
                    # A deadline at the barrier is not an error of this worker (the run waits
                    # for someone else): exchange again; the server deduplicates the push.
                    self.log(f"still waiting for version {w.version + 1} (barrier)")
        except StalePushError as e:
            return self.go_on_from_latest(client, policy, norm, e)
        finally:
            self.metrics.exchange_seconds.observe(time.perf_counter() - t0)
        self.accepted(norm, new.pushed)
        return self.load(policy, norm, new, client)

    def go_on_from_latest(self, client, policy, norm, e):
        """Stale: the round moved on without us; from the future or no weights: the server
        restarted from an older checkpoint (or none). Either way go on from the latest."""
        self.metrics.stale_pushes.inc()
        w = e.weights if e.weights is not None else self.pull(client, 0)
        return self.load(policy, norm, w, client)

    # ----------------------------------------------------------------- calls

    def push(self, client, version: int, tensors, reward: float, loss: float, num_samples: int, kind: str,
             metrics: dict[str, float] | None = None):
        t0 = time.perf_counter()
        try:
            return client.push(
                version,
                tensors,
                reward=float(reward),
                loss=float(loss),
                num_samples=int(num_samples),
                kind=kind,
                env_steps=int(self.pending_steps),
                metrics=metrics,
            )
        finally:
            self.metrics.push_seconds.observe(time.perf_counter() - t0)

    def pull(self, client, min_version: int):
        """Wait for version >= min_version. A deadline at the barrier is not an error
        of this worker (the run waits for someone else): pull again."""
        from rlps.errors import DeadlineExceeded

        t0 = time.perf_counter()
        try:
            while True:
                try:
                    return client.pull(min_version=int(min_version))
                except DeadlineExceeded:
                    self.log(f"still waiting for version {min_version} (barrier)")
        finally:
            self.metrics.pull_seconds.observe(time.perf_counter() - t0)

    def accepted(self, norm: ObsNorm | None, res: Any) -> None:
        """A push was counted: its env steps and statistic increments are on the server.

        A duplicate (this worker had pushed for that version before a restart) was
        acknowledged without being counted: keep them for the next push."""
        if not getattr(res, "duplicate", False):
            self.pending_steps = 0
            if norm is not None:
                norm.accepted()
        self.rounds += 1
        self.metrics.pushes.inc()

    def done(self) -> bool:
        return bool(self.cfg.max_rounds) and self.rounds >= self.cfg.max_rounds


def _read(path: str | None) -> bytes | None:
    if not path:
        return None
    with open(path, "rb") as f:
        return f.read()

