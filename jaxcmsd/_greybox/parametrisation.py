"""The parametrisation of a gray-box fit: the optimiser works on a vector ``z`` of
order one, zero at the initial guess ``p0`` (the transforms are in
`jaxcmsd._greybox`'s docstring); `_free_entries` reads and checks the fitted
entries of a system, `_with_values` writes them back."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._custom_types import is_concrete
from .._system import get_param, replace_params


class _Transform(eqx.Module):
    """``p = transform(z)`` per fitted entry (see the module docstring)."""

    p0: jax.Array
    kind: tuple[str, ...] = eqx.field(static=True)  # per entry
    lo: jax.Array
    hi: jax.Array

    def __call__(self, z):
        kinds = np.asarray(self.kind)
        is_pos, is_box = kinds == "positive", kinds == "bounds"
        # Every branch is evaluated: the unused ones get safe arguments, so that
        # neither they nor their derivatives are ever inf or NaN.
        scale = jnp.where(self.p0 == 0, 1.0, jnp.abs(self.p0))
        linear = self.p0 + scale * z
        positive = self.p0 * jnp.exp(jnp.where(is_pos, z, 0.0))
        frac = jnp.where(is_box, (self.p0 - self.lo) / (self.hi - self.lo), 0.5)
        offset = jnp.log(frac) - jnp.log1p(-frac)
        bounded = self.lo + (self.hi - self.lo) * jax.nn.sigmoid(z + offset)
        return jnp.where(is_pos, positive, jnp.where(is_box, bounded, linear))


def _free_entries(system, free, positive, bounds):
    """The fitted entries: names, shapes, initial values and the transform."""
    if isinstance(free, str):
        free = (free,)
    free = tuple(free)
    if not free or not all(isinstance(f, str) for f in free):
        raise ValueError(
            f"free must be a non-empty sequence of parameter names, got {free!r}"
        )
    if len(set(free)) != len(free):
        raise ValueError(f"free names a parameter twice: {list(free)}")
    positive = (positive,) if isinstance(positive, str) else tuple(positive)
    bounds = dict(bounds or {})
    for name in (*positive, *bounds):
        if name not in free:
            raise ValueError(
                f"{name!r} has a positivity or bounds transform but is not in free "
                f"{list(free)}"
            )
    overlap = set(positive) & set(bounds)
    if overlap:
        raise ValueError(f"give either positive or bounds for {sorted(overlap)}")
    names, shapes, values, kinds, los, his = [], [], [], [], [], []
    for name in free:
        value = get_param(system, name)  # ValueError naming an unknown one
        if isinstance(value, bool) or not (
            isinstance(value, (int, float)) or eqx.is_inexact_array(value)
        ):
            raise ValueError(
                f"{type(system).__name__}.{name} is not a floating parameter (got "
                f"{type(value).__name__}); only floating fields can be fitted"
            )
        arr = np.asarray(value, dtype=float) if is_concrete(value) else None
        shape = np.shape(value)
        shapes.append(shape)
        size = int(np.prod(shape)) if shape else 1
        entry = [name] if not shape else [f"{name}[{i}]" for i in range(size)]
        names.extend(entry)
        values.append(jnp.ravel(jnp.asarray(value, float)))
        kind = "positive" if name in positive else "bounds" if name in bounds else "lin"
        kinds.extend([kind] * size)
        lo, hi = bounds.get(name, (-np.inf, np.inf))
        if name in bounds and not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
            raise ValueError(f"bounds[{name!r}] must be finite (lo, hi) with lo < hi")
        if arr is not None:
            if kind == "positive" and not np.all(arr > 0):
                raise ValueError(
                    f"{name} is fitted positive but its initial value is {arr}: a "
                    "positive start is needed"
                )
            if kind == "bounds" and not np.all((arr > lo) & (arr < hi)):
                raise ValueError(
                    f"{name}'s initial value {arr} is not inside its bounds "
                    f"({lo}, {hi})"
                )
        los.extend([lo if kind == "bounds" else 0.0] * size)
        his.extend([hi if kind == "bounds" else 1.0] * size)
    p0 = jnp.concatenate(values)
    return free, tuple(shapes), tuple(names), p0, tuple(kinds), los, his


def _with_values(system, free, shapes, p):
    """`system` with the flat vector `p` written into the `free` fields."""
    values, i = {}, 0
    for name, shape in zip(free, shapes):
        size = int(np.prod(shape)) if shape else 1
        values[name] = p[i : i + size].reshape(shape)
        i += size
    return replace_params(system, values)
