"""Batches of closed-loop scenarios: initial states and, optionally, one plant per
initial state, for Monte-Carlo sweeps and for the training and held-out sets of
`jaxcmsd.tune_qr`. Any [`jaxcmsd.AbstractSystem`][] (or an identified
`jaxcmsd.PolynomialModel`) can be the plant."""

import equinox as eqx
import jax
import jax.numpy as jnp

from ._model import PolynomialModel
from ._system import AbstractSystem, get_param, replace_params


def plant_dims(plant) -> tuple[int, int]:
    if isinstance(plant, PolynomialModel):
        return plant.A[0].shape[-2], plant.B[0].shape[-1]
    if isinstance(plant, AbstractSystem):
        return plant.n_states, plant.n_inputs
    raise ValueError(
        "plant must be a jaxcmsd.AbstractSystem (a true plant, e.g. CMSDParams) or a "
        f"PolynomialModel (an identified model), got {type(plant).__name__}"
    )


def _plant_batched(plant, size: int) -> bool:
    """Whether `plant` is one plant per scenario (a leading axis `size` on every
    array leaf) rather than one plant for all."""
    if isinstance(plant, PolynomialModel):
        return plant.A[0].ndim == 3
    n, m = plant_dims(plant)
    x, u = jnp.zeros((n,)), jnp.zeros((m,))
    try:
        out = jax.eval_shape(lambda s: s.vector_field(0.0, x, u), plant)
        if out.shape == (n,):
            return False
    except Exception:  # e.g. batched parameters that do not broadcast
        pass
    shapes = [jnp.shape(leaf) for leaf in jax.tree.leaves(plant)]
    error = (
        f"plant: a {type(plant).__name__} whose vector field does not return shape "
        f"({n},) for one state must be one plant per scenario, with a leading axis "
        f"B = {size} (that of x0s) on every parameter; got parameter shapes {shapes}"
    )
    if not shapes or not all(s[:1] == (size,) for s in shapes):
        raise ValueError(error)
    try:
        out = jax.eval_shape(jax.vmap(lambda s: s.vector_field(0.0, x, u)), plant)
    except Exception as e:
        raise ValueError(f"{error} ({e})") from e
    if out.shape != (size, n):
        raise ValueError(error)
    return True


class Scenarios(eqx.Module):
    """A batch of `B` closed-loop scenarios.

    **Fields:**

    - `x0s`: initial states, shape `(B, n)`.
    - `plant`: any [`jaxcmsd.AbstractSystem`][] (a true plant) or a
      [`jaxcmsd.PolynomialModel`][] (an identified model, eq. (1)-(3)), either one for
      every scenario or one per scenario (every parameter with a leading axis `B`,
      e.g. from [`jaxcmsd.sample_params`][]; model matrices with a leading axis
      `B`).
    - `per_scenario_plant`: whether `plant` is batched (static, inferred: a system
      is one plant for all when its vector field returns shape `(n,)` for one state).

    **Raises:** `ValueError` if the shapes do not fit.
    """

    x0s: jnp.ndarray
    plant: AbstractSystem | PolynomialModel
    per_scenario_plant: bool = eqx.field(static=True)

    def __init__(self, x0s, plant):
        x0s = jnp.asarray(x0s)
        n, _ = plant_dims(plant)
        if x0s.ndim != 2 or x0s.shape[1] != n:
            raise ValueError(f"x0s must have shape (B, {n}), got {x0s.shape}")
        if isinstance(plant, AbstractSystem):
            # Parameters become arrays: new values never trigger a recompile.
            plant = jax.tree.map(jnp.asarray, plant)
        batched = _plant_batched(plant, x0s.shape[0])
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

    @property
    def n_states(self) -> int:
        return self.x0s.shape[1]

    def __getitem__(self, index) -> "Scenarios":
        """A sub-batch (`index` a slice or an integer array)."""
        plant = (
            jax.tree.map(lambda p: p[index], self.plant)
            if self.per_scenario_plant
            else self.plant
        )
        return Scenarios(self.x0s[index], plant)


def _check_coords(n_states, coords):
    if not isinstance(n_states, int) or n_states < 1:
        raise ValueError(f"n_states must be a positive int, got {n_states!r}")
    coords = tuple(coords)
    if (
        len(coords) != 2
        or len(set(coords)) != 2
        or any(not isinstance(c, int) or not 0 <= c < n_states for c in coords)
    ):
        raise ValueError(
            f"coords must be two distinct state indices in [0, {n_states}), got "
            f"{coords}"
        )
    return coords


def _embed(a, b, n_states, coords):
    """States that are zero except coordinates `coords`, which are `a` and `b`."""
    x = jnp.zeros((a.shape[0], n_states), a.dtype)
    return x.at[:, coords[0]].set(a).at[:, coords[1]].set(b)


def _check_extent(extent):
    if not extent > 0 or extent == float("inf"):
        raise ValueError(f"extent must be positive and finite, got {extent}")


def initial_state_grid(
    extent: float, n_grid: int, dtype=None, *, n_states: int = 4, coords=(0, 2)
):
    """Initial states on an `n_grid` x `n_grid` grid over ``[-extent, extent]^2`` in
    two state coordinates, the others zero (the first coordinate varies along rows).

    **Arguments:** `extent` > 0; `n_grid` >= 1; `dtype`; `n_states` the state
    dimension and `coords` the two coordinates of the grid (default the CMSD's
    displacements ``x1``, ``x2`` of ``(x1, Omega1, x2, Omega2)``: the masses
    displaced, at rest; for a system of your own pass ``n_states=system.n_states``
    and its coordinates).

    **Returns:** shape `(n_grid**2, n_states)`.
    """
    if not isinstance(n_grid, int) or n_grid < 1:
        raise ValueError(f"n_grid must be a positive int, got {n_grid!r}")
    _check_extent(extent)
    coords = _check_coords(n_states, coords)
    g = jnp.linspace(-extent, extent, n_grid, dtype=dtype)
    a, b = jnp.meshgrid(g, g, indexing="ij")
    return _embed(a.ravel(), b.ravel(), n_states, coords)


def sample_initial_states(
    key, n: int, extent: float = 2.0, dtype=None, *, n_states: int = 4, coords=(0, 2)
):
    """`n` initial states uniform in ``[-extent, extent]^2`` in two coordinates, the
    others zero (defaults as `initial_state_grid`: the CMSD's displacements, the
    tuning study's ``+-2 m``).

    **Returns:** shape `(n, n_states)`.
    """
    if not isinstance(n, int) or n < 1:
        raise ValueError(f"n must be a positive int, got {n!r}")
    _check_extent(extent)
    coords = _check_coords(n_states, coords)
    x = jax.random.uniform(key, (n, 2), dtype or float, -extent, extent)
    return _embed(x[:, 0], x[:, 1], n_states, coords)


def _floating_params(system) -> tuple[str, ...]:
    """The names (top-level fields) of a system's floating parameters."""
    names = []
    for name in system.__dataclass_fields__:
        value = getattr(system, name)
        if isinstance(value, float) or eqx.is_inexact_array(value):
            names.append(name)
    return tuple(names)


def sample_params(key, n: int, nominal: AbstractSystem, spread: float = 0.2,
                  fields=None) -> AbstractSystem:  # fmt: skip
    """`n` plants whose parameters `fields` are the nominal values times independent
    uniform factors in ``[1 - spread, 1 + spread]`` (one factor per array element);
    the other parameters stay nominal.

    **Arguments:** `key`; `n` >= 1; `nominal` any [`jaxcmsd.AbstractSystem`][];
    `spread` in ``[0, 1)``; `fields`: parameter names (fields, or dotted paths such as
    ``"params.k"`` into an `ODESystem`'s parameters), default every floating field.

    **Returns:** a system of the same type with every parameter given a leading axis
    `n`, for `Scenarios(x0s, plant)`.

    **Raises:** `ValueError` for an unknown parameter or a `spread` out of range.
    """
    if not isinstance(nominal, AbstractSystem):
        raise ValueError(
            f"nominal must be a jaxcmsd.AbstractSystem, got {type(nominal).__name__}"
        )
    if not isinstance(n, int) or n < 1:
        raise ValueError(f"n must be a positive int, got {n!r}")
    if not 0 <= spread < 1:
        raise ValueError(f"spread must be in [0, 1), got {spread}")
    fields = _floating_params(nominal) if fields is None else tuple(fields)
    values = {f: jnp.asarray(get_param(nominal, f)) for f in fields}
    for f, v in values.items():
        if not jnp.issubdtype(v.dtype, jnp.floating):
            raise ValueError(f"fields: parameter {f!r} is not floating ({v.dtype})")
    keys = dict(zip(fields, jax.random.split(key, max(len(fields), 1))))
    perturbed = {
        f: v
        * jax.random.uniform(keys[f], (n, *v.shape), v.dtype, 1 - spread, 1 + spread)
        for f, v in values.items()
    }

    def batch(p):
        p = jnp.asarray(p)
        return jnp.broadcast_to(p, (n, *p.shape))

    return replace_params(jax.tree.map(batch, nominal), perturbed)
