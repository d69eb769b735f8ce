# %% [markdown]
# # Control from measurements: Kalman filtering, LQG, adaptive LQR
#
# The paper's controller reads every state. A real CMSD rig measures positions, and
# its masses and springs drift. This notebook:
#
# 1. checks what two position sensors can see (`obsv`) and designs a Kalman
#    observer (`dlqe`, `KalmanObserver`);
# 2. closes the loop through the observer (LQG: the paper's K1 on the estimate) on
#    the true, nonlinear plant, and compares its region of attraction with state
#    feedback;
# 3. runs a self-tuning regulator (`AdaptiveLQR`: RLS and a warm-started Newton DARE
#    inside the rollout's `lax.scan`) on a plant whose second mass doubles at
#    t = 10 s, against the fixed K1 and an oracle, over a vmapped batch;
# 4. tunes the tuner: gradients of the adaptive loop's cost with respect to its
#    forgetting factor and its dither, through RLS, the DARE and the plant.
#
# Sizes are small so that the notebook runs in about a minute, mostly compilation;
# `jaxcmsd reproduce` runs the same studies at full size (report keys
# `output_feedback` and `adaptive`).

# %%
import time

import diffrax
import equinox as eqx
import jax

jax.config.update("jax_enable_x64", True)  # the notebook, not the library, picks
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
import optax

import jaxcmsd as jc
from jaxcmsd.paper import K1, TE, X0, table3_matrices
from jaxcmsd.systems import CMSDParams, Disturbed, SampledDisturbance, Switched

FIXED = jc.Integrator.fixed_step()
T_START = time.perf_counter()
plant = CMSDParams.paper("table3")
A, B = plant.discretise(TE)
Q, R = jnp.eye(4), 0.01 * jnp.eye(2)

# %% [markdown]
# ## 1. What two position sensors see
#
# The sensor measures x1 and x2. The pair (A, C) is observable: the velocities can
# be reconstructed. The observer is the steady-state Kalman filter of the ZOH model,
# with the measurement noise's variance (1 cm standard deviation) and a process
# noise that stands for what the linear model misses.

# %%
C = jnp.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])
print("rank of obsv(A, C):", int(np.linalg.matrix_rank(np.asarray(jc.obsv(A, C)))))
print("observable:", jc.is_observable(A, C))
L, P, E = jc.dlqe(A, jnp.eye(4), C, 1e-4 * jnp.eye(4), 1e-4 * jnp.eye(2))
print("estimator poles |eig(A - L C)|:", np.round(np.abs(np.asarray(E)), 4))
model = jc.PolynomialModel([A], [B])
observer = jc.KalmanObserver.design(model, C, 1e-4 * jnp.eye(4), 1e-4 * jnp.eye(2))
sensor = jc.LinearSensor(C, 0.01, jax.random.key(0))

# %% [markdown]
# ## 2. LQG on the true plant
#
# `OutputFeedback` joins the sensor, the observer and a state-feedback law: the
# paper's printed K1 acts on the estimate, which starts at zero. The loop runs on
# the nonlinear plant like any controller (`rollout_plant`); its `records` are the
# estimates.

# %%
k1 = jc.LinearController(jnp.asarray(K1))
lqg = jc.OutputFeedback(k1, observer, sensor)
n = 1000
sf = jc.rollout_plant(plant, k1, jnp.asarray(X0), n, TE, integrator=FIXED)
of = jc.rollout_plant(plant, lqg, jnp.asarray(X0), n, TE, tol=0.05, integrator=FIXED)
print(f"state feedback:  cost {float(sf.cost):.2f}, {jc.status_name(int(sf.status))}")
print(f"output feedback: cost {float(of.cost):.2f}, {jc.status_name(int(of.status))}")
assert int(sf.status) == int(of.status) == jc.SUCCESS
ts = np.arange(n) * TE
fig, axes = plt.subplots(1, 2, figsize=(10, 3))
for ax, i, name in zip(axes, (1, 3), ("Ω1", "Ω2")):
    ax.plot(ts, of.states[:-1, i], label="true")
    ax.plot(ts, of.records[:, i], "--", label="estimate")
    ax.set(xlabel="t (s)", ylabel=f"{name} (m/s)", title=f"{name}: never measured")
    ax.legend()
plt.show()

# %% [markdown]
# The region of attraction from rest over (x1, x2), with the state and with the
# observer: the estimate starts at zero, so far from the origin the first inputs
# act on a wrong state. (A coarse 9 x 9 grid here; `reproduce` uses a finer one,
# and an observer that predicts by the identified degree-3 model: there the first
# wrong inputs happen to push harder, and output feedback holds more of the grid
# than the state. The README's "Control from measurements" says why.)

# %%
kw = dict(extent=4.0, n_grid=9, coords=(0, 2), dt=TE, tol=0.05, integrator=FIXED)
roa_sf = jc.region_of_attraction(k1, plant, n, **kw)
roa_of = jc.region_of_attraction(lqg, plant, n, **kw)
held = {}
for name, roa in (("state", roa_sf), ("output", roa_of)):
    held[name] = float(np.mean(np.asarray(roa.status) == jc.SUCCESS))
    print(f"{name} feedback: {100 * held[name]:.0f} % of the grid held")
assert 0 < held["output"] < held["state"]
fig, axes = plt.subplots(1, 2, figsize=(9, 3.6), sharey=True)
g = np.asarray(roa_sf.grid)
for ax, (name, roa) in zip(axes, (("state", roa_sf), ("output", roa_of))):
    ax.pcolormesh(g, g, (np.asarray(roa.status) == jc.SUCCESS).T, cmap="Greens",
                  vmin=0, vmax=1.2, shading="nearest")  # fmt: skip
    ax.set(xlabel="x1(0) (m)", title=f"{name} feedback")
axes[0].set_ylabel("x2(0) (m)")
plt.show()

# %% [markdown]
# ## 3. Adaptive LQR on a plant that changes
#
# At t = 10 s the second mass doubles (`Switched`); a white force disturbance, held
# per sample, acts throughout (`Disturbed` with a `SampledDisturbance`). The
# adaptive law starts from the paper's printed Table III model and K1; at each
# sample its RLS absorbs the measured state (directional forgetting), every 50
# samples it redesigns the gain by one Newton step of the DARE from the gain in use,
# and a small dither keeps the input exciting. The oracle knows the true plant and
# redesigns at the change; the fixed controller keeps K1.

# %%
after = jc.replace_params(plant, {"m2": 2 * plant.m2})
n_steps = 3000
a1, _, b0 = table3_matrices(3000)
adaptive = jc.AdaptiveLQR.from_model(
    a1, b0, K1, Q, R, forgetting=0.998, dither=0.02, key=jax.random.key(1),
    forgetting_mode="directional", redesign_every=50,
)  # fmt: skip


def true_gain(p):
    k, _, _ = jc.dlqr(*p.discretise(TE), Q, R)
    return k


oracle = jc.ScheduledController(
    jc.LinearController(true_gain(plant)), jc.LinearController(true_gain(after)),
    1000, 4, 2,
)  # fmt: skip


def scenarios(size, key):
    """`size` scenarios: random initial states, independent disturbances. A batch
    of plants is one plant whose every parameter has a leading axis."""
    k_x, k_w = jax.random.split(key)
    x0s = jax.random.uniform(k_x, (size, 4), minval=-0.5, maxval=0.5)
    w = 0.05 * jax.random.normal(k_w, (size, n_steps, 2))
    one = Disturbed(Switched(plant, after, 10.0), SampledDisturbance(w[0], TE))
    batch = jax.tree.map(lambda p: jnp.broadcast_to(p, (size, *jnp.shape(p))), one)
    batch = eqx.tree_at(lambda p: p.disturbance.values, batch, w)
    return jc.Scenarios(x0s, batch, per_scenario_plant=True)


sc = scenarios(64, jax.random.key(2))
runs = {
    name: jc.closed_loop_runs(ctrl, sc, n_steps, dt=TE, tol=0.05, integrator=FIXED)
    for name, ctrl in (("fixed K1", k1), ("oracle", oracle), ("adaptive", adaptive))
}


def after_change(r):
    x, u = r.states[:, 1000:-1], r.inputs[:, 1000:]
    return jnp.sum(x**2, axis=(1, 2)) + 0.01 * jnp.sum(u**2, axis=(1, 2))


for name, r in runs.items():
    print(f"{name:9s} mean cost {float(jnp.mean(r.cost)):.4f}, after the change "
          f"{float(jnp.mean(after_change(r))):.4f}, max |u| "
          f"{float(jnp.max(jnp.abs(r.inputs))):.2f}, statuses "
          f"{np.unique(np.asarray(r.status), return_counts=True)}")  # fmt: skip
    assert np.all(np.asarray(r.status) == jc.SUCCESS)

# %% [markdown]
# The adaptive law's gains in one scenario (solid) and the oracle's (dashed). The
# changes these scenarios bring move the optimal gain by about 10 %; with this much
# process noise against this little dither the estimate of B is only good to about
# as much, so the gains wander about the oracle's rather than lock onto it, and
# the dither costs more after the change than the better gain saves. The fixed K1
# is within a fraction of a percent of the oracle: the paper's LQR is robust to
# these changes.

# %%
gains = np.asarray(runs["adaptive"].records[0])
ts = np.arange(n_steps) * TE
ka, kb = np.asarray(true_gain(plant)), np.asarray(true_gain(after))
fig, ax = plt.subplots(figsize=(9, 3.2))
for (i, j), c in zip(((0, 0), (1, 2), (1, 3)), ("C0", "C1", "C2")):
    ax.plot(ts, gains[:, i, j], color=c, label=f"K[{i + 1},{j + 1}]")
    ax.plot(ts, np.where(ts < 10, ka[i, j], kb[i, j]), "--", color=c)
ax.axvline(10, color="k", lw=0.8)
ax.set(xlabel="t (s)", ylabel="gain")
ax.legend(ncol=3)
plt.show()

# %% [markdown]
# ## 4. Tuning the tuner
#
# The whole adaptive loop is differentiable. Here: the mean cost after the change
# over 8 training scenarios, as a function of ``log(1 - lam)`` and ``log dither``,
# minimised by Adam for a few steps and judged on 16 held-out scenarios.
# (`reproduce` also tunes the design weights Q and R, over more steps and seeds.)
#
# Two parameters, so forward mode (`jax.jacfwd`): one pass with two tangents,
# cheaper to compile and to run than reverse mode here. diffrax's default loop over
# a Runge-Kutta method's stages is reverse-mode only; `Tsit5(scan_kind="lax")`
# makes it a plain `lax.scan` that forward mode goes through.

# %%
train, test = scenarios(8, jax.random.key(3)), scenarios(16, jax.random.key(4))


def mean_cost(p, sc):
    law = jc.AdaptiveLQR.from_model(
        a1, b0, K1, Q, R, forgetting=1 - jnp.exp(p[0]), dither=jnp.exp(p[1]),
        key=jax.random.key(1), forgetting_mode="directional", redesign_every=50,
    )  # fmt: skip
    r = jc.closed_loop_runs(law, sc, n_steps, dt=TE, tol=0.05, integrator=FORWARD)
    return jc.mean_over_runs(after_change(r), r.status, 1e4)


FORWARD = jc.Integrator.fixed_step(diffrax.Tsit5(scan_kind="lax"))


@jax.jit
def value_and_grad(p, sc):
    def both(p):
        value = mean_cost(p, sc)
        return value, value

    grad, value = jax.jacfwd(both, has_aux=True)(p)
    return value, grad


p = jnp.log(jnp.array([0.002, 0.02]))
opt = optax.adam(0.1)
state = opt.init(p)
baseline = float(jnp.mean(jnp.stack([value_and_grad(p, test[j * 8:(j + 1) * 8])[0]
                                     for j in range(2)])))  # fmt: skip
for i in range(4):
    value, g = value_and_grad(p, train)
    print(f"step {i}: training cost {float(value):.5f}, gradient {np.asarray(g)}")
    updates, state = opt.update(g, state)
    p = optax.apply_updates(p, updates)
tuned = float(jnp.mean(jnp.stack([value_and_grad(p, test[j * 8:(j + 1) * 8])[0]
                                  for j in range(2)])))  # fmt: skip
print(f"held out: {baseline:.5f} -> {tuned:.5f} ({100 * (tuned / baseline - 1):+.1f} %)"
      f"; forgetting {1 - float(jnp.exp(p[0])):.5f}, dither {float(jnp.exp(p[1])):.4f}")
assert tuned < baseline

# %%
print(f"notebook: {time.perf_counter() - T_START:.1f} s")
