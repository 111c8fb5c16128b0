"""Defences against workers that lie (issue 9 part 4): --clip-norm and the robust rules
median, trimmed-mean and (multi-)Krum, against NumPy written out here, through the
buffer directly and through a real server on loopback, and end to end with PPO on CartPole."""

from __future__ import annotations

import json
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from rlps import ParameterServerClient
from rlps.client import RlpsClientError
from rlps.server.core import Settings
from rlps.server.rules import make_rule
from rlps.server.buffer import RoundBuffer
from rlps.v1 import parameter_server_pb2 as pb
from rlps.wire import Spec
from conftest import clients, model, scrape

ROBUST = ("median", "trimmed-mean", "krum")


# --------------------------------------------------------------------------- NumPy references

def ref_trim(k: int, rule: str, beta: float) -> int:
    """Values dropped at each end per coordinate: median keeps the middle one (two for even k)."""
    if rule == "median":
        return (k - 1) // 2
    return min(int(np.floor(beta * k)), (k - 1) // 2)


def ref_coordinatewise(X: np.ndarray, rule: str, beta: float = 0.1) -> np.ndarray:
    X = X.astype(np.float64)
    if rule == "median":
        return np.median(X, axis=0)
    t = ref_trim(len(X), rule, beta)
    return np.sort(X, axis=0)[t:len(X) - t].mean(axis=0)


def ref_krum_scores(X: np.ndarray, f: int) -> np.ndarray:
    """Blanchard et al. 2017: sum of squared distances to the n - f - 2 closest other updates
    (at least one neighbour when n >= 2)."""
    X = X.astype(np.float64)
    n = len(X)
    if n == 1:
        return np.zeros(1)
    q = min(max(n - f - 2, 1), n - 1)
    scores = []
    for i in range(n):
        d = sorted(float(np.sum((X[i] - X[j]) ** 2)) for j in range(n) if j != i)
        scores.append(sum(d[:q]))
    return np.array(scores)


def ref_krum(X: np.ndarray, f: int, m: int) -> tuple[np.ndarray, list[int]]:
    scores = ref_krum_scores(X, f)
    chosen = sorted(np.argsort(scores, kind="stable")[:min(m, len(X))].tolist())
    return X[chosen].astype(np.float64).mean(axis=0), chosen


SPECS = [Spec("a", pb.FLOAT32, (3, 5)), Spec("b", pb.FLOAT32, (7,)), Spec("n", pb.FLOAT64, (2,), pb.STATISTIC)]
NP = 22  # parameter elements


def buffered(rule_name: str, pushes: list[dict[str, np.ndarray]], **opts):
    """Fold `pushes` into a RoundBuffer and merge them with the rule: (flat aggregate, weights, discarded)."""
    rule = make_rule(rule_name, **opts)
    buf = RoundBuffer(SPECS, capacity=2, max_bytes=1 << 20, rule=rule_name)
    rows = []
    for p in pushes:
        row, norm = buf.fold(p)
        rows.append(row)
        want = np.sqrt(sum(float(np.sum(p[k].astype(np.float64) ** 2)) for k in ("a", "b")))
        assert norm == pytest.approx(want, rel=1e-6)
    out = {s.name: np.empty(s.shape, np.float32) for s in SPECS if s.role == pb.PARAMETER}
    weights, discarded = rule.merge(buf, rows, out)
    stats = buf.statistics()["n"]
    np.testing.assert_array_equal(stats, sum(p["n"] for p in pushes))  # statistics add up, unweighted
    return np.concatenate([out["a"].ravel(), out["b"].ravel()]), weights, discarded


def random_pushes(rng, k: int, ties: bool = False) -> list[dict[str, np.ndarray]]:
    pushes = []
    for i in range(k):
        p = {s.name: rng.standard_normal(s.shape).astype(s.numpy_dtype) for s in SPECS}
        if ties:  # few distinct values: many equal values per coordinate, and repeated whole updates
            p = {n: np.round(v * 1.5).astype(v.dtype) for n, v in p.items()}
        pushes.append(p)
    if ties and k >= 3:
        pushes[-1] = {n: v.copy() for n, v in pushes[0].items()}
    return pushes


def flat(p):
    return np.concatenate([p["a"].ravel(), p["b"].ravel()])


# --------------------------------------------------------------------------- the buffer against NumPy

@pytest.mark.parametrize("k", [1, 2, 3, 4, 5, 8])
@pytest.mark.parametrize("ties", [False, True])
@pytest.mark.parametrize("rule,opts", [("median", {}), ("trimmed-mean", {"trim_fraction": 0.0}),
                                       ("trimmed-mean", {"trim_fraction": 0.1}),
                                       ("trimmed-mean", {"trim_fraction": 0.25}),
                                       ("trimmed-mean", {"trim_fraction": 0.49})])
def test_coordinatewise_rules_match_numpy(rule, opts, k, ties):
    rng = np.random.default_rng(k * 10 + ties)
    pushes = random_pushes(rng, k, ties)
    X = np.stack([flat(p) for p in pushes])
    got, weights, discarded = buffered(rule, pushes, **opts)
    want = ref_coordinatewise(X, rule, opts.get("trim_fraction", 0.1)).astype(np.float32)
    np.testing.assert_array_equal(got, want)  # same float64 sums of the same sorted values, cast once
    t = ref_trim(k, rule, opts.get("trim_fraction", 0.1))
    # effective weights: each push's share of the aggregate averaged over coordinates; they sum to 1
    assert weights.sum() == pytest.approx(1.0) and (weights >= 0).all()
    assert discarded == pytest.approx(1.0 - weights * (k - 2 * t))
    if t == 0:
        assert (discarded == 0).all() and weights == pytest.approx(np.full(k, 1.0 / k))


def test_coordinatewise_ties_go_to_the_lower_worker_index():
    """Three equal updates: the median is theirs, and the middle one in index order is the one kept."""
    p = {"a": np.ones((3, 5), np.float32), "b": np.ones(7, np.float32), "n": np.zeros(2)}
    got, weights, discarded = buffered("median", [p, p, p])
    assert (got == 1).all()
    assert weights.tolist() == [0.0, 1.0, 0.0] and discarded.tolist() == [1.0, 0.0, 1.0]


def test_trimming_edge_cases():
    rule = make_rule("trimmed-mean", trim_fraction=0.25)
    assert [rule.trimmed(k) for k in (1, 2, 3, 4, 5, 8, 9)] == [0, 0, 0, 1, 1, 2, 2]
    rule = make_rule("trimmed-mean", trim_fraction=0.49)  # capped: at least one value is kept
    assert [rule.trimmed(k) for k in (1, 2, 3, 4, 5)] == [0, 0, 1, 1, 2]
    assert [make_rule("median").trimmed(k) for k in (1, 2, 3, 4, 5)] == [0, 0, 1, 1, 2]
    for bad in (-0.1, 0.5, 0.7):
        with pytest.raises(ValueError, match="trim-fraction"):
            make_rule("trimmed-mean", trim_fraction=bad)


@pytest.mark.parametrize("k", [1, 2, 3, 4, 5, 7, 9])
@pytest.mark.parametrize("f,m", [(0, 1), (1, 1), (2, 1), (1, 3), (2, 4)])
def test_krum_matches_numpy(k, f, m):
    rng = np.random.default_rng(100 + k * 7 + f * 3 + m)
    pushes = random_pushes(rng, k)
    pushes[0] = {n: v * 50 for n, v in pushes[0].items()}  # an outlier
    X = np.stack([flat(p) for p in pushes])
    got, weights, discarded = buffered("krum", pushes, krum_f=f, krum_m=m)
    scores = make_rule("krum", krum_f=f, krum_m=m)
    buf = RoundBuffer(SPECS, capacity=k, max_bytes=1 << 20)
    for p in pushes:
        buf.fold(p)
    d2 = buf.sq_distances(list(range(k)))
    np.testing.assert_allclose(d2, [[np.sum((X[i].astype(np.float64) - X[j]) ** 2) for j in range(k)]
                                    for i in range(k)], rtol=1e-12)
    from rlps.server.rules import krum_scores

    np.testing.assert_allclose(krum_scores(d2, f), ref_krum_scores(X, f), rtol=1e-12)
    want, chosen = ref_krum(X, f, m)
    assert sorted(scores.select(d2).tolist()) == chosen
    np.testing.assert_array_equal(got, want.astype(np.float32))
    assert weights.tolist() == [1.0 / len(chosen) if i in chosen else 0.0 for i in range(k)]
    assert discarded.tolist() == [0.0 if i in chosen else 1.0 for i in range(k)]
    if k >= 3:
        assert 0 not in chosen or m >= k - 1  # the outlier is never the best-scored


def test_krum_ties_go_to_the_lower_worker_index():
    p = {"a": np.ones((3, 5), np.float32), "b": np.ones(7, np.float32), "n": np.zeros(2)}
    q = {n: v * 2 for n, v in p.items()}
    # k = 2: both scores are the one distance; k = 4 with two pairs: all four scores equal
    assert buffered("krum", [q, p], krum_f=0)[1].tolist() == [1.0, 0.0]
    assert buffered("krum", [q, p, q, p], krum_f=0)[1].tolist() == [1.0, 0.0, 0.0, 0.0]
    assert buffered("krum", [q, p, q, p], krum_f=0, krum_m=2)[1].tolist() == [0.5, 0.5, 0.0, 0.0]


def test_buffer_memory_bound():
    buf = RoundBuffer(SPECS, capacity=2, max_bytes=3 * NP * 4)
    assert buf.nbytes == 2 * NP * 4 and buf.dtype == np.float32
    p = {s.name: np.ones(s.shape, s.numpy_dtype) for s in SPECS}
    for _ in range(3):  # a third row is added on demand, within the bound
        buf.fold(p)
    with pytest.raises(ValueError, match="--max-buffer-bytes"):
        buf.fold(p)
    with pytest.raises(ValueError, match=r"holds every update of a round: 4 x"):
        RoundBuffer(SPECS, capacity=4, max_bytes=3 * NP * 4, rule="median")
    assert RoundBuffer([Spec("d", pb.FLOAT64, (3,))], 1, 1 << 20).dtype == np.float64


def test_settings_refuse_what_cannot_work():
    with pytest.raises(ValueError, match=r"needs --workers >= 5"):
        Settings(barrier_size=4, aggregator="krum", rule_options={"krum_f": 1})
    Settings(barrier_size=3, aggregator="krum", rule_options={"krum_f": 0})
    with pytest.raises(ValueError, match="krum-m"):
        Settings(barrier_size=5, aggregator="krum", rule_options={"krum_f": 1, "krum_m": 5})
    with pytest.raises(ValueError, match="clip-norm"):
        Settings(aggregator="fedavg", clip_norm=1.0)
    with pytest.raises(ValueError, match="clip-norm"):
        Settings(aggregator="sum", clip_norm=0.0)
    with pytest.raises(ValueError, match="trim-fraction"):
        Settings(aggregator="trimmed-mean", rule_options={"trim_fraction": 0.5})


# --------------------------------------------------------------------------- through the server

def push_round(cs, version, grads, rewards=None):
    def one(i):
        cs[i].push(version, grads[i], reward=float(rewards[i] if rewards else i), loss=1.0, num_samples=10)
        return cs[i].pull(version + 1)

    with ThreadPoolExecutor(len(cs)) as ex:
        return list(ex.map(one, range(len(cs))))


def rand_grads(rng, init, k, scale=1.0):
    return [{n: (rng.standard_normal(v.shape) * scale).astype(np.float32) for n, v in init.items()}
            for _ in range(k)]


def read_log(path):
    return [json.loads(line) for line in path.read_text().splitlines()]


@pytest.mark.parametrize("rule,opts,k", [("median", {}, 5), ("median", {}, 4), ("median", {}, 1),
                                         ("median", {}, 2), ("trimmed-mean", {"trim_fraction": 0.2}, 5),
                                         ("trimmed-mean", {"trim_fraction": 0.25}, 2),
                                         ("krum", {"krum_f": 1}, 5), ("krum", {"krum_f": 1, "krum_m": 3}, 6),
                                         ("krum", {"krum_f": 0}, 3)])
def test_robust_rules_through_the_server(make_server, tmp_path, rule, opts, k):
    """SGD with lr 1: each round moves the weights by exactly minus the aggregate."""
    log = tmp_path / "rounds.jsonl"
    s = make_server(workers=k, aggregator=rule, optimizer="sgd", lr=1.0, round_log=str(log), rule_options=opts)
    init = model()
    cs = clients(s, k, init)
    rng = np.random.default_rng(k)
    w = {n: v.astype(np.float32) for n, v in init.items()}
    for v in range(3):
        g = rand_grads(rng, init, k)
        if k >= 3:
            g[1] = {n: -100 * x for n, x in g[1].items()}  # a liar
        out = push_round(cs, v, g)
        X = np.stack([np.concatenate([x[n].ravel() for n in init]) for x in g])
        if rule == "krum":
            agg, chosen = ref_krum(X, opts["krum_f"], opts.get("krum_m", 1))
            assert 1 not in chosen
        else:
            agg = ref_coordinatewise(X, rule, opts.get("trim_fraction", 0.1))
        agg = agg.astype(np.float32)
        off = 0
        for n, x in init.items():
            w[n] = w[n] - agg[off:off + x.size].reshape(x.shape)
            off += x.size
            np.testing.assert_allclose(out[0].tensors[n], w[n], rtol=1e-6, atol=1e-6)
            w[n] = out[0].tensors[n]
    recs = read_log(log)
    assert len(recs) == 3 and all(r["aggregator"] == rule for r in recs)
    for r in recs:
        assert sum(x["weight"] for x in r["workers"]) == pytest.approx(1.0)
        assert all(x["norm"] > 0 and x["clipped"] is False and 0 <= x["discarded"] <= 1 for x in r["workers"])
        assert r["clipped"] == []
        if rule == "krum":
            assert r["discarded"] == [x["id"] for x in r["workers"] if x["discarded"] == 1.0]
            assert len(r["discarded"]) == k - opts.get("krum_m", 1)
    m = scrape(s)
    assert m["rlps_push_norm_count"] == 3 * k
    assert m["rlps_discarded_pushes_total"] == sum(len(r["discarded"]) for r in recs)


@pytest.mark.parametrize("k", [1, 2])
def test_krum_with_fewer_pushes_than_it_needs(make_server, tmp_path, k):
    """A round closed by the timeout with k = 1 or 2 pushes still merges: one neighbour at least,
    ties to the lower index."""
    s = make_server(workers=3, aggregator="krum", rule_options={"krum_f": 0}, optimizer="sgd", lr=1.0,
                    barrier_timeout=0.4,
                    round_log=str(tmp_path / "r.jsonl"))
    init = model()
    cs = clients(s, 3, init)
    rng = np.random.default_rng(k)
    g = rand_grads(rng, init, k)
    out = push_round(cs[:k], 0, g)
    rec = read_log(tmp_path / "r.jsonl")[0]
    assert rec["timed_out"] and len(rec["workers"]) == k
    assert [x["weight"] for x in rec["workers"]] == [1.0] + [0.0] * (k - 1)
    for n in init:
        np.testing.assert_allclose(out[0].tensors[n], init[n] - g[0][n], rtol=1e-6, atol=1e-6)


def test_buffer_too_large_is_refused_when_the_layout_is_set(make_server):
    s = make_server(workers=4, aggregator="median", max_buffer_bytes=4 * 16 * 4 - 1)  # model(): 16 floats
    c = ParameterServerClient(s.address, name="w0", timeout=10)
    with pytest.raises(RlpsClientError) as e:
        c.join(model())
    assert "INVALID_ARGUMENT" in str(e.value.code) and "--max-buffer-bytes" in e.value.details
    assert "4 x" in e.value.details and not s.call(lambda: s.core.model.initialized)
    ok = make_server(workers=4, aggregator="median", max_buffer_bytes=4 * 16 * 4)
    clients(ok, 1, model())


def test_clip_norm_bounds_a_huge_push_and_keeps_the_weights_reproducible(make_server, tmp_path):
    def run(clip):
        log = tmp_path / f"{clip}.jsonl"
        s = make_server(workers=3, aggregator="sum", optimizer="sgd", lr=1.0, clip_norm=clip, round_log=str(log))
        init = model()
        cs = clients(s, 3, init)
        rng = np.random.default_rng(0)
        g = rand_grads(rng, init, 3, 0.1)
        g[2] = {n: np.full_like(x, 1e30) for n, x in g[2].items()}  # finite but huge
        out = push_round(cs, 0, g)
        return s, init, g, out[0].tensors, read_log(log)[0]

    s, init, g, w, rec = run(1.0)
    norms = [np.sqrt(sum(float(np.sum(x[n].astype(np.float64) ** 2)) for n in init)) for x in g]
    for n in init:
        want = init[n] - sum(x[n].astype(np.float64) * min(1.0, 1.0 / nm) for x, nm in zip(g, norms))
        np.testing.assert_allclose(w[n], want, rtol=1e-6, atol=1e-6)
    assert [x["norm"] for x in rec["workers"]] == pytest.approx(norms, rel=1e-12)
    assert [x["clipped"] for x in rec["workers"]] == [n > 1.0 for n in norms]
    assert rec["clipped"] == [x["id"] for x in rec["workers"] if x["clipped"]] and "w2" in rec["clipped"]
    m = scrape(s)
    assert m["rlps_clipped_pushes_total"] == sum(n > 1.0 for n in norms)
    assert m["rlps_push_norm_bucket{le=+Inf}"] == 3 and m["rlps_push_norm_bucket{le=1e+30}"] == 2
    # same seed and pushes: bit-identical weights
    _, _, _, w2, _ = run(1.0)
    assert all(w[n].tobytes() == w2[n].tobytes() for n in init)
    # without clipping the huge push takes over the model
    _, _, _, w3, rec3 = run(None)
    assert np.abs(w3["t0"]).min() > 1e29 and rec3["clipped"] == [] and not any(x["clipped"] for x in rec3["workers"])
    # without clipping the norm is the check's (one pass in the push's precision, float64 for the overflow)
    assert [x["norm"] for x in rec3["workers"]] == pytest.approx(norms, rel=1e-6)


def test_clip_norm_keeps_adam_learning_after_a_huge_push(make_server):
    """Without clipping one 1e30 push fills Adam's second moment (1e60 is inf in float32): every later
    step is ~0. With --clip-norm the next honest rounds move the weights by ~lr again."""
    def moves(clip):
        s = make_server(workers=1, aggregator="sum", optimizer="adam", lr=0.01, clip_norm=clip)
        init = model()
        (c,) = clients(s, 1, init)
        c.push(0, {n: np.full_like(v, 1e30) for n, v in init.items()}, reward=0, loss=1)
        w = c.pull(1).tensors
        step = []
        for v in range(1, 4):
            c.push(v, {n: np.full_like(x, 0.5) for n, x in init.items()}, reward=0, loss=1)
            nw = c.pull(v + 1).tensors
            step.append(float(np.abs(nw["t0"] - w["t0"]).mean()))
            w = nw
        return step

    assert max(moves(None)) < 1e-6
    assert min(moves(1.0)) > 1e-3


# --------------------------------------------------------------------------- end to end: PPO on CartPole

from rlps.worker.ppo import PPOConfig  # noqa: E402
from rlps.worker.worker import Worker, WorkerConfig  # noqa: E402


class LyingWorker(Worker):
    """A real PPO worker that pushes its gradient sign-flipped and scaled x100 (the attack of
    issue 9): a test double, not a user-facing flag."""

    def exchange(self, client, policy, norm, w, update, reward, loss, samples, kind, metrics=None):
        if kind == "gradient":
            update = {n: -100 * g for n, g in update.items()}
        return super().exchange(client, policy, norm, w, update, reward, loss, samples, kind, metrics)


class StoppingWorker(Worker):
    """Stops (and leaves the run, so the barrier stops waiting for it) once `stop` is set."""

    stop: threading.Event

    def exchange(self, *args, **kw):
        if self.stop.is_set():
            return None
        return super().exchange(*args, **kw)


class StoppingLiar(StoppingWorker, LyingWorker):
    pass


def run_with_a_liar(make_server, aggregator: str, max_rounds: int, liar: int = 2, n: int = 5, seed: int = 0,
                    **opts) -> tuple[list[float], float]:
    """n in-process PPO workers on CartPole, worker `liar` lying; stops at a mean reward >= 195 over
    the last 5 rollouts. Returns (rollout mean rewards, seconds)."""
    s = make_server(workers=n, aggregator=aggregator, seed=seed, barrier_timeout=120, rule_options=opts)
    stop = threading.Event()
    rewards: list[float] = []

    def on_round(rec):
        if rec.round_env_steps > 0:  # the first round of a rollout carries its env steps
            rewards.append(rec.reward_mean)
            if len(rewards) >= 5 and np.mean(rewards[-5:]) >= 195:
                stop.set()

    s.call(lambda: s.core.listeners.append(on_round))
    ppo = PPOConfig()
    workers = []
    for i in range(n):
        cls = StoppingLiar if i == liar else StoppingWorker
        w = cls(WorkerConfig(server=s.address, name=f"w{i}", ppo=ppo, quiet=True, max_rounds=max_rounds,
                             pull_timeout=120, push_timeout=120))
        w.stop = stop
        workers.append(w)
    rcs: dict[int, object] = {}
    t0 = time.monotonic()
    threads = []
    for i, w in enumerate(workers):  # joined one after the other: fixed indices
        t = threading.Thread(target=lambda i=i, w=w: rcs.__setitem__(i, w.run()), daemon=True)
        t.start()
        threads.append(t)
        deadline = time.time() + 30
        while len(s.call(lambda: list(s.core.members))) <= i and time.time() < deadline:
            time.sleep(0.02)
    for t in threads:
        t.join(600)
        assert not t.is_alive(), "worker did not finish"
    assert [rcs.get(i) for i in range(n)] == [0] * n, rcs
    return rewards, time.monotonic() - t0


def running(rewards):
    return [float(np.mean(rewards[max(0, i - 4):i + 1])) for i in range(len(rewards))]


@pytest.mark.parametrize("aggregator,opts", [("sum", {}), ("median", {}), ("krum", {"krum_f": 1})])
def test_one_liar_in_five_cartpole(make_server, aggregator, opts):
    """1 of 5 workers pushes sign-flipped x100 gradients. Under sum it takes over and CartPole does
    not learn within the budget; under median and krum the run still reaches 195.

    Measured (seed 0, 2 busy cores): median reaches 195 after 11 rollouts (110 rounds, 11 s), krum
    after 10 (100 rounds, 12 s); under sum the return falls from 21 to 9 (the worst policy) by the
    third rollout and stays there for the whole budget of 20 rollouts (200 rounds, ~22 s)."""
    rewards, seconds = run_with_a_liar(make_server, aggregator, max_rounds=200, **opts)
    curve = running(rewards)
    print(f"{aggregator}: {len(rewards)} rollouts, best running reward {max(curve):.1f}, {seconds:.1f} s")
    if aggregator == "sum":
        assert len(rewards) == 20 and max(curve) < 100 and curve[-1] < 30, rewards
    else:
        assert max(curve) >= 195, rewards
