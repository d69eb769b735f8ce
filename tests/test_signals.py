"""Excitation signals and datasets."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcmsd as jc
from jaxcmsd._signals import multisine_frequencies


def test_paper_input_is_the_printed_formula_and_collinear():
    u = np.asarray(jc.paper_input(3000, 0.01))
    k = np.arange(3000)
    np.testing.assert_allclose(u[:, 0], np.sin(k * np.pi * 0.01) / 3, atol=1e-15)
    np.testing.assert_allclose(u[:, 1], np.sin(k * np.pi * 0.01) / 5, atol=1e-15)
    # ERRATA note 7: u2 = 0.6 u1 at every sample, so the input matrix has rank 1.
    np.testing.assert_allclose(u[:, 1], 0.6 * u[:, 0], atol=1e-15)
    assert np.linalg.matrix_rank(u) == 1


def test_multisine_tones_band_amplitude_and_independence(key):
    n, dt = 3000, 0.01
    u = np.asarray(jc.multisine(key, n, dt, n_tones=39, f_max=3.0, amplitude=0.4))
    assert u.shape == (n, 2)
    np.testing.assert_allclose(np.max(np.abs(u), axis=0), 0.4, rtol=1e-12)
    freqs = multisine_frequencies(n, dt, n_tones=39, f_max=3.0)
    assert freqs.shape == (2, 39)
    assert not set(np.round(freqs[0] * n * dt)) & set(np.round(freqs[1] * n * dt))
    assert freqs.min() > 0 and freqs.max() <= 3.0
    # The power sits exactly on the chosen DFT lines of each channel.
    for c in range(2):
        spectrum = np.abs(np.fft.rfft(u[:, c])) ** 2
        lines = np.round(freqs[c] * n * dt).astype(int)
        assert spectrum[lines].sum() / spectrum.sum() > 1 - 1e-12
    # Channels on disjoint lines are orthogonal over the period: persistently exciting.
    corr = np.corrcoef(u.T)[0, 1]
    assert abs(corr) < 1e-10


def test_signals_are_seeded_by_the_key(key):
    a = jc.multisine(key, 500, 0.01, n_tones=5)
    b = jc.multisine(key, 500, 0.01, n_tones=5)
    c = jc.multisine(jax.random.key(7), 500, 0.01, n_tones=5)
    np.testing.assert_array_equal(a, b)
    assert np.max(np.abs(a - c)) > 1e-3
    p1, p2 = jc.prbs(key, 500), jc.prbs(jax.random.key(7), 500)
    assert np.any(p1 != p2)


def test_prbs_levels_hold_and_independence(key):
    u = np.asarray(jc.prbs(key, 3000, amplitude=0.25, hold=7))
    assert u.shape == (3000, 2)
    assert set(np.unique(u)) == {-0.25, 0.25}
    switches = np.nonzero(np.diff(u[:, 0]))[0] + 1
    assert np.all(switches % 7 == 0)
    assert abs(np.corrcoef(u.T)[0, 1]) < 0.15
    assert np.linalg.matrix_rank(u) == 2


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda k: jc.multisine(k, 100, 0.01, n_tones=60), "frequency lines"),
        (lambda k: jc.multisine(k, 100, 0.01, f_max=80.0), "Nyquist"),
        (lambda k: jc.multisine(k, 100, 0.01, amplitude=-1.0), "amplitude"),
        (lambda k: jc.prbs(k, 100, hold=0), "hold must be >= 1"),
        (lambda k: jc.prbs(k, 0), "n_samples"),
    ],
)
def test_signal_argument_errors(key, call, match):
    with pytest.raises(ValueError, match=match):
        call(key)


def test_paper_experiment_dataset_fields():
    data = jc.paper_experiment(n_samples=200)
    assert data.states.shape == (201, 4) and data.inputs.shape == (200, 2)
    assert float(data.dt) == 0.01 and data.n_samples == 200
    np.testing.assert_allclose(data.states[0], [0.7, 0.0, 0.1, 0.0])
    np.testing.assert_allclose(data.ts[-1], 2.0)
    np.testing.assert_array_equal(data.states, data.clean_states)


def test_measurement_noise_has_the_requested_std(key):
    data = jc.paper_experiment(n_samples=2000, noise_std=1e-3, key=key)
    err = np.asarray(data.states - data.clean_states)
    assert abs(err.std() / 1e-3 - 1) < 0.03
    assert abs(err.mean()) < 1e-4
    with pytest.raises(ValueError, match="key is required"):
        jc.paper_experiment(n_samples=10, noise_std=1e-3)


def test_dataset_shape_errors():
    with pytest.raises(ValueError, match="states of shape"):
        jc.Dataset(jnp.zeros((10, 4)), jnp.zeros((10, 2)), 0.01)
