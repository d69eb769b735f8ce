"""A damped pendulum with a torque input."""

from typing import ClassVar

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, Real

from .._custom_types import ParamLike, ScalarLike
from .._system import AbstractSystem


class Pendulum(AbstractSystem):
    """``m l^2 theta'' = -b theta' - m g l sin(theta) + tau``, state
    ``(theta, theta')`` with ``theta = 0`` hanging down, input ``(tau,)``.

    Not polynomial: a Kronecker model can only approximate ``sin(theta)``, so
    identified models and the gains designed on them are accurate near the origin
    only: a degree-3 model with ``B_1`` (`Structure.unique(2, 1, 3, 1)`) fitted to
    multisine torques is nearly exact for small swings, worse for large ones, and
    for swings near the inverted position its free run escapes
    (`tests/test_pipeline.py` checks this trend; `benchmarks/README.md` has the
    figures).

    **Fields** (scalars): `m` mass (> 0), `l` length (> 0), `g` gravity, `b`
    viscous damping.
    """

    m: ParamLike = 1.0
    l: ParamLike = 1.0  # noqa: E741 - the pendulum's length
    g: ParamLike = 9.81
    b: ParamLike = 0.5

    n_states: ClassVar[int] = 2
    n_inputs: ClassVar[int] = 1
    state_names: ClassVar[tuple[str, ...]] = ("theta", "omega")
    input_names: ClassVar[tuple[str, ...]] = ("tau",)

    def vector_field(
        self, t: ScalarLike, x: Real[ArrayLike, "2"], u: Real[ArrayLike, "1"]
    ) -> Float[Array, "2"]:
        inertia = self.m * self.l**2
        torque = u[0] - self.b * x[1] - self.m * self.g * self.l * jnp.sin(x[0])
        return jnp.stack([x[1], torque / inertia])
