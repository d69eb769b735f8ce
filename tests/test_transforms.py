"""jit, vmap and grad of the plant simulation."""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcmsd as jc
from jaxcmsd.paper import K1

N = 100
DT = 0.01
U = jc.paper_input(N, DT)
X0 = jnp.array([0.7, 0.0, 0.1, 0.0])
FIELDS = ("m1", "m2", "k1", "k2", "delta1", "delta2", "mu1", "mu2")


def test_jit_of_a_user_function_matches_eager():
    @jax.jit
    def final_x1(x0, u):
        return jc.simulate_plant(jc.CMSDParams(), x0, u, DT)[-1, 0]

    want = jc.simulate_plant(jc.CMSDParams(), X0, U, DT)[-1, 0]
    np.testing.assert_allclose(final_x1(X0, U), want, rtol=1e-14)


def test_vmap_over_initial_states_equals_a_loop(key):
    x0s = 0.5 * jax.random.normal(key, (5, 4))
    batched = jax.vmap(lambda x0: jc.simulate_plant(jc.CMSDParams(), x0, U, DT))(x0s)
    assert batched.shape == (5, N + 1, 4)
    for i in range(5):
        single = jc.simulate_plant(jc.CMSDParams(), x0s[i], U, DT)
        np.testing.assert_allclose(batched[i], single, rtol=1e-12, atol=1e-14)


def test_vmap_over_parameter_sets_equals_a_loop(key):
    scale = jax.random.uniform(key, (4, 8), minval=0.8, maxval=1.2)
    base = jnp.array([getattr(jc.CMSDParams(), f) for f in FIELDS])
    batch = jc.CMSDParams(*(scale * base).T)
    batched = jax.vmap(lambda p: jc.simulate_plant(p, X0, U, DT))(batch)
    for i in range(4):
        single = jc.simulate_plant(jc.CMSDParams(*(scale[i] * base)), X0, U, DT)
        np.testing.assert_allclose(batched[i], single, rtol=1e-12, atol=1e-14)


def _objective(params, x0, u):
    states = jc.simulate_plant(params, x0, u, DT)
    return jnp.sum(states[:, 0] ** 2 + 0.5 * states[:, 2] ** 2 + 0.1 * states[:, 3])


def _central_difference(f, x, eps):
    return (f(x + eps) - f(x - eps)) / (2 * eps)


_grads = jax.jit(jax.grad(_objective, argnums=(0, 1, 2)))


def test_grad_wrt_every_parameter_matches_finite_differences():
    params = jc.CMSDParams()
    g_params, _, _ = _grads(params, X0, U)
    for name in FIELDS:
        value = float(getattr(params, name))

        def f(v, name=name):
            return _objective(jc.CMSDParams(**{name: v}), X0, U)

        fd = _central_difference(f, value, 1e-6 * max(1.0, value))
        np.testing.assert_allclose(getattr(g_params, name), fd, rtol=1e-6, err_msg=name)


def test_grad_wrt_initial_state_and_inputs_matches_finite_differences():
    params = jc.CMSDParams()
    _, g_x0, g_u = _grads(params, X0, U)
    basis = jnp.eye(4)
    for i in range(4):
        fd = _central_difference(
            lambda s: _objective(params, X0 + s * basis[i], U), 0.0, 1e-6
        )
        np.testing.assert_allclose(g_x0[i], fd, rtol=1e-6)
    for k, c in [(0, 0), (37, 1), (N - 1, 0)]:
        e = jnp.zeros_like(U).at[k, c].set(1.0)
        fd = _central_difference(lambda s: _objective(params, X0, U + s * e), 0.0, 1e-6)
        np.testing.assert_allclose(g_u[k, c], fd, rtol=1e-5, atol=1e-9)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_grad_keeps_dtype(dtype):
    g = jax.grad(_objective, argnums=1)(
        jc.CMSDParams(), X0.astype(dtype), U.astype(dtype)
    )
    assert g.dtype == dtype
    assert np.all(np.isfinite(g))


_FORWARD = jc.Integrator.fixed_step().replace(adjoint=diffrax.ForwardMode())


def _closed_loop_cost(k1, integrator):
    """The paper's closed loop for 30 samples on the Table III plant, from two
    initial states: the mean cost, as a function of the gain."""
    plant = jc.CMSDParams.paper("table3")
    sc = jc.Scenarios(jnp.stack([X0, -0.5 * X0]), plant)
    runs = jc.closed_loop_runs(jc.LinearController(k1), sc, 30, dt=DT,
                               integrator=integrator)  # fmt: skip
    return jnp.mean(runs.cost)


def test_forward_mode_with_the_forward_adjoint_equals_reverse_mode_and_differences():
    """`jax.jacfwd` through a plant needs `adjoint=diffrax.ForwardMode()`; with it
    the gain's derivative equals reverse mode's (the default adjoint) and central
    differences."""
    k1 = jnp.asarray(K1)
    forward = jax.jacfwd(_closed_loop_cost)(k1, _FORWARD)
    reverse = jax.grad(_closed_loop_cost)(k1, jc.Integrator.fixed_step())
    np.testing.assert_allclose(forward, reverse, rtol=1e-10, atol=1e-12)
    e = np.zeros(k1.shape)
    e[0, 2] = 1.0
    diff = _central_difference(
        lambda h: _closed_loop_cost(k1 + h * e, _FORWARD), 0.0, 1e-6
    )
    np.testing.assert_allclose(forward[0, 2], diff, rtol=1e-6)
    # A direct fixed step with its stages unrolled (the default) differentiates
    # forwards with the default adjoint too.
    unrolled = jax.jacfwd(_closed_loop_cost)(k1, jc.Integrator.fixed_step())
    np.testing.assert_allclose(unrolled, reverse, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize(
    "entry", ["simulate_plant", "rollout_plant", "closed_loop_runs"]
)
def test_forward_mode_through_the_reverse_only_default_names_the_fix(entry):
    plant = jc.CMSDParams.paper("table3")
    k1 = jnp.asarray(K1)
    # diffrax's own fixed step (its stage loop is reverse-mode only), and below the
    # adaptive default.
    looped = jc.Integrator.fixed_step(unroll_stages=False)
    calls = {
        "simulate_plant": lambda s: jc.simulate_plant(
            plant, s * X0, U[:5], DT, integrator=looped)[-1, 0],
        "rollout_plant": lambda s: jc.rollout_plant(
            plant, jc.LinearController(s * k1), X0, 5, DT, integrator=looped).cost,
        "closed_loop_runs": lambda s: _closed_loop_cost(s * k1, None),
    }  # fmt: skip
    with pytest.raises(TypeError, match=entry) as info:
        jax.jacfwd(calls[entry])(1.0)
    message = str(info.value)
    assert "integrator" in message and "diffrax.ForwardMode()" in message
    assert "RecursiveCheckpointAdjoint" in message
    # JAX's own error is kept as the cause.
    assert "forward-mode autodiff" in str(info.value.__cause__)


@jax.custom_vjp
def _reverse_only(x):
    return x


_reverse_only.defvjp(lambda x: (x, None), lambda _, g: (g,))


def test_forward_mode_error_of_another_custom_vjp_is_not_blamed_on_the_integrator():
    """With a forward-capable adjoint, a reverse-only function in the controller
    keeps JAX's own message (the integrator is not at fault)."""
    plant = jc.CMSDParams.paper("table3")
    k1 = jnp.asarray(K1)

    def cost(s):
        ctrl = lambda x: -(s * k1) @ _reverse_only(x)  # noqa: E731
        return jc.rollout_plant(plant, ctrl, X0, 5, DT, integrator=_FORWARD).cost

    with pytest.raises(TypeError, match="custom_vjp") as info:
        jax.jacfwd(cost)(1.0)
    assert "rollout_plant" not in str(info.value)
    # Nor with the default adjoint when the fixed step's stages are unrolled (they
    # differentiate forwards): here too the controller is at fault.
    fixed = jc.Integrator.fixed_step()
    with pytest.raises(TypeError, match="custom_vjp") as info:
        jax.jacfwd(lambda s: jc.rollout_plant(
            plant, lambda x: -(s * k1) @ _reverse_only(x), X0, 5, DT,
            integrator=fixed).cost)(1.0)  # fmt: skip
    assert "rollout_plant" not in str(info.value)
