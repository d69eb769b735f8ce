"""The system interface: shipped systems against independent NumPy right-hand sides
and SciPy, `ODESystem`, named parameters, batches of systems, and bad systems."""

import equinox as eqx
import hypothesis.strategies as hst
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import (
    chain_rhs_numpy,
    cmsd_rhs_numpy,
    duffing_rhs_numpy,
    params_dict,
    pendulum_rhs_numpy,
    scipy_closed_loop_rhs,
)
from hypothesis import given, settings
from scipy.linalg import expm as scipy_expm

import jaxcmsd as jc
from jaxcmsd.systems import CMSDParams, Duffing, MassSpringChain, Pendulum

CHAIN_AS_CMSD = MassSpringChain(
    2, masses=(1.0, 2.0), stiffness=(0.4, 1.0), cubic=(1 / 6, 0.1), damping=(0.1, 0.2)
)


def _numpy_rhs(system):
    """An independent NumPy right-hand side for each shipped system."""
    if isinstance(system, CMSDParams):
        p = params_dict(system)
        return lambda y, u: cmsd_rhs_numpy(p, y, u)
    if isinstance(system, Duffing):
        return duffing_rhs_numpy(*(float(v) for v in (system.m, system.c, system.k,
                                                      system.alpha)))  # fmt: skip
    if isinstance(system, Pendulum):
        return pendulum_rhs_numpy(*(float(v) for v in (system.m, system.l, system.g,
                                                       system.b)))  # fmt: skip
    arrays = (system.masses, system.stiffness, system.cubic, system.damping)
    return chain_rhs_numpy(*(np.asarray(a) for a in arrays))


SYSTEMS = {
    "cmsd": CMSDParams(),
    "duffing": Duffing(),
    "softening duffing": Duffing(alpha=-0.3),
    "pendulum": Pendulum(),
    "chain3": MassSpringChain(3, masses=(1.0, 0.5, 2.0), cubic=(0.1, -0.2, 0.3)),
}


@pytest.mark.parametrize("name", list(SYSTEMS))
def test_vector_fields_match_independent_numpy(name):
    system = SYSTEMS[name]
    rhs = _numpy_rhs(system)
    rng = np.random.default_rng(0)
    for _ in range(5):
        x = rng.normal(size=system.n_states)
        u = rng.normal(size=system.n_inputs)
        np.testing.assert_allclose(
            system.vector_field(0.0, jnp.asarray(x), jnp.asarray(u)), rhs(x, u),
            rtol=1e-13, atol=1e-14,
        )  # fmt: skip
    assert len(system.state_names) == system.n_states
    assert len(system.input_names) == system.n_inputs


def test_chain_of_two_is_the_paper_cmsd():
    assert (CHAIN_AS_CMSD.n_states, CHAIN_AS_CMSD.n_inputs) == (4, 2)
    rng = np.random.default_rng(1)
    for _ in range(10):
        x, u = jnp.asarray(rng.normal(size=4)), jnp.asarray(rng.normal(size=2))
        np.testing.assert_allclose(
            CHAIN_AS_CMSD.vector_field(0.0, x, u),
            CMSDParams().vector_field(0.0, x, u),
            rtol=1e-14, atol=1e-15,
        )  # fmt: skip
    u = jnp.asarray(np.random.default_rng(2).uniform(-0.3, 0.3, (200, 2)))
    x0 = jnp.array([0.7, 0.0, 0.1, 0.0])
    np.testing.assert_allclose(
        jc.simulate_plant(CHAIN_AS_CMSD, x0, u, 0.01),
        jc.simulate_plant(CMSDParams(), x0, u, 0.01),
        rtol=1e-11, atol=1e-13,
    )  # fmt: skip


def test_forced_subset_of_a_chain():
    chain = MassSpringChain(3, forced=(2,))
    assert chain.n_inputs == 1 and chain.input_names == ("u3",)
    dx = chain.vector_field(0.0, jnp.zeros(6), jnp.array([2.0]))
    np.testing.assert_allclose(dx, [0, 0, 0, 0, 0, 2.0])
    with pytest.raises(ValueError, match="forced must be distinct mass indices"):
        MassSpringChain(3, forced=(3,))
    with pytest.raises(ValueError, match=r"masses must be a scalar or of shape \(3,\)"):
        MassSpringChain(3, masses=(1.0, 2.0))
    with pytest.raises(ValueError, match="n_masses must be a positive int"):
        MassSpringChain(0)


@pytest.mark.parametrize("name", ["cmsd", "duffing", "pendulum", "chain3"])
def test_linearise_and_discretise_against_finite_differences_and_scipy(name):
    system = SYSTEMS[name]
    n, m = system.n_states, system.n_inputs
    a, b = system.linearise()
    rhs = _numpy_rhs(system)
    eps = 1e-6
    fd_a = np.stack(
        [(rhs(eps * e, np.zeros(m)) - rhs(-eps * e, np.zeros(m))) / (2 * eps)
         for e in np.eye(n)], axis=1,
    )  # fmt: skip
    fd_b = np.stack(
        [(rhs(np.zeros(n), eps * e) - rhs(np.zeros(n), -eps * e)) / (2 * eps)
         for e in np.eye(m)], axis=1,
    )  # fmt: skip
    np.testing.assert_allclose(a, fd_a, atol=1e-8)
    np.testing.assert_allclose(b, fd_b, atol=1e-8)
    ad, bd = system.discretise(0.05)
    block = np.zeros((n + m, n + m))
    block[:n, :n], block[:n, n:] = a, b
    e = scipy_expm(block * 0.05)
    np.testing.assert_allclose(ad, e[:n, :n], rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(bd, e[:n, n:], rtol=1e-12, atol=1e-14)
    if name == "cmsd":
        ref_a, ref_b = jc.linearised_plant(system)
        np.testing.assert_allclose(a, ref_a, rtol=1e-15)
        np.testing.assert_allclose(b, ref_b, rtol=1e-15)


class _Switching(jc.AbstractSystem):
    """A spring whose vector field branches on a parameter in Python, and a gain
    held in a plain object: neither traceable by `jax.jit`, both fine eagerly."""

    k: jax.Array
    cfg: object
    n_states: int = 2
    n_inputs: int = 1

    def vector_field(self, t, x, u):
        if self.k > 0:
            return jnp.stack([x[1], -self.k * x[0] - self.cfg.damping * x[1] + u[0]])
        return jnp.stack([x[1], u[0]])


def test_linearise_compiles_once_and_still_takes_an_eager_only_vector_field(caplog):
    # `linearise` is one compiled program (a Python `t` passed as an array: no
    # compile per time), and falls back to eager differentiation for a vector field
    # that needs concrete values.
    import types

    a, b = _Switching(jnp.asarray(2.0), types.SimpleNamespace(damping=0.5)).linearise()
    np.testing.assert_array_equal(a, [[0.0, 1.0], [-2.0, -0.5]])
    np.testing.assert_array_equal(b, [[0.0], [1.0]])
    cmsd = SYSTEMS["cmsd"]
    first = cmsd.linearise(t=0.25)
    caplog.clear()
    with jax.log_compiles(True), caplog.at_level("WARNING"):
        for t in (0.5, 1.0, 2.0):
            np.testing.assert_array_equal(cmsd.linearise(t=t)[0], first[0])
    assert [r for r in caplog.records if "_jacobians" in r.getMessage()] == []


def test_simulate_any_system_matches_scipy_and_keeps_float32():
    system = SYSTEMS["chain3"]
    u = np.random.default_rng(3).uniform(-0.5, 0.5, (60, 3))
    x0 = np.array([0.3, 0.0, -0.2, 0.1, 0.4, 0.0])
    states = jc.simulate_plant(system, jnp.asarray(x0), jnp.asarray(u), 0.05)
    rhs = _numpy_rhs(system)
    it = iter(u)
    ref, _ = scipy_closed_loop_rhs(rhs, lambda x: next(it), x0, 60, 0.05)
    np.testing.assert_allclose(states, ref, atol=1e-9)
    s32 = jc.simulate_plant(
        system, jnp.asarray(x0, jnp.float32), jnp.asarray(u, jnp.float32), 0.05
    )
    assert s32.dtype == jnp.float32
    np.testing.assert_allclose(s32, ref, atol=2e-5)


def _spring(t, x, u, p):
    return jnp.stack([x[1], -p["k"] * x[0] - p["c"] * x[1] + u[0]])


def test_ode_system_is_differentiable_and_vmappable_in_its_params():
    system = jc.ODESystem(
        _spring, 2, 1, {"k": 2.0, "c": 0.3}, names=(("q", "p"), ("f",))
    )
    assert system.state_names == ("q", "p") and system.input_names == ("f",)
    x0, u = jnp.array([1.0, 0.0]), jnp.zeros((40, 1))

    def final_position(k):
        sys = jc.replace_params(system, {"params.k": k})
        return jc.simulate_plant(sys, x0, u, 0.05)[-1, 0]

    g = jax.grad(final_position)(2.0)
    fd = (final_position(2.0 + 1e-6) - final_position(2.0 - 1e-6)) / 2e-6
    np.testing.assert_allclose(g, fd, rtol=1e-6)
    ks = jnp.array([1.0, 2.0, 4.0])
    batch = jax.vmap(final_position)(ks)
    np.testing.assert_allclose(batch, [final_position(k) for k in ks], rtol=1e-12)
    assert jc.get_param(system, "params.c") == 0.3
    with pytest.raises(ValueError, match="ODESystem has no parameter 'params.mass'"):
        jc.replace_params(system, {"params.mass": 1.0})
    with pytest.raises(ValueError, match="n_states must be a positive int"):
        jc.ODESystem(_spring, 0, 1, {})


def test_a_system_defined_in_a_few_lines():
    class Oscillator(jc.AbstractSystem):
        k: float = 1.0
        n_states = 2
        n_inputs = 1

        def vector_field(self, t, x, u):
            return jnp.stack([x[1], -self.k * x[0] + u[0]])

    osc = Oscillator(k=4.0)
    states = jc.simulate_plant(osc, jnp.array([1.0, 0.0]), jnp.zeros((100, 1)), 0.01)
    np.testing.assert_allclose(states[:, 0], np.cos(2.0 * 0.01 * np.arange(101)),
                               atol=1e-9)  # fmt: skip
    assert osc.state_names == ("x0", "x1")
    a, b = osc.linearise()
    np.testing.assert_allclose(a, [[0, 1], [-4, 0]])
    np.testing.assert_allclose(b, [[0], [1]])


def test_bad_systems_and_bad_parameters_are_clear_errors():
    class Wrong(jc.AbstractSystem):
        n_states = 3
        n_inputs = 1

        def vector_field(self, t, x, u):
            return x[:2]

    with pytest.raises(
        ValueError, match=r"Wrong.vector_field must return shape \(3,\)"
    ):
        jc.simulate_plant(Wrong(), jnp.zeros(3), jnp.zeros((5, 1)), 0.1)
    with pytest.raises(ValueError, match=r"u must have shape \(N, 1\)"):
        jc.simulate_plant(Duffing(), jnp.zeros(2), jnp.zeros((5, 2)), 0.1)
    with pytest.raises(Exception, match="parameters must be finite"):
        jc.simulate_plant(Duffing(k=jnp.nan), jnp.zeros(2), jnp.zeros((5, 1)), 0.1)
    with pytest.raises(Exception, match="masses must be positive"):
        jc.simulate_plant(MassSpringChain(2, masses=(1.0, -1.0)), jnp.zeros(4),
                          jnp.zeros((5, 2)), 0.1)  # fmt: skip
    with pytest.raises(ValueError, match="system must be a jaxcmsd.AbstractSystem"):
        jc.rollout_plant(object(), lambda x: x, jnp.zeros(2), 5, 0.1)


def test_batches_of_any_system_and_sampled_parameters(key):
    chain = MassSpringChain(3)
    plants = jc.sample_params(key, 6, chain, 0.3, fields=("stiffness", "masses"))
    assert plants.stiffness.shape == (6, 3) and plants.cubic.shape == (6, 3)
    ratio = np.asarray(plants.stiffness) / np.asarray(chain.stiffness)
    assert np.all((ratio >= 0.7) & (ratio <= 1.3)) and np.ptp(ratio) > 0.1
    np.testing.assert_array_equal(
        plants.damping, np.broadcast_to(chain.damping, (6, 3))
    )
    x0s = jnp.zeros((6, 6)).at[:, 0].set(0.5)
    batched = jc.Scenarios(x0s, plants)
    assert (
        batched.per_scenario_plant and not jc.Scenarios(x0s, chain).per_scenario_plant
    )
    ctrl = jc.LinearController(jnp.zeros((3, 6)))
    runs = jc.closed_loop_runs(ctrl, batched, 20, dt=0.05)
    for i in (0, 5):
        one = jax.tree.map(lambda p: p[i], plants)
        ref = jc.rollout_plant(one, ctrl, x0s[i], 20, 0.05)
        np.testing.assert_allclose(runs.states[i], ref.states, rtol=1e-12, atol=1e-14)
    with pytest.raises(ValueError, match="leading axis B = 4"):
        jc.Scenarios(x0s[:4], plants)
    with pytest.raises(ValueError, match="MassSpringChain has no parameter 'spring'"):
        jc.sample_params(key, 2, chain, fields=("spring",))


@settings(max_examples=25, deadline=None)
@given(
    n_masses=hst.integers(1, 5),
    seed=hst.integers(0, 2**31 - 1),
)
def test_chain_vector_field_matches_numpy_for_random_chains(n_masses, seed):
    rng = np.random.default_rng(seed)
    masses = rng.uniform(0.1, 3.0, n_masses)
    k, mu, d = (rng.normal(size=n_masses) for _ in range(3))
    chain = MassSpringChain(n_masses, masses, k, mu, d)
    x, u = rng.normal(size=2 * n_masses), rng.normal(size=n_masses)
    np.testing.assert_allclose(
        chain.vector_field(0.0, jnp.asarray(x), jnp.asarray(u)),
        chain_rhs_numpy(masses, k, mu, d)(x, u),
        rtol=1e-12, atol=1e-12,
    )  # fmt: skip


def test_systems_are_pytrees_with_static_dimensions():
    chain = MassSpringChain(4)
    leaves, tree = jax.tree.flatten(chain)
    assert len(leaves) == 4  # masses, stiffness, cubic, damping
    rebuilt = jax.tree.unflatten(tree, leaves)
    assert rebuilt.n_states == 8 and rebuilt.forced == (0, 1, 2, 3)
    assert eqx.tree_equal(rebuilt, chain)


def test_chain_with_some_masses_forced_matches_numpy():
    chain = MassSpringChain(4, masses=(1.0, 2.0, 0.5, 1.5), cubic=0.2, forced=(3, 1))
    rhs = chain_rhs_numpy(*(np.asarray(a) for a in (chain.masses, chain.stiffness,
                                                    chain.cubic, chain.damping)),
                          forced=(3, 1))  # fmt: skip
    rng = np.random.default_rng(4)
    for _ in range(5):
        x, u = rng.normal(size=8), rng.normal(size=2)
        np.testing.assert_allclose(
            chain.vector_field(0.0, jnp.asarray(x), jnp.asarray(u)), rhs(x, u),
            rtol=1e-13, atol=1e-14,
        )  # fmt: skip


class _Clock(jc.AbstractSystem):
    """dx/dt = cos(t) + u: a time-varying system, x(t) = sin(t) from 0."""

    n_states = 1
    n_inputs = 1

    def vector_field(self, t, x, u):
        return jnp.cos(t) + u


def test_time_varying_systems_see_the_true_time():
    ts = 0.1 * np.arange(31)
    zoh = jc.simulate_plant(_Clock(), jnp.zeros(1), jnp.zeros((30, 1)), 0.1)
    np.testing.assert_allclose(zoh[:, 0], np.sin(ts), atol=1e-10)
    fixed = jc.simulate_plant(_Clock(), jnp.zeros(1), jnp.zeros((30, 1)), 0.1,
                              integrator=jc.Integrator.fixed_step())  # fmt: skip
    np.testing.assert_allclose(fixed[:, 0], np.sin(ts), atol=1e-7)
    cont = jc.simulate_plant(_Clock(), jnp.zeros(1), lambda t: jnp.zeros(1),
                             ts=jnp.asarray(ts))  # fmt: skip
    np.testing.assert_allclose(cont[:, 0], np.sin(ts), atol=1e-10)
    with pytest.raises(ValueError, match="continuous-forcing form .* adaptive"):
        jc.simulate_plant(
            _Clock(), jnp.zeros(1), lambda t: jnp.zeros(1), ts=jnp.asarray(ts),
            integrator=jc.Integrator.fixed_step(),
        )  # fmt: skip


def test_ambiguous_batches_must_be_said_and_then_run_per_scenario(key):
    # A vector field that broadcasts, with B equal to the state dimension: both
    # readings of k of shape (2,) fit, so Scenarios asks instead of guessing.
    decay = jc.ODESystem(lambda t, x, u, p: -p["k"] * x + u[0], 2, 1, {"k": 1.0})
    plants = jc.sample_params(key, 2, decay, 0.5)  # default: every float, params.k
    assert plants.params["k"].shape == (2,) and np.ptp(plants.params["k"]) > 0
    x0s = jnp.ones((2, 2))
    with pytest.raises(ValueError, match="per_scenario_plant=True or False"):
        jc.Scenarios(x0s, plants)
    runs = jc.closed_loop_runs(
        jc.LinearController(jnp.zeros((1, 2))),
        jc.Scenarios(x0s, plants, per_scenario_plant=True), 10, dt=0.1,
    )  # fmt: skip
    expected = np.exp(-np.asarray(plants.params["k"]) * 1.0)
    np.testing.assert_allclose(runs.states[:, -1, 0], expected, rtol=1e-9)
    with pytest.raises(ValueError, match="is not one plant per scenario"):
        jc.Scenarios(jnp.ones((3, 2)), plants, per_scenario_plant=True)
    # Read as one plant, k is a decay rate per state (the vector field broadcasts).
    one = jc.Scenarios(jnp.ones((3, 2)), plants, per_scenario_plant=False)
    assert not one.per_scenario_plant


def test_dimensions_as_fields_and_static_fields_are_handled():
    class Annotated(jc.AbstractSystem):
        k: float = 1.0
        n_states: int = 1
        n_inputs: int = 1

        def vector_field(self, t, x, u):
            return -self.k * x + u

    sys = Annotated()
    np.testing.assert_allclose(
        jc.simulate_plant(sys, jnp.ones(1), jnp.zeros((10, 1)), 0.1)[-1], np.exp(-1.0),
        rtol=1e-9,
    )  # fmt: skip
    plants = jc.sample_params(jax.random.key(0), 3, sys, 0.3)
    assert plants.n_states == 1 and plants.k.shape == (3,)
    res = jc.sweep(jc.LinearController(jnp.zeros((1, 1))),
                   jc.Scenarios(jnp.ones((3, 1)), plants), 10, dt=0.1)  # fmt: skip
    np.testing.assert_allclose(res.final_states[:, 0], np.exp(-np.asarray(plants.k)),
                               rtol=1e-9)  # fmt: skip
    with pytest.raises(ValueError, match="MassSpringChain.n_masses cannot be replaced"):
        jc.replace_params(MassSpringChain(2), {"n_masses": 3})
    with pytest.raises(ValueError, match="must be a positive Python int"):
        jc.simulate_plant(Annotated(n_states=jnp.asarray(1)), jnp.ones(1),
                          jnp.zeros((2, 1)), 0.1)  # fmt: skip


def test_initial_state_boxes_of_any_dimension(key):
    grid = jc.initial_state_grid((1.0, 2.0, 3.0), 3, n_states=6, coords=(0, 2, 5))
    assert grid.shape == (27, 6)
    np.testing.assert_array_equal(grid[:, [1, 3, 4]], 0.0)
    for col, e in zip((0, 2, 5), (1.0, 2.0, 3.0)):
        np.testing.assert_allclose(np.unique(grid[:, col]), [-e, 0.0, e])
    samples = jc.sample_initial_states(key, 500, (0.5, 4.0), n_states=3, coords=(2, 0))
    assert samples.shape == (500, 3) and np.all(samples[:, 1] == 0)
    assert np.abs(samples[:, 2]).max() <= 0.5 < 2 * np.abs(samples[:, 2]).max()
    assert np.abs(samples[:, 0]).max() <= 4.0 < 2 * np.abs(samples[:, 0]).max()
    every = jc.sample_initial_states(key, 10, 1.0, n_states=5, coords=None)
    assert np.all(every != 0)
    with pytest.raises(ValueError, match="coords must be distinct state indices"):
        jc.initial_state_grid(1.0, 3, n_states=2, coords=(0, 2))
    with pytest.raises(ValueError, match="extent must be positive and finite"):
        jc.sample_initial_states(key, 3, (1.0, -1.0), n_states=2, coords=(0, 1))
