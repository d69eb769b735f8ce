"""Subspace identification (`n4sid`): exact on noise-free data (the Markov
parameters of a random MIMO system), the same as the peer `nfoursid` on noisy data,
its Kalman gain against SciPy's DARE, float32, jit, and clear errors."""

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest
import scipy.linalg
from nfoursid.nfoursid import NFourSID

import jaxcmsd as jc

N_STATES, N_INPUTS, N_OUTPUTS, N_SAMPLES = 4, 2, 2, 1000


def _random_system(seed=0):
    rng = np.random.default_rng(seed)
    basis, _ = np.linalg.qr(rng.normal(size=(N_STATES, N_STATES)))
    A = basis @ np.diag([0.9, -0.7, 0.5, 0.3]) @ basis.T
    B = rng.normal(size=(N_STATES, N_INPUTS))
    C = rng.normal(size=(N_OUTPUTS, N_STATES))
    D = rng.normal(size=(N_OUTPUTS, N_INPUTS))
    return A, B, C, D


def _simulate(A, B, C, D, u):
    """The outputs of the state-space system from a zero state (NumPy)."""
    x, y = np.zeros(A.shape[0]), []
    for u_k in u:
        y.append(C @ x + D @ u_k)
        x = A @ x + B @ u_k
    return np.array(y)


def _markov(A, B, C, D, count):
    return np.array(
        [D] + [C @ np.linalg.matrix_power(A, k) @ B for k in range(count - 1)]
    )


@pytest.fixture(scope="module")
def records():
    A, B, C, D = _random_system()
    rng = np.random.default_rng(1)
    u = rng.normal(size=(N_SAMPLES, N_INPUTS))
    y = _simulate(A, B, C, D, u)
    noisy = y + 0.1 * rng.normal(size=y.shape)
    return (A, B, C, D), u, y, noisy


def test_noise_free_markov_parameters_equal_the_true_ones(records):
    truth, u, y, _ = records
    model = jc.n4sid(jc.IODataset(y, u, 0.1), order=N_STATES, block_rows=6)
    got = np.asarray(model.markov_parameters(12))
    np.testing.assert_allclose(got, _markov(*truth, 12), rtol=0, atol=1e-8)
    # The order is in the singular values: four, then rounding.
    sv = np.asarray(model.singular_values)
    assert sv.shape == (N_OUTPUTS * 6,) and sv[3] > 1e8 * sv[4]
    # The free run from the true (zero) initial state reproduces the record.
    np.testing.assert_allclose(model.simulate(u), y, atol=1e-8)
    assert model.order == N_STATES and float(model.dt) == pytest.approx(0.1)


@pytest.mark.parametrize("block_rows", [3, 6])
def test_noisy_data_give_what_nfoursid_gives(records, block_rows):
    truth, u, _, noisy = records
    model = jc.n4sid(jc.IODataset(noisy, u, 0.1), order=N_STATES, block_rows=block_rows)
    frame = pd.DataFrame(np.hstack([u, noisy]), columns=["u0", "u1", "y0", "y1"])
    peer = NFourSID(frame, output_columns=["y0", "y1"], input_columns=["u0", "u1"],
                    num_block_rows=block_rows)  # fmt: skip
    peer.subspace_identification()
    ss, _ = peer.system_identification(rank=N_STATES)
    want = _markov(ss.a, ss.b, ss.c, ss.d, 12)
    got = np.asarray(model.markov_parameters(12))
    # The same algorithm on the same data: equal to rounding, though both are
    # off the truth by the noise.
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)
    assert np.max(np.abs(got - _markov(*truth, 12))) > 1e-4


def test_the_kalman_gain_solves_the_dual_riccati_equation(records):
    _, u, _, noisy = records
    model = jc.n4sid(jc.IODataset(noisy, u, 0.1), order=N_STATES, kalman=True)
    A, C, Q, R, S = (np.asarray(getattr(model, k)) for k in "ACQRS")
    P = scipy.linalg.solve_discrete_are(A.T, C.T, Q, R, s=S)
    K = (A @ P @ C.T + S) @ np.linalg.inv(C @ P @ C.T + R)
    np.testing.assert_allclose(model.K, K, rtol=1e-6, atol=1e-9)
    # The predictor A - K C is stable.
    assert np.max(np.abs(np.linalg.eigvals(A - K @ C))) < 1
    without = jc.n4sid(jc.IODataset(noisy, u, 0.1), order=N_STATES)
    np.testing.assert_array_equal(without.K, 0.0)


def test_float32_keeps_the_dtype_and_jit_gives_the_same(records):
    truth, u, y, _ = records
    data = jc.IODataset(jnp.asarray(y, jnp.float32), jnp.asarray(u, jnp.float32), 0.1)
    model = jc.n4sid(data, order=N_STATES, block_rows=6)
    assert model.A.dtype == model.singular_values.dtype == jnp.float32
    got = np.asarray(model.markov_parameters(6), np.float64)
    np.testing.assert_allclose(got, _markov(*truth, 6), rtol=0, atol=2e-3)
    jitted = jax.jit(lambda d: jc.n4sid(d, order=N_STATES, block_rows=6))(data)
    np.testing.assert_allclose(jitted.markov_parameters(6), got, atol=1e-4)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(order=0), r"order must be in 1\.\.11"),
        (dict(order=12), r"order must be in 1\.\.11"),
        (dict(order=True), "order must be an int"),
        (dict(order=2.0), "order must be an int"),
        (dict(order=2, block_rows=1), "block_rows must be >= 2"),
        (dict(order=2, block_rows=200), "the record is too short for block_rows=200"),
    ],
)
def test_bad_orders_and_short_records_are_clear_errors(records, kwargs, match):
    _, u, y, _ = records
    kwargs.setdefault("block_rows", 6)
    with pytest.raises(ValueError, match=match):
        jc.n4sid(jc.IODataset(y, u, 0.1), **kwargs)


def test_data_must_be_an_io_dataset(records):
    _, u, y, _ = records
    with pytest.raises(ValueError, match="data must be a jaxcmsd.IODataset"):
        jc.n4sid(jc.Dataset(np.zeros((11, 4)), np.zeros((10, 2)), 0.1), order=2)
