"""Higher-order Kronecker feedback gains K_j (eq. (12), (13), (20); docs/ERRATA.md,
note 2).

**Derivation.** Take the model of eq. (1)-(3),
``X+ = sum_{i>=1} A_i X^[i] + sum_{i>=0} B_i (I_m (x) X^[i]) U``, and the polynomial
feedback of eq. (12), ``U = -sum_{j>=1} K_j X^[j]`` with ``K_j`` of shape
`(m, n^j)`. The identity ``(I_m (x) X^[i]) K_j X^[j] = (K_j (x) I_{n^i}) X^[i+j]``
(`kron_gain_lift`) turns every product of an input term and a gain into a single
Kronecker power, so the closed loop (eq. (13)) is itself polynomial,
``X+ = sum_{p>=1} C_p X^[p]``, with

    C_1 = A_1 - B_0 K_1,
    C_p = A_p - B_0 K_p - sum_{i=1}^{p-1} B_i (K_{p-i} (x) I_{n^i}),   p >= 2,

where ``A_p = 0`` beyond the model's degree, ``B_i = 0`` beyond its input degree and
``K_p = 0`` beyond the controller's. ``K_1`` is the DLQR gain (eq. (18)). Each
``K_p``, ``p >= 2``, enters ``C_p`` only through ``B_0 K_p``, so the best it can do is
remove the part of ``C_p`` in the range of ``B_0``: the least-squares choice

    K_p = B_0^+ (A_p - sum_{i=1}^{p-1} B_i (K_{p-i} (x) I_{n^i})),

which makes ``B_0^T C_p = 0``. This is eq. (20) with two corrections: the printed
index ``K_{1-i}`` must read ``K_{p-i}``, and the printed signs (a leading minus, a
``+`` inside the bracket) are those of the law ``U = +sum K_j X^[j]``; with eq. (12)'s
``U = -sum K_j X^[j]``, which eq. (15)-(18) use for ``K_1``, they are as above.
What remains of ``C_p`` lies outside the range of ``B_0``: no static polynomial
feedback of this form can cancel it. (For the CMSD both masses are actuated, so the
cubic spring forces lie almost entirely in the range of ``B_0`` and ``K_3`` removes
most of them; `jaxcmsd reproduce` measures what that does to the region of
attraction.)
"""

from collections.abc import Sequence

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, Real

from ._custom_types import all_finite, check_fits
from ._kron import kron_gain_lift
from ._linalg import cho_solve, cholesky, solve_upper_t
from ._model import PolynomialModel


def _check_k1(model: PolynomialModel, k1):
    k1 = jnp.asarray(k1)
    if k1.shape != (model.m, model.n):
        raise ValueError(
            f"K1 must have shape (m, n) = ({model.m}, {model.n}), got {k1.shape}"
        )
    return k1


def _input_pinv(b0):
    """``B_0^+``, the pseudo-inverse of `b0` `(n, m)` (as `numpy.linalg.pinv`), from a
    thin QR.

    The QR is classical Gram-Schmidt with one reorthogonalisation (CGS2), in plain
    JAX (no LAPACK, safe under vmap): unlike the normal equations
    ``(B_0^T B_0)^-1 B_0^T`` it does not square the condition number of ``B_0``.
    For full column rank ``B_0^+ = R^-1 Q^T``. A column whose part orthogonal to the
    columns before it is below ``max(n, m) eps sqrt(n) max |B_0|`` (about the rank
    cutoff of `numpy.linalg.matrix_rank`; e.g. an input that does not act, a zero
    column) is dropped: its column of ``Q`` and row of ``R`` are zero, and then
    ``B_0^+ = R^T (R R^T + D)^-1 Q^T`` with ``D`` the identity on the dropped
    rows, the minimum-norm least-squares solution, finite. A nearly rank-deficient
    `b0` above the cutoff gives finite but huge gains, as the least-squares problem
    of eq. (20) then does.
    """
    n, m = b0.shape
    eps = jnp.finfo(b0.dtype).eps
    cutoff = max(n, m) * eps * jnp.max(jnp.abs(b0)) * jnp.sqrt(n)
    qs, r, dropped = [], jnp.zeros((m, m), b0.dtype), []
    for j in range(m):
        v = b0[:, j]
        for _ in range(2):  # "twice is enough" (Giraud et al. 2005)
            for i, qi in enumerate(qs):
                c = qi @ v
                r = r.at[i, j].add(c)
                v = v - c * qi
        squared = v @ v
        drop = ~(squared > cutoff**2)
        norm = jnp.sqrt(jnp.where(drop, 1, squared))  # no sqrt'(0) in the gradient
        r = r.at[j, j].set(jnp.where(drop, 0, norm))
        qs.append(jnp.where(drop, 0, v / norm))
        dropped.append(drop)
    q = jnp.stack(qs, axis=1)
    dropped = jnp.stack(dropped)
    eye = jnp.eye(m, dtype=b0.dtype)
    full_rank = ~jnp.any(dropped)
    # R is upper triangular: R^-1 Q^T = (R^T)^-T Q^T, a back substitution with R^T.
    # Each branch is given benign inputs where it is not taken (finite gradients).
    full = solve_upper_t(jnp.where(full_rank, r, eye).T, q.T)
    gram = r @ r.T + jnp.where(full_rank, eye, jnp.diag(dropped.astype(b0.dtype)))
    deficient = r.T @ cho_solve(cholesky(gram), q.T)
    return jnp.where(full_rank, full, deficient)


def kronecker_gains(
    model: PolynomialModel,
    K1: Real[ArrayLike, "m n"],
    degree: int,
    *,
    throw: bool = True,
) -> tuple[Float[Array, "m _"], ...]:
    """The gains ``(K_1, ..., K_r)`` of eq. (12), ``K_p`` for ``p >= 2`` by the
    corrected eq. (20): with the closed loop ``X+ = sum_p C_p X^[p]``, each ``K_p``
    is the least-squares choice ``K_p = B_0^+ (A_p - sum_{i=1}^{p-1} B_i (K_{p-i}
    (x) I_{n^i}))``, which removes the part of ``C_p`` in the range of ``B_0``
    (docs/ERRATA.md, note 2, for the corrections to the printed eq. (20); the
    derivation: [control design](../guides/control-design.md)).

    **Arguments:**

    - `model`: the identified [`jaxcmsd.PolynomialModel`][] (any degrees).
    - `K1`: the linear gain, shape `(m, n)`, e.g. from [`jaxcmsd.dlqr`][] on
      ``(A_1, B_0)`` (eq. (14)-(18)).
    - `degree`: ``r >= 1``, the highest power of the feedback.
    - `throw`: if `True` (default), a non-finite `K1` or non-finite gains are an
      error; if `False` the gains are returned as they are, for a caller that flags
      them (as `jaxcmsd.LQRDesign` does, by its `ok`).

    **Returns:** a tuple of `degree` arrays, ``K_p`` of shape `(m, n^p)`, in the dtype
    of the model. jit-, vmap- and grad-able (differentiable in `model` and `K1`).
    ``B_0^+`` is the pseudo-inverse (as `numpy.linalg.pinv`), so a rank-deficient
    ``B_0`` (an input that does not act) still gives finite, least-squares gains;
    when it is nearly rank deficient the gains are as large as ``B_0^+`` is.

    **Raises:** `ValueError` for a `degree` < 1, a `K1` of the wrong shape, or
    (with `throw`) a concrete `K1` that is not finite; with `throw`, under `jit`,
    an `eqx.error_if` on the returned gains if `K1` or the gains are not finite
    (a model whose coefficients are not finite, or too large for the precision).

    **Example:**

    ```python
    import jax
    import jax.numpy as jnp
    import jaxcmsd as jc
    from jaxcmsd.systems import Duffing

    u = jc.multisine(jax.random.key(0), 1000, 0.05, n_channels=1, amplitude=2.0)
    data = jc.run_experiment(Duffing(), jnp.zeros(2), u, 0.05)
    model, _ = jc.identify(data, jc.Structure.unique(2, 1, 3, 0))
    K1, _, _ = jc.dlqr(model.A[0], model.B[0], jnp.eye(2), 0.01 * jnp.eye(1))
    K1, K2, K3 = jc.kronecker_gains(model, K1, 3)  # shapes (1, 2), (1, 4), (1, 8)
    controller = jc.PolynomialController((K1, K2, K3))  # u = -sum_j K_j x^[j]
    print(K1.shape, K2.shape, K3.shape)
    ```
    """
    if not isinstance(degree, int) or degree < 1:
        raise ValueError(f"degree must be an integer >= 1, got {degree!r}")
    k1 = _check_k1(model, K1)
    check_fits(
        f"kronecker_gains: degree={degree}", (model.m, model.n**degree), k1.dtype
    )
    if throw:
        k1 = all_finite(k1, "kronecker_gains: K1")
    return _kronecker_gains(model, k1, degree, bool(throw))


@eqx.filter_jit  # eager calls compile once per model structure and degree
def _kronecker_gains(model: PolynomialModel, k1, degree: int, throw: bool) -> tuple:
    b0 = model.B[0]
    pinv = _input_pinv(b0)
    gains = [k1.astype(b0.dtype)]
    for p in range(2, degree + 1):
        gains.append(pinv @ _uncancelled(model, gains, p))
    gains = tuple(gains)
    if throw:
        gains = eqx.error_if(
            gains,
            ~all_gains_finite(gains),
            "kronecker_gains: the gains are not finite (are the model's "
            "coefficients finite, and not too large for this precision?)",
        )
    return gains


def all_gains_finite(gains):
    """Whether every entry of every gain ``K_j`` is finite (a scalar bool)."""
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(k)) for k in gains]))


def _uncancelled(model: PolynomialModel, gains, p: int):
    """``A_p - sum_{i=1}^{p-1} B_i (K_{p-i} (x) I_{n^i})``: the degree-p closed-loop
    coefficient before ``B_0 K_p`` is subtracted, shape `(n, n^p)`."""
    n = model.n
    dtype = model.B[0].dtype
    out = model.A[p - 1] if p <= len(model.A) else jnp.zeros((n, n**p), dtype)
    for i in range(1, p):
        j = p - i
        if i < len(model.B) and j <= len(gains):
            out = out - model.B[i] @ kron_gain_lift(gains[j - 1], n, i)
    return out


def closed_loop_coefficients(
    model: PolynomialModel, gains: Sequence[Real[ArrayLike, "m _"]]
) -> tuple[Float[Array, "n _"], ...]:
    """The coefficients ``(C_1, ..., C_P)`` of the closed loop
    ``X+ = sum_p C_p X^[p]`` of eq. (13) under ``U = -sum_j K_j X^[j]``, for every
    power ``P`` that occurs (up to the model's degrees plus the controller's).

    **Arguments:** `model`; `gains` a tuple ``(K_1, ..., K_r)``, ``K_j`` `(m, n^j)`.

    **Returns:** a tuple of arrays ``C_p`` of shape `(n, n^p)`.
    """
    gains = tuple(jnp.asarray(k) for k in gains)
    n, m = model.n, model.m
    for j, k in enumerate(gains, start=1):
        if k.shape != (m, n**j):
            raise ValueError(f"K_{j} must have shape ({m}, {n**j}), got {k.shape}")
    top = max(len(model.A), len(model.B) - 1 + len(gains))
    out = []
    for p in range(1, top + 1):
        c = _uncancelled(model, gains, p)
        if p <= len(gains):
            c = c - model.B[0] @ gains[p - 1]
        out.append(c)
    return tuple(out)
