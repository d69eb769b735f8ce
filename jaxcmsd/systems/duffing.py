"""The Duffing oscillator: one mass, linear and cubic stiffness, damping, a force."""

from typing import ClassVar

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, Real

from .._custom_types import ParamLike, ScalarLike
from .._system import AbstractSystem


class Duffing(AbstractSystem):
    """``m x'' + c x' + k x + alpha x^3 = gain u + offset``, state ``(x, x')``,
    input ``(u,)``.

    `alpha > 0` hardens the spring (bounded free motion for any energy); `alpha < 0`
    softens it: the restoring force vanishes at ``|x| = sqrt(-k / alpha)`` and beyond
    it the mass runs away, like the CMSD's springs.

    **Fields** (scalars): `m` mass (> 0), `c` damping, `k` linear stiffness,
    `alpha` cubic stiffness, `gain` of the input (default 1) and a constant force
    `offset` (default 0): a measured rig's actuator gain and bias (the Silverbox
    benchmark). Only ratios to the mass are determined by data whose only
    excitation is the input: fix `m` or `gain` when fitting the others
    (`jaxcmsd.parameter_identifiability` shows it).
    """

    m: ParamLike = 1.0
    c: ParamLike = 0.2
    k: ParamLike = 1.0
    alpha: ParamLike = 0.5
    gain: ParamLike = 1.0
    offset: ParamLike = 0.0

    n_states: ClassVar[int] = 2
    n_inputs: ClassVar[int] = 1
    state_names: ClassVar[tuple[str, ...]] = ("x", "v")
    input_names: ClassVar[tuple[str, ...]] = ("u",)

    def vector_field(
        self, t: ScalarLike, x: Real[ArrayLike, "2"], u: Real[ArrayLike, "1"]
    ) -> Float[Array, "2"]:
        drive = self.gain * u[0] + self.offset
        force = drive - self.c * x[1] - self.k * x[0] - self.alpha * x[0] ** 3
        return jnp.stack([x[1], force / self.m])
