"""Control-toolbox basics against python-control and SciPy: `dlqe`, `care`, `lqr`,
`ctrb`, `obsv`, the rank tests, and `dlqr` with a scalar `R`; gradients against
finite differences, `jit`, `vmap`, float32."""

import control
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

import jaxcmsd as jc
from jaxcmsd import paper


def _same_eigenvalues(a, b, rtol=1e-8):
    """Equal as multisets (conjugate pairs may come in either order)."""
    key = lambda z: (np.round(z.real, 6), np.round(z.imag, 6))  # noqa: E731
    a = sorted(np.asarray(a).ravel(), key=key)
    b = sorted(np.asarray(b).ravel(), key=key)
    np.testing.assert_allclose(np.array(a), np.array(b), rtol=rtol)


def _random_system(seed, n=4, m=2, stable=False):
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(n, n))
    if stable:
        a = a / (1.2 * np.max(np.abs(np.linalg.eigvals(a))))
    b = rng.normal(size=(n, m))
    q = rng.normal(size=(n, n))
    q = q @ q.T + 0.1 * np.eye(n)
    r = rng.normal(size=(m, m))
    r = r @ r.T + 0.5 * np.eye(m)
    return a, b, q, r


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_care_and_lqr_equal_python_control_and_scipy(seed):
    a, b, q, r = _random_system(seed)
    n_cross = 0.1 * np.random.default_rng(seed + 10).normal(size=b.shape)
    x, e, g = jc.care(a, b, q, r)
    x_ref = scipy.linalg.solve_continuous_are(a, b, q, r)
    np.testing.assert_allclose(x, x_ref, rtol=1e-9, atol=1e-10)
    k, s, ee = jc.lqr(a, b, q, r, n_cross)
    k_ref, s_ref, e_ref = control.lqr(a, b, q, r, n_cross)
    np.testing.assert_allclose(k, k_ref, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(s, s_ref, rtol=1e-9, atol=1e-10)
    _same_eigenvalues(ee, e_ref)
    assert np.all(np.real(np.asarray(ee)) < 0)
    np.testing.assert_allclose(g, np.linalg.solve(r, b.T @ x_ref), rtol=1e-8)


def test_lqr_and_dlqr_accept_a_scalar_r_for_one_input():
    a, b, q, _ = _random_system(3, m=1)
    k, s, _ = jc.lqr(a, b, q, 0.5)
    k_ref, s_ref, _ = control.lqr(a, b, q, 0.5)
    np.testing.assert_allclose(k, k_ref, rtol=1e-9)
    ad, bd, qd, _ = _random_system(4, m=1, stable=True)
    kd, sd, _ = jc.dlqr(ad, bd, qd, 0.5)
    kd_ref, sd_ref, _ = control.dlqr(ad, bd, qd, 0.5)
    np.testing.assert_allclose(kd, kd_ref, rtol=1e-9)
    np.testing.assert_allclose(sd, sd_ref, rtol=1e-9)
    with pytest.raises(ValueError, match="R must have shape"):
        jc.lqr(*_random_system(5, m=2)[:3], 0.5)
    # A 1-D B is one input in both (python-control refuses it; jaxcmsd's ctrb and
    # dlqe take 1-D vectors too), the same as its column.
    np.testing.assert_allclose(jc.lqr(a, b[:, 0], q, 0.5)[0], k, rtol=1e-12)
    np.testing.assert_allclose(jc.dlqr(ad, bd[:, 0], qd, 0.5)[0], kd, rtol=1e-12)
    np.testing.assert_allclose(jc.lqr_gain(ad, bd[:, 0], qd, 0.5), kd, rtol=1e-12)
    with pytest.raises(ValueError, match=r"dlqr: B must have shape .* got \(3,\)"):
        jc.dlqr(ad, bd[:3, 0], qd, 0.5)


@pytest.mark.parametrize("seed", [0, 1])
def test_dlqe_equals_python_control(seed):
    rng = np.random.default_rng(seed)
    a, _, _, _ = _random_system(seed, stable=False)
    a = a / np.max(np.abs(np.linalg.eigvals(a))) * 1.05  # slightly unstable
    g = rng.normal(size=(4, 2))
    c = rng.normal(size=(2, 4))
    qn = np.diag([0.3, 0.7])
    rn = np.array([[0.2, 0.05], [0.05, 0.4]])
    gain, p, e = jc.dlqe(a, g, c, qn, rn)
    l_ref, p_ref, e_ref = control.dlqe(a, g, c, qn, rn)
    np.testing.assert_allclose(gain, l_ref, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(p, p_ref, rtol=1e-9, atol=1e-12)
    _same_eigenvalues(e, e_ref)
    assert np.all(np.abs(np.asarray(e)) < 1)


def test_dlqe_on_the_cmsd_measuring_the_positions():
    """The paper's linear model (Table III's A1, B0) with x1 and x2 measured."""
    a1, _, b0 = paper.table3_matrices(3000)
    c = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])
    gain, p, e = jc.dlqe(a1, b0, c, np.eye(2) * 1e-2, np.eye(2) * 1e-4)
    l_ref, p_ref, _ = control.dlqe(np.asarray(a1), np.asarray(b0), c,
                                   np.eye(2) * 1e-2, np.eye(2) * 1e-4)  # fmt: skip
    np.testing.assert_allclose(gain, l_ref, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(p, p_ref, rtol=1e-8, atol=1e-14)
    assert gain.shape == (4, 2)
    # Scalar weights for one noise input and one output.
    l1, _, _ = jc.dlqe(a1, b0[:, :1], c[:1], 1e-2, 1e-4)
    l1_ref, _, _ = control.dlqe(np.asarray(a1), np.asarray(b0[:, :1]), c[:1],
                                1e-2, 1e-4)  # fmt: skip
    np.testing.assert_allclose(l1, l1_ref, rtol=1e-8, atol=1e-12)


def test_dlqe_gradient_jit_vmap_and_float32():
    rng = np.random.default_rng(4)
    a, _, _, _ = _random_system(4)
    a = a / np.max(np.abs(np.linalg.eigvals(a))) * 1.05
    g, c = rng.normal(size=(4, 2)), rng.normal(size=(2, 4))
    qn, rn = np.diag([0.3, 0.7]), np.array([[0.2, 0.05], [0.05, 0.4]])

    def f(scale, a):
        gain, p, _ = jc.dlqe(a, g, c, scale * qn, rn)
        return jnp.sum(gain**2) + jnp.sum(p**2)

    grads = jax.jit(jax.grad(f, argnums=(0, 1)))(1.0, jnp.asarray(a))
    h = 1e-6
    np.testing.assert_allclose(grads[0], (f(1.0 + h, a) - f(1.0 - h, a)) / (2 * h),
                               rtol=1e-6)  # fmt: skip
    da = np.zeros_like(a)
    da[2, 0] = 1.0
    fd_a = (f(1.0, a + h * da) - f(1.0, a - h * da)) / (2 * h)
    np.testing.assert_allclose(grads[1][2, 0], fd_a, rtol=1e-6)
    # vmap over the measurement noise under jit, against python-control.
    scales = jnp.array([0.1, 1.0, 10.0])
    gains = jax.jit(jax.vmap(lambda s: jc.dlqe(a, g, c, qn, s * rn)[0]))(scales)
    for s, gain in zip(scales, gains):
        np.testing.assert_allclose(gain, control.dlqe(a, g, c, qn, float(s) * rn)[0],
                                   rtol=1e-9, atol=1e-12)  # fmt: skip
    l32, p32, e32 = jc.dlqe(*(np.asarray(m, np.float32) for m in (a, g, c, qn, rn)))
    assert l32.dtype == p32.dtype == jnp.float32 and e32.dtype == jnp.complex64
    l_ref, p_ref, _ = control.dlqe(a, g, c, qn, rn)
    np.testing.assert_allclose(l32, l_ref, rtol=1e-3, atol=1e-5)
    np.testing.assert_allclose(p32, p_ref, rtol=1e-3, atol=1e-5)


def test_ctrb_obsv_and_rank_tests():
    a, b, _, _ = _random_system(7)
    c = np.random.default_rng(8).normal(size=(1, 4))
    np.testing.assert_allclose(jc.ctrb(a, b), control.ctrb(a, b), rtol=1e-12)
    np.testing.assert_allclose(jc.obsv(a, c), control.obsv(a, c), rtol=1e-12)
    assert jc.is_controllable(a, b) and jc.is_observable(a, c)
    # A mode B cannot reach and C cannot see.
    a2 = np.diag([1.0, 2.0, 3.0])
    b2 = np.array([[1.0], [1.0], [0.0]])
    c2 = np.array([[1.0, 0.0, 1.0]])
    assert not jc.is_controllable(a2, b2)
    assert not jc.is_observable(a2, c2)
    assert np.linalg.matrix_rank(np.asarray(jc.ctrb(a2, b2))) == 2
    with pytest.raises(ValueError, match="B must have shape"):
        jc.ctrb(a2, np.ones((2, 1)))


def test_care_gradient_jit_vmap_and_float32():
    a, b, q, r = _random_system(11)

    def f(scale, a):
        x, _, _ = jc.care(a, b, scale * q, r)
        return jnp.sum(x**2)

    g = jax.grad(f, argnums=(0, 1))(1.0, jnp.asarray(a))
    h = 1e-6
    fd = (f(1.0 + h, a) - f(1.0 - h, a)) / (2 * h)
    np.testing.assert_allclose(g[0], fd, rtol=1e-6)
    da = np.zeros_like(a)
    da[1, 2] = 1.0
    fd_a = (f(1.0, a + h * da) - f(1.0, a - h * da)) / (2 * h)
    np.testing.assert_allclose(g[1][1, 2], fd_a, rtol=1e-6)
    # vmap over weights under jit equals the loop
    scales = jnp.array([0.5, 1.0, 2.0])
    xs = jax.jit(jax.vmap(lambda s: jc.care(a, b, s * q, r)[0]))(scales)
    for s, x in zip(scales, xs):
        np.testing.assert_allclose(
            x, scipy.linalg.solve_continuous_are(a, b, float(s) * q, r), rtol=1e-9
        )
    x32, _, k32 = jc.care(*(np.asarray(m, np.float32) for m in (a, b, q, r)))
    assert x32.dtype == jnp.float32 and k32.dtype == jnp.float32
    np.testing.assert_allclose(x32, scipy.linalg.solve_continuous_are(a, b, q, r),
                               rtol=2e-3)  # fmt: skip


def test_care_without_a_stabilising_solution_is_an_error_or_a_flag():
    # An unstable mode (eigenvalue 1) that B cannot reach.
    a = np.diag([1.0, -2.0])
    b = np.array([[0.0], [1.0]])
    q, r = np.eye(2), np.eye(1)
    with pytest.raises(eqx.EquinoxRuntimeError, match="no stabilising solution"):
        jc.care(a, b, q, r)
    x, e, k, ok = jc.care(a, b, q, r, return_status=True)
    assert not bool(ok)
    assert np.all(np.isfinite(x)) and np.all(np.isfinite(k))
    assert np.all(np.isnan(np.asarray(e)))
    with pytest.raises(ValueError, match="iterations"):
        jc.lqr(a, b, q, r, iterations=0)


def test_dlqe_failures_are_told_in_dlqe_s_own_terms():
    """dlqe solves the dual DARE (A^T, C^T, G QN G^T, RN); its errors name
    dlqe's arguments, not dlqr's."""
    a, g, c = np.diag([1.1, 0.5]), np.eye(2), np.array([[0.0, 1.0]])
    undetectable = r"dlqe: no stabilising .* \(A, C\) detectable"
    with pytest.raises(eqx.EquinoxRuntimeError, match=undetectable):
        jc.dlqe(a, g, c, np.eye(2), 1.0)  # the unstable mode is not measured
    c = np.array([[1.0, 1.0]])
    # Concrete noise covariances that are not are refused at once (issue 37).
    with pytest.raises(ValueError, match="dlqe: RN must be finite, symmetric and "
                       "positive definite, got -1.0"):  # fmt: skip
        jc.dlqe(a, g, c, np.eye(2), -1.0)
    with pytest.raises(eqx.EquinoxRuntimeError, match="dlqe: C is not finite"):
        jc.dlqe(a, g, np.array([[1.0, np.inf]]), np.eye(2), 1.0)
    with pytest.raises(ValueError, match="dlqe: QN must be finite, symmetric"):
        jc.dlqe(a, g, c, np.array([[1.0, 1.0], [0.0, 1.0]]), 1.0)
    with pytest.raises(ValueError, match="dlqe: QN must be finite"):
        jc.dlqe(a, g, c, np.diag([1.0, np.inf]), 1.0)
    with pytest.raises(eqx.EquinoxRuntimeError, match=r"dlqe: G QN G\^T is not finite"):
        jc.dlqe(a, np.diag([1.0, np.inf]), c, np.eye(2), 1.0)
    with pytest.raises(ValueError, match="dlqe: RN must be finite"):
        jc.dlqe(a, g, c, np.eye(2), np.nan)
    # An unmeasured mode on the unit circle: the doubling cannot converge.
    not_converged = (r"dlqe: the doubling .* eigenvalue of A - L C .* "
                     r"\(A, C\) not detectable\?\); raise max_steps")  # fmt: skip
    with pytest.raises(eqx.EquinoxRuntimeError, match=not_converged):
        jc.dlqe(np.diag([1.0, 0.5]), g, np.array([[0.0, 1.0]]), np.eye(2), 1.0)
    with pytest.raises(ValueError, match="dlqe: max_steps must be >= 1"):
        jc.dlqe(a, g, c, np.eye(2), 1.0, max_steps=0)
    # As a flag: finite placeholders, NaN eigenvalues.
    gain, p, e, ok = jc.dlqe(a, g, np.array([[0.0, 1.0]]), np.eye(2), 1.0,
                             return_status=True)  # fmt: skip
    assert not bool(ok)
    assert np.all(np.isfinite(gain)) and np.all(np.isfinite(p))
    assert np.all(np.isnan(np.asarray(e)))


def _numpy_kalman(a, b, c, qn, rn, ys, us, x0, p0):
    """The textbook recursion (standard covariance update), in NumPy."""
    x, p = np.array(x0, float), np.array(p0, float)
    xs, ps = [x], [p]
    for u, y in zip(us, ys):
        x = a @ x + b @ u
        p = a @ p @ a.T + qn
        s = c @ p @ c.T + rn
        k = p @ c.T @ np.linalg.inv(s)
        x = x + k @ (y - c @ x)
        p = (np.eye(len(x)) - k @ c) @ p
        xs.append(x)
        ps.append(p)
    return np.array(xs), np.array(ps)


@pytest.fixture(scope="module")
def linear_problem():
    a1, _, b0 = (np.asarray(m) for m in paper.table3_matrices(3000))
    c = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])
    qn, rn = 1e-6 * np.eye(4), 1e-4 * np.eye(2)
    rng = np.random.default_rng(0)
    n_steps = 300
    us = rng.normal(size=(n_steps, 2))
    x = np.array([0.5, 0.0, -0.3, 0.0])
    ys = []
    for u in us:
        x = a1 @ x + b0 @ u + rng.multivariate_normal(np.zeros(4), qn)
        ys.append(c @ x + rng.multivariate_normal(np.zeros(2), rn))
    return a1, b0, c, qn, rn, np.array(ys), us


def test_kalman_filter_equals_the_textbook_recursion_and_tends_to_dlqe(linear_problem):
    a, b, c, qn, rn, ys, us = linear_problem
    x0, p0 = np.zeros(4), np.eye(4)
    r = jc.kalman_filter(a, b, c, qn, rn, ys, us, x0=x0, P0=p0)
    xs_ref, ps_ref = _numpy_kalman(a, b, c, qn, rn, ys, us, x0, p0)
    np.testing.assert_allclose(r.states, xs_ref, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(r.covariances, ps_ref, rtol=1e-7, atol=1e-12)
    assert int(r.status) == jc.SUCCESS
    # The prediction covariance tends to dlqe's P; the filtered one to its update.
    _, p_pred, _ = jc.dlqe(a, np.eye(4), c, qn, rn)
    p_pred = np.asarray(p_pred)
    post = p_pred - p_pred @ c.T @ np.linalg.solve(c @ p_pred @ c.T + rn, c @ p_pred)
    # (P does not depend on the data: a long run of zeros shows the limit.)
    long = jc.kalman_filter(a, b, c, qn, rn, np.zeros((5000, 2)), np.zeros((5000, 2)),
                            x0=x0, P0=p0)  # fmt: skip
    np.testing.assert_allclose(long.covariances[-1], post, rtol=1e-6, atol=1e-14)

    # jit, vmap over measurement sets, grad through the filter.
    def states(y):
        return jc.kalman_filter(a, b, c, qn, rn, y, us, x0=x0, P0=p0).states

    batch = jax.vmap(states)(jnp.stack([ys, 2 * ys]))
    np.testing.assert_allclose(batch[0], r.states, rtol=1e-10, atol=1e-12)

    def loss(scale):
        out = jc.kalman_filter(a, b, c, scale * qn, rn, ys, us, x0=x0, P0=p0)
        return jnp.sum(out.innovations**2)

    g = jax.grad(loss)(1.0)
    h = 1e-5
    np.testing.assert_allclose(g, (loss(1 + h) - loss(1 - h)) / (2 * h), rtol=1e-5)


def test_ekf_of_a_linear_plant_equals_the_kalman_filter_of_its_zoh_model():
    """The CMSD with its cubic terms off is linear: its EKF (diffrax through each
    sample, Jacobians by jacfwd) must be the Kalman filter of the exact ZOH model."""
    plant = jc.replace_params(jc.CMSDParams.paper("table3"), {"mu1": 0.0, "mu2": 0.0})
    a_c, b_c = plant.linearise()
    ad, bd = jc.zoh_discretise(a_c, b_c, 0.01)
    c = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])
    rng = np.random.default_rng(1)
    us = rng.normal(size=(200, 2))
    xs = np.asarray(
        jc.simulate_plant(plant, jnp.array([0.6, 0.0, -0.2, 0.1]), us, 0.01)
    )
    ys = xs[1:] @ c.T + 1e-2 * rng.normal(size=(200, 2))
    qn, rn = 1e-6 * np.eye(4), 1e-4 * np.eye(2)
    kf = jc.kalman_filter(ad, bd, c, qn, rn, ys, us, x0=np.zeros(4), P0=np.eye(4))
    ekf = jc.extended_kalman_filter(
        plant, ys, us, 0.01, measure=lambda x: x[jnp.array([0, 2])], QN=qn, RN=rn,
        x0=np.zeros(4), P0=np.eye(4),
    )  # fmt: skip
    assert int(ekf.status) == jc.SUCCESS
    np.testing.assert_allclose(ekf.states, kf.states, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(ekf.covariances, kf.covariances, rtol=1e-6, atol=1e-12)


def test_kalman_filters_in_float32_and_the_ekf_s_gradient(linear_problem):
    """Both filters keep float32 and stay within its rounding of float64; the
    EKF's gradient with respect to a physical parameter (through diffrax and its
    Jacobians) equals central differences."""
    a, b, c, qn, rn, ys, us = linear_problem
    args = (a, b, c, qn, rn, ys[:100], us[:100])
    f32 = [np.asarray(m, np.float32) for m in args]
    r64 = jc.kalman_filter(*args, x0=np.zeros(4), P0=np.eye(4))
    r32 = jc.kalman_filter(*f32, x0=np.zeros(4, np.float32),
                           P0=np.eye(4, dtype=np.float32))  # fmt: skip
    assert r32.states.dtype == r32.covariances.dtype == jnp.float32
    assert int(r32.status) == jc.SUCCESS
    np.testing.assert_allclose(r32.states, r64.states, atol=2e-4)

    plant = jc.CMSDParams.paper("table3")
    measure = lambda x: x[jnp.array([0, 2])]  # noqa: E731
    rng = np.random.default_rng(6)
    u = 0.5 * rng.normal(size=(60, 2))
    truth = np.asarray(jc.simulate_plant(plant, jnp.array([1.0, 0.0, -0.8, 0.0]), u,
                                         0.01))  # fmt: skip
    y = truth[1:, [0, 2]] + 1e-2 * rng.normal(size=(60, 2))
    qn, rn = 1e-6 * np.eye(4), 1e-4 * np.eye(2)

    def ekf(system, y, u, qn, rn, x0, p0):
        return jc.extended_kalman_filter(system, y, u, 0.01, measure=measure, QN=qn,
                                         RN=rn, x0=x0, P0=p0)  # fmt: skip

    e64 = ekf(plant, y, u, qn, rn, np.zeros(4), np.eye(4))
    e32 = ekf(plant.astype(jnp.float32), *(np.asarray(m, np.float32) for m in
              (y, u, qn, rn, np.zeros(4), np.eye(4))))  # fmt: skip
    assert e32.states.dtype == jnp.float32 and int(e32.status) == jc.SUCCESS
    np.testing.assert_allclose(e32.states, e64.states, atol=2e-3)

    @jax.jit
    def loss(m2):
        system = jc.replace_params(plant, {"m2": m2})
        out = ekf(system, y, u, qn, rn, jnp.zeros(4), jnp.eye(4))
        return jnp.sum(out.innovations**2)

    m2 = jnp.asarray(float(plant.m2))
    g = jax.jit(jax.grad(loss))(m2)
    h = 1e-5
    np.testing.assert_allclose(g, (loss(m2 + h) - loss(m2 - h)) / (2 * h), rtol=1e-5)
    assert abs(float(g)) > 0


def _kalman_reference(models, c, qn, rn, ys, us, x0, p0):
    """A NumPy Kalman filter whose model (A_k, B_k) may change from sample to
    sample (Joseph form, as the library's)."""
    x, p, xs, ps = np.array(x0, float), np.array(p0, float), [x0], [p0]
    for (a, b), y, u in zip(models, ys, us):
        x, p = a @ x + b @ u, a @ p @ a.T + qn
        s = c @ p @ c.T + rn
        gain = p @ c.T @ np.linalg.inv(s)
        x = x + gain @ (y - c @ x)
        i_kc = np.eye(len(x)) - gain @ c
        p = i_kc @ p @ i_kc.T + gain @ rn @ gain.T
        xs.append(x)
        ps.append(p)
    return np.array(xs), np.array(ps)


def test_ekf_of_a_switched_plant_sees_each_interval_at_its_own_time():
    """A linear CMSD whose second mass doubles at t = 1 s (`Switched`): the EKF must
    integrate interval k from t = k dt, so from the switch on it predicts with the
    heavier plant. Reference: a NumPy Kalman filter with each interval's exact ZOH
    model. (It integrated every interval from t = 0 before, and so kept the
    lighter plant throughout.)"""
    from jaxcmsd.systems import Switched

    before = jc.replace_params(jc.CMSDParams.paper("table3"), {"mu1": 0.0, "mu2": 0.0})
    after = jc.replace_params(before, {"m2": 2.0 * float(before.m2)})
    plant = Switched(before, after, 1.0)
    dt, n_samples = 0.01, 200
    discrete = [jc.zoh_discretise(*sys.linearise(), dt) for sys in (before, after)]
    discrete = [tuple(np.asarray(t) for t in ab) for ab in discrete]
    models = [discrete[int((k + 0.5) * dt > 1.0)] for k in range(n_samples)]
    c = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])
    rng = np.random.default_rng(3)
    us = rng.normal(size=(n_samples, 2))
    xs = np.asarray(jc.simulate_plant(plant, jnp.array([0.6, 0.0, -0.2, 0.1]), us, dt))
    ys = xs[1:] @ c.T + 1e-2 * rng.normal(size=(n_samples, 2))
    qn, rn = 1e-6 * np.eye(4), 1e-4 * np.eye(2)
    ref_x, ref_p = _kalman_reference(models, c, qn, rn, ys, us, np.zeros(4), np.eye(4))
    ekf = jc.extended_kalman_filter(
        plant, ys, us, dt, measure=lambda x: x[jnp.array([0, 2])], QN=qn, RN=rn,
        x0=np.zeros(4), P0=np.eye(4),
    )  # fmt: skip
    assert int(ekf.status) == jc.SUCCESS
    np.testing.assert_allclose(ekf.covariances, ref_p, rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(ekf.states, ref_x, rtol=1e-6, atol=1e-8)
    # The filter of the plant without the switch differs after t = 1 s: the test
    # sees the time.
    light = _kalman_reference([discrete[0]] * n_samples, c, qn, rn, ys, us,
                              np.zeros(4), np.eye(4))[1]  # fmt: skip
    assert np.max(np.abs(light[-1] - ref_p[-1])) > 1e3 * np.max(
        np.abs(np.asarray(ekf.covariances)[-1] - ref_p[-1])
    )


def test_ekf_tracks_the_nonlinear_cmsd_from_positions_only():
    plant = jc.CMSDParams.paper("table3")
    rng = np.random.default_rng(2)
    us = 0.5 * rng.normal(size=(400, 2))
    truth = np.asarray(jc.simulate_plant(plant, jnp.array([1.0, 0.0, -0.8, 0.0]), us,
                                         0.01))  # fmt: skip
    ys = truth[1:, [0, 2]] + 1e-2 * rng.normal(size=(400, 2))
    r = jc.extended_kalman_filter(
        plant, ys, us, 0.01, measure=lambda x: x[jnp.array([0, 2])],
        QN=1e-6 * np.eye(4), RN=1e-4 * np.eye(2), x0=np.zeros(4), P0=np.eye(4),
    )  # fmt: skip
    assert int(r.status) == jc.SUCCESS
    err = np.asarray(r.states)[200:] - truth[200:]
    # Velocities (never measured) to a few mm/s; positions better than the sensor.
    assert np.sqrt(np.mean(err[:, [1, 3]] ** 2)) < 0.01
    assert np.sqrt(np.mean(err[:, [0, 2]] ** 2)) < 5e-3
    # An innovation covariance that is not positive definite is flagged, not NaN
    # (valid covariances, no noise at all: S = 0; a negative RN is refused).
    bad = jc.extended_kalman_filter(
        plant, ys, us, 0.01, measure=lambda x: x[jnp.array([0, 2])],
        QN=np.zeros((4, 4)), RN=np.zeros((2, 2)), x0=np.zeros(4), P0=np.zeros((4, 4)),
    )  # fmt: skip
    assert int(bad.status) == jc.NONFINITE
    assert np.all(np.isfinite(bad.states)) and np.all(np.isfinite(bad.covariances))
    with pytest.raises(ValueError, match="outputs must have shape"):
        jc.extended_kalman_filter(plant, ys[:, :1], us, 0.01,
                                  measure=lambda x: x[jnp.array([0, 2])],
                                  QN=np.eye(4), RN=np.eye(2), x0=np.zeros(4),
                                  P0=np.eye(4))  # fmt: skip


def test_care_of_a_tiny_q_is_solved_not_refused():
    a = np.array([[-1.0, 0.3], [0.0, -2.0]])
    b = np.array([[1.0], [0.5]])
    for scale in (1e-9, 1e-6, 1.0, 1e6):
        x, _, _, ok = jc.care(a, b, scale * np.eye(2), np.eye(1), return_status=True)
        assert bool(ok), scale
        ref = scipy.linalg.solve_continuous_are(a, b, scale * np.eye(2), np.eye(1))
        np.testing.assert_allclose(x, ref, rtol=1e-6, atol=1e-14 * scale)
