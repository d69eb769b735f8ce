"""The whole pipeline on systems other than the paper's, through public names only:
excite, identify at degree 3, design K1 + K2 + K3, sweep the region of attraction on
the true system, tune Q/R. Each stage is checked against an independent reference
(SciPy's DARE and DOP853, a held-out experiment), not only run."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
import scipy.linalg
from helpers import (
    chain_rhs_numpy,
    duffing_rhs_numpy,
    pendulum_rhs_numpy,
    scipy_closed_loop_rhs,
)

import jaxcmsd as jc
from jaxcmsd.systems import Duffing, MassSpringChain, Pendulum

FIXED = jc.Integrator.fixed_step()
DT = 0.05


class VanDerPol(jc.AbstractSystem):
    """Defined here, in a few lines: with mu < 0 its origin is stable, inside an
    unstable limit cycle beyond which oscillations grow without bound."""

    mu: float = -0.5
    n_states = 2
    n_inputs = 1

    def vector_field(self, t, x, u):
        return jnp.stack([x[1], self.mu * (1 - x[0] ** 2) * x[1] - x[0] + u[0]])


def _vdp_rhs(mu):
    return lambda y, u: np.array([y[1], mu * (1 - y[0] ** 2) * y[1] - y[0] + u[0]])


CHAIN = MassSpringChain(3, cubic=0.1)
SOFT = Duffing(alpha=-0.3)  # softening: the spring gives way beyond |x| ~ 1.8
CASES = {
    # system, independent NumPy rhs, excitation amplitude, ROA extent, coords, u_max
    "softening duffing": (SOFT, duffing_rhs_numpy(1.0, 0.2, 1.0, -0.3), 1.0, 3.0,
                          (0, 1), 2.0),
    "pendulum": (Pendulum(), pendulum_rhs_numpy(1.0, 1.0, 9.81, 0.5), 8.0, 2.5,
                 (0, 1), 3.0),
    "chain3": (CHAIN, chain_rhs_numpy(*(np.asarray(a) for a in (
        CHAIN.masses, CHAIN.stiffness, CHAIN.cubic, CHAIN.damping))), 1.0, 3.0,
        (0, 2), 2.0),
    "defined in the test": (VanDerPol(), _vdp_rhs(-0.5), 2.0, 4.0, (0, 1), 2.0),
}  # fmt: skip


# The two slowest systems are in the whole suite only (CI); the default suite keeps
# a library system and one defined in the test.
_SLOW_CASES = {"chain3", "softening duffing"}


@pytest.mark.parametrize(
    "name",
    [pytest.param(n, marks=pytest.mark.slow) if n in _SLOW_CASES else n for n in CASES],
)
def test_identify_design_sweep_and_tune_any_system(name):
    system, rhs, amplitude, extent, coords, u_max = CASES[name]
    n, m = system.n_states, system.n_inputs
    k_id, k_val, k_train, k_test = jax.random.split(jax.random.key(7), 4)

    # Excite and identify at degree 3 (unique monomials, inputs times states too).
    def experiment(key):
        u = jc.multisine(key, 1500, DT, n_channels=m, amplitude=amplitude)
        return jc.run_experiment(system, jnp.zeros(n), u, DT)

    data, held_out = experiment(k_id), experiment(k_val)
    model, result = jc.identify(data, jc.Structure.unique(n, m, 3, 1))
    assert bool(result.ok)
    fit = jc.evaluate_model(model, held_out)
    assert int(fit.free_run_status) == jc.SUCCESS
    assert np.all(np.asarray(fit.free_run_vaf) > 99.0), fit.free_run_vaf

    # Design: K1 is SciPy's DLQR gain on (A1, B0); K2, K3 by eq. (20).
    design = jc.LQRDesign(model, 3, u_max=u_max)
    weights = jc.DiagonalWeights.paper(n, m)
    q, r = (np.asarray(w) for w in weights.matrices())
    controller = design(q, r)
    assert int(controller.status) == jc.SUCCESS
    a1, b0 = np.asarray(model.A[0]), np.asarray(model.B[0])
    p = scipy.linalg.solve_discrete_are(a1, b0, q, r)
    k1 = np.linalg.solve(r + b0.T @ p @ b0, b0.T @ p @ a1)
    np.testing.assert_allclose(controller.gains[0], k1, rtol=1e-7, atol=1e-9)
    assert [k.shape for k in controller.gains] == [(m, n), (m, n**2), (m, n**3)]

    # Region of attraction on the true system, over two chosen coordinates.
    roa = jc.region_of_attraction(
        controller, system, 200, extent=extent, n_grid=5, coords=coords, dt=DT,
        integrator=FIXED,
    )  # fmt: skip
    assert roa.status.shape == (5, 5) and 0.0 < roa.fraction <= 1.0
    if name in ("softening duffing", "defined in the test"):
        assert roa.fraction < 1.0  # |u| <= 2 cannot hold every state of the grid
    # Grid points off the origin against an independent SciPy DOP853 loop.
    law = lambda x: np.asarray(controller(jnp.asarray(x)))  # noqa: E731
    compared = 0
    for i, j in ((0, 0), (1, 3), (3, 2), (4, 4)):
        x0 = np.zeros(n)
        x0[list(coords)] = roa.grid[i], roa.grid[j]
        xs, _ = scipy_closed_loop_rhs(rhs, law, x0, 200, DT)
        status = int(roa.status[i, j])
        if len(xs) < 201:  # SciPy's run left the escape radius
            assert status == jc.ESCAPED
            continue
        assert (status == jc.SUCCESS) == (np.max(np.abs(xs[-1])) <= 1e-3)
        np.testing.assert_allclose(roa.result.final_states[i * 5 + j], xs[-1],
                                   atol=1e-6)  # fmt: skip
        compared += 1
    assert compared >= 2

    # Tune Q/R on the true system for a settling objective (the DLQR already
    # minimises the quadratic one of the linear part): the held-out loss improves.
    def initial_states(key):
        return jc.sample_initial_states(key, 4, extent / 2, n_states=n, coords=coords)

    train = jc.Scenarios(initial_states(k_train), system)
    test = jc.Scenarios(initial_states(k_test), system)
    objective = jc.settling_cost(DT)
    tuned = jc.tune_qr(
        design, objective, weights, optax.adam(0.1), train, test,
        n_steps=100, dt=DT, iterations=4, progress=False, integrator=FIXED,
    )  # fmt: skip
    history = tuned.history
    assert np.all(np.isfinite(history.test_loss)) and np.all(history.accepted)
    assert tuned.best_loss < 0.999 * history.test_loss[0], history.test_loss
    value, status, _ = jc.evaluate_controller(
        tuned.controller, objective, test, n_steps=100, dt=DT, integrator=FIXED
    )
    np.testing.assert_allclose(value, tuned.best_loss, rtol=1e-12)


def test_pendulum_kronecker_models_approximate_it_near_the_origin_only():
    """The degree-3 model of the (non-polynomial) pendulum: the free-run error grows
    with the swing and the model's free run escapes once the swing reaches the
    region where sin departs from its cubic Taylor polynomial (numbers in the
    docstring of `jaxcmsd.systems.Pendulum`)."""
    pendulum = Pendulum()
    unexplained, statuses, swings = [], [], []
    for amplitude in (10.0, 20.0, 30.0):
        k1, k2 = jax.random.split(jax.random.key(1))
        runs = [
            jc.run_experiment(pendulum, jnp.zeros(2),
                              jc.multisine(k, 2000, DT, n_channels=1,
                                           amplitude=amplitude), DT)
            for k in (k1, k2)
        ]  # fmt: skip
        model, _ = jc.identify(runs[0], jc.Structure.unique(2, 1, 3, 1))
        fit = jc.evaluate_model(model, runs[1])
        swings.append(float(np.max(np.abs(runs[1].states[:, 0]))))
        unexplained.append(100.0 - float(np.min(fit.free_run_vaf)))
        statuses.append(int(fit.free_run_status))
    # The swings of the docstring's "up to 0.5 rad, 1.2 rad; at 2.5 rad".
    np.testing.assert_allclose(swings, [0.51, 1.18, 2.45], atol=0.02)
    assert unexplained[0] < 1e-4 and unexplained[1] < 0.05
    assert unexplained[1] > 10 * unexplained[0]
    assert statuses[:2] == [jc.SUCCESS, jc.SUCCESS] and statuses[2] == jc.ESCAPED
