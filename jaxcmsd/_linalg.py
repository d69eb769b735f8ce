"""Small dense linear algebra in plain JAX operations (no LAPACK custom calls).

Why not `jnp.linalg`: on CPU, jaxlib 0.10's batched LAPACK kernels (Cholesky,
triangular solve, LU, ...) split a batch into chunks, schedule them onto XLA's
intra-op thread pool and *block a pool thread* until they finish. When as many such
kernels run concurrently as the pool has threads (two on a 2-core machine, e.g.
the independent checkpoint solves of a vmapped `rls`), every pool thread waits for
work that no thread is left to run: the program hangs forever with idle cores
(native stacks: all ``tf_XLAEigen`` threads in ``jax::ParallelBatchMap`` ->
``BlockingCounter::Wait``). Whether it happens depends on thread timing, so it shows
up under CPU contention. jaxcmsd is vmapped by design, so its solves are written
here as `lax.fori_loop`s over columns: O(n^3) like LAPACK, batch-friendly, and
compiled into ordinary XLA loops that cannot deadlock. The matrices are small
(n <= a few dozen), where this costs nothing measurable.

All functions take arrays with the matrix in the last two axes and work for any
leading batch shape (they are also safe to `vmap`), in the caller's dtype, and are
differentiable (fixed trip counts).
"""

import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, Float


def cholesky(a: Float[Array, "*batch n n"]) -> Float[Array, "*batch n n"]:
    """Lower Cholesky factor ``L`` with ``a = L L^T``, as `jnp.linalg.cholesky`.

    Only the lower triangle of `a` is read. If `a` is not numerically positive
    definite the result contains NaN (as LAPACK-backed `jnp.linalg.cholesky`), so
    callers can flag it with `jnp.isfinite`.
    """
    a = jnp.asarray(a)
    n = a.shape[-1]
    idx = jnp.arange(n)

    def column(j, low):
        # v = a[:, j] - L[:, :j] L[j, :j]^T; columns >= j of L are still zero.
        v = a[..., :, j] - jnp.einsum("...ik,...k->...i", low, low[..., j, :])
        d = v[..., j]
        root = jnp.where(d > 0, jnp.sqrt(jnp.where(d > 0, d, 1)), jnp.nan)
        col = jnp.where(
            idx > j, v / root[..., None], jnp.where(idx == j, root[..., None], 0)
        )
        return low.at[..., :, j].set(col)

    return lax.fori_loop(0, n, column, jnp.zeros_like(a))


def solve_lower(
    low: Float[Array, "*batch n n"], b: Float[Array, "*batch n k"]
) -> Float[Array, "*batch n k"]:
    """``L^-1 b`` for lower-triangular `low` (forward substitution)."""
    low, b = jnp.asarray(low), jnp.asarray(b)
    n = low.shape[-1]

    def row(i, x):
        r = b[..., i, :] - jnp.einsum("...j,...jk->...k", low[..., i, :], x)
        return x.at[..., i, :].set(r / low[..., i, i, None])

    return lax.fori_loop(0, n, row, jnp.zeros_like(b))


def solve_upper_t(
    low: Float[Array, "*batch n n"], b: Float[Array, "*batch n k"]
) -> Float[Array, "*batch n k"]:
    """``L^-T b`` for lower-triangular `low` (back substitution with ``L^T``)."""
    low, b = jnp.asarray(low), jnp.asarray(b)
    n = low.shape[-1]

    def row(t, x):
        i = n - 1 - t
        r = b[..., i, :] - jnp.einsum("...j,...jk->...k", low[..., :, i], x)
        return x.at[..., i, :].set(r / low[..., i, i, None])

    return lax.fori_loop(0, n, row, jnp.zeros_like(b))


def cho_solve(
    low: Float[Array, "*batch n n"], b: Float[Array, "*batch n k"]
) -> Float[Array, "*batch n k"]:
    """``a^-1 b`` given ``L = cholesky(a)``, as `jax.scipy.linalg.cho_solve`."""
    return solve_upper_t(low, solve_lower(low, b))


def spd_inverse(low: Float[Array, "*batch n n"]) -> Float[Array, "*batch n n"]:
    """``a^-1`` given ``L = cholesky(a)``, symmetrised."""
    low = jnp.asarray(low)
    n = low.shape[-1]
    eye = jnp.broadcast_to(jnp.eye(n, dtype=low.dtype), low.shape)
    inv = cho_solve(low, eye)
    return 0.5 * (inv + jnp.swapaxes(inv, -1, -2))
