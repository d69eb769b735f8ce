# %% [markdown]
# # Tuning Q and R by gradient descent, and Monte-Carlo sweeps
#
# The paper picks the LQR weights by hand (Q = I4, R = 0.01 I2, ERRATA note 5). Here
# we say what we want of the closed loop instead, an objective on the *true* plant
# from many initial states, and let optax find Q and R. The gradient is exact: it
# flows through the sampled-data rollout (diffrax), the Kronecker gain K2 (eq. (20)),
# the DLQR gain K1 (eq. (18)) and the implicit gradient of the DARE (eq. (19)).
#
# Sizes are small so that the notebook runs in the test suite; `jaxcmsd reproduce`
# and `benchmarks/tuning.py` run the larger study.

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
from jaxcmsd import paper

# %% [markdown]
# ## The design map (Q, R) -> controller
#
# A model of the paper's structure identified from a persistently exciting multisine
# on the Table III plant; `LQRDesign` turns weights into the saturated law
# U = sat(-K1 X - K2 X^[2]) with |u_i| <= 5 N.

# %%
plant = jc.CMSDParams.paper("table3")
u = jc.multisine(
    jax.random.key(0), 3000, paper.TE, n_tones=39, f_max=3.0, amplitude=0.5
)
data = jc.run_experiment(plant, jnp.asarray(jc.PAPER_X0), u, paper.TE)
model, _ = jc.identify(data, jc.Structure.paper())
design = jc.LQRDesign(model, degree=2, u_max=5.0)
paper_weights = jc.DiagonalWeights.paper()
print(
    "K1 with the paper's Q, R:\n",
    np.round(np.asarray(design(*paper_weights.matrices()).gains[0]), 3),
)

# %% [markdown]
# ## An objective of our own: settle fast
#
# `settling_cost` is sum_k t_k X_k^T X_k + 0.01 U_k^T U_k over 10 s: late errors cost
# more. Runs that escape (the springs soften beyond ~1.55 m) would count a constant
# penalty, with a zero, finite gradient. Training and held-out initial displacements
# are uniform in +-2 m at rest.

# %%
n_steps = 1000
objective = jc.settling_cost(paper.TE)
# One Tsit5 step per sample: at Te = 0.01 s within ~1e-13 of the adaptive default,
# and much cheaper with gradients (the integrator of sweeps and tuning).
fast = jc.Integrator.fixed_step()
k_train, k_test = jax.random.split(jax.random.key(1))
train = jc.Scenarios(jc.sample_initial_states(k_train, 16), plant)
test = jc.Scenarios(jc.sample_initial_states(k_test, 32), plant)
result = jc.tune_qr(
    design, objective, paper_weights, optax.adam(0.1), train, test,
    n_steps=n_steps, dt=paper.TE, iterations=8, integrator=fast,
)  # fmt: skip
h = result.history
print(f"held-out: paper Q, R {h.test_loss[0]:.1f} -> tuned {result.best_loss:.1f} "
      f"({100 * (1 - result.best_loss / h.test_loss[0]):.1f} % better, "
      f"iteration {result.best_iteration})")  # fmt: skip
print("tuned diag Q:", np.round(np.diag(result.Q), 3))
print("tuned diag R:", np.round(np.diag(result.R), 4))

# %%
fig, axes = plt.subplots(1, 2, figsize=(10, 3.5))
axes[0].plot(h.loss, label="training")
axes[0].plot(h.test_loss, label="held-out")
axes[0].set_xlabel("Adam iteration")
axes[0].set_ylabel("settling objective")
axes[0].legend()
one = test[:1]
for name, w in (("paper Q, R", paper_weights), ("tuned Q, R", result.weights)):
    ctrl, _ = design.from_weights(w)
    run = jc.closed_loop_runs(ctrl, one, n_steps, dt=paper.TE, integrator=fast)
    t = np.arange(n_steps + 1) * paper.TE
    axes[1].plot(t, run.states[0, :, 0], label=f"x1, {name}")
axes[1].set_xlabel("t (s)")
axes[1].legend()
fig.tight_layout()

# %% [markdown]
# ## Robustness: a plant per initial state
#
# Masses and linear stiffnesses within +-20 % of nominal. A `Scenarios` can carry one
# plant per initial state; the same tuning and sweep code runs unchanged.

# %%
plants = jc.sample_params(
    jax.random.key(2), 32, plant, spread=0.2, fields=("m1", "m2", "k1", "k2")
)
robust_test = jc.Scenarios(test.x0s, plants)
for name, w in (("paper Q, R", paper_weights), ("tuned Q, R", result.weights)):
    ctrl, _ = design.from_weights(w)
    res = jc.sweep(ctrl, robust_test, n_steps, dt=paper.TE, objective=objective,
                   integrator=fast)  # fmt: skip
    s = jc.summarise(res)
    median = s["value_quantiles"]["0.5"]
    print(
        f"{name}: objective mean {s['value_mean']:.1f}, converged "
        f"{100 * s['success_rate']:.0f} %, median {median:.1f}"
    )

# %% [markdown]
# ## Sweeps: a grid of initial states
#
# `sweep` keeps only per-run summaries, runs in chunks, and shards over all devices
# (`jax.devices()`; on a CPU, `XLA_FLAGS=--xla_force_host_platform_device_count=4`
# makes four). Here: which displacements in [-3, 3]^2 the tuned design brings home.

# %%
grid = jc.initial_state_grid(3.0, 9)
ctrl, _ = design.from_weights(result.weights)
res = jc.sweep(ctrl, jc.Scenarios(grid, plant), n_steps, dt=paper.TE, chunk_size=64,
               integrator=fast)  # fmt: skip
s = jc.summarise(res)
print("statuses:", s["counts"], " success rate:", round(s["success_rate"], 3))
plt.figure(figsize=(4, 3.5))
plt.imshow(np.asarray(res.status).reshape(9, 9).T, origin="lower",
           extent=(-3, 3, -3, 3), cmap="viridis")  # fmt: skip
plt.xlabel("x1(0)")
plt.ylabel("x2(0)")
plt.title("status (0 = converged within 10 s)")
plt.show()
