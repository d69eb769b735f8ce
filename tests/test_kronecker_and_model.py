"""Kronecker algebra (eq. (4), (13)), unique monomials, structures and the polynomial
model (eq. (1)-(3)) against explicit NumPy constructions."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcmsd as jc


def np_kron_power(x, i):
    out = np.ones(1)
    for _ in range(i):
        out = np.kron(out, x)
    return out


@pytest.mark.parametrize("i", [0, 1, 2, 3])
def test_kron_power_matches_numpy_and_batches(key, i):
    x = np.asarray(jax.random.normal(key, (5, 4)))
    got = jc.kron_power(x, i)
    assert got.shape == (5, 4**i)
    for b in range(5):
        np.testing.assert_allclose(got[b], np_kron_power(x[b], i), rtol=1e-14)
    # Eq. (4) both ways: X^[i] = X^[i-1] (x) X = X (x) X^[i-1].
    if i:
        np.testing.assert_allclose(got[0], np.kron(x[0], np_kron_power(x[0], i - 1)))


def test_kron_column_order_matches_errata_note_3():
    x = jnp.array([2.0, 3.0, 5.0, 7.0])  # x1, Omega1, x2, Omega2
    x2 = jc.kron_power(x, 2)
    # Column (a-1) n + b (1-based) multiplies x_a x_b: col 3 is x1 x2, col 9 is x2 x1.
    assert x2[2] == 2.0 * 5.0 and x2[8] == 5.0 * 2.0


@pytest.mark.parametrize("i, j", [(0, 1), (1, 1), (1, 2), (2, 1)])
def test_eq13_identity(key, i, j):
    k1, k2, k3 = jax.random.split(key, 3)
    n, m = 4, 2
    x = jax.random.normal(k1, (n,))
    kj = jax.random.normal(k2, (m, n**j))
    lhs = jc.input_kron(kj @ jc.kron_power(x, j), x, i)  # (I_m (x) X^[i]) K_j X^[j]
    # ... written with an explicit (I_m (x) X^[i]) matrix as well:
    explicit = np.kron(
        np.eye(m), np.asarray(jc.kron_power(x, i))[:, None]
    ) @ np.asarray(kj @ jc.kron_power(x, j))
    rhs = jc.kron_gain_lift(kj, n, i) @ jc.kron_power(x, i + j)
    np.testing.assert_allclose(lhs, explicit, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(lhs, rhs, rtol=1e-12, atol=1e-12)
    del k3


@pytest.mark.parametrize("i", [1, 2, 3])
def test_unique_monomial_maps(key, i):
    n = 4
    x = jax.random.normal(key, (n,))
    full, uniq = jc.kron_power(x, i), jc.unique_monomials(x, i)
    assert uniq.shape == (math.comb(n + i - 1, i),) == (jc.n_monomials(n, i),)
    e, s = jc.unique_to_kron(n, i), jc.kron_to_unique(n, i)
    np.testing.assert_allclose(e @ uniq, full, rtol=1e-14)
    np.testing.assert_allclose(s @ full, uniq, rtol=1e-14)
    want = [np.prod([float(x[k]) for k in mono]) for mono in jc.monomials(n, i)]
    np.testing.assert_allclose(uniq, want, rtol=1e-13)
    # A coefficient matrix moves between the bases without changing what it computes.
    a = jax.random.normal(jax.random.key(3), (n, n**i))
    np.testing.assert_allclose((a @ e) @ uniq, a @ full, rtol=1e-12)
    au = jax.random.normal(jax.random.key(4), (n, jc.n_monomials(n, i)))
    np.testing.assert_allclose((au @ s) @ full, au @ uniq, rtol=1e-12)


def test_kron_power_rejects_bad_powers():
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="integer power"):
            jc.kron_power(jnp.ones(3), bad)


def _random_model(key, n=4, m=2, p=3, q=1, scale=0.1):
    keys = jax.random.split(key, p + q + 1)
    a = [scale * jax.random.normal(keys[i], (n, n ** (i + 1))) for i in range(p)]
    b = [scale * jax.random.normal(keys[p + i], (n, m * n**i)) for i in range(q + 1)]
    return jc.PolynomialModel(a, b)


def _np_step(model, x, u):
    out = sum(np.asarray(a) @ np_kron_power(x, i + 1) for i, a in enumerate(model.A))
    for i, b in enumerate(model.B):
        g = np.asarray(b) @ np.kron(np.eye(len(u)), np_kron_power(x, i)[:, None])
        out = out + g @ u
    return out


def test_model_step_simulate_predict_against_numpy(key):
    model = _random_model(key)
    x0 = np.array([0.3, -0.2, 0.1, 0.05])
    u = 0.1 * np.asarray(jax.random.normal(jax.random.key(9), (20, 2)))
    np.testing.assert_allclose(
        model.step(x0, u[0]), _np_step(model, x0, u[0]), rtol=1e-12
    )
    xs = [x0]
    for k in range(20):
        xs.append(_np_step(model, xs[-1], u[k]))
    xs = np.array(xs)
    np.testing.assert_allclose(model.simulate(x0, u), xs, rtol=1e-10, atol=1e-13)
    pred = model.predict(xs, u)
    np.testing.assert_allclose(pred, xs[1:], rtol=1e-10, atol=1e-13)


def test_model_vmap_and_grad(key):
    model = _random_model(key)
    x0s = 0.2 * jax.random.normal(jax.random.key(1), (6, 4))
    u = jnp.zeros((15, 2)) + 0.05
    batched = jax.vmap(lambda x0: model.simulate(x0, u))(x0s)
    for i in range(6):
        np.testing.assert_allclose(batched[i], model.simulate(x0s[i], u), rtol=1e-13)

    def loss(m):
        return jnp.sum(m.simulate(x0s[0], u) ** 2)

    g = jax.grad(loss)(model)
    e = jnp.zeros_like(model.A[1]).at[2, 5].set(1.0)
    eps = 1e-6
    plus = jc.PolynomialModel((model.A[0], model.A[1] + eps * e, model.A[2]), model.B)
    minus = jc.PolynomialModel((model.A[0], model.A[1] - eps * e, model.A[2]), model.B)
    fd = (loss(plus) - loss(minus)) / (2 * eps)
    np.testing.assert_allclose(g.A[1][2, 5], fd, rtol=1e-6)


def test_model_divergence_is_a_status(key):
    model = jc.PolynomialModel([2.0 * jnp.eye(4)], [jnp.zeros((4, 2))])
    states, status = model.simulate(
        jnp.ones(4), jnp.zeros((100, 2)), return_status=True
    )
    assert int(status) == jc.ESCAPED and np.all(np.isfinite(states))
    with pytest.raises(Exception, match="diverged"):
        jax.block_until_ready(model.simulate(jnp.ones(4), jnp.zeros((100, 2))))


def test_model_shape_errors():
    with pytest.raises(ValueError, match=r"A_2 must have shape \(4, 16\)"):
        jc.PolynomialModel([jnp.zeros((4, 4)), jnp.zeros((4, 4))], [jnp.zeros((4, 2))])
    with pytest.raises(ValueError, match=r"B_1 must have shape \(4, 8\)"):
        jc.PolynomialModel([jnp.zeros((4, 4))], [jnp.zeros((4, 2)), jnp.zeros((4, 4))])
    model = jc.PolynomialModel([jnp.zeros((4, 4))], [jnp.zeros((4, 2))])
    with pytest.raises(ValueError, match="step needs x of shape"):
        model.step(jnp.zeros(3), jnp.zeros(2))


def test_paper_structure_is_eq22():
    s = jc.Structure.paper()
    assert s.n_params == 19
    names = s.column_names()
    assert names[4:9] == ["x1·x1", "x1·Ω1", "x1·x2", "x1·Ω2", "x2·x1"]
    assert names[9:11] == ["u1", "u2"] and names[11] == "u1·x1" and names[18] == "u2·Ω2"
    assert jc.Structure.unique(4, 2, 3, 1).n_params == 44
    assert jc.Structure.full(4, 2, 2, 1).n_params == 4 + 16 + 2 + 8


@pytest.mark.parametrize(
    "structure",
    [jc.Structure.paper(), jc.Structure.unique(4, 2, 3, 1)],
    ids=["paper", "deg3"],
)
def test_structure_regressor_theta_and_model_agree(key, structure):
    theta = jax.random.normal(key, (structure.n_params, 4))
    model = structure.to_model(theta)
    np.testing.assert_array_equal(structure.from_model(model), theta)
    x = jnp.array([0.3, -0.1, 0.2, 0.4])
    u = jnp.array([0.5, -0.7])
    np.testing.assert_allclose(
        model.step(x, u), theta.T @ structure.regressor(x, u), rtol=1e-12
    )


def test_structure_errors():
    with pytest.raises(ValueError, match="distinct and in"):
        jc.Structure(4, 2, [(0, 4)], [range(2)])
    with pytest.raises(ValueError, match="theta must have shape"):
        jc.Structure.paper().to_model(jnp.zeros((18, 4)))
