"""The plain-JAX solves of `jaxcmsd._linalg` against NumPy/LAPACK, and the guarantee
that vmapped library programs contain no LAPACK custom call (which can deadlock on
CPU under jaxlib 0.10; see the module's docstring)."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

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


@pytest.mark.parametrize("scale", [1e-6, 1e-2, 1.0, 10.0, 100.0])
def test_expm_matches_scipy(scale):
    rng = np.random.default_rng(int(scale * 1e6) % 1000)
    a = rng.normal(size=(3, 6, 6)) * scale / 6
    ours = np.asarray(_linalg.expm(jnp.asarray(a)))
    for i in range(3):
        ref = scipy.linalg.expm(a[i])
        # Relative to the result's size; the error of scaling and squaring grows
        # with the norm (SciPy's Padé and JAX's differ from each other as much).
        err = np.max(np.abs(ours[i] - ref)) / np.max(np.abs(ref))
        assert err <= 1e-15 * max(1.0, 20 * scale), (scale, err)
    np.testing.assert_array_equal(jax.vmap(_linalg.expm)(jnp.asarray(a)), ours)


def test_expm_float32_gradient_and_bad_input():
    a = np.random.default_rng(3).normal(size=(6, 6))
    a32 = jnp.asarray(a, jnp.float32)
    e32 = _linalg.expm(a32)
    assert e32.dtype == jnp.float32
    np.testing.assert_allclose(e32, scipy.linalg.expm(a), rtol=2e-5, atol=2e-5)
    # The gradient is that of the computed approximant: it matches JAX's own
    # (Padé, LAPACK-backed) expm, an independent implementation.
    w = jnp.asarray(np.random.default_rng(4).normal(size=(6, 6)))

    def loss(f):
        return lambda m: jnp.sum(w * f(m))

    np.testing.assert_allclose(
        jax.grad(loss(_linalg.expm))(jnp.asarray(a)),
        jax.grad(loss(jax.scipy.linalg.expm))(jnp.asarray(a)),
        rtol=1e-11,
        atol=1e-11,
    )
    assert np.all(np.isnan(_linalg.expm(jnp.full((2, 2), jnp.nan))))
    assert np.all(np.isnan(_linalg.expm(jnp.eye(2) * 1e300)))
    with pytest.raises(ValueError, match="square"):
        _linalg.expm(jnp.ones((2, 3)))


def test_vmapped_zoh_discretisation_over_plants_has_no_lapack_call():
    scales = jnp.linspace(0.8, 1.2, 5)

    def discretise(s):
        p = jc.CMSDParams(m1=s, k1=0.5 * s)
        return jc.zoh_discretise(*jc.linearised_plant(p, jnp.float64), 0.01)

    calls = _custom_calls(jax.vmap(discretise), scales)
    assert not any("lapack" in c for c in calls), calls
    ads, bds = jax.vmap(discretise)(scales)
    for i, s in enumerate(np.asarray(scales)):
        a, b = jc.linearised_plant(jc.CMSDParams(m1=s, k1=0.5 * s), jnp.float64)
        blk = np.zeros((6, 6))
        blk[:4, :4], blk[:4, 4:] = a, b
        e = scipy.linalg.expm(blk * 0.01)
        np.testing.assert_allclose(ads[i], e[:4, :4], rtol=0, atol=1e-14)
        np.testing.assert_allclose(bds[i], e[:4, 4:], rtol=0, atol=1e-14)


@pytest.mark.parametrize("n", [1, 4, 8, 9])
def test_written_out_products_match_numpy(n):
    """`matvec`, `inner`, `quadratic_form` and `max_abs` (sums written out up to 8
    terms, `jnp` reductions beyond) against NumPy, batched, vmapped and
    differentiated (the gradient of ``v^T W v`` is ``(W + W^T) v``)."""
    rng = np.random.default_rng(n)
    a, w = rng.normal(size=(3, 2, n)), rng.normal(size=(3, n, n))
    v, z = rng.normal(size=(3, n)), rng.normal(size=(3, n))
    np.testing.assert_allclose(_linalg.matvec(a, v), np.einsum("bij,bj->bi", a, v),
                               rtol=1e-13, atol=1e-14)  # fmt: skip
    np.testing.assert_allclose(jax.vmap(_linalg.inner)(v, z), np.sum(v * z, -1),
                               rtol=1e-13, atol=1e-14)  # fmt: skip
    quad = jax.jit(jax.vmap(_linalg.quadratic_form))
    np.testing.assert_allclose(quad(v, w), np.einsum("bi,bij,bj->b", v, w, v),
                               rtol=1e-12, atol=1e-13)  # fmt: skip
    grad = jax.vmap(jax.grad(_linalg.quadratic_form))(v, w)
    sym2 = w + np.swapaxes(w, 1, 2)
    np.testing.assert_allclose(grad, np.einsum("bij,bj->bi", sym2, v),
                               rtol=1e-12, atol=1e-13)  # fmt: skip
    np.testing.assert_array_equal(jax.vmap(_linalg.max_abs)(v), np.max(np.abs(v), -1))
    # NaN propagates (an escape check then sees no escape; the finite check fails
    # the run), as with jnp.max; float32 stays float32.
    bad = v[0].copy()
    bad[-1] = np.nan
    assert np.isnan(_linalg.max_abs(bad))
    v32, w32 = v[0].astype(np.float32), w[0].astype(np.float32)
    assert _linalg.quadratic_form(v32, w32).dtype == jnp.float32
