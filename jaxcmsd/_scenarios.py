"""Batches of closed-loop scenarios: initial states and, optionally, one plant per
initial state, for Monte-Carlo sweeps and for the training and held-out sets of
`jaxcmsd.tune_qr`."""

import equinox as eqx
import jax
import jax.numpy as jnp

from ._model import PolynomialModel
from ._plant import _FIELDS, CMSDParams


def _plant_batched(plant) -> bool:
    if isinstance(plant, CMSDParams):
        ndims = {jnp.ndim(getattr(plant, f)) for f in _FIELDS}
        if ndims - {0, 1} or len(ndims) > 1:
            raise ValueError(
                "plant: every CMSDParams field must be a scalar (one plant for all "
                "scenarios) or, for one plant per scenario, all of shape (B,); got "
                f"{ {f: jnp.shape(getattr(plant, f)) for f in _FIELDS} }"
            )
        return ndims == {1}
    if isinstance(plant, PolynomialModel):
        return plant.A[0].ndim == 3
    raise ValueError(
        f"plant must be a CMSDParams (the true plant) or a PolynomialModel, got "
        f"{type(plant).__name__}"
    )


def _plant_n(plant) -> int:
    return 4 if isinstance(plant, CMSDParams) else plant.A[0].shape[-2]


class Scenarios(eqx.Module):
    """A batch of `B` closed-loop scenarios.

    **Fields:**

    - `x0s`: initial states, shape `(B, n)`.
    - `plant`: a [`jaxcmsd.CMSDParams`][] (the true plant, eq. (21)) or a
      [`jaxcmsd.PolynomialModel`][] (an identified model, eq. (1)-(3)), either one for
      every scenario (scalar fields / unbatched matrices) or one per scenario (every
      field of shape `(B,)`, or model matrices with a leading axis `B`).
    - `per_scenario_plant`: whether `plant` is batched (static, inferred).

    **Raises:** `ValueError` if the shapes do not fit.
    """

    x0s: jnp.ndarray
    plant: CMSDParams | PolynomialModel
    per_scenario_plant: bool = eqx.field(static=True)

    def __init__(self, x0s, plant):
        x0s = jnp.asarray(x0s)
        batched = _plant_batched(plant)
        n = _plant_n(plant)
        if x0s.ndim != 2 or x0s.shape[1] != n:
            raise ValueError(f"x0s must have shape (B, {n}), got {x0s.shape}")
        if isinstance(plant, CMSDParams):
            plant = jax.tree.map(jnp.asarray, plant)
        if batched:
            sizes = {leaf.shape[0] for leaf in jax.tree.leaves(plant)}
            if sizes != {x0s.shape[0]}:
                raise ValueError(
                    f"a per-scenario plant must have leading axis B = {x0s.shape[0]} "
                    f"(that of x0s), got {sorted(sizes)}"
                )
        self.x0s, self.plant, self.per_scenario_plant = x0s, plant, batched

    @property
    def size(self) -> int:
        return self.x0s.shape[0]

    def __getitem__(self, index) -> "Scenarios":
        """A sub-batch (`index` a slice or an integer array)."""
        plant = (
            jax.tree.map(lambda p: p[index], self.plant)
            if self.per_scenario_plant
            else self.plant
        )
        return Scenarios(self.x0s[index], plant)


def _displacements(x1, x2):
    """States ``(x1, 0, x2, 0)`` (the masses displaced, at rest)."""
    zeros = jnp.zeros_like(x1)
    return jnp.stack([x1, zeros, x2, zeros], axis=-1)


def initial_state_grid(extent: float, n_grid: int, dtype=None):
    """Initial displacements ``(x1, 0, x2, 0)`` at rest on an `n_grid` x `n_grid`
    grid over ``[-extent, extent]^2`` (``x1`` varies along rows).

    **Returns:** shape `(n_grid**2, 4)`.
    """
    if not isinstance(n_grid, int) or n_grid < 1:
        raise ValueError(f"n_grid must be a positive int, got {n_grid!r}")
    if not extent > 0:
        raise ValueError(f"extent must be positive, got {extent}")
    g = jnp.linspace(-extent, extent, n_grid, dtype=dtype)
    x1, x2 = jnp.meshgrid(g, g, indexing="ij")
    return _displacements(x1.ravel(), x2.ravel())


def sample_initial_states(key, n: int, extent: float = 2.0, dtype=None):
    """`n` initial displacements ``(x1, 0, x2, 0)`` at rest, ``x1, x2`` uniform in
    ``[-extent, extent]`` (the tuning study's ``+-2 m``).

    **Returns:** shape `(n, 4)`.
    """
    if not isinstance(n, int) or n < 1:
        raise ValueError(f"n must be a positive int, got {n!r}")
    if not extent > 0:
        raise ValueError(f"extent must be positive, got {extent}")
    x = jax.random.uniform(key, (n, 2), dtype or float, -extent, extent)
    return _displacements(x[:, 0], x[:, 1])


def sample_params(
    key,
    n: int,
    nominal: CMSDParams,
    spread: float = 0.2,
    fields=("m1", "m2", "k1", "k2"),
) -> CMSDParams:
    """`n` plants whose `fields` are the nominal values times independent uniform
    factors in ``[1 - spread, 1 + spread]`` (default: +-20 % on both masses and both
    linear spring constants); the other fields stay nominal.

    **Returns:** a `CMSDParams` with every field of shape `(n,)`, for
    `Scenarios(x0s, plant)`.
    """
    unknown = set(fields) - set(_FIELDS)
    if unknown:
        raise ValueError(f"fields: unknown CMSDParams fields {sorted(unknown)}")
    if not 0 <= spread < 1:
        raise ValueError(f"spread must be in [0, 1), got {spread}")
    keys = dict(zip(fields, jax.random.split(key, len(fields))))
    out = {}
    for f in _FIELDS:
        value = jnp.asarray(getattr(nominal, f))
        if f in keys:
            u = jax.random.uniform(keys[f], (n,), value.dtype, 1 - spread, 1 + spread)
            out[f] = value * u
        else:
            out[f] = jnp.broadcast_to(value, (n,))
    return CMSDParams(**out)
