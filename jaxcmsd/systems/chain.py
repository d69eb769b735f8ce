"""A chain of N masses joined by linear and cubic springs."""

from collections.abc import Iterable

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, Real

from .._custom_types import ScalarLike
from .._system import AbstractSystem


class MassSpringChain(AbstractSystem):
    """N masses in a line; spring ``j`` joins mass ``j-1`` (the wall for ``j = 0``) to
    mass ``j``, each mass has its own damper to ground, and a force acts on each mass
    in `forced`.

    With ``e_j = x_j - x_{j-1}`` (``x_{-1} = 0``), spring ``j`` pulls its masses
    together with ``k_j e_j - mu_j e_j^3`` and

        m_j x_j'' = -d_j x_j' - (k_j e_j - mu_j e_j^3) + (k_{j+1} e_{j+1} - mu_{j+1}
                    e_{j+1}^3) + u_j

    (the last mass has no spring to its right). ``mu > 0`` softens, as the CMSD's
    springs of eq. (21) do, and ``mu < 0`` hardens; for ``N = 2`` with the CMSD's
    parameters this is eq. (21) exactly (tested).

    State ``(x_0, v_0, x_1, v_1, ...)`` (``2N``), inputs the forces on the masses in
    `forced`, in that order.

    **Arguments / fields:** `n_masses` ``N`` (static); `masses`, `stiffness`,
    `cubic`, `damping`: scalars or shape `(N,)` (broadcast to `(N,)`); `forced`:
    indices of the forced masses (static tuple; default every mass).
    """

    masses: Float[Array, "*batch N"]
    stiffness: Float[Array, "*batch N"]
    cubic: Float[Array, "*batch N"]
    damping: Float[Array, "*batch N"]
    n_masses: int = eqx.field(static=True)
    forced: tuple[int, ...] = eqx.field(static=True)

    def __init__(
        self,
        n_masses: int,
        masses: ScalarLike | Real[ArrayLike, " N"] = 1.0,
        stiffness: ScalarLike | Real[ArrayLike, " N"] = 1.0,
        cubic: ScalarLike | Real[ArrayLike, " N"] = 0.0,
        damping: ScalarLike | Real[ArrayLike, " N"] = 0.1,
        forced: Iterable[int] | None = None,
    ):
        if not isinstance(n_masses, int) or isinstance(n_masses, bool) or n_masses < 1:
            raise ValueError(f"n_masses must be a positive int, got {n_masses!r}")
        self.n_masses = n_masses
        for name, value in (
            ("masses", masses),
            ("stiffness", stiffness),
            ("cubic", cubic),
            ("damping", damping),
        ):
            value = jnp.asarray(value)
            if not jnp.issubdtype(value.dtype, jnp.floating):
                value = value.astype(float)  # the default float; float32 is kept
            if value.shape not in ((), (n_masses,)):
                raise ValueError(
                    f"MassSpringChain: {name} must be a scalar or of shape "
                    f"({n_masses},), got {value.shape}"
                )
            setattr(self, name, jnp.broadcast_to(value, (n_masses,)))
        forced = tuple(range(n_masses)) if forced is None else tuple(forced)
        if (
            not forced
            or any(not isinstance(i, int) or not 0 <= i < n_masses for i in forced)
            or len(set(forced)) != len(forced)
        ):
            raise ValueError(
                f"forced must be distinct mass indices in [0, {n_masses}), got {forced}"
            )
        self.forced = forced

    @property
    def n_states(self) -> int:
        return 2 * self.n_masses

    @property
    def n_inputs(self) -> int:
        return len(self.forced)

    @property
    def state_names(self) -> tuple[str, ...]:
        return tuple(f"{s}{j + 1}" for j in range(self.n_masses) for s in ("x", "v"))

    @property
    def input_names(self) -> tuple[str, ...]:
        return tuple(f"u{j + 1}" for j in self.forced)

    def check(self) -> "MassSpringChain":
        masses = eqx.error_if(
            self.masses,
            ~jnp.all(self.masses > 0),
            "MassSpringChain: masses must be positive and finite",
        )
        return eqx.tree_at(lambda s: s.masses, super().check(), masses)

    def vector_field(
        self, t: ScalarLike, x: Real[ArrayLike, " n"], u: Real[ArrayLike, " m"]
    ) -> Float[Array, " n"]:
        pos, vel = x[0::2], x[1::2]
        ext = pos - jnp.concatenate([jnp.zeros((1,), x.dtype), pos[:-1]])
        pull = self.stiffness * ext - self.cubic * ext**3
        right = jnp.concatenate([pull[1:], jnp.zeros((1,), x.dtype)])
        force = jnp.zeros_like(pos).at[jnp.asarray(self.forced)].set(u)
        acc = (-self.damping * vel - pull + right + force) / self.masses
        return jnp.stack([vel, acc], axis=-1).reshape(-1)
