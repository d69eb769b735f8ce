"""The polynomial closed loop as one map, for large Monte-Carlo sweeps on a model.

Under ``U = -sum_j K_j X^[j]`` the model's closed loop is itself polynomial,
``X+ = sum_p C_p X^[p]`` (eq. (13); `closed_loop_coefficients`). `PolynomialClosedLoop`
stores the ``C_p`` (and the input's ``K_j``) on the *unique* monomials, so one step
costs ``2 n F`` flops for ``F`` distinct monomials instead of the ``n^p``-column
products of the model and the controller; and `rollout_batch` runs a batch of initial
states *state-major* (`(n, B)` arrays) in cache-sized chunks, with the whole step
written as elementwise arithmetic that XLA fuses into a single loop. On CPU this is
several times faster than `jax.vmap(rollout_model)` (`benchmarks/control.py` measures
both); the result is the same closed loop (tested against `rollout_model`).

Only unsaturated feedback has this polynomial form; with input limits use
`rollout_model`.
"""

import functools
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, ArrayLike, Float, Int, Real

from . import _status as st
from ._custom_types import ScalarLike, escape_radius_checked
from ._gains import closed_loop_coefficients
from ._kron import monomials, unique_to_kron
from ._model import PolynomialModel
from ._rollout import check_steps, check_weights


class BatchRollout(eqx.Module):
    """Summary of a batch of closed-loop runs (no trajectories: a sweep of 10^5 runs
    would not fit in memory).

    **Fields:** `final_states` `(B, n)` (held at the last good sample after a
    failure); `cost` `(B,)`, ``sum_{k<N} X_k^T Q X_k + U_k^T R U_k``; `status` `(B,)`,
    as `Rollout.status` (`0` converged, `1` escaped, `3` non-finite, `4` not
    converged).
    """

    final_states: Float[Array, "B n"]
    cost: Float[Array, " B"]
    status: Int[Array, " B"]


def _unique(c, n: int, p: int):
    return c @ jnp.asarray(unique_to_kron(n, p), c.dtype)


class PolynomialClosedLoop(eqx.Module):
    """``X+ = sum_p C_p X^[p]``, ``U = -sum_j K_j X^[j]``, both on unique monomials.

    **Fields:** `state_coefficients` `(n, F)` and `input_coefficients` `(m, F_r)`
    (the monomials up to the controller's degree r), the columns ordered by degree and
    then as `jaxcmsd.monomials`; `degree`, the highest power of the closed loop
    (static).

    Build it with `PolynomialClosedLoop.from_design(model, gains)`.
    """

    state_coefficients: Float[Array, "n F"]
    input_coefficients: Float[Array, "m Fr"]
    degree: int = eqx.field(static=True)

    @classmethod
    def from_design(
        cls, model: PolynomialModel, gains: Sequence[Real[ArrayLike, "m _"]]
    ) -> "PolynomialClosedLoop":
        """From a [`jaxcmsd.PolynomialModel`][] and gains ``(K_1, ..., K_r)``."""
        coeffs = closed_loop_coefficients(model, gains)
        n = model.n
        degree = len(coeffs)
        state = jnp.concatenate(
            [_unique(c, n, p) for p, c in enumerate(coeffs, 1)], axis=1
        )
        dtype = state.dtype
        inputs = [-_unique(jnp.asarray(k, dtype), n, j) for j, k in enumerate(gains, 1)]
        return cls(state, jnp.concatenate(inputs, axis=1), degree)

    @property
    def n(self) -> int:
        """The state dimension."""
        return self.state_coefficients.shape[0]

    def _features(self, x):
        """The distinct monomials of degrees 1..degree of the state rows `x` (a
        sequence of n arrays of the batch shape), as a list."""
        n = self.n
        values = {(i,): x[i] for i in range(n)}
        feats = list(x)
        for p in range(2, self.degree + 1):
            for mono in monomials(n, p):
                v = values[mono[:-1]] * x[mono[-1]]
                values[mono] = v
                feats.append(v)
        return feats

    @staticmethod
    def _apply(coeffs, feats):
        # Written out term by term, row by row, so that XLA fuses the whole step into
        # one loop over the batch (a (4, F) @ (F, B) dot would not be).
        return tuple(
            sum(coeffs[i, j] * f for j, f in enumerate(feats))
            for i in range(coeffs.shape[0])
        )

    def step(
        self, x: Real[ArrayLike, "n ..."]
    ) -> tuple[Float[Array, "n ..."], Float[Array, "m ..."]]:
        """One closed-loop step: ``(X+, U)`` for `x` of shape `(n,)` (or `(n, B)`,
        state-major)."""
        feats = self._features(tuple(x[i] for i in range(self.n)))
        return (
            jnp.stack(self._apply(self.state_coefficients, feats)),
            jnp.stack(self._input(feats)),
        )

    def _input(self, feats):
        coeffs = self.input_coefficients
        return self._apply(coeffs, feats[: coeffs.shape[1]])

    def rollout_batch(
        self,
        x0s: Real[ArrayLike, "B n"],
        n_steps: int,
        *,
        Q: Real[ArrayLike, "n n"] | None = None,
        R: Real[ArrayLike, "m m"] | None = None,
        tol: float = 1e-3,
        escape_radius: ScalarLike = st.ESCAPE_RADIUS,
        chunk_size: int = 4096,
    ) -> BatchRollout:
        """Run every initial state of `x0s` `(B, n)` for `n_steps` steps.

        The batch is processed in chunks of `chunk_size` states (`lax.map`), each
        chunk state-major. Statuses and costs follow `rollout_model`, which this
        equals to rounding. jit- and grad-able.

        **Returns:** a `BatchRollout`.
        """
        x0s = jnp.asarray(x0s)
        n = self.n
        if x0s.ndim != 2 or x0s.shape[1] != n:
            raise ValueError(f"x0s must have shape (B, {n}), got {x0s.shape}")
        check_steps(n_steps)
        escape_radius = escape_radius_checked(escape_radius, "rollout_batch")
        dtype = jnp.result_type(float, x0s, self.state_coefficients)
        m = self.input_coefficients.shape[0]
        q, r = check_weights(Q, R, n, m, dtype)
        loop = jax.tree.map(lambda a: jnp.asarray(a, dtype), self)
        batch = x0s.shape[0]
        chunk = int(min(chunk_size, batch))
        pad = -batch % chunk
        x0s = jnp.concatenate([x0s.astype(dtype), jnp.zeros((pad, n), dtype)])

        def run_chunk(x0):
            def body(carry, _):
                x, code, cost = carry
                feats = loop._features(x)
                y = loop._apply(loop.state_coefficients, feats)
                u = loop._input(feats)
                alive = code == st.SUCCESS
                u = tuple(jnp.where(alive, ui, 0.0) for ui in u)
                cost = cost + _quadratic(q, x) + _quadratic(r, u)
                # NaN and inf both make the maximum non-finite.
                big = functools.reduce(jnp.maximum, [jnp.abs(yi) for yi in y])
                new = jnp.where(
                    jnp.isfinite(big),
                    jnp.where(big > escape_radius, st.ESCAPED, st.SUCCESS),
                    st.NONFINITE,
                )
                code = jnp.where(alive, new, code).astype(jnp.int32)
                keep = code == st.SUCCESS
                x = tuple(jnp.where(keep, yi, xi) for yi, xi in zip(y, x))
                return (x, code, cost), None

            init = (
                tuple(x0[:, i] for i in range(n)),
                jnp.full(x0.shape[:1], st.SUCCESS, jnp.int32),
                jnp.zeros(x0.shape[:1], dtype),
            )
            (x, code, cost), _ = lax.scan(body, init, None, length=n_steps)
            x = jnp.stack(x, axis=1)
            unsettled = jnp.max(jnp.abs(x), axis=1) > tol
            code = jnp.where((code == st.SUCCESS) & unsettled, st.NOT_CONVERGED, code)
            return x, cost, code

        chunks = x0s.reshape(-1, chunk, n)
        xs, cost, code = lax.map(run_chunk, chunks)
        return BatchRollout(
            xs.reshape(-1, n)[:batch],
            cost.reshape(-1)[:batch],
            code.reshape(-1)[:batch],
        )


def _quadratic(w, v):
    """``v^T W v`` for `v` a sequence of k rows of the batch shape, written out for
    fusion (terms with a structurally zero weight are still computed: W is traced)."""
    k = len(v)
    return sum(w[i, j] * v[i] * v[j] for i in range(k) for j in range(k))
