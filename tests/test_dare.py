"""The DARE solver and DLQR against SciPy: the DAREX benchmark collection, the cross
term, jit/vmap/float32, implicit gradients against finite differences, bad input
(raised and flagged, also under vmap), and the paper's K1 (eq. (18), Table III)."""

import re

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.linalg import solve_discrete_are

from jaxcmsd import _linalg, paper
from jaxcmsd._dare import solve_dare
from jaxcmsd._lqr import dlqr, lqr_gain

RUNTIME_ERRORS = (eqx.EquinoxRuntimeError, jax.errors.JaxRuntimeError)


def _rel(x, ref):
    return float(np.linalg.norm(np.asarray(x) - ref) / np.linalg.norm(ref))


def _residual(a, b, q, r, x):
    """The DARE residual as SciPy's test writes it (S = 0)."""
    xa, xb = x @ a, x @ b
    return a.T @ xa - x + q - a.T @ xb @ np.linalg.solve(r + b.T @ xb, b.T @ xa)


# --- The DAREX collection --------------------------------------------------------
# Benner, Laub & Mehrmann, "A collection of benchmark examples for the numerical
# solution of algebraic Riccati equations II: discrete-time case", TU Chemnitz SPC
# 95_23 (1995), with default parameters, as SciPy's `test_solve_discrete_are` lists
# them (its cases 3-18; cases 0-2 are complex, which this real library does not
# take). Each entry: (A, B, Q, R, residual atol of SciPy's test, our tolerance on
# |X - X_scipy| / |X_scipy|). Measured (float64, this machine), the relative
# differences are <= 2e-14 except DAREX 8 (1e-12), 13 (4e-13), 14 (1.8e-8) and
# 15 (3e-13); the tolerances are a few times those. Where the difference is large it
# is SciPy's error, not ours: against a long-double (64-bit mantissa) doubling
# reference (`test_darex_against_long_double`), ours is 6e-15 / 2e-16 / 6e-10 off
# and SciPy's 1e-12 / 4e-13 / 1.8e-8 on DAREX 8 / 13 / 14 (DAREX 14 has closed-loop
# radius 1 - 1e-8, so condition ~1e8).
DAREX = {
    "gh2251": (
        [
            [0.63399379, 0.54906824, 0.76253406],
            [0.5404729, 0.53745766, 0.08731853],
            [0.27524045, 0.84922129, 0.4681622],
        ],
        [[0.96861695], [0.05532739], [0.78934047]],
        np.eye(3),
        np.eye(1),
        1.5e-14,
        1e-13,
    ),
    "darex1": (
        [[4, 3], [-4.5, -3.5]],
        [[1], [-1]],
        [[9, 6], [6, 4]],
        [[1]],
        1.5e-13,
        1e-13,
    ),
    "darex2": (
        [[0.9512, 0], [0, 0.9048]],
        [[4.877, 4.877], [-1.1895, 3.569]],
        [[0.005, 0], [0, 0.02]],
        [[1 / 3, 0], [0, 3]],
        1.5e-16,
        1e-13,
    ),
    "darex5": ([[0, 1], [0, 0]], [[0], [1]], [[1, 2], [2, 4]], [[1]], 1.5e-14, 1e-13),
    "darex6": (
        [
            [0.998, 0.067, 0, 0],
            [-0.067, 0.998, 0, 0],
            [0, 0, 0.998, 0.153],
            [0, 0, -0.153, 0.998],
        ],
        [[0.0033, 0.0200], [0.1000, -0.0007], [0.0400, 0.0073], [-0.0028, 0.1000]],
        [
            [1.87, 0, 0, -0.244],
            [0, 0.744, 0.205, 0],
            [0, 0.205, 0.589, 0],
            [-0.244, 0, 0, 1.048],
        ],
        np.eye(2),
        1.5e-13,
        1e-13,
    ),
    "darex7": (
        [
            [0.984750, -0.079903, 0.0009054, -0.0010765],
            [0.041588, 0.998990, -0.0358550, 0.0126840],
            [-0.546620, 0.044916, -0.3299100, 0.1931800],
            [2.662400, -0.100450, -0.9245500, -0.2632500],
        ],
        [
            [0.0037112, 0.0007361],
            [-0.0870510, 9.3411e-6],
            [-1.198440, -4.1378e-4],
            [-3.192700, 9.2535e-4],
        ],
        np.eye(4) * 1e-2,
        np.eye(2),
        1.5e-14,
        1e-13,
    ),
    "darex8": (
        [
            [-0.6, -2.2, -3.6, -5.4000180],
            [1.0, 0.6, 0.8, 3.3999820],
            [0.0, 1.0, 1.8, 3.7999820],
            [0.0, 0.0, 0.0, -0.9999820],
        ],
        [
            [1.0, -1.0, -1.0, -1.0],
            [0.0, 1.0, -1.0, -1.0],
            [0.0, 0.0, 1.0, -1.0],
            [0.0, 0.0, 0.0, 1.0],
        ],
        [[2, 1, 3, 6], [1, 2, 2, 5], [3, 2, 6, 11], [6, 5, 11, 22]],
        np.eye(4),
        2.5e-13,
        1e-11,
    ),
    "darex9": (
        np.array(
            [
                [95.4070, 1.9643, 0.3597, 0.0673, 0.0190],
                [40.8490, 41.3170, 16.0840, 4.4679, 1.1971],
                [12.2170, 26.3260, 36.1490, 15.9300, 12.3830],
                [4.1118, 12.8580, 27.2090, 21.4420, 40.9760],
                [0.1305, 0.5808, 1.8750, 3.6162, 94.2800],
            ]
        )
        * 0.01,
        np.array(
            [
                [0.0434, -0.0122],
                [2.6606, -1.0453],
                [3.7530, -5.5100],
                [3.6076, -6.6000],
                [0.4617, -0.9148],
            ]
        )
        * 0.01,
        np.eye(5),
        np.eye(2),
        1.5e-13,
        2e-13,
    ),
    "darex10": (
        np.kron(np.eye(2), np.diag([1, 1], k=1)),
        np.kron(np.eye(2), np.array([[0], [0], [1]])),
        [
            [1, 1, 0, 0, 0, 0],
            [1, 1, 0, 0, 0, 0],
            [0, 0, 0, 0, 0, 0],
            [0, 0, 0, 1, -1, 0],
            [0, 0, 0, -1, 1, 0],
            [0, 0, 0, 0, 0, 0],
        ],
        [[3, 0], [0, 1]],
        1.5e-14,
        1e-13,
    ),
    "darex11": (
        0.001
        * np.array(
            [
                [870.1, 135.0, 11.59, 0.5014, -37.22, 0.3484, 0, 4.242, 7.249],
                [76.55, 897.4, 12.72, 0.5504, -40.16, 0.3743, 0, 4.53, 7.499],
                [-127.2, 357.5, 817, 1.455, -102.8, 0.987, 0, 11.85, 18.72],
                [-363.5, 633.9, 74.91, 796.6, -273.5, 2.653, 0, 31.72, 48.82],
                [-960, 1645.9, -128.9, -5.597, 71.42, 7.108, 0, 84.52, 125.9],
                [-664.4, 112.96, -88.89, -3.854, 84.47, 13.6, 0, 144.3, 101.6],
                [-410.2, 693, -54.71, -2.371, 66.49, 12.49, 0.1063, 99.97, 69.67],
                [-179.9, 301.7, -23.93, -1.035, 60.59, 22.16, 0, 213.9, 35.54],
                [-345.1, 580.4, -45.96, -1.989, 105.6, 19.86, 0, 219.1, 215.2],
            ]
        ),
        0.001
        * np.array(
            [
                [4.7600, -0.5701, -83.6800],
                [0.8790, -4.7730, -2.7300],
                [1.4820, -13.1200, 8.8760],
                [3.8920, -35.1300, 24.8000],
                [10.3400, -92.7500, 66.8000],
                [7.2030, -61.5900, 38.3400],
                [4.4540, -36.8300, 20.2900],
                [1.9710, -15.5400, 6.9370],
                [3.7730, -30.2800, 14.6900],
            ]
        ),
        np.diag([50, 0, 0, 0, 50, 0, 0, 0, 0]),
        np.eye(3),
        1.5e-12,
        1e-13,
    ),
    # "Numerically least accurate example" of SciPy's list; its exact solution is
    # diag(1, 1 + 1e12), checked below.
    "darex12": ([[0, 1e6], [0, 0]], [[0], [1]], np.eye(2), [[1]], 2.0e-2, 1e-13),
    "darex13": (
        np.array([[16, 10, -2], [10, 13, -8], [-2, -8, 7]]) / 9,
        np.eye(3),
        1e6 * np.eye(3),
        1e6 * np.eye(3),
        2.0e-4,
        5e-12,
    ),
    "darex14": (
        [[1 - 1e-8, 0, 0, 0], [1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]],
        [[1e-8], [0], [0], [0]],
        np.diag([0, 0, 0, 1]),
        [[0.25]],
        1.5e-6,
        1e-7,
    ),
    "darex15": (
        np.eye(100, k=1),
        np.flipud(np.eye(100, 1)),
        np.eye(100),
        [[1]],
        1.5e-10,
        5e-12,
    ),
}


def _case(name):
    a, b, q, r, atol, rtol = DAREX[name]
    return tuple(np.asarray(m, np.float64) for m in (a, b, q, r)) + (atol, rtol)


@pytest.mark.parametrize("name", list(DAREX))
def test_darex_matches_scipy(name):
    a, b, q, r, atol, rtol = _case(name)
    x = np.asarray(solve_dare(a, b, q, r))
    ref = solve_discrete_are(a, b, q, r)
    assert _rel(x, ref) <= rtol, _rel(x, ref)
    np.testing.assert_allclose(_residual(a, b, q, r, x), 0, atol=atol)
    np.testing.assert_array_equal(x, x.T)


def _long_double_dare(a, b, q, r, steps=80):
    """An independent reference: the doubling iteration in NumPy long double with a
    hand-written Gaussian elimination (NumPy's solvers have no long double)."""
    ld = np.longdouble

    def gauss(m, rhs):
        m, rhs = m.astype(ld), rhs.astype(ld)
        n = m.shape[0]
        for k in range(n):
            p = k + int(np.argmax(np.abs(m[k:, k])))
            m[[k, p]], rhs[[k, p]] = m[[p, k]], rhs[[p, k]]
            for i in range(k + 1, n):
                f = m[i, k] / m[k, k]
                m[i, k:] -= f * m[k, k:]
                rhs[i] -= f * rhs[k]
        x = np.zeros_like(rhs)
        for i in range(n - 1, -1, -1):
            x[i] = (rhs[i] - m[i, i + 1 :] @ x[i + 1 :]) / m[i, i]
        return x

    a, b, q, r = (m.astype(ld) for m in (a, b, q, r))
    n = a.shape[0]
    g, h = b @ gauss(r, b.T), q.copy()
    for _ in range(steps):
        v = gauss(np.eye(n, dtype=ld) + g @ h, np.concatenate([a, g], 1))
        h = h + a.T @ h @ v[:, :n]
        g = g + a @ v[:, n:] @ a.T
        a = a @ v[:, :n]
        h, g = (h + h.T) / 2, (g + g.T) / 2
    return h


@pytest.mark.skipif(
    np.finfo(np.longdouble).eps >= np.finfo(np.float64).eps,
    reason="long double is no more precise than double here",
)
@pytest.mark.parametrize(
    "name, rtol", [("darex8", 1e-13), ("darex13", 1e-14), ("darex14", 5e-9)]
)
def test_darex_against_long_double(name, rtol):
    # Where SciPy and we differ most, we are close to the precise reference
    # (measured: 6e-15, 2e-16, 6e-10; SciPy's X is 1e-12, 4e-13, 1.8e-8 from it).
    # The reference is the same algorithm in more precision, so this checks our
    # rounding, not the method; the method is checked against SciPy above.
    a, b, q, r, _, _ = _case(name)
    ref = _long_double_dare(a, b, q, r)
    x = np.asarray(solve_dare(a, b, q, r))
    assert float(np.linalg.norm(x - ref) / np.linalg.norm(ref)) <= rtol


def test_darex12_exact_solution():
    # A = [[0, a], [0, 0]], B = e2, Q = I, R = 1: X = diag(1, 1 + a^2) exactly.
    a, b, q, r, _, _ = _case("darex12")
    x = np.asarray(solve_dare(a, b, q, r))
    assert _rel(x, np.diag([1.0, 1.0 + 1e12])) <= 1e-15


# DAREX 3 (R = 0) and DAREX 4 (R singular: [[9, 3], [3, 1]]) are in SciPy's list
# too; SciPy's extended-pencil method allows a singular R (only R + B^T X B must be
# invertible), doubling does not (G = B R^-1 B^T), and `solve_dare` requires R
# positive definite. They must be rejected, clearly, not solved wrongly.
SINGULAR_R = {
    "darex3": ([[2, -1], [1, 0]], [[1], [0]], [[0, 0], [0, 1]], [[0]]),
    "darex4": (
        [[0, 1], [0, -1]],
        [[1, 0], [2, 1]],
        np.array([[-4, -4], [-4, 7]]) / 11,
        [[9, 3], [3, 1]],
    ),
}


@pytest.mark.parametrize("name", list(SINGULAR_R))
def test_darex_with_singular_r_is_rejected(name):
    a, b, q, r = (np.asarray(m, np.float64) for m in SINGULAR_R[name])
    with pytest.raises(RUNTIME_ERRORS, match="R must be symmetric positive definite"):
        solve_dare(a, b, q, r)
    x, ok = solve_dare(a, b, q, r, throw=False, return_status=True)
    assert not ok
    np.testing.assert_array_equal(x, 0)


# --- The cross term S -------------------------------------------------------------
# The random example of SciPy's `test_solve_generalized_discrete_are` (without its
# E), and SciPy's gh-23336 example.
A3 = np.array(
    [
        [2.769230e-01, 8.234578e-01, 9.502220e-01],
        [4.617139e-02, 6.948286e-01, 3.444608e-02],
        [9.713178e-02, 3.170995e-01, 4.387444e-01],
    ]
)
B3 = np.array(
    [
        [3.815585e-01, 1.868726e-01],
        [7.655168e-01, 4.897644e-01],
        [7.951999e-01, 4.455862e-01],
    ]
)


@pytest.mark.parametrize(
    "a, b, q, r, s",
    [
        (A3, B3, np.eye(3), np.eye(2), 0.3 * np.ones((3, 2))),
        (A3, B3, np.eye(3), np.eye(2), np.array([[0.1, -0.2], [0.0, 0.3], [0.2, 0.1]])),
        (
            np.array([[-0.9, 0.25], [0, -1.1]]),
            np.array([[0.23], [0.45]]),
            np.eye(2),
            np.array([[0.45]]),
            np.array([[0.1], [0.2]]),
        ),
    ],
)
def test_cross_term_matches_scipy(a, b, q, r, s):
    x = solve_dare(a, b, q, r, s)
    ref = solve_discrete_are(a, b, q, r, s=s)
    assert _rel(x, ref) <= 1e-13
    k, x2, e = dlqr(a, b, q, r, s)
    k_ref = np.linalg.solve(r + b.T @ ref @ b, b.T @ ref @ a + s.T)
    np.testing.assert_allclose(k, k_ref, rtol=1e-12, atol=1e-13)
    np.testing.assert_array_equal(x2, x)
    assert np.max(np.abs(e)) < 1


# --- jit, vmap, float32 -------------------------------------------------------------


def _random_problems(seed, count, n=4, m=2):
    """Random problems with an unstable open loop (spectral radius 1.2) and
    generically controllable (A, B), Q and R positive definite."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        a = rng.normal(size=(n, n))
        a *= 1.2 / np.max(np.abs(np.linalg.eigvals(a)))
        b = rng.normal(size=(n, m))
        c, d = rng.normal(size=(n, n)), rng.normal(size=(m, m))
        q = c @ c.T / n + 0.1 * np.eye(n)
        r = d @ d.T / m + 0.5 * np.eye(m)
        s = 0.1 * rng.normal(size=(n, m))
        out.append((a, b, q, r, s))
    return tuple(np.stack(z) for z in zip(*out))


BATCH = _random_problems(0, 8)
BATCH_REF = np.stack([solve_discrete_are(*p[:4], s=p[4]) for p in zip(*BATCH)])


@jax.jit
@jax.vmap
def _batched(a, b, q, r, s):
    return solve_dare(a, b, q, r, s, throw=False, return_status=True)


def _batch_rel(x, ref):
    return np.linalg.norm(
        np.asarray(x, np.float64) - ref, axis=(1, 2)
    ) / np.linalg.norm(ref, axis=(1, 2))


def test_jit_and_vmap_equal_a_loop_of_scipy():
    x, ok = _batched(*BATCH)
    assert x.shape == (8, 4, 4) and ok.shape == (8,) and bool(np.all(ok))
    assert np.max(_batch_rel(x, BATCH_REF)) <= 1e-13
    # jit of the unbatched call gives the same as the eager one.
    one = tuple(z[3] for z in BATCH)
    np.testing.assert_allclose(jax.jit(solve_dare)(*one), solve_dare(*one), rtol=1e-14)
    np.testing.assert_allclose(x[3], solve_dare(*one), rtol=1e-13, atol=1e-13)


def test_float32_keeps_dtype():
    # float32 has eps = 1.2e-7; measured worst relative error 7e-7 on this batch.
    x, ok = _batched(*(z.astype(np.float32) for z in BATCH))
    assert x.dtype == jnp.float32 and bool(np.all(ok))
    assert np.max(_batch_rel(x, BATCH_REF)) <= 1e-5
    k, xk, e = dlqr(*(z[0].astype(np.float32) for z in BATCH))
    assert k.dtype == xk.dtype == jnp.float32 and e.dtype == jnp.complex64
    # The paper's K1 in float32: measured 1.3e-5 from float64, 0.0338 from print.
    a1, _, b0 = paper.table3_matrices(3000)
    f32 = [np.asarray(m, np.float32) for m in (a1, b0, np.eye(4), 0.01 * np.eye(2))]
    k32 = lqr_gain(*f32)
    assert k32.dtype == jnp.float32
    np.testing.assert_allclose(
        k32, lqr_gain(a1, b0, np.eye(4), 0.01 * np.eye(2)), atol=1e-4
    )
    assert np.max(np.abs(np.asarray(k32) - paper.K1)) <= 0.05


def _custom_calls(fn, *args):
    text = jax.jit(fn).lower(*args).compile().as_text()
    return set(re.findall(r'custom_call_target="([^"]+)"', text))


def test_vmapped_solve_and_gradient_contain_no_lapack_call():
    args = tuple(jnp.asarray(z[:3]) for z in BATCH)
    calls = _custom_calls(jax.vmap(solve_dare), *args)
    assert not any("lapack" in c for c in calls), calls

    def loss(a, b, q, r, s):
        return jnp.sum(lqr_gain(a, b, q, r, s) ** 2) + jnp.sum(solve_dare(a, b, q, r))

    grad = jax.grad(loss, argnums=(0, 1, 2, 3, 4))
    compiled = jax.jit(jax.vmap(grad)).lower(*args).compile()
    calls = set(re.findall(r'custom_call_target="([^"]+)"', compiled.as_text()))
    assert not any("lapack" in c for c in calls), calls
    # The vmapped gradient is the per-member one.
    np.testing.assert_allclose(
        compiled(*args)[0][2], grad(*(z[2] for z in args))[0], rtol=1e-12, atol=1e-12
    )


# --- Gradients ----------------------------------------------------------------------

_G = tuple(z[5] for z in _random_problems(1, 6, n=3, m=2))
_W = np.random.default_rng(2).normal(size=(3, 3))
_V = np.random.default_rng(3).normal(size=(2, 3))


def _f(a, b, q, r, s):
    """A scalar of both outputs of `dlqr`: X (implicit gradient) and K (eq. (18))."""
    k, x, _ = dlqr(a, b, q, r, s)
    return jnp.sum(_W * x) + jnp.sum(_V * k)


def _directions(shape, symmetric):
    """Unit perturbations of each entry (each symmetric pair for Q and R, whose
    symmetry `solve_dare` checks)."""
    out = []
    for i in range(shape[0]):
        for j in range(shape[1]):
            if symmetric and j < i:
                continue
            d = np.zeros(shape)
            d[i, j] = 1
            out.append(0.5 * (d + d.T) if symmetric else d)
    return out


def test_gradients_match_central_differences():
    grads = jax.grad(_f, argnums=(0, 1, 2, 3, 4))(*_G)
    h = 1e-6
    exact, plus, minus = [], [], []
    for i, (arg, grad) in enumerate(zip(_G, grads)):
        for d in _directions(arg.shape, symmetric=i in (2, 3)):
            exact.append(np.sum(d * np.asarray(grad)))
            for sign, out in ((h, plus), (-h, minus)):
                out.append([z + sign * d if j == i else z for j, z in enumerate(_G)])
    # All 2 x 30 perturbed problems in one vmapped call.
    values = jax.jit(jax.vmap(_f))(*(np.stack(z) for z in zip(*(plus + minus))))
    values = np.asarray(values)
    fd = (values[: len(plus)] - values[len(plus) :]) / (2 * h)
    # Central differences with h = 1e-6 are good to ~1e-9 relative here.
    np.testing.assert_allclose(exact, fd, rtol=1e-6, atol=1e-8 * np.max(np.abs(fd)))


# --- Bad input ----------------------------------------------------------------------

GOOD = tuple(z[0] for z in BATCH[:4])


@pytest.mark.parametrize(
    "index, value, match",
    [
        (0, np.ones((4, 3)), r"A must be square \(n, n\), got shape \(4, 3\)"),
        (1, np.ones((3, 2)), r"B must have shape .* to match A \(4, 4\), got \(3, 2\)"),
        (2, np.ones((3, 3)), r"Q must have shape \(4, 4\) to match A, got \(3, 3\)"),
        (3, np.ones((3, 3)), r"R must have shape \(2, 2\) to match B .*got \(3, 3\)"),
        (4, np.ones((4, 3)), r"S must have shape \(4, 2\) to match B, got \(4, 3\)"),
    ],
)
def test_wrong_shapes_raise_value_error(index, value, match):
    args = list(GOOD) + [np.zeros((4, 2))]
    args[index] = value
    with pytest.raises(ValueError, match="solve_dare: " + match):
        solve_dare(*args)
    with pytest.raises(ValueError, match="dlqr: " + match):
        jax.jit(dlqr)(*args)


def _not_spd_r(args):
    a, b, q, r = args
    return a, b, q, np.diag([1.0, -1.0])


def _nonfinite_a(args):
    a, b, q, r = args
    return a.copy() * np.where(np.arange(4) == 2, np.nan, 1), b, q, r


def _not_stabilisable(args):
    # An unstable mode (eigenvalue 2) that B cannot reach, weighted by Q.
    _, _, q, r = args
    a = np.diag([2.0, 0.5, 0.3, -0.2])
    b = np.zeros((4, 2))
    b[1:3] = [[1.0, 0.0], [0.0, 1.0]]
    return a, b, q, r


def _nonfinite(index):
    def make(args):
        args = [np.array(v, dtype=float) for v in args]
        args[index].flat[1] = np.inf if index % 2 else np.nan
        if index in (2, 3):  # keep Q and R symmetric so finiteness is what fails
            args[index].flat[args[index].shape[0]] = args[index].flat[1]
        return tuple(args)

    return make


def _asymmetric_r(args):
    a, b, q, r = args
    return a, b, q, np.array([[1.0, 0.5], [0.0, 1.0]])


def _undetectable_unit_circle(args):
    # A mode at exactly 1 that Q does not weight: the doubling leaves it on the unit
    # circle, so the result is a solution of the DARE but not a stabilising one.
    _, _, _, r = args
    a = np.diag([1.0, 0.5, 0.3, -0.2])
    b = np.ones((4, 2)) * [[1.0, 0.0]]
    q = np.diag([0.0, 1.0, 1.0, 1.0])
    return a, b, q, r[:2, :2]


BAD = [
    (_not_spd_r, "R must be symmetric positive definite"),
    (_nonfinite_a, "A is not finite"),
    (_not_stabilisable, r"no stabilising solution found \(is \(A, B\) stabilizable"),
]
MORE_BAD = [
    (_nonfinite(1), "B is not finite"),
    (_nonfinite(2), "Q is not finite"),
    (_nonfinite(3), "R is not finite"),
    (_asymmetric_r, "R must be symmetric positive definite"),
    (_undetectable_unit_circle, "no stabilising solution found"),
]


@pytest.mark.parametrize(
    "make, match",
    BAD + MORE_BAD,
    ids=["R", "A", "stabilisable", "B-inf", "Q-nan", "R-inf", "R-asym", "unit-circle"],
)
def test_bad_values_raise_or_are_flagged(make, match):
    args = make(GOOD)
    with pytest.raises(RUNTIME_ERRORS, match="solve_dare: " + match):
        solve_dare(*args)
    with pytest.raises(RUNTIME_ERRORS, match="solve_dare: " + match):
        jax.jit(solve_dare)(*args)
    with pytest.raises(RUNTIME_ERRORS, match="dlqr: " + match):
        dlqr(*args)
    x, ok = solve_dare(*args, throw=False, return_status=True)
    assert not ok
    np.testing.assert_array_equal(x, 0)
    k, x, e, ok = dlqr(*args, throw=False, return_status=True)
    assert not ok and np.all(np.asarray(k) == 0) and np.all(np.isnan(e))


def test_too_few_steps_is_reported_as_not_converged():
    # DAREX 14 needs 31 doubling steps.
    a, b, q, r, _, _ = _case("darex14")
    with pytest.raises(RUNTIME_ERRORS, match="solve_dare: the doubling iteration did"):
        solve_dare(a, b, q, r, max_steps=10)
    x, ok = solve_dare(a, b, q, r, max_steps=10, throw=False, return_status=True)
    assert not ok and np.all(np.asarray(x) == 0)
    with pytest.raises(ValueError, match="max_steps must be >= 1"):
        solve_dare(a, b, q, r, max_steps=0)


def test_under_vmap_a_bad_member_is_flagged_and_the_others_are_exact():
    members = [tuple(z[j] for z in BATCH[:4]) for j in range(6)]
    for j, (make, _) in zip((1, 3, 4), BAD):
        members[j] = make(members[j])
    stacked = [np.stack(z) for z in zip(*members)]
    s = np.zeros((6, 4, 2))
    x, ok = _batched(*stacked, s)
    np.testing.assert_array_equal(ok, [True, False, True, False, False, True])
    assert np.all(np.isfinite(x))
    np.testing.assert_array_equal(x[~np.asarray(ok)], 0)
    good = np.asarray(ok)
    ref = np.stack([solve_discrete_are(*members[j]) for j in np.flatnonzero(good)])
    assert np.max(_batch_rel(x[good], ref)) <= 1e-13
    # With throw=True the batch raises, naming the first problem.
    with pytest.raises(RUNTIME_ERRORS, match="solve_dare: "):
        jax.vmap(solve_dare)(*stacked)
    # The gradient of a flagged member is zero, and the others' are finite.
    grad = jax.vmap(jax.grad(lambda *a: jnp.sum(solve_dare(*a, throw=False) ** 2)))(
        *stacked
    )
    assert np.all(np.isfinite(grad))
    np.testing.assert_array_equal(grad[~good], 0)


# --- return_status=True alone never raises ------------------------------------------
# `throw` defaults to `not return_status`: asking for the status is asking for a
# flag instead of an error (so a vmapped batch is not aborted by one member), while
# an explicit throw=True still raises, and the plain call still raises.

# The mode at 2 is unreachable from B and weighted by Q: not stabilisable.
UNSTABILISABLE = (np.diag([2.0, 0.5]), np.array([[0.0], [1.0]]), np.eye(2), np.eye(1))
STABILISABLE = (np.array([[1.2, 1.0], [0.0, 0.5]]),) + UNSTABILISABLE[1:]
NOT_STABILISING = r"no stabilising solution found \(is \(A, B\) stabilizable"
FUNCTIONS = {"solve_dare": solve_dare, "dlqr": dlqr, "lqr_gain": lqr_gain}


def _with_status(name):
    """`FUNCTIONS[name]` with return_status=True only, as `(X or None, K or None,
    ok)`."""

    def call(a, b, q, r):
        out = FUNCTIONS[name](a, b, q, r, return_status=True)
        if name == "solve_dare":
            return out[0], None, out[1]
        if name == "dlqr":
            return out[1], out[0], out[3]
        return None, out[0], out[1]

    return call


@pytest.mark.parametrize("name", list(FUNCTIONS))
def test_return_status_alone_flags_instead_of_raising(name):
    call = _with_status(name)
    for x, k, ok in (call(*UNSTABILISABLE), jax.jit(call)(*UNSTABILISABLE)):
        assert ok.shape == () and not bool(ok)
        for m in (x, k):
            if m is not None:
                assert np.all(np.isfinite(m)) and np.all(np.asarray(m) == 0)
    # Under vmap the bad member is flagged and the good one is exact.
    batch = [np.stack(z) for z in zip(STABILISABLE, UNSTABILISABLE)]
    x, k, ok = jax.vmap(call)(*batch)
    np.testing.assert_array_equal(ok, [True, False])
    a, b, q, r = STABILISABLE
    x_ref = solve_discrete_are(a, b, q, r)
    k_ref = np.linalg.solve(r + b.T @ x_ref @ b, b.T @ x_ref @ a)
    for m, ref in ((x, x_ref), (k, k_ref)):
        if m is not None:
            assert np.all(np.isfinite(m)) and np.all(np.asarray(m[1]) == 0)
            assert _rel(m[0], ref) <= 1e-13, _rel(m[0], ref)


@pytest.mark.parametrize("name", list(FUNCTIONS))
def test_explicit_throw_and_the_default_call_still_raise(name):
    fn = FUNCTIONS[name]
    with pytest.raises(RUNTIME_ERRORS, match=f"{name}: {NOT_STABILISING}"):
        fn(*UNSTABILISABLE, throw=True, return_status=True)
    with pytest.raises(RUNTIME_ERRORS, match=f"{name}: {NOT_STABILISING}"):
        fn(*UNSTABILISABLE)
    # throw=False without the status: silent, the zero placeholder.
    out = fn(*UNSTABILISABLE, throw=False)
    first = out[0] if name == "dlqr" else out
    assert np.all(np.asarray(first) == 0)


# --- The paper's K1 -----------------------------------------------------------------


def test_dlqr_reproduces_the_printed_k1():
    # Table III (k = 3000) A1 and B0 with Q = I4, R = 0.01 I2 (ERRATA note 5).
    a1, _, b0 = paper.table3_matrices(3000)
    q, r = np.eye(4), 0.01 * np.eye(2)
    k, x, e = dlqr(a1, b0, q, r)
    assert np.max(np.abs(np.asarray(k) - paper.K1)) <= 0.05  # measured 0.0338
    ref = solve_discrete_are(a1, b0, q, r)
    assert _rel(x, ref) <= 1e-12
    k_ref = np.linalg.solve(r + b0.T @ ref @ b0, b0.T @ ref @ a1)  # eq. (18)
    np.testing.assert_allclose(k, k_ref, rtol=1e-10)
    e_ref = np.linalg.eigvals(a1 - b0 @ k_ref)
    np.testing.assert_allclose(np.sort_complex(e), np.sort_complex(e_ref), atol=1e-10)
    assert np.max(np.abs(e)) < 1
    np.testing.assert_allclose(lqr_gain(a1, b0, q, r), k, rtol=1e-14)
    # E also works under jit (a host callback), and K, X are unchanged by it.
    k_jit, _, e_jit = jax.jit(dlqr)(a1, b0, q, r)
    np.testing.assert_allclose(k_jit, k, rtol=1e-13)
    np.testing.assert_allclose(e_jit, e, rtol=1e-12)


# --- The linear algebra added for the DARE ---------------------------------------


@pytest.mark.parametrize("n", [1, 7])
def test_lu_solve_and_spectral_radius_match_numpy(n):
    rng = np.random.default_rng(n)
    a = rng.normal(size=(3, n, n))
    if n > 1:
        a[0, 0, 0] = 0.0  # a zero leading entry needs the pivoting
    b = rng.normal(size=(3, n, 2))
    x = _linalg.solve(jnp.asarray(a), jnp.asarray(b))
    np.testing.assert_allclose(x, np.linalg.solve(a, b), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(jax.vmap(_linalg.solve)(a, b), x, rtol=1e-14)
    radius = np.max(np.abs(np.linalg.eigvals(a)), axis=-1)
    np.testing.assert_allclose(_linalg.spectral_radius(a), radius, rtol=1e-10)
    # Gradient against LAPACK-backed jnp.linalg.solve (the reference only).
    g = jax.grad(lambda a: jnp.sum(jnp.sin(_linalg.solve(a, b[0]))))(a[0])
    g_ref = jax.grad(lambda a: jnp.sum(jnp.sin(jnp.linalg.solve(a, b[0]))))(a[0])
    np.testing.assert_allclose(g, g_ref, rtol=1e-9, atol=1e-12)
    x32 = _linalg.solve(jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32))
    assert x32.dtype == jnp.float32


def test_spectral_radius_of_nilpotent_and_jordan_blocks():
    assert float(_linalg.spectral_radius(np.array([[0.0, 1.0], [0.0, 0.0]]))) == 0.0
    jordan = np.array([[0.5, 100.0], [0.0, 0.5]])
    np.testing.assert_allclose(_linalg.spectral_radius(jordan), 0.5, rtol=1e-12)
