# Control and estimation: the DARE and LQR, dlqe/care/lqr/ctrb/obsv, the Kalman
# filters, the gains of eq. (20), the controllers, observers, adaptive LQR, weights
# and the design map, each called once under the checks (NumPy float64 inputs, and
# float32 JAX arrays in places; eagerly, and under jit for the controllers' steps).
import jax
import jax.numpy as jnp
import numpy as np

import jaxcmsd as jc  # the checked module, imported by the prelude
import jaxcmsd.systems

A = np.array([[1.0, 0.1], [0.0, 1.0]])
B = np.array([[0.005], [0.1]])
C = np.array([[1.0, 0.0]])
Q, R = np.eye(2), np.eye(1)
S = np.zeros((2, 1))

# The DARE and the discrete LQR (float64 NumPy; float32 JAX; a 1-D B, scalar R).
# (The plain `solve_dare(A, B, Q, R)` is core.py's; compiles are kept few.)
X, ok = jc.solve_dare(A, B, Q, R, S, return_status=True)
assert X.shape == (2, 2) and ok.shape == ()
K, X, E, ok = jc.dlqr(jnp.asarray(A, jnp.float32), B[:, 0], Q, 1.0, return_status=True)
assert K.shape == (1, 2) and E.shape == (2,)
K = jc.lqr_gain(A, B, Q, R)

# Estimation and the continuous-time tools.
L, P, E, ok = jc.dlqe(A, np.ones(2), C[0], 1e-3, 1e-2 * np.eye(1), return_status=True)
assert L.shape == (2, 1) and P.shape == (2, 2)
Ac = np.array([[0.0, 1.0], [-1.0, -0.5]])
Xc, Lc, Gc, ok = jc.care(Ac, B[:, 0], Q, 1.0, S, return_status=True)
Kc, Sc, Ec = jc.lqr(jnp.asarray(Ac, jnp.float32), B, Q, R)
Kc, Sc, Ec, ok = jc.lqr(Ac, B, Q, R, S, return_status=True)
assert Kc.shape == (1, 2) and Sc.shape == (2, 2) and Ec.shape == (2,)
assert jc.ctrb(A, B).shape == (2, 2) and jc.ctrb(A, B[:, 0]).shape == (2, 2)
assert jc.obsv(A, C).shape == (2, 2) and jc.obsv(A, C[0]).shape == (2, 2)
assert jc.is_controllable(A, B) and jc.is_observable(A, C, tol=1e-9)

# The Kalman filters: linear (2-D and 1-D data, float32 JAX) and extended.
rng = np.random.default_rng(0)
ys, us = rng.normal(size=(5, 1)), rng.normal(size=(5, 1))
kf = jc.kalman_filter(A, B, C, 1e-3 * np.eye(2), 1e-2 * np.eye(1), ys, us,
                      x0=np.zeros(2), P0=np.eye(2))  # fmt: skip
assert kf.states.shape == (6, 2) and kf.innovations.shape == (5, 1)
kf = jc.kalman_filter(jnp.asarray(A, jnp.float32), B, C, 1e-3 * np.eye(2), 1e-2,
                      jnp.asarray(ys[:, 0], jnp.float32), x0=np.zeros(2),
                      P0=np.eye(2))  # fmt: skip
assert isinstance(kf, jc.KalmanResult) and kf.covariances.shape == (6, 2, 2)
ekf = jc.extended_kalman_filter(
    jc.systems.Duffing(), ys, us, 0.05, measure=lambda x: x[:1],
    QN=1e-3 * np.eye(2), RN=1e-2, x0=np.zeros(2), P0=np.eye(2),
)  # fmt: skip
assert ekf.states.shape == (6, 2)

# The gains of eq. (20) and the closed loop's coefficients.
model = jc.PolynomialModel(
    A=(jnp.asarray(A), 0.1 * jnp.ones((2, 4))), B=(jnp.asarray(B),)
)
gains = jc.kronecker_gains(model, K, 2)
assert [g.shape for g in gains] == [(1, 2), (1, 4)]
gains = jc.kronecker_gains(model, np.asarray(K), 3, throw=False)
coeffs = jc.closed_loop_coefficients(model, gains)
assert coeffs[0].shape == (2, 2) and coeffs[2].shape == (2, 8)

# Controllers, eagerly and inside a jitted step.
x = np.array([0.5, -0.2])
lin = jc.LinearController(K, u_max=1.0)
poly = jc.PolynomialController(gains[:2], u_max=np.array([2.0]), status=0)
assert lin(x).shape == (1,) and poly(jnp.asarray(x, jnp.float32)).shape == (1,)
assert jc.LinearController(np.asarray(K))(x).shape == (1,)

# Observers and output feedback.
sensor = jc.LinearSensor(C, 0.01, jax.random.key(0))
assert sensor(3, x).shape == (1,)
linear_model = jc.PolynomialModel(A=(jnp.asarray(A),), B=(jnp.asarray(B),))
observer = jc.KalmanObserver.design(linear_model, C, 1e-3 * np.eye(2), 1e-2)
observer = jc.KalmanObserver.design(linear_model, C[0], 1e-3, 1e-2 * np.eye(1),
                                    G=np.ones((2, 1)))  # fmt: skip
assert observer.correct(jnp.asarray(x), np.array([0.4])).shape == (2,)
assert observer.predict(x, np.array([0.1])).shape == (2,)
lqg = jc.OutputFeedback(lin, observer, sensor, x0_estimate=np.zeros(2))
lqg = jc.OutputFeedback(poly, observer)
state = lqg.init(jnp.float32)
u, state, record = jax.jit(lambda k, x, s: lqg.step(k, x, s))(
    jnp.zeros((), jnp.int32), jnp.asarray(x, jnp.float32), state
)
assert u.shape == (1,) and lqg.design_status() == 0
assert lqg.n_states == 2 and lqg.n_inputs == 1
sched = jc.ScheduledController(lin, poly, 10, 2, 1)
u, none, _ = sched.step(3, x, sched.init(np.dtype("float32")))
assert u.shape == (1,) and none == () and sched.design_status() == 0

# Adaptive LQR and Newton's DARE steps.
Kn, Xn, ok, converged = jax.jit(jc.newton_dare, static_argnums=5)(A, B, Q, R, K, 2)
assert Kn.shape == (1, 2) and bool(ok)
adaptive = jc.AdaptiveLQR.from_model(A, B, K, Q, R, forgetting=0.99, dither=0.01,
                                     key=jax.random.key(1), redesign_every=2,
                                     u_max=5.0)  # fmt: skip
ad_state = adaptive.init(jnp.float32)
assert isinstance(ad_state, jc.AdaptiveState)
step = jax.jit(lambda k, x, s: adaptive.step(k, x, s))
for k in range(3):
    u, ad_state, gain = step(jnp.asarray(k, jnp.int32), jnp.asarray(x, jnp.float32),
                             ad_state)  # fmt: skip
a_hat, b_hat = adaptive.model(ad_state)
assert a_hat.shape == (2, 2) and b_hat.shape == (2, 1) and gain.shape == (1, 2)
assert adaptive.design_status() == 0 and adaptive.n_states == 2
plain = jc.AdaptiveLQR(np.concatenate([A.T, B.T]), K, Q, R, p0=np.eye(3))
assert isinstance(plain.init(np.float32), jc.AdaptiveState)

# Weights (also a batch) and the design map, with its gradient.
dw = jc.DiagonalWeights.paper(2, 1)
dw = jc.DiagonalWeights.from_matrices(Q, 0.01 * R)
assert [m.shape for m in dw.matrices()] == [(2, 2), (1, 1)]
batch = jc.DiagonalWeights(np.zeros((3, 2)), np.zeros((3, 1)))
assert batch.matrices()[0].shape == (3, 2, 2)
cw = jc.CholeskyWeights.paper(2, 1, jnp.float32)
cw = jc.CholeskyWeights.from_matrices(Q, 0.01 * R)
cw = jc.CholeskyWeights(np.zeros((2, 2)), jnp.zeros((1, 1), jnp.float32))
assert [m.shape for m in cw.matrices()] == [(2, 2), (1, 1)]
design = jc.LQRDesign(model, degree=2, u_max=5.0)
controller = design(Q, 0.01 * R)
assert isinstance(controller, jc.PolynomialController)
(k1, k2), ok = design.gains(jnp.eye(2, dtype=jnp.float32), 0.01 * R)
controller, ok = design.from_weights(cw)
controller, ok = design.from_weights(dw)
assert controller.gains[1].shape == (1, 4) and ok.shape == ()
