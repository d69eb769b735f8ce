"""Shape aliases used across jaxcmsd (one place, as in diffrax's ``_custom_types``).

Dimension names: ``n`` state dimension (4 for the CMSD), ``m`` input dimension (2),
``N`` number of samples, ``T`` number of output times, ``*batch`` leading batch axes.

Also the checks of the values of these types (`checked`, `positive_finite`,
`sample_time`, `all_finite`, `increasing_times`, `nonnegative_finite`,
`escape_radius_checked`, and `check_fits` for sizes), so that every module rejects a
bad value the same way.
"""

import math
import os

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int, Real

Scalar = Float[Array, ""]
# A real scalar as given (a Python int or float, a NumPy or JAX scalar).
ScalarLike = Real[ArrayLike, ""]
IntScalar = Int[Array, ""]
BoolScalar = Bool[Array, ""]

State = Float[Array, "4"]
StateLike = Real[ArrayLike, "4"]
Input = Float[Array, "2"]
Inputs = Float[Array, "N 2"]
InputsLike = Real[ArrayLike, "N 2"]
Trajectory = Float[Array, "N+1 4"]
SampledStates = Float[Array, "T 4"]
Times = Float[Array, "T"]


# The checks of values of these types, written once. A bad concrete value (a Python
# number, a NumPy array, a JAX array, also one closed over by a jitted function) is a
# `ValueError` at trace time; a traced one gets an `eqx.error_if` on the array
# returned, so that everything computed from it carries the check.


def is_concrete(x) -> bool:
    """Whether `x` has a value now: no leaf of it (e.g. of a tuple) is a JAX tracer."""
    return not any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves(x))


def _shown(x: np.ndarray) -> str:
    if x.size == 1:
        return str(x.item())
    if np.issubdtype(x.dtype, np.inexact) and not np.all(np.isfinite(x)):
        # An elided printout could hide the one NaN: say where it is.
        bad = np.argwhere(~np.isfinite(x))
        return (
            f"an array of shape {x.shape} with {len(bad)} non-finite "
            f"entr{'y' if len(bad) == 1 else 'ies'} (the first at index "
            f"{tuple(int(i) for i in bad[0])}: {x[tuple(bad[0])]})"
        )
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
        try:
            x = jnp.asarray(value, dtype)
        except OverflowError:  # a Python int beyond int64: as a float
            x = jnp.asarray(np.asarray(value, dtype or float))
        failed = bool(bad(x))
    if failed:
        # The value as given where NumPy can read it (a cast to `dtype` may have
        # made it inf).
        try:
            shown = np.asarray(value)
        except Exception:
            shown = np.asarray(x)
        raise ValueError(f"{message}, got {_shown(shown)}")
    return x


def positive_finite(value, name: str, dtype=None) -> Scalar:
    """`value` as a scalar array, checked positive and finite (as `checked`).

    **Raises:** `ValueError` "`name` must be positive and finite, got ..." (also
    for a non-scalar); under `jit` an `eqx.error_if` on the returned scalar.
    """
    if np.ndim(value) != 0:
        raise ValueError(f"{name} must be a scalar, got shape {np.shape(value)}")
    if isinstance(value, bool) or getattr(value, "dtype", None) == np.bool_:
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return checked(value, _not_positive_finite, f"{name} must be positive and finite",
                   dtype)  # fmt: skip


def sample_time(dt, n_times: int, name: str = "dt", dtype=None) -> Scalar:
    """`dt` checked as the sample time of `n_times` sample times ``k dt``,
    ``k = 0 .. n_times - 1``: positive and finite (as `positive_finite`), and so that
    every sample time is finite in `dtype` (``dt = 1e308`` is finite, but ``4 dt`` is
    not).

    **Raises:** `ValueError` "`name` must be positive and finite, got ..." or
    "`name` must keep the sample times k dt finite up to k = ... (in float64), got
    ..."; under `jit` `eqx.error_if`s on the returned scalar.
    """
    dt = positive_finite(dt, name, dtype)
    last = max(int(n_times) - 1, 0)
    return checked(
        dt,
        lambda d: ~jnp.isfinite(d * last),
        f"{name} must keep the sample times k dt finite up to k = {last} (in "
        f"{dt.dtype})",
    )


def all_finite(value, name: str, dtype=None) -> Array:
    """`value` as an array, checked finite (as `checked`).

    **Raises:** `ValueError` "`name` must be finite, got ..."; under `jit` an
    `eqx.error_if` on the returned array.
    """
    return checked(value, _not_all_finite, f"{name} must be finite", dtype)


def increasing_times(value, name: str, dtype=None) -> Array:
    """`value` as a 1-D array of times, checked finite and strictly increasing (as
    `checked`).

    **Raises:** `ValueError` naming `name` for a value that is not 1-D, and for a
    concrete one that is not finite ("`name` must be finite, got ...", the first
    bad entry named) or that does not increase ("`name` must be strictly increasing,
    got `name`[i] = ... after `name`[i-1] = ...", the first such `i`); for a traced
    value, `eqx.error_if`s with those messages on the returned array.
    """
    if np.ndim(value) != 1:
        raise ValueError(f"{name} must have shape (T,), got shape {np.shape(value)}")
    x = all_finite(value, name, dtype)
    if not is_concrete(x):
        return eqx.error_if(
            x, _not_increasing(x), f"{name} must be strictly increasing"
        )
    with jax.ensure_compile_time_eval():
        t = np.asarray(x)
    late = np.flatnonzero(~(np.diff(t) > 0))
    if late.size:
        i = int(late[0]) + 1
        raise ValueError(
            f"{name} must be strictly increasing, got {name}[{i}] = {t[i]} after "
            f"{name}[{i - 1}] = {t[i - 1]}"
        )
    return x


def nonnegative_finite(value, name: str):
    """A tolerance: `value` checked to be a real scalar, finite and ``>= 0``.

    A concrete value is returned as given (a Python float stays one: a tolerance is
    configuration, and a static one compiles as before); a traced one is returned
    with an `eqx.error_if`, as `checked`.

    **Raises:** `ValueError` "`name` must be a finite number >= 0, got ..." (also for a
    bool, a string, a complex number or an array).
    """
    return _real_scalar(
        value, _not_nonnegative_finite, f"{name} must be a finite number >= 0"
    )


def escape_radius_checked(value, what: str):
    """An escape radius: `value` checked to be a real scalar ``> 0`` (`inf`: no
    escape check). A NaN would switch the divergence check off silently
    (``max |y| > nan`` is never true). Returned as `nonnegative_finite` does.

    **Raises:** `ValueError` "`what`: escape_radius must be a scalar > 0 (inf: no
    escape check), got ..."."""
    return _real_scalar(
        value,
        _not_positive,
        f"{what}: escape_radius must be a scalar > 0 (inf: no escape check)",
    )


def _real_scalar(value, bad, message: str):
    """`value` as given if concrete and not `bad`, else with an `eqx.error_if`; a
    `ValueError` "`message`, got ..." for what is not a real number."""
    if (
        value is None
        or isinstance(value, (bool, str, bytes))
        or getattr(value, "dtype", None) == np.bool_
        or np.ndim(value) != 0
        or np.iscomplexobj(value)
    ):
        raise ValueError(f"{message}, got {value!r}")
    try:
        x = checked(value, bad, message)
    except TypeError:  # not a number at all (an object)
        raise ValueError(f"{message}, got {value!r}") from None
    return value if is_concrete(value) else x


# The checks' predicates, compiled once per shape and dtype (evaluated eagerly on a
# concrete value, each operation would be a small program of its own to compile).
@jax.jit
def _not_positive_finite(x):
    return ~(jnp.isfinite(x) & (x > 0))


@jax.jit
def _not_nonnegative_finite(x):
    return ~(jnp.isfinite(x) & (x >= 0))


@jax.jit
def _not_positive(x):
    return ~(x > 0)


@jax.jit
def _not_all_finite(x):
    return ~jnp.all(jnp.isfinite(x))


@jax.jit
def _not_increasing(x):
    return jnp.any(jnp.diff(x) <= 0)


def floating_dtype(dtype, name: str = "dtype"):
    """`dtype` (or JAX's default float for `None`), checked to be a floating dtype.

    **Raises:** `ValueError` naming `name` for an integer, boolean or complex dtype
    (states, inputs and gains are real floating-point numbers).
    """
    if dtype is None:
        return jnp.result_type(float)
    try:
        dt = np.dtype(dtype)
    except TypeError:
        raise ValueError(f"{name} must be a floating dtype, got {dtype!r}") from None
    if not jnp.issubdtype(dt, jnp.floating):
        raise ValueError(f"{name} must be a floating dtype, got {dt}")
    return dt


def _memory_bytes() -> int | None:
    """The memory of the default device: the machine's physical memory for the CPU,
    the device's own for an accelerator (None when it does not say)."""
    device = jax.devices()[0]
    if device.platform == "cpu":
        try:
            return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
        except (ValueError, OSError, AttributeError):
            return None
    stats = device.memory_stats() or {}
    return stats.get("bytes_limit")


def count_text(n: int, grouped: bool = True) -> str:
    """A count for a message: ``12,345`` (``12345`` if not `grouped`), or for one
    too large to print (Python refuses ints of over 4300 digits) its power of two,
    ``about 2^70000``."""
    n = int(n)
    if abs(n) < 10**30:
        return f"{n:,}" if grouped else str(n)
    return f"about 2^{n.bit_length() - 1}"


def _size(nbytes: int) -> str:
    if nbytes >= 1024**6:  # beyond PiB: in integers (a float would overflow)
        return f"{count_text(nbytes // 1024**5)} PiB"
    for unit in ("bytes", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if nbytes < 1024 or unit == "PiB":
            return f"{nbytes:.0f} {unit}" if unit == "bytes" else f"{nbytes:.1f} {unit}"
        nbytes /= 1024
    raise AssertionError  # unreachable


def _shape_text(shape) -> str:
    dims = [count_text(s, grouped=False) for s in shape]
    return f"({dims[0]},)" if len(dims) == 1 else f"({', '.join(dims)})"


def check_fits(what: str, shape, dtype) -> None:
    """Refuse, before anything is allocated, an array that cannot fit in the
    memory of the default device (the physical memory for the CPU).

    No fixed ceiling: a machine with more memory takes more. The size is computed
    with Python integers, so ``n ** 40`` entries do not overflow.

    **Raises:** `ValueError` "`what`: an array of shape ... needs ..., more than the
    ... of memory of ...".
    """
    entries = math.prod(int(s) for s in shape)
    nbytes = entries * np.dtype(dtype).itemsize
    limit = _memory_bytes()
    if limit is not None and nbytes > limit:
        raise ValueError(
            f"{what}: an array of shape {_shape_text(shape)} needs "
            f"{_size(nbytes)}, more than the {_size(limit)} of memory of "
            f"{jax.devices()[0]}; use smaller sizes, or chunks (e.g. sweep's "
            "chunk_size)"
        )


# A system's scalar parameter as given, or a batch of them: leading axes that
# broadcast against the other parameters' (a Python float beside a `(B,)` array).
ParamLike = Real[ArrayLike, "*#batch"]
