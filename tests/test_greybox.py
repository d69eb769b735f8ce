"""Gray-box fitting (`jaxcmsd.fit_parameters`): recovery, the covariance against
SciPy and by Monte-Carlo, multiple shooting, identifiability, statuses, errors.

The CMSD tests share one compiled fit (the paper's experiment, 1000 samples, the
fixed-step integrator, the same options), except the Monte-Carlo coverage test (one
Bosh3 step per sample, as the report's study); the Duffing tests share another."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
import scipy.integrate
import scipy.optimize
from hypothesis import given, settings, strategies as hst

import jaxcmsd as jc
from jaxcmsd._greybox import fit as gb_fit, parametrisation, problem, shooting
from jaxcmsd.paper import THIRD_ORDER_STEP, paper_experiment
from jaxcmsd.systems import Duffing

FIXED = jc.Integrator.fixed_step()
CMSD_FREE = ("m1", "m2", "k1", "k2", "delta1", "delta2", "mu1", "mu2")
DUFFING_FREE = ("m", "c", "k", "alpha")
DUFFING = Duffing(m=1.0, c=0.3, k=2.0, alpha=0.8)
DT = 0.05


def _relative_error(values, system, names):
    truth = np.array([float(jc.get_param(system, n)) for n in names])
    return np.max(np.abs(np.asarray(values) / truth - 1))


def _all_finite(tree):
    leaves = [x for x in jax.tree.leaves(tree) if eqx.is_inexact_array(x)]
    # Infinite standard errors mark undetermined parameters; NaN is never allowed.
    return all(not np.any(np.isnan(np.asarray(x))) for x in leaves)


def _duffing_inputs(n=150, seed=0):
    t = np.arange(n) * DT
    rng = np.random.default_rng(seed)
    u = sum(np.sin(w * t + p) for w, p in zip((0.7, 1.3, 2.9), rng.uniform(0, 6, 3)))
    return jnp.asarray(0.8 * u)[:, None]


_U = _duffing_inputs()
# The Duffing record of every Duffing test (the fixture and the hypothesis test).
_DUFFING_DATA = jc.Dataset(
    jc.simulate_plant(DUFFING, jnp.array([0.5, 0.0]), _U, DT, integrator=FIXED), _U, DT
)


@pytest.fixture(scope="module")
def cmsd_data():
    return paper_experiment(n_samples=1000, integrator=FIXED)


@pytest.fixture(scope="module")
def duffing_data():
    return _DUFFING_DATA


def _fit_cmsd(guess, data, **kw):
    return jc.fit_parameters(
        guess, data, free=CMSD_FREE, positive=CMSD_FREE, integrator=FIXED, **kw
    )


def _fit_duffing(guess, data, **kw):
    kw.setdefault("integrator", FIXED)
    return jc.fit_parameters(guess, data, free=DUFFING_FREE, **kw)


# --- recovery ----------------------------------------------------------------------


@pytest.mark.parametrize("convention", ["printed", "table3"])
def test_recovers_table_one_from_thirty_percent_off(convention):
    true = jc.CMSDParams.paper(convention)
    data = paper_experiment(convention=convention, n_samples=1000, integrator=FIXED)
    guess = jc.replace_params(true, {f: 1.3 * getattr(true, f) for f in CMSD_FREE})
    fit = _fit_cmsd(guess, data)
    assert jc.status_name(fit.status) == "success"
    assert _relative_error(fit.values, true, CMSD_FREE) <= 1e-6
    # The fitted system is the system with the values written in.
    for name, value in zip(fit.names, np.asarray(fit.values)):
        assert float(getattr(fit.system, name)) == pytest.approx(value, rel=1e-12)
    assert fit.history[0] > 1.0 and fit.history[-1] < 1e-20
    # Never worse, to rounding: a rejected step's loss is evaluated again on another
    # path (the primal of a linearisation), which XLA may round differently (seen:
    # 3.6e-14 on a loss of ~2, with the unrolled fixed step).
    history = np.asarray(fit.history)
    assert np.all(np.diff(history) <= 1e-12 * history[:-1])
    assert set(fit.stderr) == set(CMSD_FREE)


def test_jit_gives_the_eager_fit(duffing_data):
    guess = jc.replace_params(DUFFING, {"k": 2.4, "alpha": 0.6})
    eager = _fit_duffing(guess, duffing_data)
    jitted = jax.jit(lambda d: _fit_duffing(guess, d).values)(duffing_data)
    np.testing.assert_allclose(jitted, eager.values, rtol=1e-12)


def test_continuous_forcing_form():
    def u_fn(t):
        return jnp.array([jnp.cos(1.3 * t) + 0.5 * jnp.sin(2.9 * t)])

    ts = jnp.linspace(0.0, 8.0, 161)
    states = jc.simulate_plant(DUFFING, jnp.array([0.5, 0.0]), u_fn, ts=ts)
    guess = jc.replace_params(DUFFING, {"c": 0.2, "k": 1.6})
    fit = jc.fit_parameters(
        guess, None, free=DUFFING_FREE, ts=ts, states=states, u_fn=u_fn
    )
    assert jc.status_name(fit.status) == "success"
    assert _relative_error(fit.values, DUFFING, DUFFING_FREE) <= 1e-6


def test_io_dataset_measurement_map_with_a_fitted_offset(duffing_data):
    """Only the displacement is measured, with an offset that is a parameter too."""

    def field(t, x, u, p):
        force = u[0] - p["c"] * x[1] - p["k"] * x[0] - p["alpha"] * x[0] ** 3
        return jnp.stack([x[1], force / p["m"]])

    params = {"m": 1.0, "c": 0.3, "k": 2.0, "alpha": 0.8, "y0": 0.1}
    true = jc.ODESystem(field, 2, 1, params)
    xs = duffing_data.clean_states

    def measure(system, x):
        return x[:1] + system.params["y0"]

    y = xs[:, :1] + 0.1
    data = jc.IODataset(
        y, jnp.concatenate([duffing_data.inputs, duffing_data.inputs[-1:]]), DT
    )
    free = ("params.m", "params.c", "params.k", "params.alpha", "params.y0")
    guess = jc.replace_params(true, {"params.k": 1.7, "params.y0": 0.0})
    fit = jc.fit_parameters(
        guess, data, free=free, measure=measure, x0=xs[0], integrator=FIXED
    )
    assert jc.status_name(fit.status) == "success"
    truth = np.array([1.0, 0.3, 2.0, 0.8, 0.1])
    np.testing.assert_allclose(fit.values, truth, rtol=1e-6)
    assert fit.residual.shape == (y.shape[0], 1)


def test_fitted_initial_state(duffing_data):
    """A wrong initial state biases the fit; fitting it too removes the bias."""
    guess = jc.replace_params(DUFFING, {"k": 2.3})
    wrong = duffing_data.states[0] + jnp.array([0.05, -0.1])
    fixed = _fit_duffing(guess, duffing_data, x0=wrong)
    fitted = _fit_duffing(guess, duffing_data, x0=wrong, fit_x0=True)
    assert _relative_error(fixed.values, DUFFING, DUFFING_FREE) > 1e-3
    assert _relative_error(fitted.values, DUFFING, DUFFING_FREE) <= 1e-6
    np.testing.assert_allclose(fitted.x0, duffing_data.states[0], atol=1e-8)
    assert fitted.x0_stderr.shape == (2,)


# --- the covariance -------------------------------------------------------------


def _scipy_duffing_states(p, x0, u):
    m, c, k, a = p

    def rhs(t, x, uk):
        return [x[1], (uk - c * x[1] - k * x[0] - a * x[0] ** 3) / m]

    xs = [np.asarray(x0, float)]
    for uk in np.asarray(u)[:, 0]:
        sol = scipy.integrate.solve_ivp(
            rhs, (0.0, DT), xs[-1], method="DOP853", rtol=1e-12, atol=1e-14, args=(uk,)
        )
        xs.append(sol.y[:, -1])
    return np.array(xs)


def test_matches_scipy_least_squares_and_its_covariance(key):
    """SciPy's `least_squares` over `solve_ivp` on the same noisy data: the same
    estimate, and the same ``s^2 (J^T J)^-1`` from its finite-difference Jacobian."""
    u = _duffing_inputs(80)
    x0 = np.array([0.5, 0.0])
    clean = jc.simulate_plant(DUFFING, jnp.asarray(x0), u, DT)
    noisy = clean + 0.01 * jax.random.normal(key, clean.shape)
    data = jc.Dataset(noisy, u, DT)
    guess = jc.replace_params(DUFFING, {"k": 2.3, "c": 0.25})
    ours = jc.fit_parameters(guess, data, free=DUFFING_FREE, x0=x0)

    def residual(p):
        return (_scipy_duffing_states(p, x0, u) - np.asarray(noisy)).ravel()

    ref = scipy.optimize.least_squares(
        residual, [1.0, 0.25, 2.3, 0.8], method="lm", xtol=1e-12, ftol=1e-12
    )
    np.testing.assert_allclose(ours.values, ref.x, rtol=1e-6)
    s2 = np.sum(ref.fun**2) / (ref.fun.size - 4)
    cov = s2 * np.linalg.inv(ref.jac.T @ ref.jac)
    np.testing.assert_allclose(ours.covariance, cov, rtol=1e-3)
    assert float(ours.noise_std) == pytest.approx(np.sqrt(s2), rel=1e-6)
    # The residual on the record (the fit takes it from its Jacobian's forward
    # pass, not from a run of its own) is SciPy's at SciPy's estimate.
    np.testing.assert_allclose(np.ravel(ours.residual), ref.fun, rtol=0, atol=1e-7)
    np.testing.assert_allclose(
        ours.rmse, np.sqrt(np.mean(ref.fun.reshape(-1, 2) ** 2, 0)), rtol=1e-5
    )


@pytest.mark.slow
def test_coverage_of_the_nominal_intervals_by_monte_carlo():
    """Over 200 noisy replicates of a CMSD experiment (the paper's input, 1000
    samples, noise 0.01 on every state, the initial state fitted too), the nominal
    95 % intervals contain the true parameters in 95 % +- 3 % of them. (One fixed
    seed; `jaxcmsd reproduce` reports the same study.)"""
    true = jc.CMSDParams.paper()
    # The report's study's step (one Bosh3 step per sample) for data and fits alike:
    # the covariance is under test, not the integrator.
    step = THIRD_ORDER_STEP
    clean = paper_experiment(n_samples=1000, integrator=step)
    keys = jax.random.split(jax.random.key(0), 200)

    def one(k, clean, start):
        noisy = clean.states + 0.01 * jax.random.normal(k, clean.states.shape)
        data = jc.Dataset(noisy, clean.inputs, clean.dt)
        return jc.fit_parameters(
            start,
            data,
            free=CMSD_FREE,
            positive=CMSD_FREE,
            fit_x0=True,
            rtol=1e-7,
            atol=1e-9,
            integrator=step,
        )

    # The experiment and the start are arguments, not constants closed over: XLA
    # would constant-fold through them, which makes the compile many times slower.
    fits = jax.jit(jax.vmap(one, in_axes=(0, None, None)))(keys, clean, true)
    assert np.all(np.asarray(fits.status) == jc.SUCCESS)
    truth = np.array([getattr(true, f) for f in CMSD_FREE])
    se = np.sqrt(np.diagonal(np.asarray(fits.covariance), axis1=1, axis2=2))
    covered = np.abs(np.asarray(fits.values) - truth) <= 1.959964 * se
    coverage = covered.mean(axis=0)
    assert np.all((coverage >= 0.92) & (coverage <= 0.98)), coverage
    # The standard errors are the spread of the estimates (within sampling error
    # of a standard deviation over 200 replicates, ~5 %).
    ratio = np.asarray(fits.values).std(axis=0) / se.mean(axis=0)
    assert np.all((ratio > 0.85) & (ratio < 1.15)), ratio


def test_transforms_change_the_path_not_the_estimate(duffing_data, key):
    noisy = duffing_data.states + 0.01 * jax.random.normal(
        key, duffing_data.states.shape
    )
    data = jc.Dataset(noisy, duffing_data.inputs, DT)
    x0 = duffing_data.states[0]
    plain = _fit_duffing(DUFFING, data, x0=x0)
    positive = _fit_duffing(DUFFING, data, x0=x0, positive=("m", "k"))
    boxed = _fit_duffing(DUFFING, data, x0=x0, bounds={"c": (0.0, 1.0)})
    for fit in (positive, boxed):
        np.testing.assert_allclose(fit.values, plain.values, rtol=1e-7)
        np.testing.assert_allclose(fit.covariance, plain.covariance, rtol=1e-5)
    # A bound the optimum lies outside of holds the estimate inside it (at the
    # bound, where the sigmoid saturates).
    tight = _fit_duffing(
        jc.replace_params(DUFFING, {"k": 1.9}), data, x0=x0, bounds={"k": (1.5, 1.95)}
    )
    assert 1.5 <= float(tight.values[2]) <= 1.95
    assert float(tight.values[2]) == pytest.approx(1.95, abs=1e-3)


# --- multiple shooting -------------------------------------------------------------


@pytest.mark.slow
def test_multiple_shooting_fits_where_single_shooting_escapes(cmsd_data):
    """With mu1 = 2 the softening spring of mass 1 loses its restoring force at
    sqrt(k1 / mu1) = 0.45 m, inside the experiment's 0.7 m: the single-shooting
    run from this guess escapes, and the fit is flagged (finite values, no NaN).
    Shooting from the measured states at 100-sample segments converges."""
    true = jc.CMSDParams.paper()
    guess = jc.replace_params(true, {"mu1": 2.0})
    single = _fit_cmsd(guess, cmsd_data)
    assert jc.status_name(single.status) == "escaped"
    assert _all_finite(single)
    shot = _fit_cmsd(guess, cmsd_data, shooting=jc.MultipleShooting(100))
    assert jc.status_name(shot.status) == "success" and bool(shot.polished)
    assert shot.method == "multiple shooting, then single shooting"
    assert _relative_error(shot.values, true, CMSD_FREE) <= 1e-6
    raw = _fit_cmsd(guess, cmsd_data, shooting=jc.MultipleShooting(100, polish=False))
    assert raw.method == "multiple shooting" and not bool(raw.polished)
    assert _relative_error(raw.values, true, CMSD_FREE) <= 1e-6


def test_shooting_jacobian_equals_dense_forward_mode(duffing_data):
    """The structured JVP of the shooting residual against plain `jacfwd`."""
    system = jc.replace_params(DUFFING, {"k": jnp.asarray(2.2)})
    data = problem._problem(system, duffing_data, None, None, None, None, None, None)
    free, shapes, names, p0, kinds, los, his = parametrisation._free_entries(
        system, DUFFING_FREE, (), None
    )
    transform = parametrisation._Transform(
        p0, kinds, jnp.asarray(los), jnp.asarray(his)
    )
    starts, _, nxt, length = shooting._segments(data.n_times, 40)
    ctx = shooting._ShootingContext(
        jc.systems.Duffing(*[jnp.asarray(v) for v in (1.0, 0.3, 2.2, 0.8)]),
        data, transform, jnp.asarray(starts), jnp.asarray(nxt),
        gb_fit._forward_mode(FIXED),
    )  # fmt: skip
    static = (free, shapes, length)
    z = jnp.array([0.1, -0.2, 0.05, 0.3])
    s = duffing_data.states[starts] + 0.01

    def structured(z, s):
        return shooting._shoot(z, s, ctx, static=static)

    def dense(z, s):
        return shooting._shoot_primal(z, s, ctx, static)

    a = jax.jacfwd(structured, argnums=(0, 1))(z, s)
    b = jax.jacfwd(dense, argnums=(0, 1))(z, s)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_allclose(x, y, rtol=1e-10, atol=1e-12)
    # Reverse mode transposes the structured JVP (the dense form is forward-only:
    # its integrator runs diffrax's ForwardMode): the chain rule by hand.
    g = jax.grad(lambda z: jnp.sum(structured(z, s)[0] ** 2))(z)
    out, jac = dense(z, s)[0], b[0][0]
    np.testing.assert_allclose(g, 2 * jnp.einsum("...,...q->q", out, jac), rtol=1e-10)


# --- identifiability ---------------------------------------------------------------


def _gain_duffing():
    def field(t, x, u, p):
        force = p["g"] * u[0] - p["c"] * x[1] - p["k"] * x[0] - p["alpha"] * x[0] ** 3
        return jnp.stack([x[1], force / p["m"]])

    return jc.ODESystem(
        field, 2, 1, {"m": 1.0, "c": 0.3, "k": 2.0, "alpha": 0.8, "g": 1.5}
    )


def test_identifiability_names_the_force_to_mass_ratio():
    """From rest, with the input the only excitation, scaling the mass, damping,
    stiffnesses and the input's gain together changes nothing: one singular value
    is (numerically) zero, its direction is equal weights on all five, and the
    fit reports their standard errors as infinite."""
    system = _gain_duffing()
    u = _duffing_inputs()
    xs = jc.simulate_plant(system, jnp.zeros(2), u, DT, integrator=FIXED)
    data = jc.Dataset(xs, u, DT)
    free = ("params.m", "params.c", "params.k", "params.alpha", "params.g")
    ident = jc.parameter_identifiability(system, data, free=free, integrator=FIXED)
    sv = np.asarray(ident.singular_values)
    assert sv[-1] / sv[0] < 1e-8 and sv[-2] / sv[0] > 1e-3
    v = np.asarray(ident.directions[-1])
    np.testing.assert_allclose(np.abs(v), np.full(5, 1 / np.sqrt(5)), atol=1e-6)
    assert len(ident.weak()) == 1 and "dparams.g/params.g" in ident.weak()[0]
    fit = jc.fit_parameters(system, data, free=free, integrator=FIXED)
    assert all(np.isinf(v) for v in fit.stderr.values())
    # Fixing the gain (a known actuator) makes the rest identifiable.
    ident4 = jc.parameter_identifiability(system, data, free=free[:4], integrator=FIXED)
    assert float(ident4.singular_values[-1] / ident4.singular_values[0]) > 1e-3
    assert ident4.weak() == []


def test_identifiability_matches_finite_differences(duffing_data):
    """The relative Jacobian's singular values against central differences of
    `simulate_plant` (the derivative through diffrax, checked)."""
    x0 = duffing_data.states[0]
    ident = jc.parameter_identifiability(
        DUFFING, duffing_data, free=DUFFING_FREE, integrator=FIXED
    )
    p = np.array([1.0, 0.3, 2.0, 0.8])
    cols = []
    for i in range(4):
        h = 1e-6 * p[i]
        runs = []
        for sign in (1, -1):
            q = p.copy()
            q[i] += sign * h
            sys = Duffing(*q)
            runs.append(
                np.asarray(
                    jc.simulate_plant(
                        sys, x0, duffing_data.inputs, DT, integrator=FIXED
                    )
                )
            )
        cols.append(p[i] * (runs[0] - runs[1]).ravel() / (2 * h))
    jac = np.stack(cols, axis=1) / np.sqrt(duffing_data.states.size)
    np.testing.assert_allclose(
        ident.singular_values, np.linalg.svd(jac, compute_uv=False), rtol=1e-6
    )


# --- batches and failures ----------------------------------------------------------


def test_vmapped_fits_flag_the_failing_member(duffing_data):
    """Three guesses in one `vmap`: a strongly softening start escapes (flagged,
    finite); the others converge."""
    alphas = jnp.array([0.6, -40.0, 1.0])

    def one(alpha):
        guess = jc.replace_params(DUFFING, {"alpha": alpha})
        return _fit_duffing(guess, duffing_data)

    fits = jax.vmap(one)(alphas)
    names = [jc.status_name(s) for s in np.asarray(fits.status)]
    assert names[0] == names[2] == "success" and names[1] != "success"
    assert _all_finite(fits)
    for i in (0, 2):
        assert _relative_error(fits.values[i], DUFFING, DUFFING_FREE) <= 1e-6
    assert fits.stderr["k"].shape == (3,)


def test_running_out_of_steps_is_not_converged(duffing_data):
    guess = jc.replace_params(DUFFING, {"k": 3.0, "c": 0.1})
    fit = _fit_duffing(guess, duffing_data, max_steps=2)
    assert jc.status_name(fit.status) == "not_converged"
    assert int(fit.num_steps) == 2 and fit.history.shape == (3,)


def test_optax_optimizer(duffing_data):
    guess = jc.replace_params(DUFFING, {"k": 2.2, "c": 0.33})
    fit = _fit_duffing(guess, duffing_data, optimizer=optax.lbfgs(), max_steps=60)
    assert jc.status_name(fit.status) == "success"
    assert fit.history[-1] < 1e-8 * fit.history[0]
    assert _relative_error(fit.values, DUFFING, DUFFING_FREE) <= 1e-4


def test_an_optimistix_gauss_newton_solver_is_an_optimizer(duffing_data):
    import optimistix as optx

    guess = jc.replace_params(DUFFING, {"k": 2.2, "c": 0.33})
    solver = optx.LevenbergMarquardt(rtol=1e-10, atol=1e-12)
    fit = _fit_duffing(guess, duffing_data, optimizer=solver)
    assert jc.status_name(fit.status) == "success"
    assert _relative_error(fit.values, DUFFING, DUFFING_FREE) <= 1e-6
    with pytest.raises(ValueError, match="an optimistix solver has its own"):
        _fit_duffing(guess, duffing_data, optimizer=solver, rtol=1e-6)
    with pytest.raises(ValueError, match="the Gauss-Newton family"):
        _fit_duffing(guess, duffing_data, optimizer=optx.BFGS(rtol=1e-6, atol=1e-8))


def test_the_string_and_int_options_are_deprecated_and_fit_the_same(duffing_data):
    """One release of grace for the old forms: each warns and gives exactly the fit
    of the strategy object it stands for."""
    guess = jc.replace_params(DUFFING, {"k": 2.2, "c": 0.33})
    data = jc.Dataset(duffing_data.states[:121], duffing_data.inputs[:120], DT)
    kw = dict(max_steps=8)
    new = _fit_duffing(guess, data, shooting=jc.MultipleShooting(40, 50.0, False), **kw)
    with pytest.warns(DeprecationWarning, match="MultipleShooting"):
        old = _fit_duffing(
            guess, data, shooting=40, continuity=50.0, polish=False, **kw
        )
    assert old.method == new.method == "multiple shooting"
    np.testing.assert_array_equal(old.values, new.values)
    np.testing.assert_array_equal(old.covariance, new.covariance)
    plain = _fit_duffing(guess, data, **kw)
    with pytest.warns(DeprecationWarning, match="levenberg_marquardt"):
        named = _fit_duffing(guess, data, optimizer="levenberg_marquardt", **kw)
    np.testing.assert_array_equal(named.values, plain.values)
    with pytest.warns(DeprecationWarning):  # continuity without shooting: no effect
        alone = _fit_duffing(guess, data, continuity=10.0, **kw)
    np.testing.assert_array_equal(alone.values, plain.values)


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: jc.MultipleShooting(0), "segment_length must be >= 1, got 0"),
        (lambda: jc.MultipleShooting(2.5), "segment_length must be an int"),
        (lambda: jc.MultipleShooting(10, continuity=-1.0), "continuity must be"),
        (lambda: jc.MultipleShooting(10, continuity=np.nan), "continuity must be"),
        (lambda: jc.MultipleShooting(10, polish="yes"), "polish must be a bool"),
    ],
)
def test_bad_shooting_options_are_clear_errors(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_numpy_scalars_are_read_as_python_values():
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no "JAX array set as static" warning
        shooting = jc.MultipleShooting(np.int64(10), polish=np.True_)
    assert type(shooting.segment_length) is int and shooting.polish is True
    assert hash(shooting) == hash(jc.MultipleShooting(10))
    # The deprecated form read `polish` by truth, as it did.
    with pytest.warns(DeprecationWarning):
        old = gb_fit._shooting(40, None, 0)
    assert old == jc.MultipleShooting(40, 100.0, False)


def test_options_beside_a_shooting_object_are_refused(duffing_data):
    with pytest.raises(ValueError, match="continuity belong to MultipleShooting"):
        jc.fit_parameters(
            DUFFING, duffing_data, free=("k",), shooting=jc.MultipleShooting(10),
            continuity=5.0,
        )  # fmt: skip
    with pytest.raises(ValueError, match="shooting must be None"):
        jc.fit_parameters(DUFFING, duffing_data, free=("k",), shooting="multiple")


def test_float32_keeps_the_dtype(duffing_data):
    data = jc.Dataset(
        duffing_data.states.astype(jnp.float32),
        duffing_data.inputs.astype(jnp.float32),
        DT,
    )
    guess = jc.replace_params(DUFFING, {"k": 2.2})
    fit = _fit_duffing(guess, data)
    assert fit.values.dtype == jnp.float32 and fit.covariance.dtype == jnp.float32
    assert jc.status_name(fit.status) in ("success", "not_converged")
    assert _relative_error(fit.values, DUFFING, DUFFING_FREE) <= 1e-3


@settings(max_examples=5)
@given(factors=hst.lists(hst.floats(0.7, 1.3), min_size=4, max_size=4))
def test_any_start_within_thirty_percent_converges_or_is_flagged(factors):
    data = _DUFFING_DATA
    guess = jc.replace_params(
        DUFFING,
        {n: f * float(getattr(DUFFING, n)) for n, f in zip(DUFFING_FREE, factors)},
    )
    fit = _fit_duffing(guess, data, positive=("m", "k"))
    assert _all_finite(fit)
    if jc.status_name(fit.status) == "success":
        assert _relative_error(fit.values, DUFFING, DUFFING_FREE) <= 1e-6


# --- errors ------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(free=("q",)), "has no parameter 'q'"),
        (dict(free=()), "non-empty sequence"),
        (dict(free=("k", "k")), "names a parameter twice"),
        (dict(free=("k",), positive=("m",)), "'m' has a positivity or bounds"),
        (dict(free=("c",), positive=("c",), bounds={"c": (0, 1)}), "either positive"),
        (dict(free=("k",), bounds={"k": (3.0, 4.0)}), "not inside its bounds"),
        (dict(free=("k",), weights=[1.0]), r"weights must have shape \(2,\)"),
        (dict(free=("k",), measure=(0, 5)), "distinct state indices"),
        (dict(free=("k",), measure=(0,)), "x0 is required"),
        (dict(free=("k",), max_steps=-1), "max_steps must be >= 0"),
        (dict(free=("k",), shooting=0), "shooting must be >= 1"),
        (dict(free=("k",), optimizer="adam"), "optimizer must be"),
        (dict(free=("k",), x0=[0.0]), r"x0 must have shape \(2,\)"),
    ],
)
def test_bad_arguments_are_clear_errors(duffing_data, kwargs, match):
    with pytest.raises(ValueError, match=match):
        jc.fit_parameters(DUFFING, duffing_data, **kwargs)


def test_bad_data_are_clear_errors(duffing_data):
    with pytest.raises(ValueError, match="data must be a jaxcmsd.Dataset"):
        jc.fit_parameters(DUFFING, {"states": 1}, free=("k",))
    io = jc.IODataset(duffing_data.states[:-1, :1], duffing_data.inputs, DT)
    with pytest.raises(ValueError, match="give measure="):
        jc.fit_parameters(DUFFING, io, free=("k",))
    with pytest.raises(ValueError, match=r"measure\(system, x\) must return shape"):
        jc.fit_parameters(DUFFING, io, free=("k",), measure=lambda s, x: x, x0=[0, 0])
    with pytest.raises(ValueError, match="without data, fit_parameters needs"):
        jc.fit_parameters(DUFFING, None, free=("k",), ts=jnp.arange(3.0))
    bad = jc.Dataset(duffing_data.states.at[3, 0].set(jnp.nan), duffing_data.inputs, DT)
    with pytest.raises(ValueError, match="the measured data must be finite"):
        jc.fit_parameters(DUFFING, bad, free=("k",))
    # Under jit the same check is a run-time error on the returned values.
    with pytest.raises(Exception, match="the measured data must be finite"):
        jax.jit(lambda d: jc.fit_parameters(DUFFING, d, free=("k",)).values)(bad)
