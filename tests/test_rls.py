"""RLS (eq. (7)) against batch least squares; robustness; bad input; metrics."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcmsd as jc

RUNTIME_ERRORS = (eqx.EquinoxRuntimeError, jax.errors.JaxRuntimeError)


def _data(key, n=400, p=6, q=3, noise=0.05):
    k1, k2, k3 = jax.random.split(key, 3)
    x = jax.random.normal(k1, (n, p)) * jnp.linspace(0.2, 3.0, p)
    theta = jax.random.normal(k2, (p, q))
    return x, x @ theta + noise * jax.random.normal(k3, (n, q)), theta


def batch_solution(x, y, lam, p0, theta0):
    """argmin sum lam^(N-k) |y_k - theta^T x_k|^2 + (theta-theta0)^T P0^-1 (...)."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    n, p = x.shape
    r0 = np.linalg.inv(p0) if np.ndim(p0) == 2 else np.eye(p) / p0
    w = lam ** (n - 1 - np.arange(n))
    lhs = r0 * (lam**n if lam == 1.0 else 1.0) + (x.T * w) @ x
    rhs = (r0 * (lam**n if lam == 1.0 else 1.0)) @ theta0 + (x.T * w) @ y
    return np.linalg.solve(lhs, rhs)


@pytest.mark.parametrize("lam", [1.0, 0.97])
@pytest.mark.parametrize("p0_kind", ["scalar", "matrix"])
def test_rls_equals_regularised_weighted_least_squares(key, lam, p0_kind):
    x, y, _ = _data(key)
    p = x.shape[1]
    p0 = 5.0 if p0_kind == "scalar" else np.diag(np.linspace(1.0, 10.0, p)) + 0.1
    theta0 = 0.3 * np.ones((p, 3))
    res = jc.rls(x, y, forgetting=lam, p0=p0, theta0=theta0, checkpoints=(100, 250))
    want = batch_solution(x, y, lam, p0, theta0)
    np.testing.assert_allclose(res.theta, want, rtol=1e-9, atol=1e-11)
    for k in (100, 250):
        np.testing.assert_allclose(
            res.at(k),
            batch_solution(x[:k], y[:k], lam, p0, theta0),
            rtol=1e-9,
            atol=1e-11,
        )
    # The covariance is the inverse of the regularised information matrix.
    w = lam ** (400 - 1 - np.arange(400))
    r0 = np.linalg.inv(p0) if p0_kind == "matrix" else np.eye(p) / p0
    np.testing.assert_allclose(
        res.P, np.linalg.inv(r0 + (np.asarray(x).T * w) @ np.asarray(x)), rtol=1e-8
    )
    assert bool(res.ok)


def test_block_size_changes_nothing_and_block_one_is_eq7(key):
    x, y, _ = _data(key, n=203)
    # NumPy integers too (e.g. from a np.array of sizes): block_size is static.
    sizes = np.array([1, 7, 256])
    results = [jc.rls(x, y, forgetting=0.99, block_size=b).theta for b in sizes]
    for r in results[1:]:
        np.testing.assert_allclose(r, results[0], rtol=1e-10, atol=1e-12)
    # Eq. (7) written out sample by sample, in NumPy, covariance form.
    P, th = 1e6 * np.eye(6), np.zeros((6, 3))
    xs, ys = np.asarray(x), np.asarray(y)
    for k in range(len(xs)):
        psi = xs[k]
        g = P @ psi
        kk = g / (1.0 + psi @ g)
        th = th + np.outer(kk, ys[k] - psi @ th)
        P = P - np.outer(kk, g)
    np.testing.assert_allclose(
        jc.rls(x, y, block_size=1).theta, th, rtol=1e-7, atol=1e-9
    )


def test_rls_recovers_parameters_and_shares_one_covariance(key):
    x, y, theta = _data(key, n=3000, noise=1e-3)
    res = jc.rls(x, y)
    np.testing.assert_allclose(res.theta, theta, atol=1e-3)
    assert res.P.shape == (6, 6)


def test_jit_and_vmap_over_datasets_equal_a_loop(key):
    keys = jax.random.split(key, 4)
    xs, ys, _ = jax.vmap(lambda k: _data(k, n=120))(keys)
    batched = jax.jit(jax.vmap(lambda a, b: jc.rls(a, b, forgetting=0.98).theta))(
        xs, ys
    )
    for i in range(4):
        np.testing.assert_allclose(
            batched[i], jc.rls(xs[i], ys[i], forgetting=0.98).theta, rtol=1e-10
        )


def test_grad_through_rls_matches_finite_differences(key):
    x, y, _ = _data(key, n=80)

    def loss(y):
        return jnp.sum(jc.rls(x, y, p0=10.0).theta ** 2)

    g = jax.grad(loss)(y)
    e = jnp.zeros_like(y).at[11, 2].set(1.0)
    fd = (loss(y + 1e-6 * e) - loss(y - 1e-6 * e)) / 2e-6
    np.testing.assert_allclose(g[11, 2], fd, rtol=1e-6)


def test_float32_million_samples_tracks_float64_and_stays_positive_definite(key):
    n, p, q = 1_000_000, 8, 2
    k1, k2, k3 = jax.random.split(key, 3)
    x = jax.random.normal(k1, (n, p)) * jnp.linspace(0.3, 2.0, p)
    theta = jax.random.normal(k2, (p, q))
    y = x @ theta + 1e-2 * jax.random.normal(k3, (n, q))
    r64 = jc.rls(x, y)
    r32 = jc.rls(x.astype(jnp.float32), y.astype(jnp.float32))
    assert r32.theta.dtype == jnp.float32 and bool(r32.ok)
    np.testing.assert_allclose(r32.theta, r64.theta, atol=2e-5)
    eig = np.linalg.eigvalsh(np.asarray(r32.P, np.float64))
    assert eig.min() > 0
    np.testing.assert_allclose(
        np.asarray(r32.P, np.float64), r64.P, rtol=1e-3, atol=1e-10
    )


def test_no_covariance_windup_with_forgetting_and_partial_excitation(key):
    n = 100_000
    x = jnp.zeros((n, 5)).at[:, :2].set(jax.random.normal(key, (n, 2)))
    y = x @ jnp.ones((5, 1))
    res = jc.rls(x, y, forgetting=0.95, p0=10.0, theta0=jnp.full((5, 1), 0.5))
    assert bool(res.ok) and np.all(np.isfinite(res.P))
    # P never exceeds P0; unexcited directions keep the prior, excited ones learn.
    assert np.linalg.eigvalsh(res.P).max() <= 10.0 * (1 + 1e-9)
    np.testing.assert_allclose(res.theta[2:, 0], 0.5, rtol=1e-12)
    np.testing.assert_allclose(res.theta[:2, 0], 1.0, atol=0.01)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(targets=jnp.zeros((99, 2))), "same length N; got 100 and 99"),
        (dict(forgetting=0.0), r"forgetting must be a scalar in \(0, 1\]"),
        (dict(forgetting=1.5), r"forgetting must be a scalar in \(0, 1\]"),
        (dict(p0=-1.0), "p0 must be positive"),
        (dict(p0=np.float64(-1.0)), "p0 must be positive"),
        (dict(p0=jnp.asarray(0.0)), "p0 must be positive"),
        (dict(block_size=np.int64(0)), "block_size must be >= 1"),
        (dict(p0=jnp.eye(3)), r"p0 must be a scalar or of shape \(4, 4\)"),
        (dict(theta0=jnp.zeros((4, 3))), r"theta0 must have shape \(4, 2\)"),
        (dict(checkpoints=(50, 20)), "checkpoints must be increasing"),
        (dict(checkpoints=(101,)), "checkpoints must be increasing"),
        (dict(regressors=jnp.zeros(100)), r"regressors must be \(N, p\)"),
    ],
)
def test_bad_arguments_raise_value_errors(kwargs, match):
    args = dict(regressors=jnp.ones((100, 4)), targets=jnp.ones((100, 2))) | kwargs
    regressors, targets = args.pop("regressors"), args.pop("targets")
    with pytest.raises(ValueError, match=match):
        jc.rls(regressors, targets, **args)


def test_nonfinite_data_names_the_sample():
    x = jnp.ones((100, 4)).at[37, 2].set(jnp.nan)
    with pytest.raises(ValueError, match="regressors is not finite at sample 37"):
        jc.rls(x, jnp.ones((100, 2)))
    y = jnp.ones((100, 2)).at[5, 0].set(jnp.inf)
    with pytest.raises(RUNTIME_ERRORS, match="targets is not finite at sample 5"):
        jax.block_until_ready(jax.jit(jc.rls)(jnp.ones((100, 4)), y).theta)


def test_p0_matrix_not_positive_definite_is_an_error():
    bad = -np.eye(4)
    with pytest.raises(RUNTIME_ERRORS, match="p0 must be symmetric positive definite"):
        jax.block_until_ready(
            jc.rls(jnp.ones((10, 4)), jnp.ones((10, 1)), p0=bad).theta
        )


def test_mse_and_vaf_follow_eq9_eq10(key):
    y = np.asarray(jax.random.normal(key, (500, 3)))
    y_hat = y + 0.1 * np.asarray(jax.random.normal(jax.random.key(2), (500, 3)))
    np.testing.assert_allclose(jc.mse(y, y_hat), np.mean((y - y_hat) ** 2, axis=0))
    want = (1 - np.var(y - y_hat, axis=0) / np.var(y, axis=0)) * 100
    np.testing.assert_allclose(jc.vaf(y, y_hat), want, rtol=1e-12)
    # VAF is not R^2: a constant offset leaves it at 100 % while the MSE sees it.
    np.testing.assert_allclose(jc.vaf(y, y + 3.0), 100.0)
    np.testing.assert_allclose(jc.mse(y, y + 3.0), 9.0)
    # Worse than useless predictions are clipped at 0.
    np.testing.assert_allclose(jc.vaf(y, -5 * y), 0.0)
    with pytest.raises(ValueError, match="same shape"):
        jc.vaf(y, y[:, :2])


def test_nonfinite_member_of_a_vmapped_batch_is_flagged_or_named(key):
    x, y, _ = _data(key, n=120, p=4, q=2)
    xs = jnp.stack([x, x.at[80, 1].set(jnp.nan), x])
    ys = jnp.stack([y, y, y])
    flagged = jax.jit(jax.vmap(lambda a, b: jc.rls(a, b, throw=False)))(xs, ys)
    np.testing.assert_array_equal(flagged.ok, [True, False, True])
    np.testing.assert_allclose(flagged.theta[0], flagged.theta[2])
    assert np.all(np.isfinite(np.asarray(flagged.theta[0])))
    # Eager, throw=False: flagged, not raised.
    assert not bool(jc.rls(xs[1], ys[1], throw=False).ok)
    with pytest.raises(RUNTIME_ERRORS, match="regressors is not finite at sample 80"):
        jax.block_until_ready(jax.jit(jax.vmap(jc.rls))(xs, ys).theta)
