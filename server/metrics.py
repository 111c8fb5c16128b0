"""Prometheus metrics of the parameter server, on a registry of its own.

Names follow Prometheus conventions: base units (seconds, bytes), `_total` on
counters, no per-worker labels (worker counts are unbounded; per-worker values
go to the round log and GetStatus instead). Buckets reach minutes because a
round waits for whole rollouts.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, Info

import rlps

if TYPE_CHECKING:  # annotations only: the metrics need no gRPC
    import grpc

_SECONDS = (0.001, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60, 120, 300, 600)
_WEIGHTS = (0.0, 0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.75, 1.0, 1.25, 1.5, 2.0, 3.0)
#: L2 norms of pushes: honest PPO gradients are clipped to 0.5 by the worker; a liar's can be 1e30.
_NORMS = (1e-4, 1e-3, 0.01, 0.05, 0.1, 0.25, 0.5, 1, 2, 5, 10, 100, 1e3, 1e4, 1e6, 1e9, 1e12, 1e20, 1e30)
#: Versions a push is behind the latest (async mode).
_STALENESS = (0, 1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 48, 64, 128, 256, 1024)
_SIGNED = (-1e5, -1e4, -1e3, -300, -100, -30, -10, -3, -1, 0, 1, 3, 10, 30, 100, 200, 300,
           500, 1e3, 3e3, 1e4, 3e4, 1e5, 3e5)


class ServerMetrics:
    def __init__(self, registry: CollectorRegistry | None = None):
        r = self.registry = registry or CollectorRegistry()
        self.barrier_wait = Histogram(
            "rlps_barrier_wait_seconds", "Round's first push to barrier release.", buckets=_SECONDS, registry=r)
        self.straggler_lag = Histogram(
            "rlps_straggler_lag_seconds", "Each accepted push, measured from the round's first push.",
            buckets=_SECONDS, registry=r)
        self.round_duration = Histogram(
            "rlps_round_duration_seconds", "Previous release to this release (a whole round).",
            buckets=_SECONDS, registry=r)
        self.rounds = Counter("rlps_rounds_total", "Rounds closed.", registry=r)
        self.barrier_timeouts = Counter(
            "rlps_barrier_timeouts_total", "Rounds closed by the barrier timeout.", registry=r)
        self.stragglers_dropped = Counter(
            "rlps_stragglers_dropped_total", "Active workers dropped from a round for not pushing in time.",
            registry=r)
        self.workers_active = Gauge("rlps_workers_active", "Workers the open round waits for.", registry=r)
        self.model_version = Gauge("rlps_model_version", "Latest released version.", registry=r)
        self.push_bytes = Counter("rlps_push_bytes_total", "Tensor bytes received in pushes.", registry=r)
        self.pull_bytes = Counter("rlps_pull_bytes_total", "Tensor bytes sent in pulls.", registry=r)
        self.shm_bytes = Counter(
            "rlps_shm_bytes_total", "Tensor bytes that went through same-host shared memory instead of the "
            "byte stream (part of the push and pull totals), by direction.", ["direction"], registry=r)
        self.sessions_open = Gauge("rlps_sessions_open", "Session streams open.", registry=r)
        self.rejected = Counter(
            "rlps_rejected_requests_total", "Requests refused, by reason.", ["reason"], registry=r)
        self.aggregation_weight = Histogram(
            "rlps_aggregation_weight", "Weights w_i the aggregation rule gave to pushes.",
            buckets=_WEIGHTS, registry=r)
        self.worker_reward = Histogram(
            "rlps_worker_reward", "Rewards (mean episodic return) carried by pushes.", buckets=_SIGNED, registry=r)
        self.worker_loss = Histogram(
            "rlps_worker_loss", "Losses carried by pushes.", buckets=_SIGNED, registry=r)
        self.push_norm = Histogram(
            "rlps_push_norm", "L2 norm of each accepted push over its parameter tensors, before --clip-norm.",
            buckets=_NORMS, registry=r)
        self.push_staleness = Histogram(
            "rlps_push_staleness", "Async mode: versions between the latest and the one each applied push was "
            "computed on (0: fresh).", buckets=_STALENESS, registry=r)
        self.clipped_pushes = Counter(
            "rlps_clipped_pushes_total", "Accepted pushes --clip-norm scaled down.", registry=r)
        self.folded_together = Counter(
            "rlps_pushes_folded_together_total", "Pushes folded in one pass with an earlier push of their round "
            "(they were in when its turn came).", registry=r)
        self.discarded_pushes = Counter(
            "rlps_discarded_pushes_total", "Pushes a robust rule (krum, median, trimmed-mean) left out entirely.",
            registry=r)
        self.round_reward = Gauge("rlps_round_reward_mean", "Mean reward of the last closed round.", registry=r)
        self.optimizer_step = Histogram(
            "rlps_optimizer_step_seconds", "Merge plus optimizer step at the barrier.", buckets=_SECONDS, registry=r)
        self.grpc_requests = Counter(
            "rlps_grpc_requests_total", "Calls handled by method and status code: gRPC calls, and each push and "
            "pull of a session (the gRPC Session stream or a socket session).", ["method", "code"],
            registry=r)
        self.grpc_latency = Histogram(
            "rlps_grpc_request_duration_seconds", "Latency by method, counted as rlps_grpc_requests_total is.", ["method"], buckets=_SECONDS,
            registry=r)
        self.checkpoint_seconds = Histogram(
            "rlps_checkpoint_write_seconds", "Time to write one checkpoint.", buckets=_SECONDS, registry=r)
        self.build = Info("rlps_build", "rlps build information.", registry=r)
        self.build.info({"version": rlps.__version__})

    def observe_push(self, lag: float, reward: float, loss: float, norm: float, clipped: bool) -> None:
        """One push folded into its round."""
        self.straggler_lag.observe(lag)
        self.worker_reward.observe(reward)
        self.worker_loss.observe(loss)
        self.push_norm.observe(norm)
        if clipped:
            self.clipped_pushes.inc()


class CallMetrics:
    """rlps_grpc_requests_total{method,code}, its latency, and rejections by reason.

    Shared by the interceptor (whole calls) and the Session handler (the pushes
    and pulls inside one long-lived stream)."""

    def __init__(self, metrics: ServerMetrics):
        self.metrics = metrics
        self._children: dict = {}

    def count(self, method: str, code: grpc.StatusCode, t0: float) -> None:
        key = (method, code)
        children = self._children.get(key)
        if children is None:  # labels() takes a lock and builds a key: once per (method, code)
            children = self._children[key] = (self.metrics.grpc_requests.labels(method, code.name),
                                              self.metrics.grpc_latency.labels(method))
        children[0].inc()
        children[1].observe(time.monotonic() - t0)

    def reject(self, reason: str) -> None:
        self.metrics.rejected.labels(reason).inc()
