"""Performance indicators of eq. (9)-(10)."""

import jax.numpy as jnp

from ._custom_types import all_finite


def _pair(y, y_hat):
    y, y_hat = jnp.asarray(y), jnp.asarray(y_hat)
    if y.shape != y_hat.shape or y.ndim not in (1, 2):
        raise ValueError(
            f"y and y_hat need the same shape (N,) or (N, q); got {y.shape} and "
            f"{y_hat.shape}"
        )
    if y.shape[0] == 0:
        raise ValueError(f"y and y_hat hold no samples (shape {y.shape})")
    # A metric of non-finite data would be NaN: an error instead (under jit, on the
    # returned metric).
    return all_finite(y, "y"), all_finite(y_hat, "y_hat")


def mse(y, y_hat):
    """Mean square error, eq. (9): ``(1/N) sum_k (y_k - y_hat_k)^2``, per column.

    **Arguments:** `y` (system) and `y_hat` (model), shape `(N,)` or `(N, q)`.

    **Returns:** a scalar, or shape `(q,)`.

    **Raises:** as `vaf`.
    """
    y, y_hat = _pair(y, y_hat)
    return jnp.mean((y - y_hat) ** 2, axis=0)


def vaf(y, y_hat):
    """Variance accounted for, eq. (10), in percent and clipped at 0, per column:
    ``max(1 - var(y - y_hat) / var(y), 0) * 100``.

    VAF is not R^2: an error that is a constant offset has zero variance, so it
    leaves VAF at 100 %. Report it together with `mse`.

    A column of `y` that is constant (``var(y) = 0``, e.g. a state the experiment
    never moves) has no variance to account for; its VAF is the limit of the
    formula, 100 if the error's variance is 0 too and 0 otherwise, rather than the
    0/0 = NaN of the plain quotient.

    **Arguments:** `y` (system) and `y_hat` (model), shape `(N,)` or `(N, q)`.

    **Returns:** a scalar, or shape `(q,)`, in [0, 100].

    **Raises:** `ValueError` for shapes that differ, no samples, or concrete data
    that are not finite (under `jit`, an `eqx.error_if` on the result).
    """
    y, y_hat = _pair(y, y_hat)
    var_err, var_y = jnp.var(y - y_hat, axis=0), jnp.var(y, axis=0)
    ratio = jnp.where(var_err == 0, 0.0, var_err / jnp.where(var_y == 0, 1.0, var_y))
    ratio = jnp.where((var_y == 0) & (var_err > 0), jnp.inf, ratio)
    return jnp.maximum(1.0 - ratio, 0.0) * 100.0
