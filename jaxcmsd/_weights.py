"""LQR weights ``Q >= 0`` and ``R > 0`` (eq. (17)) from unconstrained parameters, so
that a gradient method can move them freely.

Two parametrisations, both `eqx.Module`s whose array fields are the parameters an
optax optimizer updates:

- `DiagonalWeights`: ``Q = diag(exp(log_q))``, ``R = diag(exp(log_r))``.
- `CholeskyWeights`: ``Q = L_Q L_Q^T``, ``R = L_R L_R^T`` with lower-triangular
  factors whose diagonals are ``exp`` of parameters (so they are positive definite and
  every symmetric positive definite pair is reachable).

Both are positive *definite*: a semi-definite ``Q`` (a state not weighted at all) is
the limit ``log_q -> -inf``, approached but not represented. The paper picks
``Q = I4``, ``R = 0.01 I2`` by hand (docs/ERRATA.md, note 5);
`DiagonalWeights.paper()` and `CholeskyWeights.paper()` start there.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import DTypeLike
from jaxtyping import Array, ArrayLike, Float, Real

from ._custom_types import checked
from ._linalg import cholesky

#: The default input weight's scale: ``R = R_SCALE I`` beside ``Q = I`` (the paper's
#: choice, docs/ERRATA.md note 5, and jaxcmsd's default cost weights everywhere).
R_SCALE = 0.01


def default_weights(n: int, m: int, dtype=None):
    """The default cost weights ``(Q, R) = (I_n, 0.01 I_m)`` in `dtype`."""
    return jnp.eye(n, dtype=dtype), R_SCALE * jnp.eye(m, dtype=dtype)


def check_weight(w, name: str, *, definite: bool = False, dtype=None):
    """`w` checked as the weight matrix of a quadratic cost ``v^T W v``: finite,
    symmetric (to ``sqrt(eps)`` relative) and positive semi-definite, so that the
    cost is never negative, or positive definite if `definite` (as the DARE needs
    of ``R``). Definiteness is tested by a Cholesky factorisation, of ``W`` itself
    for `definite` and of ``W + sqrt(eps) max|W| I`` otherwise.

    **Raises:** `ValueError` naming `name` for a concrete `w` that fails (as
    `jaxcmsd._custom_types.checked`); for a traced one, an `eqx.error_if` on the
    returned array (in `dtype`, default that of `w`).
    """
    kind = "positive definite" if definite else "positive semi-definite"
    return checked(
        w,
        # Compiled once per shape: eagerly, the factorisation's loop would be
        # traced and compiled anew on every call.
        lambda x: _weight_is_bad_jit(x, definite=definite),
        f"{name} must be finite, symmetric and {kind}",
        dtype,
    )


def weight_is_bad(w, *, definite: bool = False):
    """Whether `w` fails `check_weight` (a boolean array; no error), for a caller
    that flags a bad weight instead of raising (as `jaxcmsd.LQRDesign` does)."""
    x = w.astype(jnp.result_type(float, w))
    eye = jnp.eye(x.shape[-1], dtype=x.dtype)
    scale = jnp.max(jnp.abs(jnp.where(jnp.isfinite(x), x, 0)))
    tol = jnp.sqrt(jnp.finfo(x.dtype).eps) * scale
    shift = 0 if definite else tol + jnp.finfo(x.dtype).tiny
    low = cholesky(0.5 * (x + x.T) + shift * eye)
    return (
        ~jnp.all(jnp.isfinite(x))
        | (jnp.max(jnp.abs(x - x.T)) > tol)
        | ~jnp.all(jnp.isfinite(low))
    )


_weight_is_bad_jit = jax.jit(weight_is_bad, static_argnames="definite")


def _float_param(x):
    """`x` as a floating array, not weakly typed (so that the optimizer's updates,
    which are strongly typed, do not change the jit cache key)."""
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    return jnp.asarray(x, dtype=x.dtype)


def _check_square(name, a, size=None):
    a = jnp.asarray(a)
    if a.ndim < 2 or a.shape[-1] != a.shape[-2] or (size and a.shape[-1] != size):
        want = f"({size}, {size})" if size else "(k, k)"
        raise ValueError(f"{name} must have shape {want}, got {a.shape}")
    return a


def _concrete(a):
    return None if isinstance(a, jax.core.Tracer) else np.asarray(a)


def _diag_matrix(v):
    """``diag(v)`` for `v` of shape `(..., k)` (batched, unlike `jnp.diag`)."""
    return v[..., None] * jnp.eye(v.shape[-1], dtype=v.dtype)


class DiagonalWeights(eqx.Module):
    """``Q = diag(exp(log_q))``, ``R = diag(exp(log_r))``.

    **Fields:** `log_q` shape `(n,)`, `log_r` shape `(m,)` (unconstrained; a batch of
    weights to `jax.vmap` over has the same leading axes on both).
    """

    log_q: Float[Array, "*batch n"]
    log_r: Float[Array, "*batch m"]

    def __init__(
        self, log_q: Real[ArrayLike, "*batch n"], log_r: Real[ArrayLike, "*batch m"]
    ):
        self.log_q = _float_param(log_q)
        self.log_r = _float_param(log_r)
        if (
            self.log_q.ndim < 1
            or self.log_r.ndim < 1
            or self.log_q.shape[:-1] != self.log_r.shape[:-1]
        ):
            raise ValueError(
                "log_q and log_r must be vectors (n,), (m,) (with the same leading "
                f"axes for a batch); got {self.log_q.shape} and {self.log_r.shape}"
            )

    @classmethod
    def from_matrices(
        cls, Q: Real[ArrayLike, "*batch n n"], R: Real[ArrayLike, "*batch m m"]
    ) -> "DiagonalWeights":
        """The parameters of diagonal `Q` `(n, n)` and `R` `(m, m)`.

        **Raises:** `ValueError` if a matrix has non-zero off-diagonal entries or a
        diagonal entry that is not positive (checked for concrete arrays)."""
        q, r = _check_square("Q", Q), _check_square("R", R)
        for name, a in (("Q", q), ("R", r)):
            c = _concrete(a)
            if c is None:
                continue
            d = np.diagonal(c, axis1=-2, axis2=-1)
            if np.any(c - d[..., None] * np.eye(c.shape[-1])):
                raise ValueError(f"{name} must be diagonal (use CholeskyWeights)")
            if not np.all(d > 0):
                raise ValueError(f"{name} must have a positive diagonal, got {d}")
        return cls(
            jnp.log(jnp.diagonal(q, axis1=-2, axis2=-1)),
            jnp.log(jnp.diagonal(r, axis1=-2, axis2=-1)),
        )

    @classmethod
    def paper(
        cls, n: int = 4, m: int = 2, dtype: DTypeLike | None = None
    ) -> "DiagonalWeights":
        """``Q = I_n``, ``R = 0.01 I_m`` (docs/ERRATA.md, note 5)."""
        dtype = jnp.result_type(float) if dtype is None else dtype
        return cls(jnp.zeros(n, dtype), jnp.full(m, np.log(R_SCALE), dtype))

    def matrices(
        self,
    ) -> tuple[Float[Array, "*batch n n"], Float[Array, "*batch m m"]]:
        """``(Q, R)``, shapes `(n, n)` and `(m, m)`."""
        return _diag_matrix(jnp.exp(self.log_q)), _diag_matrix(jnp.exp(self.log_r))


def _factor(p):
    """Lower-triangular factor with positive diagonal from an unconstrained square."""
    d = jnp.diagonal(p, axis1=-2, axis2=-1)
    return jnp.tril(p, -1) + _diag_matrix(jnp.exp(d))


def _unfactor(c):
    """Inverse of `_factor` for a Cholesky factor `c`."""
    d = jnp.diagonal(c, axis1=-2, axis2=-1)
    return jnp.tril(c, -1) + _diag_matrix(jnp.log(d))


class CholeskyWeights(eqx.Module):
    """``Q = L_Q L_Q^T``, ``R = L_R L_R^T`` (full matrices).

    **Fields:** `q_factor` `(n, n)`, `r_factor` `(m, m)`: unconstrained; their strictly
    lower triangles are those of ``L_Q``, ``L_R``, their diagonals the logarithms of
    the factors' diagonals; the upper triangles are unused.
    """

    q_factor: Float[Array, "*batch n n"]
    r_factor: Float[Array, "*batch m m"]

    def __init__(
        self,
        q_factor: Real[ArrayLike, "*batch n n"],
        r_factor: Real[ArrayLike, "*batch m m"],
    ):
        self.q_factor = _float_param(_check_square("q_factor", q_factor))
        self.r_factor = _float_param(_check_square("r_factor", r_factor))
        if self.q_factor.shape[:-2] != self.r_factor.shape[:-2]:
            raise ValueError(
                "q_factor and r_factor must have the same leading (batch) axes; got "
                f"{self.q_factor.shape} and {self.r_factor.shape}"
            )

    @classmethod
    def from_matrices(
        cls, Q: Real[ArrayLike, "*batch n n"], R: Real[ArrayLike, "*batch m m"]
    ) -> "CholeskyWeights":
        """The parameters of symmetric positive definite `Q` `(n, n)`, `R` `(m, m)`.

        **Raises:** `ValueError` if a matrix is not symmetric or not positive
        definite (checked for concrete arrays)."""
        q, r = _check_square("Q", Q), _check_square("R", R)
        for name, a in (("Q", q), ("R", r)):
            c = _concrete(a)
            if c is None:
                continue
            if not np.allclose(c, np.swapaxes(c, -1, -2), rtol=1e-12, atol=0):
                raise ValueError(f"{name} must be symmetric")
            if not np.all(np.linalg.eigvalsh(c) > 0):
                raise ValueError(
                    f"{name} must be positive definite (a semi-definite weight is a "
                    "limit of these parametrisations; use a small positive entry)"
                )
        return cls(_unfactor(cholesky(q)), _unfactor(cholesky(r)))

    @classmethod
    def paper(
        cls, n: int = 4, m: int = 2, dtype: DTypeLike | None = None
    ) -> "CholeskyWeights":
        """``Q = I_n``, ``R = 0.01 I_m`` (docs/ERRATA.md, note 5)."""
        dtype = jnp.result_type(float) if dtype is None else dtype
        return cls(
            jnp.zeros((n, n), dtype),
            jnp.diag(jnp.full(m, np.log(np.sqrt(R_SCALE)), dtype)),
        )

    def matrices(
        self,
    ) -> tuple[Float[Array, "*batch n n"], Float[Array, "*batch m m"]]:
        """``(Q, R)``, shapes `(n, n)` and `(m, m)`."""
        lq, lr = _factor(self.q_factor), _factor(self.r_factor)
        return lq @ jnp.swapaxes(lq, -1, -2), lr @ jnp.swapaxes(lr, -1, -2)
