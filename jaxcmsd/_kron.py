"""Kronecker powers (eq. (4)), the eq. (13) identity, and unique monomials.

``X^[0] = 1`` and ``X^[i] = X^[i-1] (x) X``: entry ``(a_1 - 1) n^(i-1) + ... + a_i`` of
``X^[i]`` (1-based) is ``x_{a_1} ... x_{a_i}``, so column ``(a-1) n + b`` of A2
multiplies ``x_a x_b`` (docs/ERRATA.md, note 3). ``X^[i]`` repeats monomials: it has
``n^i`` entries but only ``C(n+i-1, i)`` distinct ones. The maps here move between the
two bases so that a model can be *estimated* on unique monomials (no duplicate regressor
columns) and still be *expressed* as the A_i, B_i matrices of eq. (2)-(3).
"""

import functools
import itertools
import math

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int, Real

from ._custom_types import check_fits


def kron_power(x: Real[ArrayLike, "*batch n"], i: int) -> Float[Array, "*batch ni"]:
    """The Kronecker power ``X^[i]`` of eq. (4).

    **Arguments:**

    - `x`: shape `(..., n)`; leading axes are batch axes.
    - `i`: the power, a Python int >= 0.

    **Returns:** shape `(..., n^i)`; ``X^[0]`` is ones of shape `(..., 1)`.

    **Raises:** `ValueError` for a negative or non-integer `i` or a scalar `x`.
    """
    if not isinstance(i, (int, np.integer)) or isinstance(i, bool) or i < 0:
        raise ValueError(f"kron_power needs an integer power i >= 0, got {i!r}")
    x = jnp.asarray(x)
    if x.ndim == 0:
        raise ValueError("kron_power needs x of shape (..., n), got a scalar")
    check_fits(f"kron_power: i={i}", x.shape[:-1] + (x.shape[-1] ** i,), x.dtype)
    out = jnp.ones(x.shape[:-1] + (1,), x.dtype)
    for _ in range(i):
        out = (out[..., :, None] * x[..., None, :]).reshape(x.shape[:-1] + (-1,))
    return out


def input_kron(
    u: Real[ArrayLike, "*batch m"], x: Real[ArrayLike, "*batch n"], i: int
) -> Float[Array, "*batch mni"]:
    """``(I_m (x) X^[i]) U = U (x) X^[i]``, the factor that B_i multiplies in eq. (3).

    **Arguments:** `u` shape `(..., m)`, `x` shape `(..., n)`, `i` >= 0.

    **Returns:** shape `(..., m n^i)`; entry ``j n^i + l`` is ``u_j (X^[i])_l``.
    """
    u = jnp.asarray(u)
    xi = kron_power(x, i)
    return (u[..., :, None] * xi[..., None, :]).reshape(xi.shape[:-1] + (-1,))


def kron_gain_lift(
    k: Real[ArrayLike, "m nj"], n: int, i: int
) -> Float[Array, "mni nij"]:
    """``K (x) I_{n^i}``: the matrix of the eq. (13) identity
    ``(I_m (x) X^[i]) K X^[j] = (K (x) I_{n^i}) X^[i+j]`` (docs/ERRATA.md, note 2).

    **Arguments:** `k` shape `(m, n^j)`; `n` the state dimension; `i` >= 0.

    **Returns:** shape `(m n^i, n^(i+j))`.
    """
    k = jnp.asarray(k)
    return jnp.kron(k, jnp.eye(n**i, dtype=k.dtype))


def n_monomials(n: int, i: int) -> int:
    """``C(n+i-1, i)``: distinct monomials of degree `i` in `n` variables.

    **Arguments:** `n`, the number of variables (a Python int >= 1); `i`, the
    degree (a Python int >= 0).

    **Returns:** a Python int: the length of [`jaxcmsd.unique_monomials`][]'s
    output, against the ``n^i`` entries of ``X^[i]``; 1 for ``i = 0``.

    **Raises:** `ValueError` (from `math.comb`) for a negative `i` (or ``n = 0``
    with ``i = 0``); `TypeError` for a non-integer `n` or `i`.
    """
    return math.comb(n + i - 1, i)


@functools.cache
def monomials(n: int, i: int) -> tuple[tuple[int, ...], ...]:
    """The distinct monomials of degree `i` as sorted 0-based index tuples, in the
    order of their first appearance in ``X^[i]``: ``(0, 0), (0, 1), ..., (n-1, n-1)``
    for i = 2."""
    return tuple(itertools.combinations_with_replacement(range(n), i))


@functools.cache
def _kron_index_tuples(n: int, i: int) -> tuple[tuple[int, ...], ...]:
    return tuple(itertools.product(range(n), repeat=i))


@functools.cache
def monomial_of_column(n: int, i: int) -> Int[np.ndarray, " ni"]:
    """For each of the ``n^i`` columns of ``X^[i]``, the index of its monomial in
    `monomials(n, i)`; shape `(n^i,)`."""
    where = {mono: j for j, mono in enumerate(monomials(n, i))}
    return np.array([where[tuple(sorted(t))] for t in _kron_index_tuples(n, i)], int)


@functools.cache
def canonical_columns(n: int, i: int) -> Int[np.ndarray, " c"]:
    """For each monomial of `monomials(n, i)`, the first column of ``X^[i]`` holding it
    (its sorted index tuple); shape `(C(n+i-1, i),)`."""
    return np.array(
        [int(np.ravel_multi_index(m, (n,) * i)) if i else 0 for m in monomials(n, i)],
        int,
    )


def kron_to_unique(n: int, i: int) -> Float[np.ndarray, "c ni"]:
    """The selection matrix S, shape `(C, n^i)` with ``C = C(n+i-1, i)``
    (`n_monomials`), such that ``unique(X) = S X^[i]`` for `X` of `n` entries.

    **Arguments:** `n`, the state dimension (a Python int >= 1); `i`, the degree (a
    Python int >= 0).

    **Returns:** a float64 NumPy array of shape `(C, n^i)`, of zeros and ones: row
    ``c`` has its one at the first column of ``X^[i]`` that holds monomial ``c``
    (ordered as [`jaxcmsd.monomials`][]), so ``S X^[i]`` is
    ``unique_monomials(X, i)`` ([`jaxcmsd.unique_monomials`][]); ``S E = I`` for
    ``E = unique_to_kron(n, i)`` ([`jaxcmsd.unique_to_kron`][]).

    **Raises:** as [`jaxcmsd.n_monomials`][]: `ValueError` for a negative `i`,
    `TypeError` for a non-integer `n` or `i`.
    """
    s = np.zeros((n_monomials(n, i), n**i))
    s[np.arange(s.shape[0]), canonical_columns(n, i)] = 1.0
    return s


def unique_to_kron(n: int, i: int) -> Float[np.ndarray, "ni c"]:
    """The expansion matrix E, shape `(n^i, C)`, with ``X^[i] = E unique(X)``.

    **Arguments:** `n`, the state dimension (a Python int >= 1); `i`, the degree (a
    Python int >= 0).

    **Returns:** a float64 NumPy array of shape `(n^i, C)`, ``C = C(n+i-1, i)``
    ([`jaxcmsd.n_monomials`][]), of zeros and ones: row ``j`` has its one at the
    monomial that column ``j`` of ``X^[i]`` holds (ordered as
    [`jaxcmsd.monomials`][]).

    **Raises:** as [`jaxcmsd.n_monomials`][]: `ValueError` for a negative `i`,
    `TypeError` for a non-integer `n` or `i`.

    A coefficient matrix on the Kronecker basis, ``A`` of shape `(r, n^i)`, acts on the
    unique monomials as ``A E``; one on unique monomials, ``A_u``, is expressed on the
    Kronecker basis as ``A_u S`` (each coefficient on the monomial's first column).
    """
    e = np.zeros((n**i, n_monomials(n, i)))
    e[np.arange(n**i), monomial_of_column(n, i)] = 1.0
    return e


def unique_monomials(
    x: Real[ArrayLike, "*batch n"], i: int
) -> Float[Array, "*batch c"]:
    """The distinct monomials of degree `i` of `x` (shape `(..., n)`), shape
    `(..., C(n+i-1, i))`, ordered as `monomials(n, i)`.

    **Arguments:**

    - `x`: shape `(..., n)`; leading axes are batch axes.
    - `i`: the degree, a Python int >= 0.

    **Returns:** shape `(..., C(n+i-1, i))` ([`jaxcmsd.n_monomials`][]), in the
    dtype of `x`: each distinct product of `i` entries of `x` once, in the order of
    ``monomials(n, i)`` ([`jaxcmsd.monomials`][]; for ``i = 2``: ``x_0^2,
    x_0 x_1, ..., x_{n-1}^2``); ones of shape `(..., 1)` for ``i = 0``. It equals
    ``kron_to_unique(n, i) @ kron_power(x, i)`` ([`jaxcmsd.kron_to_unique`][]).
    jit-, vmap- and grad-able.

    **Raises:** `ValueError` as [`jaxcmsd.kron_power`][]: for a negative or
    non-integer `i` or a scalar `x`.
    """
    x = jnp.asarray(x)
    return kron_power(x, i)[..., canonical_columns(x.shape[-1], i)]
