"""The data of a gray-box fit in one form (`_Problem`: measured outputs, weights,
inputs held over ``dt`` or an input function of time) and the simulation of a
candidate system over part of the record; `_problem` checks and converts what
`fit_parameters` was given, once."""

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from .._custom_types import all_finite, increasing_times
from .._data import Dataset, IODataset
from .._simulate import simulate_plant
from .._system import AbstractSystem


class _Shifted(AbstractSystem):
    """`system` seen from time `t0` on: the sampled form of `simulate_plant`
    starts every run at ``t = 0``, and a shooting segment starts later."""

    system: AbstractSystem
    t0: jax.Array

    @property
    def n_states(self):
        return self.system.n_states

    @property
    def n_inputs(self):
        return self.system.n_inputs

    def check(self):
        return _Shifted(self.system.check(), self.t0)

    def vector_field(self, t, x, u):
        return self.system.vector_field(t + self.t0, x, u)


class _Problem(eqx.Module):
    """The data in one form: `y` the measured outputs `(T, ny)` at the sample
    instants; `inputs` `(T-1, m)` held over `dt` (sampled form) or `ts` `(T,)`
    with `u_fn` (continuous form); `measure` maps ``(system, x)`` to outputs."""

    y: jax.Array
    weights: jax.Array
    inputs: jax.Array | None
    dt: jax.Array | None
    ts: jax.Array | None
    u_fn: Callable | None = eqx.field(static=True)
    measure: Callable = eqx.field(static=True)
    indices: tuple[int, ...] | None = eqx.field(static=True)
    x_data: jax.Array | None  # the full states when every one is measured, else None

    @property
    def n_times(self) -> int:
        return self.y.shape[0]

    def simulate(self, system, x0, start: int | jax.Array, length: int, integrator):
        """States `(length + 1, n)` and status of a run from sample `start`."""
        if self.u_fn is None:
            u = lax.dynamic_slice_in_dim(self.inputs, start, length)
            shifted = _Shifted(system, jnp.asarray(start, self.dt.dtype) * self.dt)
            return simulate_plant(
                shifted, x0, u, self.dt, integrator=integrator, return_status=True
            )
        ts = lax.dynamic_slice_in_dim(self.ts, start, length + 1)
        return simulate_plant(
            system, x0, self.u_fn, ts=ts, integrator=integrator, return_status=True
        )

    def outputs(self, system, xs):
        return jax.vmap(lambda x: self.measure(system, x))(xs)


def _measure_fn(measure, n: int):
    """``(fn, indices)`` for `measure`: `None` (every state), a sequence of state
    indices, or a callable ``h(system, x) -> (ny,)``."""
    if measure is None:
        idx = tuple(range(n))
    elif callable(measure):
        return measure, None
    else:
        try:
            idx = tuple(int(i) for i in measure)
        except TypeError:
            raise ValueError(
                "measure must be None, a sequence of state indices or a callable "
                f"h(system, x) -> outputs, got {type(measure).__name__}"
            ) from None
        if (
            any(isinstance(i, bool) or not 0 <= int(i) < n for i in measure)
            or not idx
            or len(set(idx)) != len(idx)
        ):
            raise ValueError(
                f"measure must be distinct state indices in 0..{n - 1}, got "
                f"{list(measure)}"
            )
    return _Select(idx), idx


class _Select(eqx.Module):
    """The measurement map that picks state indices (hashable by value, so that
    repeated fits reuse one compiled program)."""

    indices: tuple[int, ...] = eqx.field(static=True)

    def __call__(self, system, x):
        return x[np.asarray(self.indices)]


def _problem(system, data, ts, states, outputs, u_fn, measure, weights) -> _Problem:
    n, m = system.n_states, system.n_inputs
    fn, idx = _measure_fn(measure, n)
    x_data = None
    if data is not None:
        if ts is not None or states is not None or outputs is not None or u_fn:
            raise ValueError(
                "fit_parameters takes either data (a Dataset or IODataset) or "
                "ts=, states= / outputs= and u_fn=, not both"
            )
        if isinstance(data, Dataset):
            if data.states.ndim != 2 or data.states.shape[1] != n:
                raise ValueError(
                    f"data.states must have shape (N+1, {n}) for "
                    f"{type(system).__name__}, got {data.states.shape}"
                )
            if idx is None:
                raise ValueError(
                    "with a Dataset (measured states), measure must be None or state "
                    "indices; a callable measurement map needs an IODataset of "
                    "outputs"
                )
            y = data.states[:, np.asarray(idx)]
            x_data = data.states
            inputs, dt = data.inputs, data.dt
        elif isinstance(data, IODataset):
            if measure is None and data.outputs.shape[1] != n:
                raise ValueError(
                    "an IODataset measures outputs, not states: give measure= (state "
                    "indices or h(system, x)); its outputs have shape "
                    f"{data.outputs.shape} and {type(system).__name__} has {n} states"
                )
            y = data.outputs
            inputs, dt = data.inputs[:-1], data.dt
        else:
            raise ValueError(
                "data must be a jaxcmsd.Dataset (states, held inputs) or "
                f"jaxcmsd.IODataset (outputs, held inputs), got {type(data).__name__}"
            )
        if inputs.shape[1] != m:
            raise ValueError(
                f"data has {inputs.shape[1]} input channel(s); "
                f"{type(system).__name__} has {m}"
            )
        if y.shape[0] < 2:
            raise ValueError(f"the data need at least 2 samples, got {y.shape[0]}")
        dtype = jnp.result_type(float, y, inputs)
        y, inputs = y.astype(dtype), inputs.astype(dtype)
        ts_ = None
        dt = jnp.asarray(dt, dtype)
    else:
        if ts is None or u_fn is None or (states is None) == (outputs is None):
            raise ValueError(
                "without data, fit_parameters needs ts=, u_fn= and one of states= "
                "(T, n) or outputs= (T, ny)"
            )
        if not callable(u_fn):
            raise ValueError("u_fn must be a function t -> (m,)")
        ts_ = jnp.asarray(ts)
        if ts_.ndim != 1 or ts_.shape[0] < 2:
            raise ValueError(f"ts must have shape (T,) with T >= 2, got {ts_.shape}")
        if states is not None:
            states = jnp.asarray(states)
            if states.shape != (ts_.shape[0], n):
                raise ValueError(
                    f"states must have shape ({ts_.shape[0]}, {n}) (one row per time "
                    f"of ts), got {states.shape}"
                )
            if idx is None:
                raise ValueError(
                    "with states=, measure must be None or state indices; a callable "
                    "measurement map takes outputs="
                )
            y, x_data = states[:, np.asarray(idx)], states
        else:
            y = jnp.asarray(outputs)
            y = y[:, None] if y.ndim == 1 else y
            if y.ndim != 2 or y.shape[0] != ts_.shape[0]:
                raise ValueError(
                    f"outputs must have shape ({ts_.shape[0]}, ny), got {y.shape}"
                )
            if measure is None:
                raise ValueError("outputs= needs measure= (indices or h(system, x))")
        dtype = jnp.result_type(float, y, ts_)
        y = y.astype(dtype)
        ts_ = increasing_times(ts_, "fit_parameters: ts", dtype)
        inputs, dt = None, None
    # Full states only where every state is measured: the unmeasured columns of a
    # Dataset are not data (shooting starts and scales come from a simulation).
    if x_data is not None:
        x_data = x_data.astype(dtype) if idx == tuple(range(n)) else None
    y = all_finite(y, "fit_parameters: the measured data")
    ny = y.shape[1]
    if idx is None:
        x_probe = jnp.zeros((n,), dtype)
        out = jax.eval_shape(lambda s: fn(s, x_probe), system)
        if getattr(out, "shape", None) != (ny,):
            raise ValueError(
                f"measure(system, x) must return shape ({ny},) (the outputs' width), "
                f"got {getattr(out, 'shape', type(out))}"
            )
    if weights is None:
        w = jnp.ones((ny,), dtype)
    else:
        w = jnp.asarray(weights, dtype)
        if w.shape != (ny,):
            raise ValueError(
                f"weights must have shape ({ny},) (one per measured output), got "
                f"{w.shape}"
            )
        w = eqx.error_if(
            w,
            ~jnp.all(jnp.isfinite(w) & (w >= 0)) | ~jnp.any(w > 0),
            "fit_parameters: weights must be finite, non-negative and not all zero",
        )
    return _Problem(y, w, inputs, dt, ts_, u_fn, fn, idx, x_data)
