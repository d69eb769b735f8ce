"""The fuzzing harness: random shapes, dtypes, NaN/inf, empty and huge sizes and
corrupted files into the public API and every CLI subcommand, asserting the rule of
docs/ERRORS.md. Every call either

(a) raises a clear error: `ValueError`/`TypeError` (trace time) or equinox's run-time
    error (`eqx.error_if`, also under `jax.jit`) whose message names an argument;
(b) returns a flagged result (`ok=False`, a status other than success, a controller
    whose status is `DESIGN_FAILED`); or
(c) returns a finite result, checked against an independent reference where that is
    cheap (RLS against a batch solve, the DARE against SciPy, the ZOH against
    `scipy.linalg.expm`, ...).

Never a NaN/inf result without a flag, never another exception type (IndexError,
ZeroDivisionError, TracerArrayConversionError, OverflowError, MemoryError, ...), and
from the command line never a traceback: exit code 0, or 2 with exactly one line on
stderr. Huge sizes are only ever traced (`jax.eval_shape`) or met by stubs of the
work (`_WorkStarted`): a check must refuse them from the arguments, before anything
is allocated.

**Budgets.** The profiles are registered in `tests/conftest.py`: the default one is
derandomized (the same examples on every run, no example database) and small, so
this file runs in under a minute on two cores; each property's budget below is
scaled by the profile, so

    HYPOTHESIS_PROFILE=nightly python -m pytest tests/test_fuzz.py -n 0

tries 20 times as many examples from a fresh seed. JAX compiles are the cost: the
shapes are drawn from small sets, so that compiled programs are reused.

A failing property prints hypothesis's minimal falsifying example; the reproducer
is that call. Findings of the first run are in the note of issue 12.
"""

import contextlib
import hashlib
import io
import json
import math
import re
import time
from pathlib import Path
from unittest import mock

import equinox as eqx
import hypothesis.extra.numpy as hnp
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
import scipy.linalg
from hypothesis import given, settings, strategies as st

import jaxcmsd
import jaxcmsd.io
import jaxcmsd.paper
from jaxcmsd import cli
from jaxcmsd.cli import _args as cli_args
from jaxcmsd.systems import Duffing

# --- budgets -------------------------------------------------------------------------

_SCALE = 20 if settings().max_examples >= 100 else 1


def budget(n: int):
    """`settings` for a property whose default budget is `n` examples."""
    return settings(max_examples=n * _SCALE)


# --- the rule ------------------------------------------------------------------------

_EQX_LINE = re.compile(r"EquinoxRuntimeError: (.*)")


def clear_message(error: BaseException) -> str | None:
    """The message of an error the rule allows, or None for any other error."""
    if isinstance(error, (ValueError, TypeError)) and not isinstance(
        error, jax.errors.TracerArrayConversionError
    ):
        return str(error)
    if isinstance(error, eqx.EquinoxRuntimeError):
        found = _EQX_LINE.findall(str(error))
        return found[-1] if found else str(error)
    if isinstance(error, jax.errors.JaxRuntimeError):
        found = _EQX_LINE.findall(str(error))
        return found[-1] if found else None
    return None


def names_one_of(message: str, names) -> bool:
    """Whether `message` names one of `names` (a word, e.g. ``dt``, ``A_1``)."""
    return any(
        re.search(rf"(?<![A-Za-z]){re.escape(name)}(?![a-z])", message)
        for name in names
    )


def nonfinite_leaves(out) -> list[str]:
    """Paths of the floating leaves of `out` that hold a NaN or an inf."""
    bad = []
    for path, leaf in jax.tree_util.tree_leaves_with_path(out):
        if isinstance(leaf, (jax.Array, np.ndarray, float, complex, np.number)):
            a = np.asarray(leaf)
            if a.dtype.kind in "fc" and not np.all(np.isfinite(a)):
                bad.append(jax.tree_util.keystr(path) or "result")
    return bad


def assert_rule(
    fn,
    *args,
    names,
    flagged=None,
    check=None,
    invalid=False,
    runtime_errors=True,
    allow=(),
    **kwargs,
):
    """Call `fn(*args, **kwargs)` and assert the rule; returns `(kind, value)` with
    kind ``"error"``, ``"flagged"`` or ``"result"``.

    - `names`: what a clear error message must name (argument names).
    - `flagged(out)`: whether the result carries a failure flag.
    - `check(out)`: correctness of an unflagged result (asserts).
    - `invalid`: the input is outside the function's documented domain, so an
      unflagged result is a silent acceptance (a violation).
    - `runtime_errors`: whether a run-time (value) error is allowed; `False` for the
      `return_status=True` / `throw=False` forms, which must report instead.
    - `allow`: paths of leaves that may be infinite by design (e.g. "no limit").
    """
    try:
        out = fn(*args, **kwargs)
        out = jax.block_until_ready(out)
    except Exception as e:  # noqa: BLE001 - the point is to classify it
        message = clear_message(e)
        if message is None:
            raise AssertionError(
                f"unexpected {type(e).__name__}: {str(e)[:300]}"
            ) from e
        runtime = not isinstance(e, (ValueError, TypeError))
        assert runtime_errors or not runtime, (
            f"raised a run-time error where a status was asked for: {message[:300]}"
        )
        assert names_one_of(message, names), (
            f"{type(e).__name__} names none of {names}: {message[:300]}"
        )
        return "error", message
    if flagged is not None and bool(flagged(out)):
        return "flagged", out
    bad = [p for p in nonfinite_leaves(out) if p not in allow]
    assert not bad, f"returned non-finite {bad} without a flag"
    assert not invalid, "accepted an invalid input silently (no error, no flag)"
    if check is not None:
        check(out)
    return "result", out


# --- strategies ----------------------------------------------------------------------

NAN, INF = float("nan"), float("inf")
FLOATS = (np.float64, np.float32)
# float64 and float32 most often; what a user could also pass sometimes.
DTYPES = st.sampled_from(
    [
        np.float64,
        np.float64,
        np.float32,
        np.float32,
        np.float16,
        np.int32,
        np.bool_,
        np.complex64,
    ]
)
POISON = st.sampled_from([NAN, INF, -INF])


@st.composite
def arrays(draw, shape, dtype=None, poison=True, scale=1.0):
    """An array of `shape` in `dtype` (drawn if None), with a NaN/inf at a random
    position about one time in three (floating dtypes)."""
    dtype = draw(DTYPES) if dtype is None else dtype
    a = draw(hnp.arrays(np.float64, shape, elements=st.floats(-3, 3, width=32))) * scale
    a = a.astype(dtype)
    if poison and a.size and a.dtype.kind in "fc" and draw(st.integers(0, 2)) == 0:
        a.flat[draw(st.integers(0, a.size - 1))] = draw(POISON)
    return a


def finite(*xs) -> bool:
    return all(np.all(np.isfinite(np.asarray(x))) for x in xs)


def tol(dtype) -> float:
    return float(
        np.finfo(np.dtype(dtype) if np.dtype(dtype).kind in "fc" else np.float64).eps
    )


def close(actual, expected, rtol, what):
    actual, expected = np.asarray(actual), np.asarray(expected)
    assert actual.shape == expected.shape, f"{what}: {actual.shape} vs {expected.shape}"
    scale = 1.0 + np.max(np.abs(expected), initial=0.0)
    err = np.max(np.abs(actual - expected), initial=0.0)
    assert err <= rtol * scale, f"{what}: off by {err:.3g} (tol {rtol * scale:.3g})"


# --- RLS -----------------------------------------------------------------------------

RLS_NAMES = ("regressors", "targets", "p0", "forgetting", "theta0", "checkpoints")


def rls_reference(psi, y, p0=1e6):
    """The batch solution ``(Psi^H Psi + I / p0)^-1 Psi^H Y`` of the RLS criterion
    (module docstring of jaxcmsd._rls), and the condition number of the solve."""
    kind = np.complex128 if np.iscomplexobj(psi) or np.iscomplexobj(y) else np.float64
    psi, y = np.asarray(psi, kind), np.asarray(y, kind)
    m = psi.conj().T @ psi + np.eye(psi.shape[1]) / p0
    cond = np.linalg.cond(m) if m.size else 1.0
    return np.linalg.solve(m, psi.conj().T @ y) if m.size else np.zeros(
        (0, y.shape[1]), kind
    ), cond


def rls_check(psi, y):
    def check(out):
        # Called for an unflagged result only: non-finite data must not get one.
        assert np.all(np.isfinite(psi)) and np.all(np.isfinite(y)), (
            "a result from non-finite data"
        )
        ref, cond = rls_reference(psi, y)
        theta = out.theta if hasattr(out, "theta") else out
        rtol = 1e3 * tol(np.asarray(theta).dtype) * cond
        if rtol < 1e-2:
            close(theta, ref, rtol, "theta against the batch solve")

    return check


@st.composite
def rls_data(draw, dtypes=DTYPES):
    n = draw(st.sampled_from([0, 1, 3, 6]))
    p = draw(st.sampled_from([0, 1, 2]))
    q = draw(st.sampled_from([1, 2]))
    dtype = draw(dtypes)
    return draw(arrays((n, p), dtype)), draw(arrays((n, q), dtype))


@budget(20)
@given(rls_data())
def test_rls_eager(data):
    psi, y = data
    assert_rule(
        jaxcmsd.rls,
        psi,
        y,
        names=RLS_NAMES,
        flagged=lambda r: ~r.ok,
        check=rls_check(psi, y),
    )


@budget(10)
@given(rls_data(st.sampled_from(FLOATS)))
def test_rls_throw_false_reports(data):
    psi, y = data
    assert_rule(
        jaxcmsd.rls,
        psi,
        y,
        throw=False,
        names=RLS_NAMES,
        flagged=lambda r: ~r.ok,
        runtime_errors=False,
        check=rls_check(psi, y),
    )


_rls_theta = jax.jit(lambda a, b: jaxcmsd.rls(a, b).theta)


@budget(10)
@given(
    st.sampled_from(FLOATS).flatmap(
        lambda d: st.tuples(arrays((6, 2), d), arrays((6, 1), d))
    )
)
def test_rls_jit_theta_only(data):
    """Under jit, with only `.theta` used, the check must still guard `.theta`."""
    psi, y = data
    assert_rule(_rls_theta, psi, y, names=RLS_NAMES, check=rls_check(psi, y))


@budget(4)
@given(
    st.sampled_from(FLOATS).flatmap(
        lambda d: st.tuples(arrays((4, 2), d), arrays((4, 1), d))
    )
)
def test_rls_jit_closed_over(data):
    psi, y = (jnp.asarray(a) for a in data)
    assert_rule(
        jax.jit(lambda: jaxcmsd.rls(psi, y).theta),
        names=RLS_NAMES,
        check=rls_check(*data),
    )


SCALARS = st.sampled_from([1.0, 0.5, 0.99, 1e6, 0.0, -1.0, 1.5, NAN, INF, -INF])


@budget(10)
@given(SCALARS, SCALARS, st.booleans())
def test_recursive_least_squares(forgetting, p0, jitted):
    """`RecursiveLeastSquares(forgetting, p0)`, eagerly and with traced values."""
    # p0 = inf is the unregularised criterion: a finite result where the data
    # determine theta (here they do).
    valid = 0 < forgetting <= 1 and 0 < p0
    psi, y = np.array([[1.0, 0.5], [0.2, -1.0]]), np.array([[1.0], [0.0]])

    def run(lam, p):
        est = jaxcmsd.RecursiveLeastSquares(lam, p)
        return est.update(est.init(2, 1), psi, y).theta

    fn = jax.jit(run) if jitted else run
    ref, _ = rls_reference(psi, y, p0 if p0 < INF else 1e300) if valid else (0, 0)
    assert_rule(
        fn,
        forgetting,
        p0,
        names=("forgetting", "p0"),
        invalid=not valid,
        check=None if forgetting != 1.0 else lambda t: close(t, ref, 1e-6, "theta"),
    )


# --- identification ------------------------------------------------------------------

DT_POOL = st.sampled_from([0.01, 0.1, 0.0, -0.01, NAN, INF, 1e-300])


def dt_valid(dt) -> bool:
    return bool(np.isfinite(dt) and dt > 0)


@budget(8)
@given(st.sampled_from([0, 1, 4]), st.just(1), DT_POOL, st.data())
def test_dataset_and_identify(n_samples, n, dt, data):
    """`Dataset`, then `identify` and `evaluate_model` on it (structure unique:1:0)."""
    dtype = data.draw(st.sampled_from(FLOATS + (np.int32,)))
    states = data.draw(arrays((n_samples + 1, n), dtype))
    inputs = data.draw(arrays((n_samples, 1), dtype))
    structure = jaxcmsd.Structure.unique(n, 1, 1, 0)
    invalid = not (dt_valid(dt) and finite(states, inputs))

    def run():
        dataset = jaxcmsd.Dataset(states, inputs, dt)
        model, result = jaxcmsd.identify(dataset, structure)
        return model, result, jaxcmsd.evaluate_model(model, dataset)

    assert_rule(
        run,
        names=("dt", "states", "inputs", "dataset", "regressors", "targets"),
        invalid=invalid,
    )


@budget(8)
@given(st.sampled_from([0, 1, 2]), st.just(1), st.data())
def test_polynomial_model(n, m, data):
    """`PolynomialModel` from random (possibly non-finite) matrices, then its
    simulation with a status."""
    dtype = data.draw(st.sampled_from(FLOATS))
    a1 = data.draw(arrays((n, n), dtype, scale=0.3))
    b0 = data.draw(arrays((n, m), dtype))
    x0 = data.draw(arrays((n,), dtype))
    u = data.draw(arrays((3, m), dtype))
    bad_model = not finite(a1, b0)

    def run():
        model = jaxcmsd.PolynomialModel((a1,), (b0,))
        return model.simulate(x0, u, return_status=True)

    assert_rule(
        run,
        names=("A_1", "B_0", "A", "B", "x0", "n"),
        flagged=lambda out: out[1] != jaxcmsd.SUCCESS,
        invalid=bad_model,
    )


@budget(10)
@given(
    st.sampled_from([0, 1, 2, 3, -1, 2.0, True]),
    st.sampled_from([(3,), (2, 2), (0,), (), (1, 0)]),
    DTYPES,
    st.data(),
)
def test_kron_power(i, shape, dtype, data):
    x = data.draw(arrays(shape, dtype, poison=False))

    def reference():
        out = np.ones(x.shape[:-1] + (1,), x.dtype)
        for _ in range(int(i)):
            out = np.einsum("...a,...b->...ab", out, x).reshape(x.shape[:-1] + (-1,))
        return out

    def check(out):
        assert np.asarray(out).dtype == x.dtype or x.dtype.kind == "b"
        close(
            np.asarray(out, np.complex128),
            reference().astype(np.complex128),
            10 * tol(x.dtype),
            "kron_power",
        )

    assert_rule(jaxcmsd.kron_power, x, i, names=("i", "x"), check=check)


# --- control design ------------------------------------------------------------------


@st.composite
def dare_problem(draw):
    n = draw(st.sampled_from([0, 1, 2]))
    m = draw(st.sampled_from([1, 2]))
    dtype = draw(st.sampled_from(FLOATS))
    a = draw(arrays((n, n), dtype))
    b = draw(arrays((n, m), dtype))
    g = draw(arrays((n, n), dtype, poison=False))
    q = (g @ g.T + np.eye(n, dtype=dtype)).astype(dtype)
    r = np.eye(m, dtype=dtype)
    corrupt = draw(
        st.sampled_from(["none", "none", "q_nan", "q_asym", "r_neg", "r_zero", "r_nan"])
    )
    if corrupt == "q_nan" and n:
        q[0, 0] = NAN
    elif corrupt == "q_asym" and n > 1:
        q[0, 1] += 1.0
    elif corrupt == "r_neg":
        r = -0.01 * r
    elif corrupt == "r_zero":
        r = 0 * r
    elif corrupt == "r_nan":
        r[0, 0] = NAN
    return a, b, q, r


def dare_check(a, b, q, r):
    """The returned X solves the DARE, is symmetric and stabilising; where SciPy
    finds a stabilising solution, it is that one."""
    a, b, q, r = (np.asarray(v, np.float64) for v in (a, b, q, r))

    def check(x):
        # The tolerance of the dtype computed in (float32 problems are solved in
        # float32), taken before the comparison in float64.
        eps = 1e4 * tol(np.asarray(x).dtype)
        x = np.asarray(x, np.float64)
        if a.shape[0] == 0:
            assert x.shape == (0, 0)
            return
        k = np.linalg.solve(r + b.T @ x @ b, b.T @ x @ a)
        residual = a.T @ x @ a - a.T @ x @ b @ k + q - x
        scale = 1 + np.max(np.abs(x))
        assert np.max(np.abs(residual)) <= max(eps, 1e-6) * scale * (
            1 + np.max(np.abs(a)) ** 2
        )
        assert np.max(np.abs(np.linalg.eigvals(a - b @ k))) < 1
        try:
            ref = scipy.linalg.solve_discrete_are(a, b, q, r)
        except (ValueError, np.linalg.LinAlgError):
            return
        # SciPy's Schur method can return a wrong "solution" for a nearly rank
        # deficient B (found by the nightly profile: A = 0, where X = Q exactly, and
        # SciPy gave an asymmetric X off by 680); it is the reference only where it
        # solves the DARE itself.
        k_ref = np.linalg.solve(r + b.T @ ref @ b, b.T @ ref @ a)
        res_ref = a.T @ ref @ a - a.T @ ref @ b @ k_ref + q - ref
        if np.max(np.abs(res_ref)) > 1e-8 * (
            1 + np.max(np.abs(ref))
        ) or not np.allclose(ref, ref.T):
            return
        close(x, ref, max(eps, 1e-6), "X against scipy.linalg.solve_discrete_are")

    return check


def dare_valid(a, b, q, r) -> bool:
    return (
        finite(a, b, q, r)
        and np.allclose(q, q.T)
        and (r.size == 0 or np.all(np.linalg.eigvalsh(r) > 0))
    )


DARE_NAMES = ("A", "B", "Q", "R", "S", "solve_dare", "dlqr")


def _dare_status(*problem):
    return jaxcmsd.solve_dare(*problem, return_status=True)


_dare_status_jit = jax.jit(_dare_status)


@budget(15)
@given(dare_problem(), st.booleans())
def test_solve_dare_status(problem, jitted):
    """With `return_status=True` a failed solve is a status, never an error."""
    fn = _dare_status_jit if jitted else _dare_status
    x_check = dare_check(*problem)
    assert_rule(
        fn,
        *problem,
        names=DARE_NAMES,
        flagged=lambda out: ~out[1],
        runtime_errors=False,
        invalid=not dare_valid(*problem),
        check=lambda out: x_check(out[0]),
    )


_dare_jit = jax.jit(jaxcmsd.solve_dare)


@budget(10)
@given(dare_problem(), st.booleans())
def test_solve_dare_raises(problem, jitted):
    fn = _dare_jit if jitted else jaxcmsd.solve_dare
    assert_rule(
        fn,
        *problem,
        names=DARE_NAMES,
        invalid=not dare_valid(*problem),
        check=dare_check(*problem),
    )


@budget(10)
@given(dare_problem())
def test_dlqr(problem):
    a, b, q, r = problem
    x_check = dare_check(*problem)

    def check(out):
        k, x, e, _ = out
        x_check(x)
        if a.shape[0]:
            kr = np.linalg.solve(r + b.T @ np.asarray(x) @ b, b.T @ np.asarray(x) @ a)
            close(k, kr, 1e-5, "K from X")

    assert_rule(
        jaxcmsd.dlqr,
        *problem,
        return_status=True,
        names=DARE_NAMES,
        flagged=lambda out: ~out[3],
        runtime_errors=False,
        invalid=not dare_valid(*problem),
        check=check,
    )


@st.composite
def model_and_gain(draw):
    n = draw(st.sampled_from([1, 2]))
    m = draw(st.sampled_from([1, 2]))
    dtype = draw(st.sampled_from(FLOATS))
    a1 = draw(arrays((n, n), dtype, scale=0.3))
    a2 = draw(arrays((n, n * n), dtype, scale=0.1))
    b0 = draw(arrays((n, m), dtype, poison=False)) + np.eye(n, m, dtype=dtype)
    b1 = draw(arrays((n, m * n), dtype, poison=False, scale=0.1))
    if draw(st.integers(0, 3)) == 0:
        b0[:, -1] = 0  # a zero column: B0 not of full column rank
    k1 = draw(arrays((m, n), dtype))
    return (a1, a2), (b0, b1), k1


def gains_reference(a, b, k1):
    a2, b0, b1 = (np.asarray(v, np.float64) for v in (a[1], b[0], b[1]))
    k1 = np.asarray(k1, np.float64)
    n = b0.shape[0]
    return np.linalg.pinv(b0) @ (a2 - b1 @ np.kron(k1, np.eye(n)))


@budget(10)
@given(model_and_gain(), st.sampled_from([2, 2, 1, 0, -1, 2.0]))
def test_kronecker_gains(mk, degree):
    a, b, k1 = mk
    # A B0 without full column rank is in the domain: eq. (20)'s B0^+ is the
    # pseudo-inverse (numpy.linalg.pinv), so the reference covers it. The condition
    # number is that of B0's non-zero singular values (exactly zero ones, an input
    # that does not act, are cut off the same way by both).
    sv = np.linalg.svd(np.asarray(b[0], np.float64), compute_uv=False)
    kept = sv[sv > 1e-12 * sv.max(initial=0.0)] if finite(*b) else sv[:0]
    clean_cut = np.all((sv == 0) | (sv > 1e-12 * sv.max(initial=0.0)))
    cond = kept.max() / kept.min() if kept.size and clean_cut else np.inf

    def run():
        return jaxcmsd.kronecker_gains(jaxcmsd.PolynomialModel(a, b), k1, degree)

    def check(gains):
        close(gains[0], k1, 0, "K_1")
        if degree == 2 and cond < 1e3:
            close(
                gains[1],
                gains_reference(a, b, k1),
                1e3 * tol(k1.dtype) * cond,
                "K_2 against numpy.linalg.pinv",
            )

    assert_rule(
        run,
        names=("K1", "K_1", "degree", "B_0", "B0", "model", "A_1", "A_2", "B_1"),
        invalid=not finite(*a, *b, k1),
        check=check,
    )


WEIGHT_CASES = st.sampled_from(
    ["ok", "ok", "r_neg", "r_zero", "q_nan", "q_neg", "r_inf"]
)


# The weight cases that are a valid rollout cost (Q, R finite, symmetric, PSD); an
# LQR design needs R positive definite as well, so only "ok" is valid for it.
COST_OK = ("ok", "r_zero")


def weights(case, n, m, dtype):
    q, r = np.eye(n, dtype=dtype), 0.01 * np.eye(m, dtype=dtype)
    if case == "r_neg":
        r = -r
    elif case == "r_zero":
        r = 0 * r
    elif case == "q_nan":
        q[0, 0] = NAN
    elif case == "q_neg":
        q = -q
    elif case == "r_inf":
        r[0, 0] = INF
    return q, r


@budget(10)
@given(model_and_gain(), WEIGHT_CASES, st.sampled_from([1, 2]))
def test_lqr_design(mk, case, degree):
    """`LQRDesign(model, degree)(Q, R)`: a controller with finite gains, or one whose
    status is DESIGN_FAILED, or an error naming the weights."""
    a, b, _ = mk
    n, m = b[0].shape
    q, r = weights(case, n, m, b[0].dtype)

    def run():
        return jaxcmsd.LQRDesign(jaxcmsd.PolynomialModel(a, b), degree)(q, r)

    assert_rule(
        run,
        names=("Q", "R", "model", "B_0", "B0", "A_1", "A_2"),
        flagged=lambda c: c.status != jaxcmsd.SUCCESS,
        # (A B0 without full column rank is not invalid: its gains use B0's
        # pseudo-inverse, see test_kronecker_gains.)
        invalid=case != "ok" or not finite(*a, *b),
    )


@budget(10)
@given(st.sampled_from([0, 1, 2]), st.sampled_from([1, 2]), DT_POOL, st.data())
def test_zoh_discretise(n, m, dt, data):
    dtype = data.draw(st.sampled_from(FLOATS))
    a, b = data.draw(arrays((n, n), dtype)), data.draw(arrays((n, m), dtype))
    jitted = data.draw(st.booleans())
    fn = jax.jit(jaxcmsd.zoh_discretise) if jitted else jaxcmsd.zoh_discretise

    def check(out):
        block = np.zeros((n + m, n + m))
        block[:n, :n], block[:n, n:] = a, b
        e = scipy.linalg.expm(block * dt)
        close(out[0], e[:n, :n], 1e4 * tol(dtype), "Ad against scipy expm")
        close(out[1], e[:n, n:], 1e4 * tol(dtype), "Bd against scipy expm")

    assert_rule(
        fn,
        a,
        b,
        dt,
        names=("a", "b", "dt", "A", "B"),
        invalid=not (dt_valid(dt) and finite(a, b)),
        check=check,
    )


# --- plants and closed loops ---------------------------------------------------------

_FIXED = jaxcmsd.Integrator.fixed_step()


@budget(8)
@given(
    st.sampled_from([0, 1, 3]),
    st.sampled_from([0.01, 0.0, -0.01, NAN]),
    st.booleans(),
    st.data(),
)
def test_simulate_plant(n_samples, dt, return_status, data):
    x0 = data.draw(arrays((2,), np.float64))
    u = data.draw(arrays((n_samples, 1), np.float64))
    out = assert_rule(
        jaxcmsd.simulate_plant,
        Duffing(),
        x0,
        u,
        dt,
        integrator=_FIXED,
        return_status=return_status,
        names=("x0", "u", "dt", "inputs"),
        flagged=(lambda o: o[1] != jaxcmsd.SUCCESS) if return_status else None,
        runtime_errors=not return_status or not (dt_valid(dt) and finite(x0, u)),
        invalid=not (dt_valid(dt) and finite(x0, u)),
    )
    del out


_MODEL = jaxcmsd.PolynomialModel(
    (np.array([[0.9, 0.1], [-0.1, 0.8]]),), (np.array([[0.0], [0.1]]),)
)
STEPS = st.sampled_from([1, 3, 0, -1, 2.0])


def rollout_cost_check(q, r):
    def check(out):
        xs, us = np.asarray(out.states), np.asarray(out.inputs)
        ref = np.einsum("ki,ij,kj->", xs[:-1], q, xs[:-1]) + np.einsum(
            "ki,ij,kj->", us, r, us
        )
        if not jaxcmsd.run_failed(int(out.status)):
            close(out.cost, ref, 1e-9, "cost from the returned trajectory")
            assert float(out.cost) >= 0, "a negative cost from PSD weights"

    return check


@budget(10)
@given(WEIGHT_CASES, STEPS, st.data())
def test_rollout_model(case, n_steps, data):
    x0 = data.draw(arrays((2,), np.float64))
    k = data.draw(arrays((1, 2), np.float64))
    q, r = weights(case, 2, 1, np.float64)
    # A cost needs Q, R positive semi-definite only: R = 0 (inputs free) is valid.
    valid = case in COST_OK and isinstance(n_steps, int) and n_steps >= 1
    assert_rule(
        jaxcmsd.rollout_model,
        _MODEL,
        jaxcmsd.LinearController(k),
        x0,
        n_steps,
        Q=q,
        R=r,
        names=("Q", "R", "x0", "n_steps", "K"),
        flagged=lambda o: jaxcmsd.run_failed(int(o.status)),
        invalid=not valid or not finite(x0),
        check=rollout_cost_check(q, r),
    )


@budget(5)
@given(WEIGHT_CASES, st.sampled_from([0.01, -0.01, NAN]), st.data())
def test_rollout_plant(case, dt, data):
    x0 = data.draw(arrays((2,), np.float64))
    k = data.draw(arrays((1, 2), np.float64))
    q, r = weights(case, 2, 1, np.float64)
    assert_rule(
        jaxcmsd.rollout_plant,
        Duffing(),
        jaxcmsd.LinearController(k),
        x0,
        3,
        dt,
        Q=q,
        R=r,
        integrator=_FIXED,
        names=("Q", "R", "x0", "dt", "K"),
        flagged=lambda o: jaxcmsd.run_failed(int(o.status)),
        invalid=case not in COST_OK or not dt_valid(dt) or not finite(x0),
        check=rollout_cost_check(q, r),
    )


EXTENTS = st.sampled_from([1.0, 1.5, (1.0, 0.5), NAN, INF, -1.0, 0.0])
GRID_DTYPES = st.sampled_from(
    [None, np.float64, np.float32, np.int32, np.bool_, np.float16]
)
FLOAT_DTYPES = (None, np.float64, np.float32, np.float16)


def extent_valid(extent) -> bool:
    e = np.asarray(extent, np.float64)
    return bool(np.all(np.isfinite(e) & (e > 0)))


@budget(12)
@given(EXTENTS, st.sampled_from([1, 2, 3, 0, -1, 2.0]), GRID_DTYPES)
def test_initial_state_grid(extent, n_grid, dtype):
    valid = (
        extent_valid(extent)
        and isinstance(n_grid, int)
        and n_grid >= 1
        and dtype in FLOAT_DTYPES
    )

    def check(x0s):
        assert np.asarray(x0s).dtype.kind == "f", f"{x0s.dtype} initial states"
        e = np.broadcast_to(np.asarray(extent, np.float64), (2,))
        axes = [np.linspace(-v, v, n_grid) if n_grid > 1 else np.zeros(1) for v in e]
        mesh = np.meshgrid(*axes, indexing="ij")
        ref = np.zeros((n_grid**2, 4))
        ref[:, 0], ref[:, 2] = mesh[0].ravel(), mesh[1].ravel()
        close(x0s, ref, 10 * tol(x0s.dtype), "the grid (one point: the centre)")

    assert_rule(
        jaxcmsd.initial_state_grid,
        extent,
        n_grid,
        dtype,
        names=("extent", "n_grid", "dtype"),
        invalid=dtype not in FLOAT_DTYPES
        or not extent_valid(extent)
        or not (isinstance(n_grid, int) and n_grid >= 1),
        check=check if valid else None,
    )


@budget(10)
@given(EXTENTS, st.sampled_from([1, 3, 0, -1]), GRID_DTYPES)
def test_sample_initial_states(extent, n, dtype):
    def check(x0s):
        assert np.asarray(x0s).dtype.kind == "f", f"{x0s.dtype} initial states"
        e = np.broadcast_to(np.asarray(extent, np.float64), (2,))
        assert np.all(np.abs(np.asarray(x0s)[:, [0, 2]]) <= e)

    assert_rule(
        jaxcmsd.sample_initial_states,
        jax.random.key(0),
        n,
        extent,
        dtype,
        names=("extent", "n", "dtype"),
        invalid=dtype not in FLOAT_DTYPES or not extent_valid(extent) or n < 1,
        check=check,
    )


HUGE = 10**12


@pytest.mark.parametrize(
    "call",
    [
        lambda: jaxcmsd.paper_input(HUGE),
        lambda: jaxcmsd.prbs(jax.random.key(0), HUGE),
        lambda: jaxcmsd.sample_initial_states(jax.random.key(0), HUGE),
        lambda: jaxcmsd.kron_power(jnp.zeros(4), 40),
        lambda: jaxcmsd.rollout_model(
            _MODEL, jaxcmsd.LinearController(jnp.zeros((1, 2))), jnp.zeros(2), HUGE
        ),
        lambda: jaxcmsd.LQRDesign(_MODEL, 60).gains(jnp.eye(2), jnp.eye(1)),
    ],
    ids=[
        "paper_input",
        "prbs",
        "sample_initial_states",
        "kron_power",
        "rollout_model",
        "LQRDesign",
    ],
    # (initial_state_grid checks its extent with NumPy-on-JAX values, which cannot be
    # traced: its huge grids are fuzzed through `sweep --grid` instead.)
)
def test_huge_sizes_are_refused_before_allocation(call):
    """Only traced (`jax.eval_shape`): nothing is allocated. A size whose result
    would not fit in memory must be a `ValueError` naming the argument, from the
    arguments alone."""
    assert_rule(
        lambda: jax.eval_shape(call),
        names=("n_samples", "n_grid", "n", "i", "n_steps", "degree"),
        invalid=True,
    )


@budget(10)
@given(st.sampled_from([0, 1, 5, -1]), st.sampled_from([0.01, NAN, INF, -0.01, 0.0]))
def test_paper_input(n_samples, dt):
    def check(u):
        k = np.arange(n_samples)
        s = np.sin(k * np.pi * dt)
        close(u, np.stack([s / 3, s / 5], axis=1), 1e-12, "the paper's input")

    assert_rule(
        jaxcmsd.paper_input,
        n_samples,
        dt,
        names=("n_samples", "dt"),
        invalid=n_samples < 0 or not dt_valid(dt),
        check=check,
    )


@budget(10)
@given(
    st.sampled_from([0, 1, 10, 200]),
    st.sampled_from([0.01, 0.2, NAN, -0.01]),
    st.sampled_from([0.3, NAN, -1.0, INF]),
    st.sampled_from([1, 2]),
)
def test_multisine(n_samples, dt, amplitude, n_channels):
    def check(u):
        peak = np.max(np.abs(np.asarray(u)), axis=0)
        close(peak, np.full(n_channels, amplitude), 1e-9, "peak amplitude")

    assert_rule(
        jaxcmsd.multisine,
        jax.random.key(0),
        n_samples,
        dt,
        n_channels=n_channels,
        n_tones=2,
        amplitude=amplitude,
        names=(
            "n_samples",
            "dt",
            "amplitude",
            "f_min",
            "f_max",
            "n_tones",
            "n_channels",
        ),
        invalid=n_samples < 1
        or not dt_valid(dt)
        or not (np.isfinite(amplitude) and amplitude > 0),
        check=check,
    )


@budget(10)
@given(
    st.sampled_from([0.01, -1.0, 0.0, NAN]),
    st.sampled_from([1e4, NAN, INF, -1]),
    st.sampled_from([0.0, -1.0, NAN]),
    st.sampled_from([0.0, 1.0, NAN]),
)
def test_closed_loop_objective(dt, penalty, input_weight, time_power):
    valid = (
        dt_valid(dt)
        and np.isfinite(penalty)
        and input_weight >= 0
        and np.isfinite(time_power)
    )
    assert_rule(
        jaxcmsd.ClosedLoopObjective,
        None,
        None,
        dt,
        time_power=time_power,
        input_weight=input_weight,
        failure_penalty=penalty,
        names=("dt", "failure_penalty", "input_weight", "time_power"),
        allow=(".input_limit",),
        invalid=not valid,
    )


def sweep_flags(result):
    """Per-run rule for a `SweepResult`: every run that did not fail is finite."""
    failed = np.asarray(jaxcmsd.run_failed(np.asarray(result.status)))
    for name in ("cost", "final_states"):
        v = np.asarray(getattr(result, name))
        assert np.all(np.isfinite(v[~failed])), f"{name} of a run that did not fail"
    return False


@budget(8)
@given(
    st.sampled_from([0, 1, 3]),
    st.sampled_from([1, 3]),
    st.sampled_from([1, 256, 0]),
    st.data(),
)
def test_sweep_and_summarise(size, n_steps, chunk_size, data):
    x0s = data.draw(arrays((size, 2), np.float64))
    k = data.draw(arrays((1, 2), np.float64))

    def run():
        result = jaxcmsd.sweep(
            jaxcmsd.LinearController(k),
            jaxcmsd.Scenarios(x0s, _MODEL),
            n_steps,
            chunk_size=chunk_size,
            devices=1,
        )
        sweep_flags(result)
        summary = jaxcmsd.summarise(result)
        for key in ("success_rate", "failure_rate"):
            assert np.isfinite(summary[key]), f"summary {key} = {summary[key]}"
        return result.status

    assert_rule(
        run,
        names=("x0s", "x0", "chunk_size", "n_steps", "K", "scenarios"),
        invalid=chunk_size < 1,
    )


@budget(3)
@given(st.sampled_from([(0.0, -2.0), (0.0, -INF), (NAN, 0.0), (0.0, 0.0)]))
def test_tune_qr_start(log_qr):
    """A start with R = 0 or NaN weights: refused, or a finite tuned result."""
    log_q, log_r = log_qr
    start = jaxcmsd.DiagonalWeights(jnp.full(2, log_q), jnp.full(1, log_r))
    train = jaxcmsd.Scenarios(jnp.array([[0.5, 0.0]]), _MODEL)
    assert_rule(
        jaxcmsd.tune_qr,
        jaxcmsd.LQRDesign(_MODEL, 1),
        jaxcmsd.quadratic_cost(0.01),
        start,
        optax.adam(0.1),
        train,
        train,
        n_steps=3,
        iterations=1,
        progress=False,
        devices=1,
        names=("weights", "log_q", "log_r", "Q", "R"),
        invalid=not (np.isfinite(log_q) and np.isfinite(log_r)),
    )


# --- files ---------------------------------------------------------------------------


def digest(arrays: dict) -> str:
    """The checksum of jaxcmsd's saved results (module docstring of jaxcmsd._saved),
    written out again so that the harness can forge well-formed files."""
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(json.dumps([name, a.dtype.str, list(a.shape)]).encode() + b"\n")
        h.update(a.tobytes())
    return h.hexdigest()


def forge(path, kind: str, arrays: dict):
    """A file with a valid header and checksum holding any arrays."""
    meta = {
        "kind": kind,
        "config": {},
        "arrays": {
            k: {"dtype": a.dtype.str, "shape": list(a.shape)} for k, a in arrays.items()
        },
        "sha256": digest(arrays),
    }
    jaxcmsd.io.save_npz(path, arrays, meta=meta)


def valid_arrays(kind: str, dtype) -> dict:
    rng = np.random.default_rng(0)
    if kind == "model":
        return {
            "A1": (0.5 * np.eye(2)).astype(dtype),
            "B0": np.array([[0.0], [1.0]], dtype),
        }
    if kind == "gains":
        return {"K1": np.array([[0.5, 1.0]], dtype), "K2": np.zeros((1, 4), dtype)}
    states = rng.normal(size=(6, 2)).astype(dtype)
    return {
        "states": states,
        "inputs": rng.normal(size=(5, 1)).astype(dtype),
        "dt": np.asarray(0.01, dtype),
        "clean_states": states,
    }


LOADERS = {
    "model": jaxcmsd.load_model,
    "gains": jaxcmsd.load_gains,
    "dataset": jaxcmsd.load_dataset,
}


def loaded_arrays(kind, out) -> dict:
    if kind == "model":
        return {
            **{f"A{i}": a for i, a in enumerate(out.A, 1)},
            **{f"B{i}": b for i, b in enumerate(out.B)},
        }
    if kind == "gains":
        return {f"K{j}": k for j, k in enumerate(out, 1)}
    return {k: getattr(out, k) for k in ("states", "inputs", "dt", "clean_states")}


@budget(12)
@given(st.sampled_from(sorted(LOADERS)), DTYPES, st.booleans(), st.data())
def test_forged_files_with_valid_checksums(kind, dtype, poison, data):
    """A well-formed file (valid header and checksum) holding int, bool, float16 or
    complex arrays, or NaN: refused naming the file, or loaded bitwise as floats."""
    arrays_ = valid_arrays(kind, dtype)
    if poison and dtype in (np.float64, np.float32):
        name = data.draw(st.sampled_from(sorted(arrays_)))
        arrays_[name] = arrays_[name].copy()
        arrays_[name].flat[0] = NAN
    with _tmp() as d:
        path = d / "f.npz"
        forge(path, kind, arrays_)

        def check(out):
            for name, a in loaded_arrays(kind, out).items():
                assert np.asarray(a).dtype in (np.float32, np.float64), name
                assert np.array_equal(np.asarray(a), arrays_[name]), name

        assert_rule(
            LOADERS[kind],
            path,
            names=(str(path),),
            invalid=dtype not in FLOATS,
            check=check,
        )


@contextlib.contextmanager
def _tmp():
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        yield Path(d)


def corrupt(blob: bytes, how: str, data) -> bytes:
    if how == "truncate":
        return blob[: data.draw(st.integers(0, max(0, len(blob) - 1)))]
    if how == "flip":
        i = data.draw(st.integers(0, len(blob) - 1))
        bit = data.draw(st.integers(0, 7))
        return blob[:i] + bytes([blob[i] ^ (1 << bit)]) + blob[i + 1 :]
    if how == "empty":
        return b""
    if how == "text":
        return b"u1,u2\n0.1,0.2\n"
    if how == "npy":
        buf = io.BytesIO()
        np.save(buf, np.zeros(3))
        return buf.getvalue()
    return blob


CORRUPTIONS = st.sampled_from(
    ["truncate", "flip", "flip", "empty", "text", "npy", "wrong_kind", "none"]
)


@budget(20)
@given(st.sampled_from(sorted(LOADERS)), CORRUPTIONS, st.data())
def test_loaders_on_corrupted_files(kind, how, data):
    """Every loader: a corrupted file is refused by a `ValueError` naming the file,
    or (a harmless flip) loads exactly the saved arrays."""
    saved = valid_arrays(kind, np.float64)
    with _tmp() as d:
        path, other = d / "f.npz", d / "other.npz"
        forge(path, kind, saved)
        forge(
            other,
            "gains" if kind != "gains" else "model",
            valid_arrays("gains" if kind != "gains" else "model", np.float64),
        )
        blob = (other if how == "wrong_kind" else path).read_bytes()
        path.write_bytes(corrupt(blob, how, data))

        def check(out):
            for name, a in loaded_arrays(kind, out).items():
                assert np.array_equal(np.asarray(a), saved[name]), name

        for loader in (LOADERS[kind], jaxcmsd.read_header, jaxcmsd.io.load_npz):
            assert_rule(
                loader,
                path,
                names=(str(path),),
                invalid=how in ("empty", "text", "npy", "wrong_kind")
                and loader is LOADERS[kind],
                check=check if loader is LOADERS[kind] else None,
            )


@budget(10)
@given(st.sampled_from(["gains", "model", "dataset"]), DTYPES, st.data())
def test_save_then_load(kind, dtype, data):
    """`save_*` of (possibly non-finite, non-float) results: refused, or a file that
    its own loader reads back bitwise."""
    arrays_ = valid_arrays(kind, np.float64)
    name = data.draw(st.sampled_from(sorted(arrays_)))
    arrays_ = {k: v.astype(dtype) for k, v in arrays_.items()}
    if dtype in FLOATS and data.draw(st.booleans()):
        arrays_[name].flat[0] = data.draw(POISON)
    if kind == "dataset":
        arrays_["clean_states"] = arrays_["states"]
    invalid = dtype not in FLOATS or not finite(*arrays_.values())
    with _tmp() as d:
        path = d / "f.npz"

        def run():
            if kind == "gains":
                jaxcmsd.save_gains(path, (arrays_["K1"], arrays_["K2"]))
            elif kind == "model":
                jaxcmsd.save_model(
                    path, jaxcmsd.PolynomialModel((arrays_["A1"],), (arrays_["B0"],))
                )
            else:
                jaxcmsd.save_dataset(
                    path,
                    jaxcmsd.Dataset(
                        arrays_["states"], arrays_["inputs"], arrays_["dt"]
                    ),
                )
            return LOADERS[kind](path)

        def check(out):
            for k, a in loaded_arrays(kind, out).items():
                assert np.array_equal(np.asarray(a), arrays_[k]), k

        assert_rule(
            run,
            names=(
                "gains",
                "model",
                "dataset",
                "K_1",
                "K1",
                "A_1",
                "B_0",
                "states",
                "inputs",
                "dt",
                str(path),
            ),
            invalid=invalid,
            check=check,
        )


# --- the command line ----------------------------------------------------------------


class _WorkStarted(BaseException):
    """Raised by the stubs of the library's heavy calls: the command reached its
    work, so every argument check is behind it. (A BaseException, as
    KeyboardInterrupt is, so that the CLI's last-resort ``except Exception`` for
    bugs does not turn it into an "internal error".)"""


def run_cli(argv) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            code = cli.main([str(a) for a in argv])
    except SystemExit as e:
        code = e.code
    except _WorkStarted:
        raise
    except BaseException as e:  # noqa: BLE001
        raise AssertionError(
            f"jaxcmsd {' '.join(map(str, argv))}: traceback ({type(e).__name__}: "
            f"{str(e)[:300]})"
        ) from e
    return code, out.getvalue(), err.getvalue()


def assert_cli_rule(argv, *, must_fail=False):
    """Exit 0, or 2 with exactly one line on stderr; `must_fail`: exit 2."""
    code, out, err = run_cli(argv)
    line = " ".join(map(str, argv))
    assert code in (0, 2), f"jaxcmsd {line}: exit code {code}; stderr {err!r}"
    if code == 2:
        lines = err.splitlines()
        assert len(lines) == 1 and "Traceback" not in err, (
            f"jaxcmsd {line}: {len(lines)} lines on stderr: {err[:500]!r}"
        )
    assert not must_fail or code == 2, f"jaxcmsd {line}: accepted (exit {code})"
    return code, out, err


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """Valid inputs for every subcommand on the Duffing plant (n = 2, m = 1), made
    with the library (no simulation)."""
    d = tmp_path_factory.mktemp("fuzz")
    f = {"dir": d}
    rng = np.random.default_rng(0)
    states = 0.1 * rng.normal(size=(41, 2))
    f["data"] = d / "data.npz"
    jaxcmsd.save_dataset(
        f["data"], jaxcmsd.Dataset(states, rng.normal(size=(40, 1)), 0.01)
    )
    f["model"] = d / "model.npz"
    jaxcmsd.save_model(
        f["model"],
        jaxcmsd.PolynomialModel(
            (np.array([[1.0, 0.01], [-0.01, 0.99]]),), (np.array([[0.0], [0.01]]),)
        ),
    )
    f["gains"] = d / "gains.npz"
    jaxcmsd.save_gains(f["gains"], (np.array([[0.5, 1.0]]), np.zeros((1, 4))))
    f["csv"] = d / "u.csv"
    f["csv"].write_text("u\n" + "\n".join(f"{v:.6f}" for v in rng.normal(size=8)))
    f["npz_inputs"] = d / "u.npz"
    np.savez(f["npz_inputs"], inputs=rng.normal(size=(8, 1)))
    # predict: a stable NARX model (y[k] = 0.5 y[k-1] + u[k-1]) and an input-output
    # CSV.
    f["narx_model"] = d / "narx.npz"
    structure = jaxcmsd.NARXStructure(1, 1, 1, 1, False, [(0,), (1,)])
    jaxcmsd.save_model(f["narx_model"], jaxcmsd.NARXModel(structure, [[0.5], [1.0]]))
    f["io_csv"] = d / "io.csv"
    rows = [f"{a:.6f},{b:.6f}" for a, b in rng.normal(size=(IO_ROWS, 2))]
    f["io_csv"].write_text("u,y\n" + "\n".join(rows) + "\n")
    return f


def base_argv(command: str, f: dict, out: Path) -> list:
    """A small, valid command line on the Duffing plant."""
    common = "--system duffing --integrator fixed".split()
    return {
        "simulate": ["simulate", "--inputs", f["csv"], *common],
        "identify": ["identify", "--data", f["data"], "--structure", "unique:1:0"],
        "design": ["design", "--model", f["model"], "--degree", "1"],
        "sweep": ["sweep", "--gains", f["gains"], *"--grid 2 --steps 3".split()]
        + ["--extent", "0.1", *common],
        "tune": ["tune", "--model", f["model"], *"--train 1 --test 1".split()]
        + [*"--iterations 1 --steps 3 --extent 0.1".split(), *common],
        "predict": ["predict", "--model", f["narx_model"], "--data", f["io_csv"]]
        + [*"--input u --output y".split()],
    }[command] + ["--out", out]


# The samples of the fixture's input-output CSV (predict --init must be below it).
IO_ROWS = 20
# What each subcommand writes (the others: .npz).
OUTPUT_NAME = {"sweep": "out.json", "tune": "out.json", "predict": "out.csv"}


INPUT_FLAG = {
    "simulate": "--inputs",
    "identify": "--data",
    "design": "--model",
    "sweep": "--gains",
    "tune": "--model",
    "predict": "--model",
}
INPUT_FILE = {
    "simulate": "npz_inputs",
    "identify": "data",
    "design": "model",
    "sweep": "gains",
    "tune": "model",
    "predict": "narx_model",
}


def check_output(path: Path):
    """An output written with exit code 0 holds finite numbers only."""
    if path.suffix == ".npz":
        arrays_, _ = jaxcmsd.io.load_npz(path)
        for name, a in arrays_.items():
            assert a.dtype.kind in "f" and np.all(np.isfinite(a)), f"{path}: {name}"
    elif path.suffix == ".json":
        json.loads(path.read_text(), parse_constant=lambda c: pytest.fail(c))
    elif path.suffix == ".csv":  # a header, then finite decimals
        rows = path.read_text().splitlines()[1:]
        values = np.array([row.split(",") for row in rows], dtype=np.float64)
        assert values.size and np.all(np.isfinite(values)), f"{path}"


@budget(12)
@given(st.sampled_from(sorted(INPUT_FLAG)), CORRUPTIONS, st.data())
def test_cli_corrupted_input_files(files, command, how, data):
    """Each subcommand's input file truncated, bit-flipped, empty, text named .npz,
    a single .npy, or another kind of result: one line and exit 2, or (harmless
    corruption) a finite output; never a traceback, and the input is never
    modified."""
    with _tmp() as d:
        source = files[INPUT_FILE[command]]
        bad = d / source.name
        # A saved result of another kind (a dataset is a valid --inputs of simulate).
        other = files["data" if command == "sweep" else "gains"]
        blob = (other if how == "wrong_kind" else source).read_bytes()
        bad.write_bytes(corrupt(blob, how, data))
        before = bad.read_bytes()
        out = d / OUTPUT_NAME.get(command, "out.npz")
        argv = base_argv(command, files, out)
        argv[argv.index(INPUT_FLAG[command]) + 1] = bad
        code, _, _ = assert_cli_rule(
            argv, must_fail=how in ("empty", "text", "npy", "wrong_kind")
        )
        assert bad.read_bytes() == before, "the input file was modified"
        if code == 0:
            check_output(out)
        else:
            assert not out.exists(), "a failed command left its output"


def _stubs(record: dict):
    """Stubs of the library's heavy calls (and of large generators): they record
    their arguments and raise `_WorkStarted`."""

    def stop(name):
        def stub(*args, **kwargs):
            record[name] = (args, kwargs)
            raise _WorkStarted(name)

        return stub

    def sized(name, fn, position, power=1):
        def stub(*args, **kwargs):
            if int(args[position]) ** power > 10**6:
                record[name] = (args, kwargs)
                raise _WorkStarted(name)
            return fn(*args, **kwargs)

        return stub

    real_design = jaxcmsd.LQRDesign

    def design(model, degree=1, u_max=None):
        if degree > 8:
            record["LQRDesign"] = ((model, degree), {})
            raise _WorkStarted("LQRDesign")
        return real_design(model, degree, u_max)

    return [
        mock.patch.object(jaxcmsd, name, stop(name))
        for name in ("simulate_plant", "sweep", "tune_qr", "identify", "evaluate_narx")
    ] + [
        mock.patch.object(
            jaxcmsd, "paper_input", sized("paper_input", jaxcmsd.paper_input, 0)
        ),
        mock.patch.object(
            jaxcmsd,
            "initial_state_grid",
            sized("initial_state_grid", jaxcmsd.initial_state_grid, 1, 2),
        ),
        mock.patch.object(
            jaxcmsd,
            "sample_initial_states",
            sized("sample_initial_states", jaxcmsd.sample_initial_states, 1),
        ),
        mock.patch.object(jaxcmsd, "LQRDesign", design),
        mock.patch.object(jaxcmsd.paper, "reproduce", stop("reproduce")),
    ]


def run_until_work(argv):
    """`assert_cli_rule(argv)` with the heavy calls stubbed: returns the exit code,
    or "work" if the command reached its work."""
    record: dict = {}
    with contextlib.ExitStack() as stack:
        for patch in _stubs(record):
            stack.enter_context(patch)
        try:
            code, _, _ = assert_cli_rule(argv)
        except _WorkStarted:
            return "work", record
    return code, record


# Values for the numeric options, and whether an option must refuse them. Huge counts
# (>= the "huge" floor) must be refused from the arguments (issue 12, Build 4); the
# exact limits are the CLI's, anything between a small valid value and the floor may
# go either way.
TEXTS = [
    "1",
    "2",
    "3",
    "0",
    "-1",
    "2.5",
    "nan",
    "inf",
    "-inf",
    "1e-300",
    "1e308",
    "0.2",
    "100000",
    "1000000000000",
    "99999999999999999999999",
    "1_0",
    "x",
]
# The smallest value each count must be refused at: the CLI's documented load
# limits (README, "Command line"; the constants of jaxcmsd.cli._args) plus one.
COUNTS = {
    "--samples": cli_args.MAX_SAMPLES + 1,
    "--grid": math.isqrt(cli_args.MAX_RUNS) + 1,
    "--random": cli_args.MAX_RUNS + 1,
    "--steps": cli_args.MAX_STEPS + 1,
    "--train": cli_args.MAX_RUNS + 1,
    "--test": cli_args.MAX_RUNS + 1,
    "--degree": 40,  # the limit is on the gains' entries, which depend on n and m
    "--iterations": cli_args.MAX_ITERATIONS + 1,
}
POSITIVE = ("--dt", "--extent", "--learning-rate")
OPTIONS = {
    "simulate": ["--dt", "--seed", "--samples", "--x0"],
    "identify": ["--structure"],
    "design": ["--degree", "--q-diag", "--r-diag"],
    "sweep": [
        "--grid",
        "--random",
        "--steps",
        "--dt",
        "--extent",
        "--u-max",
        "--seed",
        "--coords",
    ],
    "tune": [
        "--train",
        "--test",
        "--iterations",
        "--learning-rate",
        "--steps",
        "--dt",
        "--extent",
        "--u-max",
        "--seed",
        "--degree",
    ],
    "predict": ["--init", "--dt"],
}


def must_refuse(flag: str, text: str) -> bool:
    try:
        value = float(text)
    except ValueError:
        return True
    if flag in COUNTS:
        low = 0 if flag == "--iterations" else 1
        return not value.is_integer() or not low <= value < COUNTS[flag]
    if flag in POSITIVE:
        return not (np.isfinite(value) and value > 0)
    if flag == "--u-max":
        return not (np.isfinite(value) and value >= 0)
    if flag == "--seed":
        return not value.is_integer() or not 0 <= value < cli_args.MAX_SEED
    if flag == "--init":  # the model's max_lag is 1, the data have IO_ROWS samples
        return not value.is_integer() or not 1 <= value < IO_ROWS
    return False


def set_option(argv: list, flag: str, text: str) -> list:
    argv = list(argv)
    if flag in ("--grid", "--random"):
        for other in ("--grid", "--random"):
            if other in argv:
                i = argv.index(other)
                del argv[i : i + 2]
    if flag in ("--samples", "--seed") and argv[0] == "simulate":
        i = argv.index("--inputs")
        argv[i : i + 2] = ["--multisine"]
    if flag in argv:
        argv[argv.index(flag) + 1] = text
    else:
        argv[-2:-2] = [f"{flag}={text}"]
    return argv


@budget(30)
@given(st.sampled_from(sorted(OPTIONS)), st.data())
def test_cli_options_are_checked_before_the_work(files, command, data):
    """One option of a valid command line set to a drawn value: invalid or huge
    values are refused (one line, exit 2) before any work starts; never a
    traceback."""
    flag = data.draw(st.sampled_from(OPTIONS[command]))
    text = data.draw(
        st.sampled_from(
            TEXTS
            + (
                [
                    "unique:0:0",
                    "unique:2:x",
                    "paper",
                    "unique:6:0",
                    "0,1",
                    "0,0",
                    "1,-1",
                ]
                if flag in ("--structure", "--coords", "--x0", "--q-diag", "--r-diag")
                else []
            )
        )
    )
    with _tmp() as d:
        out = d / OUTPUT_NAME.get(command, "out.npz")
        argv = set_option(base_argv(command, files, out), flag, text)
        code, record = run_until_work(argv)
        if (
            flag in COUNTS
            or flag in POSITIVE
            or flag in ("--u-max", "--seed", "--init")
        ):
            if must_refuse(flag, text):
                assert code == 2, (
                    f"jaxcmsd {' '.join(map(str, argv))}: {flag} {text} not refused "
                    f"before the work ({code}, reached {sorted(record)})"
                )
        assert not out.exists() or code == 0


@budget(12)
@given(
    st.sampled_from(
        [
            "--tuning-train",
            "--tuning-test",
            "--tuning-iterations",
            "--tuning-seeds",
            "--tuning-learning-rate",
            "--processes",
        ]
    ),
    st.sampled_from(TEXTS),
)
def test_cli_reproduce_checks_its_sizes_first(flag, text):
    """`reproduce` (stubbed): a bad size is refused before the study starts."""
    with _tmp() as d:
        argv = ["reproduce", "--out", d / "rep", flag, text]
        code, record = run_until_work(argv)
        try:
            value = float(text)
        except ValueError:
            value = NAN
        if flag == "--tuning-learning-rate":
            bad = not (np.isfinite(value) and value > 0)
        elif flag == "--processes":
            bad = value not in (1.0, 2.0)
        else:
            # Zero iterations is valid: the tuning then evaluates its start only.
            low = 0 if flag == "--tuning-iterations" else 1
            bad = (
                not (value.is_integer() and low <= value < 10**9)
                if np.isfinite(value)
                else True
            )
        if bad:
            assert code == 2, f"reproduce {flag} {text}: not refused ({code})"


@budget(10)
@given(st.sampled_from(sorted(INPUT_FLAG)), st.sampled_from(["input", "twice"]))
def test_cli_outputs_never_overwrite_inputs(files, command, clash):
    """An output path equal to an input path, or two outputs on one path: refused
    (exit 2) and the input left as it was."""
    with _tmp() as d:
        source = d / files[INPUT_FILE[command]].name
        source.write_bytes(files[INPUT_FILE[command]].read_bytes())
        if command == "simulate":
            source = d / "u.csv"
            source.write_bytes(files["csv"].read_bytes())
        before = source.read_bytes()
        argv = base_argv(command, files, d / "out.x")
        argv[argv.index(INPUT_FLAG[command]) + 1] = source
        if clash == "input":
            argv[-1] = source
        else:
            second = {"identify": "--report", "tune": "--gains-out"}.get(command)
            if second is None:
                return
            argv[-1] = d / "same.json"
            argv += [second, d / "same.json"]
        code, _ = run_until_work(argv)
        assert code == 2, f"{clash}: accepted ({code})"
        assert source.read_bytes() == before, "the input was overwritten"


def csv_rows(draw_values, m):
    return [",".join(f"{v:.4f}" for v in row) for row in draw_values]


@budget(12)
@given(
    st.lists(
        st.lists(st.floats(-1, 1), min_size=2, max_size=2), min_size=1, max_size=5
    ),
    st.sampled_from(
        [
            "none",
            "header",
            "trailing_letter",
            "trailing_comma",
            "nul",
            "bom",
            "underscore",
            "bom_header",
        ]
    ),
)
def test_cli_csv_inputs(rows, first):
    """`simulate --inputs u.csv` on the CMSD (m = 2), with the first line malformed:
    refused with one line, or every data row read (the stubbed simulation sees
    them all)."""
    lines = [",".join(f"{v:.4f}" for v in row) for row in rows]
    malformed = False
    if first == "header":
        lines.insert(0, "u1,u2")
    elif first == "bom_header":
        lines.insert(0, "\ufeffu1,u2")
    elif first == "trailing_letter":
        lines[0] += "O"
        malformed = True
    elif first == "trailing_comma":
        lines[0] = lines[0].split(",")[0] + ","
        malformed = True
    elif first == "nul":
        lines[0] += "\x00"
        malformed = True
    elif first == "bom":
        lines[0] = "\ufeff" + lines[0]
    elif first == "underscore":
        lines[0] = "1_0," + lines[0].split(",")[1]
        malformed = True
    with _tmp() as d:
        path = d / "u.csv"
        path.write_text("\n".join(lines) + "\n", encoding="utf-8")
        argv = ["simulate", "--inputs", path, "--out", d / "o.npz"]
        code, record = run_until_work(argv)
        if malformed:
            assert code == 2, f"malformed first line {lines[0]!r} accepted"
        elif code == "work":
            u = record["simulate_plant"][0][2]
            assert np.asarray(u).shape == (len(rows), 2), (
                f"{len(rows)} data rows read as {np.asarray(u).shape[0]} samples"
            )


def test_budget_is_bounded():
    """The default profile keeps every property small (a reminder, not a limit)."""
    assert _SCALE == 1 or settings().max_examples >= 100
    assert math.isfinite(settings().max_examples)


@pytest.mark.parametrize(
    "command, flag, text",
    [
        ("simulate", "--seed", "99999999999999999999999"),
        ("simulate", "--samples", "1000000000000"),
        ("simulate", "--dt", "0.2"),
        ("sweep", "--grid", "100000"),
        ("sweep", "--random", "1000000000000"),
        ("sweep", "--seed", "99999999999999999999999"),
        ("design", "--degree", "40"),
        ("tune", "--train", "1000000000000"),
        ("tune", "--steps", "1000000000000"),
    ],
)
def test_cli_options_examples(files, command, flag, text):
    """The option values of issue 12 (and the Build 4 ceilings), every run: the same
    check as `test_cli_options_are_checked_before_the_work`, whose draws may miss
    them in the default budget."""
    with _tmp() as d:
        out = d / OUTPUT_NAME.get(command, "out.npz")
        argv = set_option(base_argv(command, files, out), flag, text)
        if command == "simulate" and flag == "--dt":
            argv = set_option(argv, "--samples", "10")
        if command == "sweep" and flag == "--seed":
            argv = set_option(argv, "--random", "4")
        code, record = run_until_work(argv)
        if must_refuse(flag, text) or flag == "--dt":
            assert code in (2, "work") if flag == "--dt" else code == 2, (
                f"{flag} {text}: not refused before the work ({code}, {sorted(record)})"
            )


# --- numbers (issue 37) --------------------------------------------------------------
# One rule reads every number of the CSV readers and of the command line
# (`jaxcmsd.io.DECIMAL`), in time linear in the text's length.

# Texts a quadratic pattern (``\d+\.?\d*``) took seconds on: a long run of digits, or
# digits split by one fraction point or exponent, then one character that fails.
_ADVERSARIAL = ("1", "1.", ".1", "1e1", "1e+1", "11.11e")


@budget(10)
@given(
    unit=st.sampled_from(_ADVERSARIAL),
    bad=st.sampled_from(("x", ".", "e", "-", " ", "_", "1e")),
)
def test_decimal_pattern_is_linear_on_adversarial_texts(unit, bad):
    """200,000 characters in well under a second (the old pattern needed about a
    second for 8,000, growing with the square of the length)."""
    text = unit * (200_000 // len(unit)) + bad
    start = time.perf_counter()
    jaxcmsd.io.DECIMAL.fullmatch(text)
    assert time.perf_counter() - start < 1.0


_NUMBERISH = st.text(alphabet="0123456789+-.eE_ inx", max_size=12)


def _reference_is_decimal(text: str) -> bool:
    """A decimal as people write it: what Python's float() reads, from digits, sign,
    point and exponent only (float() also takes "1_0", " 1", "inf", "nan")."""
    if not text or any(c not in "0123456789+-.eE" for c in text):
        return False
    try:
        float(text)
    except ValueError:
        return False
    return True


@budget(200)
@given(text=_NUMBERISH)
def test_decimal_pattern_accepts_exactly_the_decimals(text):
    assert bool(jaxcmsd.io.DECIMAL.fullmatch(text)) == _reference_is_decimal(text), text
    # The command line's parser follows the same rule (and refuses non-finite).
    if _reference_is_decimal(text) and np.isfinite(float(text)):
        assert cli_args.decimal(text) == float(text)
    else:
        with pytest.raises(ValueError, match="number"):
            cli_args.decimal(text)


# --- metrics of nearly constant data (issue 37) --------------------------------------

_METRICS = {
    "nrmse": (jaxcmsd.nrmse, 0.0, 1.0),
    "r2": (jaxcmsd.r2, 1.0, 0.0),
    "fit": (jaxcmsd.fit_percent, 100.0, 0.0),
}


@budget(40)
@given(
    value=st.floats(-1e6, 1e6, allow_nan=False).filter(lambda v: abs(v) > 1e-6),
    n=st.sampled_from((2, 7, 198, 3000)),  # few shapes: few compiles
    ulps=st.sampled_from((0, 1, 2, 8, 20, 40, 60, 100, 200)),
    offset=st.sampled_from((0.0, 1e-3, 1.0)),
    dtype=st.sampled_from((np.float64, np.float32)),
)
def test_metrics_of_nearly_constant_columns_on_both_sides_of_the_line(
    value, n, ulps, offset, dtype
):
    """A column whose spread is within 32 units of rounding of its magnitude is
    constant: a perfect model scores the limits, any other no better than the mean
    (never a huge ratio of an error to a spread of rounding). Past the line it is a
    signal: the metrics are the formula's (NumPy, float64), however large. Jitters
    of 0 to 200 units in the last place straddle the line."""
    rng = np.random.default_rng(n)
    y = np.full(n, value, dtype)
    y = y + (rng.integers(-ulps, ulps + 1, n) * np.spacing(y)).astype(dtype)
    y_hat = (y + dtype(offset * max(abs(value), 1.0))).astype(dtype)
    y64, e64 = y.astype(np.float64), y.astype(np.float64) - y_hat.astype(np.float64)
    spread = np.std(y64 - y64[0]) / np.max(np.abs(y64))
    line = 32 * np.finfo(dtype).eps
    nrmse = np.sqrt(np.mean(e64**2)) / (np.std(y64 - y64[0]) or 1.0)
    formula = {"nrmse": nrmse, "r2": 1 - nrmse**2, "fit": 100 * (1 - nrmse)}
    for name, (fn, best, worst) in _METRICS.items():
        got = np.asarray(fn(y, y_hat))
        assert got.dtype == dtype and np.isfinite(got), (name, got)
        if spread <= 0.9 * line:
            assert got == (best if offset == 0.0 else worst), (name, got, spread)
        elif spread >= 1.1 * line:
            np.testing.assert_allclose(got, formula[name], rtol=1e-3, err_msg=name)
    if spread <= 0.9 * line:
        assert float(jaxcmsd.vaf(y, y_hat)) == 100.0  # the offset's variance is 0


@budget(30)
@given(
    # Powers of two: the scaled records are exactly the record, in other units.
    scale=st.sampled_from((2.0**-1000, 2.0**-100, 1.0, 2.0**100, 2.0**1000)),
    spread=st.sampled_from((1e-12, 1e-3, 1.0)),
    error=st.sampled_from((0.0, 1e-6, 1.0, 1e6)),
)
def test_metrics_are_finite_and_scale_free(scale, spread, error):
    """The normalised metrics do not depend on the units: the same record in units
    2^1000 times larger or smaller scores the same, finite."""
    k = np.linspace(0, 6, 50)
    y = 1.0 + spread * np.sin(k)
    y_hat = y + error * spread * np.cos(3 * k)
    for name, (fn, _, _) in _METRICS.items():
        ref = np.asarray(fn(y, y_hat))
        got = np.asarray(fn(y * scale, y_hat * scale))
        assert np.isfinite(got), (name, scale)
        np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-9, err_msg=name)
