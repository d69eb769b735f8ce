"""Output feedback (LQG): the Kalman observer's gain against python-control, the
closed loop against a NumPy reference on a linear plant, noise-free output feedback
equal to state feedback, `vmap` over noise keys, gradients against finite
differences, regions of attraction, composed plants and the error messages."""

import control
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcmsd as jc
from jaxcmsd.systems import (
    CMSDParams,
    Disturbed,
    SampledDisturbance,
    SinusoidalDisturbance,
    Switched,
    composed,
)

DT = 0.01
C = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])
QN, RN = 1e-4 * np.eye(4), 1e-4 * np.eye(2)
X0 = jnp.array([0.3, 0.0, -0.2, 0.0])
# The CMSD without its cubic springs: its ZOH model is exact, so a NumPy loop on
# (Ad, Bd) is an independent reference for the sampled-data loop.
LINEAR = CMSDParams(m2=0.5, mu1=0.0, mu2=0.0)


@pytest.fixture(scope="module")
def design():
    a, b = LINEAR.discretise(DT)
    k, _, _ = jc.dlqr(a, b, np.eye(4), 0.01 * np.eye(2))
    model = jc.PolynomialModel([a], [b])
    return np.asarray(a), np.asarray(b), k, jc.KalmanObserver.design(model, C, QN, RN)


def test_observer_gain_is_python_controls_filter_form(design):
    a, _, _, obs = design
    l_ct, p_ct, _ = control.dlqe(a, np.eye(4), C, QN, RN)
    # python-control's predictor gain is A times the measurement-update gain.
    np.testing.assert_allclose(a @ np.asarray(obs.gain), l_ct, rtol=1e-8, atol=1e-12)
    m_ref = p_ct @ C.T @ np.linalg.inv(C @ p_ct @ C.T + RN)
    np.testing.assert_allclose(obs.gain, m_ref, rtol=1e-8, atol=1e-12)


def _numpy_lqg(a, b, k, m_gain, x0, noise, n_steps):
    x, xp = np.asarray(x0), np.zeros(4)
    states, estimates = [x], []
    for j in range(n_steps):
        y = C @ x + noise[j]
        xf = xp + m_gain @ (y - C @ xp)
        u = -k @ xf
        x = a @ x + b @ u
        xp = a @ xf + b @ u
        states.append(x)
        estimates.append(xf)
    return np.array(states), np.array(estimates)


def test_lqg_loop_equals_numpy_reference_on_a_linear_plant(design):
    a, b, k, obs = design
    key = jax.random.key(7)
    sensor = jc.LinearSensor(C, 0.01, key)
    ctrl = jc.OutputFeedback(jc.LinearController(k), obs, sensor)
    n = 300
    r = jc.rollout_plant(LINEAR, ctrl, X0, n, DT, rtol=1e-12, atol=1e-14)
    noise = np.stack([np.asarray(sensor(j, jnp.zeros(4))) for j in range(n)])
    ref_x, ref_e = _numpy_lqg(a, b, np.asarray(k), np.asarray(obs.gain), X0, noise, n)
    np.testing.assert_allclose(r.states, ref_x, atol=1e-9)
    np.testing.assert_allclose(r.records, ref_e, atol=1e-9)
    assert r.records.shape == (n, 4)
    # Once the initial error has decayed, the filtered positions are better than
    # the 1 cm measurements (measured 0.69 and 0.67 cm), and the velocities, never
    # measured, are within 5 cm/s (measured 4.8 and 2.3 cm/s with this QN).
    err = np.sqrt(np.mean((ref_e[100:] - ref_x[100:-1]) ** 2, axis=0))
    assert err[0] < 0.0075 and err[2] < 0.0075, err
    assert err[1] < 0.05 and err[3] < 0.05, err


def test_noise_free_output_feedback_equals_state_feedback(design):
    _, _, k, obs = design
    ctrl = jc.OutputFeedback(jc.LinearController(k), obs, x0_estimate=X0)
    of = jc.rollout_plant(LINEAR, ctrl, X0, 200, DT)
    sf = jc.rollout_plant(LINEAR, jc.LinearController(k), X0, 200, DT)
    np.testing.assert_allclose(of.states, sf.states, atol=1e-12)
    assert int(of.status) == int(sf.status)


@pytest.fixture(scope="module")
def noisy_runs(design):
    """One compiled program: a batch of noise keys, vmapped."""
    _, _, k, obs = design

    @jax.jit
    def run(keys):
        def one(key):
            ctrl = jc.OutputFeedback(jc.LinearController(k), obs,
                                     jc.LinearSensor(C, 0.01, key))  # fmt: skip
            return jc.rollout_plant(LINEAR, ctrl, X0, 100, DT,
                                    integrator=jc.Integrator.fixed_step())  # fmt: skip
        return jax.vmap(one)(keys)

    return run(jax.random.split(jax.random.key(0), 3))


def test_vmap_over_noise_keys_gives_independent_noise(noisy_runs):
    assert noisy_runs.states.shape == (3, 101, 4)
    assert not np.allclose(noisy_runs.inputs[0], noisy_runs.inputs[1])
    assert np.all(np.isin(np.asarray(noisy_runs.status),
                          [jc.SUCCESS, jc.NOT_CONVERGED]))  # fmt: skip


def test_gradient_in_the_observer_gain_matches_finite_differences(design):
    _, _, k, obs = design
    sensor = jc.LinearSensor(C, 0.01, jax.random.key(3))
    integ = jc.Integrator.fixed_step()

    def cost(scale):
        o = jc.KalmanObserver(obs.model, obs.C, scale * obs.gain)
        ctrl = jc.OutputFeedback(jc.LinearController(k), o, sensor)
        return jc.rollout_plant(LINEAR, ctrl, X0, 80, DT, integrator=integ).cost

    g = jax.grad(cost)(1.0)
    h = 1e-5
    fd = (cost(1.0 + h) - cost(1.0 - h)) / (2 * h)
    np.testing.assert_allclose(g, fd, rtol=1e-5)


def test_region_of_attraction_with_output_feedback(design):
    _, _, k, obs = design
    plant = CMSDParams.paper("table3")
    ctrl = jc.OutputFeedback(jc.LinearController(k), obs,
                             jc.LinearSensor(C, 0.01, jax.random.key(1)))  # fmt: skip
    kw = dict(extent=2.5, n_grid=5, coords=(0, 2), dt=DT, tol=0.05,
              integrator=jc.Integrator.fixed_step())  # fmt: skip
    of = jc.region_of_attraction(ctrl, plant, 600, **kw)
    sf = jc.region_of_attraction(jc.LinearController(k), plant, 600, **kw)
    assert of.status.shape == sf.status.shape == (5, 5)
    ok_of = np.asarray(of.status) == jc.SUCCESS
    ok_sf = np.asarray(sf.status) == jc.SUCCESS
    # Both hold the origin's neighbourhood; the estimate, starting at zero, loses
    # corners of the grid that state feedback holds (measured: 19 of 25 against 25).
    assert ok_of[2, 2] and ok_sf[2, 2]
    assert ok_of.sum() < ok_sf.sum()


def test_switched_and_disturbed_systems():
    before = CMSDParams.paper("table3")
    after = jc.replace_params(before, {"m2": 1.0})
    sw = Switched(before, after, 10.0)
    x, u = jnp.array([0.1, 0.2, -0.3, 0.4]), jnp.array([0.5, -0.5])
    np.testing.assert_array_equal(sw.vector_field(9.99, x, u),
                                  before.vector_field(9.99, x, u))  # fmt: skip
    np.testing.assert_array_equal(sw.vector_field(10.0, x, u),
                                  after.vector_field(10.0, x, u))  # fmt: skip
    dist = SinusoidalDisturbance.random(jax.random.key(0), 2, rms=0.3, n_tones=16)
    ts = jnp.linspace(0, 100, 20001)
    np.testing.assert_allclose(jnp.sqrt(jnp.mean(jax.vmap(dist)(ts) ** 2, axis=0)),
                               0.3, rtol=0.05)  # fmt: skip
    dd = Disturbed(before, dist)
    np.testing.assert_allclose(dd.vector_field(1.5, x, u),
                               before.vector_field(1.5, x, u + dist(1.5)))  # fmt: skip
    with pytest.raises(ValueError, match="same"):
        Switched(before, jc.systems.Duffing(), 1.0)
    with pytest.raises(ValueError, match=r"shape \(2,\)"):
        Disturbed(before, SinusoidalDisturbance.random(jax.random.key(0), 3))
    # The composed systems keep their parts' checks: a negative mass is refused.
    bad = Switched(before, jc.replace_params(before, {"m2": -1.0}), 10.0)
    with pytest.raises(Exception, match="m2"):
        jc.simulate_plant(bad, x, jnp.zeros((3, 2)), DT)


def test_a_switch_between_one_kind_of_system_selects_its_parameters():
    """Two systems of one structure: the parameters are selected and one vector
    field evaluated; the values and the gradients in every parameter of both equal
    those of selecting between the two vector fields (what systems of different
    kinds get). A sampled interval's system is then one `CMSDParams`."""
    before = CMSDParams.paper("table3")
    after = jc.replace_params(before, {"m2": 1.0, "k1": 0.7})
    x, u = jnp.array([0.1, 0.2, -0.3, 0.4]), jnp.array([0.5, -0.5])

    def both_fields(b, a, t):
        return jnp.where(t < 10.0, b.vector_field(t, x, u), a.vector_field(t, x, u))

    def selected(b, a, t):
        return Switched(b, a, 10.0).vector_field(t, x, u)

    for t in (9.99, 10.0):
        np.testing.assert_array_equal(selected(before, after, t),
                                      both_fields(before, after, t))  # fmt: skip
        got, want = (
            jax.grad(lambda b, a: jnp.sum(f(b, a, t) ** 2), argnums=(0, 1))(
                before, after
            )
            for f in (selected, both_fields)
        )
        for leaf_got, leaf_want in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
            np.testing.assert_allclose(leaf_got, leaf_want, rtol=1e-14, atol=1e-15)
    assert composed._select(True, before, after) is not None
    sys_k = Switched(before, after, 10.0).on_interval(0, 9.99, DT)
    assert isinstance(sys_k, CMSDParams) and float(sys_k.m2) == float(before.m2)
    sys_k = Switched(before, after, 10.0).on_interval(1000, 10.0, DT)
    assert float(sys_k.m2) == 1.0
    # Different kinds keep both vector fields.
    disturbed = Disturbed(before, SampledDisturbance(jnp.zeros((3, 2)), DT))
    mixed = Switched(before, disturbed, 10.0)
    assert isinstance(mixed.on_interval(0, 0.0, DT), Switched)
    np.testing.assert_array_equal(mixed.vector_field(11.0, x, u),
                                  before.vector_field(11.0, x, u))  # fmt: skip
    # One structure, leaves of different shapes (3 tones before, 4 after): no
    # selection, which would broadcast one disturbance into the other's shape; the
    # switch then runs each system as it is, before and after the switch.
    tones = [SinusoidalDisturbance.random(jax.random.key(i), 2, rms=0.3, n_tones=n)
             for i, n in ((1, 3), (2, 4))]  # fmt: skip
    early, late = (Disturbed(before, d) for d in tones)
    assert composed._select(True, early, late) is None
    two = Switched(early, late, 0.2)
    u_seq = jnp.tile(u, (40, 1))
    got = jc.simulate_plant(two, x, u_seq, DT, integrator=jc.Integrator.fixed_step())
    pre = jc.simulate_plant(early, x, u_seq[:20], DT,
                            integrator=jc.Integrator.fixed_step())  # fmt: skip
    np.testing.assert_array_equal(got[:21], pre)


def test_bad_output_feedback_arguments(design):
    _, _, k, obs = design
    with pytest.raises(ValueError, match="noise_std must be >= 0"):
        jc.LinearSensor(C, -1.0)
    with pytest.raises(ValueError, match="noise_std must be a scalar"):
        jc.LinearSensor(C, np.ones(3))
    with pytest.raises(ValueError, match="needs a key"):
        jc.LinearSensor(C, 0.1)
    with pytest.raises(ValueError, match="sensor measures"):
        jc.OutputFeedback(jc.LinearController(k), obs, jc.LinearSensor(np.eye(4)))
    with pytest.raises(ValueError, match="x0_estimate"):
        jc.OutputFeedback(jc.LinearController(k), obs, x0_estimate=np.zeros(3))
    with pytest.raises(ValueError, match="gain must have shape"):
        jc.KalmanObserver(obs.model, obs.C, np.zeros((4, 3)))
    ctrl = jc.OutputFeedback(jc.LinearController(k), obs)
    with pytest.raises(ValueError, match="true plant"):
        jc.rollout_model(obs.model, ctrl, X0, 10)
    with pytest.raises(ValueError, match="reads 4 states"):
        jc.rollout_plant(jc.systems.Duffing(), ctrl, np.zeros(2), 10, DT)


def test_a_switch_on_a_sample_instant_is_exact_with_one_fixed_step():
    """The interval that ends on the switch is the old plant's, the one that starts
    there the new plant's, also with one fixed step per sample (whose last stage
    is evaluated at the interval's end)."""
    before = CMSDParams.paper("table3")
    after = jc.replace_params(before, {"m2": 1.0})
    integ = jc.Integrator.fixed_step()
    u = jnp.tile(jnp.array([[0.3, -0.2]]), (10, 1))
    x0 = jnp.array([0.1, 0.0, -0.1, 0.0])
    sw = jc.simulate_plant(Switched(before, after, 0.05), x0, u, DT, integrator=integ)
    pre = jc.simulate_plant(before, x0, u[:5], DT, integrator=integ)
    post = jc.simulate_plant(after, pre[-1], u[5:], DT, integrator=integ)
    np.testing.assert_array_equal(sw[:6], pre)
    np.testing.assert_allclose(sw[5:], post, rtol=0, atol=1e-15)


def test_sampled_disturbance_is_held_per_sample_like_the_input():
    """A disturbance held per sample is the same as adding it to the input."""
    plant = LINEAR
    w = 0.1 * jax.random.normal(jax.random.key(5), (20, 2))
    u = 0.2 * jax.random.normal(jax.random.key(6), (20, 2))
    x0 = jnp.array([0.1, 0.0, -0.1, 0.0])
    dd = Disturbed(plant, SampledDisturbance(w, DT))
    got = jc.simulate_plant(dd, x0, u, DT)
    want = jc.simulate_plant(plant, x0, u + w, DT)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-13)
    # Past its last sample it is zero; at a time it is the sample of that time.
    np.testing.assert_array_equal(dd.disturbance.held(jnp.asarray(25)), jnp.zeros(2))
    np.testing.assert_array_equal(dd.disturbance(0.0451), w[4])
    # A loop with another sample time would read other samples: refused.
    with pytest.raises(Exception, match="sample time"):
        jc.simulate_plant(dd, x0, u, 2 * DT)


def test_scheduled_controller_switches_at_its_sample(design):
    _, _, k, _ = design
    k2 = 2.0 * k
    ctrl = jc.ScheduledController(jc.LinearController(k), jc.LinearController(k2),
                                  7, 4, 2)  # fmt: skip
    r = jc.rollout_plant(LINEAR, ctrl, X0, 12, DT)
    np.testing.assert_allclose(r.inputs[:7], -(r.states[:7] @ np.asarray(k).T))
    np.testing.assert_allclose(r.inputs[7:], -(r.states[7:-1] @ np.asarray(k2).T))


def test_output_feedback_in_float32_keeps_its_dtype(design):
    _, _, k, obs = design
    ctrl = jc.OutputFeedback(jc.LinearController(k), obs,
                             jc.LinearSensor(C, 0.01, jax.random.key(3)))  # fmt: skip
    r32 = jc.rollout_plant(
        LINEAR.astype(jnp.float32), ctrl, X0.astype(jnp.float32), 100,
        jnp.float32(DT), integrator=jc.Integrator.fixed_step(),
    )  # fmt: skip
    r64 = jc.rollout_plant(LINEAR, ctrl, X0, 100, DT,
                           integrator=jc.Integrator.fixed_step())  # fmt: skip
    assert r32.states.dtype == r32.records.dtype == jnp.float32
    np.testing.assert_allclose(r32.cost, r64.cost, rtol=5e-3)
