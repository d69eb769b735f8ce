# %% [markdown]
# # Controlling the CMSD: DLQR, Kronecker gains, closed loops
#
# The second half of the paper: K1 by DLQR (eq. (14)-(19), the DARE as in ERRATA
# note 1), the higher-order gains K_j by the corrected eq. (20) (ERRATA note 2),
# and the closed loop on the identified model and on the true plant. Then the
# honest test of what the higher-order gains buy: the region of attraction.

# %%
import jax

jax.config.update(
    "jax_enable_x64", True
)  # the script, not the library, picks precision
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

import jaxcmsd as jc
from jaxcmsd import paper

# %% [markdown]
# ## K1 from Table III
#
# The paper does not state Q and R; Q = I4, R = 0.01 I2 reproduce the printed K1
# (ERRATA note 5).

# %%
a1, a2, b0 = (jnp.asarray(m) for m in paper.table3_matrices(3000))
K1, S, E = jc.dlqr(a1, b0, jnp.eye(4), 0.01 * jnp.eye(2))
print("K1 (ours)  =\n", np.round(np.asarray(K1), 4))
print("K1 (paper) =\n", paper.K1)
print("max |difference| =", float(np.abs(np.asarray(K1) - paper.K1).max()))
print("closed-loop eigenvalues:", np.round(np.asarray(E), 4))

# %% [markdown]
# ## K2 and K3 on identified models
#
# The gains are chosen so that the part of each closed-loop coefficient C_p in the
# range of B0 vanishes; what is left, B0 cannot touch. The paper's structure
# identified on the paper's own input has a B0 that is nearly rank one (u2 = 0.6 u1,
# ERRATA note 7), and its K2 explodes; identified on a multisine it is sane. The
# degree-3 model (with the cubic springs) gets K3 as well.

# %%
params = jc.CMSDParams.paper("table3")
data = jc.paper_experiment(convention="table3")
bad_model, _ = jc.identify(data, jc.Structure.paper())
u = jc.multisine(
    jax.random.key(0), 3000, paper.TE, n_tones=39, f_max=3.0, amplitude=0.5
)
train = jc.run_experiment(params, jnp.asarray(jc.PAPER_X0), u, paper.TE)
model, _ = jc.identify(train, jc.Structure.paper())
cubic, _ = jc.identify(train, jc.Structure.unique(4, 2, 3, 1))
for name, m in (("paper's experiment", bad_model), ("multisine", model)):
    k2 = jc.kronecker_gains(m, jnp.asarray(paper.K1), 2)[1]
    print(
        f"{name}: cond(B0) = {np.linalg.cond(np.asarray(m.B[0])):.3g}, "
        f"max |K2| = {float(jnp.abs(k2).max()):.3g}"
    )
gains = jc.kronecker_gains(model, jnp.asarray(paper.K1), 2)
C = jc.closed_loop_coefficients(model, gains)
print("max |B0^T C_2| =", float(jnp.abs(model.B[0].T @ C[1]).max()))
K1c, _, _ = jc.dlqr(cubic.A[0], cubic.B[0], jnp.eye(4), 0.01 * jnp.eye(2))
cubic_gains = jc.kronecker_gains(cubic, K1c, 3)

# %% [markdown]
# ## The paper's loop on the true plant (Figures 4 and 5)
#
# Sampled-data: the controller sees X_k, its output is held over the sample, diffrax
# integrates eq. (21). ERRATA note 6: cost ~ 55.08, max |u1| ~ 5.83.

# %%
x0 = jnp.asarray(jc.PAPER_X0)
designs = {
    "printed K1": jc.LinearController(paper.K1),
    "printed K1 + our K2": jc.PolynomialController(gains),
    "degree 3: K1 + K2 + K3": jc.PolynomialController(cubic_gains),
}
runs = {k: jc.rollout_plant(params, c, x0, 3000, paper.TE) for k, c in designs.items()}
t = np.arange(3001) * paper.TE
fig, axes = plt.subplots(2, 2, figsize=(10, 5), sharex=True)
for name, r in runs.items():
    print(
        f"{name}: {jc.status_name(r.status)}, cost {float(r.cost):.4f}, "
        f"max |u| {np.abs(np.asarray(r.inputs)).max(0)}"
    )
    for i in range(2):
        axes[0, i].plot(t[:-1], r.inputs[:, i], label=name)
        axes[1, i].plot(t, r.states[:, 2 * i], label=name)
for i in range(2):
    axes[0, i].set_ylabel(f"u{i + 1}")
    axes[1, i].set_ylabel(f"x{i + 1}")
    axes[1, i].set_xlabel("t (s)")
axes[0, 0].legend()
fig.tight_layout()

# %% [markdown]
# ## Region of attraction
#
# Initial displacements (x1, x2) at rest on a grid, 30 s on the true plant, vmapped:
# converged means max |x| < 1e-3 at the end. A coarse grid keeps the notebook quick;
# `jaxcmsd reproduce` runs 41 x 41.

# %%
g = np.linspace(-6, 6, 9)
X1, X2 = np.meshgrid(g, g, indexing="ij")
x0s = jnp.asarray(np.stack([X1.ravel(), 0 * X1.ravel(), X2.ravel(), 0 * X1.ravel()], 1))


def converged(controller):
    run = lambda x0: jc.rollout_plant(params, controller, x0, 3000, paper.TE)  # noqa: E731
    return jax.jit(jax.vmap(run))(x0s).status == jc.SUCCESS


fig, axes = plt.subplots(1, len(designs), figsize=(11, 3.5))
for ax, (name, c) in zip(axes, designs.items()):
    ok = np.asarray(converged(c)).reshape(X1.shape)
    ax.imshow(ok.T, origin="lower", extent=(-6, 6, -6, 6), cmap="Greens")
    ax.set_title(f"{name}: {100 * ok.mean():.0f} %")
fig.tight_layout()
