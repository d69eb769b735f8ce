"""The plain-JAX solves of `jaxcmsd._linalg` against NumPy/LAPACK, and the guarantee
that vmapped library programs contain no LAPACK custom call (which can deadlock on
CPU under jaxlib 0.10; see the module's docstring)."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcmsd as jc
from jaxcmsd import _linalg


def _spd(rng, batch, n):
    m = rng.normal(size=batch + (n, n))
    return m @ np.swapaxes(m, -1, -2) + n * np.eye(n)


@pytest.mark.parametrize("n", [1, 5, 19])
def test_cholesky_and_solves_match_numpy(n):
    rng = np.random.default_rng(n)
    a = _spd(rng, (3,), n)
    b = rng.normal(size=(3, n, 2))
    low = _linalg.cholesky(jnp.asarray(a))
    np.testing.assert_allclose(low, np.linalg.cholesky(a), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(
        _linalg.cho_solve(low, b), np.linalg.solve(a, b), rtol=1e-10, atol=1e-12
    )
    np.testing.assert_allclose(
        _linalg.spd_inverse(low), np.linalg.inv(a), rtol=1e-10, atol=1e-12
    )
    # vmap gives the same as the batched call.
    np.testing.assert_allclose(jax.vmap(_linalg.cholesky)(jnp.asarray(a)), low)


def test_float32_keeps_dtype_and_indefinite_gives_nan():
    a = jnp.asarray(_spd(np.random.default_rng(0), (), 4), jnp.float32)
    low = _linalg.cholesky(a)
    assert low.dtype == jnp.float32
    np.testing.assert_allclose(low @ low.T, a, rtol=1e-5)
    bad = _linalg.cholesky(jnp.array([[1.0, 2.0], [2.0, 1.0]]))
    assert np.isnan(np.asarray(bad)[1, 1])


def test_gradient_matches_lapack_backed_jax():
    a = jnp.asarray(_spd(np.random.default_rng(1), (), 4))
    b = jnp.arange(8.0).reshape(4, 2)

    def ours(a):
        return jnp.sum(jnp.sin(_linalg.cho_solve(_linalg.cholesky(a), b)))

    def ref(a):
        return jnp.sum(jnp.sin(jnp.linalg.solve(a, b)))

    # Symmetric perturbations only: cholesky reads the lower triangle.
    sym = lambda g: 0.5 * (g + g.T)  # noqa: E731
    np.testing.assert_allclose(
        sym(jax.grad(ours)(a)), sym(jax.grad(ref)(a)), rtol=1e-8, atol=1e-12
    )


def _custom_calls(fn, *args):
    text = jax.jit(fn).lower(*args).compile().as_text()
    return set(re.findall(r'custom_call_target="([^"]+)"', text))


def test_vmapped_rls_and_identify_contain_no_lapack_call():
    def fit(x, y):
        return jc.rls(x, y, checkpoints=(50,), throw=False).theta

    calls = _custom_calls(jax.vmap(fit), jnp.ones((3, 100, 6)), jnp.ones((3, 100, 2)))
    assert not any("lapack" in c for c in calls), calls
    # Guard the guard: the same check does see LAPACK where it is used.
    calls = _custom_calls(jax.vmap(jnp.linalg.cholesky), jnp.ones((3, 4, 4)))
    assert any("lapack" in c for c in calls), calls
