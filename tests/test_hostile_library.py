"""The library's holes a hostile user found (issue 12, "Library"), kept closed.

The rule: a bad concrete value is a `ValueError` naming the argument; a bad traced
value is an `eqx.error_if` on the values returned (so no returned array escapes its
check); with `return_status=True` / `throw=False` a flag instead of an error, and
never a NaN passed on as a result.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import jaxcmsd as jc
import jaxcmsd.systems

# Under plain jax.jit an eqx.error_if surfaces as a JaxRuntimeError with our message.
RUNTIME_ERRORS = (eqx.EquinoxRuntimeError, jax.errors.JaxRuntimeError)
DT = 0.01
X0 = jnp.array([0.1, 0.0, -0.1, 0.0])

_rng = np.random.default_rng(0)
PSI = jnp.asarray(_rng.normal(size=(64, 3)))
Y = PSI @ jnp.ones((3, 2))


def _model(dtype=jnp.float64, zero_input_column=False):
    """A small random model with A_1, A_2 and B_0, B_1 (n = 4, m = 2)."""
    rng = np.random.default_rng(1)
    a1 = 0.5 * np.eye(4) + 0.05 * rng.normal(size=(4, 4))
    a2 = 0.05 * rng.normal(size=(4, 16))
    b0 = rng.normal(size=(4, 2))
    if zero_input_column:
        b0[:, 1] = 0.0  # the second input does not act
    b1 = 0.01 * rng.normal(size=(4, 8))
    return jc.PolynomialModel(
        [jnp.asarray(a, dtype) for a in (a1, a2)],
        [jnp.asarray(b, dtype) for b in (b0, b1)],
    )


# --- rls ------------------------------------------------------------------------


@pytest.mark.parametrize("field", ["theta", "P", "theta_at"])
@pytest.mark.parametrize(
    "psi, y, match",
    [
        (PSI, Y.at[5, 0].set(jnp.nan), "targets is not finite at sample 5"),
        (PSI.at[7, 1].set(jnp.inf), Y, "regressors is not finite at sample 7"),
    ],
    ids=["nan-target", "inf-regressor"],
)
def test_rls_under_jit_checks_every_returned_array(field, psi, y, match):
    run = jax.jit(lambda a, b: getattr(jc.rls(a, b, checkpoints=(32,)), field))
    with pytest.raises(RUNTIME_ERRORS, match=match):
        jax.block_until_ready(run(psi, y))


def test_rls_under_jit_checks_theta_in_float32():
    psi, y = PSI.astype(jnp.float32), Y.at[3, 1].set(jnp.nan).astype(jnp.float32)
    with pytest.raises(RUNTIME_ERRORS, match="targets is not finite at sample 3"):
        jax.block_until_ready(jax.jit(lambda a, b: jc.rls(a, b).theta)(psi, y))


def test_rls_vmapped_with_throw_false_flags_instead_of_aborting():
    ys = jnp.stack([Y, Y.at[5, 0].set(jnp.nan)])
    ok = jax.vmap(lambda y: jc.rls(PSI, y, throw=False).ok)(ys)
    np.testing.assert_array_equal(ok, [True, False])


def test_rls_under_jit_with_data_closed_over():
    theta = jax.jit(lambda: jc.rls(PSI, Y).theta)()
    np.testing.assert_allclose(theta, np.ones((3, 2)), atol=1e-8)
    y_nan = Y.at[9, 1].set(jnp.nan)
    with pytest.raises(ValueError, match="targets is not finite at sample 9"):
        jax.jit(lambda: jc.rls(PSI, y_nan).theta)()


@pytest.mark.parametrize(
    "psi, y",
    [(jnp.zeros((0, 3)), jnp.zeros((0, 2))), (jnp.zeros((5, 0)), jnp.zeros((5, 2)))],
    ids=["no-samples", "no-regressors"],
)
def test_rls_on_empty_data_names_the_arguments(psi, y):
    with pytest.raises(ValueError, match=r"rls needs at least one sample.*regressors"):
        jc.rls(psi, y)


# --- DARE and LQR design ----------------------------------------------------------

A_UNSTAB = jnp.array([[2.0, 0.0], [0.0, 0.5]])
B_UNSTAB = jnp.array([[0.0], [1.0]])  # the unstable mode is not actuated


def test_solve_dare_return_status_flags_an_unstabilisable_pair():
    # Already fixed before this change (throw defaults to not return_status).
    q, r = jnp.eye(2), jnp.eye(1)
    x, ok = jc.solve_dare(A_UNSTAB, B_UNSTAB, q, r, return_status=True)
    assert not bool(ok) and np.all(np.asarray(x) == 0)
    batch = jnp.stack([A_UNSTAB, 0.5 * jnp.eye(2)])
    solve = jax.vmap(lambda a: jc.solve_dare(a, B_UNSTAB, q, r, return_status=True))
    _, oks = solve(batch)
    np.testing.assert_array_equal(oks, [False, True])


@pytest.mark.parametrize(
    "a, b, q, r, match",
    [
        (
            jnp.zeros((0, 0)),
            jnp.zeros((0, 1)),
            jnp.zeros((0, 0)),
            jnp.eye(1),
            r"solve_dare: A must be \(n, n\) with n >= 1, got shape \(0, 0\)",
        ),
        (
            jnp.eye(2),
            jnp.zeros((2, 0)),
            jnp.eye(2),
            jnp.zeros((0, 0)),
            r"solve_dare: B must have at least one column \(m >= 1\)",
        ),
    ],
    ids=["n=0", "m=0"],
)
def test_empty_dare_names_the_argument(a, b, q, r, match):
    with pytest.raises(ValueError, match=match):
        jc.solve_dare(a, b, q, r)


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_kronecker_gains_with_a_zero_input_column_match_numpy_pinv(dtype):
    model = _model(dtype, zero_input_column=True)
    k1 = jnp.full((2, 4), 0.1, dtype)
    gains = jc.kronecker_gains(model, k1, 2)
    assert gains[1].dtype == dtype
    b0, a2 = (np.asarray(m, np.float64) for m in (model.B[0], model.A[1]))
    expected = np.linalg.pinv(b0) @ (
        a2 - np.asarray(model.B[1], np.float64) @ np.kron(np.asarray(k1), np.eye(4))
    )
    tol = 1e-12 if dtype == jnp.float64 else 1e-5
    np.testing.assert_allclose(gains[1], expected, atol=tol)
    (g1, g2), ok = jc.LQRDesign(model, 2, 5.0).gains(jnp.eye(4), 0.01 * jnp.eye(2))
    assert bool(ok) and np.all(np.isfinite(g1)) and np.all(np.isfinite(g2))


def test_lqr_design_with_non_finite_gains_is_not_ok():
    # A NaN higher coefficient (traced, so the model cannot refuse it) gives a finite
    # K1 but a NaN K2: the design must report the failure.
    model = _model()

    def design(a2):
        m = jc.PolynomialModel([model.A[0], a2], model.B)
        return jc.LQRDesign(m, 2, 5.0).gains(jnp.eye(4), 0.01 * jnp.eye(2))

    gains, ok = jax.jit(design)(model.A[1].at[0, 3].set(jnp.nan))
    assert not bool(ok)
    assert all(np.all(np.isfinite(k)) for k in gains)


def test_lqr_design_with_a_negative_r_fails_the_design():
    # Already fixed before this change (status = DESIGN_FAILED).
    ctrl = jc.LQRDesign(_model(), 2, 5.0)(jnp.eye(4), -0.01 * jnp.eye(2))
    assert int(ctrl.status) == jc.DESIGN_FAILED


def test_kronecker_gains_reject_a_non_finite_k1():
    model = _model()
    k1 = jnp.full((2, 4), 0.1).at[0, 0].set(jnp.nan)
    with pytest.raises(ValueError, match="kronecker_gains: K1 must be finite"):
        jc.kronecker_gains(model, k1, 2)
    run = jax.jit(lambda k: jc.kronecker_gains(model, k, 2)[1])
    with pytest.raises(RUNTIME_ERRORS, match="kronecker_gains: K1 must be finite"):
        jax.block_until_ready(run(k1))


def test_kronecker_gains_under_jit_reject_a_non_finite_model():
    model = _model()

    def k2(a2):
        m = jc.PolynomialModel([model.A[0], a2], model.B)
        return jc.kronecker_gains(m, jnp.full((2, 4), 0.1), 2)[1]

    with pytest.raises(RUNTIME_ERRORS, match="kronecker_gains: the gains are not"):
        jax.block_until_ready(jax.jit(k2)(model.A[1].at[0, 0].set(jnp.nan)))


@pytest.mark.parametrize("which", ["A", "B"])
def test_polynomial_model_rejects_non_finite_coefficients(which):
    model = _model()
    a, b = list(model.A), list(model.B)
    if which == "A":
        a[1] = a[1].at[2, 5].set(jnp.nan)
        match = "PolynomialModel: A_2 must be finite"
    else:
        b[0] = b[0].at[0, 0].set(jnp.inf)
        match = "PolynomialModel: B_0 must be finite"
    with pytest.raises(ValueError, match=match):
        jc.PolynomialModel(a, b)


# --- sample times, signals, grids, objectives ------------------------------------

A_C = jnp.array([[0.0, 1.0], [-1.0, -0.1]])
B_C = jnp.array([[0.0], [1.0]])
BAD_DTS = [-0.01, 0.0, float("nan"), float("inf")]


@pytest.mark.parametrize("dt", BAD_DTS)
def test_zoh_discretise_rejects_a_bad_dt(dt):
    with pytest.raises(ValueError, match="zoh_discretise: dt must be positive and"):
        jc.zoh_discretise(A_C, B_C, dt)


def test_zoh_discretise_rejects_non_finite_a_and_a_bad_dt_under_jit():
    with pytest.raises(ValueError, match="zoh_discretise: a must be finite"):
        jc.zoh_discretise(A_C.at[0, 0].set(jnp.nan), B_C, DT)
    run = jax.jit(lambda h: jc.zoh_discretise(A_C, B_C, h)[0])
    with pytest.raises(RUNTIME_ERRORS, match="zoh_discretise: dt must be positive"):
        jax.block_until_ready(run(jnp.asarray(-DT)))
    ad, bd = jc.zoh_discretise(A_C.astype(jnp.float32), B_C.astype(jnp.float32), DT)
    assert ad.dtype == bd.dtype == jnp.float32


@pytest.mark.parametrize("dt", BAD_DTS)
def test_dataset_rejects_a_bad_dt(dt):
    with pytest.raises(ValueError, match="Dataset: dt must be positive and finite"):
        jc.Dataset(jnp.zeros((11, 4)), jnp.zeros((10, 2)), dt)


def test_dataset_rejects_a_bad_traced_dt_and_no_samples():
    run = jax.jit(lambda h: jc.Dataset(jnp.zeros((11, 4)), jnp.zeros((10, 2)), h).dt)
    with pytest.raises(RUNTIME_ERRORS, match="Dataset: dt must be positive"):
        jax.block_until_ready(run(jnp.asarray(jnp.nan)))
    with pytest.raises(ValueError, match=r"Dataset needs at least one sample"):
        jc.Dataset(jnp.zeros((1, 4)), jnp.zeros((0, 2)), DT)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(Q=-jnp.eye(4)), "Q must be finite, symmetric and positive semi-definite"),
        (dict(Q=jnp.eye(4).at[1, 1].set(jnp.nan)), "Q must be finite"),
        (dict(R=jnp.full((2, 2), jnp.nan)), "R must be finite"),
        (dict(Q=jnp.eye(4).at[0, 1].set(0.5)), "Q must be finite, symmetric"),
    ],
    ids=["negative-Q", "nan-Q", "nan-R", "asymmetric-Q"],
)
def test_rollout_plant_rejects_bad_cost_weights(kwargs, match):
    controller = jc.LinearController(jnp.zeros((2, 4)))
    with pytest.raises(ValueError, match=match):
        jc.rollout_plant(jc.CMSDParams(), controller, X0, 5, DT, **kwargs)


def test_rollout_weights_semi_definite_accepted_and_traced_checked():
    model, controller = _model(), jc.LinearController(jnp.zeros((2, 4)))
    # Semi-definite weights make a non-negative cost: accepted.
    q = jnp.diag(jnp.array([1.0, 0, 0, 0]))
    run = jc.rollout_model(model, controller, X0, 5, Q=q, R=jnp.zeros((2, 2)))
    assert float(run.cost) >= 0
    with pytest.raises(ValueError, match="R must be finite, symmetric and positive"):
        jc.rollout_model(model, controller, X0, 5, R=-jnp.eye(2))
    cost = jax.jit(lambda q: jc.rollout_model(model, controller, X0, 5, Q=q).cost)
    with pytest.raises(RUNTIME_ERRORS, match="Q must be finite, symmetric and"):
        jax.block_until_ready(cost(-jnp.eye(4)))


@pytest.mark.parametrize("dt", [float("nan"), -0.01, 0.0])
def test_paper_input_rejects_a_bad_dt(dt):
    with pytest.raises(ValueError, match="dt must be positive and finite"):
        jc.paper_input(10, dt)


def test_initial_state_grid_rejects_an_infinite_extent():
    # Already fixed before this change.
    with pytest.raises(ValueError, match="extent must be positive and finite"):
        jc.initial_state_grid(float("inf"), 3)


def test_a_one_point_grid_is_the_centre_of_its_box():
    x0s = jc.initial_state_grid(2.0, 1)
    np.testing.assert_array_equal(x0s, np.zeros((1, 4)))
    x0s = jc.initial_state_grid(jnp.array([1.0, 3.0]), 1, jnp.float32)
    assert x0s.dtype == jnp.float32 and np.all(np.asarray(x0s) == 0)


def test_initial_state_grid_under_jit():
    # Found beside the issue: the extent's check was a bool() of a JAX array, a
    # TracerBoolConversionError under jit even for a Python number.
    x0s = jax.jit(lambda: jc.initial_state_grid(1.0, 3))()
    np.testing.assert_allclose(x0s[0], [-1.0, 0.0, -1.0, 0.0])
    run = jax.jit(lambda e: jc.initial_state_grid(e, 3))
    with pytest.raises(RUNTIME_ERRORS, match="extent must be positive and finite"):
        jax.block_until_ready(run(jnp.asarray(-1.0)))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(dt=-1.0), "ClosedLoopObjective: dt must be positive and finite"),
        (dict(failure_penalty=float("nan")), "failure_penalty must be finite"),
        (dict(input_weight=-1.0), "input_weight must be finite and >= 0"),
        (dict(Q=-jnp.eye(4)), "ClosedLoopObjective: Q must be finite, symmetric"),
    ],
    ids=["negative-dt", "nan-penalty", "negative-input-weight", "negative-Q"],
)
def test_closed_loop_objective_rejects_bad_values(kwargs, match):
    args = dict(Q=None, R=None, dt=DT) | kwargs
    with pytest.raises(ValueError, match=match):
        jc.ClosedLoopObjective(**args)


# --- identification on empty data, tuning from a design that does not exist -------


def test_identify_on_empty_data_refuses_the_dataset():
    # A 0-sample dataset used to "identify" with every VAF and MSE NaN; it is now
    # refused where it is made, naming the shapes.
    with pytest.raises(ValueError, match=r"at least one sample.*inputs \(0, 2\)"):
        jc.identify(
            jc.Dataset(jnp.zeros((1, 4)), jnp.zeros((0, 2)), DT), jc.Structure.paper()
        )


@pytest.mark.parametrize(
    "weights, match",
    [
        (
            jc.DiagonalWeights(jnp.zeros(4), jnp.full(2, -jnp.inf)),
            "tune_qr: the starting weights' R must be .* positive definite",
        ),
        (
            jc.DiagonalWeights(jnp.full(4, jnp.nan), jnp.zeros(2)),
            "tune_qr: the starting weights' Q must be finite",
        ),
    ],
    ids=["R=0", "nan-Q"],
)
def test_tune_qr_refuses_starting_weights_without_a_design(weights, match):
    design = jc.LQRDesign(_model(), 2, 5.0)
    train = jc.Scenarios(X0[None], jc.CMSDParams())
    with pytest.raises(ValueError, match=match):
        jc.tune_qr(design, jc.quadratic_cost(DT), weights, optax.adam(0.1), train,
                   n_steps=5, dt=DT, iterations=1, progress=False)  # fmt: skip


# --- Found by the fuzz harness (tests/test_fuzz.py), beyond the list -------


def test_integer_data_in_a_dataset_become_floats_and_keep_dt():
    # An int32 dataset used to cast dt = 0.01 to the int 0 (and inf to an
    # OverflowError).
    data = jc.Dataset(np.ones((11, 2), np.int32), np.ones((10, 1), np.int32), DT)
    assert jnp.issubdtype(data.states.dtype, jnp.floating)
    assert jnp.issubdtype(data.inputs.dtype, jnp.floating)
    assert float(data.dt) == DT
    with pytest.raises(ValueError, match="dt must be positive and finite"):
        jc.Dataset(np.ones((11, 2), np.int32), np.ones((10, 1), np.int32), np.inf)


def test_vaf_of_a_constant_column_is_its_limit_not_nan():
    y = np.stack([np.linspace(0.0, 1.0, 20), np.full(20, 3.0)], axis=1)
    exact = np.asarray(jc.vaf(y, y))
    off = np.asarray(jc.vaf(y, y + np.stack([np.zeros(20), np.sin(np.arange(20))], 1)))
    np.testing.assert_array_equal(exact, [100.0, 100.0])
    assert off[0] == 100.0 and off[1] == 0.0


def test_metrics_refuse_non_finite_or_empty_data():
    y = jnp.ones((5, 2))
    with pytest.raises(ValueError, match="y_hat must be finite"):
        jc.mse(y, y.at[1, 1].set(jnp.nan))
    with pytest.raises(ValueError, match="no samples"):
        jc.vaf(np.ones((0, 2)), np.ones((0, 2)))
    with pytest.raises(RUNTIME_ERRORS, match="y must be finite"):
        jax.block_until_ready(jax.jit(jc.vaf)(y.at[0, 0].set(np.nan), y))


def test_a_model_or_a_discretisation_with_no_states_is_refused():
    with pytest.raises(ValueError, match="n >= 1"):
        jc.PolynomialModel([np.zeros((0, 0))], [np.zeros((0, 1))])
    with pytest.raises(ValueError, match="n >= 1"):
        # Under jit the dt check on an empty result was compiled away.
        jax.jit(jc.zoh_discretise)(np.zeros((0, 0)), np.zeros((0, 1)), 0.0)


@pytest.mark.parametrize("dtype", [np.int32, np.bool_, np.complex64])
def test_initial_states_must_be_floating(dtype):
    with pytest.raises(ValueError, match="dtype must be a floating dtype"):
        jc.initial_state_grid(1.0, 3, dtype)
    with pytest.raises(ValueError, match="dtype must be a floating dtype"):
        jc.sample_initial_states(jax.random.key(0), 3, 1.0, dtype)


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: jc.paper_input(10**12), "paper_input: n_samples=10"),
        (lambda: jc.prbs(jax.random.key(0), 10**12), "prbs: n_samples=10"),
        (lambda: jc.kron_power(jnp.zeros(4), 40), "kron_power: i=40"),
        (lambda: jc.initial_state_grid(1.0, 10**7), "initial_state_grid: n_grid="),
        (
            lambda: jc.sample_initial_states(jax.random.key(0), 10**12),
            "sample_initial_states: n=",
        ),
        (
            lambda: jc.rollout_model(
                _model(), jc.LinearController(jnp.zeros((2, 4))), X0, 10**12
            ),
            "rollout_model: n_steps=",
        ),
        (
            lambda: jc.kronecker_gains(_model(), jnp.zeros((2, 4)), 40),
            "kronecker_gains: degree=40",
        ),
    ],
    ids=["paper_input", "prbs", "kron_power", "grid", "sample", "rollout", "gains"],
)
def test_sizes_beyond_memory_are_refused_before_allocating(call, match):
    # Traced only: nothing is allocated, the refusal comes from the sizes alone.
    with pytest.raises(ValueError, match=match + ".*more than the .* of memory"):
        jax.eval_shape(call)


def test_an_empty_sweep_is_refused_and_summarise_never_gives_nan_rates():
    empty = jc.Scenarios(jnp.zeros((0, 4)), _model())
    with pytest.raises(ValueError, match="scenarios holds no initial states"):
        jc.sweep(jc.LinearController(jnp.zeros((2, 4))), empty, 3, devices=1)
    result = jc.sweep(
        jc.LinearController(jnp.zeros((2, 4))),
        jc.Scenarios(X0[None], _model()),
        3,
        devices=1,
    )
    summary = jc.summarise(result)
    assert np.isfinite(summary["success_rate"]) and np.isfinite(summary["failure_rate"])
    with pytest.raises(ValueError, match="no runs"):
        jc.summarise(jax.tree.map(lambda a: a[:0], result))


def test_an_lqr_design_with_an_indefinite_q_fails_the_design():
    # With A = 0 the DARE has the stabilising solution X = Q even for Q = -I; that is
    # no LQR design (its cost can be negative), so the design is flagged.
    model = jc.PolynomialModel([jnp.zeros((1, 1))], [jnp.full((1, 1), 0.5)])
    for q in (-jnp.eye(1), jnp.array([[jnp.nan]])):
        gains, ok = jc.LQRDesign(model, 1).gains(q, jnp.eye(1))
        assert not bool(ok) and np.all(np.asarray(gains[0]) == 0)
        assert int(jc.LQRDesign(model, 1)(q, jnp.eye(1)).status) == jc.DESIGN_FAILED
    _, ok = jc.LQRDesign(model, 1).gains(jnp.zeros((1, 1)), jnp.eye(1))
    assert bool(ok)  # Q = 0 is positive semi-definite: a valid (trivial) design


def test_non_finite_initial_states_are_named_by_row():
    x0s = np.zeros((10, 4))
    x0s[3, 1], x0s[7, 0] = np.nan, np.inf
    with pytest.raises(
        ValueError, match=r"x0s is not finite in 2 of 10 rows.*\[3, 7\]"
    ):
        jc.Scenarios(x0s, _model())


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_an_extent_whose_box_overflows_is_refused(dtype):
    # Found by the nightly fuzz profile: uniform(-e, e) and linspace(-e, e) compute
    # 2 e, which is inf for e = 1e308, and the states came out non-finite.
    big = 1e308 if dtype == jnp.float64 else 1e38
    with pytest.raises(ValueError, match="extent must be at most .* box's width"):
        jc.sample_initial_states(jax.random.key(0), 3, big, dtype)
    with pytest.raises(ValueError, match="extent must be at most .* box's width"):
        jc.initial_state_grid(big, 3, dtype)
    x0s = jc.sample_initial_states(jax.random.key(0), 3, big / 10, dtype)
    assert np.all(np.isfinite(np.asarray(x0s)))


# --- Found by the review of this change ----------------------------------------------


def test_a_tuple_of_traced_extents_works_under_jit():
    grid = jax.jit(lambda e: jc.initial_state_grid((e, 2 * e), 2))(1.0)
    np.testing.assert_array_equal(
        np.asarray(grid)[:, [0, 2]], [[-1, -2], [-1, 2], [1, -2], [1, 2]]
    )


def test_closed_over_non_finite_initial_states_are_named_under_jit():
    bad = jnp.zeros((3, 4)).at[1, 0].set(jnp.nan)
    with pytest.raises(ValueError, match=r"x0s is not finite in 1 of 3 rows.*\[1\]"):
        jax.jit(lambda: jc.Scenarios(bad, _model()).x0s.sum())()


def test_initial_states_that_overflow_the_working_dtype_are_named():
    # Checked as stored: 1e300 is finite in float64 but inf in float32.
    x0s = np.zeros((3, 4))
    x0s[2, 1] = 1e300
    message = r"x0s is not finite in 1 of 3 rows.*\[2\]"
    with jax.enable_x64(False), pytest.raises(ValueError, match=message):
        jc.Scenarios(x0s, jc.systems.CMSDParams())
    assert jc.Scenarios(x0s, jc.systems.CMSDParams()).x0s.dtype == np.float64


def test_a_concrete_bad_dt_of_a_sweep_is_refused_before_compiling():
    scenarios = jc.Scenarios(X0[None], jc.systems.CMSDParams())
    controller = jc.LinearController(jnp.zeros((2, 4)))
    for dt in (-0.01, 0.0, float("inf")):
        with pytest.raises(ValueError, match="dt must be positive and finite"):
            jc.sweep(controller, scenarios, 3, dt=dt, devices=1)
        with pytest.raises(ValueError, match="dt must be positive and finite"):
            jc.closed_loop_runs(controller, scenarios, 3, dt=dt)
