# %% [markdown]
# # Your own system, end to end
#
# jaxcmsd is not tied to the paper's mass-spring-damper: any plant written as an
# `AbstractSystem` (or a plain function wrapped by `ODESystem`) goes through the whole
# pipeline. Here a system defined in a few lines, not one shipped with the library:
# a forced Van der Pol oscillator with negative `mu`, whose origin is stable but
# surrounded by an *unstable* limit cycle: started outside it, the oscillation grows
# without bound. We excite it, identify a degree-3 Kronecker model, design
# K1 + K2 + K3, sweep its region of attraction on the true system and tune Q and R by
# gradient descent, all through the public API.
#
# Sizes are small so that the notebook runs in the test suite.

# %%
import jax

jax.config.update(
    "jax_enable_x64", True
)  # the script, not the library, picks precision
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
import optax

import jaxcmsd as jc
from jaxcmsd import plot

# %% [markdown]
# ## The system
#
# `x'' = mu (1 - x^2) x' - k x + u`: a field per parameter, the dimensions
# as class attributes, and the vector field. Parameters are pytree leaves, so they
# can be batched (`jax.vmap`) and differentiated.


# %%
class ForcedVanDerPol(jc.AbstractSystem):
    mu: float = -0.5
    k: float = 1.0
    n_states = 2
    n_inputs = 1
    state_names = ("x", "v")
    input_names = ("u",)

    def vector_field(self, t, x, u):
        acc = self.mu * (1 - x[0] ** 2) * x[1] - self.k * x[0]
        return jnp.stack([x[1], acc + u[0]])


system = ForcedVanDerPol()
dt = 0.05
print("linearisation at the origin:", system.linearise())
print("its eigenvalues:", np.linalg.eigvals(np.asarray(system.linearise()[0])))

# %% [markdown]
# ## Excite and identify
#
# A random-phase multisine on the input; diffrax integrates the true system with the
# input held over each sample. The model is the Kronecker polynomial of degree 3 in
# the state, with the input entering through `B0` and `B1` (`u x`), one coefficient
# per distinct monomial (`Structure.unique`), estimated by recursive least squares.

# %%
k_id, k_val = jax.random.split(jax.random.key(0))


def experiment(key):
    u = jc.multisine(key, 2000, dt, n_channels=1, amplitude=2.0)
    return jc.run_experiment(system, jnp.zeros(2), u, dt)


data, validation = experiment(k_id), experiment(k_val)
structure = jc.Structure.unique(2, 1, 3, 1)
model, result = jc.identify(data, structure)
fit = jc.evaluate_model(model, validation)
print("free-run VAF on a held-out experiment (%):", np.asarray(fit.free_run_vaf))

free, _ = model.simulate(validation.states[0], validation.inputs, return_status=True)
one = model.predict(validation.states, validation.inputs)
fig = plot.identification_fit(
    validation.ts[1:], validation.states[1:], one, free[1:],
    state_names=system.state_names,
)  # fmt: skip
plt.show()

# %% [markdown]
# ## Design K1 + K2 + K3
#
# `LQRDesign` maps weights to the controller `U = sat(-K1 X - K2 X^[2] - K3 X^[3])`:
# K1 by the DLQR on the model's linear part, K2 and K3 by eq. (20), which cancels
# the model's higher-order terms that the input can reach.

# %%
design = jc.LQRDesign(model, 3, u_max=2.0)
weights = jc.DiagonalWeights.paper(2, 1)  # Q = I, R = 0.01 I
controller = design(*weights.matrices())
linear = jc.PolynomialController(controller.gains[:1], 2.0)
print("design status:", jc.status_name(int(controller.status)))
print("K1 =", np.asarray(controller.gains[0]))

run = jc.rollout_plant(system, controller, jnp.array([1.5, 0.0]), 300, dt)
fig = plot.trajectory(
    np.arange(301) * dt, run.states, run.inputs,
    state_names=system.state_names, input_names=system.input_names,
)  # fmt: skip
plt.show()

# %% [markdown]
# ## Region of attraction on the true system
#
# Every initial state of a grid over `(x, v)` is run in closed loop (vmapped, one
# fixed Tsit5 step per sample: fast, and accurate at this sample time); a run
# converged if `max |X_N| <= 1e-3` after 15 s. With `|u| <= 2` the controller cannot
# hold every state of the grid; the sweep shows which it can.

# %%
fixed = jc.Integrator.fixed_step()
roa = {}
for name, ctrl in (("K1", linear), ("K1 + K2 + K3", controller)):
    roa[name] = jc.region_of_attraction(
        ctrl, system, 300, extent=4.0, n_grid=21, coords=(0, 1), dt=dt,
        integrator=fixed,
    )  # fmt: skip
    print(f"{name}: {100 * roa[name].fraction:.1f} % of the grid converges")

fig, axes = plt.subplots(1, 2, figsize=(10, 4), layout="constrained")
for ax, (name, r) in zip(axes, roa.items()):
    plot.region_of_attraction(
        r.grid, r.grid, r.status, names={0: "converged", 1: "escaped",
                                         4: "not converged"},
        xlabel="x", ylabel="v", ax=ax, title=name,
    )  # fmt: skip
plt.show()

# %% [markdown]
# ## Tune Q and R
#
# The DLQR already minimises the quadratic cost of the model's linear part, so we ask
# for something else: a settling-time proxy, `sum_k t_k X_k^T X_k + 0.01 U_k^2`,
# which weights late errors more. Its gradient on the true system, from a training
# set of initial states, flows through the rollout, the Kronecker gains and the
# DARE; the best iterate is chosen on held-out initial states.

# %%
k_train, k_test = jax.random.split(jax.random.key(1))
train = jc.Scenarios(
    jc.sample_initial_states(k_train, 16, 1.0, n_states=2, coords=(0, 1)), system
)
test = jc.Scenarios(
    jc.sample_initial_states(k_test, 16, 1.0, n_states=2, coords=(0, 1)), system
)
tuned = jc.tune_qr(
    design, jc.settling_cost(dt), weights, optax.adam(0.1), train, test,
    n_steps=200, dt=dt, iterations=8, progress=False, integrator=fixed,
)  # fmt: skip
print("held-out cost: start", tuned.history.test_loss[0], "best", tuned.best_loss)
print("tuned Q diagonal", np.diag(tuned.Q), "R", np.diag(tuned.R))
fig = plot.tuning_history(tuned.history)
plt.show()
