"""Adaptive LQR: the warm-started Newton DARE against SciPy, the self-tuning loop
against the oracle gain on a plant that changes, the condition monitor and rejected
redesigns, float32, `vmap`, and gradients in the forgetting factor and the weights
against finite differences."""

import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings, strategies as st

import jaxcmsd as jc
from jaxcmsd.systems import CMSDParams, Switched

DT = 0.01
Q, R = np.eye(4), 0.01 * np.eye(2)
X0 = jnp.array([0.3, 0.0, -0.2, 0.0])
# Linear CMSDs (no cubic springs): the estimate can be exact, so the loop's gains
# can be checked against the true plants' DLQR.
BEFORE = CMSDParams(m2=0.5, mu1=0.0, mu2=0.0)
AFTER = jc.replace_params(BEFORE, {"m2": 1.0})


_newton = jax.jit(jc.newton_dare, static_argnames=("steps",))


def _dlqr(a, b):
    x = scipy.linalg.solve_discrete_are(a, b, Q, R)
    return np.linalg.solve(R + b.T @ x @ b, b.T @ x @ a), x


@pytest.fixture(scope="module")
def plants():
    a1, b1 = (np.asarray(m) for m in BEFORE.discretise(DT))
    a2, b2 = (np.asarray(m) for m in AFTER.discretise(DT))
    return a1, b1, a2, b2


def test_newton_dare_converges_to_scipy_from_a_stabilising_gain(plants):
    a1, b1, a2, b2 = plants
    k_ref, x_ref = _dlqr(a2, b2)
    k0, _ = _dlqr(a1, b1)  # stabilises the changed plant, is not its optimum
    k, x, ok, converged = _newton(a2, b2, Q, R, k0, steps=5)
    assert bool(ok) and bool(converged)
    np.testing.assert_allclose(k, k_ref, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(x, x_ref, rtol=1e-9)
    # Quadratic convergence: one step from the warm start is already close.
    k1, _, ok1, _ = _newton(a2, b2, Q, R, k0, steps=1)
    assert bool(ok1)
    assert np.max(np.abs(k1 - k_ref)) < 0.1 * np.max(np.abs(k0 - k_ref))
    # From a gain that does not stabilise, the result is refused, not returned ...
    _, _, bad, _ = _newton(a2, b2, Q, R, -k0, steps=1)
    assert not bool(bad)
    # ... and a loop that keeps the old gain there has a finite gradient (no NaN
    # from the overflowing solve it did not use).
    def kept(s):
        k, _, ok, _ = jc.newton_dare(a2, b2, s * Q, R, -k0, steps=1)
        return jnp.sum(jnp.where(ok, k, -k0))

    assert np.isfinite(float(jax.jit(jax.grad(kept))(1.0)))
    # A loop that is just unstable is not called stable (rho = 1.0001).
    jordan = 1.0001 * np.array([[1.0, 4.0], [0.0, 1.0]])
    _, _, unstable, _ = jc.newton_dare(jordan, np.zeros((2, 1)), np.eye(2),
                                    np.eye(1), np.zeros((1, 2)))  # fmt: skip
    assert not bool(unstable)
    with pytest.raises(ValueError, match=r"R \(m, m\).*got .*R \(\)"):
        jc.newton_dare(a2, b2, Q, 0.01, k0)
    for bad in (dict(steps=-1), dict(doublings=-1), dict(doublings=2.0)):
        with pytest.raises(ValueError, match=next(iter(bad))):
            jc.newton_dare(a2, b2, Q, R, k0, **bad)


def test_newton_dare_gradient_matches_finite_differences(plants):
    a1, b1, a2, b2 = plants
    k0, _ = _dlqr(a1, b1)

    def f(s):
        k, _, _, _ = jc.newton_dare(a2, b2, s * Q, R, k0, steps=4)
        return jnp.sum(k**2)

    h = 1e-5
    f = jax.jit(f)
    g = jax.jit(jax.grad(f))(1.0)
    assert abs(float(g)) > 1e-3
    np.testing.assert_allclose(g, (f(1 + h) - f(1 - h)) / (2 * h), rtol=1e-6)


def _controller(plants, **kw):
    a1, b1, _, _ = plants
    k0, _ = _dlqr(a1, b1)
    kw = dict(forgetting=0.99, p0=1.0, dither=0.05, key=jax.random.key(2),
              redesign_every=25) | kw  # fmt: skip
    return jc.AdaptiveLQR.from_model(a1, b1, k0, Q, R, **kw)


def test_adaptive_gain_tracks_a_plant_change_to_the_oracle(plants):
    _, _, a2, b2 = plants
    k_oracle, _ = _dlqr(a2, b2)
    ctrl = _controller(plants, forgetting=0.98)
    plant = Switched(BEFORE, AFTER, 5.0)
    r = jc.rollout_plant(plant, ctrl, X0, 1500, DT, rtol=1e-12, atol=1e-14)
    gains = np.asarray(r.records)
    assert gains.shape == (1500, 2, 4)
    k_before, _ = _dlqr(*plants[:2])
    # Before the change the prior is exact and the gain stays the design's ...
    np.testing.assert_allclose(gains[499], k_before, rtol=1e-6, atol=1e-8)
    # ... and 10 s after it, with lam = 0.98 (old data weighted 0.98^1000 ~ 2e-9:
    # the information of the initial transient is large beside the dither's), the
    # estimate is the new plant's and so is the gain.
    np.testing.assert_allclose(gains[-1], k_oracle, rtol=1e-5, atol=1e-6)
    assert int(r.status) in (jc.SUCCESS, jc.NOT_CONVERGED)
    # The final state: every redesign accepted, no update frozen.
    assert int(r.controller_state.rejected) == 0
    assert int(r.controller_state.frozen) == 0


@pytest.mark.parametrize("mode", ["directional", "regularised"])
def test_every_forgetting_mode_runs_in_the_loop(plants, mode):
    # Started from a gain below the optimum, the redesigns move it.
    ctrl = _controller(plants, forgetting_mode=mode)
    ctrl = eqx.tree_at(lambda c: c.gain0, ctrl, 0.8 * ctrl.gain0)
    r = jc.rollout_plant(BEFORE, ctrl, X0, 200, DT,
                         integrator=jc.Integrator.fixed_step())  # fmt: skip
    assert np.all(np.isfinite(r.records))
    assert int(r.status) in (jc.SUCCESS, jc.NOT_CONVERGED)
    assert not np.allclose(r.records[-1], r.records[0])  # it did redesign


def test_condition_monitor_freezes_and_bad_redesigns_are_refused(plants):
    a1, b1, _, _ = plants
    # A threshold above every regressor freezes every update: the model stays the
    # prior, and so does the gain.
    ctrl = _controller(plants, min_excitation=1e9)
    state = ctrl.init(jnp.float64)
    for k in range(3):
        _, state, _ = ctrl.step(jnp.asarray(k * 25, jnp.int32), X0, state)
    assert int(state.frozen) == 2
    np.testing.assert_allclose(ctrl.model(state)[1], b1, atol=1e-12)
    # A prior with no input authority (B = 0) has no stabilising redesign: each is
    # refused, counted, and the gain in use is kept.
    k0, _ = _dlqr(a1, b1)
    blind = jc.AdaptiveLQR.from_model(a1 * 1.01, np.zeros_like(b1), k0, Q, R,
                                      p0=1e-9, redesign_every=10)  # fmt: skip
    r = jc.rollout_plant(BEFORE, blind, X0, 50, DT,
                         integrator=jc.Integrator.fixed_step())  # fmt: skip
    np.testing.assert_array_equal(r.records[-1], k0)
    state = blind.init(jnp.float64)
    for k in (0, 10, 20):
        _, state, _ = blind.step(jnp.asarray(k, jnp.int32), X0, state)
    assert int(state.rejected) == 2


def test_float32_keeps_its_dtype(plants):
    ctrl = _controller(plants)
    ctrl32 = jax.tree.map(
        lambda x: x.astype(jnp.float32) if eqx.is_inexact_array(x) else x, ctrl
    )
    plant32 = BEFORE.astype(jnp.float32)
    r = jc.rollout_plant(
        plant32, ctrl32, X0.astype(jnp.float32), 100, jnp.float32(DT),
        integrator=jc.Integrator.fixed_step(),
    )  # fmt: skip
    assert r.states.dtype == r.records.dtype == jnp.float32
    r64 = jc.rollout_plant(BEFORE, ctrl, X0, 100, DT,
                           integrator=jc.Integrator.fixed_step())  # fmt: skip
    np.testing.assert_allclose(r.cost, r64.cost, rtol=1e-3)


def test_vmap_and_gradient_in_forgetting_and_weights(plants):
    x0s = jnp.stack([X0, -X0, 0.5 * X0])
    plant = Switched(BEFORE, AFTER, 0.5)
    integ = jc.Integrator.fixed_step()
    a1, b1, _, _ = plants
    k0, _ = _dlqr(a1, b1)

    def mean_cost(params):
        lam, log_q = params
        ctrl = jc.AdaptiveLQR.from_model(
            a1, b1, k0, jnp.exp(log_q) * Q, R, forgetting=lam, p0=1.0, dither=0.05,
            key=jax.random.key(2), redesign_every=20,
        )  # fmt: skip
        runs = jc.closed_loop_runs(ctrl, jc.Scenarios(x0s, plant), 150, dt=DT,
                                   integrator=integ)  # fmt: skip
        return jnp.mean(runs.cost)

    p = (jnp.asarray(0.97), jnp.asarray(0.3))
    g = jax.jit(jax.grad(mean_cost))(p)
    # Both parameters matter (the redesigns were made and used).
    assert abs(float(g[0])) > 1e-6 and abs(float(g[1])) > 1e-6
    h = 1e-6
    for i in range(2):
        e = [0.0, 0.0]
        e[i] = h
        up = mean_cost((p[0] + e[0], p[1] + e[1]))
        down = mean_cost((p[0] - e[0], p[1] - e[1]))
        np.testing.assert_allclose(g[i], (up - down) / (2 * h), rtol=1e-4)


def test_bad_adaptive_arguments(plants):
    a1, b1, _, _ = plants
    k0, _ = _dlqr(a1, b1)
    with pytest.raises(ValueError, match="theta0 must have shape"):
        jc.AdaptiveLQR(np.zeros((5, 4)), k0, Q, R)
    with pytest.raises(ValueError, match="R must have shape"):
        jc.AdaptiveLQR.from_model(a1, b1, k0, Q, np.eye(3))
    with pytest.raises(ValueError, match="redesign_every"):
        jc.AdaptiveLQR.from_model(a1, b1, k0, Q, R, redesign_every=0)
    with pytest.raises(ValueError, match="forgetting"):
        jc.AdaptiveLQR.from_model(a1, b1, k0, Q, R, forgetting=1.5)
    with pytest.raises(ValueError, match="forgetting_mode"):
        jc.AdaptiveLQR.from_model(a1, b1, k0, Q, R, forgetting_mode="sometimes")
    with pytest.raises(ValueError, match="needs a key"):
        jc.AdaptiveLQR.from_model(a1, b1, k0, Q, R, dither=0.1)



@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), scale=st.floats(0.3, 3.0))
def test_newton_dare_from_a_nearby_design_equals_scipy(seed, scale):
    """Random 3-state, 1-input problems, warm-started from the DLQR gain of a
    perturbed plant: when that gain stabilises, Newton's steps reach SciPy's DARE;
    when the result is accepted it is SciPy's."""
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(3, 3))
    a = scale * a / np.max(np.abs(np.linalg.eigvals(a)))
    b = rng.normal(size=(3, 1))
    q, r = np.eye(3), np.array([[0.5]])
    a_near = a + 0.02 * rng.normal(size=(3, 3))
    try:
        x_ref = scipy.linalg.solve_discrete_are(a, b, q, r)
        x_near = scipy.linalg.solve_discrete_are(a_near, b, q, r)
    except (np.linalg.LinAlgError, ValueError):
        return
    k_ref = np.linalg.solve(r + b.T @ x_ref @ b, b.T @ x_ref @ a)
    k0 = np.linalg.solve(r + b.T @ x_near @ b, b.T @ x_near @ a_near)
    if np.max(np.abs(np.linalg.eigvals(a - b @ k0))) >= 0.97:
        return  # not stabilising, or too slow for the default doubling
    k, x, ok, converged = _newton(a, b, q, r, k0, steps=6)
    assert bool(ok) and bool(converged)
    np.testing.assert_allclose(k, k_ref, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(x, x_ref, rtol=1e-7, atol=1e-9)


def test_the_adaptive_studys_scenario_sets_are_their_own_draws():
    # `_scenarios` takes the first rows of one fixed-size draw, so that every set
    # size shares one compiled program; under JAX's default (partitionable) random
    # numbers that is, bit for bit, a draw of the set's own size, and each row's
    # plant changes as its change's name says.
    from jaxcmsd.paper import _adaptive_study as ads, _constants as c

    if not jax.config.jax_threefry_partitionable:  # pragma: no cover
        pytest.skip("the bit-for-bit claim holds under partitionable threefry only")
    names = ["m2 doubled", "k1 30 % weaker", "m2 doubled"]
    key = jax.random.key(5)
    sc = ads._scenarios(names, key, 40, jnp.float64)
    k_x0, k_w = jax.random.split(key)
    extent = c.ADAPTIVE_X0_EXTENT
    np.testing.assert_array_equal(
        sc.x0s, jax.random.uniform(k_x0, (3, 4), jnp.float64, -extent, extent)
    )
    w = c.ADAPTIVE_DISTURBANCE_STD * jax.random.normal(k_w, (3, 40, 2), jnp.float64)
    np.testing.assert_array_equal(sc.plant.disturbance.values, w)
    before = CMSDParams.paper(c.CONTROL_CONVENTION)
    after = sc.plant.system.after
    for i, name in enumerate(names):
        field, factor = c.ADAPTIVE_CHANGES[name]
        for f in ("m1", "m2", "k1", "k2"):
            expected = getattr(before, f) * (factor if f == field else 1.0)
            assert float(getattr(after, f)[i]) == pytest.approx(expected, rel=1e-15)
    assert sc.size == 3 and sc.per_scenario_plant


def test_the_adaptive_studys_tuning_gradient_matches_finite_differences():
    # The gradient `reproduce` tunes with: forward mode through the paper's
    # adaptive law (directional forgetting, dither and design weights as
    # parameters), RLS, the Newton DARE and the plant, on the study's own
    # scenarios (both changes; 1100 samples, the change at sample 1000).
    from jaxcmsd.paper import _adaptive_study as ads

    sc = ads._mixed(2, jax.random.key(3), 1100, jnp.float64)
    p0 = ads.initial_tuning_parameters(jnp.float64)
    value, grad = ads._value_and_grad(p0, sc)
    objective = eqx.filter_jit(ads._tuning_objective)
    np.testing.assert_allclose(value, objective(p0, sc), rtol=1e-12)
    flat_grad, _ = jax.flatten_util.ravel_pytree(grad)  # log_1m_lam, log_dither, Q, R
    flat_p, unravel = jax.flatten_util.ravel_pytree(p0)
    assert flat_grad.shape == (8,) and np.all(np.isfinite(flat_grad))
    # Every parameter matters: forgetting, dither, the four Q and two R weights.
    assert np.all(np.abs(np.asarray(flat_grad)) > 1e-8 * abs(float(value)))
    h = 1e-4  # central differences: the objective is smooth here (no refusals)
    for v in (np.eye(8)[0], np.eye(8)[1], np.eye(8)[7],
              np.random.default_rng(0).normal(size=8)):  # fmt: skip
        v = jnp.asarray(v / np.linalg.norm(v))
        up = objective(unravel(flat_p + h * v), sc)
        down = objective(unravel(flat_p - h * v), sc)
        # atol: the objective (~1e-3) is rounded to ~1e-16 by 1100 samples, its
        # difference quotient to ~1e-12 (the forgetting factor's gradient is 2e-8).
        np.testing.assert_allclose(flat_grad @ v, (up - down) / (2 * h), rtol=1e-5,
                                   atol=2e-12)  # fmt: skip
