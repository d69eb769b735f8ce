"""The Silverbox benchmark data (a measured electronic Duffing oscillator) on a short
slice: the input-output pipeline must beat a linear model on real data.

Needs `../shared/data/silverbox/SNLS80mV.csv`: skipped, naming it, when it is missing
(a user's fresh clone), failed when it is missing under CI (`CI=true`). The full
protocol and the published comparison are in `benchmarks/silverbox.py`."""

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import silverbox_path

import jaxcmsd as jc

FS = 610.3515625


@pytest.fixture(scope="module")
def silverbox():
    data = jc.load_io_data(
        silverbox_path(), inputs=("V1",), outputs=("V2",), dt=1.0 / FS
    )
    assert data.n_samples == 131072
    return data


def free_run_mv(model, part, init=50):
    ys, code = model.free_run(part, init=init, return_status=True)
    assert int(code) == jc.SUCCESS
    e = np.asarray(ys[init:] - part.outputs[init:])
    return 1e3 * float(np.sqrt(np.mean(e**2)))


def test_cubic_narx_beats_linear_arx_on_the_measured_data(silverbox):
    # 8000 multisine samples to estimate, 4000 of the next to test (free run).
    train = silverbox[40650 : 40650 + 8000]
    test = silverbox[40650 + 8000 : 40650 + 12000]
    linear = jc.fit_narx(train, jc.NARXStructure.polynomial(2, 2, 1))
    candidates = jc.NARXStructure.polynomial(2, 2, 3)
    selected = jc.frols(train, candidates, max_terms=15, criterion="bic")
    refined = jc.refine_free_run(selected.model, train, segments=400, max_steps=(8, 3))
    assert refined.status == jc.SUCCESS
    rms_linear = free_run_mv(linear, test)
    rms_cubic = free_run_mv(refined.model, test)
    # Measured: linear ARX(2, 2) about 8 mV here (the Duffing's cubic spring is
    # what it misses); the selected cubic NARX, refined, well under 2 mV.
    assert rms_cubic < 0.25 * rms_linear, (rms_cubic, rms_linear)
    assert rms_cubic < 2.0
    # The cubic restoring force is found: a y[k-1]^3-type term is selected.
    assert any("^3" in name or name.count("y[") == 3 for name in selected.names)
    assert float(jnp.std(test.outputs)) * 1e3 > 10 * rms_cubic


@pytest.mark.slow
def test_shipped_duffing_fitted_by_simulation_error(silverbox):
    """The gray-box route on the measured data: the shipped Duffing with a force
    offset (five physical parameters), fitted by `fit_parameters` with multiple
    shooting, beats the linear model in free run; the full protocol (1.9 mV on
    the arrow) is `benchmarks/silverbox.py`."""
    dt = 1.0 / FS
    u, y = np.asarray(silverbox.inputs[:, 0]), np.asarray(silverbox.outputs[:, 0])
    held = 0.5 * (u + np.concatenate([u[1:], u[-1:]]))
    part = slice(40650, 40650 + 8000)
    train = jc.IODataset(y[part], held[part], dt)
    test = silverbox[40650 + 8000 : 40650 + 12000]
    linear = jc.fit_narx(silverbox[part], jc.NARXStructure.polynomial(2, 2, 1))
    guess = jc.systems.Duffing(m=6e-6, c=2e-4, k=1.0, alpha=100.0, offset=0.0)
    fit = jc.fit_parameters(
        guess,
        train,
        free=("m", "c", "k", "alpha", "offset"),
        positive=("m", "k"),
        measure=(0,),
        x0=jnp.array([y[part][0], 0.0]),
        fit_x0=True,
        shooting=jc.MultipleShooting(2000),
        integrator=jc.Integrator.fixed_step(),
        max_steps=60,
    )
    assert jc.status_name(fit.status) == "success", jc.status_name(fit.status)
    # One free run from the fitted initial state through the training record and
    # on over the next 4000 samples, scored there (after 50 samples, as the
    # NARX models are).
    inputs = jnp.asarray(held[40650 : 40650 + 12000 - 1, None])
    run = jc.simulate_plant(
        fit.system, fit.x0, inputs, dt, integrator=jc.Integrator.fixed_step()
    )
    e = np.asarray(run[8000:, 0]) - np.asarray(test.outputs[:, 0])
    rms_grey = 1e3 * float(np.sqrt(np.mean(e[50:] ** 2)))
    rms_linear = free_run_mv(linear, test)
    # Measured: about 2 mV against the linear model's 8 mV.
    assert rms_grey < 0.5 * rms_linear, (rms_grey, rms_linear)
    assert fit.identifiability.weak() == []
