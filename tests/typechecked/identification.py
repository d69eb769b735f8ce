# Identification: statuses, Kronecker maps, structures and models, RLS, data and
# signals, metrics, NARX, the system interface and the shipped systems, under the
# checks. NumPy float64 inputs throughout, float32 JAX arrays in places.
import os
import warnings

import jax
import jax.numpy as jnp
import numpy as np

import jaxcmsd as jc
from jaxcmsd import systems

rng = np.random.default_rng(0)
key = jax.random.key(0)
f32 = jnp.float32

# Statuses.
assert jc.status_name(jc.SUCCESS) == "success"
assert jc.status_name(np.array([0, 1])).tolist() == ["success", "escaped"]
assert jc.run_failed(jc.ESCAPED) and not bool(jc.run_failed(jnp.int32(0)))
assert jc.run_failed(np.array([0, 3])).tolist() == [False, True]
assert jc.RESULTS[jc.RESULTS.escaped]

# Kronecker powers and monomials.
x = rng.normal(size=3)
assert jc.kron_power(x, 2).shape == (9,)
assert jc.kron_power(jnp.ones((4, 3), f32), 0).shape == (4, 1)
assert jc.input_kron(rng.normal(size=2), x, 1).shape == (6,)
assert jc.kron_gain_lift(rng.normal(size=(2, 3)), 3, 1).shape == (6, 9)
assert jc.n_monomials(3, 2) == 6 and len(jc.monomials(3, 2)) == 6
s, e = jc.kron_to_unique(3, 2), jc.unique_to_kron(3, 2)
assert s.shape == (6, 9) and e.shape == (9, 6)
assert jc.unique_monomials(x, 2).shape == (6,)

# Signals.
u_paper = jc.paper_input(50, 0.01)
assert u_paper.shape == (50, 2)
assert jc.paper_input(20, 0.01, jnp.float32).dtype == jnp.float32
assert jc.multisine_frequencies(200, 0.05, n_channels=1, n_tones=5).shape == (1, 5)
u = jc.multisine(key, 200, 0.05, n_channels=1, n_tones=5, amplitude=1.0)
assert u.shape == (200, 1)
assert jc.prbs(key, 30, n_channels=2, hold=3, dtype=f32).shape == (30, 2)

# Systems: the interface and the shipped ones.
duffing = systems.Duffing(alpha=0.3)
cmsd = systems.CMSDParams.paper("table3").check()
assert cmsd.vector_field(0.0, np.zeros(4), np.zeros(2)).shape == (4,)
assert systems.cmsd_vector_field(cmsd, jnp.zeros(4, f32), jnp.ones(2, f32)).shape == (
    4,
)
a, b = systems.linearised_plant(cmsd)
assert a.shape == (4, 4) and b.shape == (4, 2)
batch = systems.CMSDParams(k1=np.array([0.3, 0.4]))  # a batch of plants
assert batch.k1.shape == (2,)
a, b = duffing.astype(f32).linearise(np.zeros(2), np.zeros(1))
assert a.shape == (2, 2) and b.dtype == f32
ad, bd = duffing.discretise(0.1)
assert ad.shape == (2, 2) and bd.shape == (2, 1)
assert jc.zoh_discretise(np.asarray(a), np.asarray(b), 0.2)[1].shape == (2, 1)
assert duffing.on_interval(jnp.int32(0), 0.0, 0.1) is duffing
assert duffing.state_names == ("x", "v")
pend = systems.Pendulum()
assert pend.vector_field(0.0, np.array([0.1, 0.0]), np.zeros(1)).shape == (2,)
chain = systems.MassSpringChain(3, masses=np.ones(3), cubic=0.1, forced=(0, 2))
assert chain.check().vector_field(0.0, np.zeros(6), np.zeros(2)).shape == (6,)
assert chain.state_names[:2] == ("x1", "v1") and chain.input_names == ("u1", "u3")
ode = jc.ODESystem(
    lambda t, x, u, p: jnp.stack([x[1], -p["k"] * x[0] + u[0]]),
    n_states=2,
    n_inputs=1,
    params={"k": 1.0},
    names=(("q", "p"), ("f",)),
)
assert ode.vector_field(0.0, np.zeros(2), np.ones(1)).shape == (2,)
assert ode.state_names == ("q", "p") and ode.input_names == ("f",)
assert float(jc.get_param(jc.replace_params(ode, {"params.k": 2.0}), "params.k")) == 2
switched = systems.Switched(duffing, jc.replace_params(duffing, {"k": 2.0}), 1.0)
assert switched.check().vector_field(0.5, np.zeros(2), np.ones(1)).shape == (2,)
assert switched.state_names == ("x", "v")
switched.on_interval(jnp.int32(3), 0.3, 0.1)
sine = systems.SinusoidalDisturbance.random(key, 1, rms=0.1, n_tones=3)
disturbed = systems.Disturbed(duffing, sine)
assert disturbed.check().vector_field(0.2, np.zeros(2), np.zeros(1)).shape == (2,)
sampled = systems.SampledDisturbance.white(key, 10, 1, 0.1, 0.1)
assert sampled.held(jnp.int32(2)).shape == (1,)
disturbed = systems.Disturbed(duffing, sampled)
disturbed.on_interval(jnp.int32(2), 0.2, 0.1)
assert disturbed.input_names == ("u",)

# Data.
data = jc.run_experiment(duffing, np.zeros(2), np.asarray(u), 0.05)
assert data.n_samples == 200 and data.ts.shape == (201,)
noisy = jc.add_measurement_noise(data, 1e-3, jax.random.key(1))
assert noisy.clean_states.shape == (201, 2)
assert jc.Dataset(np.zeros((4, 2)), np.zeros((3, 1)), 0.1).states.shape == (4, 2)
data32 = jc.Dataset(data.states.astype(f32), data.inputs.astype(f32), 0.05)

# Metrics.
y, y_hat = rng.normal(size=(20, 2)), rng.normal(size=(20, 2))
for metric in (jc.mse, jc.vaf, jc.rmse, jc.nrmse, jc.r2, jc.fit_percent):
    assert metric(y, y_hat).shape == (2,)
assert jc.vaf(jnp.asarray(y[:, 0], f32), jnp.asarray(y_hat[:, 0], f32)).shape == ()

# Structures, models, RLS, identification.
structure = jc.Structure.unique(2, 1, 3, 0)
paper = jc.Structure.paper()
assert paper.n_params == 19 and len(paper.column_names()) == 19
full = jc.Structure.full(2, 1, 2, 1)
assert full.regressor(np.zeros(2), np.ones(1)).shape == (full.n_params,)
psi = structure.regressors(data.states, data.inputs)
assert psi.shape == (200, structure.n_params)
model, result = jc.identify(data, structure, checkpoints=(100,), block_size=50)
assert result.at(100).shape == (structure.n_params, 2) and bool(result.ok)
assert structure.from_model(structure.to_model(result.theta)).shape == (
    structure.n_params,
    2,
)
assert model.n == 2 and model.m == 1
assert model.step(np.zeros(2), np.ones(1)).shape == (2,)
assert model.predict(data.states, data.inputs).shape == (200, 2)
states, code = model.simulate(np.zeros(2), data.inputs[:10], return_status=True)
assert states.shape == (11, 2) and int(code) == jc.SUCCESS
fit = jc.evaluate_model(model, data)
assert fit.free_run_vaf.shape == (2,)
jc.identify(data32, structure, forgetting=0.99, p0=np.eye(structure.n_params))
manual = jc.PolynomialModel([np.eye(2)], [np.ones((2, 1))])
assert manual.simulate(jnp.zeros(2, f32), jnp.zeros((3, 1), f32)).shape == (4, 2)
est = jc.RecursiveLeastSquares(forgetting=0.99, p0=10.0)
state = est.init(3, 2)
state = est.update(state, rng.normal(size=3), rng.normal(size=2))
state = est.update(state, rng.normal(size=(5, 3)), rng.normal(size=(5, 2)))
assert state.theta.shape == (3, 2) and state.P.shape == (3, 3)
est.update(est.init(3, 1, f32), jnp.ones((2, 3), f32), jnp.ones((2, 1), f32))
regs, targets = rng.normal(size=(40, 3)), rng.normal(size=(40, 1))
res = jc.rls(regs, targets, theta0=np.zeros((3, 1)), checkpoints=[10, 20])
assert res.theta_at.shape == (2, 3, 1)

# Diagnostics: a zero column, a repeated one, and a sum of three.
c = rng.normal(size=(30, 4))
c = np.column_stack([c, np.zeros(30), 2 * c[:, 0], c[:, 1] + c[:, 2] + c[:, 3]])
diag = jc.regressor_diagnostics(c, [f"c{j}" for j in range(7)])
assert not diag.full_rank and len(diag.collinear_groups) == 3
assert diag.to_json()["rank"] == 4
assert jc.regressor_diagnostics(jnp.asarray(c[:, :4], f32), rtol=1e-6).full_rank

# NARX.
io = jc.IODataset(np.asarray(data.states[:-1, :1]), np.asarray(u), 0.05)
assert io[10:50].n_samples == 40 and io.ts.shape == (200,)
jc.IODataset(np.asarray(data.states[:-1, 0]), jnp.asarray(u[:, 0], f32), 0.05)
narx = jc.NARXStructure.polynomial(2, 2, 2, max_input_degree=1)
assert len(narx.term_names()) == narx.n_terms and narx.variable_names(["y"], ["f"])
assert narx.variables(io.outputs, io.inputs).shape == (198, narx.n_variables)
assert narx.phi(np.ones((3, narx.n_variables))).shape == (3, narx.n_terms)
assert narx.select(np.array([0, 1, 2])).n_terms == 3
phi, targets = narx.regressors(io)
with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    nmodel = jc.fit_narx(io, narx)
    chosen = jc.frols(io, narx, max_terms=4)
    jc.stlsq(io, narx, threshold=1e-3)
assert chosen.model.theta.shape == (chosen.n_terms, 1) and chosen.names
assert nmodel.predict(io).shape == (198, 1) and "y[k] =" in nmodel.equations()
out, code = nmodel.free_run(io, return_status=True)
assert out.shape == (200, 1)
assert nmodel.simulate(io.inputs, io.outputs[:2], escape_radius=1e6).shape == (200, 1)
report = jc.evaluate_narx(nmodel, io, escape_radius=10.0)
assert report.free_run.fit_percent.shape == (1,) and report.simulated.shape == (200, 1)
assert jc.FitMetrics.of(np.asarray(y), np.asarray(y_hat)).mse.shape == (2,)
raw = nmodel.unstandardise(0.0, np.array([2.0]), 0.1, 1.0)
assert raw.theta.shape[1] == 1
companion = nmodel.to_polynomial_model()
assert nmodel.companion_state(io.outputs, io.inputs, 5).shape == (companion.n,)
refined = jc.refine_free_run(nmodel, io[:60], max_steps=1, windows=[60])
assert refined.rmse.shape == (2,) and refined.steps.shape == (1,)

# The compilation cache (last: it changes JAX's configuration).
with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    assert isinstance(jc.faster_cpu_compiles(), tuple)
    cache = os.path.join(os.environ.get("JAXCMSD_TMP", "."), "cache")
    jc.enable_compilation_cache(cache, min_compile_seconds=1)
    jc.compilation_cache_dir()
    assert isinstance(jc.compilation_cache_callbacks(), bool)
    assert isinstance(jc.cache_programs_with_callbacks(), bool)

# Subspace identification.
rng_s = np.random.default_rng(7)
u_s = rng_s.normal(size=(300, 1))
y_s = np.zeros((300, 1))
x_s = np.zeros(2)
for k in range(300):
    y_s[k] = x_s[0]
    x_s = np.array([[0.9, 0.2], [-0.2, 0.9]]) @ x_s + np.array([0.0, 1.0]) * u_s[k, 0]
y_s += 0.01 * rng_s.normal(size=y_s.shape)
lin = jc.n4sid(jc.IODataset(y_s, u_s, 0.1), 2, block_rows=5, kalman=True)
assert lin.markov_parameters(5).shape == (5, 1, 1) and lin.order == 2
assert lin.simulate(u_s).shape == (300, 1)
assert lin.simulate(u_s, np.zeros(2)).shape == (300, 1)
