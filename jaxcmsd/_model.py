"""The discrete polynomial state-space model of eq. (1)-(3):

X_{k+1} = sum_{i>=1} A_i X_k^[i] + sum_{i>=0} B_i (I_m (x) X_k^[i]) U_k
"""

from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, ArrayLike, Float, Real

from . import _status as st
from ._custom_types import (
    IntScalar,
    ScalarLike,
    all_finite,
    escape_radius_checked,
    is_concrete,
)
from ._kron import input_kron, kron_power


class PolynomialModel(eqx.Module):
    """A Kronecker-power polynomial model, eq. (1)-(3) (eq. (22) for the paper's CMSD).

    **Fields:**

    - `A`: tuple ``(A_1, ..., A_p)``, ``A_i`` of shape `(n, n^i)`.
    - `B`: tuple ``(B_0, ..., B_q)``, ``B_i`` of shape `(n, m n^i)`; column
      ``j n^i + l`` of ``B_i`` multiplies ``u_{j+1} (X^[i])_l``.

    All arrays are leaves: a model is differentiable and a batch of models (leading
    axis on every matrix) can be vmapped.

    **Raises:** `ValueError` if the shapes do not fit these rules, or if a
    coefficient given as a concrete array is not finite. (Traced coefficients, e.g.
    an estimate inside `jaxcmsd.identify` with `throw=False`, are not checked here:
    what is done with the model flags them, `simulate` by a status and
    `jaxcmsd.LQRDesign` by a failed design.)
    """

    A: tuple[Float[Array, "*batch n _"], ...]
    B: tuple[Float[Array, "*batch n _"], ...]

    def __init__(
        self, A: Sequence[Real[ArrayLike, "n _"]], B: Sequence[Real[ArrayLike, "n _"]]
    ):
        raw = {"A": tuple(A), "B": tuple(B)}
        A = tuple(jnp.asarray(a) for a in raw["A"])
        B = tuple(jnp.asarray(b) for b in raw["B"])
        if not B:
            raise ValueError("B must hold at least B_0, shape (n, m)")
        if B[0].ndim != 2:
            raise ValueError(f"B_0 must have shape (n, m), got {B[0].shape}")
        n, m = B[0].shape
        if n < 1:
            raise ValueError(
                f"B_0 must have shape (n, m) with n >= 1, got {B[0].shape}"
            )
        for i, a in enumerate(A, start=1):
            if a.shape != (n, n**i):
                raise ValueError(f"A_{i} must have shape ({n}, {n**i}), got {a.shape}")
        for i, b in enumerate(B):
            if b.shape != (n, m * n**i):
                raise ValueError(
                    f"B_{i} must have shape ({n}, {m * n**i}), got {b.shape}"
                )
        for name, mats in raw.items():
            for i, c in enumerate(mats, start=1 if name == "A" else 0):
                if is_concrete(c):
                    all_finite(c, f"PolynomialModel: {name}_{i}")
        self.A, self.B = A, B

    @property
    def n(self) -> int:
        return self.B[0].shape[-2]

    @property
    def m(self) -> int:
        return self.B[0].shape[-1]

    def step(
        self, x: Real[ArrayLike, " n"], u: Real[ArrayLike, " m"]
    ) -> Float[Array, " n"]:
        """One step of eq. (1): ``X_{k+1}`` from `x` `(n,)` and `u` `(m,)`."""
        x, u = jnp.asarray(x), jnp.asarray(u)
        if x.shape != (self.n,) or u.shape != (self.m,):
            raise ValueError(
                f"step needs x of shape ({self.n},) and u of shape ({self.m},); got "
                f"{x.shape} and {u.shape}"
            )
        out = sum(a @ kron_power(x, i) for i, a in enumerate(self.A, start=1))
        return out + sum(b @ input_kron(u, x, i) for i, b in enumerate(self.B))

    def predict(
        self, states: Real[ArrayLike, "Ns n"], inputs: Real[ArrayLike, "N m"]
    ) -> Float[Array, "N n"]:
        """One-step-ahead prediction ``X_hat_{k+1} = f(X_k, U_k)`` from measured states.

        **Arguments:** `states` `(N+1, n)` (or `(N, n)`), `inputs` `(N, m)`.

        **Returns:** shape `(N, n)`, to compare with ``states[1:]``.
        """
        states, inputs = jnp.asarray(states), jnp.asarray(inputs)
        if inputs.ndim != 2 or states.ndim != 2 or states.shape[0] < inputs.shape[0]:
            raise ValueError(
                f"predict needs states (N+1, n) and inputs (N, m); got {states.shape} "
                f"and {inputs.shape}"
            )
        return jax.vmap(self.step)(states[: inputs.shape[0]], inputs)

    def simulate(
        self,
        x0: Real[ArrayLike, " n"],
        inputs: Real[ArrayLike, "N m"],
        *,
        escape_radius: ScalarLike = st.ESCAPE_RADIUS,
        return_status: bool = False,
    ) -> Float[Array, "N+1 n"] | tuple[Float[Array, "N+1 n"], IntScalar]:
        """Free-run simulation: iterate eq. (1) from `x0` (`lax.scan`).

        **Arguments:**

        - `x0`: shape `(n,)`; `inputs`: shape `(N, m)`.
        - `escape_radius`: a run with ``max |x_i| > escape_radius`` has diverged; a
          scalar ``> 0`` (`inf`: no escape check, only the non-finite one).
        - `return_status`: as in [`jaxcmsd.simulate_plant`][]: if `True` return
          `(states, status)` with the states held at the last good sample after a
          failure (`ESCAPED` or `NONFINITE`); if `False` raise on failure.

        **Returns:** shape `(N+1, n)` (and the status).
        """
        x0, inputs = jnp.asarray(x0), jnp.asarray(inputs)
        if x0.shape != (self.n,) or inputs.ndim != 2 or inputs.shape[1] != self.m:
            raise ValueError(
                f"simulate needs x0 ({self.n},) and inputs (N, {self.m}); got "
                f"{x0.shape} and {inputs.shape}"
            )
        escape_radius = escape_radius_checked(escape_radius, "PolynomialModel.simulate")

        def step(x, u):
            y = self.step(x, u)
            return y, st.bounded_status(y, escape_radius)

        def body(carry, u):
            x, code = carry
            x, _, code = st.held_step(step, x, u, code)
            return (x, code), x

        init = (x0, jnp.asarray(st.SUCCESS, jnp.int32))
        (_, code), xs = lax.scan(body, init, inputs)
        states = jnp.concatenate([x0[None], xs])
        if return_status:
            return states, code
        return st.raise_on_failure(states, code, "PolynomialModel.simulate")
