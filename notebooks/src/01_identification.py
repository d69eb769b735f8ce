# %% [markdown]
# # Identifying the CMSD with a Kronecker polynomial model
#
# The paper's identification step by step: its experiment, its structure (eq. (22)),
# RLS (eq. (7)), MSE/VAF (eq. (9)-(10)); then why its B0 is not identifiable
# (ERRATA note 7) and what a persistently exciting experiment with a degree-3
# structure achieves.

# %%
import jax

jax.config.update(
    "jax_enable_x64", True
)  # the script, not the library, picks precision
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

import jaxcmsd as jc

# %% [markdown]
# ## The paper's experiment and structure
#
# Table III is reproduced in the `table3` mass convention (ERRATA note 4).

# %%
data = jc.paper_experiment(convention="table3")
structure = jc.Structure.paper()
print(structure.n_params, "parameters per state:", structure.column_names())
model, result = jc.identify(data, structure, p0=1e6, checkpoints=(1000, 2500, 3000))
print("A1 =\n", np.round(np.asarray(model.A[0]), 5))
print("B0 =\n", np.asarray(model.B[0]))

# %% [markdown]
# ## Table II, one step ahead and in free run

# %%
fit = jc.evaluate_model(model, data)
for i, s in enumerate(("x1", "Ω1", "x2", "Ω2")):
    print(
        f"{s}: one-step MSE {float(fit.one_step_mse[i]):.3g} "
        f"VAF {float(fit.one_step_vaf[i]):.6f} %   free-run MSE "
        f"{float(fit.free_run_mse[i]):.3g} VAF {float(fit.free_run_vaf[i]):.4f} %"
    )

# %% [markdown]
# ## Why B0 is wrong: the regressor has rank 13 of 19

# %%
diag = jc.regressor_diagnostics(
    structure.regressors(data.states, data.inputs), structure.column_names()
)
print("rank", diag.rank, "of", diag.n_columns)
for w in diag.warnings:
    print("-", w)

# %% [markdown]
# ## A persistently exciting experiment and a degree-3 structure
#
# Independent random-phase multisines on the two inputs, and every distinct
# monomial up to degree 3 (the springs are cubic), with B1: 44 parameters per state.

# %%
params = jc.CMSDParams.paper("table3")
x0 = jnp.array([0.7, 0.0, 0.1, 0.0])
u_id = jc.multisine(jax.random.key(0), 3000, 0.01, n_tones=39, f_max=3.0, amplitude=0.5)
u_val = jc.multisine(
    jax.random.key(1), 3000, 0.01, n_tones=39, f_max=3.0, amplitude=0.5
)
train = jc.run_experiment(params, x0, u_id, 0.01)
valid = jc.run_experiment(params, x0, u_val, 0.01)
deg3 = jc.Structure.unique(4, 2, 3, 1)
model3, _ = jc.identify(train, deg3)
fit3 = jc.evaluate_model(model3, valid)
print("free-run VAF on validation:", np.asarray(fit3.free_run_vaf))
a, b = jc.linearised_plant(params, jnp.float64)
_, bd = jc.zoh_discretise(a, b, 0.01)
print(
    "B0 relative error:", float(jnp.linalg.norm(model3.B[0] - bd) / jnp.linalg.norm(bd))
)

# %%
free = model3.simulate(valid.states[0], valid.inputs)
fig, ax = plt.subplots(2, 1, sharex=True)
ax[0].plot(valid.ts, valid.states[:, 0], "k", label="plant")
ax[0].plot(valid.ts, free[:, 0], "--", label="degree-3 model")
ax[0].legend()
ax[1].plot(valid.ts, free[:, 0] - valid.states[:, 0])
ax[1].set_ylabel("error x1")
ax[1].set_xlabel("t (s)")
plt.show()

# %% [markdown]
# ## Measurement noise, vmapped over realisations


# %%
def b0_estimate(key):
    noisy = jc.add_measurement_noise(train, 1e-3, key)
    return jc.identify(noisy, deg3)[0].B[0]


b0s = jax.vmap(b0_estimate)(jax.random.split(jax.random.key(3), 32))
print(
    "b0_21: mean",
    float(b0s[:, 1, 0].mean()),
    "std",
    float(b0s[:, 1, 0].std()),
    "truth",
    float(bd[1, 0]),
)
