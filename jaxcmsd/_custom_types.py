"""Shape aliases used across jaxcmsd (one place, as in diffrax's ``_custom_types``).

Dimension names: ``n`` state dimension (4 for the CMSD), ``m`` input dimension (2),
``N`` number of samples, ``T`` number of output times, ``*batch`` leading batch axes.

Also the checks of the values of these types (`checked`, `positive_finite`,
`all_finite`), so that every module rejects a bad value the same way.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

Scalar = Float[Array, ""]
ScalarLike = Float[ArrayLike, ""]
IntScalar = Int[Array, ""]
BoolScalar = Bool[Array, ""]

State = Float[Array, "4"]
StateLike = Float[ArrayLike, "4"]
Input = Float[Array, "2"]
Inputs = Float[Array, "N 2"]
InputsLike = Float[ArrayLike, "N 2"]
Trajectory = Float[Array, "N+1 4"]
SampledStates = Float[Array, "T 4"]
Times = Float[Array, "T"]


# The checks of values of these types, written once. A bad concrete value (a Python
# number, a NumPy array, a JAX array, also one closed over by a jitted function) is a
# `ValueError` at trace time; a traced one gets an `eqx.error_if` on the array
# returned, so that everything computed from it carries the check.


def is_concrete(x) -> bool:
    """Whether `x` has a value now (is not a JAX tracer)."""
    return not isinstance(x, jax.core.Tracer)


def _shown(x: np.ndarray) -> str:
    if x.size == 1:
        return str(x.item())
    text = np.array2string(x, separator=", ", precision=4, threshold=16, edgeitems=2)
    return " ".join(text.split())


def checked(value, bad, message: str, dtype=None):
    """`value` as an array, checked by `bad(array) -> bool scalar` (true: an error).

    **Raises:** `ValueError` "`message`, got `value`" at once for a concrete `value`;
    for a traced one the returned array carries an `eqx.error_if` with `message`.
    """
    if not is_concrete(value):
        x = jnp.asarray(value, dtype)
        return eqx.error_if(x, bad(x), message)
    # Evaluated now even inside a jit trace, where operations on a closed-over
    # constant would otherwise give tracers.
    with jax.ensure_compile_time_eval():
        x = jnp.asarray(value, dtype)
        failed = bool(bad(x))
    if failed:
        raise ValueError(f"{message}, got {_shown(np.asarray(x))}")
    return x


def positive_finite(value, name: str, dtype=None) -> Scalar:
    """`value` as a scalar array, checked positive and finite (as `checked`).

    **Raises:** `ValueError` "`name` must be positive and finite, got ..." (also
    for a non-scalar); under `jit` an `eqx.error_if` on the returned scalar.
    """
    if np.ndim(value) != 0:
        raise ValueError(f"{name} must be a scalar, got shape {np.shape(value)}")
    return checked(
        value,
        lambda x: ~(jnp.isfinite(x) & (x > 0)),
        f"{name} must be positive and finite",
        dtype,
    )


def all_finite(value, name: str, dtype=None) -> Array:
    """`value` as an array, checked finite (as `checked`).

    **Raises:** `ValueError` "`name` must be finite, got ..."; under `jit` an
    `eqx.error_if` on the returned array.
    """
    return checked(
        value, lambda x: ~jnp.all(jnp.isfinite(x)), f"{name} must be finite", dtype
    )
