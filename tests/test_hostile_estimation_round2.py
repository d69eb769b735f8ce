"""Estimation with bad weights, and concrete times found only at run time (issue 37,
item 8 and part of item 9), kept closed.

The rule (docs/ERRORS.md): a bad concrete value is a `ValueError` at trace time
naming the argument and the value; a bad traced value is an `eqx.error_if` on the
values returned, or, where a status is returned, a flag beside finite placeholders.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

import jaxcmsd as jc
from jaxcmsd.systems import CMSDParams

# Under plain jax.jit an eqx.error_if surfaces as a JaxRuntimeError with our message.
RUNTIME_ERRORS = (eqx.EquinoxRuntimeError, jax.errors.JaxRuntimeError)
DT = 0.01
I2 = np.eye(2)


def _finite(tree) -> bool:
    return all(
        np.all(np.isfinite(np.asarray(leaf)))
        for leaf in jax.tree.leaves(tree)
        if jnp.issubdtype(jnp.asarray(leaf).dtype, jnp.inexact)
    )


# --- dlqe (and the DARE behind dlqr) ------------------------------------------------

# A stable A, for which the DARE with QN = -0.01 I has a stabilising (negative
# definite) solution: without a check it is returned as a success.
A_E = 0.5 * I2
C_E = np.array([[1.0, 0.5]])
RN_E = np.eye(1)
ASYMMETRIC = np.array([[1.0, 1.0], [0.0, 1.0]])


@pytest.mark.parametrize("return_status", [False, True])
@pytest.mark.parametrize(
    "qn, rn, match",
    [
        (-0.01 * I2, RN_E, r"dlqe: QN must be finite, symmetric and positive semi-"
         r"definite, got \[\[-0.01, -0. *\], \[-0. *, -0.01\]\]"),
        (-I2, RN_E, r"dlqe: QN must be .* positive semi-definite"),
        (np.diag([1.0, np.nan]), RN_E, r"dlqe: QN must be .*first at index \(1, 1\)"),
        (ASYMMETRIC, RN_E, r"dlqe: QN must be finite, symmetric"),
        (I2, -1.0, r"dlqe: RN must be finite, symmetric and positive definite, "
         r"got -1.0"),
        (I2, 0.0, r"dlqe: RN must be .* positive definite, got 0.0"),
        (I2, np.nan, r"dlqe: RN must be .* positive definite, got nan"),
    ],
    ids=["qn-small-negative", "qn-minus-identity", "qn-nan", "qn-asymmetric",
         "rn-negative", "rn-zero", "rn-nan"],
)  # fmt: skip
def test_dlqe_refuses_concrete_noise_covariances_that_are_not(
    qn, rn, match, return_status
):
    # Concrete: refused at trace time, with or without a status (a concrete value
    # is not a member of a vmapped batch).
    with pytest.raises(ValueError, match=match):
        jc.dlqe(A_E, I2, C_E, qn, rn, return_status=return_status)


def test_dlqe_with_valid_noise_covariances_is_unchanged():
    # Q = 0 is a valid covariance (no process noise): P = 0, L = 0.
    gain, p, _, ok = jc.dlqe(A_E, I2, C_E, 0 * I2, RN_E, return_status=True)
    assert bool(ok)
    np.testing.assert_allclose(p, 0.0, atol=1e-15)
    # The steady state of a valid problem equals SciPy's dual DARE.
    qn = np.array([[1.0, 0.2], [0.2, 0.5]])
    gain, p, _ = jc.dlqe(A_E, I2, C_E, qn, RN_E)
    ref = scipy.linalg.solve_discrete_are(A_E.T, C_E.T, qn, RN_E)
    np.testing.assert_allclose(p, ref, rtol=1e-12)
    np.testing.assert_allclose(
        gain, A_E @ ref @ C_E.T @ np.linalg.inv(C_E @ ref @ C_E.T + RN_E), rtol=1e-12
    )


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_dlqe_flags_traced_bad_noise_covariances_under_jit_and_vmap(dtype):
    a, g, c, rn = (jnp.asarray(m, dtype) for m in (A_E, I2, C_E, RN_E))
    good = jnp.asarray([[1.0, 0.2], [0.2, 0.5]], dtype)
    bad = [-0.01 * jnp.eye(2, dtype=dtype), jnp.asarray(ASYMMETRIC, dtype),
           jnp.diag(jnp.asarray([1.0, jnp.nan], dtype))]  # fmt: skip

    def flagged(qn, rn):
        return jc.dlqe(a, g, c, qn, rn, return_status=True)

    gain, p, e, ok = jax.jit(flagged)(bad[0], rn)
    assert not bool(ok) and gain.dtype == p.dtype == dtype
    np.testing.assert_array_equal(gain, 0.0)
    np.testing.assert_array_equal(p, 0.0)
    assert np.all(np.isnan(np.asarray(e)))
    # A vmapped batch: the bad members are flagged with zero (finite) placeholders,
    # the good one is the unbatched solve.
    qns = jnp.stack([good, *bad, good])
    rns = jnp.stack([rn, rn, rn, rn, -rn])
    gains, ps, _, oks = jax.vmap(flagged)(qns, rns)
    np.testing.assert_array_equal(oks, [True, False, False, False, False])
    ref_gain, ref_p, _ = jc.dlqe(a, g, c, good, rn)
    tol = 1e-12 if dtype == jnp.float64 else 1e-5
    np.testing.assert_allclose(gains[0], ref_gain, rtol=tol)
    np.testing.assert_allclose(ps[0], ref_p, rtol=tol)
    np.testing.assert_array_equal(gains[1:], 0.0)
    np.testing.assert_array_equal(ps[1:], 0.0)
    # The default call raises, on every returned value, naming the argument.
    for part in (0, 1):
        with pytest.raises(RUNTIME_ERRORS, match="dlqe: QN must be finite, symmetric "
                           "and positive semi-definite"):  # fmt: skip
            jax.block_until_ready(
                jax.jit(lambda qn: jc.dlqe(a, g, c, qn, rn)[part])(bad[0])
            )
        with pytest.raises(RUNTIME_ERRORS, match="dlqe: RN must be finite, symmetric "
                           "and positive definite"):  # fmt: skip
            jax.block_until_ready(
                jax.jit(lambda r: jc.dlqe(a, g, c, good, r)[part])(-rn)
            )


def test_dlqr_and_solve_dare_flag_an_indefinite_q_with_a_stabilising_solution():
    # The class behind dlqe's hole: the DARE accepted any symmetric Q, so a
    # negative Q whose (negative) solution stabilises was a success.
    a, b, q, r = 0.5 * I2, I2, -0.01 * I2, I2
    k, x, _, ok = jc.dlqr(a, b, q, r, return_status=True)
    assert not bool(ok)
    np.testing.assert_array_equal(k, 0.0)
    np.testing.assert_array_equal(x, 0.0)
    x, ok = jc.solve_dare(a, b, q, r, return_status=True)
    assert not bool(ok) and np.all(np.asarray(x) == 0)
    _, ok = jc.lqr_gain(a, b, q, r, return_status=True)
    assert not bool(ok)
    for fn in (jc.dlqr, jc.solve_dare, jc.lqr_gain):
        with pytest.raises(RUNTIME_ERRORS, match=f"{fn.__name__}: Q must be symmetric "
                           "positive semi-definite"):  # fmt: skip
            jax.block_until_ready(fn(a, b, q, r))
    # Under vmap the bad member is flagged and the good one is SciPy's.
    qs = jnp.stack([jnp.eye(2), jnp.asarray(q)])
    xs, oks = jax.vmap(lambda q: jc.solve_dare(a, b, q, r, return_status=True))(qs)
    np.testing.assert_array_equal(oks, [True, False])
    np.testing.assert_allclose(
        xs[0], scipy.linalg.solve_discrete_are(a, b, np.eye(2), r), rtol=1e-12
    )
    # A positive semi-definite Q (rank one) is still solved.
    q_psd = np.array([[1.0, 2.0], [2.0, 4.0]])
    x = jc.solve_dare(a, b, q_psd, r)
    np.testing.assert_allclose(
        x, scipy.linalg.solve_discrete_are(a, b, q_psd, r), rtol=1e-12
    )


# --- kalman_filter, extended_kalman_filter ------------------------------------------

A_F = np.array([[0.9, 0.1], [0.0, 0.8]])
B_F = np.array([[0.0], [0.1]])
C_F = np.array([[1.0, 0.0]])
QN_F, RN_F = 1e-3 * I2, 1e-2 * np.eye(1)
_rng = np.random.default_rng(0)
US_F = _rng.normal(size=(12, 1))
YS_F = _rng.normal(size=(12, 1))
PRIOR = dict(x0=np.array([0.1, -0.2]), P0=I2)


def _linear_system():
    """``dx/dt = A x + B u`` with the discrete filter's sizes, for the EKF."""
    a, b = jnp.asarray([[-0.1, 1.0], [0.0, -0.2]]), jnp.asarray([[0.0], [1.0]])
    return jc.ODESystem(lambda t, x, u, p: p[0] @ x + p[1] @ u, 2, 1, (a, b))


def _kf(**changes):
    kw = dict(QN=QN_F, RN=RN_F, outputs=YS_F, inputs=US_F, **PRIOR) | changes
    return jc.kalman_filter(A_F, B_F, C_F, kw["QN"], kw["RN"], kw["outputs"],
                            kw["inputs"], x0=kw["x0"], P0=kw["P0"])  # fmt: skip


def _ekf(**changes):
    kw = dict(QN=QN_F, RN=RN_F, outputs=YS_F, inputs=US_F, dt=DT, **PRIOR) | changes
    return jc.extended_kalman_filter(
        _linear_system(), kw["outputs"], kw["inputs"], kw["dt"],
        measure=lambda x: x[:1], QN=kw["QN"], RN=kw["RN"], x0=kw["x0"], P0=kw["P0"],
    )  # fmt: skip


FILTERS = {"kalman_filter": _kf, "extended_kalman_filter": _ekf}
BAD_FILTER_VALUES = [
    ("P0", np.full((2, 2), np.nan), "must be finite, symmetric and positive semi-"
     r"definite, got an array .* \(the first at index \(0, 0\): nan\)"),
    ("P0", -I2, r"must be finite, symmetric and positive semi-definite, got "
     r"\[\[-1., -0.\], \[-0., -1.\]\]"),
    ("P0", ASYMMETRIC, "must be finite, symmetric and positive semi-definite"),
    ("x0", np.array([np.nan, 0.0]), r"must be finite, .*first at index \(0,\): nan"),
    ("QN", -I2, "must be finite, symmetric and positive semi-definite"),
    ("QN", np.diag([np.inf, 1.0]), "must be finite, symmetric and positive semi-"),
    ("RN", -np.eye(1), r"must be finite, symmetric and positive semi-definite, got "
     r"-1.0"),
    ("RN", np.full((1, 1), np.nan), "must be finite, symmetric and positive semi-"),
    ("outputs", None, r"must be finite, .*first at index \(3, 0\): nan"),
    ("inputs", None, r"must be finite, .*first at index \(2, 0\): inf"),
]  # fmt: skip


def _bad_value(name, value):
    """The bad data arrays, made here (`None` in the table)."""
    if name == "outputs":
        value = YS_F.copy()
        value[3, 0] = np.nan
    elif name == "inputs":
        value = US_F.copy()
        value[2, 0] = np.inf
    return value


@pytest.mark.parametrize("fn", list(FILTERS))
@pytest.mark.parametrize(
    "name, value, match",
    BAD_FILTER_VALUES,
    ids=[f"{b[0]}-{i}" for i, b in enumerate(BAD_FILTER_VALUES)],
)
def test_kalman_filters_refuse_concrete_bad_priors_noise_and_data(fn, name, value,
                                                                  match):  # fmt: skip
    value = _bad_value(name, value)
    with pytest.raises(ValueError, match=f"{fn}: {name} {match}"):
        FILTERS[fn](**{name: value})


@pytest.mark.parametrize("fn", list(FILTERS))
@pytest.mark.parametrize(
    "name, value",
    # Small negative covariances: the filter's own arithmetic does not fail on them
    # (its innovation covariance stays positive), so only a check sees them.
    [("P0", np.full((2, 2), np.nan)), ("P0", -0.01 * I2),
     ("x0", np.array([np.nan, 0.0])), ("QN", -0.01 * I2), ("RN", -1e-3 * np.eye(1)),
     ("RN", np.full((1, 1), np.nan))],
    ids=["P0-nan", "P0-negative", "x0-nan", "QN-negative", "RN-negative", "RN-nan"],
)  # fmt: skip
def test_kalman_filters_flag_traced_bad_values_with_finite_placeholders(
    fn, name, value
):
    run = FILTERS[fn]
    out = jax.jit(lambda v: run(**{name: v}))(value)
    assert int(out.status) == jc.NONFINITE
    assert _finite(out), "NaN returned beside a status"
    # The run is not made: the estimate and its covariance are held placeholders.
    np.testing.assert_array_equal(out.states, np.broadcast_to(out.states[0], (13, 2)))
    np.testing.assert_array_equal(out.innovations, 0.0)
    # Under vmap the good member is the unbatched run, the bad one flagged.
    good = np.asarray(PRIOR[name] if name in PRIOR else {"QN": QN_F, "RN": RN_F}[name])
    batch = jax.vmap(lambda v: run(**{name: v}))(jnp.stack([good, value]))
    ref = run()
    np.testing.assert_array_equal(batch.status, [jc.SUCCESS, jc.NONFINITE])
    assert _finite(batch)
    np.testing.assert_allclose(batch.states[0], ref.states, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(batch.covariances[0], ref.covariances, rtol=1e-12,
                               atol=1e-14)  # fmt: skip


@pytest.mark.parametrize("fn", list(FILTERS))
def test_a_kalman_filter_step_that_fails_holds_its_estimate(fn):
    # A traced measurement that is NaN at sample 3 fails that step: the status says
    # so and the estimates from there on are the last good one (finite). (The
    # filters did this before; kept.)
    ys = YS_F.copy()
    ys[3, 0] = np.nan
    out = jax.jit(lambda y: FILTERS[fn](outputs=y))(ys)
    assert int(out.status) == jc.NONFINITE and _finite(out)
    held = out.states[3], out.covariances[3]
    np.testing.assert_array_equal(out.states[4:], np.broadcast_to(held[0], (9, 2)))
    np.testing.assert_array_equal(
        out.covariances[4:], np.broadcast_to(held[1], (9, 2, 2))
    )


def test_an_innovation_covariance_that_is_not_positive_definite_is_flagged():
    # Valid (semi-definite) covariances whose innovation covariance is singular:
    # no noise anywhere and an exact prior, S = 0.
    zero = np.zeros((2, 2))
    for run in FILTERS.values():
        out = run(QN=zero, RN=np.zeros((1, 1)), P0=zero)
        assert int(out.status) == jc.NONFINITE and _finite(out)


# --- AdaptiveLQR ----------------------------------------------------------------------

PLANT = CMSDParams(m2=0.5, mu1=0.0, mu2=0.0)
Q_A, R_A = np.eye(4), 0.01 * np.eye(2)
X0_A = jnp.array([0.3, 0.0, -0.2, 0.0])


@pytest.fixture(scope="module")
def adaptive_prior():
    a1, b1 = (np.asarray(m) for m in PLANT.discretise(DT))
    x = scipy.linalg.solve_discrete_are(a1, b1, Q_A, R_A)
    k0 = np.linalg.solve(R_A + b1.T @ x @ b1, b1.T @ x @ a1)
    return a1, b1, k0


@pytest.mark.parametrize(
    "changes, match",
    [
        (dict(dither=-0.1), r"AdaptiveLQR: dither must be finite and >= 0, got -0.1"),
        (dict(dither=np.nan), r"AdaptiveLQR: dither must be finite and >= 0, got nan"),
        (dict(dither=np.inf), r"AdaptiveLQR: dither must be finite and >= 0, got inf"),
        (dict(dither=np.array([0.1, -0.1])), r"dither must be finite and >= 0, got "
         r"\[ 0.1, -0.1\]"),
        (dict(Q=-np.eye(4)), "AdaptiveLQR: Q must be finite, symmetric and positive "
         "semi-definite"),
        (dict(Q=np.full((4, 4), np.nan)), "AdaptiveLQR: Q must be finite"),
        (dict(R=np.full((2, 2), np.nan)), "AdaptiveLQR: R must be finite, symmetric "
         "and positive definite"),
        (dict(R=np.zeros((2, 2))), "AdaptiveLQR: R must be .* positive definite"),
        (dict(R=-R_A), "AdaptiveLQR: R must be .* positive definite"),
    ],
    ids=["dither-negative", "dither-nan", "dither-inf", "dither-vector", "Q-negative",
         "Q-nan", "R-nan", "R-zero", "R-negative"],
)  # fmt: skip
def test_adaptive_lqr_refuses_a_bad_dither_or_weights_at_construction(
    adaptive_prior, changes, match
):
    a1, b1, k0 = adaptive_prior
    kw = dict(Q=Q_A, R=R_A, dither=0.05, key=jax.random.key(0)) | changes
    with pytest.raises(ValueError, match=match):
        jc.AdaptiveLQR.from_model(a1, b1, k0, kw.pop("Q"), kw.pop("R"), **kw)


@pytest.mark.parametrize(
    "field, bad",
    [("Q", -np.eye(4)), ("R", np.full((2, 2), np.nan)), ("R", np.zeros((2, 2))),
     ("dither", -0.1), ("dither", np.nan)],
    ids=["Q-negative", "R-nan", "R-zero", "dither-negative", "dither-nan"],
)  # fmt: skip
def test_adaptive_lqr_with_traced_bad_settings_is_a_failed_design(
    adaptive_prior, field, bad
):
    a1, b1, k0 = adaptive_prior
    good = {"Q": Q_A, "R": R_A, "dither": 0.05}

    def run(value):
        kw = good | {field: value}
        ctrl = jc.AdaptiveLQR.from_model(a1, b1, k0, kw["Q"], kw["R"],
                                         dither=kw["dither"], key=jax.random.key(0),
                                         redesign_every=10)  # fmt: skip
        r = jc.rollout_plant(PLANT, ctrl, X0_A, 30, DT,
                             integrator=jc.Integrator.fixed_step())  # fmt: skip
        return r.status, r.states, r.records

    status, states, records = jax.jit(run)(jnp.asarray(bad))
    assert int(status) == jc.DESIGN_FAILED
    assert _finite((states, records))
    np.testing.assert_array_equal(states, np.broadcast_to(X0_A, (31, 4)))
    # Under vmap: the good member runs (not a failure), the bad one is flagged.
    statuses, states, _ = jax.vmap(run)(jnp.stack([jnp.asarray(good[field]),
                                                   jnp.asarray(bad)]))  # fmt: skip
    assert not bool(jc.run_failed(statuses[0])) and int(statuses[1]) == jc.DESIGN_FAILED
    assert _finite(states)


# --- concrete ts and dt: ValueError at trace time, before compiling ----------------

X0_P = jnp.array([0.1, 0.0, -0.1, 0.0])
U_P = jnp.zeros((3, 2))
_ZERO_GAIN = jc.LinearController(jnp.zeros((2, 4)))
BAD_DTS = [
    (-0.01, "-0.01"),
    (np.float64(-0.01), "-0.01"),
    (jnp.asarray(0.0), "0.0"),
    (np.array(np.nan), "nan"),
    (np.array(np.inf), "inf"),
]
DT_CALLS = {
    "simulate_plant": lambda dt: jc.simulate_plant(PLANT, X0_P, U_P, dt),
    "simulate_plant-status": lambda dt: jc.simulate_plant(PLANT, X0_P, U_P, dt,
                                                          return_status=True),
    "extended_kalman_filter": lambda dt: _ekf(dt=dt),
    "rollout_plant": lambda dt: jc.rollout_plant(PLANT, _ZERO_GAIN, X0_P, 3, dt),
    "discretise": lambda dt: PLANT.discretise(dt),
    "closed_loop_runs": lambda dt: jc.closed_loop_runs(
        _ZERO_GAIN, jc.Scenarios(X0_P[None], PLANT), 3, dt=dt
    ),
    "paper_input": lambda dt: jc.paper_input(3, dt),
    "quadratic_cost": lambda dt: jc.quadratic_cost(dt),
}  # fmt: skip


@pytest.mark.parametrize("call", list(DT_CALLS))
@pytest.mark.parametrize("dt, shown", BAD_DTS, ids=[s for _, s in BAD_DTS[:1]]
                         + ["np-float64", "jax-zero", "np-nan", "np-inf"])  # fmt: skip
def test_a_concrete_bad_dt_is_a_value_error_naming_it(call, dt, shown):
    # simulate_plant and extended_kalman_filter found a NumPy or JAX dt only when
    # the compiled run ran (an array argument is a tracer inside eqx.filter_jit).
    with pytest.raises(ValueError, match=rf"dt must be positive and finite, got "
                       rf"{shown}"):  # fmt: skip
        DT_CALLS[call](dt)


@pytest.mark.filterwarnings("ignore:overflow encountered in cast:RuntimeWarning")
def test_a_dt_that_overflows_the_run_s_dtype_is_named():
    plant32 = PLANT.astype(jnp.float32)
    with pytest.raises(
        ValueError, match=r"dt must be positive and finite, got 1e\+300"
    ):
        jc.simulate_plant(plant32, X0_P.astype(jnp.float32), U_P.astype(jnp.float32),
                          np.float64(1e300))  # fmt: skip


def test_a_traced_bad_dt_keeps_its_run_time_check():
    run = jax.jit(lambda dt: jc.simulate_plant(PLANT, X0_P, U_P, dt))
    with pytest.raises(RUNTIME_ERRORS, match="dt must be positive and finite"):
        jax.block_until_ready(run(-0.01))
    with pytest.raises(RUNTIME_ERRORS, match="dt must be positive and finite"):
        jax.block_until_ready(jax.jit(lambda dt: _ekf(dt=dt).states)(-0.01))


def _forcing(t):
    return jnp.zeros(2)


BAD_TS = [
    ([0.0, 1.0, 0.5], r"ts must be strictly increasing, got ts\[2\] = 0.5 after "
     r"ts\[1\] = 1.0"),
    (np.array([0.0, 0.1, 0.2, 0.2]), r"ts must be strictly increasing, got ts\[3\] = "
     r"0.2 after ts\[2\] = 0.2"),
    (jnp.array([1.0, 0.0]), r"ts must be strictly increasing, got ts\[1\] = 0.0 "
     r"after ts\[0\] = 1.0"),
    (np.array([0.0, np.nan, 1.0]), r"ts must be finite, got .*first at index \(1,\): "
     r"nan"),
    (np.array([0.0, np.inf]), r"ts must be finite, got .*first at index \(1,\): inf"),
]  # fmt: skip


@pytest.mark.parametrize(
    "ts, match", BAD_TS, ids=["list", "np-repeated", "jax-decreasing", "nan", "inf"]
)
def test_concrete_times_that_do_not_increase_are_a_value_error(ts, match):
    with pytest.raises(ValueError, match=match):
        jc.simulate_plant(PLANT, X0_P, _forcing, ts=ts)
    with pytest.raises(ValueError, match=match):
        jc.simulate_plant(PLANT, X0_P, _forcing, ts=ts, return_status=True)
    # Closed over by a jitted function, the times are still concrete.
    with pytest.raises(ValueError, match=match):
        jax.jit(lambda x0: jc.simulate_plant(PLANT, x0, _forcing, ts=ts))(X0_P)


def test_traced_times_keep_their_run_time_check_and_good_times_run():
    run = jax.jit(lambda ts: jc.simulate_plant(PLANT, X0_P, _forcing, ts=ts))
    with pytest.raises(RUNTIME_ERRORS, match="ts must be strictly increasing"):
        jax.block_until_ready(run(jnp.array([0.0, 1.0, 0.5])))
    ts = np.array([0.0, 0.1, 0.2])
    np.testing.assert_allclose(
        run(ts), jc.simulate_plant(PLANT, X0_P, _forcing, ts=ts), rtol=1e-12
    )
