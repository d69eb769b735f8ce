"""The discrete linear quadratic regulator (DLQR) of eq. (14)-(19).

For the linear part of the model, ``X_{k+1} = A1 X_k + B0 U_k`` (eq. (14)), the law
``U_k = -K1 X_k`` (eq. (15)) gives the closed loop ``X_{k+1} = (A1 - B0 K1) X_k``
(eq. (16)); the ``K1`` minimising the cost of eq. (17) is eq. (18),
``K1 = (R + B0^T P B0)^-1 B0^T P A1``, with ``P`` the stabilising solution of the
DARE of eq. (19) (as corrected in docs/ERRATA.md, note 1), which `jaxcmsd.solve_dare`
finds.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Complex, Float, Real

from ._custom_types import ScalarLike
from ._dare import (
    DEFAULT_MAX_STEPS,
    OK,
    dare_solution,
    gain_from_solution,
    prepare,
    should_throw,
    sym,
)


def _eigvals(ac):
    """Eigenvalues by a NumPy host callback: XLA has no LAPACK-free nonsymmetric
    eigensolver, and LAPACK custom calls can deadlock when vmapped on CPU."""
    dtype = jnp.result_type(ac.dtype, jnp.complex64)

    def host(m):
        return np.linalg.eigvals(np.asarray(m)).astype(dtype)

    shape = jax.ShapeDtypeStruct(ac.shape[:-1], dtype)
    return jax.pure_callback(
        host, shape, jax.lax.stop_gradient(ac), vmap_method="expand_dims"
    )


def _one_input(A, B, R, name):
    """A 1-D `B` `(n,)` is one input `(n, 1)` (as `jaxcmsd.lqr`, `ctrb` and `dlqe`
    take it; python-control refuses it), and a scalar `R` for one input becomes
    ``[[R]]``, as python-control accepts."""
    if np.ndim(B) == 1:
        n = np.shape(A)[0] if np.ndim(A) == 2 else None
        if np.shape(B)[0] != n:
            raise ValueError(
                f"{name}: B must have shape (n, m) or (n,) = ({n},) to match A "
                f"{np.shape(A)}, got {np.shape(B)}"
            )
        B = jnp.reshape(jnp.asarray(B), (-1, 1))
    if np.ndim(R) == 0 and np.ndim(B) == 2 and np.shape(B)[1] == 1:
        R = jnp.reshape(jnp.asarray(R), (1, 1))
    return B, R


@eqx.filter_jit
def _dlqr(a, b, q, r, s, max_steps, throw, eigenvalues, name):
    a, b, q, r, s = prepare(name, a, b, q, r, s)
    x, code = dare_solution(a, b, q, r, s, max_steps, throw, name)
    ok = code == OK
    # K from the (differentiable) DARE solution; a failed member gets K = 0,
    # computed from benign inputs so that no NaN reaches its (masked) gradient.
    eye = jnp.eye(r.shape[0], dtype=r.dtype)
    a_, b_, s_ = (jnp.where(ok, m, 0) for m in (a, b, s))
    k = jnp.where(ok, gain_from_solution(a_, b_, jnp.where(ok, sym(r), eye), s_, x), 0)
    if not eigenvalues:
        return k, x, None, ok
    ac = jnp.where(ok, a_ - b_ @ k, 0)
    e = jnp.where(ok, _eigvals(ac), jnp.nan)
    return k, x, e, ok


def dlqr(
    A: Real[ArrayLike, "n n"],
    B: Real[ArrayLike, "n m"] | Real[ArrayLike, " n"],
    Q: Real[ArrayLike, "n n"],
    R: Real[ArrayLike, "m m"] | ScalarLike,
    S: Real[ArrayLike, "n m"] | None = None,
    *,
    throw: bool | None = None,
    return_status: bool = False,
    max_steps: int = DEFAULT_MAX_STEPS,
) -> (
    tuple[Float[Array, "m n"], Float[Array, "n n"], Complex[Array, " n"]]
    | tuple[
        Float[Array, "m n"], Float[Array, "n n"], Complex[Array, " n"], Bool[Array, ""]
    ]
):
    """Discrete-time LQR gain, as MATLAB's and python-control's `dlqr`.

    Minimises ``sum_k x_k^T Q x_k + u_k^T R u_k + 2 x_k^T S u_k`` (eq. (17), up to
    its factor 1/2) subject to ``x_{k+1} = A x_k + B u_k`` (eq. (14)) by the law
    ``u_k = -K x_k`` (eq. (15)), with

        K = (R + B^T X B)^-1 (B^T X A + S^T)          (eq. (18))

    and ``X`` the stabilising solution of the DARE (eq. (19), docs/ERRATA.md note 1), so
    that the closed loop ``A - B K`` (eq. (16)) is stable. For the paper's K1:
    ``dlqr(A1, B0, Q, R)``.

    `K` and `X` are jit-, vmap- and grad-able (the gradient of `X` is implicit,
    see `jaxcmsd.solve_dare`; `K` is differentiated through eq. (18)). `E`, the
    closed-loop eigenvalues, comes from a NumPy host callback
    (`jax.pure_callback`): it works eagerly and under `jit` and `vmap`, but is not
    differentiable (its gradient is zero) and costs a device-to-host transfer on
    accelerators; use `jaxcmsd.lqr_gain` where only `K` is wanted.

    **Arguments:**

    - `A`: `(n, n)`; `B`: `(n, m)` (or `(n,)` for one input); `Q`: symmetric
      positive semi-definite `(n, n)`; `R`: symmetric positive definite `(m, m)`
      (a scalar for one input, as python-control accepts); `S`: `(n, m)` or `None`
      (zero).
    - `throw`, `return_status`, `max_steps`: as for `jaxcmsd.solve_dare`: `throw`
      defaults to `None`, meaning `not return_status`, so `return_status=True`
      alone never raises on a failed solve; an explicit `throw=True` with it still
      raises.

    **Returns:** `(K, X, E)`: the gain `K` `(m, n)`, the Riccati solution `X`
    `(n, n)` and the eigenvalues `E` `(n,)` of ``A - B K`` (complex, in NumPy's
    order), or `(K, X, E, ok)` with `return_status=True`. Where `ok` is `False`,
    `K` and `X` are zeros (finite placeholders) and `E` is NaN. With `throw=False`
    and `return_status=False` a failure is silent.

    **Raises:** as `jaxcmsd.solve_dare`, with messages starting "dlqr:": a
    `ValueError` at trace time for bad shapes, dtypes or `max_steps`; on a failed
    solve an `eqx.EquinoxRuntimeError` (`JaxRuntimeError` under `jax.jit`) only
    where `throw` is in effect (the default call, or an explicit `throw=True`),
    never for `return_status=True` alone.

    **Example:**

    ```python
    import jax.numpy as jnp
    import jaxcmsd as jc

    A = jnp.array([[1.0, 0.1], [0.0, 1.0]])  # a double integrator, dt = 0.1
    B = jnp.array([[0.005], [0.1]])
    K, X, E = jc.dlqr(A, B, jnp.eye(2), jnp.eye(1))  # u = -K x; E: eig(A - B K)
    K, X, E, ok = jc.dlqr(A, B, jnp.eye(2), jnp.eye(1), return_status=True)
    print(K, abs(E), ok)
    ```
    """
    if int(max_steps) < 1:
        raise ValueError(f"dlqr: max_steps must be >= 1, got {max_steps}")
    throw = should_throw(throw, return_status)
    B, R = _one_input(A, B, R, "dlqr")
    k, x, e, ok = _dlqr(A, B, Q, R, S, int(max_steps), throw, True, "dlqr")
    return (k, x, e, ok) if return_status else (k, x, e)


def lqr_gain(
    A: Real[ArrayLike, "n n"],
    B: Real[ArrayLike, "n m"] | Real[ArrayLike, " n"],
    Q: Real[ArrayLike, "n n"],
    R: Real[ArrayLike, "m m"] | ScalarLike,
    S: Real[ArrayLike, "n m"] | None = None,
    *,
    throw: bool | None = None,
    return_status: bool = False,
    max_steps: int = DEFAULT_MAX_STEPS,
) -> Float[Array, "m n"] | tuple[Float[Array, "m n"], Bool[Array, ""]]:
    """The DLQR gain ``K`` of eq. (18) alone: `dlqr` without the eigenvalues, so
    without a host callback (the form for jitted, vmapped and differentiated code).

    **Arguments:** as `jaxcmsd.dlqr` (`throw` defaults to `None`, meaning
    `not return_status`).

    **Returns:** `K`, shape `(m, n)`, or `(K, ok)` with `return_status=True`
    (`K` is zeros, a finite placeholder, where `ok` is `False`). With
    `throw=False` and `return_status=False` a failure is silent.

    **Raises:** as `jaxcmsd.solve_dare`, with messages starting "lqr_gain:": on a
    failed solve only where `throw` is in effect (the default call, or an explicit
    `throw=True`), never for `return_status=True` alone.
    """
    if int(max_steps) < 1:
        raise ValueError(f"lqr_gain: max_steps must be >= 1, got {max_steps}")
    throw = should_throw(throw, return_status)
    B, R = _one_input(A, B, R, "lqr_gain")
    k, _, _, ok = _dlqr(A, B, Q, R, S, int(max_steps), throw, False, "lqr_gain")
    return (k, ok) if return_status else k
