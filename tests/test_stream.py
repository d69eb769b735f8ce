"""Streaming sweeps (`stream_sweep`): the on-the-fly reduction against the same
runs held in memory (`sweep` + `summarise`, `numpy.quantile`), the shards on disk,
independence of the block size, and the quantile sketch's error bound."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, strategies as hs
from hypothesis.extra import numpy as hnp

import jaxcmsd as jc
from jaxcmsd import paper
from jaxcmsd._stream import _Sketch

N = 1001
KEY = jax.random.key(7)


@pytest.fixture(scope="module")
def setup():
    a1, a2, b0 = paper.table3_matrices(3000)
    model = jc.PolynomialModel([a1, a2], [b0])
    ctrl = jc.LinearController(jnp.asarray(paper.K1), 5.0)

    def sample(idx):
        # Run i's initial state from fold_in(KEY, i): wide enough that some escape
        # (about 16 %); the others do not converge within 3 s.
        x0 = jax.vmap(
            lambda i: jax.random.uniform(
                jax.random.fold_in(KEY, i), (4,), minval=-20.0, maxval=20.0
            )
        )(idx)
        return jc.Scenarios(x0, model)

    obj = jc.settling_cost(paper.TE)
    full = jc.sweep(
        ctrl, sample(jnp.arange(N)), 300, objective=obj, chunk_size=32, tol=0.05
    )
    return ctrl, sample, obj, full


def _lower_quantile(v, q):
    return np.sort(v)[math.floor(q * (len(v) - 1))]


def test_stream_equals_the_runs_in_memory(setup, tmp_path):
    ctrl, sample, obj, full = setup
    s = jc.stream_sweep(ctrl, sample, N, 300, objective=obj, chunk_size=32, tol=0.05,
                        chunks_per_block=4, runs_dir=tmp_path / "runs",
                        progress=False)  # fmt: skip
    ref = jc.summarise(full)
    assert s.n == ref["n"] == N and s.counts == ref["counts"]
    assert s.blocks == math.ceil(N / 128)
    assert len(s.counts) >= 2 and s.failure_rate > 0.05, s.counts  # masks matter
    assert s.success_rate == ref["success_rate"]
    assert s.failure_rate == ref["failure_rate"]
    np.testing.assert_allclose(s.cost_mean, ref["cost_mean"], rtol=1e-12)
    np.testing.assert_allclose(s.value_mean, ref["value_mean"], rtol=1e-12)
    ok = ~np.asarray(jc.run_failed(full.status))
    for name in ("cost", "value"):
        v = np.asarray(getattr(full, name))[ok]
        for q, got in getattr(s, f"{name}_quantiles").items():
            want = _lower_quantile(v, float(q))
            assert abs(got - want) <= s.accuracy * abs(want) * (1 + 1e-12), (name, q)
    back = jc.load_runs(tmp_path / "runs")
    np.testing.assert_allclose(back.cost, full.cost, rtol=1e-12)
    np.testing.assert_allclose(back.value, full.value, rtol=1e-12)
    np.testing.assert_array_equal(back.status, full.status)
    np.testing.assert_allclose(back.final_states, full.final_states, rtol=1e-12,
                               atol=1e-300)  # fmt: skip


def test_block_size_does_not_change_the_summary(setup):
    ctrl, sample, obj, _ = setup
    a = jc.stream_sweep(ctrl, sample, N, 100, objective=obj, chunk_size=32,
                        chunks_per_block=4, progress=False)  # fmt: skip
    b = jc.stream_sweep(ctrl, sample, N, 100, objective=obj, chunk_size=64,
                        chunks_per_block=8, progress=False)  # fmt: skip
    assert a.counts == b.counts and a.blocks != b.blocks
    np.testing.assert_allclose(a.cost_mean, b.cost_mean, rtol=1e-12)
    for q in a.cost_quantiles:
        np.testing.assert_allclose(a.cost_quantiles[q], b.cost_quantiles[q],
                                   rtol=2 * a.accuracy)  # fmt: skip


def test_bad_arguments_are_clear_errors(setup):
    ctrl, sample, obj, _ = setup
    with pytest.raises(ValueError, match="n_runs"):
        jc.stream_sweep(ctrl, sample, 0, 10, progress=False)
    with pytest.raises(ValueError, match="accuracy"):
        jc.stream_sweep(ctrl, sample, 10, 10, accuracy=0.0, progress=False)
    with pytest.raises(ValueError, match="must return 4 scenarios"):
        jc.stream_sweep(ctrl, lambda idx: sample(idx[:2]), 10, 10, chunk_size=4,
                        chunks_per_block=1, progress=False)  # fmt: skip
    with pytest.raises(ValueError, match="manifest"):
        jc.load_runs("/nonexistent/runs")


_values = hnp.arrays(
    np.float64,
    hs.integers(1, 400),
    elements=hs.one_of(
        hs.floats(-1e12, 1e12, allow_nan=False),
        hs.floats(1e-200, 1e-150),
        hs.just(0.0),
    ),
)


@given(_values, hs.sampled_from([0.001, 0.01, 0.05]))
def test_sketch_quantiles_are_within_the_relative_accuracy(values, accuracy):
    sk = _Sketch(accuracy)
    for part in np.array_split(values, 3):
        sk.add(part)
    assert sk.n == values.size
    for q in (0.0, 0.01, 0.25, 0.5, 0.9, 1.0):
        want = _lower_quantile(values, q)
        got = sk.quantile(q)
        tiny = np.finfo(np.float64).tiny
        if abs(want) < tiny:
            assert got == 0.0
        else:
            assert abs(got - want) <= accuracy * abs(want) * (1 + 1e-9), (q, got, want)


def test_foreign_shards_and_non_finite_values_are_not_passed_on(setup, tmp_path):
    import shutil

    import equinox as eqx

    ctrl, sample, _, full = setup

    class Capped(eqx.Module):
        def per_run(self, runs):
            return jnp.where(runs.cost > 1e4, jnp.inf, runs.cost)

    kw = dict(chunk_size=32, chunks_per_block=4, tol=0.05, progress=False)
    s = jc.stream_sweep(ctrl, sample, N, 300, objective=Capped(),
                        runs_dir=tmp_path / "a", **kw)  # fmt: skip
    ok = ~np.asarray(jc.run_failed(full.status))
    cost = np.asarray(full.cost)[ok]
    assert s.nonfinite == {"cost": 0, "value": int(np.sum(cost > 1e4))} != {}
    assert s.nonfinite["value"] > 0
    np.testing.assert_allclose(s.value_mean, cost[cost <= 1e4].mean(), rtol=1e-12)
    assert all(np.isfinite(v) for v in s.value_quantiles.values())
    # A shard of another sweep copied in is refused.
    jc.stream_sweep(ctrl, sample, N, 200, runs_dir=tmp_path / "b", **kw)
    shutil.copy(tmp_path / "b" / "runs-000001.npz", tmp_path / "a" / "runs-000001.npz")
    with pytest.raises(ValueError, match="another sweep"):
        jc.load_runs(tmp_path / "a")
