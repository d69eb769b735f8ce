"""Control-toolbox basics beside `dlqr`, with python-control's signatures and returns:
the steady-state Kalman gain `dlqe` (the DARE's dual), the continuous-time `care`
and `lqr`, and the controllability and observability matrices `ctrb`, `obsv` with
their rank tests.

All are jit-, vmap- and grad-able in float32 and float64 (the eigenvalues they
return come from a NumPy host callback, as `jaxcmsd.dlqr`'s do, and carry no
gradient); the rank tests are eager (they return Python bools).

**CARE.** ``A^T X + X A - (X B + S) R^-1 (B^T X + S^T) + Q = 0`` is solved by the
matrix sign function of its Hamiltonian (Roberts 1971; Byers 1987): with
``A_s = A - B R^-1 S^T``, ``G = B R^-1 B^T``, ``Q_s = Q - S R^-1 S^T`` and
``H = [[A_s, -G], [-Q_s, -A_s^T]]``, the Newton iteration ``Z <- (c Z + (c Z)^-1) / 2``
(determinant scaling ``c = |det Z|^(-1/2n)``) converges to ``W = sign(H)`` when `H`
has no eigenvalue on the imaginary axis, and the stabilising solution solves
``[W12; W22 + I] X = -[W11 + I; W21]`` (least squares, by its normal equations).
Only matrix products and LU solves (jaxcmsd's own, LAPACK-free): it vmaps on CPU
without the batched-LAPACK deadlock. A fixed number of iterations (`iterations`,
default 60: the scaled iteration converges in 10-20 on well-posed problems) makes
the solve differentiable by reverse and forward mode through the iterations; the
derivative of the converged iteration is that of the solution. A solve whose CARE
residual is not small (no stabilising solution: an uncontrollable unstable mode, or
``R`` not positive definite) is an error, or a flag with ``return_status=True``.
"""

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, ArrayLike, Bool, Complex, Float, Real

from ._custom_types import ScalarLike, is_concrete
from ._dare import DEFAULT_MAX_STEPS, should_throw
from ._linalg import lu_factor, lu_solve, solve
from ._lqr import _dlqr, _eigvals
from ._weights import check_weight, weight_is_bad


def _matrix(x, name, shape, fn):
    x = jnp.asarray(x)
    if x.ndim == 0 and shape[0] == shape[1] == 1:
        x = x.reshape(1, 1)  # a scalar weight for one input, as python-control
    if x.shape != shape:
        raise ValueError(f"{fn}: {name} must have shape {shape}, got {x.shape}")
    return x


def _floats(fn, *arrays):
    dtype = jnp.result_type(float, *[jnp.asarray(a) for a in arrays if a is not None])
    if not jnp.issubdtype(dtype, jnp.floating):
        raise ValueError(f"{fn}: real floating inputs are required, got {dtype}")
    return dtype


def _square(a, fn, name="A"):
    a = jnp.asarray(a)
    if a.ndim != 2 or a.shape[0] != a.shape[1]:
        raise ValueError(f"{fn}: {name} must be square (n, n), got {a.shape}")
    return a


def dlqe(
    A: Real[ArrayLike, "n n"],
    G: Real[ArrayLike, "n p"] | Real[ArrayLike, " n"],
    C: Real[ArrayLike, "q n"] | Real[ArrayLike, " n"],
    QN: Real[ArrayLike, "p p"] | ScalarLike,
    RN: Real[ArrayLike, "q q"] | ScalarLike,
    *,
    throw: bool | None = None,
    return_status: bool = False,
    max_steps: int = DEFAULT_MAX_STEPS,
) -> (
    tuple[Float[Array, "n q"], Float[Array, "n n"], Complex[Array, " n"]]
    | tuple[
        Float[Array, "n q"], Float[Array, "n n"], Complex[Array, " n"], Bool[Array, ""]
    ]
):
    """Steady-state Kalman gain of ``x[k+1] = A x[k] + B u[k] + G w[k]``,
    ``y[k] = C x[k] + v[k]``, ``cov(w) = QN``, ``cov(v) = RN``, as python-control's
    `dlqe`: the DARE's dual, ``(L^T, P) = dlqr(A^T, C^T, G QN G^T, RN)``.

    **Arguments:**

    - `A`: state matrix, `(n, n)`.
    - `G`: noise input matrix, `(n, p)` (or `(n,)` for one noise input).
    - `C`: output matrix, `(q, n)` (or `(n,)` for one output).
    - `QN`: process noise covariance ``cov(w)``, `(p, p)` (a scalar for one noise
      input).
    - `RN`: measurement noise covariance ``cov(v)``, `(q, q)` (a scalar for one
      output).
    - `throw`, `return_status`, `max_steps`: as for [`jaxcmsd.dlqr`][] (`throw`
      defaults to `None`, meaning `not return_status`; `max_steps` >= 1).

    **Returns:** `(L, P, E)`: the gain `L` `(n, q)` of the estimator
    ``xhat[k+1] = A xhat[k] + B u[k] + L (y[k] - C xhat[k])``, the steady-state
    prediction error covariance `P` `(n, n)`, and the eigenvalues `E` of ``A - L C``
    (complex; no gradient). With `return_status=True`, `(L, P, E, ok)`. `throw`,
    `return_status` and `max_steps` (the doubling's steps) are as for
    `jaxcmsd.dlqr`.

    `QN` and `RN` are covariances: `QN` must be finite, symmetric and positive
    semi-definite, `RN` finite, symmetric and positive definite (the DARE needs it).
    A concrete one that is not is refused at once (also with `return_status=True`);
    a traced one is an error on every returned value, or with `return_status=True`
    `ok = False` with zero `L`, `P` and NaN `E`.

    **Raises:** `ValueError` for shapes that do not fit (scalar `QN`, `RN` are
    accepted for one noise input or one output), and "dlqe: QN must be finite,
    symmetric and positive semi-definite, got ..." (or "dlqe: RN must be finite,
    symmetric and positive definite, got ...") for a concrete `QN` (`RN`) that is
    not; for traced ones the same messages as an `eqx.error_if`; a failed DARE as
    `jaxcmsd.dlqr` does, with messages in `dlqe`'s terms: "dlqe: no stabilising
    solution found (is (A, C) detectable and (A, G QN G^T) stabilizable? ...)",
    "dlqe: C is not finite", ...
    """
    if int(max_steps) < 1:
        raise ValueError(f"dlqe: max_steps must be >= 1, got {max_steps}")
    a = _square(A, "dlqe")
    n = a.shape[0]
    g = jnp.asarray(G)
    g = g.reshape(n, 1) if g.ndim == 1 and n > 0 else g
    c = jnp.asarray(C)
    c = c.reshape(1, n) if c.ndim == 1 else c
    if g.ndim != 2 or g.shape[0] != n:
        raise ValueError(f"dlqe: G must have shape ({n}, p), got {g.shape}")
    if c.ndim != 2 or c.shape[1] != n:
        raise ValueError(f"dlqe: C must have shape (q, {n}), got {c.shape}")
    p, q = g.shape[1], c.shape[0]
    qn = _matrix(QN, "QN", (p, p), "dlqe")
    rn = _matrix(RN, "RN", (q, q), "dlqe")
    dtype = _floats("dlqe", a, g, c, qn, rn)
    a, g, c, qn, rn = (m.astype(dtype) for m in (a, g, c, qn, rn))
    code = _noise_code(qn, rn)
    throw = should_throw(throw, return_status)
    if code is not None:
        # A member with a bad QN or RN gets the trivial problem (A = 0, no noise:
        # P = 0, L = 0), so that the DARE neither fails nor raises for it and its
        # failure is told in QN's or RN's terms below.
        bad = code != 0
        a, qn = jnp.where(bad, 0, a), jnp.where(bad, 0, qn)
        rn = jnp.where(bad, jnp.eye(q, dtype=dtype), rn)
    k, x, e, ok = _dlqr(a.T, c.T, g @ qn @ g.T, rn, None, int(max_steps), throw,
                        True, "dlqe")  # fmt: skip
    if code is not None:
        ok = ok & ~bad
        k, x = jnp.where(bad, 0, k), jnp.where(bad, 0, x)
        e = jnp.where(bad, jnp.nan, e)
        if throw:
            k, x, e = eqx.branched_error_if((k, x, e), bad, code, _NOISE_MESSAGES)
    return (k.T, x, e, ok) if return_status else (k.T, x, e)


_NOISE_MESSAGES = (
    "",
    "dlqe: QN must be finite, symmetric and positive semi-definite",
    "dlqe: RN must be finite, symmetric and positive definite",
)


def _noise_code(qn, rn):
    """`dlqe`'s noise covariances checked: a concrete one that is not a covariance
    (`QN` positive semi-definite, `RN` positive definite) is a `ValueError` now.
    Returns `None` when both are concrete, else the failure code of the traced ones
    (an `int32` scalar: 0 valid, 1 `QN`, 2 `RN`; the index into `_NOISE_MESSAGES`).
    """
    failed = []
    for name, value, definite in (("QN", qn, False), ("RN", rn, True)):
        if is_concrete(value):
            check_weight(value, f"dlqe: {name}", definite=definite)
            failed.append(jnp.zeros((), bool))
        else:
            failed.append(weight_is_bad(value, definite=definite))
    if is_concrete((qn, rn)):
        return None
    return jnp.select(failed, [1, 2], 0).astype(jnp.int32)


def ctrb(
    A: Real[ArrayLike, "n n"], B: Real[ArrayLike, "n m"] | Real[ArrayLike, " n"]
) -> Float[Array, "n nm"]:
    """The controllability matrix ``[B, A B, ..., A^(n-1) B]`` `(n, n m)` of `A`
    `(n, n)` and `B` `(n, m)`, as python-control's `ctrb`.

    **Arguments:**

    - `A`: `(n, n)`.
    - `B`: `(n, m)`, or `(n,)` for one input.

    **Returns:** shape `(n, n m)`, in the floating dtype of the inputs (JAX's
    default float for integer ones). jit-, vmap- and grad-able.

    **Raises:** `ValueError` for an `A` that is not square, a `B` that does not fit
    it, or complex inputs.
    """
    a = _square(A, "ctrb")
    b = jnp.asarray(B)
    b = b.reshape(-1, 1) if b.ndim == 1 else b
    if b.ndim != 2 or b.shape[0] != a.shape[0]:
        raise ValueError(f"ctrb: B must have shape ({a.shape[0]}, m), got {b.shape}")
    dtype = _floats("ctrb", a, b)
    a, b = a.astype(dtype), b.astype(dtype)
    blocks = [b]
    for _ in range(a.shape[0] - 1):
        blocks.append(a @ blocks[-1])
    return jnp.concatenate(blocks, axis=1)


def obsv(
    A: Real[ArrayLike, "n n"], C: Real[ArrayLike, "q n"] | Real[ArrayLike, " n"]
) -> Float[Array, "nq n"]:
    """The observability matrix ``[C; C A; ...; C A^(n-1)]`` `(n q, n)` of `A`
    `(n, n)` and `C` `(q, n)`, as python-control's `obsv`: the transpose of
    ``ctrb(A^T, C^T)``.

    **Arguments:**

    - `A`: `(n, n)`.
    - `C`: `(q, n)`, or `(n,)` for one output.

    **Returns:** shape `(n q, n)`, in the floating dtype of the inputs (JAX's
    default float for integer ones). jit-, vmap- and grad-able.

    **Raises:** `ValueError` for an `A` that is not square, a `C` that does not fit
    it, or complex inputs.
    """
    a = _square(A, "obsv")
    c = jnp.asarray(C)
    c = c.reshape(1, -1) if c.ndim == 1 else c
    if c.ndim != 2 or c.shape[1] != a.shape[0]:
        raise ValueError(f"obsv: C must have shape (q, {a.shape[0]}), got {c.shape}")
    return ctrb(a.T, c.T).T


def _rank(m, tol):
    s = np.linalg.svd(np.asarray(m, np.float64), compute_uv=False)
    if s.size == 0:
        return 0
    if tol is None:
        tol = s[0] * max(m.shape) * np.finfo(np.asarray(m).dtype).eps
    return int(np.sum(s > tol))


def is_controllable(
    A: Real[ArrayLike, "n n"],
    B: Real[ArrayLike, "n m"] | Real[ArrayLike, " n"],
    tol: float | None = None,
) -> bool:
    """Whether ``rank ctrb(A, B) = n`` (singular values above `tol`, default
    ``s_max max(shape) eps`` as `numpy.linalg.matrix_rank`). Eager.

    **Arguments:**

    - `A`: `(n, n)`; `B`: `(n, m)`, or `(n,)` for one input (as
      [`jaxcmsd.ctrb`][]).
    - `tol`: the singular-value threshold, an absolute float; `None` (default) for
      ``s_max max(n, n m) eps``, with ``eps`` that of the inputs' dtype (so
      float32 inputs get a larger threshold).

    **Returns:** a Python `bool`. The singular values are computed by NumPy, in
    float64, on concrete arrays: it cannot be called under `jit` or `vmap`.

    **Raises:** `ValueError` as [`jaxcmsd.ctrb`][];
    `jax.errors.TracerArrayConversionError` for traced inputs.
    """
    m = ctrb(A, B)
    return _rank(m, tol) == m.shape[0]


def is_observable(
    A: Real[ArrayLike, "n n"],
    C: Real[ArrayLike, "q n"] | Real[ArrayLike, " n"],
    tol: float | None = None,
) -> bool:
    """Whether ``rank obsv(A, C) = n`` (as `is_controllable`). Eager.

    **Arguments:**

    - `A`: `(n, n)`; `C`: `(q, n)`, or `(n,)` for one output (as
      [`jaxcmsd.obsv`][]).
    - `tol`: as for [`jaxcmsd.is_controllable`][] (default
      ``s_max max(n q, n) eps``).

    **Returns:** a Python `bool` (eager, as `is_controllable`: not under `jit` or
    `vmap`).

    **Raises:** `ValueError` as [`jaxcmsd.obsv`][];
    `jax.errors.TracerArrayConversionError` for traced inputs.
    """
    m = obsv(A, C)
    return _rank(m, tol) == m.shape[1]


def _sign(h, iterations):
    eye = jnp.eye(h.shape[0], dtype=h.dtype)
    n2 = h.shape[0]

    def body(_, z):
        lu, perm = lu_factor(z)
        zinv = lu_solve(lu, perm, eye)
        logdet = jnp.sum(jnp.log(jnp.abs(jnp.diagonal(lu))))
        scale = jnp.exp(-logdet / n2)
        scale = jnp.where(jnp.isfinite(scale) & (scale > 0), scale, 1.0)
        return 0.5 * (scale * z + zinv / scale)

    return lax.fori_loop(0, iterations, body, h)


@eqx.filter_jit
def _care(a, b, q, r, s, iterations):
    n = a.shape[0]
    r_inv_bt = solve(r, b.T)  # R^-1 B^T
    r_inv_st = solve(r, s.T)
    a_s = a - b @ r_inv_st
    g = b @ r_inv_bt
    q_s = q - s @ r_inv_st
    g, q_s = 0.5 * (g + g.T), 0.5 * (q_s + q_s.T)
    h = jnp.block([[a_s, -g], [-q_s, -a_s.T]])
    w = _sign(h, iterations)
    eye = jnp.eye(n, dtype=a.dtype)
    lhs = jnp.concatenate([w[:n, n:], w[n:, n:] + eye], axis=0)
    rhs = -jnp.concatenate([w[:n, :n] + eye, w[n:, :n]], axis=0)
    x = solve(lhs.T @ lhs, lhs.T @ rhs)
    x = 0.5 * (x + x.T)
    k = solve(r, b.T @ x + s.T)
    residual = a.T @ x + x @ a - (x @ b + s) @ k + q
    size = (
        jnp.linalg.norm(a.T @ x, ord="fro")
        + jnp.linalg.norm(q, ord="fro")
        + jnp.linalg.norm((x @ b + s) @ k, ord="fro")
    )
    tol = 1e-8 if a.dtype == jnp.float64 else 1e-3
    # Relative to the equation's terms, with an absolute floor: the sign function's
    # blocks are O(1), so X carries an absolute rounding error of a few eps whatever
    # its own scale (a tiny Q gives a tiny X, accurate only to that floor).
    eps = jnp.finfo(a.dtype).eps
    floor = (
        1e4 * eps * (1 + jnp.linalg.norm(a, ord="fro") + jnp.linalg.norm(g, ord="fro"))
    )
    ok = jnp.all(jnp.isfinite(x)) & (
        jnp.linalg.norm(residual, ord="fro") <= tol * size + floor
    )
    ok = ok & jnp.all(jnp.isfinite(k))
    x = jnp.where(ok, x, 0.0)
    k = jnp.where(ok, k, 0.0)
    return x, k, ok


def _care_inputs(fn, A, B, Q, R, S):
    a = _square(A, fn)
    n = a.shape[0]
    b = jnp.asarray(B)
    b = b.reshape(n, 1) if b.ndim == 1 else b
    if b.ndim != 2 or b.shape[0] != n:
        raise ValueError(f"{fn}: B must have shape ({n}, m), got {b.shape}")
    m = b.shape[1]
    q = _matrix(Q, "Q", (n, n), fn)
    r = _matrix(R, "R", (m, m), fn)
    s = None if S is None else _matrix(S, "N" if fn == "lqr" else "S", (n, m), fn)
    dtype = _floats(fn, a, b, q, r, s)
    s = jnp.zeros((n, m), dtype) if s is None else s
    return tuple(x.astype(dtype) for x in (a, b, q, r, s))


def _solve(fn, A, B, Q, R, S, iterations, throw, return_status):
    """`care` and `lqr`: ``(X, E, K, ok)`` with the failure raised or flagged."""
    if (
        isinstance(iterations, bool)
        or not isinstance(iterations, int)
        or iterations < 1
    ):
        raise ValueError(f"{fn}: iterations must be a positive int, got {iterations!r}")
    a, b, q, r, s = _care_inputs(fn, A, B, Q, R, S)
    # Weights that are no cost: refused now if concrete (as `dlqr`'s), else flagged.
    if is_concrete((q, r)):
        check_weight(q, f"{fn}: Q")
        check_weight(r, f"{fn}: R", definite=True)
        bad = jnp.zeros((), bool)
    else:
        bad = weight_is_bad(q) | weight_is_bad(r, definite=True)
    x, k, ok = _care(a, b, q, r, s, iterations)
    ok = ok & ~bad
    x, k = jnp.where(ok, x, 0.0), jnp.where(ok, k, 0.0)
    x, k = _finish(fn, x, k, ok, throw, return_status)
    e = jnp.where(ok, _eigvals(jnp.where(ok, a - b @ k, 0.0)), jnp.nan)
    return x, e, k, ok


def _finish(fn, x, k, ok, throw, return_status):
    throw = (not return_status) if throw is None else bool(throw)
    if throw:
        x = eqx.error_if(
            x,
            ~ok,
            f"{fn}: no stabilising solution of the CARE (an unstable mode that B "
            "cannot reach, Q not positive semi-definite, R not positive definite, or "
            "a Hamiltonian eigenvalue on the imaginary axis)",
        )
    return x, k


def care(
    A: Real[ArrayLike, "n n"],
    B: Real[ArrayLike, "n m"] | Real[ArrayLike, " n"],
    Q: Real[ArrayLike, "n n"],
    R: Real[ArrayLike, "m m"] | ScalarLike,
    S: Real[ArrayLike, "n m"] | None = None,
    *,
    iterations: int = 60,
    throw: bool | None = None,
    return_status: bool = False,
) -> (
    tuple[Float[Array, "n n"], Complex[Array, " n"], Float[Array, "m n"]]
    | tuple[
        Float[Array, "n n"], Complex[Array, " n"], Float[Array, "m n"], Bool[Array, ""]
    ]
):
    """The stabilising solution of the continuous-time algebraic Riccati equation
    ``A^T X + X A - (X B + S) R^-1 (B^T X + S^T) + Q = 0``, as python-control's
    `care`. It is solved by the matrix sign function of the Hamiltonian (Roberts
    1971; Byers 1987), a scaled Newton iteration of `iterations` steps made of matrix
    products and LU solves only (no LAPACK: it vmaps on CPU), differentiable by
    reverse and forward mode through the iterations. A solve whose residual is not
    small (no stabilising solution) is an error, or a flag with
    ``return_status=True``.

    **Returns:** `(X, L, G)`: the solution `X` `(n, n)`, the closed-loop
    eigenvalues `L` of ``A - B G`` (complex; no gradient) and the gain
    ``G = R^-1 (B^T X + S^T)`` `(m, n)`; with `return_status=True`,
    `(X, L, G, ok)` (zeros and NaN eigenvalues where `ok` is `False`).

    **Raises:** `ValueError` for shapes that do not fit, `iterations < 1`, or a
    concrete `Q` that is not finite, symmetric and positive semi-definite or `R`
    that is not positive definite (traced ones fail the solve); a failed solve
    raises (an `eqx.error_if`, so also under `jit`) unless
    `return_status=True` (or `throw=False`).
    """
    x, e, k, ok = _solve("care", A, B, Q, R, S, iterations, throw, return_status)
    return (x, e, k, ok) if return_status else (x, e, k)


def lqr(
    A: Real[ArrayLike, "n n"],
    B: Real[ArrayLike, "n m"] | Real[ArrayLike, " n"],
    Q: Real[ArrayLike, "n n"],
    R: Real[ArrayLike, "m m"] | ScalarLike,
    N: Real[ArrayLike, "n m"] | None = None,
    *,
    iterations: int = 60,
    throw: bool | None = None,
    return_status: bool = False,
) -> (
    tuple[Float[Array, "m n"], Float[Array, "n n"], Complex[Array, " n"]]
    | tuple[
        Float[Array, "m n"], Float[Array, "n n"], Complex[Array, " n"], Bool[Array, ""]
    ]
):
    """Continuous-time LQR, as python-control's `lqr`: the law ``u = -K x``
    minimising ``int x^T Q x + u^T R u + 2 x^T N u dt`` for ``dx/dt = A x + B u``.
    A scalar `R` is accepted for one input.

    **Returns:** `(K, S, E)`: the gain `K` `(m, n)`, the CARE's solution `S` and the
    eigenvalues `E` of ``A - B K``; with `return_status=True`, `(K, S, E, ok)`.

    **Raises:** as `care`.
    """
    x, e, k, ok = _solve("lqr", A, B, Q, R, N, iterations, throw, return_status)
    return (k, x, e, ok) if return_status else (k, x, e)
