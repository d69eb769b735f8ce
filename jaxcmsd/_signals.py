"""Excitation signals: the paper's input and persistently exciting alternatives.

The paper excites the CMSD with ``u1 = sin(k pi Te)/3`` and ``u2 = sin(k pi Te)/5``, so
``u2 = 0.6 u1`` at every sample: the two input channels are collinear and B0 cannot be
identified (docs/ERRATA.md, note 7). `multisine` and `prbs` give independent channels.
"""

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, DTypeLike, Float, PRNGKeyArray

from ._custom_types import (
    check_fits,
    checked,
    floating_dtype,
    positive_finite,
    sample_time,
)


def paper_input(
    n_samples: int = 3000, dt: float = 0.01, dtype: DTypeLike | None = None
) -> Float[Array, "N 2"]:
    """The paper's excitation, ``u1_k = sin(k pi Te)/3``, ``u2_k = sin(k pi Te)/5``.

    **Arguments:**

    - `n_samples`: number of samples ``N`` >= 1; `dt`: sample time ``Te`` (s) > 0.
    - `dtype`: floating dtype (default: JAX's default float).

    **Returns:** shape `(N, 2)`, for ``k = 0..N-1``.

    **Raises:** `ValueError` for ``N < 1``, a `dt` that is not positive and finite,
    or one so large that the sine's phases ``pi k dt`` overflow.
    """
    _check_samples(n_samples)
    positive_finite(dt, "dt")
    dtype = floating_dtype(dtype)
    check_fits(f"paper_input: n_samples={n_samples}", (n_samples, 2), dtype)
    dt = sample_time(dt, n_samples, "dt", dtype)
    last = max(int(n_samples) - 1, 0)
    dt = checked(
        dt,
        lambda d: ~jnp.isfinite(jnp.pi * d * last),
        f"dt must keep the phases pi k dt finite up to k = {last}",
    )
    k = jnp.arange(n_samples, dtype=dtype)
    s = jnp.sin(k * jnp.pi * dt)
    return jnp.stack([s / 3.0, s / 5.0], axis=1)


def _check_samples(n_samples):
    if int(n_samples) < 1:
        raise ValueError(f"n_samples must be >= 1, got {n_samples}")


def _check_common(n_samples, n_channels, amplitude, dtype=None, what=None):
    """The checks `multisine`, `multisine_frequencies` and `prbs` share; returns the
    floating dtype (with a check that `(n_samples, n_channels)` fits, for `what`)."""
    _check_samples(n_samples)
    if int(n_channels) < 1:
        raise ValueError(f"n_channels must be >= 1, got {n_channels}")
    if not np.isfinite(amplitude) or amplitude <= 0:
        raise ValueError(f"amplitude must be positive and finite, got {amplitude}")
    dtype = floating_dtype(dtype)
    if what is not None:
        check_fits(
            f"{what}: n_samples={n_samples}, n_channels={n_channels}",
            (n_samples, n_channels),
            dtype,
        )
    return dtype


def multisine_frequencies(
    n_samples: int,
    dt: float,
    *,
    n_channels: int = 2,
    n_tones: int = 39,
    f_min: float | None = None,
    f_max: float | None = None,
) -> Float[np.ndarray, "n_channels n_tones"]:
    """The tone frequencies (Hz) of `multisine`, shape `(n_channels, n_tones)`.

    Tones lie on the DFT grid ``j / (N dt)`` inside ``[f_min, f_max]`` and are dealt
    to the channels in turn, so no two channels share a frequency: over the ``N``
    samples the channels are orthogonal, hence independent (persistently exciting).

    **Arguments:**

    - `n_samples`: ``N`` >= 1; `dt`: sample time (s), positive and finite. The
      grid's spacing is ``1 / (N dt)``.
    - `n_channels`: number of inputs (>= 1); `n_tones`: tones per channel (>= 1).
    - `f_min`, `f_max`: band in Hz (default: from ``1/(N dt)`` to 0.8 Nyquist),
      ``0 < f_min <= f_max < 1/(2 dt)``.

    **Returns:** a float64 NumPy array of shape `(n_channels, n_tones)`, in Hz:
    ``n_channels * n_tones`` of the band's grid lines, picked evenly among them,
    channel ``c`` taking every ``n_channels``-th from the ``c``-th (0-based), so
    each row is increasing and no frequency appears twice. Eager: the arguments
    must be concrete (not traced).

    **Raises:** `ValueError` if the band holds fewer than ``n_channels * n_tones``
    grid lines, for a band outside ``(0, 1/(2 dt))``, for `n_samples`,
    `n_channels` or `n_tones` below 1, or a `dt` that is not positive and finite.
    """
    _check_common(n_samples, n_channels, 1.0)
    dt = float(positive_finite(dt, "dt"))
    if int(n_tones) < 1:
        raise ValueError(f"n_tones must be >= 1, got {n_tones}")
    df = 1.0 / (n_samples * dt)
    nyquist = 0.5 / dt
    f_min = df if f_min is None else float(f_min)
    f_max = nyquist * 0.8 if f_max is None else float(f_max)
    if not 0 < f_min <= f_max < nyquist:
        raise ValueError(
            f"need 0 < f_min <= f_max < Nyquist={nyquist}; got f_min={f_min}, "
            f"f_max={f_max}"
        )
    lines = np.arange(
        int(np.ceil(f_min / df - 1e-9)), int(np.floor(f_max / df + 1e-9)) + 1
    )
    lines = lines[lines > 0]
    need = n_channels * n_tones
    if lines.size < need:
        raise ValueError(
            f"the band [{f_min}, {f_max}] Hz holds {lines.size} frequency lines of "
            f"spacing {df:.4g} Hz; n_channels * n_tones = {need} are needed"
        )
    # Spread the chosen lines over the band, then deal them to the channels.
    pick = lines[np.round(np.linspace(0, lines.size - 1, need)).astype(int)]
    return pick.reshape(n_tones, n_channels).T * df


def multisine(
    key: PRNGKeyArray,
    n_samples: int,
    dt: float,
    *,
    n_channels: int = 2,
    n_tones: int = 39,
    f_min: float | None = None,
    f_max: float | None = None,
    amplitude: float = 0.3,
    dtype: DTypeLike | None = None,
) -> Float[Array, "N n_channels"]:
    """A random-phase multisine per input channel, seeded by a PRNG key.

    ``u_c(t_k) = a_c sum_j cos(2 pi f_cj t_k + phi_cj)`` with phases ``phi`` uniform
    in ``[0, 2 pi)`` and the frequencies of `multisine_frequencies` (distinct across
    channels), scaled so that each channel's peak is `amplitude`.

    **Arguments:**

    - `key`: a `jax.random` key.
    - `n_samples`: ``N``; `dt`: sample time (s).
    - `n_channels`: number of inputs (2 for the CMSD); `n_tones`: tones per channel.
    - `f_min`, `f_max`: band in Hz (default: from ``1/(N dt)`` to 0.8 Nyquist).
    - `amplitude`: peak value of each channel.
    - `dtype`: floating dtype (default: JAX's default float).

    **Returns:** shape `(N, n_channels)`.
    """
    dtype = _check_common(n_samples, n_channels, amplitude, dtype, "multisine")
    freqs = multisine_frequencies(
        n_samples, dt, n_channels=n_channels, n_tones=n_tones, f_min=f_min, f_max=f_max
    )
    check_fits(
        f"multisine: n_samples={n_samples}, n_tones={n_tones}",
        (n_samples,) + freqs.shape,
        dtype,
    )
    phases = jax.random.uniform(key, freqs.shape, dtype, 0.0, 2 * jnp.pi)
    t = jnp.arange(n_samples, dtype=dtype) * dt
    arg = 2 * jnp.pi * jnp.asarray(freqs, dtype)[:, :, None] * t + phases[:, :, None]
    u = jnp.sum(jnp.cos(arg), axis=1).T
    return amplitude * u / jnp.max(jnp.abs(u), axis=0)


def prbs(
    key: PRNGKeyArray,
    n_samples: int,
    *,
    n_channels: int = 2,
    amplitude: float = 0.3,
    hold: int = 10,
    dtype: DTypeLike | None = None,
) -> Float[Array, "N n_channels"]:
    """A pseudo-random binary sequence per input channel, seeded by a PRNG key.

    Each channel takes the values ``+-amplitude``; a new random level is drawn every
    `hold` samples (the clock period), which sets the band: most of the power lies
    below ``1 / (hold dt)`` Hz. Channels use independent keys.

    **Arguments:**

    - `key`: a `jax.random` key; `n_samples`: ``N``.
    - `n_channels`: number of inputs; `amplitude`: the level; `hold`: samples per
      clock period (>= 1).
    - `dtype`: floating dtype (default: JAX's default float).

    **Returns:** shape `(N, n_channels)`.
    """
    dtype = _check_common(n_samples, n_channels, amplitude, dtype, "prbs")
    if int(hold) < 1:
        raise ValueError(f"hold must be >= 1, got {hold}")
    n_clock = -(-n_samples // hold)
    bits = jax.random.bernoulli(key, 0.5, (n_clock, n_channels))
    levels = jnp.where(bits, amplitude, -amplitude).astype(dtype)
    return jnp.repeat(levels, hold, axis=0)[:n_samples]
