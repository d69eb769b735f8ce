# Closed loops: the integrator and simulate_plant, the rollouts, the polynomial
# closed loop's batches, scenarios, sweeps (chunked, checkpointed, streamed), the
# region of attraction, the objectives and tune_qr with evaluate_controller, each
# called once under the checks (NumPy float64 inputs; float32 JAX arrays in places).
# Small sizes and the fixed-step integrator: a few compiles only.
import os
from pathlib import Path

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import optax

import jaxcmsd as jc  # the checked module, imported by the prelude
import jaxcmsd.systems

TMP = Path(os.environ.get("JAXCMSD_TMP", "."))
system, dt = jaxcmsd.systems.Duffing(), 0.05
A, B = system.discretise(dt)
K = jc.lqr_gain(A, B, np.eye(2), 0.1 * np.eye(1))
controller = jc.LinearController(K)
FIXED = jc.Integrator.fixed_step()

# The integrator and simulate_plant: sampled inputs (float64 NumPy; float32 JAX),
# the continuous form with its output times, and the status.
integrator = jc.Integrator().replace(rtol=1e-6, atol=1e-8)
solver, kwargs = integrator.setup(jnp.float32)
assert isinstance(integrator.setup_adjoint(), diffrax.AbstractAdjoint)
x = jc.simulate_plant(system, np.array([1.0, 0.0]), np.zeros((10, 1)), dt,
                      integrator=FIXED)  # fmt: skip
assert x.shape == (11, 2)
x, status = jc.simulate_plant(system, jnp.ones(2, jnp.float32),
                              jnp.zeros((10, 1), jnp.float32), dt,
                              integrator=FIXED, return_status=True)  # fmt: skip
assert x.shape == (11, 2) and status.shape == ()
x = jc.simulate_plant(system, np.array([1.0, 0.0]), lambda t: jnp.zeros(1),
                      ts=np.linspace(0.0, 0.5, 6), solver=diffrax.Tsit5(),
                      rtol=1e-5, atol=1e-7)  # fmt: skip
assert x.shape == (6, 2)

# The rollouts: on the plant (a controller, float32 JAX and float64 NumPy) and on a
# polynomial model; their batched form on the model.
run = jc.rollout_plant(system, controller, jnp.array([1.0, 0.0], jnp.float32), 20,
                       dt, Q=np.eye(2), R=np.eye(1), integrator=FIXED)  # fmt: skip
assert run.states.shape == (21, 2) and run.inputs.shape == (20, 1)
assert run.converged.shape == ()
model = jc.PolynomialModel(A=(jnp.asarray(A), 0.01 * jnp.ones((2, 4))), B=(B,))
run = jc.rollout_model(model, controller, np.array([0.5, 0.0]), 20, R=np.eye(1))
assert run.cost.shape == () and run.status.shape == ()
loop = jc.PolynomialClosedLoop.from_design(model, (K,))
assert loop.n == 2
x_next, u = loop.step(np.array([0.5, 0.0]))
assert x_next.shape == (2,) and u.shape == (1,)
x_next, u = loop.step(jnp.ones((2, 3), jnp.float32))
assert x_next.shape == (2, 3) and u.shape == (1, 3)
batch = loop.rollout_batch(np.array([[0.5, 0.0], [0.0, 0.5]]), 20, Q=np.eye(2))
assert isinstance(batch, jc.BatchRollout) and batch.final_states.shape == (2, 2)

# Scenarios: initial states on a grid and at random, sampled plants.
x0s = jc.sample_initial_states(jax.random.key(0), 6, 1.0, n_states=2, coords=(0, 1))
assert x0s.shape == (6, 2)
grid = jc.initial_state_grid(np.array([1.0, 0.5]), 2, jnp.float32, n_states=2,
                             coords=None)  # fmt: skip
assert grid.shape == (4, 2)
plants = jc.sample_params(jax.random.key(1), 6, system, 0.1, fields=("k",))
scenarios = jc.Scenarios(np.asarray(x0s, np.float64), plants)
assert scenarios.size == 6 and scenarios.n_states == 2
assert scenarios[np.arange(3)].size == 3

# The objectives, on a batch of closed-loop runs.
runs = jc.closed_loop_runs(controller, scenarios, 20, dt=dt, Q=np.eye(2),
                           integrator=FIXED)  # fmt: skip
assert runs.states.shape == (6, 21, 2) and runs.converged.shape == (6,)
objective = jc.settling_cost(dt, R=np.eye(1), input_limit=np.array([2.0]))
values = objective.per_run(runs)
assert values.shape == (6,) and objective(runs).shape == ()
assert jc.mean_over_runs(np.asarray(values), np.asarray(runs.status), 1e4).shape == ()
custom = jc.ClosedLoopObjective(np.eye(2), None, jnp.asarray(dt, jnp.float32),
                                failure_penalty=100)  # fmt: skip
assert custom(runs).shape == ()

# Sweeps: chunked, with an objective and checkpoints; their summary; the region of
# attraction on the model.
result = jc.sweep(controller, scenarios, 20, dt=dt, objective=objective,
                  chunk_size=4, devices=1, integrator=FIXED,
                  checkpoint_dir=TMP / "sweep", checkpoint_every=1)  # fmt: skip
assert isinstance(result, jc.SweepResult) and result.value.shape == (6,)
summary = jc.summarise(result, quantiles=(0.5,))
assert summary["n"] == 6
roa = jc.region_of_attraction(controller, model, 20, extent=1.0, n_grid=3,
                              coords=(0, 1), devices=1)  # fmt: skip
assert isinstance(roa, jc.RegionOfAttraction) and roa.status.shape == (3, 3)
assert 0.0 <= roa.fraction <= 1.0

# A streamed sweep (its shards written and read back).
key = jax.random.key(2)


def sample(indices):
    draw = lambda i: jax.random.uniform(jax.random.fold_in(key, i), (2,),  # noqa: E731
                                        None, -1.0, 1.0)  # fmt: skip
    return jc.Scenarios(jax.vmap(draw)(indices), system)


stream = jc.stream_sweep(controller, sample, 10, 20, dt=dt, chunk_size=4,
                         chunks_per_block=1, devices=1, integrator=FIXED,
                         runs_dir=TMP / "runs", progress=False)  # fmt: skip
assert isinstance(stream, jc.StreamSummary) and stream.n == 10
assert stream.to_json()["n"] == 10
assert jc.load_runs(TMP / "runs").cost.shape == (10,)

# Tuning Q, R on the model's design against the plant, with a held-out set, and the
# held-out evaluation of its controller.
design = jc.LQRDesign(jc.PolynomialModel(A=(jnp.asarray(A),), B=(B,)), degree=1)
tuned = jc.tune_qr(design, jc.quadratic_cost(dt), jc.DiagonalWeights.paper(2, 1),
                   optax.adam(0.05), scenarios[np.arange(4)],
                   scenarios[np.arange(4, 6)], n_steps=20, dt=dt, iterations=1,
                   progress=False, devices=1, integrator=FIXED)  # fmt: skip
assert isinstance(tuned, jc.TuningResult) and tuned.history.loss.shape == (2,)
assert isinstance(tuned.history, jc.TuningHistory) and not tuned.stopped_early
value, status, first = jc.evaluate_controller(
    tuned.controller, jc.quadratic_cost(dt), scenarios[np.arange(4, 6)], n_steps=20,
    dt=dt, integrator=FIXED,
)  # fmt: skip
assert value.shape == () and status.shape == (2,) and first.states.shape == (1, 21, 2)
