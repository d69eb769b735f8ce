# %% [markdown]
# # Gray-box identification: physical parameters by simulation error
#
# The polynomial models of notebooks 01 and 05 are black boxes: their coefficients
# are not the masses and springs. `jaxcmsd.fit_parameters` fits the *physical*
# parameters of any `AbstractSystem` instead: it simulates the system (diffrax),
# compares the simulation with the measured trajectories and minimises the error by
# Levenberg-Marquardt, with the Jacobian by forward-mode differentiation through the
# integrator. What it returns carries a Gauss-Newton covariance, the singular values
# that say which parameter combinations the data determine, and a status.
#
# This notebook: the paper's CMSD from a noisy experiment; an unidentifiable
# combination found before fitting; multiple shooting against a guess whose
# simulation escapes; the plant the paper's Table III model implies; and the
# Silverbox's measured data (if the file is available).
#
# Everything uses `Integrator.fixed_step()` (one Tsit5 step per sample), both to
# make the data and to fit them, which keeps the notebook fast; most of its run
# time is compilation (one program per distinct fit configuration).

# %%
import os
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)  # the notebook, not the library, picks
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

import jaxcmsd as jc
from jaxcmsd.paper import TE, X0, paper_experiment, table3_matrices

FIXED = jc.Integrator.fixed_step()
FIELDS = ("m1", "m2", "k1", "k2", "delta1", "delta2", "mu1", "mu2")
T_START = time.perf_counter()

# %% [markdown]
# ## 1. The paper's CMSD from a noisy experiment
#
# The paper's experiment (its input and initial state), 1000 samples, with noise of
# standard deviation 0.01 (m and m/s) on every measured state. All eight fields of
# Table I are fitted, from a start 30 % above them, through the log transform
# (`positive=`: the estimates stay positive), and the initial state is fitted too
# (`fit_x0=True`), since it is measured with the same noise.

# %%
true = jc.CMSDParams.paper()
data = paper_experiment(
    n_samples=1000, noise_std=0.01, key=jax.random.key(0), integrator=FIXED
)
guess = jc.replace_params(true, {f: 1.3 * getattr(true, f) for f in FIELDS})
t0 = time.perf_counter()
fit = jc.fit_parameters(
    guess,
    data,
    free=FIELDS,
    positive=FIELDS,
    fit_x0=True,
    integrator=FIXED,
)
print(f"fit: {time.perf_counter() - t0:.1f} s (compile included), {fit.method}")
print("status:", jc.status_name(fit.status), "after", int(fit.num_steps), "steps")
print(f"estimated noise std: {float(fit.noise_std):.4f}")
se = fit.stderr
print(f"{'':8}{'Table I':>9}{'estimate':>11}{'± 1.96 se':>11}{'inside':>8}")
for name, value in zip(fit.names, np.asarray(fit.values)):
    truth = float(getattr(true, name))
    inside = abs(value - truth) <= 1.96 * se[name]
    print(f"{name:8}{truth:9.4f}{value:11.4f}{1.96 * se[name]:11.4f}{str(inside):>8}")

# %% [markdown]
# The loss (the sum of squared residuals) per Levenberg-Marquardt iteration, and
# the correlation matrix of the estimates (from the same covariance): a
# correlation near +-1 says that the data constrain mostly a combination of the
# two parameters, not each one. The most correlated pairs are listed below it.

# %%
steps = int(fit.num_steps)
fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.6))
ax1.semilogy(np.arange(steps + 1), np.asarray(fit.history[: steps + 1]), "o-")
ax1.set(xlabel="iteration", ylabel="sum of squared residuals", title="loss")
corr = np.asarray(fit.correlation)
im = ax2.imshow(corr, cmap="RdBu_r", vmin=-1, vmax=1)
ax2.set_xticks(range(len(FIELDS)), FIELDS, rotation=45)
ax2.set_yticks(range(len(FIELDS)), FIELDS)
ax2.set_title("correlation of the estimates")
fig.colorbar(im, ax=ax2)
fig.tight_layout()
plt.show()
with np.printoptions(precision=2, suppress=True, linewidth=120):
    print(corr)
pairs = [(i, j) for i in range(len(FIELDS)) for j in range(i)]
for i, j in sorted(pairs, key=lambda ij: -abs(corr[ij]))[:3]:
    print(f"corr({FIELDS[i]}, {FIELDS[j]}) = {corr[i, j]:+.2f}")

# %% [markdown]
# ## 2. Identifiability: what the experiment cannot determine
#
# A Duffing oscillator with an input gain `g`,
# `m x'' + c x' + k x + alpha x^3 = g u`, written as a `jaxcmsd.ODESystem`,
# started from rest and excited by the input only. Scaling `m`, `c`, `k`, `alpha`
# and `g` together leaves the motion unchanged, so no data of this experiment can
# determine all five. `parameter_identifiability` finds it without fitting
# anything: from the Jacobian of the simulated trajectories with respect to
# relative changes of the parameters at a nominal value. A singular value that is
# negligible against the largest names the direction.


# %%
def field(t, x, u, p):
    force = p["g"] * u[0] - p["c"] * x[1] - p["k"] * x[0] - p["alpha"] * x[0] ** 3
    return jnp.stack([x[1], force / p["m"]])


gain_duffing = jc.ODESystem(
    field, 2, 1, {"m": 1.0, "c": 0.3, "k": 2.0, "alpha": 0.8, "g": 1.5}
)
dt = 0.05
t = np.arange(150) * dt
u = 0.8 * sum(np.sin(w * t + p) for w, p in zip((0.7, 1.3, 2.9), (0.3, 2.1, 4.0)))
u = jnp.asarray(u)[:, None]
xs = jc.simulate_plant(gain_duffing, jnp.zeros(2), u, dt, integrator=FIXED)
duffing_data = jc.Dataset(xs, u, dt)

free5 = ("params.m", "params.c", "params.k", "params.alpha", "params.g")
ident = jc.parameter_identifiability(
    gain_duffing, duffing_data, free=free5, integrator=FIXED
)
print("singular values:", np.array2string(np.asarray(ident.singular_values)))
print("weak directions:")
for line in ident.weak():
    print("  ", line)

# %% [markdown]
# With the gain fixed (a calibrated actuator), the four others are determined: a
# fit from a wrong guess recovers them, and the identifiability at its solution
# (`ParameterFit.identifiability`, the same analysis) has no weak direction left.

# %%
free4 = free5[:4]
start = jc.replace_params(gain_duffing, {"params.k": 2.5, "params.c": 0.2})
fit4 = jc.fit_parameters(start, duffing_data, free=free4, integrator=FIXED)
print("status:", jc.status_name(fit4.status))
for name, value in zip(fit4.names, np.asarray(fit4.values)):
    print(f"{name:14} {value:.6f}  (true {gain_duffing.params[name[7:]]})")
ident4 = fit4.identifiability
print("singular values:", np.array2string(np.asarray(ident4.singular_values)))
print("weak directions:", ident4.weak())

# %% [markdown]
# ## 3. Multiple shooting: a guess whose simulation escapes
#
# Section 1's experiment without its noise (`Dataset.clean_states`), and a guess
# with `mu1 = 2` (Table I: 1/6): the restoring force of the first spring,
# `k1 x - mu1 x^3`, then vanishes at `sqrt(k1 / mu1)`, inside the experiment's
# 0.7 m initial displacement, and the simulation from this guess runs away. Single
# shooting cannot start from it; the fit says so in its status
# (`jaxcmsd.status_name`), with finite values.

# %%
clean = jc.Dataset(data.clean_states, data.inputs, data.dt)
mu_guess = jc.replace_params(true, {"mu1": 2.0})
print(f"k1 x - mu1 x^3 vanishes at x = {np.sqrt(true.k1 / 2.0):.2f} m")
single = jc.fit_parameters(
    mu_guess, clean, free=FIELDS, positive=FIELDS, integrator=FIXED
)
print("single shooting:", jc.status_name(single.status))
print("values finite:", bool(np.all(np.isfinite(np.asarray(single.values)))))

# %% [markdown]
# Multiple shooting cuts the record into segments of 100 sample intervals, each
# simulated from its own (fitted) initial state, started at the measured state: a
# segment's run is too short to escape, and continuity is imposed by a penalty.
# On noisy data the penalty leaves the estimate slightly off the least-squares
# one, and by default (`polish=True`) the shooting solution is refined by single
# shooting over the whole record. These data are noise-free: at
# Table I every residual and every defect is zero, so the shooting optimum is
# Table I itself, and `polish=False` saves the refinement's compilation.

# %%
t0 = time.perf_counter()
shot = jc.fit_parameters(
    mu_guess,
    clean,
    free=FIELDS,
    positive=FIELDS,
    shooting=jc.MultipleShooting(100, polish=False),
    integrator=FIXED,
)
print(f"fit: {time.perf_counter() - t0:.1f} s (compile included), {shot.method}")
print("status:", jc.status_name(shot.status), "after", int(shot.num_steps), "steps")
values = np.asarray(shot.values)
truth = np.array([float(getattr(true, f)) for f in FIELDS])
print(
    "largest relative error against Table I:",
    f"{np.max(np.abs(values / truth - 1)):.1e}",
)

# %% [markdown]
# ## 4. What the paper's Table III model implies about its plant
#
# The paper's identified polynomial model (Table III: A1, A2, B0 at iteration
# 3000; B1 is garbled in print, docs/ERRATA.md) is simulated under the paper's
# input from its initial state, and the CMSD is fitted to these trajectories,
# starting from Table I as printed. The masses are the question: the printed
# equations have `m2 = 2`, the errata's `table3` convention (note 4) `m2 = 0.5`.

# %%
a1, a2, b0 = (jnp.asarray(m) for m in table3_matrices(3000))
model = jc.PolynomialModel([a1, a2], [b0])
u_paper = jc.paper_input(1000, TE)
states = model.simulate(jnp.asarray(X0), u_paper)
printed = jc.CMSDParams.paper("printed")
implied = jc.fit_parameters(
    printed,
    jc.Dataset(states, u_paper, TE),
    free=FIELDS,
    positive=FIELDS,
    integrator=FIXED,
)
print("status:", jc.status_name(implied.status))
se = implied.stderr
table3 = jc.CMSDParams.paper("table3")
print(f"{'':8}{'Table I':>9}{'(table3)':>10}{'fitted':>10}{'± 1.96 se':>11}")
for name, value in zip(implied.names, np.asarray(implied.values)):
    print(
        f"{name:8}{float(getattr(printed, name)):9.4f}"
        f"{float(getattr(table3, name)):10.4f}{value:10.4f}{1.96 * se[name]:11.2g}"
    )
print("RMS state error:", np.array2string(np.asarray(implied.rmse), precision=3))
m2 = float(implied.values[FIELDS.index("m2")])
nearer = "table3 (0.5)" if abs(m2 - 0.5) < abs(m2 - 2.0) else "printed (2)"
print(f"fitted m2 = {m2:.3f}: nearer the {nearer} convention")
for name, value in zip(implied.names, np.asarray(implied.values)):
    if not np.isfinite(se[name]):
        print(f"{name} = {value:.2g}: undetermined (standard error inf)")

# %% [markdown]
# The fitted masses say which convention the Table III model was identified in:
# the printed equations with `m2 = 2`, or the errata's, in which the second
# equation is multiplied by `m2` (`m2 = 0.5`). The cubic coefficients are not a
# measurement of the springs: the Table III model has quadratic, not cubic, terms
# (eq. (22)), so the fit makes of them what the CMSD structure can. A parameter
# that the log transform lets go to zero has a vanishing derivative there, and the
# fit reports it as undetermined (an infinite standard error), not as known.

# %% [markdown]
# ## 5. Real data: the Silverbox (a measured Duffing oscillator)
#
# The shipped `jaxcmsd.systems.Duffing`, `m y'' + c y' + k y + alpha y^3 = u +
# offset`, its five parameters fitted to 8000 samples of the multisine part of the
# Silverbox record (notebook 05 describes the data). Only the output `y` is
# measured (`measure=(0,)`); the initial state is fitted. The input's gain stays 1:
# section 2's argument, only ratios to the mass are determined. The input held
# over a sample is the mean of its two ends (the measured input is band-limited,
# not a staircase). Multiple shooting over segments of 2000 samples; the
# single-shooting refinement (`polish=True`, the default, which
# `benchmarks/silverbox.py` and the test suite use) is switched off to save its
# compilation, so the estimate is the penalised shooting optimum, slightly off the
# least-squares one. `benchmarks/silverbox.py` runs the full protocol (65 062
# training samples, the scores on the arrow).
#
# The data are not part of jaxcmsd: this section runs when the environment
# variable `SILVERBOX_CSV` names `SNLS80mV.csv`, and is skipped otherwise.

# %%
FS = 610.3515625
csv = os.environ.get("SILVERBOX_CSV")
silverbox = None
if csv is None:
    print("SILVERBOX_CSV is not set: the Silverbox section is skipped.")
else:
    silverbox = jc.load_io_data(Path(csv), inputs=("V1",), outputs=("V2",), dt=1 / FS)
    print(silverbox.n_samples, "samples at", FS, "Hz")

# %%
if silverbox is not None:
    u_sb = np.asarray(silverbox.inputs[:, 0])
    y_sb = np.asarray(silverbox.outputs[:, 0])
    held = 0.5 * (u_sb + np.concatenate([u_sb[1:], u_sb[-1:]]))
    begin, n_train, n_test = 40650, 8000, 4000
    part = slice(begin, begin + n_train)
    t0 = time.perf_counter()
    sb_fit = jc.fit_parameters(
        jc.systems.Duffing(m=6e-6, c=2e-4, k=1.0, alpha=100.0, offset=0.0),
        jc.IODataset(y_sb[part], held[part], 1 / FS),
        free=("m", "c", "k", "alpha", "offset"),
        positive=("m", "k"),
        measure=(0,),
        x0=jnp.array([y_sb[begin], 0.0]),
        fit_x0=True,
        shooting=jc.MultipleShooting(2000, polish=False),
        integrator=FIXED,
        max_steps=60,
    )
    print(f"fit: {time.perf_counter() - t0:.1f} s (compile included), {sb_fit.method}")
    print("status:", jc.status_name(sb_fit.status))
    print("weak directions:", sb_fit.identifiability.weak())
    for name, value in zip(sb_fit.names, np.asarray(sb_fit.values)):
        print(f"{name:7} {value:11.4g} ± {1.96 * sb_fit.stderr[name]:.2g}")
    print(f"training RMSE: {1e3 * float(sb_fit.rmse[0]):.3f} mV")

# %% [markdown]
# One free run from the fitted initial state through the training samples and on
# over the next 4000, which the fit has not seen; the error is scored on those
# (after their first 50 samples, as in notebook 05).

# %%
if silverbox is not None:
    run = jc.simulate_plant(
        sb_fit.system,
        sb_fit.x0,
        jnp.asarray(held[begin : begin + n_train + n_test - 1, None]),
        1 / FS,
        integrator=FIXED,
    )
    y_sim = np.asarray(run[:, 0])
    y_meas = y_sb[begin : begin + n_train + n_test]
    e = (y_sim - y_meas)[n_train + 50 :]
    rmse = 1e3 * float(np.sqrt(np.mean(e**2)))
    spread = 1e3 * float(np.std(y_meas[n_train:]))
    print(f"free-run RMSE on the next {n_test - 50} samples: {rmse:.3f} mV")
    print(f"(the measured output's standard deviation there: {spread:.1f} mV)")
    window = slice(n_train + 50, n_train + 250)
    ts = np.arange(len(y_meas))[window] / FS
    fig, ax = plt.subplots(figsize=(9, 3))
    ax.plot(ts, 1e3 * y_meas[window], lw=1, label="measured")
    ax.plot(ts, 1e3 * y_sim[window], "--", lw=1, label="Duffing, free run")
    ax.plot(ts, 1e3 * (y_sim - y_meas)[window], lw=0.8, label="error")
    ax.set(xlabel="t (s)", ylabel="y (mV)", title="Silverbox, after the training part")
    ax.legend(loc="upper right")
    plt.show()

# %%
print(f"notebook: {time.perf_counter() - T_START:.1f} s")
