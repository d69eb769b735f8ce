"""LQR weights ``Q >= 0`` and ``R > 0`` (eq. (17)) from unconstrained parameters, so
that a gradient method can move them freely.

Two parametrisations, both `eqx.Module`s whose array fields are the parameters an
optax optimizer updates:

- `DiagonalWeights`: ``Q = diag(exp(log_q))``, ``R = diag(exp(log_r))``.
- `CholeskyWeights`: ``Q = L_Q L_Q^T``, ``R = L_R L_R^T`` with lower-triangular
  factors whose diagonals are ``exp`` of parameters (so they are positive definite and
  every symmetric positive definite pair is reachable).

The paper picks ``Q = I4``, ``R = 0.01 I2`` by hand (ERRATA note 5);
`DiagonalWeights.paper()` and `CholeskyWeights.paper()` start there.
"""

import equinox as eqx
import jax.numpy as jnp

from ._linalg import cholesky


def _check_square(name, a, size=None):
    a = jnp.asarray(a)
    if a.ndim != 2 or a.shape[0] != a.shape[1] or (size and a.shape[0] != size):
        want = f"({size}, {size})" if size else "(k, k)"
        raise ValueError(f"{name} must have shape {want}, got {a.shape}")
    return a


class DiagonalWeights(eqx.Module):
    """``Q = diag(exp(log_q))``, ``R = diag(exp(log_r))``.

    **Fields:** `log_q` shape `(n,)`, `log_r` shape `(m,)` (unconstrained; a
    batch of weights to `jax.vmap` over has leading axes).
    """

    log_q: jnp.ndarray
    log_r: jnp.ndarray

    def __init__(self, log_q, log_r):
        self.log_q, self.log_r = jnp.asarray(log_q), jnp.asarray(log_r)
        # Leading axes are allowed: a batch of weights to vmap over.
        if self.log_q.ndim < 1 or self.log_r.ndim < 1:
            raise ValueError(
                f"log_q and log_r must be vectors (n,), (m,); got {self.log_q.shape} "
                f"and {self.log_r.shape}"
            )

    @classmethod
    def from_matrices(cls, Q, R) -> "DiagonalWeights":
        """The parameters of diagonal `Q` `(n, n)` and `R` `(m, m)` (positive
        diagonals; off-diagonal entries must be zero)."""
        q, r = _check_square("Q", Q), _check_square("R", R)
        return cls(jnp.log(jnp.diagonal(q)), jnp.log(jnp.diagonal(r)))

    @classmethod
    def paper(cls, n: int = 4, m: int = 2, dtype=None) -> "DiagonalWeights":
        """``Q = I_n``, ``R = 0.01 I_m`` (ERRATA note 5)."""
        return cls(jnp.zeros(n, dtype), jnp.full(m, jnp.log(0.01), dtype))

    def matrices(self):
        """``(Q, R)``, shapes `(n, n)` and `(m, m)`."""
        return jnp.diag(jnp.exp(self.log_q)), jnp.diag(jnp.exp(self.log_r))


def _factor(p):
    """Lower-triangular factor with positive diagonal from an unconstrained square."""
    return jnp.tril(p, -1) + jnp.diag(jnp.exp(jnp.diagonal(p)))


def _unfactor(c):
    """Inverse of `_factor` for a Cholesky factor `c`."""
    return jnp.tril(c, -1) + jnp.diag(jnp.log(jnp.diagonal(c)))


class CholeskyWeights(eqx.Module):
    """``Q = L_Q L_Q^T``, ``R = L_R L_R^T`` (full matrices).

    **Fields:** `q_factor` `(n, n)`, `r_factor` `(m, m)`: unconstrained; their strictly
    lower triangles are those of ``L_Q``, ``L_R``, their diagonals the logarithms of
    the factors' diagonals; the upper triangles are unused.
    """

    q_factor: jnp.ndarray
    r_factor: jnp.ndarray

    def __init__(self, q_factor, r_factor):
        self.q_factor = _check_square("q_factor", q_factor)
        self.r_factor = _check_square("r_factor", r_factor)

    @classmethod
    def from_matrices(cls, Q, R) -> "CholeskyWeights":
        """The parameters of symmetric positive definite `Q` `(n, n)`, `R` `(m, m)`."""
        q, r = _check_square("Q", Q), _check_square("R", R)
        return cls(_unfactor(cholesky(q)), _unfactor(cholesky(r)))

    @classmethod
    def paper(cls, n: int = 4, m: int = 2, dtype=None) -> "CholeskyWeights":
        """``Q = I_n``, ``R = 0.01 I_m`` (ERRATA note 5)."""
        return cls(jnp.zeros((n, n), dtype), jnp.diag(jnp.full(m, jnp.log(0.1), dtype)))

    def matrices(self):
        """``(Q, R)``, shapes `(n, n)` and `(m, m)`."""
        lq, lr = _factor(self.q_factor), _factor(self.r_factor)
        return lq @ lq.T, lr @ lr.T
