"""The pipeline subcommands `simulate -> identify -> design -> sweep / tune`, run
in-process at tiny sizes and checked against the library called directly, on the
paper's CMSD and on other systems (`--system`, `--param`, `--coords`); and every user
error is one line on stderr with exit code 2."""

import contextlib
import io
import json
import re
import subprocess
import sys

import jax
import numpy as np
import pytest

import jaxcmsd
import jaxcmsd.paper
from jaxcmsd import cli
from jaxcmsd.cli import COMMANDS
from jaxcmsd.io import FORMAT_KEY
from jaxcmsd.systems import Duffing, MassSpringChain

N_SAMPLES = 500
CONVENTION = "table3"
STEPS = 100
DT = 0.01


def _run(line: str) -> tuple[str, str]:
    """`jaxcmsd LINE` in-process (LINE split at spaces; the temporary paths have
    none); returns (stdout, stderr), asserting success."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli.main(line.split())
    assert code == 0, err.getvalue()
    return out.getvalue(), err.getvalue()


def _multisine():
    return np.asarray(
        jaxcmsd.multisine(jax.random.key(0), N_SAMPLES, DT, amplitude=1.0)
    )


@pytest.fixture(scope="module")
def chain(tmp_path_factory):
    """One run of the whole pipeline; its files are shared by the tests below.

    The paper's experiment is identified as in the paper; the controller chain runs
    on a multisine experiment read from CSV, since the paper's input (u2 = 0.6 u1) is
    not persistently exciting and its B0 is nearly rank deficient (ERRATA note 7)."""
    d = tmp_path_factory.mktemp("chain")
    names = ("paper.npz", "paper_model.npz", "fit.json", "inputs.csv", "data.npz")
    names += ("model.npz", "gains.npz", "sweep.json", "tuned.json", "tuned_gains.npz")
    f = {name.split(".")[0]: d / name for name in names}
    f["dir"] = d
    np.savetxt(f["inputs"], _multisine(), delimiter=",", fmt="%.17g",
               header="u1,u2", comments="")  # fmt: skip
    common = f"--convention {CONVENTION}"
    sizes = f"--steps {STEPS} --extent 1 {common}"
    out = {}
    out["simulate"] = _run(
        f"simulate --paper --samples {N_SAMPLES} {common} --out {f['paper']}"
    )
    out["identify"] = _run(
        f"identify --data {f['paper']} --out {f['paper_model']} --report {f['fit']}"
    )
    _run(f"simulate --inputs {f['inputs']} {common} --out {f['data']}")
    _run(f"identify --data {f['data']} --out {f['model']}")
    out["design"] = _run(f"design --model {f['model']} --out {f['gains']}")
    out["sweep"] = _run(
        f"sweep --gains {f['gains']} --grid 3 {sizes} --out {f['sweep']}"
    )
    out["tune"] = _run(
        f"tune --model {f['model']} --train 4 --test 4 --iterations 1 {sizes} "
        f"--out {f['tuned']} --gains-out {f['tuned_gains']}"
    )
    return f, out


def _plant():
    return jaxcmsd.CMSDParams.paper(CONVENTION)


def test_simulate_paper_is_the_paper_experiment(chain):
    f, out = chain
    data = jaxcmsd.load_dataset(f["paper"])
    want = jaxcmsd.paper.paper_experiment(convention=CONVENTION, n_samples=N_SAMPLES)
    assert data.states.shape == (N_SAMPLES + 1, 4) and data.states.dtype == np.float64
    np.testing.assert_allclose(data.states, want.states, rtol=0, atol=1e-13)
    np.testing.assert_array_equal(data.inputs, want.inputs)
    assert float(data.dt) == DT
    config = jaxcmsd.read_header(f["paper"]).config
    assert config["command"] == "simulate" and config["convention"] == CONVENTION
    assert config["params"]["m2"] == 0.5 and config["x0"] == list(
        jaxcmsd.paper.PAPER_X0
    )
    assert f"simulated {N_SAMPLES} samples" in out["simulate"][0]


def test_simulate_from_csv_is_run_experiment(chain):
    f, _ = chain
    data = jaxcmsd.load_dataset(f["data"])
    u = _multisine()
    want = jaxcmsd.run_experiment(_plant(), np.asarray(jaxcmsd.paper.PAPER_X0), u, DT)
    np.testing.assert_array_equal(data.inputs, u)  # 17 digits: exact
    np.testing.assert_allclose(data.states, want.states, rtol=0, atol=1e-13)
    assert jaxcmsd.read_header(f["data"]).config["inputs"] == str(f["inputs"])


def test_simulate_multisine_is_the_main_jobs_input(tmp_path):
    target = tmp_path / "ms.npz"
    _run(f"simulate --multisine --samples {N_SAMPLES} --seed 3 --out {target}")
    got = jaxcmsd.load_dataset(target)
    design = jaxcmsd.paper.multisine_design(N_SAMPLES, DT)
    u = jaxcmsd.multisine(jax.random.key(3), N_SAMPLES, DT, **design)
    want = jaxcmsd.run_experiment(
        jaxcmsd.CMSDParams(), np.asarray(jaxcmsd.paper.PAPER_X0), u, DT
    )
    np.testing.assert_array_equal(got.inputs, u)
    np.testing.assert_allclose(got.states, want.states, rtol=0, atol=1e-13)
    config = jaxcmsd.read_header(target).config
    assert config["inputs"] == {"multisine": design, "seed": 3}
    # Persistently exciting: the degree-3 structure is identifiable, so identify
    # prints no warning (the paper's input gets one: see the next test).
    _, err = _run(f"identify --data {target} --structure unique:3:1 "
                  f"--out {tmp_path / 'm.npz'}")  # fmt: skip
    assert err == ""


def test_identify_warns_when_the_regressor_is_rank_deficient(chain):
    f, out = chain
    _, err = out["identify"]
    assert err.count("\n") == 1 and err.startswith("jaxcmsd identify: warning:")
    assert "rank 13 of 19" in err and "simulate --multisine" in err
    regressor = json.loads(f["fit"].read_text())["regressor"]
    assert (regressor["rank"], regressor["n_columns"]) == (13, 19)
    assert regressor["condition"] == "inf"  # rank deficient


def test_simulate_from_npz_inputs(chain, tmp_path):
    f, _ = chain
    want = jaxcmsd.load_dataset(f["data"])
    np.savez(tmp_path / "u.npz", inputs=_multisine())
    for source in (tmp_path / "u.npz", f["data"]):  # plain arrays; a saved dataset
        target = tmp_path / f"from_{source.stem}.npz"
        _run(f"simulate --inputs {source} --convention {CONVENTION} --out {target}")
        got = jaxcmsd.load_dataset(target)
        np.testing.assert_array_equal(got.inputs, want.inputs)
        np.testing.assert_array_equal(got.states, want.states)


def test_identify_is_rls_on_the_dataset(chain):
    f, out = chain
    data = jaxcmsd.load_dataset(f["paper"])
    want, _ = jaxcmsd.identify(data, jaxcmsd.Structure.paper())
    got = jaxcmsd.load_model(f["paper_model"])
    assert len(got.A) == 2 and len(got.B) == 2
    for g, w in zip(got.A + got.B, want.A + want.B):
        np.testing.assert_allclose(g, w, rtol=1e-12, atol=1e-14)
    fit = jaxcmsd.evaluate_model(want, data)
    report = json.loads(f["fit"].read_text())
    np.testing.assert_allclose(report["one_step"]["vaf"], fit.one_step_vaf)
    np.testing.assert_allclose(report["free_run"]["mse"], fit.free_run_mse)
    assert report["free_run"]["status"] == "success"
    assert min(report["free_run"]["vaf"]) > 99.9
    config = jaxcmsd.read_header(f["paper_model"]).config
    assert config["structure"] == "paper" and config["n_params"] == 19
    assert config["data_sha256"] == jaxcmsd.read_header(f["paper"]).sha256
    stdout = out["identify"][0]
    assert "one-step VAF" in stdout and "free-run MSE" in stdout


def test_identify_unique_structure(chain, tmp_path):
    f, _ = chain
    _run(
        f"identify --data {f['data']} --structure unique:2:1 --out {tmp_path / 'm.npz'}"
    )
    model = jaxcmsd.load_model(tmp_path / "m.npz")
    structure = jaxcmsd.Structure.unique(4, 2, 2, 1)
    want, _ = jaxcmsd.identify(jaxcmsd.load_dataset(f["data"]), structure)
    assert len(model.A) == 2 and len(model.B) == 2
    np.testing.assert_allclose(model.A[0], want.A[0], rtol=1e-12, atol=1e-14)


def test_design_is_dlqr_then_kronecker_gains(chain, tmp_path):
    f, out = chain
    model = jaxcmsd.load_model(f["model"])
    Q, R = np.eye(4), 0.01 * np.eye(2)
    k1 = jaxcmsd.lqr_gain(model.A[0], model.B[0], Q, R)
    gains = jaxcmsd.load_gains(f["gains"])
    assert len(gains) == 2
    np.testing.assert_allclose(gains[0], k1, rtol=1e-12)
    k2 = jaxcmsd.kronecker_gains(model, k1, 2)[1]
    np.testing.assert_allclose(gains[1], k2, rtol=1e-10, atol=1e-12)
    radius = np.max(np.abs(np.linalg.eigvals(model.A[0] - model.B[0] @ k1)))
    assert radius < 1 and f"{radius:.6g}" in out["design"][0]
    # Other weights, degree 1.
    _run(
        f"design --model {f['model']} --q-diag 2,1,0.5,0 --r-diag 0.1,0.2 "
        f"--degree 1 --out {tmp_path / 'g.npz'}"
    )
    (got,) = jaxcmsd.load_gains(tmp_path / "g.npz")
    want = jaxcmsd.lqr_gain(
        model.A[0], model.B[0], np.diag([2, 1, 0.5, 0]), np.diag([0.1, 0.2])
    )
    np.testing.assert_allclose(got, want, rtol=1e-12)
    assert jaxcmsd.read_header(tmp_path / "g.npz").config["q_diag"] == [2, 1, 0.5, 0]


def test_sweep_is_the_library_sweep(chain):
    f, out = chain
    report = json.loads(f["sweep"].read_text())
    controller = jaxcmsd.PolynomialController(jaxcmsd.load_gains(f["gains"]))
    x0s = jaxcmsd.initial_state_grid(1.0, 3)
    # The CLI's default integrator: one fixed Tsit5 step per sample.
    result = jaxcmsd.sweep(controller, jaxcmsd.Scenarios(x0s, _plant()), STEPS, dt=DT,
                           integrator=jaxcmsd.Integrator.fixed_step())  # fmt: skip
    want = jaxcmsd.summarise(result)
    assert report["summary"]["counts"] == want["counts"]
    assert report["summary"]["n"] == 9 == sum(want["counts"].values())
    assert report["summary"]["success_rate"] == want["success_rate"]
    runs = report["runs"]
    np.testing.assert_array_equal(runs["x0"], x0s)
    names, counts = np.unique(runs["status"], return_counts=True)
    assert dict(zip(names.tolist(), counts.tolist())) == want["counts"]
    np.testing.assert_allclose(runs["cost"], result.cost, rtol=1e-12)
    np.testing.assert_allclose(runs["final_state"], result.final_states, atol=1e-12)
    # The design on the multisine model holds every start within 1 m (none fails).
    assert report["summary"]["failure_rate"] == 0
    assert report["config"]["initial_states"] == {"grid": 3, "extent": 1.0}
    assert "9 runs of 100 steps" in out["sweep"][0]


def test_sweep_random_initial_states(chain, tmp_path):
    f, _ = chain
    _run(
        f"sweep --gains {f['gains']} --random 9 --seed 3 --extent 1 "
        f"--steps {STEPS} --u-max 5 --convention {CONVENTION} "
        f"--out {tmp_path / 's.json'}"
    )
    report = json.loads((tmp_path / "s.json").read_text())
    want = jaxcmsd.sample_initial_states(jax.random.key(3), 9, 1.0)
    np.testing.assert_array_equal(report["runs"]["x0"], want)
    assert report["config"]["u_max"] == 5.0
    assert sum(report["summary"]["counts"].values()) == 9


def test_tune_reports_baseline_and_tuned(chain):
    f, out = chain
    report = json.loads(f["tuned"].read_text())
    model = jaxcmsd.load_model(f["model"])
    # The baseline independently: the paper's weights on the held-out states.
    _, k_test = jax.random.split(jax.random.key(0))
    test = jaxcmsd.Scenarios(jaxcmsd.sample_initial_states(k_test, 4, 1.0), _plant())
    controller = jaxcmsd.LQRDesign(model, 2)(np.eye(4), 0.01 * np.eye(2))
    fixed = jaxcmsd.Integrator.fixed_step()  # the CLI's default integrator
    runs = jaxcmsd.closed_loop_runs(controller, test, STEPS, dt=DT, integrator=fixed)
    baseline = float(jaxcmsd.settling_cost(DT)(runs))
    assert report["baseline"]["test_loss"] == pytest.approx(baseline, rel=1e-9)
    assert report["history"]["test_loss"][0] == report["baseline"]["test_loss"]
    assert report["tuned"]["test_loss"] <= report["baseline"]["test_loss"]
    assert len(report["history"]["loss"]) == 2  # iterates 0 and 1
    best = report["tuned"]["best_iteration"]
    assert report["tuned"]["test_loss"] == report["history"]["test_loss"][best]
    np.testing.assert_allclose(np.diag(report["tuned"]["Q"]),
                               report["history"]["q_diag"][best])  # fmt: skip
    gains = jaxcmsd.load_gains(f["tuned_gains"])
    assert len(gains) == 2
    for g, w in zip(gains, report["tuned"]["gains"]):
        np.testing.assert_array_equal(g, w)
    assert jaxcmsd.read_header(f["tuned_gains"]).config["objective"] == "settling"
    assert "held-out settling objective" in out["tune"][0]


# --- Other systems: --system, --param, --coords -------------------------------------

SMALL = 300  # samples of the other systems' experiments (few compiles, short runs)


def _design(n_samples: int, m: int) -> dict:
    """The CLI's multisine for m inputs: the main job's, with at most as many tones
    per channel as give every channel distinct frequency lines."""
    design = dict(jaxcmsd.paper.multisine_design(n_samples, DT))
    lines = int(design["f_max"] * n_samples * DT)
    design["n_tones"] = min(design["n_tones"], max(1, lines // m - 1))
    return design


def _multisine_for(n_samples: int, m: int, seed: int = 0):
    design = _design(n_samples, m)
    key = jax.random.key(seed)
    return np.asarray(jaxcmsd.multisine(key, n_samples, DT, n_channels=m, **design))


@pytest.fixture(scope="module")
def duffing(tmp_path_factory):
    """simulate -> identify -> design -> sweep on the Duffing oscillator."""
    d = tmp_path_factory.mktemp("duffing")
    f = {k: d / f"{k}.{e}" for k, e in (("data", "npz"), ("model", "npz"),
         ("fit", "json"), ("gains", "npz"), ("sweep", "json"),
         ("tuned", "json"))}  # fmt: skip
    f["dir"] = d
    out = {}
    out["simulate"] = _run(
        f"simulate --system duffing --multisine --samples {SMALL} --out {f['data']}"
    )
    out["identify"] = _run(
        f"identify --data {f['data']} --structure unique:3:1 --out {f['model']} "
        f"--report {f['fit']}"
    )
    out["design"] = _run(f"design --model {f['model']} --out {f['gains']}")
    out["sweep"] = _run(
        f"sweep --system duffing --gains {f['gains']} --grid 3 --extent 1 "
        f"--steps {STEPS} --integrator adaptive --out {f['sweep']}"
    )
    out["tune"] = _run(
        f"tune --system duffing --model {f['model']} --train 2 --test 2 "
        f"--iterations 1 --steps 50 --extent 1 --out {f['tuned']}"
    )
    return f, out


def test_duffing_simulate_is_run_experiment(duffing):
    f, out = duffing
    data = jaxcmsd.load_dataset(f["data"])
    u = _multisine_for(SMALL, 1)
    want = jaxcmsd.run_experiment(Duffing(), np.zeros(2), u, DT)  # x0 default: 0
    assert data.states.shape == (SMALL + 1, 2) and data.inputs.shape == (SMALL, 1)
    np.testing.assert_array_equal(data.inputs, u)
    np.testing.assert_allclose(data.states, want.states, rtol=0, atol=1e-13)
    config = jaxcmsd.read_header(f["data"]).config
    assert config["system"] == "duffing" and "convention" not in config
    assert config["inputs"] == {"multisine": _design(SMALL, 1), "seed": 0}
    assert config["params"] == {
        "m": 1.0,
        "c": 0.2,
        "k": 1.0,
        "alpha": 0.5,
        "gain": 1.0,
        "offset": 0.0,
    }
    assert config["integrator"] == "adaptive"
    assert "(dt = 0.01 s, duffing plant)" in out["simulate"][0]
    # --integrator fixed: one Tsit5 step per sample instead of adaptive Dopri8.
    target = f["dir"] / "fixed.npz"
    _run(f"simulate --system duffing --integrator fixed --inputs {f['data']} "
         f"--out {target}")  # fmt: skip
    fixed = jaxcmsd.Integrator.fixed_step()
    want = jaxcmsd.run_experiment(Duffing(), np.zeros(2), u, DT, integrator=fixed)
    np.testing.assert_allclose(
        jaxcmsd.load_dataset(target).states, want.states, rtol=0, atol=1e-14
    )
    assert jaxcmsd.read_header(target).config["integrator"] == "fixed"


def test_duffing_identify_design_sweep(duffing):
    f, out = duffing
    report = json.loads(f["fit"].read_text())
    assert report["states"] == ["x", "v"]  # the system's names, from the data
    assert min(report["free_run"]["vaf"]) > 99
    model = jaxcmsd.load_model(f["model"])
    assert (model.n, model.m) == (2, 1)
    gains = jaxcmsd.load_gains(f["gains"])
    assert [g.shape for g in gains] == [(1, 2), (1, 4)]
    k1 = jaxcmsd.lqr_gain(model.A[0], model.B[0], np.eye(2), 0.01 * np.eye(1))
    np.testing.assert_allclose(gains[0], k1, rtol=1e-12)
    # The sweep: the library's, with the adaptive integrator asked for.
    sweep = json.loads(f["sweep"].read_text())
    x0s = jaxcmsd.initial_state_grid(1.0, 3, n_states=2, coords=(0, 1))
    result = jaxcmsd.sweep(
        jaxcmsd.PolynomialController(gains),
        jaxcmsd.Scenarios(x0s, Duffing()),
        STEPS,
        dt=DT,
        integrator=jaxcmsd.Integrator(),
    )
    np.testing.assert_array_equal(sweep["runs"]["x0"], x0s)
    np.testing.assert_allclose(sweep["runs"]["cost"], result.cost, rtol=1e-12)
    assert sweep["summary"] == jaxcmsd.summarise(result)
    assert sweep["summary"]["failure_rate"] == 0
    config = sweep["config"]
    assert config["system"] == "duffing" and config["coords"] == [0, 1]
    assert config["integrator"] == "adaptive"
    assert "9 runs of 100 steps" in out["sweep"][0]


def test_duffing_tune(duffing):
    f, out = duffing
    report = json.loads(f["tuned"].read_text())
    model = jaxcmsd.load_model(f["model"])
    # The paper's weights with the Duffing's dimensions, Q = I2, R = 0.01 I1.
    np.testing.assert_array_equal(report["baseline"]["Q"], np.eye(2))
    np.testing.assert_allclose(report["baseline"]["R"], [[0.01]], rtol=1e-15)
    assert np.shape(report["tuned"]["R"]) == (1, 1)
    _, k_test = jax.random.split(jax.random.key(0))
    x0s = jaxcmsd.sample_initial_states(k_test, 2, 1.0, n_states=2, coords=(0, 1))
    controller = jaxcmsd.LQRDesign(model, 2)(np.eye(2), 0.01 * np.eye(1))
    runs = jaxcmsd.closed_loop_runs(
        controller,
        jaxcmsd.Scenarios(x0s, Duffing()),
        50,
        dt=DT,
        integrator=jaxcmsd.Integrator.fixed_step(),
    )
    objective = jaxcmsd.settling_cost(DT, Q=np.eye(2), R=0.01 * np.eye(1))
    baseline = float(objective(runs))
    assert report["baseline"]["test_loss"] == pytest.approx(baseline, rel=1e-9)
    assert report["config"]["system"] == "duffing"
    assert report["config"]["coords"] == [0, 1]
    assert "held-out settling objective" in out["tune"][0]


def test_chain_simulate_from_multisine_and_csv(tmp_path):
    chain3 = MassSpringChain(3)
    u = _multisine_for(SMALL, 3)
    want = jaxcmsd.run_experiment(chain3, np.zeros(6), u, DT)
    _run(f"simulate --system chain:3 --multisine --samples {SMALL} "
         f"--out {tmp_path / 'ms.npz'}")  # fmt: skip
    np.savetxt(tmp_path / "u.csv", u, delimiter=",", fmt="%.17g",
               header="u1,u2,u3", comments="")  # fmt: skip
    _run(f"simulate --system chain:3 --inputs {tmp_path / 'u.csv'} "
         f"--out {tmp_path / 'csv.npz'}")  # fmt: skip
    for name in ("ms.npz", "csv.npz"):
        data = jaxcmsd.load_dataset(tmp_path / name)
        assert data.states.shape == (SMALL + 1, 6) and data.inputs.shape == (SMALL, 3)
        np.testing.assert_array_equal(data.inputs, u)
        np.testing.assert_allclose(data.states, want.states, rtol=0, atol=1e-13)
    config = jaxcmsd.read_header(tmp_path / "ms.npz").config
    assert config["system"] == "chain:3"
    # 9 frequency lines up to 3 Hz: 2 distinct tones for each of the 3 inputs.
    assert config["inputs"]["multisine"]["n_tones"] == 2
    assert config["params"]["masses"] == [1.0, 1.0, 1.0]


def test_param_changes_the_simulated_plant(duffing, tmp_path):
    f, _ = duffing
    u = _multisine_for(SMALL, 1)
    target = tmp_path / "stiff.npz"
    _run(f"simulate --system duffing --param alpha=2 --param c=0.5 --multisine "
         f"--samples {SMALL} --out {target}")  # fmt: skip
    got = jaxcmsd.load_dataset(target)
    want = jaxcmsd.run_experiment(Duffing(alpha=2.0, c=0.5), np.zeros(2), u, DT)
    np.testing.assert_allclose(got.states, want.states, rtol=0, atol=1e-13)
    default = jaxcmsd.load_dataset(f["data"])
    assert np.max(np.abs(got.states - default.states)) > 1e-3
    config = jaxcmsd.read_header(target).config
    assert config["params"]["alpha"] == 2.0 and config["params"]["c"] == 0.5
    assert config["param_overrides"] == {"alpha": 2.0, "c": 0.5}
    # An array parameter: one value per mass.
    _run(f"simulate --system chain:3 --param masses=1,2,3 --multisine "
         f"--samples {SMALL} --out {tmp_path / 'c.npz'}")  # fmt: skip
    got = jaxcmsd.load_dataset(tmp_path / "c.npz")
    chain3 = MassSpringChain(3, masses=np.array([1.0, 2.0, 3.0]))
    want = jaxcmsd.run_experiment(chain3, np.zeros(6), _multisine_for(SMALL, 3), DT)
    np.testing.assert_allclose(got.states, want.states, rtol=0, atol=1e-13)
    config = jaxcmsd.read_header(tmp_path / "c.npz").config
    assert config["params"]["masses"] == [1.0, 2.0, 3.0]


def test_param_applies_after_the_convention(chain, tmp_path):
    """table3 is m2 = 0.5; --param m2=2 on top of it is the printed plant."""
    f, _ = chain
    target = tmp_path / "p.npz"
    _run(f"simulate --paper --samples {N_SAMPLES} --convention table3 --param m2=2 "
         f"--out {target}")  # fmt: skip
    want = jaxcmsd.paper.paper_experiment(convention="printed", n_samples=N_SAMPLES)
    got = jaxcmsd.load_dataset(target)
    np.testing.assert_allclose(got.states, want.states, rtol=0, atol=1e-13)
    table3 = jaxcmsd.load_dataset(f["paper"])
    assert np.max(np.abs(got.states - table3.states)) > 1e-3
    config = jaxcmsd.read_header(target).config
    assert config["convention"] == "table3" and config["params"]["m2"] == 2.0


def test_sweep_coords(chain, tmp_path):
    f, _ = chain
    _run(
        f"sweep --gains {f['gains']} --grid 3 --coords 1,3 --extent 1 "
        f"--steps {STEPS} --convention {CONVENTION} --out {tmp_path / 's.json'}"
    )
    report = json.loads((tmp_path / "s.json").read_text())
    want = jaxcmsd.initial_state_grid(1.0, 3, coords=(1, 3))  # the velocities
    np.testing.assert_array_equal(report["runs"]["x0"], want)
    assert report["config"]["coords"] == [1, 3]
    assert sum(report["summary"]["counts"].values()) == 9
    # The default for the CMSD is its displacements (x1, x2).
    assert json.loads(f["sweep"].read_text())["config"]["coords"] == [0, 2]


@pytest.mark.parametrize("command", list(COMMANDS))
def test_help(command, capsys):
    with pytest.raises(SystemExit) as info:
        cli.main([command, "--help"])
    assert info.value.code == 0
    text = capsys.readouterr().out
    assert text.startswith(f"usage: jaxcmsd {command}") and "--out" in text


def test_help_from_the_console():
    proc = subprocess.run(
        [sys.executable, "-m", "jaxcmsd.cli", "--help"], capture_output=True, text=True
    )
    assert proc.returncode == 0
    commands = ("reproduce", "simulate", "identify", "design", "sweep", "tune")
    for command in commands + ("predict",):
        assert command in proc.stdout


# --- User errors: one line, exit code 2, no traceback ---------------------------------


def _make_bad_files(d):
    """Inputs that are wrong in one way each (created once, in the chain's folder)."""
    bad = d / "bad"
    if bad.exists():
        return bad
    bad.mkdir()
    (bad / "three_columns.csv").write_text("u1,u2\n0.1,0.2\n0.1,0.2,0.3\n")
    (bad / "words.csv").write_text("u1,u2\n0.1,0.2\nhigh,low\n")
    (bad / "empty.csv").write_text("u1,u2\n")
    (bad / "u.txt").write_text("0.1,0.2\n")
    np.savez(bad / "no_inputs.npz", u=np.zeros((5, 2)))
    np.savez(bad / "wide_inputs.npz", inputs=np.zeros((5, 3)))
    np.savez(bad / "foreign.npz", A1=np.zeros((4, 4)))
    # Strong constant forces for N_SAMPLES samples: the masses run away.
    np.savetxt(bad / "huge.csv", np.full((N_SAMPLES, 2), 50.0), delimiter=",")
    jaxcmsd.save_gains(bad / "small_gains.npz", (np.ones((1, 2)), np.ones((1, 4))))
    # An unstable A1 with no input: no stabilising DARE solution.
    jaxcmsd.save_model(
        bad / "uncontrollable.npz",
        jaxcmsd.PolynomialModel([1.1 * np.eye(4)], [np.zeros((4, 2))]),
    )
    for name, source in (("tampered", "data.npz"), ("old", "gains.npz")):
        with np.load(d / source, allow_pickle=False) as f:
            arrays = {k: f[k] for k in f.files}
        header = json.loads(str(arrays[FORMAT_KEY]))
        if name == "tampered":
            arrays["states"] = arrays["states"] * (1 + 1e-9)
        else:
            header["version"] = "0.0.0"
        arrays[FORMAT_KEY] = np.asarray(json.dumps(header))
        np.savez(bad / f"{name}.npz", **arrays)
    return bad


CASES = [
    # simulate
    ("simulate --paper --x0 1,2 --out {o}", "--x0 1,2: expected 4 numbers"),
    ("simulate --paper --x0 a,b,c,d --out {o}", "comma-separated numbers"),
    ("simulate --paper --dt 0 --out {o}", "--dt 0.0: must be a finite number > 0"),
    ("simulate --paper --samples 0 --out {o}", "--samples 0: must be >= 1"),
    ("simulate --paper --out {d}", "is a folder"),
    ("simulate --out {o}", "one of the arguments --inputs --paper --multisine is"),
    ("simulate --paper --seed 3 --out {o}", "--seed: only with --multisine"),
    ("simulate --paper --multisine --out {o}", "not allowed with argument"),
    ("simulate --paper --convention mine --out {o}", "invalid choice: 'mine'"),
    ("simulate --inputs {b}/three_columns.csv --out {o}", "line 3: expected 2 columns"),
    ("simulate --inputs {b}/words.csv --out {o}", "line 3: expected two numbers"),
    ("simulate --inputs {b}/empty.csv --out {o}", "no input rows"),
    ("simulate --inputs {b}/u.txt --out {o}", "expected a .csv or .npz file"),
    ("simulate --inputs {b}/missing.csv --out {o}", "no such file"),
    ("simulate --inputs {b}/no_inputs.npz --out {o}", "no array named 'inputs'"),
    ("simulate --inputs {b}/wide_inputs.npz --out {o}", r"shape \(N, 2\), got"),
    ("simulate --inputs {b}/tampered.npz --out {o}", "checksum mismatch"),
    ("simulate --inputs {b}/huge.csv --samples 5 --out {o}", "only with --paper or"),
    ("simulate --inputs {b}/huge.csv --out {o}", r"the plant's run failed \(escaped"),
    # simulate: --system and --param
    (
        "simulate --system spring --paper --out {o}",
        "--system spring: expected cmsd, duffing, pendulum or chain:N",
    ),
    ("simulate --system chain:0 --multisine --out {o}", "chain:N with N >= 1"),
    ("simulate --system chain:x --multisine --out {o}", "chain:N with N >= 1"),
    ("simulate --system duffing --paper --out {o}", "--paper: the paper's input is"),
    (
        "simulate --system duffing --multisine --x0 0,0,0,0 --out {o}",
        "--x0 0,0,0,0: expected 2 numbers",
    ),
    (
        "simulate --system duffing --inputs {b}/wide_inputs.npz --out {o}",
        r"shape \(N, 1\), got \(5, 3\) \(the duffing plant has 1 input\)",
    ),
    (
        "simulate --system duffing --inputs {b}/three_columns.csv --out {o}",
        r"line 1: expected one number \(u\), got 'u1,u2'",
    ),
    (
        "simulate --system pendulum --param beta=1 --multisine --out {o}",
        "--param beta=1: Pendulum has no parameter 'beta'",
    ),
    ("simulate --paper --param kk=1 --out {o}", "CMSDParams has no parameter 'kk'"),
    ("simulate --paper --param k1 --out {o}", "--param k1: expected NAME=VALUE"),
    ("simulate --paper --param k1=soft --out {o}", "--param k1=soft: expected a num"),
    ("simulate --paper --param k1=inf --out {o}", "must be finite"),
    ("simulate --paper --param m1=-1 --out {o}", "CMSDParams.m1 must be positive"),
    ("simulate --paper --param n_states=3 --out {o}", "not a floating parameter"),
    (
        "simulate --system chain:3 --param masses=1,2 --multisine --out {o}",
        "'masses' has 3 elements; give 1 or 3 numbers",
    ),
    (
        "simulate --system chain:3 --param masses=0 --multisine --out {o}",
        "masses must be positive",
    ),
    (
        "simulate --system duffing --multisine --samples 20 --out {o}",
        "--multisine: .*use more --samples",
    ),
    # identify
    ("identify --data {d}/model.npz --out {o}", "holds a model, not a dataset"),
    # A plain .npz or CSV is data too (issue 13): its columns must be chosen.
    (
        "identify --data {b}/foreign.npz --out {o}",
        "a plain CSV or .npz file, not a saved dataset; choose its columns",
    ),
    ("identify --data {b}/three_columns.csv --out {o}", "choose its columns"),
    (
        "identify --data {b}/three_columns.csv --states u1 --input u2 --out {o}",
        r"line 3: expected 2 cells \(u1, u2\), got 3",
    ),
    ("identify --data {b}/tampered.npz --out {o}", "checksum mismatch"),
    ("identify --data {b}/missing.npz --out {o}", "no such file"),
    ("identify --data {d}/data.npz --structure cubic --out {o}", "expected 'paper'"),
    ("identify --data {d}/data.npz --structure unique:0:1 --out {o}", "DEGREE >= 1"),
    ("identify --data {d}/data.npz", "the following arguments are required: --out"),
    # design
    ("design --model {d}/model.npz --q-diag 1,1 --out {o}", "expected 4 numbers"),
    ("design --model {d}/model.npz --q-diag 1,1,-1,1 --out {o}", "must be >= 0"),
    ("design --model {d}/model.npz --r-diag 0,1 --out {o}", "must be > 0"),
    ("design --model {d}/model.npz --degree 0 --out {o}", "--degree 0: must be >= 1"),
    ("design --model {d}/gains.npz --out {o}", "holds gains, not a model"),
    ("design --model {b}/uncontrollable.npz --out {o}", "no stabilising solution"),
    # sweep
    ("sweep --gains {d}/gains.npz --out {o}", "one of the arguments --grid --random"),
    ("sweep --gains {d}/gains.npz --grid 0 --out {o}", "--grid 0: must be >= 1"),
    ("sweep --gains {d}/gains.npz --grid x --out {o}", "invalid int value: 'x'"),
    ("sweep --gains {d}/gains.npz --grid 3 --u-max -1 --out {o}", "must be a finite"),
    ("sweep --gains {d}/gains.npz --grid 3 --extent 0 --out {o}", "--extent 0.0"),
    ("sweep --gains {d}/model.npz --grid 3 --out {o}", "holds a model, not gains"),
    ("sweep --gains {b}/old.npz --grid 3 --out {o}", "written by jaxcmsd 0.0.0, this"),
    ("sweep --gains {b}/small_gains.npz --grid 3 --out {o}", "the CMSD plant has n=4"),
    (
        "sweep --gains {d}/gains.npz --grid 3 --coords 0,4 --out {o}",
        r"--coords 0,4: expected two distinct state indices in \[0, 4\)",
    ),
    ("sweep --gains {d}/gains.npz --grid 3 --coords 1,1 --out {o}", "two distinct"),
    ("sweep --gains {d}/gains.npz --grid 3 --coords 0 --out {o}", "two distinct"),
    (
        "sweep --gains {d}/gains.npz --grid 3 --coords a,b --out {o}",
        "expected two comma-separated state indices",
    ),
    (
        "sweep --system duffing --gains {d}/gains.npz --grid 3 --coords 0,2 --out {o}",
        r"\[0, 2\) \(the duffing plant has 2 states: x, v\)",
    ),
    (
        "sweep --system duffing --gains {d}/gains.npz --grid 3 --out {o}",
        "has n=4 states and m=2 inputs; the duffing plant has n=2 and m=1",
    ),
    (
        "sweep --system chain:2 --gains {d}/gains.npz --grid 3 --convention table3 "
        "--out {o}",
        "--convention: only with --system cmsd",
    ),
    # tune
    ("tune --model {d}/model.npz --train 0 --out {o}", "--train 0: must be >= 1"),
    ("tune --model {d}/model.npz --test 0 --out {o}", "--test 0: must be >= 1"),
    ("tune --model {d}/model.npz --iterations -1 --out {o}", "must be >= 0"),
    ("tune --model {d}/model.npz --learning-rate 0 --out {o}", "must be a finite"),
    ("tune --model {d}/model.npz --objective fast --out {o}", "invalid choice"),
    ("tune --model {d}/data.npz --out {o}", "holds a dataset, not a model"),
    ("tune --model {d}/model.npz --gains-out {d} --out {o}", "--gains-out .*folder"),
    ("tune --model {d}/model.npz --coords 0,7 --out {o}", r"--coords 0,7: .*\[0, 4\)"),
    (
        "tune --system pendulum --model {d}/model.npz --out {o}",
        "the pendulum plant has n=2 and m=1",
    ),
    (
        "tune --model {d}/model.npz --param alpha=1 --out {o}",
        "CMSDParams has no parameter 'alpha'",
    ),
]


@pytest.mark.parametrize("line, message", CASES, ids=[c[0][:48] for c in CASES])
def test_user_errors_are_one_line_and_exit_2(chain, line, message, capsys):
    f, _ = chain
    bad = _make_bad_files(f["dir"])
    argv = line.format(d=f["dir"], b=bad, o=bad / "out.npz").split()
    try:
        code = cli.main(argv)
    except SystemExit as e:  # argparse's own checks
        code = e.code
    captured = capsys.readouterr()
    assert code == 2
    lines = captured.err.splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith(f"jaxcmsd {argv[0]}: error: ")
    assert "Traceback" not in captured.err
    assert re.search(message, lines[0]), lines[0]
    assert not (bad / "out.npz").exists()


def test_sweep_and_tune_checkpoints_resume_and_refuse_other_arguments(chain, tmp_path):
    f, _ = chain
    sizes = f"--steps {STEPS} --extent 1 --convention {CONVENTION}"
    ck = tmp_path / "ck"
    line = f"sweep --gains {f['gains']} --grid 3 {sizes} --checkpoint {ck} --out "
    _run(line + str(tmp_path / "a.json"))
    assert sorted(p.name for p in ck.iterdir()) == ["block-000000.npz"]
    _run(line + str(tmp_path / "b.json"))  # resumed: every block from the file
    a, b = (json.loads((tmp_path / n).read_text()) for n in ("a.json", "b.json"))
    assert a["runs"] == b["runs"] and a["summary"] == b["summary"]
    plain = json.loads(f["sweep"].read_text())
    np.testing.assert_allclose(a["runs"]["cost"], plain["runs"]["cost"], rtol=1e-12)
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = cli.main(
            f"sweep --gains {f['gains']} --grid 3 --steps {STEPS + 1} --extent 1 "
            f"--convention {CONVENTION} --checkpoint {ck} --out {tmp_path / 'c.json'}"
            .split()
        )  # fmt: skip
    assert code == 2
    assert "other arguments" in err.getvalue() and "\n" not in err.getvalue().strip()
    tk = tmp_path / "tk"
    tune = (f"tune --model {f['model']} --train 4 --test 4 --iterations 1 {sizes} "
            f"--checkpoint {tk} --gains-out {tmp_path / 'g.npz'} --out ")  # fmt: skip
    _run(tune + str(tmp_path / "t1.json"))
    assert (tk / "tune_qr.npz").exists()
    _run(tune + str(tmp_path / "t2.json"))
    t1, t2 = (json.loads((tmp_path / n).read_text()) for n in ("t1.json", "t2.json"))
    t1.pop("timings", None), t2.pop("timings", None)
    assert t1["history"] == t2["history"]
