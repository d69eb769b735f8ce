"""Q/R parametrisations, the differentiable design map, closed-loop objectives that
survive failed runs, and `tune_qr` (issue: gradient-based Q/R tuning)."""

import functools
import io

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from helpers import scipy_closed_loop

import jaxcmsd as jc
import jaxcmsd.systems
from jaxcmsd import paper

# The closed-loop studies here run the fixed-step integrator (the form sweeps and tuning
# use for speed; its accuracy against the adaptive default is tested below).
FIXED = jc.Integrator.fixed_step()
closed_loop_runs = functools.partial(jc.closed_loop_runs, integrator=FIXED)
sweep = functools.partial(jc.sweep, integrator=FIXED)
tune_qr = functools.partial(jc.tune_qr, integrator=FIXED)

PLANT = jc.CMSDParams.paper("table3")
N_STEPS = 200  # 2 s: short, but the saturation at 5 N is active from +-2 m
X0S = jnp.array(
    [[2.0, 0, -1.5, 0], [-1.8, 0, 1.9, 0], [0.7, 0, 0.1, 0], [1.2, 0, 1.6, 0]]
)


@pytest.fixture(scope="module")
def model():
    """The paper's model as printed in Table III (A1, A2, B0): K2 = B0^+ A2 != 0."""
    a1, a2, b0 = paper.table3_matrices(3000)
    return jc.PolynomialModel([a1, a2], [b0])


@pytest.fixture(scope="module")
def design(model):
    return jc.LQRDesign(model, degree=2, u_max=5.0)


def test_weight_parametrisations_round_trip_and_are_positive_definite():
    d = jc.DiagonalWeights.paper()
    q, r = d.matrices()
    np.testing.assert_allclose(q, np.eye(4))
    np.testing.assert_allclose(r, 0.01 * np.eye(2))
    c = jc.CholeskyWeights.paper()
    for a, b in zip(c.matrices(), (q, r)):
        np.testing.assert_allclose(a, b, atol=1e-15)
    rng = np.random.default_rng(0)
    g = rng.normal(size=(4, 4))
    q_full = g @ g.T + 0.1 * np.eye(4)
    r_full = np.array([[0.02, 0.005], [0.005, 0.01]])
    back = jc.CholeskyWeights.from_matrices(q_full, r_full).matrices()
    np.testing.assert_allclose(back[0], q_full, rtol=1e-12)
    np.testing.assert_allclose(back[1], r_full, rtol=1e-12)
    # Any unconstrained parameters give symmetric positive definite weights.
    w = jc.CholeskyWeights(rng.normal(size=(4, 4)) * 3, rng.normal(size=(2, 2)) * 3)
    for m in w.matrices():
        np.testing.assert_allclose(m, m.T, atol=1e-12)
        assert np.linalg.eigvalsh(np.asarray(m)).min() > 0
    diag = jc.DiagonalWeights.from_matrices(np.diag([1.0, 2, 3, 4]), np.diag([5.0, 6]))
    np.testing.assert_allclose(np.diag(diag.matrices()[0]), [1, 2, 3, 4], rtol=1e-14)
    with pytest.raises(ValueError, match="log_q and log_r must be vectors"):
        jc.DiagonalWeights(np.float64(0.0), np.zeros(2))
    with pytest.raises(ValueError, match=r"q_factor must have shape \(k, k\)"):
        jc.CholeskyWeights(np.zeros((4, 3)), np.zeros((2, 2)))
    with pytest.raises(ValueError, match="Q must be diagonal"):
        jc.DiagonalWeights.from_matrices(q_full, np.eye(2))
    with pytest.raises(ValueError, match="R must have a positive diagonal"):
        jc.DiagonalWeights.from_matrices(np.eye(4), np.diag([1.0, 0.0]))
    with pytest.raises(ValueError, match="Q must be positive definite"):
        jc.CholeskyWeights.from_matrices(np.diag([1.0, 1, 1, -1]), np.eye(2))
    with pytest.raises(ValueError, match="R must be symmetric"):
        jc.CholeskyWeights.from_matrices(np.eye(4), np.array([[1.0, 0.5], [0, 1]]))
    with pytest.raises(ValueError, match="same leading axes"):
        jc.DiagonalWeights(np.zeros((3, 4)), np.zeros(2))
    # A batch of weights gives a batch of matrices; integers become floats.
    qb, rb = jc.DiagonalWeights(np.zeros((3, 4)), np.zeros((3, 2))).matrices()
    assert qb.shape == (3, 4, 4) and rb.shape == (3, 2, 2)
    assert jnp.issubdtype(jc.DiagonalWeights([0, 0], [0]).log_q.dtype, jnp.floating)
    # Not weakly typed: the optimizer's updates do not change the jit cache key.
    assert not jc.DiagonalWeights.paper().log_r.weak_type


def test_design_is_dlqr_plus_kronecker_gains_and_vmaps_over_weights(model, design):
    q, r = np.diag([1.0, 2.0, 3.0, 0.5]), np.diag([0.01, 0.03])
    gains, ok = design.gains(q, r)
    assert bool(ok)
    k1, _, _ = jc.dlqr(model.A[0], model.B[0], q, r)
    np.testing.assert_allclose(gains[0], k1, rtol=1e-10)
    np.testing.assert_allclose(
        gains[1], np.linalg.pinv(np.asarray(model.B[0])) @ np.asarray(model.A[1]),
        rtol=1e-8, atol=1e-12,
    )  # fmt: skip
    ctrl = design(q, r)
    assert float(jnp.max(jnp.abs(ctrl(jnp.array([50.0, 0, -50, 0]))))) == 5.0
    # A sweep over designs is a vmap over weights.
    batch = jc.DiagonalWeights(
        jnp.log(jnp.array([[1.0, 1, 1, 1], [1.0, 2, 3, 0.5]])),
        jnp.log(jnp.array([[0.01, 0.01], [0.01, 0.03]])),
    )
    k1s = jax.jit(jax.vmap(lambda w: design.from_weights(w)[0].gains[0]))(batch)
    np.testing.assert_allclose(k1s[1], k1, rtol=1e-10)
    np.testing.assert_allclose(k1s[0], jc.lqr_gain(model.A[0], model.B[0],
                                                   np.eye(4), 0.01 * np.eye(2)),
                               rtol=1e-10)  # fmt: skip


def _settling_loss(design, scenarios):
    objective = jc.settling_cost(paper.TE)

    @jax.jit
    def loss(weights):
        ctrl, _ = design.from_weights(weights)
        return objective(closed_loop_runs(ctrl, scenarios, N_STEPS, dt=paper.TE))

    return loss


@pytest.mark.parametrize("kind", ["diagonal", "cholesky"])
def test_gradient_through_dare_gains_and_plant_matches_finite_differences(design, kind):
    scenarios = jc.Scenarios(X0S, PLANT)
    loss = _settling_loss(design, scenarios)
    if kind == "diagonal":
        w = jc.DiagonalWeights(
            jnp.array([0.1, -0.2, 0.3, 0.0]), jnp.log(jnp.array([0.01, 0.02]))
        )
    else:
        rng = np.random.default_rng(3)
        lower = 0.05 * np.tril(rng.normal(size=(2, 2)), -1)
        w = jc.CholeskyWeights(
            jnp.asarray(0.2 * rng.normal(size=(4, 4))),
            jnp.asarray(np.diag(np.log([0.1, 0.12])) + lower),
        )
    g = jax.grad(loss)(w)
    leaves, treedef = jax.tree.flatten(w)
    g_leaves = jax.tree.leaves(g)
    assert all(np.all(np.isfinite(x)) for x in g_leaves)
    eps = 1e-6
    checked = 0
    for li, leaf in enumerate(leaves):
        for idx in [(0,), (1,)] if leaf.ndim == 1 else [(1, 0), (0, 0), (1, 1)]:

            def shifted(s):
                new = list(leaves)
                new[li] = leaf.at[idx].add(s)
                return float(loss(jax.tree.unflatten(treedef, new)))

            fd = (shifted(eps) - shifted(-eps)) / (2 * eps)
            np.testing.assert_allclose(g_leaves[li][idx], fd, rtol=2e-5, atol=1e-6)
            checked += 1
    assert checked >= 4


def test_fixed_step_runs_match_the_adaptive_default_and_scipy(design):
    ctrl = design(np.eye(4), 0.01 * np.eye(2))
    scenarios = jc.Scenarios(X0S[:2], PLANT)
    fast = closed_loop_runs(ctrl, scenarios, N_STEPS, dt=paper.TE)
    accurate = jax.vmap(
        lambda x0: jc.rollout_plant(PLANT, ctrl, x0, N_STEPS, paper.TE)
    )(scenarios.x0s)
    # The default integrator of closed_loop_runs is the adaptive one of rollout_plant.
    default = jc.closed_loop_runs(ctrl, scenarios, N_STEPS, dt=paper.TE)
    np.testing.assert_allclose(default.states, accurate.states, rtol=1e-12, atol=1e-14)
    # The documented "~1e-13 relative" at Te = 0.01 s (measured 1.5e-13).
    np.testing.assert_allclose(fast.cost, accurate.cost, rtol=1e-12)
    np.testing.assert_allclose(fast.states, accurate.states, atol=1e-11)
    # The one-step fast path is exactly diffeqsolve's single step.
    import diffrax

    kw = dict(solver=diffrax.Tsit5(), stepsize_controller=diffrax.ConstantStepSize())
    one = jc.rollout_plant(PLANT, ctrl, X0S[0], 50, paper.TE, max_steps=1, **kw)
    loop = jc.rollout_plant(PLANT, ctrl, X0S[0], 50, paper.TE, max_steps=4, **kw)
    np.testing.assert_allclose(one.states, loop.states, rtol=1e-14, atol=1e-15)
    # One Bosh3 step per sample (the step of the report's tuning study and region of
    # attraction): on these quadratic-cost, saturated runs its costs are within 1e-6
    # of the adaptive default (measured 4e-7), and they differ from one Tsit5 step's
    # by more than 1e-9 (the solver is really switched).
    third = closed_loop_runs(ctrl, scenarios, N_STEPS, dt=paper.TE,
                             integrator=paper.THIRD_ORDER_STEP)
    np.testing.assert_allclose(third.cost, accurate.cost, rtol=1e-6)
    assert np.max(np.abs(np.asarray(third.cost / fast.cost) - 1)) > 1e-9
    # And an independent SciPy DOP853 sampled-data loop of the same controller.
    xs, us = scipy_closed_loop(PLANT, lambda x: np.asarray(ctrl(jnp.asarray(x))),
                               np.asarray(X0S[0]), N_STEPS, paper.TE)  # fmt: skip
    np.testing.assert_allclose(fast.states[0], xs, atol=1e-8)


def test_failed_runs_get_a_finite_penalty_and_no_nan_gradient(model):
    # At |u| <= 0.5 N the softening springs win from 2 m: those runs escape.
    weak = jc.LQRDesign(model, degree=2, u_max=0.5)
    x0s = jnp.array([[2.0, 0, -1.5, 0], [0.3, 0, 0.1, 0], [-2.0, 0, 2.0, 0]])
    scenarios = jc.Scenarios(x0s, PLANT)
    objective = jc.settling_cost(paper.TE, failure_penalty=1e4)
    w = jc.DiagonalWeights.paper()

    def parts(w):
        ctrl, _ = weak.from_weights(w)
        runs = closed_loop_runs(ctrl, scenarios, 400, dt=paper.TE)
        return objective(runs), runs

    value, runs = jax.jit(parts)(w)
    bad = np.asarray(jc.status_name(runs.status)) == "escaped"
    assert bad.sum() >= 1 and (~bad).sum() >= 1
    per_run = np.asarray(objective.per_run(runs))
    expected = (per_run[~bad].sum() + 1e4 * bad.sum()) / len(bad)
    np.testing.assert_allclose(value, expected, rtol=1e-12)
    grad = jax.grad(lambda w: parts(w)[0])(w)
    for leaf in jax.tree.leaves(grad):
        assert np.all(np.isfinite(leaf))
    # The penalty is a constant: the gradient is that of the surviving runs alone.
    good = jc.Scenarios(x0s[~bad], PLANT)

    def survivors(w):
        ctrl, _ = weak.from_weights(w)
        runs = closed_loop_runs(ctrl, good, 400, dt=paper.TE)
        return jnp.sum(objective.per_run(runs)) / len(bad)

    ref = jax.grad(survivors)(w)
    for a, b in zip(jax.tree.leaves(grad), jax.tree.leaves(ref)):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12)


def test_objective_matches_a_numpy_sum():
    rng = np.random.default_rng(5)
    states = rng.normal(size=(3, 11, 4))
    inputs = rng.normal(size=(3, 10, 2)) * 3
    runs = jc.Rollout(jnp.asarray(states), jnp.asarray(inputs), jnp.zeros(3),
                      jnp.array([0, 1, 4]))  # fmt: skip
    q, r = np.diag([1.0, 2, 3, 4]), np.diag([0.1, 0.2])
    obj = jc.ClosedLoopObjective(q, r, 0.1, time_power=1.0, input_limit=2.0,
                                 input_weight=7.0, failure_penalty=123.0)  # fmt: skip
    t = np.arange(10) * 0.1
    x = states[:, :-1]
    ref = (
        np.einsum("k,bki,ij,bkj->b", t, x, q, x)
        + np.einsum("bki,ij,bkj->b", inputs, r, inputs)
        + 7.0 * np.sum(np.maximum(np.abs(inputs) - 2.0, 0) ** 2, axis=(1, 2))
    )
    np.testing.assert_allclose(obj.per_run(runs), ref, rtol=1e-12)
    # Run 1 escaped: the penalty; run 2 did not converge but counts with its value.
    np.testing.assert_allclose(obj(runs), (ref[0] + 123.0 + ref[2]) / 3, rtol=1e-12)
    quad = jc.quadratic_cost(0.1)(runs)
    ref_q = np.einsum("bki,bki->b", x, x) + 0.01 * np.einsum(
        "bki,bki->b", inputs, inputs
    )
    np.testing.assert_allclose(quad, (ref_q[0] + 1e4 + ref_q[2]) / 3, rtol=1e-12)
    with pytest.raises(ValueError, match="do not fit"):
        jc.quadratic_cost(0.1, Q=np.eye(3))(runs)


@pytest.fixture(scope="module")
def small_sets():
    k1, k2 = jax.random.split(jax.random.key(7))
    train = jc.Scenarios(jc.sample_initial_states(k1, 8), PLANT)
    test = jc.Scenarios(jc.sample_initial_states(k2, 8), PLANT)
    return train, test


def test_tune_qr_improves_the_settling_objective_and_keeps_the_best(
    design, small_sets, caplog
):
    train, test = small_sets
    res = tune_qr(
        design, jc.settling_cost(paper.TE), jc.DiagonalWeights.paper(),
        optax.adam(0.1), train, test, n_steps=N_STEPS, dt=paper.TE, iterations=6,
        progress=False,
    )  # fmt: skip
    h = res.history
    assert h.loss.shape == h.test_loss.shape == (7,)
    assert h.Q.shape == (7, 4, 4) and h.R.shape == (7, 2, 2) and h.K.shape == (7, 2, 4)
    assert res.best_iteration == int(np.argmin(h.test_loss))
    assert res.best_loss == pytest.approx(h.test_loss.min())
    assert res.best_loss < 0.97 * h.test_loss[0]  # measured ~10 % in 6 steps
    np.testing.assert_allclose(h.Q[0], np.eye(4))
    # The K of the history is the design's K1 for that iterate's Q, R.
    i = res.best_iteration
    np.testing.assert_allclose(
        h.K[i], jc.lqr_gain(design.model.A[0], design.model.B[0], h.Q[i], h.R[i]),
        rtol=1e-9,
    )  # fmt: skip
    np.testing.assert_allclose(res.Q, h.Q[i])
    # The best controller's held-out value is the one recorded.
    runs = closed_loop_runs(res.controller, test, N_STEPS, dt=paper.TE)
    np.testing.assert_allclose(
        jc.settling_cost(paper.TE)(runs), res.best_loss, rtol=1e-10
    )
    # `evaluate_controller` with the same settings is `tune_qr`'s held-out program:
    # it compiles nothing and gives the recorded value to the last digit.
    caplog.clear()
    with jax.log_compiles(True), caplog.at_level("WARNING"):
        value, status, first = jc.evaluate_controller(
            res.controller, jc.settling_cost(paper.TE), test, n_steps=N_STEPS,
            dt=paper.TE, integrator=FIXED,
        )  # fmt: skip
    compiled = [r.getMessage() for r in caplog.records if "_held_out" in r.getMessage()]
    assert compiled == []
    assert float(value) == res.best_loss
    assert status.shape == (test.size,) and first.states.shape[0] == 1
    # Progress bar: in a log stream (not a tty), one line per tenth of the run.
    from jaxcmsd._progress import ProgressBar

    stream = io.StringIO()
    bar = ProgressBar(4, True, stream)
    for k in range(1, 5):
        bar.update(k, loss=1.0)
    bar.close()
    assert stream.getvalue().count("\n") == 4 and "4/4" in stream.getvalue()


def test_tune_qr_stops_early_and_reports_progress(design, small_sets, capsys):
    train, test = small_sets
    obj = jc.settling_cost(paper.TE)
    kw = dict(n_steps=N_STEPS, dt=paper.TE, iterations=20)
    # Gradient *ascent* (a negative step): every iterate is valid and worse than the
    # start, so patience ends the run exactly `patience` iterates after the best.
    res = tune_qr(design, obj, jc.DiagonalWeights.paper(), optax.sgd(-0.02),
                     train, test, patience=2, progress=True, **kw)  # fmt: skip
    h = res.history
    assert res.stop_reason == "patience" and res.stopped_early
    assert h.accepted.all() and np.all(np.diff(h.test_loss) > 0)
    assert res.best_iteration == 0 and len(h.loss) == 0 + 2 + 1
    assert "loss=" in capsys.readouterr().err
    # min_delta: improvements smaller than it do not count.
    res = tune_qr(
        design, obj, jc.DiagonalWeights.paper(), optax.adam(0.1), train, test,
        patience=2, min_delta=1e9, progress=False, **kw,
    )  # fmt: skip
    assert res.history.test_loss[1] < res.history.test_loss[0]
    assert res.best_iteration == 0 and len(res.history.loss) == 3
    assert capsys.readouterr().err == ""  # progress=False is silent
    # Without a held-out set the training objective is monitored.
    res = tune_qr(design, obj, jc.DiagonalWeights.paper(), optax.adam(0.1),
                     train, n_steps=N_STEPS, dt=paper.TE, iterations=1,
                     progress=False)  # fmt: skip
    assert np.all(np.isnan(res.history.test_loss))
    assert res.best_loss == pytest.approx(res.history.loss.min())


@pytest.mark.slow
def test_tune_qr_stops_at_a_rejected_iterate_and_keeps_the_best(design, small_sets):
    train, _ = small_sets
    obj = jc.settling_cost(paper.TE)
    start = float(obj(closed_loop_runs(design(*jc.DiagonalWeights.paper()
                                                  .matrices()), train, N_STEPS,
                                          dt=paper.TE)))  # fmt: skip

    def fragile(runs):  # not finite once the objective improves by 2 %
        v = obj(runs)
        return jnp.where(v < 0.98 * start, jnp.nan, v)

    with pytest.warns(UserWarning, match="rejected"):
        res = tune_qr(design, fragile, jc.DiagonalWeights.paper(),
                         optax.adam(0.1), train, n_steps=N_STEPS, dt=paper.TE,
                         iterations=20, progress=False)  # fmt: skip
    h = res.history
    assert res.stop_reason == "rejected"
    assert not h.accepted[-1] and h.accepted[:-1].all()
    assert res.best_iteration == len(h.loss) - 2 and np.isfinite(res.best_loss)
    # An optimizer that takes extra arguments (value, grad, value_fn) works too.
    res = tune_qr(
        design, obj, jc.DiagonalWeights.paper(), optax.lbfgs(), train,
        n_steps=N_STEPS, dt=paper.TE, iterations=2, progress=False,
    )  # fmt: skip
    assert res.history.accepted.all()
    assert res.history.loss[-1] < res.history.loss[0]


def test_tune_qr_bad_arguments(design, small_sets):
    train, test = small_sets
    obj = jc.settling_cost(paper.TE)
    args = dict(n_steps=N_STEPS, dt=paper.TE, iterations=1, progress=False)
    w = jc.DiagonalWeights.paper()
    with pytest.raises(ValueError, match="weights give Q"):
        tune_qr(design, obj, jc.DiagonalWeights(np.zeros(3), np.zeros(2)),
                   optax.adam(0.1), train, **args)  # fmt: skip
    with pytest.raises(ValueError, match="optimizer must be an optax"):
        tune_qr(design, obj, w, "adam", train, **args)
    with pytest.raises(ValueError, match="design must be a jaxcmsd.LQRDesign"):
        tune_qr(None, obj, w, optax.adam(0.1), train, **args)
    with pytest.raises(ValueError, match="objective must return a scalar"):
        tune_qr(design, lambda runs: runs.cost, w, optax.adam(0.1), train, **args)
    with pytest.raises(ValueError, match="dt .* is required"):
        tune_qr(design, obj, w, optax.adam(0.1), train, n_steps=10, iterations=1)
    with pytest.raises(ValueError, match="patience must be"):
        tune_qr(design, obj, w, optax.adam(0.1), train, patience=0, **args)
    with pytest.raises(ValueError, match=r"x0s must have shape \(B, 4\)"):
        jc.Scenarios(np.zeros((3, 3)), PLANT)
    with pytest.raises(ValueError, match="leading axis B = 3"):
        jc.Scenarios(np.zeros((3, 4)), jc.sample_params(jax.random.key(0), 5, PLANT))
    with pytest.raises(ValueError, match="CMSDParams has no parameter 'mass'"):
        jc.sample_params(jax.random.key(0), 5, PLANT, fields=("mass",))


def test_sample_params_and_grids():
    p = jc.sample_params(
        jax.random.key(3), 1000, PLANT, 0.2, fields=("m1", "m2", "k1", "k2")
    )
    for f in ("m1", "m2", "k1", "k2"):
        ratio = np.asarray(getattr(p, f)) / float(getattr(PLANT, f))
        assert 0.8 <= ratio.min() < 0.82 and 1.18 < ratio.max() <= 1.2
    np.testing.assert_allclose(p.mu1, float(PLANT.mu1))
    # By default every floating parameter is perturbed.
    every = jc.sample_params(jax.random.key(3), 1000, PLANT, 0.2)
    for f in ("m1", "mu1", "delta2"):
        ratio = np.asarray(getattr(every, f)) / float(getattr(PLANT, f))
        assert 0.8 <= ratio.min() < 0.82 and 1.18 < ratio.max() <= 1.2
    g = jc.initial_state_grid(2.0, 3)
    np.testing.assert_allclose(g[:, [1, 3]], 0)
    assert g.shape == (9, 4) and float(g[0, 0]) == -2.0 and float(g[-1, 2]) == 2.0
    s = jc.sample_initial_states(jax.random.key(0), 500)
    assert float(jnp.abs(s).max()) <= 2.0 and float(jnp.abs(s[:, 0]).max()) > 1.9


def test_tuning_step_in_float32_keeps_the_dtype(model):
    f32 = jnp.float32
    model32 = jc.PolynomialModel(
        [a.astype(f32) for a in model.A], [b.astype(f32) for b in model.B]
    )
    design32 = jc.LQRDesign(model32, degree=2, u_max=5.0)
    scenarios = jc.Scenarios(X0S.astype(f32), PLANT.astype(f32))
    w = jc.DiagonalWeights.paper(dtype=f32)

    def loss(w):
        ctrl, _ = design32.from_weights(w)
        runs = closed_loop_runs(ctrl, scenarios, N_STEPS, dt=jnp.float32(paper.TE))
        assert runs.states.dtype == f32
        return jc.settling_cost(paper.TE)(runs)

    value, grad = jax.jit(jax.value_and_grad(loss))(w)
    assert value.dtype == f32 and grad.log_q.dtype == f32
    ref_value, ref_grad = jax.value_and_grad(
        _settling_loss(
            jc.LQRDesign(model, degree=2, u_max=5.0), jc.Scenarios(X0S, PLANT)
        )
    )(jc.DiagonalWeights.paper())
    np.testing.assert_allclose(value, ref_value, rtol=1e-4)
    np.testing.assert_allclose(grad.log_q, ref_grad.log_q, rtol=2e-2, atol=1e-2)


def test_a_failed_design_is_a_status_that_rollouts_sweeps_and_objectives_report():
    # (A1, B0) not stabilisable: the unstable mode 1.2 is not reached by the input.
    model = jc.PolynomialModel(
        [jnp.diag(jnp.array([1.2, 0.5]))], [jnp.array([[0.0], [1.0]])]
    )
    design = jc.LQRDesign(model, 1, u_max=5.0)
    failed = design(jnp.eye(2), 0.01 * jnp.eye(1))
    assert int(failed.status) == jc.DESIGN_FAILED
    ok_model = jc.PolynomialModel(
        [jnp.diag(jnp.array([0.9, 0.5]))], [jnp.eye(2)[:, :1] + 0.1]
    )
    ok = jc.LQRDesign(ok_model, 1)(jnp.eye(2), 0.01 * jnp.eye(1))
    assert int(ok.status) == jc.SUCCESS
    # A negative R fails the design too (it returned a zero controller silently).
    neg = jc.LQRDesign(ok_model, 1)(jnp.eye(2), -0.01 * jnp.eye(1))
    assert int(neg.status) == jc.DESIGN_FAILED
    x0 = jnp.array([0.5, 0.0])
    run = jc.rollout_plant(jc.systems.Duffing(), failed, x0, 10, 0.05)
    assert int(run.status) == jc.DESIGN_FAILED
    np.testing.assert_array_equal(run.states, jnp.broadcast_to(x0, (11, 2)))
    np.testing.assert_array_equal(run.inputs, 0.0)
    on_model = jc.rollout_model(model, failed, x0, 10)
    assert int(on_model.status) == jc.DESIGN_FAILED
    sc = jc.Scenarios(jnp.stack([x0, -x0]), jc.systems.Duffing())
    summary = jc.summarise(sweep(failed, sc, 10, dt=0.05))
    assert summary["counts"] == {"design_failed": 2} and summary["failure_rate"] == 1.0
    objective = jc.quadratic_cost(0.05, failure_penalty=123.0)
    runs = closed_loop_runs(failed, sc, 10, dt=0.05)
    assert float(objective(runs)) == 123.0
    assert jc.status_name(jc.DESIGN_FAILED) == "design_failed"
    assert bool(jc.run_failed(jnp.asarray(jc.DESIGN_FAILED)))
