# %% [markdown]
# # The CMSD plant in jaxcmsd
#
# Simulate eq. (21) with diffrax, batch it with `vmap`, differentiate it with `grad`.

# %%
import jax

jax.config.update(
    "jax_enable_x64", True
)  # the script, not the library, picks precision
import jax.numpy as jnp
import matplotlib.pyplot as plt

import jaxcmsd as jc

# %% [markdown]
# ## The paper's experiment, in both mass conventions (ERRATA note 4)

# %%
data = {c: jc.paper_experiment(convention=c) for c in ("printed", "table3")}
fig, ax = plt.subplots(2, 1, sharex=True)
for c, d in data.items():
    ax[0].plot(d.ts, d.states[:, 0], label=c)
    ax[1].plot(d.ts, d.states[:, 2], label=c)
ax[0].set_ylabel("x1 (m)")
ax[1].set_ylabel("x2 (m)")
ax[1].set_xlabel("t (s)")
ax[0].legend()
print({c: d.states.shape for c, d in data.items()})

# %% [markdown]
# ## A Monte-Carlo sweep over initial displacements
#
# With `return_status=True` a run that escapes (the springs soften beyond
# |x1| ~ 1.55 m) is flagged instead of aborting the batch or returning NaN.

# %%
u = jc.paper_input(1000, 0.01)
key = jax.random.key(0)
x0s = jax.random.uniform(key, (64, 4), minval=-2.0, maxval=2.0) * jnp.array(
    [1, 0, 1, 0]
)


def run(x0):
    return jc.simulate_plant(jc.CMSDParams(), x0, u, 0.01, return_status=True)


states, status = jax.vmap(run)(x0s)
names, counts = jnp.unique(status, return_counts=True)
print({jc.status_name(int(n)): int(c) for n, c in zip(names, counts)})
assert bool(jnp.all(jnp.isfinite(states)))

# %% [markdown]
# ## Gradients with respect to the physical parameters


# %%
def energy(params):
    xs = jc.simulate_plant(params, jnp.array([0.7, 0, 0.1, 0]), u[:300], 0.01)
    return jnp.sum(xs**2)


g = jax.grad(energy)(jc.CMSDParams())
print(
    {k: round(float(getattr(g, k)), 4) for k in ("m1", "m2", "k1", "k2", "mu1", "mu2")}
)

# %% [markdown]
# ## Continuous forcing F cos(w t) (the plant's source, Fay & Graham 2003)

# %%
ts = jnp.linspace(0, 40, 801)


def forcing(t):
    return jnp.array([0.2 * jnp.cos(0.6 * t), 0.0])


xs = jc.simulate_plant(jc.CMSDParams(), jnp.zeros(4), forcing, ts=ts)
plt.figure()
plt.plot(ts, xs[:, 0], ts, xs[:, 2])
plt.xlabel("t (s)")
print(xs.shape)
