"""Input-output polynomial models (NARX): structure, free run, companion form, and the
fits (least squares, FROLS, STLSQ, simulation-error refinement) on known truth."""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcmsd as jc

RUNTIME_ERRORS = (eqx.EquinoxRuntimeError, jax.errors.JaxRuntimeError)

# The test system of SysIdentPy's documentation (its FROLS example):
#     y[k] = 0.2 y[k-1] + 0.1 y[k-1] u[k-1] + 0.9 u[k-2],   u ~ U(-1, 1).
TRUE_TERMS = ("y[k-1]", "y[k-1] u[k-1]", "u[k-2]")
TRUE_COEFFS = (0.2, 0.1, 0.9)


def true_system(n, seed, snr_db=None):
    """The record (outputs with white noise at `snr_db` if given) and clean y."""
    rng = np.random.default_rng(seed)
    u = rng.uniform(-1.0, 1.0, size=n)
    y = np.zeros(n)
    for k in range(2, n):
        y[k] = 0.2 * y[k - 1] + 0.1 * y[k - 1] * u[k - 1] + 0.9 * u[k - 2]
    measured = y
    if snr_db is not None:
        measured = y + rng.normal(size=n) * y.std() / 10 ** (snr_db / 20)
    return jc.IODataset(measured, u, 1.0), y


CANDIDATES = jc.NARXStructure.polynomial(2, 2, 2, current_input=False)


def true_structure():
    names = CANDIDATES.term_names()
    return CANDIDATES.select([names.index(t) for t in TRUE_TERMS])


# --- structure -----------------------------------------------------------------------


def test_structure_counts_names_and_order():
    full = jc.NARXStructure.polynomial(4, 4, 3)
    assert full.n_variables == 9 and full.n_terms == 220 and full.max_lag == 4
    s = jc.NARXStructure.polynomial(1, 1, 2, constant=False)
    assert s.variable_names() == ["y[k-1]", "u[k]", "u[k-1]"]
    assert s.term_names() == [
        "y[k-1]",
        "u[k]",
        "u[k-1]",
        "y[k-1]^2",
        "y[k-1] u[k]",
        "y[k-1] u[k-1]",
        "u[k]^2",
        "u[k] u[k-1]",
        "u[k-1]^2",
    ]
    two = jc.NARXStructure.polynomial(1, 0, 1, n_outputs=2, n_inputs=2)
    assert two.variable_names() == ["y1[k-1]", "y2[k-1]", "u1[k]", "u2[k]"]
    assert two.variable_names(("a", "b"), ("p", "q"))[2] == "p[k]"
    sub = s.select([5, 0])
    assert sub.term_names() == ["y[k-1] u[k-1]", "y[k-1]"]


@pytest.mark.parametrize(
    "na, nb, degree, cap, ny, nu",
    [(4, 6, 3, 2, 1, 1), (4, 6, 3, 0, 1, 1), (2, 1, 3, 1, 2, 1), (1, 2, 4, 3, 1, 2)],
)
def test_structure_max_input_degree_counts_and_caps(na, nb, degree, cap, ny, nu):
    s = jc.NARXStructure.polynomial(
        na, nb, degree, n_outputs=ny, n_inputs=nu, max_input_degree=cap
    )
    n_y, n_u = ny * na, nu * (nb + 1)
    # Closed form: choose i output and j input variables with repetition.
    expected = sum(
        math.comb(n_y + i - 1, i) * math.comb(n_u + j - 1, j)
        for i in range(degree + 1)
        for j in range(min(cap, degree - i) + 1)
    )
    assert s.n_terms == expected
    assert max(sum(v >= n_y for v in t) for t in s.terms) == cap
    full = jc.NARXStructure.polynomial(na, nb, degree, n_outputs=ny, n_inputs=nu)
    assert set(s.terms) <= set(full.terms)
    assert jc.NARXStructure.polynomial(
        na, nb, degree, n_outputs=ny, n_inputs=nu, max_input_degree=degree
    ).terms == full.terms


def test_structure_max_input_degree_on_the_silverbox_candidates():
    # The benchmark's candidate set: 364 cubic monomials, 280 of input degree <= 2.
    assert jc.NARXStructure.polynomial(4, 6, 3).n_terms == 364
    s = jc.NARXStructure.polynomial(4, 6, 3, max_input_degree=2)
    assert s.n_terms == 280 and "u[k]^3" not in s.term_names()
    assert "y[k-1] u[k]^2" in s.term_names()


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (
            dict(output_lags=1, input_lags=1, degree=2, max_input_degree=-1),
            "max_input_degree",
        ),
        (
            dict(output_lags=1, input_lags=1, degree=2, max_input_degree=1.5),
            "max_input_degree",
        ),
        (dict(output_lags=-1, input_lags=1, degree=2), "output_lags"),
        (dict(output_lags=0, input_lags=0, degree=2, current_input=False), "variable"),
        (dict(output_lags=1, input_lags=1, degree=0), "degree"),
        (dict(output_lags=1.5, input_lags=1, degree=2), "output_lags"),
    ],
)
def test_structure_refuses_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        jc.NARXStructure.polynomial(**kwargs)


def test_structure_refuses_bad_terms():
    with pytest.raises(ValueError, match="distinct"):
        jc.NARXStructure(1, 1, 1, 1, False, [(0,), (0,)])
    with pytest.raises(ValueError, match="outside"):
        jc.NARXStructure(1, 1, 1, 1, False, [(0, 5)])
    with pytest.raises(ValueError, match="at least one term"):
        jc.NARXStructure(1, 1, 1, 1, False, [])
    with pytest.raises(ValueError, match="indices"):
        CANDIDATES.select([99])


def test_regressors_are_the_lagged_monomials():
    rng = np.random.default_rng(3)
    y, u = rng.normal(size=(30, 1)), rng.normal(size=(30, 1))
    s = jc.NARXStructure.polynomial(2, 1, 2)  # z = y[k-1], y[k-2], u[k], u[k-1]
    phi, target = s.regressors(jc.IODataset(y, u, 0.5))
    k = np.arange(2, 30)
    z = np.stack([y[k - 1, 0], y[k - 2, 0], u[k, 0], u[k - 1, 0]], axis=1)
    want = [np.ones(len(k))]
    want += [z[:, i] for i in range(4)]
    want += [z[:, i] * z[:, j] for i in range(4) for j in range(i, 4)]
    np.testing.assert_allclose(phi, np.stack(want, 1), rtol=1e-14)
    np.testing.assert_array_equal(target, y[2:])


def test_regressors_refuse_mismatched_data():
    with pytest.raises(ValueError, match="outputs"):
        jc.NARXStructure.polynomial(2, 2, 2, n_outputs=2).regressors(
            jc.IODataset(np.zeros(10), np.zeros(10), 1.0)
        )
    with pytest.raises(ValueError, match="max_lag"):
        CANDIDATES.regressors(jc.IODataset(np.zeros(2), np.zeros(2), 1.0))


def test_iodataset_shapes_slices_and_errors():
    d = jc.IODataset(np.arange(10), np.ones(10), 0.1)
    assert d.outputs.shape == (10, 1) and d.outputs.dtype == jnp.float64
    assert d[2:5].n_samples == 3 and float(d[2:5].outputs[0, 0]) == 2.0
    with pytest.raises(ValueError, match="same"):
        jc.IODataset(np.zeros(3), np.zeros(4), 0.1)
    with pytest.raises(ValueError, match="dt"):
        jc.IODataset(np.zeros(3), np.zeros(3), -1.0)
    with pytest.raises(ValueError, match="contiguous"):
        d[::2]


# --- free run and the companion form -------------------------------------------------


def numpy_free_run(theta, structure, u, y0):
    """The free run written out in NumPy, term by term, for the structure's names."""
    y = list(y0[:, 0])
    na, nb = structure.output_lags, structure.input_lags
    first = 0 if structure.current_input else 1
    for k in range(len(y0), len(u)):
        z = [y[k - i] for i in range(1, na + 1)]
        z += [u[k - i, 0] for i in range(first, nb + 1)]
        phi = [np.prod([z[v] for v in t]) for t in structure.terms]
        y.append(float(np.dot(phi, theta[:, 0])))
    return np.asarray(y)[:, None]


def small_model(dtype=np.float64):
    s = jc.NARXStructure.polynomial(2, 2, 2)
    rng = np.random.default_rng(0)
    theta = 0.05 * rng.normal(size=(s.n_terms, 1))
    theta[1, 0], theta[2, 0] = 0.6, -0.2  # y[k-1], y[k-2]: a stable linear part
    keep = [i for i, t in enumerate(s.terms) if t.count(2) <= 1]  # affine in u[k]
    sub = s.select(keep)
    return jc.NARXModel(sub, jnp.asarray(theta[keep], dtype))


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_free_run_equals_numpy_and_the_companion_polynomial_model(dtype):
    model = small_model(dtype)
    rng = np.random.default_rng(1)
    u = rng.uniform(-1, 1, size=(60, 1))
    y0 = rng.normal(size=(3, 1)) * 0.1
    ys = model.simulate(jnp.asarray(u, dtype), jnp.asarray(y0, dtype))
    assert ys.dtype == dtype and ys.shape == (60, 1)
    want = numpy_free_run(np.asarray(model.theta, np.float64), model.structure, u, y0)
    tol = 1e-5 if dtype == np.float32 else 1e-12
    np.testing.assert_allclose(ys, want, rtol=tol, atol=tol)
    # The companion form: a PolynomialModel with state [1, y[k-1], y[k-2], u[k-1],
    # u[k-2]] whose free run is the NARX model's.
    pm = model.to_polynomial_model()
    assert pm.n == 5 and pm.m == 1
    x0 = model.companion_state(np.asarray(want, dtype), jnp.asarray(u, dtype), 3)
    xs = pm.simulate(x0, jnp.asarray(u[3:], dtype))
    np.testing.assert_allclose(xs[1:, 1], want[3:, 0], rtol=tol, atol=tol)
    np.testing.assert_allclose(xs[1:, 3], u[3:, 0], rtol=tol)  # u[k-1] shifts in


def test_companion_form_supports_control_design():
    # A linear NARX (an ARX) in companion form is a linear state-space model; LQR
    # on it is SciPy's.
    scipy_linalg = pytest.importorskip("scipy.linalg")
    s = jc.NARXStructure.polynomial(2, 1, 1, current_input=False, constant=False)
    model = jc.NARXModel(s, np.array([[1.5], [-0.7], [0.5]]))
    pm = model.to_polynomial_model()
    a, b = np.asarray(pm.A[0]), np.asarray(pm.B[0])
    np.testing.assert_allclose(a, [[1.5, -0.7, 0.5], [1, 0, 0], [0, 0, 0]])
    np.testing.assert_allclose(b, [[0], [0], [1]])
    q, r = np.eye(3), np.eye(1)
    k = jc.dlqr(a, b, q, r)[0]
    p = scipy_linalg.solve_discrete_are(a, b, q, r)
    np.testing.assert_allclose(k, np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a), 1e-8)


def test_companion_form_refuses_terms_nonlinear_in_the_current_input():
    s = jc.NARXStructure.polynomial(1, 0, 2)
    with pytest.raises(ValueError, match=r"u\[k\]\^2"):
        jc.NARXModel(s, np.zeros((s.n_terms, 1))).to_polynomial_model()


def test_free_run_flags_divergence_and_raises_by_default():
    s = jc.NARXStructure.polynomial(1, 0, 1, constant=False)  # y[k-1], u[k]
    model = jc.NARXModel(s, np.array([[2.0], [1.0]]))
    u = np.ones((40, 1))
    ys, code = model.simulate(u, np.ones((1, 1)), escape_radius=1e3, return_status=True)
    assert int(code) == jc.ESCAPED and np.all(np.isfinite(ys))
    assert float(jnp.max(jnp.abs(ys))) <= 1e3
    with pytest.raises(RUNTIME_ERRORS, match="escaped|diverged"):
        model.simulate(u, np.ones((1, 1)), escape_radius=1e3)
    with pytest.raises(ValueError, match="N0"):
        model.simulate(u, np.ones((0, 1)))


def test_free_run_is_jittable_vmappable_and_differentiable():
    model = small_model()
    rng = np.random.default_rng(2)
    u = jnp.asarray(rng.uniform(-1, 1, size=(40, 1)))
    y0 = jnp.asarray(rng.normal(size=(3, 1)) * 0.1)

    def loss(theta):
        ys = jc.NARXModel(model.structure, theta).simulate(u, y0)
        return jnp.sum(ys[3:] ** 2)

    grad = jax.jit(jax.grad(loss))(model.theta)
    eps = 1e-6
    for i in (0, 1, 5):
        e = jnp.zeros_like(model.theta).at[i, 0].set(eps)
        fd = (loss(model.theta + e) - loss(model.theta - e)) / (2 * eps)
        np.testing.assert_allclose(grad[i, 0], fd, rtol=1e-6)
    thetas = jnp.stack([model.theta, 0.5 * model.theta])
    batch = jax.vmap(lambda t: jc.NARXModel(model.structure, t).simulate(u, y0))(thetas)
    np.testing.assert_allclose(
        batch[1], jc.NARXModel(model.structure, 0.5 * model.theta).simulate(u, y0)
    )


def test_equations_name_the_terms():
    s = true_structure()
    text = jc.NARXModel(s, np.array([[0.2], [0.1], [-0.9]])).equations(precision=3)
    assert text == "y[k] = 0.2 y[k-1] + 0.1 y[k-1] u[k-1] - 0.9 u[k-2]"
    assert "V2[k] = " in jc.NARXModel(s, np.ones((3, 1))).equations(["V2"], ["V1"])


def test_model_refuses_bad_theta():
    with pytest.raises(ValueError, match="theta must have shape"):
        jc.NARXModel(CANDIDATES, np.zeros((3, 1)))
    with pytest.raises(ValueError, match="theta must be finite"):
        jc.NARXModel(true_structure(), np.array([[np.nan], [0.0], [0.0]]))


# --- fits on known truth -------------------------------------------------------------


def test_least_squares_batch_and_rls_agree_with_numpy():
    data, _ = true_system(400, 0, snr_db=20)
    phi, y = CANDIDATES.regressors(data)
    want, *_ = np.linalg.lstsq(np.asarray(phi), np.asarray(y), rcond=None)
    batch = jc.fit_narx(data, CANDIDATES)
    np.testing.assert_allclose(batch.theta, want, rtol=1e-8, atol=1e-10)
    recursive = jc.fit_narx(data, CANDIDATES, method="rls", p0=1e10)
    np.testing.assert_allclose(recursive.theta, want, rtol=1e-6, atol=1e-8)
    with pytest.raises(ValueError, match="method"):
        jc.fit_narx(data, CANDIDATES, method="qr")
    with pytest.raises(ValueError, match="method='rls'"):
        jc.fit_narx(data, CANDIDATES, p0=1.0)


def test_frols_error_reduction_ratios_equal_sysidentpy():
    sysidentpy = pytest.importorskip("sysidentpy")
    from sysidentpy.basis_function import Polynomial
    from sysidentpy.model_structure_selection import FROLS

    data, _ = true_system(500, 4, snr_db=30)
    ours = jc.frols(data, CANDIDATES, max_terms=5, criterion="aic")
    peer = FROLS(
        order_selection=False,
        n_terms=5,
        ylag=2,
        xlag=2,
        basis_function=Polynomial(degree=2),
    )
    peer.fit(X=np.asarray(data.inputs), y=np.asarray(data.outputs))
    assert sysidentpy.__version__ == "0.9.0"
    # The same ranking and the same ERR values (SysIdentPy's `err` is over all its
    # candidates in selection order).
    np.testing.assert_allclose(ours.err[:5], np.asarray(peer.err)[:5], rtol=1e-8)
    # SysIdentPy codes a term by its variables: 1001 = y[k-1], 2002 = u[k-2].
    variables = CANDIDATES.variable_names()
    ours_terms = [
        sorted(variables[v] for v in CANDIDATES.terms[j]) for j in ours.order[:5]
    ]
    peer_terms = [
        sorted(f"{'yu'[c // 1000 - 1]}[k-{c % 1000}]" for c in row if c)
        for row in np.asarray(peer.final_model, int)
    ]
    assert ours_terms == peer_terms


@pytest.mark.parametrize("snr_db, criteria", [(None, ("aic", "bic")), (30, ("bic",))])
def test_frols_selects_exactly_the_true_terms(snr_db, criteria):
    data, _ = true_system(1000, 0, snr_db)
    for criterion in criteria:
        result = jc.frols(data, CANDIDATES, max_terms=10, criterion=criterion)
        assert sorted(result.names) == sorted(TRUE_TERMS), (criterion, result.names)
        coeffs = dict(zip(result.names, np.asarray(result.model.theta[:, 0])))
        tol = 1e-10 if snr_db is None else 5e-3
        for name, c in zip(TRUE_TERMS, TRUE_COEFFS):
            assert abs(coeffs[name] - c) < tol


def test_frols_in_the_gram_domain_ranks_as_modified_gram_schmidt():
    data, _ = true_system(800, 6, snr_db=30)
    mgs = jc.frols(data, CANDIDATES, max_terms=12, criterion="bic")
    gram = jc.frols(data, CANDIDATES, max_terms=12, criterion="bic", method="gram")
    assert gram.order == mgs.order and gram.n_terms == mgs.n_terms
    np.testing.assert_allclose(gram.err, mgs.err, rtol=1e-9, atol=1e-14)
    np.testing.assert_allclose(gram.model.theta, mgs.model.theta, rtol=1e-8)
    with pytest.raises(ValueError, match="method"):
        jc.frols(data, CANDIDATES, max_terms=3, method="qr")


def test_frols_stops_on_validation_free_run():
    data, _ = true_system(1200, 5, snr_db=30)
    result = jc.frols(
        data[:800],
        CANDIDATES,
        max_terms=8,
        criterion="validation",
        validation=data[800:],
    )
    assert len(result.criterion) == 8
    assert result.n_terms == int(np.argmin(result.criterion)) + 1
    assert set(TRUE_TERMS) <= set(result.names)
    with pytest.raises(ValueError, match="validation"):
        jc.frols(data, CANDIDATES, max_terms=3, criterion="validation")
    with pytest.raises(ValueError, match="max_terms"):
        jc.frols(data, CANDIDATES, max_terms=0)


def test_stlsq_recovers_the_true_terms():
    data, _ = true_system(600, 0)
    model = jc.stlsq(data, CANDIDATES, threshold=0.02)
    assert sorted(model.structure.term_names()) == sorted(TRUE_TERMS)
    coeffs = dict(zip(model.structure.term_names(), np.asarray(model.theta[:, 0])))
    for name, c in zip(TRUE_TERMS, TRUE_COEFFS):
        np.testing.assert_allclose(coeffs[name], c, rtol=1e-10)
    with pytest.raises(ValueError, match="threshold"):
        jc.stlsq(data, CANDIDATES, threshold=-1.0)
    with pytest.raises(ValueError, match="no term"):
        jc.stlsq(data, CANDIDATES, threshold=1e6)


@pytest.mark.parametrize("optimizer", ["levenberg_marquardt", "lbfgs"])
def test_simulation_error_removes_the_output_noise_bias(optimizer):
    # At 10 dB output SNR the noise sits in the regressor y[k-1]: least squares
    # shrinks its coefficient 0.2 to 0.180 (errors in variables). The free-run
    # (output-error) fit sees no measured output after the start: 0.200.
    data, _ = true_system(2000, 1, snr_db=10)
    start = jc.fit_narx(data, true_structure())
    assert abs(float(start.theta[0, 0]) - 0.2) > 0.015
    steps = 20 if optimizer == "levenberg_marquardt" else 100
    result = jc.refine_free_run(start, data, optimizer=optimizer, max_steps=steps)
    assert result.status == jc.SUCCESS and result.best >= 1
    assert abs(float(result.model.theta[0, 0]) - 0.2) < 0.003
    assert abs(float(result.model.theta[2, 0]) - 0.9) < 0.01
    assert float(result.rmse[result.best]) < float(result.rmse[0])


def test_refinement_rejects_unstable_candidates_and_keeps_the_best_stable():
    data, _ = true_system(300, 2)
    s = true_structure()
    # An unstable start (y[k-1] coefficient 1.5): the result says so instead of
    # returning NaNs.
    bad = jc.NARXModel(s, np.array([[1.5], [0.0], [0.9]]))
    result = jc.refine_free_run(bad, data, max_steps=1)
    assert np.isinf(float(result.rmse[0])) and int(result.statuses[0]) == jc.ESCAPED
    # Measured: the one step does not reach a stable model either, so the start is
    # returned, flagged, and its coefficients are the start's (finite, not NaN).
    assert int(result.statuses[1]) == jc.ESCAPED
    assert result.best == 0 and result.status == jc.ESCAPED
    np.testing.assert_array_equal(result.model.theta, bad.theta)
    # Growing windows: stages judged on the full record; the best one is kept.
    good = jc.fit_narx(data, s)
    grown = jc.refine_free_run(good, data, windows=(50, 150, 300), max_steps=5)
    assert grown.rmse.shape == (4,) and grown.steps.shape == (3,)
    assert float(grown.rmse[grown.best]) == float(np.min(np.asarray(grown.rmse)))
    with pytest.raises(ValueError, match="windows"):
        jc.refine_free_run(good, data, windows=(300, 150))
    with pytest.raises(ValueError, match="optimizer"):
        jc.refine_free_run(good, data, optimizer="adam")


# --- found by review -----------------------------------------------------------------


def test_sensitivity_recursion_equals_forward_mode_through_the_scan():
    # The free run's Jacobian in theta, by the custom_jvp sensitivity recursion,
    # against jax.jacfwd through NARXModel.simulate: two outputs, output lags 0 and
    # 2, and a run that escapes (held outputs: their derivative is the last good
    # output's).
    from jaxcmsd._narx.refine import _free_run_in_theta

    rng = np.random.default_rng(7)
    for na in (0, 2):
        s = jc.NARXStructure.polynomial(na, 1, 2, n_outputs=2)
        theta = jnp.asarray(0.1 * rng.normal(size=(s.n_terms, 2)))
        u = jnp.asarray(rng.uniform(-1, 1, size=(30, 1))).at[12, 0].set(80.0)
        y0 = jnp.asarray(0.1 * rng.normal(size=(max(na, 1), 2)))
        radius = jnp.asarray(5.0)
        n0 = y0.shape[0]

        def plain(t):
            model = jc.NARXModel(s, t)
            ys, _ = model.simulate(u, y0, escape_radius=radius, return_status=True)
            return ys[n0:]

        ours = jax.jacfwd(_free_run_in_theta, argnums=1)(s, theta, u, y0, radius)
        np.testing.assert_allclose(ours, jax.jacfwd(plain)(theta), atol=1e-12)
        _, code = jc.NARXModel(s, theta).simulate(
            u, y0, escape_radius=radius, return_status=True
        )
        assert int(code) == jc.ESCAPED  # the held branch was exercised


def test_review_edge_cases_are_clear_errors_or_correct():
    s0 = jc.NARXStructure.polynomial(0, 1, 1, n_outputs=2, n_inputs=2)
    with pytest.raises(ValueError, match="output_lags >= 1"):
        jc.NARXModel(s0, np.zeros((s0.n_terms, 2))).to_polynomial_model()
    with pytest.raises(ValueError, match="outputs"):
        jc.IODataset(np.array([0.0, np.nan, 1.0]), np.zeros(3), 1.0)
    with pytest.raises(ValueError, match="inputs"):
        jc.IODataset(np.zeros(3), np.array([0.0, np.inf, 1.0]), 1.0)
    with pytest.raises(ValueError, match="distinct"):
        CANDIDATES.select([1, 1])
    with pytest.raises(ValueError, match="index"):
        CANDIDATES.select([1.5])
    data, _ = true_system(300, 3)
    with pytest.raises(ValueError, match="max_terms"):
        jc.frols(data, CANDIDATES, max_terms=2.5)
    with pytest.raises(ValueError, match="validation_init"):
        jc.frols(
            data,
            CANDIDATES,
            max_terms=3,
            criterion="validation",
            validation=data[:100],
            validation_init=100,
        )
    model = jc.fit_narx(data, true_structure())
    for bad in (0.0, -1.0, np.nan):
        with pytest.raises(ValueError, match="escape_factor"):
            jc.refine_free_run(model, data, escape_factor=bad)
    with pytest.raises(ValueError, match="validation must be longer"):
        jc.refine_free_run(model, data, validation=data[:2])
    with pytest.raises(ValueError, match="companion_state needs"):
        model.companion_state(np.zeros((10, 2)), np.zeros((10, 1)), 3)


def test_frols_ignores_an_output_with_no_energy():
    data, _ = true_system(600, 8)
    two = jc.IODataset(
        np.concatenate([data.outputs, np.zeros_like(data.outputs)], 1), data.inputs, 1.0
    )
    s2 = jc.NARXStructure.polynomial(2, 2, 2, n_outputs=2, current_input=False)
    result = jc.frols(two, s2, max_terms=6, criterion="bic")
    assert np.all(np.isfinite(result.err))
    with pytest.raises(ValueError, match="every output is zero"):
        jc.frols(
            jc.IODataset(np.zeros(50), data.inputs[:50], 1.0), CANDIDATES, max_terms=2
        )


def test_refinement_of_a_float32_model_returns_float32():
    data, _ = true_system(300, 9, snr_db=20)
    data32 = jc.IODataset(
        data.outputs.astype(np.float32), data.inputs.astype(np.float32), 1.0
    )
    start = jc.fit_narx(data32, true_structure())
    assert start.theta.dtype == jnp.float32
    result = jc.refine_free_run(start, data32, max_steps=5)
    assert result.model.theta.dtype == jnp.float32 and result.status == jc.SUCCESS


def test_unstandardise_gives_the_same_free_run_on_raw_signals():
    data, _ = true_system(400, 10, snr_db=30)
    y = np.asarray(data.outputs) * 0.05 + 0.3  # volts-like scale and an offset
    u = np.asarray(data.inputs) * 2.0 - 0.1
    my, sy, mu, su = y.mean(), y.std(), u.mean(), u.std()
    scaled = jc.IODataset((y - my) / sy, (u - mu) / su, 1.0)
    s = jc.NARXStructure.polynomial(2, 2, 3, constant=False)
    model = jc.frols(scaled, s, max_terms=8, criterion="bic").model
    raw = model.unstandardise(my, sy, mu, su)
    assert raw.structure.n_terms > model.structure.n_terms
    want = my + sy * np.asarray(model.free_run(scaled, init=5))
    got = raw.free_run(jc.IODataset(y, u, 1.0), init=5)
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-12)
    with pytest.raises(ValueError, match="output_std"):
        model.unstandardise(my, 0.0, mu, su)
