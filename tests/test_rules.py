"""The aggregation rules against the paper's formulas, written out naively here (the robust,
buffered rules are tested against NumPy in test_robust.py)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from rlps.server.rules import RULES, Update, make_rule
from rlps.server.sums import RoundSums
from rlps.wire import Spec
from rlps.v1 import parameter_server_pb2 as pb


#: The rules that are affine in one score (the paper's); the buffered robust ones are not.
AFFINE = sorted(n for n, r in RULES.items() if not r.buffered)


def naive_weights(name: str, rewards, losses, samples, h) -> np.ndarray:
    """Algorithms rweighted / lweighted and the baselines, as the paper writes them."""
    k = len(rewards)
    if name == "sum":
        return np.ones(k)
    if name == "avg":
        return np.full(k, 1.0 / k)
    if name.startswith("r-weighted"):
        r_min = min(rewards)
        adjusted = [r - r_min for r in rewards]
        total = sum(adjusted)
        w = np.array([(a / total if total else 1.0 / k) + 1.0 / h for a in adjusted])
    elif name.startswith("l-weighted"):
        total = sum(abs(l) for l in losses)
        w = np.array([(abs(l) / total if total else 1.0 / k) + 1.0 / h for l in losses])
    elif name == "fedavg":
        total = sum(samples)
        return np.array([n / total if total else 1.0 / k for n in samples])
    else:
        raise KeyError(name)
    return w / 2 if name.endswith("normalized") else w


finite = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False, allow_subnormal=False)


@st.composite
def rounds(draw):
    k = draw(st.integers(1, 8))
    rewards = draw(st.lists(finite, min_size=k, max_size=k))
    losses = draw(st.lists(finite, min_size=k, max_size=k))
    samples = draw(st.lists(st.integers(0, 10_000), min_size=k, max_size=k))
    h = draw(st.sampled_from([float(k), 1.0, 2.5, 16.0]))
    return rewards, losses, samples, h


def _scores(rule, rewards, losses, samples):
    return [rule.score(Update(r, l, n)) for r, l, n in zip(rewards, losses, samples)]


@pytest.mark.parametrize("name", AFFINE)
@settings(max_examples=150, deadline=None)
@given(case=rounds())
def test_weights_match_the_paper(name, case):
    rewards, losses, samples, h = case
    rule = make_rule(name)
    got = rule.weights(_scores(rule, rewards, losses, samples), h)
    want = naive_weights(name, rewards, losses, samples, h)
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("name", AFFINE)
@settings(max_examples=60, deadline=None)
@given(case=rounds(), seed=st.integers(0, 2**32 - 1), offset=st.sampled_from([0.0, 1e5]))
def test_streaming_sums_equal_the_naive_merge(name, case, seed, offset):
    """sum_i w_i g_i from running sums equals the naive formula to float32 precision."""
    rewards, losses, samples, h = case
    rewards = [r + offset for r in rewards]  # HumanoidStandup-sized returns
    rng = np.random.default_rng(seed)
    specs = [Spec("a", pb.FLOAT32, (5, 3)), Spec("b", pb.FLOAT32, (7,))]
    grads = [{s.name: rng.standard_normal(s.shape).astype(np.float32) for s in specs} for _ in rewards]
    rule = make_rule(name)
    scores = _scores(rule, rewards, losses, samples)
    sums = RoundSums(specs, weighted=True)
    for g, a in zip(grads, scores):
        sums.fold(g, a)
    alpha, beta = rule.coefficients(scores, h)
    merged = sums.merged(alpha, beta)
    w = naive_weights(name, rewards, losses, samples, h)
    # The affine form's own conditioning: the coefficient of S0, beta + alpha * a_ref, is a
    # float64 sum of two terms that cancel when the scores are nearly equal at a large offset
    # (alpha ~ 1 / spread): its rounding error is about eps * (|beta| + |alpha * a_ref|).
    c0_error = 4 * np.finfo(np.float64).eps * (abs(beta) + abs(alpha * (sums.a_ref or 0.0)))
    for s in specs:
        naive = sum(wi * g[s.name].astype(np.float64) for wi, g in zip(w, grads))
        scale = max(1.0, float(np.abs(w).sum()))
        s0 = np.abs(sum(g[s.name].astype(np.float64) for g in grads))
        np.testing.assert_allclose(merged[s.name].astype(np.float32), naive.astype(np.float32),
                                   rtol=1e-5, atol=1e-5 * scale + float(c0_error * s0.max()))



@pytest.mark.parametrize("name", AFFINE)
@settings(max_examples=60, deadline=None)
@given(case=rounds(), seed=st.integers(0, 2**32 - 1), magnitude=st.sampled_from([1.0, 1e30, 1e36]),
       exact=st.booleans())
def test_merge_bound_holds_every_value_of_the_merge(name, case, seed, magnitude, exact):
    """The bound the close uses to skip the merged update's finiteness check is at least
    every value of S0, S1 and the merge (computed in float64 here, exactly enough), and the
    merge it declares finite is finite in float32; it is what the step's check relies on."""
    rewards, losses, samples, h = case
    rng = np.random.default_rng(seed)
    specs = [Spec("a", pb.FLOAT32, (5, 3)), Spec("b", pb.FLOAT32, (7,))]
    grads = [{sp.name: (rng.standard_normal(sp.shape) * magnitude).astype(np.float32) for sp in specs}
             for _ in rewards]
    rule = make_rule(name)
    scores = _scores(rule, rewards, losses, samples)
    sums = RoundSums(specs, weighted=rule.scored, exact=exact or rule.scored)
    for g, a in zip(grads, scores):
        sums.fold(g, a)
    norms = [float(np.sqrt(sum(np.sum(np.float64(v) ** 2) for v in g.values()))) for g in grads]
    alpha, beta = rule.coefficients(scores, h)
    bound = sums.merge_bound(alpha, beta, scores, norms)
    with np.errstate(over="ignore", invalid="ignore"):
        merged = sums.merged(alpha, beta)
        out = {sp.name: np.empty(sp.shape, np.float32) for sp in specs}
        sums.merged_into(alpha, beta, out)
    held = [np.abs(sums.s0).max(initial=0), np.abs(sums.s0_narrow).max(initial=0)]
    held += [np.abs(sums.s1).max()] if sums.s1 is not None else []
    held += [np.abs(m).max() for m in merged.values()]
    assert all(float(x) <= bound * (1 + 1e-6) for x in held)
    if bound < float(np.finfo(np.float32).max) / 2:
        assert all(np.isfinite(v).all() for v in out.values())


H = 4.0


@pytest.mark.parametrize("name,rewards,losses,want", [
    # all rewards equal: the shares fall back to 1/k
    ("r-weighted", [5, 5, 5, 5], [1, 1, 1, 1], [0.25 + 0.25] * 4),
    # negative rewards: offset by the minimum; the worst keeps only 1/h
    ("r-weighted", [-10, -20, -30, -40], [1, 1, 1, 1], [30 / 60 + 0.25, 20 / 60 + 0.25, 10 / 60 + 0.25, 0.25]),
    # zero total loss: equal shares
    ("l-weighted", [1, 2, 3, 4], [0, 0, 0, 0], [0.5] * 4),
    # losses are taken by absolute value
    ("l-weighted", [0, 0, 0, 0], [-1, 1, -2, 0], [0.25 + 0.25, 0.25 + 0.25, 0.5 + 0.25, 0.25]),
    ("l-weighted-normalized", [0, 0, 0, 0], [1, 1, 1, 1], [0.25] * 4),
])
def test_edge_cases(name, rewards, losses, want):
    rule = make_rule(name)
    got = rule.weights(_scores(rule, rewards, losses, [1] * 4), H)
    np.testing.assert_allclose(got, want)


@pytest.mark.parametrize("name", ["r-weighted", "l-weighted"])
def test_weights_sum_to_two_and_normalized_to_one_when_h_is_k(name):
    rule, norm = make_rule(name), make_rule(name + "-normalized")
    rewards, losses = [3.0, -1.0, 7.0], [0.2, 0.5, 0.1]
    scores = _scores(rule, rewards, losses, [1, 1, 1])
    assert rule.weights(scores, 3).sum() == pytest.approx(2.0)
    assert norm.weights(scores, 3).sum() == pytest.approx(1.0)


@pytest.mark.parametrize("name", AFFINE)
def test_one_worker(name):
    rule = make_rule(name)
    w = rule.weights(_scores(rule, [3.0], [0.7], [10]), 1.0)
    assert w.shape == (1,) and np.isfinite(w).all()
    assert w[0] == pytest.approx(naive_weights(name, [3.0], [0.7], [10], 1.0)[0])


def test_unknown_rule_is_refused():
    with pytest.raises(ValueError, match="unknown aggregator"):
        make_rule("no-such-rule")


def test_the_paper_rules_are_affine_and_the_robust_ones_buffered():
    assert {"sum", "avg", "r-weighted", "l-weighted", "fedavg"} <= set(AFFINE)
    assert {n for n, r in RULES.items() if r.buffered} == {"median", "trimmed-mean", "krum"}


def test_payload_runs_fold_like_tensor_by_tensor():
    """A push in another order than the layout, with float32, float16 and float64 STATISTIC
    tensors: folding its payload run by run equals folding it tensor by tensor."""
    from rlps.wire import Spec, payload_views
    from rlps.v1 import parameter_server_pb2 as pb

    layout = [Spec("a", pb.FLOAT32, (3, 4)), Spec("b", pb.FLOAT32, (5,)), Spec("h", pb.FLOAT16, (6,)),
              Spec("c", pb.FLOAT32, (2,)), Spec("n", pb.FLOAT64, (3,), pb.STATISTIC)]
    order = [layout[i] for i in (1, 2, 0, 3, 4)]
    rng = np.random.default_rng(0)
    pushes = [{s.name: rng.standard_normal(s.shape).astype(s.numpy_dtype) for s in layout} for _ in range(3)]
    by_tensor, by_run = RoundSums(layout, weighted=True), RoundSums(layout, weighted=True)
    runs = by_run.plan(order)
    assert [(r.byte_offset, r.numel) for r in runs] == [(0, 5), (20, 6), (32, 12), (80, 2), (88, 3)]
    for i, p in enumerate(pushes):
        by_tensor.fold(p, 10.0 + i)
        by_run.fold_payload(b"".join(bytes(v) for v in payload_views(order, p)), runs, 10.0 + i)
    assert by_tensor.s0.tobytes() == by_run.s0.tobytes() and by_tensor.s1.tobytes() == by_run.s1.tobytes()
    for k, v in by_run.merged(0.3, 0.1).items():
        assert v.tobytes() == by_tensor.merged(0.3, 0.1)[k].tobytes()


@pytest.mark.parametrize("weighted", [False, True])
@pytest.mark.parametrize("n", [7, 3 * 65536 + 11])
def test_fold_measures_the_push_norm_and_clips_bit_identically(weighted, n):
    """The norm the fold measures is the float64 L2 norm over PARAMETER tensors only; folding with
    scale c equals folding c * g; a push that is not clipped folds exactly as before."""
    import math

    from rlps.server.numeric import checked_norm, clip_scale, push_norm
    from rlps.wire import payload_views

    layout = [Spec("a", pb.FLOAT32, (n,)), Spec("h", pb.FLOAT16, (5,)), Spec("n", pb.FLOAT64, (3,), pb.STATISTIC)]
    rng = np.random.default_rng(n)
    pushes = [{s.name: (rng.standard_normal(s.shape) * 10 ** i).astype(s.numpy_dtype) for s in layout}
              for i in range(3)]
    pushes[2]["a"][:4] = 1e30  # finite but huge: its squares overflow float32, not float64
    plain, clipped = RoundSums(layout, weighted=weighted), RoundSums(layout, weighted=weighted)
    runs = plain.plan(layout)
    for i, p in enumerate(pushes):
        payload = b"".join(bytes(v) for v in payload_views(layout, p))
        want = math.sqrt(math.fsum(float(x) ** 2 for k in ("a", "h") for x in p[k].astype(np.float64)))
        got = plain.fold_payload(payload, runs, 1.0 + i)
        assert checked_norm(payload, runs) == got  # the check's norm: the same chunks, the same bits
        # measured while folding in the push's precision; push_norm (for clipping) in float64
        assert got == pytest.approx(want, rel=1e-6) and push_norm(payload, runs) == pytest.approx(want, rel=1e-12)
        exact = push_norm(payload, runs)
        scale = clip_scale(exact, 5.0)
        assert (scale is None) == (exact <= 5.0) and clip_scale(exact, None) is None
        assert clipped.fold_payload(payload, runs, 1.0 + i, scale) == (None if scale else got)
    # the clipped sums: each push scaled to norm <= 5 (statistics never)
    scales = [min(1.0, 5.0 / math.sqrt(sum(float((p[k].astype(np.float64) ** 2).sum()) for k in ("a", "h"))))
              for p in pushes]
    off = clipped.offsets
    for k in ("a", "h"):
        naive = sum(c * p[k].astype(np.float64) for c, p in zip(scales, pushes))
        np.testing.assert_allclose(clipped.s0[off[k]:off[k] + naive.size], naive, rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(clipped.statistics()["n"], plain.statistics()["n"])
    # a bound no push reaches: the very same bytes as without clipping
    loose = RoundSums(layout, weighted=weighted)
    for i, p in enumerate(pushes):
        payload = b"".join(bytes(v) for v in payload_views(layout, p))
        loose.fold_payload(payload, runs, 1.0 + i, clip_scale(push_norm(payload, runs), 1e40))
    assert loose.s0.tobytes() == plain.s0.tobytes()
    assert not weighted or loose.s1.tobytes() == plain.s1.tobytes()


@pytest.mark.parametrize("weighted,exact", [(False, False), (False, True), (True, True)])
@pytest.mark.parametrize("split", [0, 2, 5])
def test_fold_many_is_bit_identical_to_folding_one_by_one(weighted, exact, split):
    """Folding pushes k at a time, block by block (a round's pushes that are in at one turn),
    gives the very bytes of folding them one by one, whichever pushes came before."""
    from rlps.wire import payload_views

    n = 2 * 65536 + 123
    layout = [Spec("a", pb.FLOAT32, (n,)), Spec("h", pb.FLOAT16, (7,)), Spec("d", pb.FLOAT64, (9,)),
              Spec("n", pb.FLOAT64, (3,), pb.STATISTIC)]
    rng = np.random.default_rng(split)
    pushes = [b"".join(bytes(v) for v in payload_views(layout, {
        s.name: (rng.standard_normal(s.shape) * 10 ** (i % 3)).astype(s.numpy_dtype) for s in layout}))
        for i in range(6)]
    scores = [float(x) for x in rng.standard_normal(6) * 100]
    one, many = RoundSums(layout, weighted, exact), RoundSums(layout, weighted, exact)
    runs = one.plan(layout)
    for p, sc in zip(pushes, scores):
        one.fold_payload(p, runs, sc, measure=False)
    for p, sc in zip(pushes[:split], scores[:split]):  # the first `split` one by one, then the rest at once
        many.fold_payload(p, runs, sc, measure=False)
    many.fold_many(pushes[split:], runs, scores[split:])
    assert many.count == one.count == 6 and many.a_ref == one.a_ref
    assert many.s0.tobytes() == one.s0.tobytes() and many.s0_narrow.tobytes() == one.s0_narrow.tobytes()
    assert not weighted or many.s1.tobytes() == one.s1.tobytes()
    assert one.merged(0.3, 0.1)["a"].tobytes() == many.merged(0.3, 0.1)["a"].tobytes()


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("where", ["a:first", "a:last", "h", "b", "n"])
def test_checked_norm_refuses_any_non_finite_value(bad, where):
    """The check that also measures the norm finds a NaN or inf in any tensor, dtype and chunk,
    statistics included, and among finite values whose squares overflow (1e30 in float32)."""
    from rlps.server.numeric import checked_norm
    from rlps.wire import payload_views

    n = 3 * 65536 + 11
    layout = [Spec("a", pb.FLOAT32, (n,)), Spec("h", pb.FLOAT16, (5,)), Spec("b", pb.BFLOAT16, (70000,)),
              Spec("n", pb.FLOAT64, (3,), pb.STATISTIC)]
    runs = RoundSums(layout, weighted=False).plan(layout)
    rng = np.random.default_rng(3)
    push = {s.name: rng.standard_normal(s.shape).astype(np.float32 if s.dtype == pb.BFLOAT16 else s.numpy_dtype)
            for s in layout}
    push["a"][n // 2] = 1e30

    def payload(p):
        return b"".join(bytes(v) for v in payload_views(layout, {**p, "b": torch.from_numpy(p["b"]).to(torch.bfloat16)}))

    assert checked_norm(payload(push), runs) > 1e30
    name, _, pos = where.partition(":")
    push[name][-1 if pos == "last" else 0] = bad
    assert checked_norm(payload(push), runs) is None


@pytest.mark.parametrize("n", [9, 2 * 65536 + 5])
def test_unweighted_sums_add_float32_parameters_in_float32(n):
    """exact=False (--sum-dtype auto, unscored rules): float32 and float16 PARAMETER tensors are
    summed in float32 in fold order, bit for bit what a plain float32 loop gives; float64
    parameters and the statistics stay float64; payload runs and tensors give the same bytes."""
    from rlps.wire import payload_views

    layout = [Spec("a", pb.FLOAT32, (n,)), Spec("d", pb.FLOAT64, (4,)), Spec("h", pb.FLOAT16, (6,)),
              Spec("n", pb.FLOAT64, (3,), pb.STATISTIC), Spec("e", pb.FLOAT32, (0,))]
    rng = np.random.default_rng(n)
    pushes = [{s.name: (rng.standard_normal(s.shape) * 3).astype(s.numpy_dtype) for s in layout} for _ in range(5)]
    narrow, exact, by_run = (RoundSums(layout, weighted=False, exact=False), RoundSums(layout, weighted=False),
                             RoundSums(layout, weighted=False, exact=False))
    assert narrow.s0_narrow.dtype == np.float32 and narrow.s0_narrow.size == n + 6 and narrow.s0.size == 7
    runs = by_run.plan(layout)
    for p in pushes:
        narrow.fold(p, 0.0)
        exact.fold(p, 0.0)
        by_run.fold_payload(b"".join(bytes(v) for v in payload_views(layout, p)), runs, 0.0)
    got, want64 = narrow.merged(0.0, 0.5), exact.merged(0.0, 0.5)
    for k in ("a", "h"):
        acc = pushes[0][k].astype(np.float32)
        for p in pushes[1:]:
            acc = acc + p[k].astype(np.float32)  # float32 additions, in order
        assert got[k].tobytes() == (acc.astype(np.float64) * 0.5).tobytes()
        np.testing.assert_allclose(got[k], want64[k], rtol=1e-5, atol=1e-5)
    for k in ("d",):
        assert got[k].tobytes() == want64[k].tobytes()
    assert narrow.statistics()["n"].tobytes() == exact.statistics()["n"].tobytes()
    assert by_run.s0_narrow.tobytes() == narrow.s0_narrow.tobytes() and by_run.s0.tobytes() == narrow.s0.tobytes()
    # a narrow lane that holds no element (only an empty float32 tensor) still folds and merges
    empty = RoundSums([layout[1], layout[4]], weighted=False, exact=False)
    empty.fold({"e": pushes[0]["e"], "d": pushes[0]["d"]}, 0.0)
    assert empty.merged(0.0, 1.0)["d"].tobytes() == pushes[0]["d"].tobytes()
    # weighted rules ignore exact=False: S0 and S1 stay float64
    w = RoundSums(layout, weighted=True, exact=False)
    assert w.s0_narrow.size == 0 and w.s0.dtype == np.float64 and w.s0.size == n + 13


def test_merged_views_are_the_sums_when_the_merge_is_the_identity():
    """Baseline-sum's merge is S0 itself: the step reads views of the sums (the same bytes
    merged_into writes) instead of a copy; any other coefficient, an S1 term or a tensor summed
    in another dtype than its update buffer's needs the computed merge (None)."""
    layout = [Spec("a", pb.FLOAT32, (3, 5)), Spec("d", pb.FLOAT64, (4,)), Spec("n", pb.FLOAT64, (2,), pb.STATISTIC)]
    dtypes = {"a": np.dtype(np.float32), "d": np.dtype(np.float64)}
    rng = np.random.default_rng(1)
    sums = RoundSums(layout, weighted=False, exact=False)
    for i in range(3):
        sums.fold({s.name: rng.standard_normal(s.shape).astype(s.numpy_dtype) for s in layout}, float(i))
    views = sums.merged_views(0.0, 1.0, dtypes)
    want = {n: np.empty(s.shape, dtypes[n]) for n, s in (("a", layout[0]), ("d", layout[1]))}
    sums.merged_into(0.0, 1.0, want)
    assert views is not None and all(views[n].tobytes() == want[n].tobytes() and views[n].shape == want[n].shape
                                     for n in want)
    assert np.shares_memory(views["a"], sums.s0_narrow)
    assert sums.merged_views(0.0, 1 / 3, dtypes) is None  # avg: a multiply
    assert RoundSums(layout, weighted=False, exact=True).merged_views(0.0, 1.0, dtypes) is None  # float64 sums
    weighted = RoundSums(layout, weighted=True)
    weighted.fold({s.name: np.ones(s.shape, s.numpy_dtype) for s in layout}, 2.0)
    assert weighted.merged_views(0.5, 0.0, {"a": np.dtype(np.float64), "d": np.dtype(np.float64)}) is None
