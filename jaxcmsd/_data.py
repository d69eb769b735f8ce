"""Data: a sampled experiment (`Dataset`), measurement noise, and running any system
on an input to produce one."""

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, PRNGKeyArray, Real

from ._custom_types import ScalarLike, all_finite, sample_time
from ._simulate import simulate_plant
from ._system import AbstractSystem


class Dataset(eqx.Module):
    """A sampled experiment: ``states[k]`` is measured at ``t = k dt`` and ``inputs[k]``
    is held on ``[k dt, (k+1) dt)``.

    **Fields:**

    - `states`: measured states, shape `(N+1, n)` (with measurement noise, if any).
    - `inputs`: inputs, shape `(N, m)`.
    - `dt`: sample time (s), a positive finite scalar.
    - `clean_states`: the noise-free states, shape `(N+1, n)` (equal to `states` for
      a noise-free experiment).

    **Raises:** `ValueError` for shapes that do not fit, no samples (``N = 0``), or
    a concrete `dt` that is not positive and finite (a traced one gets an
    `eqx.error_if`).
    """

    states: Float[Array, "N+1 n"]
    inputs: Float[Array, "N m"]
    dt: Float[Array, ""]
    clean_states: Float[Array, "N+1 n"]

    def __init__(
        self,
        states: Real[ArrayLike, "N1 n"],
        inputs: Real[ArrayLike, "N m"],
        dt: ScalarLike,
        clean_states: Real[ArrayLike, "N1 n"] | None = None,
    ):
        # Integer or boolean data become the default float (a dt of 0.01 must not
        # become the int 0); floating data keep their dtype.
        states = jnp.asarray(states)
        states = states.astype(jnp.result_type(float, states))
        inputs = jnp.asarray(inputs)
        inputs = inputs.astype(jnp.result_type(float, inputs))
        if (
            states.ndim != 2
            or inputs.ndim != 2
            or states.shape[0] != inputs.shape[0] + 1
        ):
            raise ValueError(
                "Dataset needs states of shape (N+1, n) and inputs of shape (N, m); "
                f"got states {states.shape} and inputs {inputs.shape}"
            )
        if inputs.shape[0] == 0:
            raise ValueError(
                "Dataset needs at least one sample (N >= 1): got states "
                f"{states.shape} and inputs {inputs.shape}"
            )
        clean_states = (
            states
            if clean_states is None
            else jnp.asarray(clean_states).astype(states.dtype)
        )
        if clean_states.shape != states.shape:
            raise ValueError(
                f"clean_states must have the shape of states {states.shape}, got "
                f"{clean_states.shape}"
            )
        self.states = states
        self.inputs = inputs
        # (The states are sampled at k dt, k = 0..N.)
        self.dt = sample_time(dt, inputs.shape[-2] + 1, "Dataset: dt", states.dtype)
        self.clean_states = clean_states

    @property
    def n_samples(self) -> int:
        """``N``, the number of input samples."""
        return self.inputs.shape[-2]

    @property
    def ts(self) -> Float[Array, " T"]:
        """Sample times ``k dt``, ``k = 0..N``."""
        return jnp.arange(self.n_samples + 1, dtype=self.states.dtype) * self.dt


class IODataset(eqx.Module):
    """A sampled input-output record: ``outputs[k]`` and ``inputs[k]`` are measured at
    ``t = k dt`` (the data of a NARX model, `jaxcmsd.NARXStructure`, when the states
    are not measured).

    **Fields:** `outputs` `(N, ny)`; `inputs` `(N, nu)`; `dt`, the sample time (s), a
    positive finite scalar. One-dimensional `outputs` or `inputs` are taken as one
    channel.

    Slicing selects samples: ``data[40650:127400]`` is an `IODataset` too.

    **Raises:** `ValueError` for shapes that do not fit, no samples, outputs or
    inputs that are not finite, or a `dt` that is not positive and finite (traced
    values get an `eqx.error_if` instead).
    """

    outputs: Float[Array, "N ny"]
    inputs: Float[Array, "N nu"]
    dt: Float[Array, ""]

    def __init__(
        self,
        outputs: Real[ArrayLike, "N ny"] | Real[ArrayLike, " N"],
        inputs: Real[ArrayLike, "N nu"] | Real[ArrayLike, " N"],
        dt: ScalarLike,
    ):
        outputs, inputs = jnp.asarray(outputs), jnp.asarray(inputs)
        outputs = outputs.astype(jnp.result_type(float, outputs))
        inputs = inputs.astype(jnp.result_type(float, inputs))
        outputs = outputs[:, None] if outputs.ndim == 1 else outputs
        inputs = inputs[:, None] if inputs.ndim == 1 else inputs
        if (
            outputs.ndim != 2
            or inputs.ndim != 2
            or outputs.shape[0] != inputs.shape[0]
            or 0 in outputs.shape
            or 0 in inputs.shape
        ):
            raise ValueError(
                "IODataset needs outputs (N, ny) and inputs (N, nu) with the same "
                f"N >= 1 and ny, nu >= 1; got outputs {outputs.shape} and inputs "
                f"{inputs.shape}"
            )
        # Non-finite measurements would reach every fit as NaN: refused here (a
        # concrete array: ValueError naming it; a traced one: eqx.error_if).
        self.outputs = all_finite(outputs, "IODataset: outputs")
        self.inputs = all_finite(inputs, "IODataset: inputs")
        self.dt = sample_time(dt, outputs.shape[-2], "IODataset: dt", outputs.dtype)

    @property
    def n_samples(self) -> int:
        """``N``."""
        return self.outputs.shape[-2]

    @property
    def ts(self) -> Float[Array, " N"]:
        """Sample times ``k dt``, ``k = 0..N-1``."""
        return jnp.arange(self.n_samples, dtype=self.outputs.dtype) * self.dt

    def __getitem__(self, index) -> "IODataset":
        if not isinstance(index, slice) or index.step not in (None, 1):
            raise ValueError(
                "an IODataset is sliced by a contiguous slice of samples, got "
                f"{index!r}"
            )
        return IODataset(self.outputs[index], self.inputs[index], self.dt)


def add_measurement_noise(
    dataset: Dataset, std: ScalarLike | Real[ArrayLike, " n"], key: PRNGKeyArray
) -> Dataset:
    """Add white Gaussian measurement noise of standard deviation `std` to the states.

    **Arguments:** `dataset`, a `Dataset`; `std` >= 0 (scalar, or shape `(n,)` per
    state); `key`, a `jax.random` key.

    **Returns:** a `Dataset` whose `states` are noisy and `clean_states` are not.
    """
    std = jnp.asarray(std, dataset.states.dtype)
    std = eqx.error_if(std, jnp.any(~(std >= 0)), "noise std must be >= 0 and finite")
    noise = jax.random.normal(key, dataset.clean_states.shape, dataset.states.dtype)
    return Dataset(
        dataset.clean_states + std * noise,
        dataset.inputs,
        dataset.dt,
        dataset.clean_states,
    )


def run_experiment(
    params: AbstractSystem,
    x0: Real[ArrayLike, " n"],
    u: Real[ArrayLike, "N m"],
    dt: ScalarLike,
    *,
    noise_std: ScalarLike | Real[ArrayLike, " n"] = 0.0,
    key: PRNGKeyArray | None = None,
    **simulate_kwargs: Any,
) -> Dataset:
    """Run the plant on a sampled input and return the dataset.

    **Arguments:**

    - `params`: any [`jaxcmsd.AbstractSystem`][]; `x0`: shape `(n,)`; `u`: shape
      `(N, m)`; `dt` > 0.
    - `noise_std`: standard deviation of additive measurement noise on the states.
    - `key`: a `jax.random` key, required when `noise_std` is not zero.
    - `simulate_kwargs`: passed to [`jaxcmsd.simulate_plant`][] (solver, tolerances).

    **Returns:** a `Dataset`.

    **Raises:** as `simulate_plant` (the run must not escape); `ValueError` if noise is
    asked for without a key.
    """
    states = simulate_plant(params, x0, u, dt, **simulate_kwargs)
    data = Dataset(states, jnp.asarray(u, states.dtype), dt)
    if isinstance(noise_std, (int, float)) and noise_std == 0:
        return data
    if key is None:
        raise ValueError("key is required when noise_std is not zero")
    return add_measurement_noise(data, noise_std, key)
