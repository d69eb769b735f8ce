"""Monte-Carlo sweeps: chunked and sharded results equal the plain vmapped runs."""

import functools
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcmsd as jc
from jaxcmsd import paper

# The closed-loop studies here run the fixed-step integrator (the form sweeps and tuning
# use for speed; its accuracy against the adaptive default is tested below).
FIXED = jc.Integrator.fixed_step()
closed_loop_runs = functools.partial(jc.closed_loop_runs, integrator=FIXED)
sweep = functools.partial(jc.sweep, integrator=FIXED)
tune_qr = functools.partial(jc.tune_qr, integrator=FIXED)

PLANT = jc.CMSDParams.paper("table3")


@pytest.fixture(scope="module")
def controller():
    return jc.LinearController(jnp.asarray(paper.K1), 5.0)


def test_a_sweep_never_materialises_the_trajectories():
    """A sweep keeps costs, statuses and final states only, so its compiled program
    holds no trajectory: the cost is summed and the final state kept in the scan's
    carry (this test's program on the code before that: 18 MB of temporary buffers,
    the stacked states, inputs and the adaptive law's gains). Also under the caller's
    `jit`, with the same result as outside it."""
    a, b = PLANT.discretise(paper.TE)
    k, _, _ = jc.dlqr(a, b, jnp.eye(4), 0.01 * jnp.eye(2))
    ctrl = jc.AdaptiveLQR.from_model(a, b, k, jnp.eye(4), 0.01 * jnp.eye(2),
                                     forgetting=0.999, dither=0.05,
                                     key=jax.random.key(0))  # fmt: skip
    x0s = jc.sample_initial_states(jax.random.key(1), 64, 0.5)
    n_steps = 2000

    def summaries(c, x0s):
        res = sweep(c, jc.Scenarios(x0s, PLANT), n_steps, dt=paper.TE,
                    chunk_size=64)  # fmt: skip
        return res.cost, res.status, res.final_states

    compiled = jax.jit(summaries).lower(ctrl, x0s).compile()
    # (Final states sliced from the stacked states keep those: 4.3 MB, measured once
    # with `_summaries` patched to slice them.)
    states_bytes = 64 * (n_steps + 1) * 4 * 8
    assert compiled.memory_analysis().temp_size_in_bytes < states_bytes / 4
    for got, want in zip(compiled(ctrl, x0s), summaries(ctrl, x0s)):
        np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-15)


def test_sweep_chunks_equal_vmapped_runs_and_summaries_match_numpy(controller):
    key = jax.random.key(2)
    x0s = jnp.concatenate([
        jc.sample_initial_states(key, 9, 2.0),
        jnp.array([[6.0, 0, 6.0, 0]]),  # escapes
    ])  # fmt: skip
    plants = jc.sample_params(jax.random.key(3), 10, PLANT, 0.2, fields=("m1", "k1"))
    scenarios = jc.Scenarios(x0s, plants)
    objective = jc.settling_cost(paper.TE)
    runs = closed_loop_runs(controller, scenarios, 150, dt=paper.TE)
    for chunk in (3, 64):  # padded chunks, one chunk
        res = sweep(controller, scenarios, 150, dt=paper.TE, objective=objective,
                       chunk_size=chunk, devices=1)  # fmt: skip
        np.testing.assert_allclose(res.cost, runs.cost, rtol=1e-12)
        np.testing.assert_array_equal(res.status, runs.status)
        np.testing.assert_allclose(res.value, objective.per_run(runs), rtol=1e-12)
        np.testing.assert_allclose(res.final_states, runs.states[:, -1], atol=1e-14)
    summary = jc.summarise(res)
    status = np.asarray(runs.status)
    assert summary["n"] == 10
    assert summary["counts"]["escaped"] == 1 == int(np.sum(status == jc.ESCAPED))
    assert summary["failure_rate"] == pytest.approx(0.1)
    assert summary["success_rate"] == pytest.approx(np.mean(status == 0))
    ok = status != jc.ESCAPED
    cost = np.asarray(runs.cost)[ok]
    assert summary["cost_mean"] == pytest.approx(cost.mean(), rel=1e-12)
    assert summary["cost_quantiles"]["0.5"] == pytest.approx(np.median(cost), rel=1e-12)
    # A shared plant and a model as the plant work too.
    shared = sweep(controller, jc.Scenarios(x0s[:4], PLANT), 150, dt=paper.TE,
                      devices=1)  # fmt: skip
    single = jc.rollout_plant(PLANT, controller, x0s[2], 150, paper.TE)
    np.testing.assert_allclose(shared.cost[2], single.cost, rtol=1e-9)
    a1, a2, b0 = paper.table3_matrices(3000)
    model = jc.PolynomialModel([a1, a2], [b0])
    on_model = sweep(controller, jc.Scenarios(x0s[:4], model), 150, chunk_size=3)
    ref = jc.rollout_model(model, controller, x0s[3], 150)
    np.testing.assert_allclose(on_model.cost[3], ref.cost, rtol=1e-12)


def test_sweep_bad_arguments(controller):
    sc = jc.Scenarios(jnp.zeros((2, 4)), PLANT)
    with pytest.raises(ValueError, match="dt .* is required"):
        sweep(controller, sc, 10)
    with pytest.raises(ValueError, match="chunk_size must be a positive int"):
        sweep(controller, sc, 10, dt=paper.TE, chunk_size=0)
    with pytest.raises(ValueError, match="scenarios must be a jaxcmsd.Scenarios"):
        sweep(controller, jnp.zeros((2, 4)), 10, dt=paper.TE)
    with pytest.raises(ValueError, match="per_run"):
        sweep(controller, sc, 10, dt=paper.TE, objective=lambda r: 0.0)


_SHARDED = textwrap.dedent(
    """
    import jax, jax.numpy as jnp, numpy as np, optax
    jax.config.update("jax_enable_x64", True)
    import functools
    import jaxcmsd as jc
    from jaxcmsd import paper
    sweep = functools.partial(jc.sweep, integrator=jc.Integrator.fixed_step())
    tune_qr = functools.partial(jc.tune_qr, integrator=jc.Integrator.fixed_step())
    assert len(jax.devices()) == 4, jax.devices()
    plant = jc.CMSDParams.paper("table3")
    ctrl = jc.LinearController(jnp.asarray(paper.K1), 5.0)
    x0s = jc.sample_initial_states(jax.random.key(0), 10)  # not a multiple of 4
    sc = jc.Scenarios(x0s, jc.sample_params(jax.random.key(1), 10, plant,
                                          fields=("m1", "m2", "k1", "k2")))
    obj = jc.settling_cost(paper.TE)
    kw = dict(dt=paper.TE, objective=obj, chunk_size=2)
    a = sweep(ctrl, sc, 100, devices=None, **kw)
    b = sweep(ctrl, sc, 100, devices=1, **kw)
    np.testing.assert_allclose(a.cost, b.cost, rtol=1e-13)
    np.testing.assert_allclose(a.value, b.value, rtol=1e-13)
    np.testing.assert_array_equal(a.status, b.status)
    # A controller with non-array parts (a plain function) shards too.
    k = jnp.asarray(paper.K1)
    fn = lambda x: jnp.clip(-k @ x, -5.0, 5.0)  # noqa: E731
    c = sweep(fn, sc, 100, devices=None, **kw)
    np.testing.assert_allclose(c.cost, b.cost, rtol=1e-13)
    a1, a2, b0 = paper.table3_matrices(3000)
    design = jc.LQRDesign(jc.PolynomialModel([a1, a2], [b0]), 2, u_max=5.0)
    t = dict(n_steps=100, dt=paper.TE, iterations=2, progress=False)
    # Sizes the 4 devices do not divide (7 training, 3 held-out scenarios): padded,
    # and the padding changes neither the objective nor its gradient.
    train, test = sc[:7], sc[7:]
    r4 = tune_qr(design, obj, jc.DiagonalWeights.paper(), optax.adam(0.1), train,
                    test, devices=None, **t)
    r1 = tune_qr(design, obj, jc.DiagonalWeights.paper(), optax.adam(0.1), train,
                    test, devices=1, **t)
    np.testing.assert_allclose(r4.history.loss, r1.history.loss, rtol=1e-11)
    np.testing.assert_allclose(r4.history.test_loss, r1.history.test_loss,
                               rtol=1e-11)
    np.testing.assert_allclose(r4.Q, r1.Q, rtol=1e-10)
    np.testing.assert_allclose(r4.R, r1.R, rtol=1e-10)
    # The padded runs are really there (the last scenario repeated) and cut off:
    # the loss is the mean over the 7, not over 8 with the last counted twice.
    import equinox as eqx
    grow = lambda a: jnp.concatenate([a, a[-1:]])  # noqa: E731
    arrays, static = eqx.partition(train.plant, eqx.is_inexact_array)
    padded = jc.Scenarios(grow(train.x0s),
                          eqx.combine(jax.tree.map(grow, arrays), static), True)
    r8 = tune_qr(design, obj, jc.DiagonalWeights.paper(), optax.adam(0.1), padded,
                 devices=1, **dict(t, iterations=0))
    assert abs(r8.history.loss[0] - r1.history.loss[0]) > 1e-9 * r1.history.loss[0]
    print("SHARDED-OK", len(jax.devices()))
    """
)


@pytest.mark.slow
def test_sharded_sweep_and_tuning_equal_unsharded_on_four_cpu_devices():
    env = dict(os.environ)
    env["XLA_FLAGS"] = (
        env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4"
    )
    env["JAX_PLATFORMS"] = "cpu"
    out = subprocess.run(
        [sys.executable, "-c", _SHARDED], env=env, capture_output=True, text=True,
        timeout=600,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-4000:]
    assert "SHARDED-OK 4" in out.stdout
