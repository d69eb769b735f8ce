"""Model structures: which coefficients of each A_i and B_i are free, the regressor
they imply, and the map between the parameter matrix theta and a `PolynomialModel`.

For a structure with free columns ``c_i`` of A_i and ``d_i`` of B_i, the regressor of
sample k is the concatenation (eq. (6))

    psi_k = [ (X_k^[1])[c_1], (X_k^[2])[c_2], ..., (U_k (x) X_k^[0])[d_0], ... ]

and ``X_{k+1} = theta^T psi_k`` with theta of shape `(n_params, n)`: every state
equation shares one regressor, so one RLS covariance serves all outputs (eq. (7)).
"""

from collections.abc import Iterable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Real

from ._kron import canonical_columns, input_kron, kron_power
from ._model import PolynomialModel


def _as_columns(cols, size, what):
    cols = tuple(int(c) for c in cols)
    if len(set(cols)) != len(cols) or any(not 0 <= c < size for c in cols):
        raise ValueError(
            f"{what}: columns must be distinct and in [0, {size}), got {cols}"
        )
    return cols


class Structure(eqx.Module):
    """Free columns of each A_i (i = 1..p) and B_i (i = 0..q) of eq. (2)-(3).

    **Fields** (static): `n` state and `m` input dimension; `a_columns[i-1]`, the free
    columns of A_i (0-based, in the Kronecker basis of ``X^[i]``, ``n^i`` columns);
    `b_columns[i]`, the free columns of B_i (in the basis of ``U (x) X^[i]``,
    ``m n^i`` columns, column ``j n^i + l`` multiplying ``u_{j+1} (X^[i])_l``). A free
    column is free in every row (state equation). Build one with `Structure.paper()`,
    `Structure.unique(...)`, `Structure.full(...)` or directly.
    """

    n: int = eqx.field(static=True)
    m: int = eqx.field(static=True)
    a_columns: tuple[tuple[int, ...], ...] = eqx.field(static=True)
    b_columns: tuple[tuple[int, ...], ...] = eqx.field(static=True)

    def __init__(
        self,
        n: int,
        m: int,
        a_columns: Iterable[Iterable[int | np.integer]],
        b_columns: Iterable[Iterable[int | np.integer]],
    ):
        if int(n) < 1 or int(m) < 1:
            raise ValueError(f"need n >= 1 and m >= 1, got n={n}, m={m}")
        self.n, self.m = int(n), int(m)
        self.a_columns = tuple(
            _as_columns(c, n ** (i + 1), f"A_{i + 1}") for i, c in enumerate(a_columns)
        )
        self.b_columns = tuple(
            _as_columns(c, m * n**i, f"B_{i}") for i, c in enumerate(b_columns)
        )
        if not self.a_columns and not self.b_columns:
            raise ValueError("a structure needs at least one A_i or B_i term")

    @classmethod
    def full(cls, n: int, m: int, a_degree: int, b_degree: int) -> "Structure":
        """Every column of A_1..A_{a_degree} and B_0..B_{b_degree} (duplicate
        monomials included: the regressor is then rank deficient for degree >= 2)."""
        return cls(
            n,
            m,
            [range(n**i) for i in range(1, a_degree + 1)],
            [range(m * n**i) for i in range(b_degree + 1)],
        )

    @classmethod
    def unique(cls, n: int, m: int, a_degree: int, b_degree: int) -> "Structure":
        """Each distinct monomial once: A_i on the ``C(n+i-1, i)`` unique monomials of
        degree i, B_i on ``u_j`` times them. Degree 3 with B1 for the CMSD has
        ``4 + 10 + 20 + 2 + 8 = 44`` parameters per state."""
        a = [canonical_columns(n, i) for i in range(1, a_degree + 1)]
        b = [
            [j * n**i + int(c) for j in range(m) for c in canonical_columns(n, i)]
            for i in range(b_degree + 1)
        ]
        return cls(n, m, a, b)

    @classmethod
    def paper(cls) -> "Structure":
        """The structure of eq. (22): A1 full, A2 on columns 1-4 and 9 (1-based:
        x1 x1, x1 Omega1, x1 x2, x1 Omega2 and x2 x1, docs/ERRATA.md note 3), B0 and B1
        full; ``4 + 5 + 2 + 8 = 19`` parameters per state.

        The paper prints a 0 for A2's (3, 9) entry but no row can have a different
        structure here (all states share one regressor), so ``a_39`` is estimated
        like the others. Columns 3 and 9 are the same monomial x1 x2, so this
        structure's regressor is rank deficient by construction.
        """
        return cls(4, 2, [range(4), (0, 1, 2, 3, 8)], [range(2), range(8)])

    @property
    def n_params(self) -> int:
        """Parameters per state equation (the regressor length)."""
        return sum(map(len, self.a_columns)) + sum(map(len, self.b_columns))

    def regressor(
        self, x: Real[ArrayLike, " n"], u: Real[ArrayLike, " m"]
    ) -> Float[Array, " n_params"]:
        """The regressor psi of eq. (6) for state `x` `(n,)` and input `u` `(m,)`;
        shape `(n_params,)`. Batch with `jax.vmap` or use `regressors`."""
        x, u = jnp.asarray(x), jnp.asarray(u)
        if x.shape != (self.n,) or u.shape != (self.m,):
            raise ValueError(
                f"regressor needs x of shape ({self.n},) and u of shape ({self.m},); "
                f"got {x.shape} and {u.shape}"
            )
        parts = [
            kron_power(x, i + 1)[np.asarray(c, int)]
            for i, c in enumerate(self.a_columns)
        ]
        parts += [
            input_kron(u, x, i)[np.asarray(c, int)]
            for i, c in enumerate(self.b_columns)
        ]
        return jnp.concatenate(parts)

    def regressors(
        self, states: Real[ArrayLike, "Ns n"], inputs: Real[ArrayLike, "N m"]
    ) -> Float[Array, "N n_params"]:
        """Regressors of a dataset: ``psi_k`` from ``(X_k, U_k)``, ``k = 0..N-1``.

        **Arguments:** `states` `(N+1, n)` (or `(N, n)`), `inputs` `(N, m)`.

        **Returns:** shape `(N, n_params)`; the targets are ``states[1:]``.
        """
        states, inputs = jnp.asarray(states), jnp.asarray(inputs)
        if (
            states.ndim != 2
            or inputs.ndim != 2
            or states.shape[0]
            not in (
                inputs.shape[0],
                inputs.shape[0] + 1,
            )
        ):
            raise ValueError(
                "regressors needs states (N+1, n) or (N, n) and inputs (N, m); got "
                f"{states.shape} and {inputs.shape}"
            )
        return _regressors(self, states, inputs)

    def to_model(self, theta: Real[ArrayLike, "n_params n"]) -> PolynomialModel:
        """Scatter ``theta`` `(n_params, n)` into the matrices of a `PolynomialModel`;
        coefficients that are not free are zero."""
        theta = jnp.asarray(theta)
        if theta.shape != (self.n_params, self.n):
            raise ValueError(
                f"theta must have shape ({self.n_params}, {self.n}), got {theta.shape}"
            )
        return _scatter(self, theta)

    def from_model(self, model: PolynomialModel) -> Float[Array, "n_params n"]:
        """Gather the free coefficients of `model` into theta `(n_params, n)`."""
        if len(model.A) < len(self.a_columns) or len(model.B) < len(self.b_columns):
            raise ValueError("the model has lower degrees than the structure")
        return _gather(self, model)

    def column_names(
        self,
        state_names: Sequence[str] = ("x1", "Ω1", "x2", "Ω2"),
        input_names: Sequence[str] = ("u1", "u2"),
    ) -> list[str]:
        """A name per regressor column, e.g. ``"x1·x2"`` or ``"u2·Ω1"``."""
        if len(state_names) != self.n or len(input_names) != self.m:
            state_names = [f"x{i + 1}" for i in range(self.n)]
            input_names = [f"u{j + 1}" for j in range(self.m)]
        names = []
        for i, cols in enumerate(self.a_columns):
            for c in cols:
                idx = np.unravel_index(c, (self.n,) * (i + 1))
                names.append("·".join(state_names[k] for k in idx))
        for i, cols in enumerate(self.b_columns):
            for c in cols:
                j, rest = divmod(c, self.n**i)
                idx = np.unravel_index(rest, (self.n,) * i) if i else ()
                names.append("·".join([input_names[j]] + [state_names[k] for k in idx]))
        return names


# The work of the methods above, after their checks, as compiled programs: eager
# calls (scripts, notebooks) then compile once per structure and shape instead of
# running, and compiling, every small operation. Module functions rather than
# jitted methods, so that the methods stay plain (`jax.jit(structure.to_model)`
# works, `help` shows their docstrings).
@eqx.filter_jit
def _regressors(structure: Structure, states, inputs):
    return jax.vmap(structure.regressor)(states[: inputs.shape[0]], inputs)


@eqx.filter_jit
def _scatter(structure: Structure, theta) -> PolynomialModel:
    n, m = structure.n, structure.m
    mats, row = [], 0
    for size, cols in [(n ** (i + 1), c) for i, c in enumerate(structure.a_columns)] + [
        (m * n**i, c) for i, c in enumerate(structure.b_columns)
    ]:
        block = jnp.zeros((n, size), theta.dtype)
        block = block.at[:, np.asarray(cols, int)].set(theta[row : row + len(cols)].T)
        mats.append(block)
        row += len(cols)
    p = len(structure.a_columns)
    b = mats[p:] if structure.b_columns else [jnp.zeros((n, m), theta.dtype)]
    return PolynomialModel(tuple(mats[:p]), tuple(b))


@eqx.filter_jit
def _gather(structure: Structure, model: PolynomialModel):
    parts = [
        model.A[i][:, np.asarray(c, int)].T for i, c in enumerate(structure.a_columns)
    ]
    parts += [
        model.B[i][:, np.asarray(c, int)].T for i, c in enumerate(structure.b_columns)
    ]
    return jnp.concatenate(parts, axis=0)
