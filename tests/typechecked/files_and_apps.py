# Files and applications under the checks: jaxcmsd.io (and its writes), the saved
# results and loaders, jaxcmsd.plot, a few studies and figures of jaxcmsd.paper,
# and the command line. Float32 JAX arrays for the files and plots; float64 for the
# paper's studies (its own experiment cannot be identified in float32).
import contextlib
import io
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib
import numpy as np

import jaxcmsd.cli
import jaxcmsd.paper as jp
from jaxcmsd import io as jio, plot

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

tmp = Path(os.environ.get("JAXCMSD_TMP", "."))
x32 = jnp.arange(6.0, dtype=jnp.float32).reshape(3, 2)
x64 = np.linspace(0.0, 1.0, 6).reshape(3, 2)

# --- jaxcmsd.io ----------------------------------------------------------------------
assert jio.excerpt("x" * 200, 40).startswith("'xxx")
assert jio.max_file_bytes() > 0 and jio.max_file_bytes(10) == 10
jio.check_writable(tmp / "a.npz")
jio.check_folder_writable(str(tmp / "sub"))
jio.save_npz(tmp / "a.npz", {"x": x32, "y": x64, "k": 3}, meta={"what": "test"})
assert set(jio.read_npz(tmp / "a.npz")) == {"x", "y", "k", jio.FORMAT_KEY}
arrays, header = jio.load_npz(str(tmp / "a.npz"), max_bytes=1 << 20)
assert arrays["x"].dtype == np.float32 and header["meta"] == {"what": "test"}
assert jio.check_readable(tmp / "a.npz") == tmp / "a.npz"
jio.save_json(tmp / "a.json", {"n": 3})
jio.atomic_write(str(tmp / "b.txt"), lambda f: f.write(b"hello"))
jio.write_together(
    [(tmp / "c.json", lambda p: jio.save_json(p, [1])),
     (str(tmp / "d.txt"), lambda p: Path(p).write_text("d"))]
)  # fmt: skip
with jio.cleanup_on_termination():
    pass
with jio.staged_folder(tmp / "run", "report.json") as staging:
    jio.save_json(staging / "report.json", {"ok": True})
assert (tmp / "run" / "report.json").is_file()

# --- saved results and loaders --------------------------------------------------------
model = jaxcmsd.PolynomialModel(
    [0.9 * jnp.eye(2, dtype=jnp.float32)], [jnp.ones((2, 1), jnp.float32)]
)
jaxcmsd.save_model(tmp / "m.npz", model, {"by": "script"})
assert isinstance(jaxcmsd.load_model(tmp / "m.npz"), jaxcmsd.PolynomialModel)
assert jaxcmsd.read_header(str(tmp / "m.npz")).kind == "model"
structure = jaxcmsd.NARXStructure.polynomial(1, 1, 2)
narx = jaxcmsd.NARXModel(structure, np.zeros((structure.n_terms, 1)))
jaxcmsd.save_model(tmp / "narx.npz", narx)
assert isinstance(jaxcmsd.load_model(tmp / "narx.npz"), jaxcmsd.NARXModel)
jaxcmsd.save_gains(tmp / "g.npz", (x64[:2], np.zeros((2, 4))))
with jax.enable_x64(True):  # float64 gains load in 64-bit mode only
    assert len(jaxcmsd.load_gains(tmp / "g.npz")) == 2
jaxcmsd.save_gains(tmp / "g32.npz", [jnp.ones((1, 2), jnp.float32)])
states = jnp.cos(jnp.arange(84, dtype=jnp.float32)).reshape(21, 4)
data = jaxcmsd.Dataset(states, jnp.ones((20, 2), jnp.float32), 0.01)
jaxcmsd.save_dataset(tmp / "data.npz", data)
assert jaxcmsd.load_dataset(tmp / "data.npz").states.dtype == jnp.float32
csv = tmp / "io.csv"
csv.write_text("u,y,dt\n" + "".join(f"{k},{k * 0.5},0.1\n" for k in range(8)))
io_data = jaxcmsd.load_io_data(csv, inputs="u", outputs=["y"])
assert io_data.outputs.shape == (8, 1)
io_data = jaxcmsd.load_io_data(
    tmp / "data.npz", inputs=("inputs:0", "inputs:1"), outputs="states:0", dt=0.01,
    max_samples=100,
)  # fmt: skip
assert io_data.inputs.shape == (20, 2)

# --- jaxcmsd.plot ---------------------------------------------------------------------
ts = jnp.arange(21, dtype=jnp.float32) * 0.01
fig = plot.trajectory(ts, data.states, data.inputs, label="run")
plot.trajectory(
    np.asarray(ts), np.stack([np.asarray(data.states)] * 2), axes=fig.axes[:4]
)
plt.close(fig)
fig = plot.identification_fit(
    ts, data.states, one_step=data.states, free_run=np.asarray(data.states),
    state_names=["a", "b", "c", "d"],
)  # fmt: skip
plt.close(fig)
grid = np.linspace(-1.0, 1.0, 3)
fig = plot.region_of_attraction(grid, grid[:2], np.array([0, 1, 0, 2, 0, 0]))
plt.close(fig)
fig = plot.region_of_attraction(
    grid, grid, np.zeros((3, 3)), names={0: "ok"}, title="t", ax=plt.subplots()[1]
)
plt.close(fig)
history = jaxcmsd.TuningHistory(
    np.array([1.0, 0.5]), np.array([1.2, np.nan]), np.array([0, 0]), np.array([0, 1]),
    np.zeros((2, 4, 4)), np.zeros((2, 2, 2)), np.zeros((2, 2, 4)),
    np.array([True, False]),
)  # fmt: skip
plt.close(plot.tuning_history(history))

# --- jaxcmsd.paper --------------------------------------------------------------------
assert jp.ReproduceConfig(quick=True).n_samples == 500
assert jp.experiment_file("printed").endswith(".npz")
with jax.enable_x64(True):
    a1, a2, b0 = jp.table3_matrices(2500)
    experiment = jp.paper_experiment(
        n_samples=30, x0=np.asarray(jp.PAPER_X0), key=jax.random.key(1),
        noise_std=1e-6,
    )  # fmt: skip
    assert experiment.states.shape == (31, 4)
    n = 200
    ident = jp.identify_paper("table3", n, jnp.float64)
    assert jp.table2(ident).convention == "table3"
    assert jp.table3(ident).row("a11").name == "a11"
    assert jp.checkpoints_for(n) == ident.checkpoints
    models = jp.multisine_models(n, jnp.float64)
    g = jp.gains(ident.model, models, np.float64)
    designs = jp.designs_for(g)
    assert set(jp.designs_for(g, u_max=5.0)) == set(designs)
    chosen = {k: designs[k] for k in ("printed K1", "degree-3 model: K1 + K2 + K3")}
    loop = jp.paper_loop(chosen, 20, jnp.float64)
    roa = jp.region_of_attraction(chosen, 2, 1.0, 20, jnp.float64)
    assert roa.n_grid == 2 and isinstance(roa.finding, str)
    assert jp.roa_finding(roa) == roa.finding
    beyond = jp.beyond_paper("printed", n, jnp.float64, jax.random.key(0))
    assert beyond.to_json()["convention"] == "printed"
    assert jp.multisine_design(n)["n_tones"] >= 1
    assert jp.tuning_finding([]) == ""
    jp.plot_open_loop({"paper": ident.dataset}, tmp / "open.png")
    jp.plot_identification(
        ident.dataset.ts, ident.dataset.states, {"model": ident.dataset.states}, 0,
        str(tmp / "x1.png"), "x1",
    )  # fmt: skip
    loop_ts = np.arange(21) * 0.01
    jp.plot_control_signals(loop_ts, loop.rollouts, tmp / "u.png")
    jp.plot_closed_loop_states(loop_ts, loop.rollouts, tmp / "x.png")
    jp.plot_region_of_attraction(roa.grid, roa.maps, tmp / "roa.png", 0.1)
    jp.plot_tuning_history({"h": history}, tmp / "h.png")

# --- the command line -----------------------------------------------------------------
with jaxcmsd.cli.one_line_warnings("script"):
    pass
out, err = io.StringIO(), io.StringIO()
# In 64-bit mode, as the `jaxcmsd` command runs it.
with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), jax.enable_x64():
    sim = f"simulate --paper --samples 200 --out {tmp / 'sim.npz'}"
    assert jaxcmsd.cli.main(sim.split()) == 0, err.getvalue()
    ident_line = f"identify --data {tmp / 'sim.npz'} --out {tmp / 'sim_model.npz'}"
    assert jaxcmsd.cli.main(ident_line.split()) == 0, err.getvalue()
    design = ["design", "--model", str(tmp / "missing.npz"), "--out", "g.npz"]
    assert jaxcmsd.cli.main(design) == 2  # a user error: one line, exit code 2
assert "missing.npz: no such file" in err.getvalue(), err.getvalue()
