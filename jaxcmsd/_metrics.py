"""Performance indicators: MSE and VAF, eq. (9)-(10), and the ones system
identification reports beside them: RMSE, NRMSE, R^2 and MATLAB's fit percentage.

All take `y` (the system) and `y_hat` (the model) of shape `(N,)` or `(N, q)` and
return one value per column. With the population standard deviation ``std(y)``
(divisor N) they are tied by

    nrmse = rmse / std(y),   r2 = 1 - nrmse^2,   fit_percent = 100 (1 - nrmse),

so that a model no better than the mean of `y` has nrmse 1, R^2 0 and fit 0 %.

**Constant columns.** Where ``std(y) = 0`` (a channel the experiment never moves)
the normalised metrics are 0/0 for a perfect model and x/0 otherwise; they are
given their limits as scikit-learn's ``r2_score`` does (``force_finite``): a perfect
model scores as perfect (nrmse 0, R^2 1, fit 100 %), any other as no better than
the mean (nrmse 1, R^2 0, fit 0 %); `vaf` likewise gives 100 or 0. No metric is
ever NaN or inf; `rmse` still says how large the error is.

"Constant" is judged at the precision of the data, not by an exact zero: a column
whose spread is within rounding of its magnitude, ``std(y) <= 32 eps max|y|``
(``eps`` of the dtype: 32 units in the last place, ``7e-15`` relative in float64 and
``4e-6`` in float32, below any sensor's resolution), is constant, and a model is
perfect on it when its error is as small, ``rmse <= 32 eps max|y|`` (for an
all-zero column: an error of exactly 0). Otherwise the rounding of ``mean(y)``
alone (``0.2`` repeated is not exactly its own mean) would divide an error by a
standard deviation of ``1e-17`` (a fit of ``-9e14 %``). The standard deviation
itself is computed about a sample of the column (``y - y[0]``), so that a constant
column has a spread of exactly 0 whatever its length. The line is a convention,
with a step at it: a column that varies by more than that is a signal, and an error
far larger than its spread is reported as such (a very negative fit). A ratio too
large for the dtype saturates at its largest finite value.
"""

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, Real

from ._custom_types import all_finite

# A column's spread (and a model's error on a constant column) within this many
# units of rounding of its magnitude is no spread (no error) at all.
_ROUNDING_UNITS = 32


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


def mse(
    y: Real[ArrayLike, " N *q"], y_hat: Real[ArrayLike, " N *q"]
) -> Float[Array, "*q"]:
    """Mean square error, eq. (9): ``(1/N) sum_k (y_k - y_hat_k)^2``, per column.

    **Arguments:** `y` (system) and `y_hat` (model), shape `(N,)` or `(N, q)`.

    **Returns:** a scalar, or shape `(q,)`.

    **Raises:** as `vaf`.
    """
    y, y_hat = _pair(y, y_hat)
    return jnp.mean((y - y_hat) ** 2, axis=0)


def vaf(
    y: Real[ArrayLike, " N *q"], y_hat: Real[ArrayLike, " N *q"]
) -> Float[Array, "*q"]:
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
    y, y_hat, tol = _scaled(*_pair(y, y_hat))
    var_err, var_y = _variance(y - y_hat), _variance(y)
    tol2 = tol**2
    constant = var_y <= tol2
    ratio = var_err / jnp.where(constant, 1.0, var_y)
    ratio = jnp.where(constant, jnp.where(var_err <= tol2, 0.0, jnp.inf), ratio)
    return jnp.maximum(1.0 - ratio, 0.0) * 100.0


def _scaled(y, y_hat):
    """`y` and `y_hat` in units of a power of two near each column's largest
    ``|y|`` (the normalised metrics do not depend on the units; a power of two
    scales exactly, and no square of large data overflows), and the spread (or
    error) per column that is rounding: `_ROUNDING_UNITS` units of the dtype's
    precision at the column's largest magnitude (0 for an all-zero column, which
    has no magnitude to round)."""
    peak = jnp.max(jnp.abs(y), axis=0)
    _, exponent = jnp.frexp(jnp.where(peak > 0, peak, 1.0))
    # peak in [scale, 2 scale), except at the ends of the range: XLA's CPU code
    # divides by multiplying by the reciprocal and flushes subnormals to zero, so
    # 1 / scale must stay a normal number.
    limit = jnp.finfo(y.dtype).maxexp - 4
    scale = jnp.ldexp(jnp.ones_like(peak), jnp.clip(exponent - 1, -limit, limit))
    tol = _ROUNDING_UNITS * jnp.finfo(y.dtype).eps * (peak / scale)
    return y / scale, y_hat / scale, tol


def _variance(y):
    """The population variance per column, about the column's first sample: exactly
    0 for a constant column (``y - y[0]`` is exactly 0), of any length."""
    d = y - y[:1]
    return jnp.mean((d - jnp.mean(d, axis=0)) ** 2, axis=0)


def _sqrt(x):
    """``sqrt(x)`` for ``x >= 0`` with a zero (not NaN) gradient at 0: an exact fit
    is a minimum of every metric, and gradients through it must stay finite."""
    positive = x > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, x, 1.0)), 0.0)


def rmse(
    y: Real[ArrayLike, " N *q"], y_hat: Real[ArrayLike, " N *q"]
) -> Float[Array, "*q"]:
    """Root-mean-square error, per column: ``sqrt((1/N) sum_k (y_k - y_hat_k)^2)``,
    the square root of `mse`, in the units of `y`.

    **Arguments:** `y` (system) and `y_hat` (model), shape `(N,)` or `(N, q)`.

    **Returns:** a scalar, or shape `(q,)`, >= 0.

    **Raises:** as `vaf`.
    """
    y, y_hat = _pair(y, y_hat)
    return _sqrt(jnp.mean((y - y_hat) ** 2, axis=0))


def _normalised(y, y_hat):
    """``rmse / std(y)`` per column, with the limits of the module's docstring for a
    constant column (0 for a perfect model, else 1)."""
    y, y_hat, tol = _scaled(*_pair(y, y_hat))
    err = jnp.mean((y - y_hat) ** 2, axis=0)
    var = _variance(y)
    tol2 = tol**2
    constant = var <= tol2
    ratio = _sqrt(err / jnp.where(constant, 1.0, var))
    # Finite however small the spread (R^2 squares it: its own limit, below).
    ratio = jnp.minimum(ratio, jnp.sqrt(jnp.finfo(ratio.dtype).max))
    return jnp.where(constant, jnp.where(err <= tol2, 0.0, 1.0), ratio)


def nrmse(
    y: Real[ArrayLike, " N *q"], y_hat: Real[ArrayLike, " N *q"]
) -> Float[Array, "*q"]:
    """Normalised root-mean-square error, per column: ``rmse(y, y_hat) / std(y)``,
    the RMSE in units of the output's (population, divisor N) standard deviation.

    0 is a perfect model and 1 one no better than the constant ``mean(y)``; it is
    not bounded above. Other normalisations are in use (by the range
    ``max y - min y``, or by ``mean(y)``): this one is the ratio of norms
    ``||y - y_hat|| / ||y - mean(y)||``. MATLAB's ``goodnessOfFit(..., 'NRMSE')``
    returns not this error but the *fit* ``1 - ||y - y_hat|| / ||y - mean(y)||``
    ``= 1 - nrmse``, which ``compare`` shows in percent: `fit_percent`. A constant
    column of `y` gives 0 for a perfect model and 1 otherwise.

    **Arguments:** `y` (system) and `y_hat` (model), shape `(N,)` or `(N, q)`.

    **Returns:** a scalar, or shape `(q,)`, >= 0.

    **Raises:** as `vaf`.
    """
    return _normalised(y, y_hat)


def r2(
    y: Real[ArrayLike, " N *q"], y_hat: Real[ArrayLike, " N *q"]
) -> Float[Array, "*q"]:
    """Coefficient of determination, per column: ``1 - SS_res / SS_tot`` with
    ``SS_res = sum_k (y_k - y_hat_k)^2`` and ``SS_tot = sum_k (y_k - mean(y))^2``
    (equal to ``1 - nrmse^2``).

    Not clipped: a model worse than the constant ``mean(y)`` has a negative R^2
    (a diverging free run, very negative). Unlike `vaf`, an offset of the error
    counts against it. A constant column of `y` gives 1 for a perfect model and 0
    otherwise (scikit-learn's ``r2_score`` convention).

    **Arguments:** `y` (system) and `y_hat` (model), shape `(N,)` or `(N, q)`.

    **Returns:** a scalar, or shape `(q,)`, <= 1.

    **Raises:** as `vaf`.
    """
    return 1.0 - _normalised(y, y_hat) ** 2


def fit_percent(
    y: Real[ArrayLike, " N *q"], y_hat: Real[ArrayLike, " N *q"]
) -> Float[Array, "*q"]:
    """The fit of MATLAB's ``compare``, in percent, per column (the normalised RMSE
    fit): ``100 (1 - ||y - y_hat|| / ||y - mean(y)||)``, norms over the samples
    (equal to ``100 (1 - nrmse)``).

    100 is a perfect model, 0 one no better than the constant ``mean(y)``; not
    clipped, so it is negative for worse models. A constant column of `y` gives 100
    for a perfect model and 0 otherwise.

    **Arguments:** `y` (system) and `y_hat` (model), shape `(N,)` or `(N, q)`.

    **Returns:** a scalar, or shape `(q,)`, <= 100.

    **Raises:** as `vaf`.
    """
    return 100.0 * (1.0 - _normalised(y, y_hat))
