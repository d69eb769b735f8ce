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
from jaxtyping import Array, ArrayLike, Float, Int, Real

# Products with a contraction of at most this many terms are written as fused sums.
_FUSED_MATMUL_UP_TO = 8


def matmul(a, b):
    """``a @ b``; for a contraction of at most `_FUSED_MATMUL_UP_TO` terms, a sum
    of outer products, which XLA fuses into one elementwise kernel. Under `vmap`
    XLA:CPU runs tiny batched dots poorly (several times slower than the fused
    sums)."""
    a, b = jnp.asarray(a), jnp.asarray(b)
    k = a.shape[-1]
    if k > _FUSED_MATMUL_UP_TO or k == 0 or a.ndim < 2 or b.ndim < 2:
        return a @ b
    return sum(a[..., :, i, None] * b[..., None, i, :] for i in range(k))


def matvec(a, v):
    """``a @ v`` for `a` `(..., m, n)` and `v` `(..., n)`; for at most
    `_FUSED_MATMUL_UP_TO` columns, a sum of scaled columns. Under `vmap` with a batched
    `a` (an adaptive law's gain) a matrix-vector dot is a batched dot, and XLA:CPU
    loops over such tiny dots; a reduction over the short axis is no better
    (docs/guides/precision-and-speed.md, "Fast vmapped loops on CPU")."""
    a, v = jnp.asarray(a), jnp.asarray(v)
    n = a.shape[-1]
    if n > _FUSED_MATMUL_UP_TO or n == 0 or a.ndim < 2 or v.ndim < 1:
        return jnp.einsum("...ij,...j->...i", a, v)
    return sum(a[..., :, j] * v[..., j, None] for j in range(n))


def max_abs(v):
    """``max_i |v_i|`` over a vector `v` `(n,)` (any array: over all its elements);
    for at most `_FUSED_MATMUL_UP_TO` elements a chain of elementwise maxima (see
    `matvec`: under `vmap` XLA:CPU ran the reduction of a sampled loop's escape check
    as a library call per sample). NaN propagates, as in `jnp.max`."""
    v = jnp.asarray(v)
    if v.ndim != 1 or v.shape[0] > _FUSED_MATMUL_UP_TO or v.shape[0] == 0:
        return jnp.max(jnp.abs(v))
    out = jnp.abs(v[0])
    for i in range(1, v.shape[0]):
        out = jnp.maximum(out, jnp.abs(v[i]))
    return out


def inner(v, w):
    """``sum_i v_i w_i`` over the last axis; for at most `_FUSED_MATMUL_UP_TO` terms
    written out (see `matvec`)."""
    v, w = jnp.asarray(v), jnp.asarray(w)
    n = v.shape[-1]
    if n > _FUSED_MATMUL_UP_TO or n == 0:
        return jnp.sum(v * w, axis=-1)
    return sum(v[..., i] * w[..., i] for i in range(n))


def quadratic_form(v, w):
    """``v^T w v`` for `v` `(..., n)` and `w` `(..., n, n)`, by `matvec` and a sum
    over the short axis written out (see `matvec`)."""
    v, w = jnp.asarray(v), jnp.asarray(w)
    n = v.shape[-1]
    if n > _FUSED_MATMUL_UP_TO or n == 0:
        return jnp.einsum("...i,...ij,...j->...", v, w, v)
    return inner(v, matvec(w, v))


def cholesky(a: Real[ArrayLike, "*batch n n"]) -> Float[Array, "*batch n n"]:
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
    low: Real[ArrayLike, "*batch n n"], b: Real[ArrayLike, "*batch n k"]
) -> Float[Array, "*batch n k"]:
    """``L^-1 b`` for lower-triangular `low` (forward substitution)."""
    low, b = jnp.asarray(low), jnp.asarray(b)
    n = low.shape[-1]

    def row(i, x):
        r = b[..., i, :] - jnp.einsum("...j,...jk->...k", low[..., i, :], x)
        return x.at[..., i, :].set(r / low[..., i, i, None])

    return lax.fori_loop(0, n, row, jnp.zeros_like(b))


def solve_upper_t(
    low: Real[ArrayLike, "*batch n n"], b: Real[ArrayLike, "*batch n k"]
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
    low: Real[ArrayLike, "*batch n n"], b: Real[ArrayLike, "*batch n k"]
) -> Float[Array, "*batch n k"]:
    """``a^-1 b`` given ``L = cholesky(a)``, as `jax.scipy.linalg.cho_solve`."""
    return solve_upper_t(low, solve_lower(low, b))


def spd_inverse(low: Real[ArrayLike, "*batch n n"]) -> Float[Array, "*batch n n"]:
    """``a^-1`` given ``L = cholesky(a)``, symmetrised."""
    low = jnp.asarray(low)
    n = low.shape[-1]
    eye = jnp.broadcast_to(jnp.eye(n, dtype=low.dtype), low.shape)
    inv = cho_solve(low, eye)
    return 0.5 * (inv + jnp.swapaxes(inv, -1, -2))


def lu_factor(
    a: Real[ArrayLike, "*batch n n"],
) -> tuple[Float[Array, "*batch n n"], Int[Array, "*batch n"]]:
    """LU factorisation with partial pivoting, ``a[perm] = L U``.

    **Arguments:**

    - `a`: square matrices, shape `(*batch, n, n)`.

    **Returns:** `(lu, perm)`: `lu` `(*batch, n, n)` holds ``U`` in its upper triangle
    and the multipliers of the unit lower-triangular ``L`` below the diagonal (the
    LAPACK ``getrf`` layout); `perm` `(*batch, n)` is the row permutation, so that
    ``a[..., perm, :] = L U``. A singular `a` gives a zero pivot, and `lu_solve`
    then returns inf/NaN (callers flag it with `jnp.isfinite`).
    """
    a = jnp.asarray(a)
    n = a.shape[-1]
    idx = jnp.arange(n)
    perm0 = jnp.broadcast_to(idx, a.shape[:-1])

    def column(k, carry):
        lu, perm = carry
        # Pivot: the largest |entry| of column k at or below the diagonal.
        candidates = jnp.where(idx >= k, jnp.abs(lu[..., :, k]), -1)
        p = jnp.argmax(candidates, axis=-1)
        is_p = idx == p[..., None]
        row_k, row_p = lu[..., k, :], jnp.sum(jnp.where(is_p[..., None], lu, 0), -2)
        lu = jnp.where(
            (idx == k)[:, None],
            row_p[..., None, :],
            jnp.where(is_p[..., None], row_k[..., None, :], lu),
        )
        perm_k = perm[..., k]
        perm_p = jnp.sum(jnp.where(is_p, perm, 0), -1)
        perm = jnp.where(
            idx == k, perm_p[..., None], jnp.where(is_p, perm_k[..., None], perm)
        )
        # Eliminate below the pivot.
        below = idx > k
        mult = jnp.where(below, lu[..., :, k] / lu[..., k, k, None], 0)
        pivot_row = jnp.where(below, lu[..., k, :], 0)
        lu = lu - mult[..., :, None] * pivot_row[..., None, :]
        lu = jnp.where((below[:, None]) & (idx == k)[None, :], mult[..., :, None], lu)
        return lu, perm

    return lax.fori_loop(0, n, column, (a, perm0))


def lu_solve(
    lu: Real[ArrayLike, "*batch n n"],
    perm: Int[ArrayLike, "*batch n"],
    b: Real[ArrayLike, "*batch n k"],
) -> Float[Array, "*batch n k"]:
    """``a^-1 b`` given ``(lu, perm) = lu_factor(a)``."""
    lu, b = jnp.asarray(lu), jnp.asarray(b)
    n = lu.shape[-1]
    b = jnp.take_along_axis(b, perm[..., :, None], axis=-2)

    def forward(i, y):
        # Unit lower triangle: rows >= i of y are still the permuted b.
        low = jnp.where(jnp.arange(n) < i, lu[..., i, :], 0)
        r = b[..., i, :] - jnp.einsum("...j,...jk->...k", low, y)
        return y.at[..., i, :].set(r)

    def backward(t, x):
        i = n - 1 - t
        up = jnp.where(jnp.arange(n) > i, lu[..., i, :], 0)
        r = y[..., i, :] - jnp.einsum("...j,...jk->...k", up, x)
        return x.at[..., i, :].set(r / lu[..., i, i, None])

    y = lax.fori_loop(0, n, forward, jnp.zeros_like(b))
    return lax.fori_loop(0, n, backward, jnp.zeros_like(b))


def solve(
    a: Real[ArrayLike, "*batch n n"], b: Real[ArrayLike, "*batch n k"]
) -> Float[Array, "*batch n k"]:
    """``a^-1 b`` for a general square `a` (LU with partial pivoting), as
    `jnp.linalg.solve` with a matrix right-hand side.

    **Arguments:**

    - `a`: nonsingular matrices, shape `(*batch, n, n)`.
    - `b`: right-hand sides, shape `(*batch, n, k)` (the same leading shape as `a`).

    **Returns:** the solution, shape `(*batch, n, k)`; inf/NaN where `a` is
    (numerically) singular.
    """
    a, b = jnp.asarray(a), jnp.asarray(b)
    if a.ndim < 2 or a.shape[-1] != a.shape[-2]:
        raise ValueError(f"solve needs square matrices a, got shape {a.shape}")
    if b.ndim != a.ndim or b.shape[:-2] != a.shape[:-2] or b.shape[-2] != a.shape[-1]:
        raise ValueError(
            f"solve needs b of shape (*batch, n, k) matching a {a.shape}; got {b.shape}"
        )
    lu, perm = lu_factor(a)
    return lu_solve(lu, perm, b)


def spectral_radius(
    a: Real[ArrayLike, "*batch n n"], squarings: int = 60
) -> Float[Array, "*batch"]:
    """The spectral radius ``max |eig(a)|`` without an eigensolver, by Gelfand's
    formula ``rho = lim |a^k|^(1/k)`` with ``k = 2^squarings``.

    The powers are formed by repeated squaring, each square rescaled to unit norm
    (the logarithms of the scales are summed), so nothing overflows. With the
    default 60 squarings the factor ``C^(1/k)`` that a Jordan block or a
    non-normal `a` contributes is 1 to working precision; the estimate is as
    accurate as the eigenvalues of `a` are well conditioned. It is not meant to be
    differentiated (the gradient is stopped).

    **Arguments:**

    - `a`: square matrices, shape `(*batch, n, n)`.
    - `squarings`: number of squarings (static).

    **Returns:** the spectral radii, shape `(*batch,)` (0 for a nilpotent `a`).
    """
    a = lax.stop_gradient(jnp.asarray(a))

    def norm(p):
        return jnp.sqrt(jnp.sum(p * p, axis=(-2, -1)))

    def step(j, carry):
        p, log_rho = carry
        c = norm(p)
        safe = jnp.where(c > 0, c, 1)
        # p_j = a^(2^j) / scale; |a^(2^j)|^(2^-j) accumulates 2^-j log c_j.
        log_rho = log_rho + jnp.where(c > 0, jnp.log(safe), -jnp.inf) * 0.5**j
        p = p / safe[..., None, None]
        return matmul(p, p), log_rho

    zero = jnp.zeros(a.shape[:-2], a.dtype)
    _, log_rho = lax.fori_loop(0, squarings, step, (a, zero))
    return jnp.exp(log_rho)


# Taylor degree of `expm`: after scaling to ||X||_1 <= 1/2 the remainder is below
# 0.5^17 / 17! * e^(1/2) ~ 3e-20, under float64's rounding.
_EXPM_DEGREE = 16


def expm(
    a: Real[ArrayLike, "*batch n n"], max_squarings: int = 40
) -> Float[Array, "*batch n n"]:
    """The matrix exponential ``e^a``, by scaling and squaring a Taylor polynomial.

    ``a`` is scaled by ``2^-s`` so that ``||a 2^-s||_1 <= 1/2``, the degree-16
    Taylor polynomial of the exponential is evaluated there by Horner's rule (its
    truncation error is below float64's rounding) and squared ``s`` times. The
    squarings are a loop of fixed length `max_squarings` in which steps beyond
    ``s`` keep the matrix, so the function is differentiable and vmappable, and it
    needs no LAPACK (`jax.scipy.linalg.expm` calls LAPACK's LU for its Padé solve).
    Used for the zero-order-hold discretisation, where ``a`` is a small block
    matrix times the sample time.

    **Arguments:** `a` square matrices `(*batch, n, n)`; `max_squarings` (static):
    the largest ``s``, so ``||a||_1 <= 2^(max_squarings - 1)``.

    **Returns:** shape `(*batch, n, n)`, in the dtype of `a`; NaN where ``a`` is not
    finite or its norm needs more than `max_squarings` squarings.
    """
    a = jnp.asarray(a)
    if a.ndim < 2 or a.shape[-1] != a.shape[-2]:
        raise ValueError(f"expm needs square matrices, got shape {a.shape}")
    eye = jnp.eye(a.shape[-1], dtype=a.dtype)
    norm = lax.stop_gradient(jnp.max(jnp.sum(jnp.abs(a), axis=-2), axis=-1))
    tiny = jnp.finfo(a.dtype).tiny
    s = jnp.maximum(jnp.ceil(jnp.log2(jnp.maximum(norm, tiny)) + 1.0), 0.0)
    bad = ~(s <= max_squarings)  # also NaN norms
    s = jnp.where(bad, 0.0, s)
    x = a * (0.5**s)[..., None, None]
    t = eye
    for k in range(_EXPM_DEGREE, 0, -1):
        t = eye + matmul(x, t) / k
    count = s.astype(jnp.int32)[..., None, None]

    def square(i, t):
        return jnp.where(i < count, matmul(t, t), t)

    t = lax.fori_loop(0, max_squarings, square, t)
    return jnp.where(bad[..., None, None], jnp.nan, t)
