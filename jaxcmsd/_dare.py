"""The discrete algebraic Riccati equation (DARE) behind the DLQR of eq. (18)-(19).

    X = A^T X A - (A^T X B + S)(R + B^T X B)^-1 (B^T X A + S^T) + Q

(docs/ERRATA.md note 1 gives the paper's eq. (19) with ``S = 0``: ``P = A1^T P A1 -
A1^T P B0 (R + B0^T P B0)^-1 B0^T P A1 + Q``.)

**Forward.** The cross term is removed by the standard change of variables
``A_s = A - B R^-1 S^T``, ``Q_s = Q - S R^-1 S^T``, which leaves the DARE
``X = A_s^T X (I + G X)^-1 A_s + Q_s`` with ``G = B R^-1 B^T``. That is solved by the
structure-preserving doubling algorithm (SDA; E. K.-W. Chu, H.-Y. Fan, W.-W. Lin &
C.-S. Wang, Int. J. Control 77, 2004; convergence: W.-W. Lin & S.-F. Xu, SIAM J.
Matrix Anal. Appl. 28, 2006):

    W_k     = I + G_k H_k
    A_{k+1} = A_k W_k^-1 A_k
    G_{k+1} = G_k + A_k W_k^-1 G_k A_k^T
    H_{k+1} = H_k + A_k^T H_k W_k^-1 A_k,

starting from ``(A_s, G, Q_s)``. ``H_k`` converges quadratically to the stabilising
solution when (A, B) is stabilisable and (A, Q) detectable (the error falls like
``rho(A - B K)^(2^k)``), so a few dozen steps reach working precision even for a
closed-loop eigenvalue at ``1 - 1e-8`` (DAREX 14: 31 steps; the paper's K1: 12).
No Newton (Kleinman) refinement follows: measured on the DAREX collection, a
correction ``X <- X + D``, ``D = A_c^T D A_c + F(X)`` (``F`` the DARE residual),
made the doubling's result worse, not better (float64: relative error 6e-15 ->
7e-12 on DAREX 8, whose closed-loop radius is 0.99998; float32: it diverged there
and cost other cases up to a digit), because its Stein solve amplifies the rounding
of the residual by the Stein equation's conditioning. Every solve is a plain-JAX LU
or Cholesky (`jaxcmsd._linalg`), never LAPACK, which can deadlock when vmapped on
CPU.

**Checks.** The result is accepted when the inputs are finite, `Q` is symmetric
positive semi-definite (a negative `Q` can have a stabilising solution, e.g. for a
stable `A`, but it is no cost: it was returned as a success), `R` is symmetric
positive definite, the doubling converged within `max_steps` and the
closed loop is stable, ``rho(A - B K) < 1`` (Gelfand's formula by repeated squaring:
no eigensolver). That last test is what "stabilising" means, so a solution of the
DARE that is not the stabilising one is never returned as a success.

**Gradients** are implicit (`jax.custom_vjp`: reverse mode only, so `jax.jacfwd` and
forward-over-reverse Hessians are not available), not through the loop: at the solution,
by the envelope theorem (the gradient of the Riccati map in ``K`` vanishes at the
optimal ``K``), the differential satisfies the Stein equation

    dX = A_c^T dX A_c + dQ + K^T dR K - dS K - K^T dS^T
         + A_c^T X (dA - dB K) + (dA - dB K)^T X A_c,

so a cotangent ``Xbar`` pulls back through the adjoint Stein equation
``Y = A_c Y A_c^T + sym(Xbar)`` to ``Abar = 2 X A_c Y``, ``Bbar = -2 X A_c Y K^T``,
``Qbar = Y``, ``Rbar = K Y K^T``, ``Sbar = -2 Y K^T``. Both Stein equations are
solved by Smith's doubling ``Y <- Y + F Y F^T``, ``F <- F^2`` (n x n products only,
so this scales to n = 100 where the n^2 x n^2 Kronecker system would not).
"""

import functools as ft

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, ArrayLike, Bool, Float, Real

from ._linalg import (
    cho_solve,
    cholesky,
    matmul as mm,
    solve,
    solve_lower,
    spectral_radius,
)
from ._weights import weight_is_bad

# Failure codes; index 0 is success. The order is the order of precedence.
_MESSAGES = (
    "",
    "solve_dare: A is not finite",
    "solve_dare: B is not finite",
    "solve_dare: Q is not finite",
    "solve_dare: R is not finite",
    "solve_dare: S is not finite",
    "solve_dare: Q must be symmetric",
    "solve_dare: R must be symmetric positive definite",
    "solve_dare: Q must be symmetric positive semi-definite",
    "solve_dare: no stabilising solution found (is (A, B) stabilizable and (A, Q) "
    "detectable? the doubling needs both)",
    "solve_dare: the doubling iteration did not converge in max_steps steps (a "
    "closed-loop eigenvalue on or too near the unit circle, or (A, B) not "
    "stabilizable?); raise max_steps, or pass return_status=True (without "
    "throw=True) to get ok=False instead of an error",
)
(
    OK,
    _A_NONFINITE,
    _B_NONFINITE,
    _Q_NONFINITE,
    _R_NONFINITE,
    _S_NONFINITE,
    _Q_ASYMMETRIC,
    _R_NOT_SPD,
    _Q_NOT_PSD,
    _NOT_STABILISING,
    _NOT_CONVERGED,
) = range(len(_MESSAGES))

DEFAULT_MAX_STEPS = 64


def sym(x):
    return 0.5 * (x + jnp.swapaxes(x, -1, -2))


def _size(x):
    # The max-abs norm: unlike the Frobenius norm it cannot overflow while x is
    # finite, so a diverging iteration is seen as non-finite only when it is.
    return jnp.max(jnp.abs(x))


def _sda(a, g, h, max_steps):
    """The doubling iteration from ``(A_s, G, Q_s)``; returns ``(H, converged,
    diverged)``, the last when the iterates overflowed (no stabilising solution).

    Stops when the relative change of ``H`` is below ``8 eps``, or when it has
    reached a rounding floor (below ``eps^(2/3)`` and no longer halving, where a
    quadratically convergent iteration has nothing left to gain).
    """
    n = a.shape[-1]
    eps = jnp.finfo(a.dtype).eps
    tight, floor = 8 * eps, eps ** (2 / 3)
    eye = jnp.eye(n, dtype=a.dtype)
    inf = jnp.asarray(jnp.inf, a.dtype)

    def cond(carry):
        k, _, _, _, delta, prev = carry
        done = (delta <= tight) | ((delta <= floor) & (delta > 0.5 * prev))
        return (k < max_steps) & ~done & ~jnp.isnan(delta)

    def body(carry):
        k, a, g, h, delta, _ = carry
        v = solve(eye + mm(g, h), jnp.concatenate([a, g], axis=-1))
        v1, v2 = v[:, :n], v[:, n:]
        h_new = sym(h + mm(mm(a.T, h), v1))
        g_new = sym(g + mm(mm(a, v2), a.T))
        a_new = mm(a, v1)
        scale = _size(h_new)
        change = _size(h_new - h)
        new_delta = jnp.where(scale > 0, change / jnp.where(scale > 0, scale, 1), 0)
        # A non-finite iterate ends the loop (and is reported by the caller).
        new_delta = jnp.where(jnp.isfinite(h_new).all(), new_delta, jnp.nan)
        return k + 1, a_new, g_new, h_new, new_delta, delta

    init = (jnp.zeros((), jnp.int32), a, g, h, inf, inf)
    _, _, _, h, delta, prev = lax.while_loop(cond, body, init)
    converged = (delta <= tight) | ((delta <= floor) & (delta > 0.5 * prev))
    diverged = jnp.isnan(delta) | ~jnp.all(jnp.isfinite(h))
    return h, converged & ~diverged, diverged


def _stein(f, c, max_steps):
    """``Y = sum_k F^k C (F^T)^k``, the solution of ``Y = F Y F^T + C`` when
    ``rho(F) < 1``, by Smith's doubling; stops when the increment is below eps
    relative to ``Y``."""
    eps = jnp.finfo(c.dtype).eps

    def cond(carry):
        k, _, _, rel = carry
        return (k < max_steps) & (rel > eps)

    def body(carry):
        k, f, y, _ = carry
        inc = mm(mm(f, y), f.T)
        y = y + inc
        scale = _size(y)
        rel = jnp.where(scale > 0, _size(inc) / jnp.where(scale > 0, scale, 1), 0)
        rel = jnp.where(jnp.isfinite(rel), rel, 0)  # stop; the caller masks it
        return k + 1, mm(f, f), sym(y), rel

    init = (jnp.zeros((), jnp.int32), f, c, jnp.asarray(jnp.inf, c.dtype))
    return lax.while_loop(cond, body, init)[2]


def gain_from_solution(a, b, r, s, x):
    """``K = (R + B^T X B)^-1 (B^T X A + S^T)``, eq. (18) with the cross term."""
    bx = mm(b.T, x)
    return solve(r + mm(bx, b), mm(bx, a) + s.T)


def _forward(a, b, q, r, s, max_steps):
    """The solve and its checks; returns ``X`` (zeros where it failed), the
    failure code, and what the gradient needs (``K`` and ``A_c``, zeros where it
    failed)."""
    dtype = a.dtype
    sqrt_eps = jnp.sqrt(jnp.finfo(dtype).eps)

    def asymmetric(m):
        return jnp.max(jnp.abs(m - m.T)) > sqrt_eps * jnp.max(jnp.abs(m))

    low = cholesky(sym(r))
    r_spd = jnp.all(jnp.isfinite(low)) & ~asymmetric(r)
    input_code = jnp.select(
        [
            ~jnp.all(jnp.isfinite(a)),
            ~jnp.all(jnp.isfinite(b)),
            ~jnp.all(jnp.isfinite(q)),
            ~jnp.all(jnp.isfinite(r)),
            ~jnp.all(jnp.isfinite(s)),
            asymmetric(q),
            ~r_spd,
            weight_is_bad(q),  # here: not positive semi-definite
        ],
        [
            _A_NONFINITE,
            _B_NONFINITE,
            _Q_NONFINITE,
            _R_NONFINITE,
            _S_NONFINITE,
            _Q_ASYMMETRIC,
            _R_NOT_SPD,
            _Q_NOT_PSD,
        ],
        OK,
    )
    inputs_ok = input_code == OK
    # A bad member is replaced by the trivial problem (solution 0), which the
    # doubling finishes in one step, so that under vmap it holds nobody up.
    a, b, q, r, s = (jnp.where(inputs_ok, m, 0) for m in (a, b, q, r, s))
    r = jnp.where(inputs_ok, r, jnp.eye(r.shape[0], dtype=dtype))
    low = jnp.where(inputs_ok, low, jnp.eye(r.shape[0], dtype=dtype))
    q, r = sym(q), sym(r)

    rinv_st = cho_solve(low, s.T)  # R^-1 S^T
    a_s = a - b @ rinv_st
    q_s = sym(q - s @ rinv_st)
    half = solve_lower(low, b.T)  # L^-1 B^T, so G = B R^-1 B^T = half^T half
    x, converged, diverged = _sda(a_s, half.T @ half, q_s, max_steps)

    k = gain_from_solution(a, b, r, s, x)
    ac = a - b @ k
    # A margin of a few rounding units: a mode on the unit circle that Q does not see
    # is left there by the doubling, and Gelfand's estimate of it is 1 +- 1 ulp.
    eps = jnp.finfo(dtype).eps
    stable = spectral_radius(ac) < 1 - 64 * eps
    finite = jnp.all(jnp.isfinite(x)) & jnp.all(jnp.isfinite(k))
    code = jnp.select(
        [~inputs_ok, diverged | ~finite, ~converged, ~stable],
        [input_code, _NOT_STABILISING, _NOT_CONVERGED, _NOT_STABILISING],
        OK,
    )
    ok = code == OK
    x, k, ac = (jnp.where(ok, m, 0) for m in (x, k, ac))
    return x, code.astype(jnp.int32), (x, k, ac, ok)


def _checked_forward(a, b, q, r, s, max_steps, throw, name):
    x, code, residuals = _forward(a, b, q, r, s, max_steps)
    if throw:
        # Raised here, in the primal computation, where `code` is an ordinary
        # array: outside, under `jax.grad`, it would be a linearisation tracer.
        x = _raise_if_failed(x, code, name)
    return x, code, residuals


@ft.partial(jax.custom_vjp, nondiff_argnums=(5, 6, 7))
def dare_solution(a, b, q, r, s, max_steps, throw, name):
    x, code, _ = _checked_forward(a, b, q, r, s, max_steps, throw, name)
    return x, code


def _dare_fwd(a, b, q, r, s, max_steps, throw, name):
    x, code, residuals = _checked_forward(a, b, q, r, s, max_steps, throw, name)
    return (x, code), residuals


def _dare_bwd(max_steps, throw, name, residuals, cotangents):
    x, k, ac, ok = residuals
    x_bar = jnp.where(ok, sym(cotangents[0]), 0)
    # Failed members have A_c = 0 (the Stein solve is then one step) and get zero
    # gradients.
    y = _stein(ac, x_bar, max_steps)
    xacy = x @ ac @ y
    return 2 * xacy, -2 * xacy @ k.T, y, k @ y @ k.T, -2 * y @ k.T


dare_solution.defvjp(_dare_fwd, _dare_bwd)


def _check_shapes(name, a, b, q, r, s):
    if a.ndim != 2 or a.shape[0] != a.shape[1]:
        raise ValueError(f"{name}: A must be square (n, n), got shape {a.shape}")
    n = a.shape[0]
    if n == 0:
        raise ValueError(f"{name}: A must be (n, n) with n >= 1, got shape {a.shape}")
    if b.ndim != 2 or b.shape[0] != n:
        raise ValueError(
            f"{name}: B must have shape (n, m) = ({n}, m) to match A {a.shape}, "
            f"got {b.shape}"
        )
    m = b.shape[1]
    if m == 0:
        raise ValueError(
            f"{name}: B must have at least one column (m >= 1), got shape {b.shape}"
        )
    if q.shape != (n, n):
        raise ValueError(
            f"{name}: Q must have shape ({n}, {n}) to match A, got {q.shape}"
        )
    if r.shape != (m, m):
        raise ValueError(
            f"{name}: R must have shape ({m}, {m}) to match B {b.shape}, got {r.shape}"
        )
    if s is not None and s.shape != (n, m):
        raise ValueError(
            f"{name}: S must have shape ({n}, {m}) to match B, got {s.shape}"
        )


def prepare(name, a, b, q, r, s):
    """Arrays in one floating dtype (the callers'), shapes checked at trace time."""
    arrays = [jnp.asarray(m) for m in (a, b, q, r)]
    if s is not None:
        arrays.append(jnp.asarray(s))
    dtype = jnp.result_type(float, *arrays)
    if not jnp.issubdtype(dtype, jnp.floating):
        raise ValueError(f"{name}: real floating inputs are required, got {dtype}")
    arrays = [m.astype(dtype) for m in arrays]
    if s is None:
        arrays.append(None)
    _check_shapes(name, *arrays)
    a, b, q, r, s = arrays
    if s is None:
        s = jnp.zeros(b.shape, dtype)
    return a, b, q, r, s


def should_throw(throw, return_status):
    """The plain `bool` that the compiled program is specialised on: `throw` if it
    was given, else `not return_status` (the default `None`), so that
    `return_status=True` alone never raises."""
    if throw is None:
        return not bool(return_status)
    return bool(throw)


# `jaxcmsd.dlqe` solves the dual DARE, of ``(A^T, C^T, G QN G^T, RN)``: its failures
# are told in its own arguments' names.
_DUAL_NAMES = (
    ("B is", "C is"),
    ("Q is not finite", "G QN G^T is not finite"),
    ("Q must be", "G QN G^T must be"),
    ("R is", "RN is"),
    ("R must be", "RN must be"),
    ("(A, B) stabilizable and (A, Q) detectable",
     "(A, C) detectable and (A, G QN G^T) stabilizable"),
    ("a closed-loop eigenvalue", "an eigenvalue of A - L C"),
    ("(A, B) not stabilizable", "(A, C) not detectable"),
)  # fmt: skip


def _raise_if_failed(x, code, name):
    messages = [m.replace("solve_dare", name) for m in _MESSAGES]
    if name == "dlqe":  # the dual
        for old, new in _DUAL_NAMES:
            messages = [m.replace(old, new) for m in messages]
    return eqx.branched_error_if(x, code != OK, code, messages)


@eqx.filter_jit
def _solve_dare(a, b, q, r, s, max_steps, throw, name):
    a, b, q, r, s = prepare(name, a, b, q, r, s)
    return dare_solution(a, b, q, r, s, max_steps, throw, name)


def solve_dare(
    A: Real[ArrayLike, "n n"],
    B: Real[ArrayLike, "n m"],
    Q: Real[ArrayLike, "n n"],
    R: Real[ArrayLike, "m m"],
    S: Real[ArrayLike, "n m"] | None = None,
    *,
    throw: bool | None = None,
    return_status: bool = False,
    max_steps: int = DEFAULT_MAX_STEPS,
) -> Float[Array, "n n"] | tuple[Float[Array, "n n"], Bool[Array, ""]]:
    """Solve the discrete algebraic Riccati equation for its stabilising solution.

    Finds the symmetric ``X`` with

        X = A^T X A - (A^T X B + S)(R + B^T X B)^-1 (B^T X A + S^T) + Q

    for which ``A - B K``, ``K = (R + B^T X B)^-1 (B^T X A + S^T)``, is stable: the
    ``P`` of eq. (18)-(19) (with ``A = A1``, ``B = B0``, ``S = 0``; eq. (19) as
    corrected in docs/ERRATA.md note 1), as `scipy.linalg.solve_discrete_are(A, B, Q, R,
    s=S)`. Forward by structure-preserving doubling; gradients by implicit
    differentiation (a Stein equation in ``A - B K``), so `jax.grad` never unrolls
    the iteration. jit-, vmap- and grad-able; float32 and float64 (the inputs' dtype
    is kept). No LAPACK call is made (see
    [precision, compilation and speed](../guides/precision-and-speed.md)), so it is
    safe to `vmap` on CPU.

    **Arguments:**

    - `A`: state matrix, shape `(n, n)`.
    - `B`: input matrix, shape `(n, m)`.
    - `Q`: state weight, symmetric positive semi-definite `(n, n)`; (A, Q) must be
      detectable (the doubling never leaves the null space of an undetectable
      unstable mode, so such a problem is reported as having no stabilising
      solution even where one exists, e.g. A = 2, B = 1, Q = 0).
    - `R`: input weight, symmetric positive definite `(m, m)`.
    - `S`: cross weight ``x^T S u`` (twice it, in the cost), shape `(n, m)`; `None`
      (default) for zero.
    - `throw`: whether to raise (`eqx.error_if`) when there is no accepted
      solution, naming the problem. `None` (default) means `not return_status`:
      raise when only `X` is returned, report through `ok` when the status is
      returned. An explicit `throw=True` with `return_status=True` raises all the
      same (both were asked for); `throw=False` with `return_status=False` makes a
      failure silent (see **Returns**).
    - `return_status`: if `True`, return `(X, ok)`, and (unless `throw=True`)
      never raise on a failed solve, so that a vmapped batch is not aborted by one
      bad member.
    - `max_steps`: most doubling steps (static); the default 64 is generous: the
      iteration needs about ``log2(1 / (1 - rho(A - B K)))`` steps plus a few.

    **Returns:** `X`, shape `(n, n)`, symmetric. With `return_status=True`,
    `(X, ok)` with `ok` a boolean scalar: `False` when an input is not finite, `R`
    is not symmetric positive definite, `Q` is not symmetric positive
    semi-definite, the doubling did not converge within `max_steps`, or no
    stabilising solution was found (not
    stabilisable / not detectable, or a closed-loop eigenvalue within 64 rounding
    units of the unit circle). Where `ok` is `False`, `X` is the zero matrix:
    a finite placeholder, never NaN, so that a vmapped sweep carries on (its
    gradient is zero). With `throw=False` and `return_status=False` a failure is
    therefore silent: the zero matrix is returned with nothing to flag it.

    **Raises:** `ValueError` at trace time for shapes that do not fit or are empty
    (``n = 0`` or ``m = 0``), naming the argument and the shapes, non-real dtypes
    or `max_steps < 1` (whatever `throw` and `return_status` are). When a solve
    fails and `throw` is in effect (the default call, `return_status=False`, or an
    explicit `throw=True`), an `eqx.EquinoxRuntimeError` (a `JaxRuntimeError`
    under `jax.jit`) with one of the messages "solve_dare: A is not finite"
    (likewise B, Q, R, S), "solve_dare: Q must be symmetric", "solve_dare: R must
    be symmetric positive definite", "solve_dare: Q must be symmetric positive
    semi-definite", "solve_dare: no stabilising solution found
    (is (A, B) stabilizable and (A, Q) detectable? ...)", "solve_dare: the
    doubling iteration did not converge in max_steps steps ...".

    Symmetry is tested to ``sqrt(eps)`` relative, and only the symmetric parts of
    `Q` and `R` are used.

    **Example:**

    ```python
    import jax.numpy as jnp
    import jaxcmsd as jc

    A = jnp.array([[1.0, 0.1], [0.0, 1.0]])  # a double integrator, dt = 0.1
    B = jnp.array([[0.005], [0.1]])
    X = jc.solve_dare(A, B, jnp.eye(2), jnp.eye(1))  # raises if there is no solution
    X, ok = jc.solve_dare(A, B, jnp.eye(2), jnp.eye(1), return_status=True)  # flags it
    print(X, ok)
    ```
    """
    if int(max_steps) < 1:
        raise ValueError(f"solve_dare: max_steps must be >= 1, got {max_steps}")
    throw = should_throw(throw, return_status)
    x, code = _solve_dare(A, B, Q, R, S, int(max_steps), throw, "solve_dare")
    if return_status:
        return x, code == OK
    return x
