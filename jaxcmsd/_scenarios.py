"""Batches of closed-loop scenarios: initial states and, optionally, one plant per
initial state, for Monte-Carlo sweeps and for the training and held-out sets of
`jaxcmsd.tune_qr`. Any [`jaxcmsd.AbstractSystem`][] (or an identified
`jaxcmsd.PolynomialModel`) can be the plant."""

import dataclasses
from collections.abc import Mapping, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import DTypeLike
from jaxtyping import Array, ArrayLike, Float, PRNGKeyArray, Real

from ._custom_types import (
    ScalarLike,
    check_fits,
    checked,
    floating_dtype,
    is_concrete,
)
from ._model import PolynomialModel
from ._system import (
    AbstractSystem,
    as_parameters,
    batch_axes,
    get_param,
    replace_params,
)


def plant_dims(plant) -> tuple[int, int]:
    if isinstance(plant, PolynomialModel):
        return plant.A[0].shape[-2], plant.B[0].shape[-1]
    if isinstance(plant, AbstractSystem):
        return plant.n_states, plant.n_inputs
    raise ValueError(
        "plant must be a jaxcmsd.AbstractSystem (a true plant, e.g. CMSDParams) or a "
        f"PolynomialModel (an identified model), got {type(plant).__name__}"
    )


def map_batch(f, plant):
    """`f` applied to the batched leaves of a per-scenario plant (its floating
    arrays), the rest kept."""
    return jax.tree.map(lambda p: f(p) if eqx.is_inexact_array(p) else p, plant)


def _shape_ok(fn, plant, shape) -> bool:
    try:
        return jax.eval_shape(fn, plant).shape == shape
    except Exception:  # e.g. batched parameters that do not broadcast
        return False


def _plant_batched(plant, size: int, per_scenario_plant) -> bool:
    """Whether `plant` is one plant per scenario (a leading axis `size` on every
    floating parameter) or one plant for all; inferred where only one reading fits,
    an error where both do (or neither)."""
    if isinstance(plant, PolynomialModel):
        batched = plant.A[0].ndim == 3
        if per_scenario_plant is not None and per_scenario_plant != batched:
            raise ValueError(
                f"per_scenario_plant={per_scenario_plant}, but the model's A_1 has "
                f"shape {plant.A[0].shape}"
            )
        return batched
    n, m = plant_dims(plant)
    x, u = jnp.zeros((n,)), jnp.zeros((m,))
    shapes = [p.shape for p in jax.tree.leaves(plant) if eqx.is_inexact_array(p)]
    one = per_scenario_plant is not True and _shape_ok(
        lambda s: s.vector_field(0.0, x, u), plant, (n,)
    )
    many = (
        per_scenario_plant is not False
        and bool(shapes)
        and all(s[:1] == (size,) for s in shapes)
        and _shape_ok(
            lambda s: jax.vmap(
                lambda s: s.vector_field(0.0, x, u), in_axes=(batch_axes(s),)
            )(s),  # fmt: skip
            plant,
            (size, n),
        )
    )
    name = type(plant).__name__
    if one and many:
        raise ValueError(
            f"plant: this {name} can be read as one plant for all {size} scenarios or "
            f"as one plant per scenario (parameter shapes {shapes}); say which with "
            "Scenarios(x0s, plant, per_scenario_plant=True or False)"
        )
    if not (one or many):
        expected = {
            None: "one plant (its vector field returning shape "
            f"({n},) for one state) or one per scenario (a leading axis B = {size} on "
            "every floating parameter)",
            True: f"one plant per scenario (a leading axis B = {size} on every "
            "floating parameter)",
            False: f"one plant (its vector field returning shape ({n},) for one state)",
        }[per_scenario_plant]
        raise ValueError(
            f"plant: a {name} with parameter shapes {shapes} is not {expected}"
        )
    return many


class Scenarios(eqx.Module):
    """A batch of `B` closed-loop scenarios.

    **Arguments and fields:**

    - `x0s`: initial states, shape `(B, n)`.
    - `plant`: any [`jaxcmsd.AbstractSystem`][] (a true plant) or a
      [`jaxcmsd.PolynomialModel`][] (an identified model, eq. (1)-(3)), either one for
      every scenario or one per scenario (every floating parameter with a leading
      axis `B`, e.g. from [`jaxcmsd.sample_params`][]; model matrices with a leading
      axis `B`).
    - `per_scenario_plant`: whether `plant` is batched (static). Inferred when only
      one reading fits the shapes; where both do (e.g. a vector field that
      broadcasts, with `B` equal to a parameter's length), pass it.

    **Raises:** `ValueError` if the shapes do not fit, or fit both readings and
    `per_scenario_plant` is not given.
    """

    x0s: Real[Array, "B n"]
    plant: AbstractSystem | PolynomialModel
    per_scenario_plant: bool = eqx.field(static=True)

    def __init__(
        self,
        x0s: Real[ArrayLike, "B n"],
        plant: AbstractSystem | PolynomialModel,
        per_scenario_plant: bool | None = None,
    ):
        # Asked of the argument as given: inside a jit trace even jnp.asarray of a
        # closed-over array can give a tracer.
        raw, concrete = x0s, is_concrete(x0s)
        # A global array of several processes (sharded by `tune_qr` under
        # jax.distributed) cannot be read here; its rows were checked when the
        # caller's Scenarios was made.
        concrete = concrete and getattr(raw, "is_fully_addressable", True)
        x0s = jnp.asarray(x0s)
        n, _ = plant_dims(plant)
        if x0s.ndim != 2 or x0s.shape[1] != n:
            raise ValueError(f"x0s must have shape (B, {n}), got {x0s.shape}")
        if concrete:
            # Said here, naming the rows: inside the vmapped runs the same check
            # could only abort the whole batch without saying which member. In
            # NumPy: with JAX each new batch size compiled three small programs.
            # (Cast as `x0s` is: a value finite in float64 may be inf in float32.)
            with np.errstate(over="ignore", invalid="ignore"):
                cast = np.asarray(raw).astype(x0s.dtype)
            rows = ~np.all(np.isfinite(cast), axis=1)
            bad = np.nonzero(rows)[0]
            if bad.size:
                raise ValueError(
                    f"x0s is not finite in {bad.size} of {x0s.shape[0]} rows (the "
                    f"first: {bad[:5].tolist()})"
                )
        if per_scenario_plant is not None and not isinstance(per_scenario_plant, bool):
            raise ValueError(
                f"per_scenario_plant must be None, True or False, got "
                f"{per_scenario_plant!r}"
            )
        if isinstance(plant, AbstractSystem):
            plant = as_parameters(plant)  # new values never trigger a recompile
        batched = _plant_batched(plant, x0s.shape[0], per_scenario_plant)
        self.x0s, self.plant, self.per_scenario_plant = x0s, plant, batched

    @property
    def size(self) -> int:
        """The number of scenarios, `B`."""
        return self.x0s.shape[0]

    @property
    def n_states(self) -> int:
        """The state dimension, `n`."""
        return self.x0s.shape[1]

    def __getitem__(self, index) -> "Scenarios":
        """A sub-batch (`index` a slice or an integer array)."""
        plant = (
            map_batch(lambda p: p[index], self.plant)
            if self.per_scenario_plant
            else self.plant
        )
        return Scenarios(self.x0s[index], plant, self.per_scenario_plant)


def unchecked_scenarios(x0s, plant, per_scenario_plant: bool) -> Scenarios:
    """A `Scenarios` of parts of a checked one (a chunk, a block, a padded or
    sharded copy), made without `Scenarios`'s checks: its shapes, the reading of
    its plant and its rows were checked when that one was made, and checking them
    again (inside a trace: the plant's vector field evaluated once more) would
    find nothing new. Built as JAX unflattens a module (no `__init__`)."""
    scenarios = object.__new__(Scenarios)
    for name, value in (("x0s", x0s), ("plant", plant),
                        ("per_scenario_plant", per_scenario_plant)):  # fmt: skip
        object.__setattr__(scenarios, name, value)
    return scenarios


def unchecked_sub_batch(scenarios: Scenarios, index) -> Scenarios:
    """`scenarios[index]` for an `index` that selects a valid sub-batch (an integer
    array of indices into it), not checked again (`unchecked_scenarios`)."""
    plant = (
        map_batch(lambda p: p[index], scenarios.plant)
        if scenarios.per_scenario_plant
        else scenarios.plant
    )
    return unchecked_scenarios(
        scenarios.x0s[index], plant, scenarios.per_scenario_plant
    )


#: A box's half-width: a scalar, or one per coordinate.
Extent = ScalarLike | Real[ArrayLike, " k"] | Sequence[ScalarLike]


def _check_coords(n_states, coords):
    if not isinstance(n_states, int) or n_states < 1:
        raise ValueError(f"n_states must be a positive int, got {n_states!r}")
    coords = tuple(range(n_states)) if coords is None else tuple(coords)
    if (
        not coords
        or len(set(coords)) != len(coords)
        or any(not isinstance(c, int) or not 0 <= c < n_states for c in coords)
    ):
        raise ValueError(
            f"coords must be distinct state indices in [0, {n_states}), got {coords}"
        )
    return coords


def _embed(values, n_states, coords):
    """States `(P, n_states)` that are zero except `coords`, which are `values`
    `(P, len(coords))`."""
    x = jnp.zeros((values.shape[0], n_states), values.dtype)
    return x.at[:, jnp.asarray(coords)].set(values)


def _check_extent(extent, k: int):
    what = f"extent must be positive and finite, a scalar or one per coordinate ({k},)"
    if not is_concrete(extent):  # e.g. a tuple of tracers: one traced array
        extent = jnp.asarray(extent)
    if np.shape(extent) not in ((), (k,)):
        raise ValueError(f"{what}, got shape {np.shape(extent)}")
    # `checked`, not `bool(...)`: also under jit (a traced extent gets a run-time
    # check, a concrete one closed over is checked now).
    e = checked(extent, lambda e: ~jnp.all((e > 0) & jnp.isfinite(e)), what, float)
    return jnp.broadcast_to(e, (k,))


def _representable(extent, dtype):
    """`extent` in `dtype`, checked small enough that the box's width ``2 extent``
    is finite (``uniform(-e, e)`` and ``linspace(-e, e)`` compute it)."""
    big = float(jnp.finfo(dtype).max) / 4
    return checked(
        extent,
        lambda e: ~jnp.all(e.astype(float) <= big),
        f"extent must be at most {big:.3g} in {jnp.dtype(dtype).name} (the box's "
        "width must be finite)",
        dtype,
    )


def initial_state_grid(
    extent: Extent,
    n_grid: int,
    dtype: DTypeLike | None = None,
    *,
    n_states: int = 4,
    coords: Sequence[int] | None = (0, 2),
) -> Float[Array, "P n"]:
    """Initial states on a grid of `n_grid` points per coordinate over the box
    ``[-extent, extent]`` in the state coordinates `coords`, the others zero.

    **Arguments:** `extent` > 0 (a scalar, or one per coordinate); `n_grid` >= 1;
    `dtype`; `n_states` the state dimension; `coords` the gridded coordinates (any
    number; `None` for all). The defaults are the CMSD's displacements ``x1``,
    ``x2`` of ``(x1, Omega1, x2, Omega2)`` (the masses displaced, at rest): for a
    system of your own pass ``n_states=system.n_states`` and its coordinates.

    **Returns:** shape `(n_grid**k, n_states)` for `k` coordinates, the first
    coordinate varying slowest (``meshgrid(..., indexing="ij")`` order). A 1-point
    grid is the centre of the box, the origin.
    """
    if not isinstance(n_grid, int) or n_grid < 1:
        raise ValueError(f"n_grid must be a positive int, got {n_grid!r}")
    coords = _check_coords(n_states, coords)
    extent = _check_extent(extent, len(coords))
    dtype = floating_dtype(dtype)
    check_fits(
        f"initial_state_grid: n_grid={n_grid} over {len(coords)} coordinates",
        (n_grid ** len(coords), n_states),
        dtype,
    )
    extent = _representable(extent, dtype)
    # linspace(-e, e, 1) would be the corner -e; one point belongs at the centre.
    axes = [
        jnp.linspace(-e, e, n_grid, dtype=dtype) if n_grid > 1 else jnp.zeros(1, dtype)
        for e in extent
    ]
    mesh = jnp.meshgrid(*axes, indexing="ij")
    return _embed(jnp.stack([g.ravel() for g in mesh], axis=-1), n_states, coords)


def sample_initial_states(
    key: PRNGKeyArray,
    n: int,
    extent: Extent = 2.0,
    dtype: DTypeLike | None = None,
    *,
    n_states: int = 4,
    coords: Sequence[int] | None = (0, 2),
) -> Float[Array, "B n"]:
    """`n` initial states uniform in the box ``[-extent, extent]`` in the state
    coordinates `coords` (any number; `None` for all), the others zero (defaults as
    `initial_state_grid`: the CMSD's displacements, the tuning study's ``+-2 m``).

    **Arguments:**

    - `key`: a `jax.random` key.
    - `n`: the number of states, a Python int >= 1.
    - `extent`: the box's half-width, positive and finite: a scalar, or one per
      coordinate `(len(coords),)`.
    - `dtype`: floating dtype (default: JAX's default float).
    - `n_states`: the state dimension (default 4, the CMSD's); for a system of
      your own pass ``n_states=system.n_states``.
    - `coords`: the sampled coordinates, distinct indices in ``[0, n_states)``
      (default ``(0, 2)``: ``x1``, ``x2``); `None` for all.

    **Returns:** shape `(n, n_states)`.

    **Raises:** `ValueError` for an `n` or `n_states` that is not a positive int,
    `coords` that are not distinct state indices, an `extent` that is not
    positive and finite (or too large for `dtype`) or of the wrong shape, a
    `dtype` that is not floating, or a size that does not fit in memory (a traced
    `extent` gets an `eqx.error_if` instead).
    """
    if not isinstance(n, int) or n < 1:
        raise ValueError(f"n must be a positive int, got {n!r}")
    coords = _check_coords(n_states, coords)
    extent = _check_extent(extent, len(coords))
    dtype = floating_dtype(dtype)
    check_fits(f"sample_initial_states: n={n}", (n, n_states), dtype)
    extent = _representable(extent, dtype)
    x = jax.random.uniform(key, (n, len(coords)), dtype, -extent, extent)
    return _embed(x, n_states, coords)


def _floating_params(node, prefix: str = "") -> tuple[str, ...]:
    """The names of a system's floating parameters: top-level fields, and dotted
    paths into nested mappings and modules (``"params.k"``)."""
    if isinstance(node, Mapping):
        items = list(node.items())
    elif isinstance(node, eqx.Module):
        items = [
            (f.name, getattr(node, f.name))
            for f in dataclasses.fields(node)
            if not f.metadata.get("static", False)
        ]
    else:
        return ()
    names = []
    for key, value in items:
        path = f"{prefix}{key}"
        if isinstance(value, float) or eqx.is_inexact_array(value):
            names.append(path)
        else:
            names.extend(_floating_params(value, path + "."))
    return tuple(names)


def sample_params(
    key: PRNGKeyArray,
    n: int,
    nominal: AbstractSystem,
    spread: float = 0.2,
    fields: Sequence[str] | None = None,
) -> AbstractSystem:
    """`n` plants whose parameters `fields` are the nominal values times independent
    uniform factors in ``[1 - spread, 1 + spread]`` (one factor per array element);
    the other parameters stay nominal.

    **Arguments:** `key`; `n` >= 1; `nominal` any [`jaxcmsd.AbstractSystem`][];
    `spread` in ``[0, 1)``; `fields`: parameter names (fields, or dotted paths such as
    ``"params.k"`` into an `ODESystem`'s parameters), default every floating
    parameter (for `CMSDParams` that includes the dampings and cubic coefficients:
    pass ``("m1", "m2", "k1", "k2")`` for masses and linear springs only).

    **Returns:** a system of the same type with every floating parameter given a
    leading axis `n`, for `Scenarios(x0s, plant)`.

    **Raises:** `ValueError` for an unknown or non-floating parameter, a system with
    no floating parameters, or a `spread` out of range.
    """
    if not isinstance(nominal, AbstractSystem):
        raise ValueError(
            f"nominal must be a jaxcmsd.AbstractSystem, got {type(nominal).__name__}"
        )
    if not isinstance(n, int) or n < 1:
        raise ValueError(f"n must be a positive int, got {n!r}")
    if not 0 <= spread < 1:
        raise ValueError(f"spread must be in [0, 1), got {spread}")
    nominal = as_parameters(nominal)
    fields = _floating_params(nominal) if fields is None else tuple(fields)
    if not fields:
        raise ValueError(f"{type(nominal).__name__} has no floating parameters")
    values = {}
    for f in fields:
        v = get_param(nominal, f)
        if not eqx.is_inexact_array(v):
            raise ValueError(
                f"fields: parameter {f!r} of {type(nominal).__name__} is not a "
                f"floating array or float ({type(v).__name__})"
            )
        values[f] = v
    keys = dict(zip(fields, jax.random.split(key, len(fields))))
    perturbed = {
        f: v
        * jax.random.uniform(keys[f], (n, *v.shape), v.dtype, 1 - spread, 1 + spread)
        for f, v in values.items()
    }
    batched = map_batch(lambda p: jnp.broadcast_to(p, (n, *p.shape)), nominal)
    return replace_params(batched, perturbed)
