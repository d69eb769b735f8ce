"""Bad input raises clear errors; failed runs get a status, also under vmap."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcmsd as jc

DT = 0.01
U = jc.paper_input(50, DT)
X0 = jnp.array([0.7, 0.0, 0.1, 0.0])
P = jc.CMSDParams()
# Under plain jax.jit an eqx.error_if surfaces as a JaxRuntimeError with our message.
RUNTIME_ERRORS = (eqx.EquinoxRuntimeError, jax.errors.JaxRuntimeError)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(x0=jnp.zeros(3)), r"x0 must have shape \(4,\), got \(3,\)"),
        (dict(x0=jnp.zeros((2, 4))), r"x0 must have shape \(4,\), got \(2, 4\)"),
        (dict(u=jnp.zeros((50, 3))), r"u must have shape \(N, 2\), got \(50, 3\)"),
        (dict(u=jnp.zeros(50)), r"u must have shape \(N, 2\), got \(50,\)"),
        (dict(dt=None), "dt .* is required"),
        (dict(dt=0.0), "dt must be positive and finite, got 0.0"),
        (dict(dt=float("inf")), "dt must be positive and finite, got inf"),
        (dict(dt=-0.01), "dt must be positive"),
        (dict(dt=jnp.ones(2)), "dt must be a scalar"),
        (dict(params="not params"), "system must be a jaxcmsd.AbstractSystem"),
    ],
)
def test_shape_and_argument_errors_at_trace_time(kwargs, match):
    args = dict(params=P, x0=X0, u=U, dt=DT) | kwargs
    with pytest.raises(ValueError, match=match):
        jc.simulate_plant(args["params"], args["x0"], args["u"], args["dt"])


def test_continuous_form_argument_errors():
    def u_fn(t):
        return jnp.zeros(2)

    with pytest.raises(ValueError, match="ts .* is required"):
        jc.simulate_plant(P, X0, u_fn)
    with pytest.raises(ValueError, match="dt must be omitted"):
        jc.simulate_plant(P, X0, u_fn, DT, ts=jnp.linspace(0, 1, 3))
    with pytest.raises(ValueError, match="ts is only for a callable"):
        jc.simulate_plant(P, X0, U, DT, ts=jnp.linspace(0, 1, 3))
    with pytest.raises(ValueError, match=r"u\(t\) must return shape \(2,\)"):
        jc.simulate_plant(P, X0, lambda t: jnp.zeros(3), ts=jnp.linspace(0, 1, 3))
    # Concrete times are checked before the run is compiled (issue 37).
    with pytest.raises(ValueError, match=r"strictly increasing, got ts\[2\] = 0.5"):
        jc.simulate_plant(P, X0, u_fn, ts=jnp.array([0.0, 1.0, 0.5]))


_bad_x0 = X0.at[1].set(jnp.nan)
_bad_u = U.at[7, 1].set(jnp.inf)


@pytest.mark.parametrize(
    "params, x0, u, dt, match",
    [
        (P, _bad_x0, U, DT, "x0 must be finite"),
        (P, X0, _bad_u, DT, "u must be finite"),
        (jc.CMSDParams(k2=jnp.nan), X0, U, DT, r"CMSDParams.k2 must be finite"),
        (jc.CMSDParams(m1=-1.0), X0, U, DT, r"CMSDParams.m1 must be positive"),
        (P, X0, U, jnp.asarray(-DT), "dt must be positive"),
    ],
)
def test_value_errors_at_run_time_under_jit(params, x0, u, dt, match):
    run = jax.jit(lambda p, x, v, h: jc.simulate_plant(p, x, v, h))
    with pytest.raises(RUNTIME_ERRORS, match=match):
        jax.block_until_ready(run(params, x0, u, dt))


def test_value_errors_under_vmap_name_the_argument():
    x0s = jnp.stack([X0, _bad_x0])
    with pytest.raises(eqx.EquinoxRuntimeError, match="x0 must be finite"):
        jax.block_until_ready(jax.vmap(lambda x: jc.simulate_plant(P, x, U, DT))(x0s))


# Far beyond the top of spring 1's potential (|x1| ~ 1.55 m) and moving outward: the
# softening spring throws the mass out of the escape box within the 0.5 s run.
ESCAPING_X0 = jnp.array([5.0, 20.0, 0.0, 0.0])


def test_escape_raises_without_status():
    with pytest.raises(eqx.EquinoxRuntimeError, match="escape box"):
        jax.block_until_ready(jc.simulate_plant(P, ESCAPING_X0, U, DT))


def test_escape_is_a_status_and_does_not_abort_the_batch():
    x0s = jnp.stack([X0, ESCAPING_X0, 0.1 * X0])
    states, status = jax.vmap(
        lambda x: jc.simulate_plant(P, x, U, DT, return_status=True)
    )(x0s)
    np.testing.assert_array_equal(status, [jc.SUCCESS, jc.ESCAPED, jc.SUCCESS])
    assert np.all(np.isfinite(states))
    # The healthy members are exactly what they are alone.
    np.testing.assert_allclose(states[0], jc.simulate_plant(P, X0, U, DT), rtol=1e-13)
    # The escaped member is held at its last good sample, inside the escape box.
    assert np.max(np.abs(states[1])) <= 1e3
    np.testing.assert_array_equal(states[1, -1], states[1, -2])
    assert list(jc.status_name(status)) == ["success", "escaped", "success"]


def test_solver_failure_is_a_status():
    # One step per interval cannot meet the tolerance on a violent transient.
    states, status = jc.simulate_plant(
        P, jnp.array([1.5, 30.0, -1.5, -30.0]), U, DT, max_steps=1, return_status=True
    )
    assert int(status) == jc.SOLVER_FAILED
    assert jc.status_name(status) == "solver_failed"
    assert np.all(np.isfinite(states))
    with pytest.raises(eqx.EquinoxRuntimeError, match="solver failed"):
        jax.block_until_ready(
            jc.simulate_plant(
                P, jnp.array([1.5, 30.0, -1.5, -30.0]), U, DT, max_steps=1
            )
        )


def test_continuous_form_escape_is_a_status():
    ts = jnp.linspace(0.0, 10.0, 11)
    states, status = jc.simulate_plant(
        P, ESCAPING_X0, lambda t: jnp.zeros(2), ts=ts, return_status=True
    )
    assert int(status) == jc.ESCAPED
    assert np.all(np.isfinite(states))


def test_nonfinite_forcing_is_a_status_not_a_nan():
    ts = jnp.linspace(0.0, 1.0, 5)
    states, status = jc.simulate_plant(
        P, X0, lambda t: jnp.full(2, jnp.nan), ts=ts, return_status=True
    )
    assert int(status) != jc.SUCCESS
    assert np.all(np.isfinite(states))


def test_status_name_rejects_unknown_codes():
    assert jc.status_name(0) == "success"
    with pytest.raises(ValueError, match="unknown status"):
        jc.status_name(17)
