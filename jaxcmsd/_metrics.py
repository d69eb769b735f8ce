"""Performance indicators of eq. (9)-(10)."""

import jax.numpy as jnp


def _pair(y, y_hat):
    y, y_hat = jnp.asarray(y), jnp.asarray(y_hat)
    if y.shape != y_hat.shape or y.ndim not in (1, 2):
        raise ValueError(
            f"y and y_hat need the same shape (N,) or (N, q); got {y.shape} and "
            f"{y_hat.shape}"
        )
    return y, y_hat


def mse(y, y_hat):
    """Mean square error, eq. (9): ``(1/N) sum_k (y_k - y_hat_k)^2``, per column.

    **Arguments:** `y` (system) and `y_hat` (model), shape `(N,)` or `(N, q)`.

    **Returns:** a scalar, or shape `(q,)`.
    """
    y, y_hat = _pair(y, y_hat)
    return jnp.mean((y - y_hat) ** 2, axis=0)


def vaf(y, y_hat):
    """Variance accounted for, eq. (10), in percent and clipped at 0, per column:
    ``max(1 - var(y - y_hat) / var(y), 0) * 100``.

    VAF is not R^2: an error that is a constant offset has zero variance, so it
    leaves VAF at 100 %. Report it together with `mse`.

    **Arguments:** `y` (system) and `y_hat` (model), shape `(N,)` or `(N, q)`.

    **Returns:** a scalar, or shape `(q,)`, in [0, 100].
    """
    y, y_hat = _pair(y, y_hat)
    ratio = jnp.var(y - y_hat, axis=0) / jnp.var(y, axis=0)
    return jnp.maximum(1.0 - ratio, 0.0) * 100.0
