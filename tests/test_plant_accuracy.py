"""The plant against independent references: SciPy DOP853, the matrix exponential,
hand-written eq. (21), and JAX's own Jacobian."""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from helpers import cmsd_rhs_numpy, params_dict, scipy_continuous, scipy_zoh

import jaxcmsd as jc
from jaxcmsd._simulate import _explicit_rk_step

PAPER_X0 = np.array([0.7, 0.0, 0.1, 0.0])


@pytest.mark.parametrize("convention", ["printed", "table3"])
def test_paper_experiment_matches_scipy_dop853(convention):
    data = jc.paper_experiment(convention=convention)
    assert data.states.shape == (3001, 4)
    assert data.inputs.shape == (3000, 2)
    assert data.states.dtype == jnp.float64
    ref = scipy_zoh(jc.CMSDParams.paper(convention), PAPER_X0, data.inputs, 0.01)
    err = np.max(np.abs(np.asarray(data.states) - ref))
    assert err <= 1e-8, err
    # The experiment moves the masses by tenths of a metre: the check is not vacuous.
    assert np.ptp(ref[:, 2]) > 0.3


def test_conventions_differ_only_in_m2():
    printed, table3 = jc.CMSDParams.paper("printed"), jc.CMSDParams.paper("table3")
    assert printed == jc.CMSDParams()
    assert float(printed.m2) == 2.0 and float(table3.m2) == 0.5
    assert {k: v for k, v in params_dict(printed).items() if k != "m2"} == {
        k: v for k, v in params_dict(table3).items() if k != "m2"
    }
    with pytest.raises(ValueError, match="convention"):
        jc.CMSDParams.paper("neither")


def test_linear_plant_matches_exact_zoh_discretisation():
    params = jc.CMSDParams(mu1=0.0, mu2=0.0)
    a, b = (np.asarray(m) for m in jc.linearised_plant(params, jnp.float64))
    dt = 0.01
    # Van Loan's block exponential, computed by SciPy independently of jaxcmsd.
    blk = np.zeros((6, 6))
    blk[:4, :4], blk[:4, 4:] = a, b
    e = scipy.linalg.expm(blk * dt)
    ad, bd = e[:4, :4], e[:4, 4:]
    u = np.asarray(jc.paper_input(3000, dt))
    ref = [PAPER_X0]
    for k in range(3000):
        ref.append(ad @ ref[-1] + bd @ u[k])
    states = jc.simulate_plant(params, PAPER_X0, u, dt)
    assert np.max(np.abs(np.asarray(states) - np.array(ref))) <= 1e-10
    jad, jbd = jc.zoh_discretise(a, b, dt)
    np.testing.assert_allclose(jad, ad, rtol=0, atol=1e-13)
    np.testing.assert_allclose(jbd, bd, rtol=0, atol=1e-13)


def test_float32_runs_keeps_dtype_and_is_accurate():
    data64 = jc.paper_experiment()
    x32 = jnp.asarray(PAPER_X0, jnp.float32)
    states = jc.simulate_plant(
        jc.CMSDParams(), x32, data64.inputs.astype(jnp.float32), 0.01
    )
    assert states.dtype == jnp.float32
    # Documented float32 accuracy (README): a few 1e-7 over the paper's 30 s run.
    err = np.max(np.abs(np.asarray(states, np.float64) - np.asarray(data64.states)))
    assert err <= 5e-6, err
    assert jc.paper_experiment(dtype=jnp.float32).states.dtype == jnp.float32


def test_continuous_forcing_matches_scipy():
    # Forcing F cos(w t) on each mass, as in the plant's source (Fay & Graham 2003).
    def u_fn(t):
        return jnp.stack([0.3 * jnp.cos(0.8 * t), 0.2 * jnp.cos(1.3 * t)])

    ts = np.linspace(0.0, 20.0, 201)
    states = jc.simulate_plant(jc.CMSDParams(), PAPER_X0, u_fn, ts=ts)
    assert states.shape == (201, 4)
    ref = scipy_continuous(jc.CMSDParams(), PAPER_X0, lambda t: np.asarray(u_fn(t)), ts)
    assert np.max(np.abs(np.asarray(states) - ref)) <= 1e-8


def test_vector_field_matches_handwritten_eq21(key):
    k1, k2, k3 = jax.random.split(key, 3)
    values = jax.random.uniform(k1, (8,), minval=0.2, maxval=2.0)
    params = jc.CMSDParams(*values)
    x = jax.random.normal(k2, (4,))
    u = jax.random.normal(k3, (2,))
    got = jc.cmsd_vector_field(params, x, u)
    want = cmsd_rhs_numpy(params_dict(params), np.asarray(x), np.asarray(u))
    np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-13)


def test_linearisation_is_the_jacobian_at_the_origin():
    params = jc.CMSDParams.paper("table3")
    a, b = jc.linearised_plant(params, jnp.float64)
    ja = jax.jacobian(jc.cmsd_vector_field, argnums=1)(
        params, jnp.zeros(4), jnp.zeros(2)
    )
    jb = jax.jacobian(jc.cmsd_vector_field, argnums=2)(
        params, jnp.zeros(4), jnp.zeros(2)
    )
    np.testing.assert_allclose(a, ja, atol=1e-15)
    np.testing.assert_allclose(b, jb, atol=1e-15)


@pytest.mark.parametrize(
    "solver",
    [diffrax.Tsit5(), diffrax.Dopri8(), diffrax.Bosh3(), diffrax.Heun()],
    ids=lambda s: type(s).__name__,
)
def test_unrolled_fixed_step_is_diffraxs_step(solver):
    """One direct fixed step per sample with its stages unrolled (the default)
    against diffrax's own step (`unroll_stages=False`) and, in float64,
    `diffeqsolve`'s single step; each dtype kept."""
    u = np.asarray(jc.paper_input(100, 0.01))
    unrolled = jc.Integrator.fixed_step(solver)
    for dtype, tol in ((jnp.float64, 1e-14), (jnp.float32, 1e-6)):
        args = (jnp.asarray(PAPER_X0, dtype), jnp.asarray(u, dtype), dtype(0.01))
        ours = jc.simulate_plant(jc.CMSDParams(), *args, integrator=unrolled)
        assert ours.dtype == dtype
        refs = [unrolled.replace(unroll_stages=False)]
        if dtype == jnp.float64:
            refs.append(unrolled.replace(max_steps=2))  # diffeqsolve, one step
        for ref in refs:
            want = jc.simulate_plant(jc.CMSDParams(), *args, integrator=ref)
            np.testing.assert_allclose(ours, want, rtol=0, atol=tol)
    # The run moves: the comparison is not vacuous.
    assert np.ptp(np.asarray(ours[:, 0])) > 0.01


@pytest.mark.parametrize(
    "solver, evaluations",
    [
        (diffrax.Tsit5(), 6),
        (diffrax.Dopri5(), 6),
        (diffrax.Bosh3(), 3),
        (diffrax.Heun(), 2),
        (diffrax.Dopri8(), 13),
    ],
    ids=lambda s: type(s).__name__ if isinstance(s, diffrax.AbstractSolver) else "",
)
def test_unrolled_step_has_the_methods_order_and_skips_unweighted_stages(
    solver, evaluations
):
    """On y' = -y one step is exp(-h) to the method's order (its stability
    function is exp's Taylor polynomial there, a closed form); an FSAL method's last
    stage (weight zero) is not evaluated; float32 stays float32."""
    order = solver.order(None)
    errors = []
    for h in (0.2, 0.1):
        calls = []

        def field(t, y, args):
            calls.append(t)
            return -y

        y1 = _explicit_rk_step(solver.tableau, field, jnp.float64(h), jnp.ones(1), None)
        assert len(calls) == evaluations
        errors.append(abs(float(y1[0]) - np.exp(-h)))
        # The local error is C h^(p+1) with C <= 1/(p+1)! for these methods.
        assert errors[-1] <= h ** (order + 1), (h, float(y1[0]))
    # Halving h divides it by ~2^(p+1) (Dopri8's is at rounding already).
    if order < 8:
        assert 0.7 < errors[0] / errors[1] / 2 ** (order + 1) < 1.4, errors
    y32 = _explicit_rk_step(solver.tableau, lambda t, y, a: -y, jnp.float32(0.1),
                            jnp.ones(2, jnp.float32), None)  # fmt: skip
    assert y32.dtype == jnp.float32


class _CountingTsit5(diffrax.Tsit5):
    """A user's solver whose own `step` must be the one taken."""

    def step(self, *args, **kwargs):
        _CALLS.append("step")
        return super().step(*args, **kwargs)


_CALLS = []


def test_a_solver_with_its_own_step_keeps_it():
    _CALLS.clear()
    u = jnp.zeros((3, 2))
    own = jc.Integrator.fixed_step(_CountingTsit5())
    mine = jc.simulate_plant(jc.CMSDParams(), PAPER_X0, u, 0.01, integrator=own)
    assert _CALLS  # traced through the subclass's step, not the unrolled stages
    fixed = jc.Integrator.fixed_step()
    plain = jc.simulate_plant(jc.CMSDParams(), PAPER_X0, u, 0.01, integrator=fixed)
    np.testing.assert_allclose(mine, plain, rtol=0, atol=1e-15)
