"""The coupled mass-spring-damper (CMSD) plant of the paper: parameters and eq. (21).

State ``X = (x1, Omega1, x2, Omega2)`` (displacements and velocities of the two masses),
input ``U = (u1, u2)`` (a force on each mass). The continuous dynamics are eq. (21):

    m1 x1'' = -delta1 x1' - k1 x1 + mu1 x1^3 - k2 (x1 - x2) + mu2 (x1 - x2)^3 + u1
    m2 x2'' = -delta2 x2' - k2 (x2 - x1) + mu2 (x2 - x1)^3 + u2

The cubic terms carry a plus sign as printed, i.e. the springs *soften*: the restoring
force of spring 1 vanishes at |x1| = sqrt(k1/mu1) ~ 1.55 m and beyond it the mass runs
away in finite time. jaxcmsd keeps that sign (it is what the paper simulates).
"""

from typing import ClassVar, Literal

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, DTypeLike, Float, Real

from .._custom_types import ParamLike, ScalarLike, State, StateLike
from .._system import AbstractSystem

Convention = Literal["printed", "table3"]

_FIELDS = ("m1", "m2", "k1", "k2", "delta1", "delta2", "mu1", "mu2")


class CMSDParams(AbstractSystem):
    """The CMSD of eq. (21); the default parameters are the paper's Table I as printed.

    Every field is a pytree leaf, so a batch of plants is a `CMSDParams` whose fields
    are arrays with a leading batch axis (use `jax.vmap(..., in_axes=(0, ...))`), and
    gradients with respect to any parameter are available.

    **Mass convention (docs/ERRATA.md, note 4).** With Table I as printed
    (``m2 = 2``) the identified coefficients of the second mass are four times
    smaller than the paper's Table III (e.g. ``a41 ~ 0.005`` against the printed
    ``0.0196``). Table III is reproduced when the second equation of (21) is
    *multiplied* by ``m2`` instead of divided, which is the same as ``m2 = 0.5``.
    The default is the equations as printed; `CMSDParams.paper("table3")` gives the
    convention that reproduces Table III.

    **Fields** (all scalars, SI units): `m1`, `m2` masses (kg); `k1`, `k2` linear
    spring constants (N/m); `delta1`, `delta2` damping (N s/m); `mu1`, `mu2` cubic
    spring coefficients (N/m^3).
    """

    m1: ParamLike = 1.0
    m2: ParamLike = 2.0
    k1: ParamLike = 0.4
    k2: ParamLike = 1.0
    delta1: ParamLike = 0.1
    delta2: ParamLike = 0.2
    mu1: ParamLike = 1.0 / 6.0
    mu2: ParamLike = 0.1

    n_states: ClassVar[int] = 4
    n_inputs: ClassVar[int] = 2
    state_names: ClassVar[tuple[str, ...]] = ("x1", "Ω1", "x2", "Ω2")
    input_names: ClassVar[tuple[str, ...]] = ("u1", "u2")

    @classmethod
    def paper(cls, convention: Convention = "printed") -> "CMSDParams":
        """Table I in one of the two mass conventions (docs/ERRATA.md, note 4).

        **Arguments:**

        - `convention`: `"printed"` (eq. (21) and Table I as printed, ``m2 = 2``) or
          `"table3"` (the convention that reproduces the paper's Table III: the second
          equation multiplied by ``m2``, equivalently ``m2 = 0.5``).

        **Returns:** a `CMSDParams`.

        **Raises:** `ValueError` for any other convention.
        """
        if convention == "printed":
            return cls()
        if convention == "table3":
            return cls(m2=0.5)
        raise ValueError(
            f"convention must be 'printed' or 'table3', got {convention!r}"
        )

    def check(self) -> "CMSDParams":
        """Return `self` with a runtime check (`eqx.error_if`) that every field is
        finite and both masses are positive; works under `jit` and `vmap`."""
        out = {}
        for name in _FIELDS:
            value = jnp.asarray(getattr(self, name))
            value = eqx.error_if(
                value,
                ~jnp.isfinite(value),
                f"CMSDParams.{name} must be finite",
            )
            if name in ("m1", "m2"):
                value = eqx.error_if(
                    value, value <= 0, f"CMSDParams.{name} must be positive"
                )
            out[name] = value
        return CMSDParams(**out)

    def vector_field(
        self, t: ScalarLike, x: StateLike, u: Real[ArrayLike, "2"]
    ) -> State:
        """Eq. (21) in first-order form (the plant is autonomous: `t` is unused)."""
        return cmsd_vector_field(self, x, u)


def cmsd_vector_field(
    params: CMSDParams, x: StateLike, u: Real[ArrayLike, "2"]
) -> State:
    """Right-hand side of eq. (21) in first-order form, ``dX/dt = f(X, U)``.

    **Arguments:**

    - `params`: a `CMSDParams`.
    - `x`: state ``(x1, Omega1, x2, Omega2)``, shape `(4,)`.
    - `u`: input forces ``(u1, u2)``, shape `(2,)`.

    **Returns:** ``dX/dt``, shape `(4,)`. Differentiable in `x`, `u` and every field of
    `params`.
    """
    x1, v1, x2, v2 = x[0], x[1], x[2], x[3]
    d = x1 - x2
    p = params
    a1 = -p.delta1 * v1 - p.k1 * x1 + p.mu1 * x1**3 - p.k2 * d + p.mu2 * d**3 + u[0]
    a2 = -p.delta2 * v2 + p.k2 * d - p.mu2 * d**3 + u[1]
    # (v1, a1/m1, v2, a2/m2) as pairs (velocity, acceleration) interleaved, not as
    # a stack of four scalars: the same values, but under `vmap` XLA:CPU stored a
    # stack of scalars batch-minor and transposed it back at every solver stage
    # (docs/guides/precision-and-speed.md, "Fast vmapped loops on CPU").
    accelerations = jnp.stack([a1 / p.m1, a2 / p.m2])
    return jnp.stack([x[1::2], accelerations], axis=-1).reshape(4)


def linearised_plant(
    params: CMSDParams, dtype: DTypeLike | None = None
) -> tuple[Float[Array, "4 4"], Float[Array, "4 2"]]:
    """The continuous-time linearisation of eq. (21) at the origin, in closed form.

    **Arguments:**

    - `params`: a `CMSDParams`.
    - `dtype`: floating dtype of the result (default: JAX's default float).

    **Returns:** `(A, B)` of shapes `(4, 4)` and `(4, 2)` with
    ``dX/dt = A X + B U + O(|X|^3)`` (equal to `params.linearise()`, which
    differentiates eq. (21) instead; tested).
    """
    p = params
    zero = jnp.zeros((), dtype)
    a = (
        jnp.array(
            [
                [0.0, 1.0, 0.0, 0.0],
                [-(p.k1 + p.k2) / p.m1, -p.delta1 / p.m1, p.k2 / p.m1, 0.0],
                [0.0, 0.0, 0.0, 1.0],
                [p.k2 / p.m2, 0.0, -p.k2 / p.m2, -p.delta2 / p.m2],
            ]
        )
        + zero
    )
    b = jnp.array([[0.0, 0.0], [1.0 / p.m1, 0.0], [0.0, 0.0], [0.0, 1.0 / p.m2]]) + zero
    return a, b
