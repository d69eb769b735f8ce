"""Gray-box identification: the physical parameters of any `AbstractSystem` from
measured trajectories, by simulation error, with gradients through diffrax.

`fit_parameters` minimises the (weighted) output error of a simulation of `system`
against the data over the parameters named in `free`, by Levenberg-Marquardt
(optimistix; the Jacobian by forward-mode differentiation through the integrator)
or an optax optimizer (the gradient by reverse mode). What it returns carries the
covariance of the estimate from the Gauss-Newton approximation at the solution,
``cov = s^2 (J^T J)^-1`` with ``s^2 = RSS / (M - q)`` (M residuals, q fitted
values, the initial and shooting states included), and the singular values of the
relative Jacobian that say which parameter combinations the data cannot determine
(`Identifiability`).

**Parametrisation (the documented transform).** The optimizer works on a vector
``z`` of order one, zero at the initial guess ``p0``:

- default: ``p = p0 + s z`` with ``s = |p0|`` (``s = 1`` for ``p0 = 0``);
- `positive`: ``p = p0 exp(z)`` (``p0 > 0`` required; ``p`` stays positive);
- `bounds` ``(lo, hi)``: ``p = lo + (hi - lo) sigmoid(z + logit((p0 - lo) / (hi -
  lo)))`` (``lo < p0 < hi`` required; ``p`` stays inside).

The covariance is mapped to the natural parameters by the transform's derivative
(the delta method).

**Multiple shooting** (`shooting=L`): the record is cut into segments of `L`
sample intervals, each simulated from its own initial state, which is fitted too
(started from the measured state where the data measure it, else from a
simulation at the initial guess). Continuity between segments is imposed by
residuals ``sqrt(continuity) (x_end_j - s_{j+1}) / scale`` (a quadratic penalty:
``scale`` is the range of each state over the initial simulation and the data, so
that the weight is in units of the data's). A segment that escapes cannot spoil
the others, which is what makes long or sensitive records (softening springs,
chaotic responses) fit from poor guesses. The penalty leaves the estimate
slightly off the least-squares one on noisy data, so by default (`polish=True`)
the shooting solution is then refined by single shooting over the whole record;
if that run fails (a chaotic record), the shooting solution is kept and
`ParameterFit.method` says so.

Nothing fails silently: a simulation that escapes or fails during the fit holds
its states (`jaxcmsd.simulate_plant`'s statuses) and gives a large finite
residual that the trust region rejects; the returned fit has a `status`
(`SUCCESS`, `NOT_CONVERGED` when the optimizer ran out of steps, or the failure
of the simulation at the returned parameters) and finite values throughout.
"""

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from . import _status as st
from ._custom_types import (
    all_finite,
    increasing_times,
    is_concrete,
    nonnegative_finite,
)
from ._data import Dataset, IODataset
from ._simulate import Integrator, direct_step, simulate_plant
from ._system import AbstractSystem, as_parameters, get_param, replace_params

__all__ = [
    "Identifiability",
    "ParameterFit",
    "fit_parameters",
    "parameter_identifiability",
]


# --- results ---------------------------------------------------------------------


class Identifiability(eqx.Module):
    """Which parameter combinations the data determine.

    The Jacobian ``J`` of the (weighted) residual with respect to *relative*
    changes of the parameters (column ``i`` is ``p_i dr/dp_i``, so that every
    column is in the units of the data whatever the parameter's scale), divided
    by ``sqrt(M)``: a singular value ``sigma`` is the RMS change of the residual
    caused by a 100 % change along its direction ``v`` (a unit vector over the
    parameters' relative changes). A direction whose singular value is
    negligible against the largest is a combination the data cannot determine:
    e.g. with the input the only excitation, scaling a mass, a damping, the
    stiffnesses and the input's gain together changes nothing.

    **Fields:** `names` (static, the parameters in order); `singular_values`
    `(q,)`, descending; `directions` `(q, q)`, row ``i`` the direction of
    singular value ``i``.
    """

    names: tuple[str, ...] = eqx.field(static=True)
    singular_values: jax.Array
    directions: jax.Array

    @property
    def condition(self):
        """``sigma_max / sigma_min`` (inf if the smallest is 0)."""
        s = self.singular_values
        return jnp.where(s[-1] > 0, s[0] / jnp.where(s[-1] > 0, s[-1], 1), jnp.inf)

    def rank(self, rtol: float = 1e-6):
        """How many directions have ``sigma > rtol sigma_max`` (`rtol` finite and
        ``>= 0``)."""
        rtol = nonnegative_finite(rtol, "rtol")
        s = self.singular_values
        return jnp.sum(s > rtol * s[0])

    def weak(self, rtol: float = 1e-3, min_weight: float = 0.05) -> list[str]:
        """The directions with ``sigma <= rtol sigma_max``, each as a string
        ``"sigma/sigma_max = 2e-09: 0.45 dm/m + 0.45 dc/c - ..."`` over the
        parameters whose weight is at least `min_weight` (concrete values only;
        `rtol` finite and ``>= 0``)."""
        rtol = nonnegative_finite(rtol, "rtol")
        s = np.asarray(self.singular_values)
        v = np.asarray(self.directions)
        out = []
        for i in np.flatnonzero(s <= rtol * s[0]):
            w = v[i] * np.sign(v[i][np.argmax(np.abs(v[i]))])
            terms = [
                f"{w[j]:+.3f} d{n}/{n}"
                for j, n in enumerate(self.names)
                if abs(w[j]) >= min_weight
            ]
            out.append(f"sigma/sigma_max = {s[i] / s[0]:.2g}: " + " ".join(terms))
        return out

    def to_json(self, rtol: float = 1e-3) -> dict:
        """This result as plain Python values (dicts, lists, numbers), ready for
        `json.dump`."""
        return {
            "names": list(self.names),
            "singular_values": np.asarray(self.singular_values).tolist(),
            "condition": float(self.condition),
            "weak_directions": self.weak(rtol),
        }


class ParameterFit(eqx.Module):
    """What `fit_parameters` returns.

    **Fields:**

    - `system`: the fitted system (the free parameters replaced, as arrays).
    - `x0`: the initial state of the returned fit, `(n,)` (fitted with
      ``fit_x0=True``, else as given or measured).
    - `names`: the fitted parameter entries (static): the names in `free`, an
      array parameter as ``name[i]``.
    - `values`: their fitted values, `(q,)`.
    - `covariance`: their covariance, `(q, q)` (the initial state's uncertainty
      marginalised); rows of undetermined parameters (loading on a direction the
      data cannot determine) are inf.
    - `x0_stderr`: standard errors of the fitted initial state, `(n,)` (zeros when
      it is not fitted).
    - `residual`: the final weighted residual over the record, `(T, ny)` (zero
      where no data are compared).
    - `rmse`: the RMS of the unweighted output error per output, `(ny,)`.
    - `noise_std`: the estimate ``s = sqrt(RSS / (M - q))`` of the weighted noise.
    - `history`: the loss (sum of squared weighted residuals) after each
      iteration, `(max_steps + 1,)` (entry 0: the initial guess; held after the
      last step).
    - `num_steps`: the iterations taken.
    - `identifiability`: an [`jaxcmsd.Identifiability`][] at the solution.
    - `method`: ``"single shooting"``, ``"multiple shooting"`` or ``"multiple
      shooting, then single shooting"`` (static, what produced the values;
      under `vmap` the last can also mean that some members kept the shooting
      solution: see `polished`).
    - `polished`: whether the single-shooting refinement was kept.
    - `status`: `SUCCESS`; `NOT_CONVERGED` (the optimizer ran out of steps);
      `ESCAPED`, `SOLVER_FAILED` or `NONFINITE` (the simulation at the returned
      parameters failed). See `jaxcmsd.status_name`.

    `stderr` and `correlation` are derived: ``{name: standard error}`` and the
    correlation matrix `(q, q)`.
    """

    system: AbstractSystem
    x0: jax.Array
    names: tuple[str, ...] = eqx.field(static=True)
    values: jax.Array
    covariance: jax.Array
    x0_stderr: jax.Array
    residual: jax.Array
    rmse: jax.Array
    noise_std: jax.Array
    history: jax.Array
    num_steps: jax.Array
    identifiability: Identifiability
    method: str = eqx.field(static=True)
    polished: jax.Array
    status: jax.Array

    @property
    def stderr(self) -> dict:
        """``{name: standard error}``; Python floats for a single concrete fit,
        arrays for a batch of fits (`vmap`); inf for an undetermined parameter."""
        se = jnp.sqrt(jnp.diagonal(self.covariance, axis1=-2, axis2=-1))
        if is_concrete(se) and se.ndim == 1:
            return {n: float(v) for n, v in zip(self.names, np.asarray(se))}
        return {n: se[..., i] for i, n in enumerate(self.names)}

    @property
    def correlation(self):
        """The correlation matrix of the fitted parameters, `(q, q)` (rows of
        undetermined parameters are zero off the diagonal)."""
        se = jnp.sqrt(jnp.diagonal(self.covariance, axis1=-2, axis2=-1))
        ok = jnp.isfinite(se) & (se > 0)
        safe = jnp.where(ok, se, 1.0)
        c = self.covariance / (safe[..., :, None] * safe[..., None, :])
        both = ok[..., :, None] & ok[..., None, :]
        eye = jnp.eye(se.shape[-1], dtype=bool)
        return jnp.where(eye, 1.0, jnp.where(both, c, 0.0))

    def intervals(self, level: float = 0.95) -> dict:
        """``{name: (low, high)}``: the normal-approximation confidence intervals
        at `level` (concrete single fits)."""
        from statistics import NormalDist

        z = NormalDist().inv_cdf(0.5 + level / 2)
        se = self.stderr
        return {
            n: (float(v) - z * se[n], float(v) + z * se[n])
            for n, v in zip(self.names, np.asarray(self.values))
        }


# --- the problem: data, measurement, simulation ----------------------------------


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


# --- the parametrisation ---------------------------------------------------------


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


# --- the optimizers --------------------------------------------------------------


def _tolerances(dtype, rtol, atol):
    default = (1e-10, 1e-12) if jnp.dtype(dtype).itemsize >= 8 else (1e-5, 1e-7)
    return (default[0] if rtol is None else rtol, default[1] if atol is None else atol)


def _lm_solver(rtol, atol):
    """optimistix's Levenberg-Marquardt with a bolder trust region: its damping
    falls 100-fold after a step that achieves over 75 % of the predicted reduction
    (optimistix's default: 3.5-fold above 99 %), so that it becomes Gauss-Newton
    within a few steps on a well-posed fit, in far fewer iterations to the same
    solution (a rejected step still shrinks the region 4-fold)."""
    import optimistix as optx

    solver = optx.LevenbergMarquardt(rtol=rtol, atol=atol)
    region = optx.ClassicalTrustRegion(high_cutoff=0.75, high_constant=100.0)
    return eqx.tree_at(lambda s: s.search, solver, region)


def _levenberg_marquardt(residual, z0, max_steps: int, rtol, atol):
    """`optimistix.LevenbergMarquardt`, stepped by hand so that the loss of every
    iteration is kept. Returns ``(z, history, steps, converged)``.

    Besides optimistix's own test (an accepted step that changes the parameters and
    the residual by less than ``atol + rtol |.|``), the fit has converged when it
    has *stalled at its rounding floor*: the two steps tried since the last accepted
    one were both rejected, and that step lowered the loss by at most `rtol`
    relative or left every residual within `atol` (an exact fit). At a
    least-squares minimum the predicted reductions fall below the loss's rounding
    error, every further trial is rejected and the trust region shrinks 4-fold at a
    time until optimistix's test passes, iterations that change nothing (the loss
    identical to the last digit)."""
    import optimistix as optx

    solver = _lm_solver(rtol, atol)
    fn = eqx.filter_closure_convert(lambda z, args: (residual(z), None), z0, None)
    f_struct, aux_struct = fn.out_struct
    opts, tags = {}, frozenset()
    state = solver.init(fn, z0, None, opts, f_struct, aux_struct, tags)
    dynamic, static = eqx.partition(state, eqx.is_array)
    loss0 = jnp.sum(residual(z0) ** 2)
    history = jnp.full((max_steps + 1,), loss0)
    inf = jnp.asarray(jnp.inf, loss0.dtype)

    def cond(carry):
        _, _, k, done, _, _ = carry
        return (~done) & (k < max_steps)

    def body(carry):
        z, dynamic, k, _, history, drop = carry
        state = eqx.combine(static, dynamic)
        z, state, _ = solver.step(fn, z, None, opts, state, tags)
        done, result = solver.terminate(fn, z, None, opts, state, tags)
        # The loss at the accepted point (optimistix keeps its residual): no extra
        # simulation for the history.
        loss = jnp.sum(state.f_info.residual**2)
        previous = history[k]
        changed = loss < previous
        drop = jnp.where(changed, (previous - loss) / jnp.maximum(previous, 1e-300),
                         drop)  # fmt: skip
        floor = (drop <= rtol) | (jnp.max(jnp.abs(state.f_info.residual)) <= atol)
        stalled = (
            (state.num_accepted_steps >= 2)
            & (state.num_steps_since_acceptance >= 2)
            & floor
        )
        done = done | stalled | (result != optx.RESULTS.successful)
        history = history.at[k + 1].set(loss)
        dynamic = eqx.partition(state, eqx.is_array)[0]
        return z, dynamic, k + 1, done, history, drop

    init = (z0, dynamic, jnp.asarray(0), jnp.asarray(False), history, inf)
    z, _, k, done, history, _ = lax.while_loop(cond, body, init)
    history = jnp.where(jnp.arange(max_steps + 1) > k, history[k], history)
    return z, history, k, done


def _optax(optimizer, residual, z0, max_steps: int):
    """`max_steps` of an optax optimizer on ``sum(residual^2)``; the best iterate
    is kept. Returns ``(z, history, steps, converged)``."""
    import optax

    def loss_fn(z):
        return jnp.sum(residual(z) ** 2)

    def body(carry, _):
        z, opt_state, best, best_loss = carry
        loss, grad = jax.value_and_grad(loss_fn)(z)
        grad = jnp.where(jnp.isfinite(grad), grad, 0.0)
        better = jnp.isfinite(loss) & (loss < best_loss)
        best, best_loss = jnp.where(better, z, best), jnp.where(better, loss, best_loss)
        updates, opt_state = optimizer.update(
            grad, opt_state, z, value=loss, grad=grad, value_fn=loss_fn
        )
        return (optax.apply_updates(z, updates), opt_state, best, best_loss), loss

    init = (z0, optimizer.init(z0), z0, jnp.asarray(jnp.inf, z0.dtype))
    (z, _, best, best_loss), losses = lax.scan(body, init, None, length=max_steps)
    last = loss_fn(z)
    best = jnp.where(last < best_loss, z, best)
    history = jnp.concatenate([losses, jnp.minimum(last, best_loss)[None]])
    history = lax.cummin(jnp.where(jnp.isfinite(history), history, jnp.inf))
    return best, history, jnp.asarray(max_steps), jnp.asarray(True)


# --- the fit ---------------------------------------------------------------------


def _segments(n_times: int, length: int | None):
    """Shooting segments: starts `(S,)`, and per segment the samples it is scored
    on (a mask `(S, L + 1)`) and the local index of the next segment's start."""
    last = n_times - 1
    if length is None or length >= last:
        return np.array([0]), np.ones((1, last + 1), bool), np.array([last]), last
    starts = list(range(0, last - length + 1, length))
    if starts[-1] + length < last:
        starts.append(last - length)  # equal lengths: the last one overlaps
    starts = np.asarray(starts)
    nominal = np.minimum(np.arange(len(starts)) * length, last)
    ends = np.append(nominal[1:], last + 1)
    local = np.arange(length + 1)
    glob = starts[:, None] + local[None, :]
    mask = (glob >= nominal[:, None]) & (glob < ends[:, None])
    nxt = np.append(nominal[1:] - starts[:-1], length)
    return starts, mask, nxt, length


def fit_parameters(
    system: AbstractSystem,
    data: Dataset | IODataset | None = None,
    *,
    free: Sequence[str],
    ts=None,
    states=None,
    outputs=None,
    u_fn: Callable | None = None,
    x0=None,
    fit_x0: bool = False,
    positive: Sequence[str] = (),
    bounds: Mapping[str, tuple[float, float]] | None = None,
    weights=None,
    measure: Sequence[int] | Callable | None = None,
    shooting: int | None = None,
    continuity: float = 100.0,
    polish: bool = True,
    optimizer: Any = "levenberg_marquardt",
    max_steps: int = 100,
    rtol: float | None = None,
    atol: float | None = None,
    integrator: Integrator | None = None,
) -> ParameterFit:
    """Fit the parameters `free` of `system` to measured trajectories by
    simulation error: Levenberg-Marquardt (optimistix; the Jacobian by forward-mode
    differentiation through the integrator) or an optax optimizer, with the
    covariance of the estimate from the Gauss-Newton approximation at the solution
    and the identifiability of the parameters. How to set up a fit, multiple
    shooting and what the statuses mean: [gray-box fitting](../guides/greybox.md).

    The optimizer works on a vector ``z`` of order one, zero at the initial guess
    ``p0``: by default ``p = p0 + |p0| z`` (``p0 + z`` for ``p0 = 0``); with
    `positive`, ``p = p0 exp(z)`` (``p0 > 0``; ``p`` stays positive); with `bounds`
    ``(lo, hi)``, ``p = lo + (hi - lo) sigmoid(z + logit((p0 - lo) / (hi - lo)))``
    (``lo < p0 < hi``; ``p`` stays inside). The covariance is mapped back by the
    transform's derivative.

    ```python
    import jax
    import jax.numpy as jnp
    import jaxcmsd as jc
    from jaxcmsd.systems import CMSDParams

    truth = CMSDParams()
    u = jc.multisine(jax.random.key(0), 300, 0.01, n_channels=2)
    data = jc.run_experiment(truth, jnp.zeros(4), u, 0.01)
    guess = jc.replace_params(truth, {"k1": 1.3 * truth.k1, "k2": 0.7 * truth.k2})
    fit = jc.fit_parameters(guess, data, free=("k1", "k2"), positive=("k1", "k2"))
    print(fit.names, fit.values, fit.stderr)  # the estimates, their standard errors
    ```

    **Arguments:**

    - `system`: any [`jaxcmsd.AbstractSystem`][], holding the initial guess; the
      parameters not in `free` stay fixed.
    - `data`: a [`jaxcmsd.Dataset`][] (measured states ``(N+1, n)``, inputs
      ``(N, m)`` held by zero-order hold over `dt`) or a [`jaxcmsd.IODataset`][]
      (outputs ``(N, ny)`` at ``k dt``, inputs held likewise; needs `measure`).
      Or `None` with the continuous form: `ts` `(T,)`, `states` `(T, n)` (or
      `outputs` `(T, ny)` with `measure`) and `u_fn(t) -> (m,)`.
    - `free`: parameter names as for `jaxcmsd.get_param` (``"k1"``,
      ``"params.k"``); floating scalars or arrays.
    - `x0`: the initial state (default: the first measured state; required when
      the data do not measure every state). `fit_x0=True` fits it too.
    - `positive`: names of parameters kept positive; `bounds`: name -> ``(lo,
      hi)`` (the transforms above).
    - `weights`: `(ny,)` non-negative weights of the outputs (e.g. ``1 / noise
      std``); default ones. The covariance assumes the weighted errors share one
      variance, which `noise_std` estimates.
    - `measure`: `None` (every state measured), state indices (only those
      measured), or ``h(system, x) -> (ny,)`` (outputs; the map may use the
      system's fields, e.g. an output offset).
    - `shooting`: segment length in sample intervals for multiple shooting
      (default: single shooting); `continuity`: its penalty weight; `polish`:
      refine by single shooting afterwards.
    - `optimizer`: ``"levenberg_marquardt"`` (optimistix, default) or an optax
      `GradientTransformation` (run for `max_steps`, the best iterate kept).
    - `max_steps`: optimizer iterations (per stage; 0 evaluates the covariance
      and identifiability at the initial guess); `rtol`, `atol`: the
      Levenberg-Marquardt tolerances, finite and ``>= 0`` (default ``1e-10, 1e-12``
      in float64, ``1e-5, 1e-7`` in float32).
    - `integrator`: a [`jaxcmsd.Integrator`][] (default `Integrator()`); with
      Levenberg-Marquardt its adjoint becomes `diffrax.ForwardMode()` (the
      Jacobian is taken forwards, also for the covariance).

    **Returns:** a [`jaxcmsd.ParameterFit`][] (`.system`, `.stderr`, `.status`,
    ...), in the data's dtype. `vmap` it over datasets for a batch of fits; inside
    your own `jax.jit`, pass the system and the data as arguments rather than
    closing over them (closed-over arrays become constants that XLA folds through
    the simulation, which makes the compile much slower).

    **Raises:** `ValueError` at trace time for an unknown or non-floating
    parameter, shapes that do not fit, a missing `x0`, a transform on a
    parameter not in `free` or an initial value outside its transform's range,
    or bad options (among them an `rtol` or `atol` that is negative, NaN or
    infinite); `eqx.error_if` for non-finite data or bad weights.
    """
    if not isinstance(system, AbstractSystem):
        raise ValueError(
            f"system must be a jaxcmsd.AbstractSystem, got {type(system).__name__}"
        )
    for name, value, low in (("max_steps", max_steps, 0), ("shooting", shooting, 1)):
        if value is None and name == "shooting":
            continue
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise ValueError(f"{name} must be an int, got {value!r}")
        if value < low:
            raise ValueError(f"{name} must be >= {low}, got {value}")
    if not (np.isfinite(continuity) and continuity > 0):
        raise ValueError(f"continuity must be positive and finite, got {continuity}")
    rtol = None if rtol is None else nonnegative_finite(rtol, "rtol")
    atol = None if atol is None else nonnegative_finite(atol, "atol")
    lm = isinstance(optimizer, str)
    if lm and optimizer != "levenberg_marquardt":
        raise ValueError(
            "optimizer must be 'levenberg_marquardt' or an optax "
            f"GradientTransformation, got {optimizer!r}"
        )
    if not lm and not (hasattr(optimizer, "init") and hasattr(optimizer, "update")):
        raise ValueError(
            f"optimizer must be an optax GradientTransformation, got {optimizer!r}"
        )
    free, shapes, names, p0, kinds, los, his = _free_entries(
        system, free, positive, bounds
    )
    problem = _problem(system, data, ts, states, outputs, u_fn, measure, weights)
    dtype = problem.y.dtype
    # Work in float64 when it is on (float32 data get a float32 fit back): the
    # optimizers' internal scalars are float64 then, and optimistix cannot mix.
    work = jnp.result_type(float)
    problem = _cast(problem, work)
    n = system.n_states
    if x0 is None:
        if problem.x_data is None:
            raise ValueError(
                "x0 is required when the data do not measure every state (give the "
                "initial state, or a guess of it with fit_x0=True)"
            )
        x0 = problem.x_data[0]
    x0 = jnp.asarray(x0, work)
    if x0.shape != (n,):
        raise ValueError(f"x0 must have shape ({n},), got {x0.shape}")
    integrator = Integrator() if integrator is None else integrator
    if not isinstance(integrator, Integrator):
        raise ValueError(
            f"integrator must be a jaxcmsd.Integrator, got {type(integrator).__name__}"
        )
    forward = _forward_mode(integrator)
    if lm:
        integrator = forward
    else:
        import optax

        optimizer = optax.with_extra_args_support(optimizer)
    rtol, atol = _tolerances(dtype, rtol, atol)
    transform = _Transform(
        p0.astype(work), kinds, jnp.asarray(los, work), jnp.asarray(his, work)
    )
    fit = _fit(
        as_parameters(system), problem, free, shapes, names, transform, x0,
        bool(fit_x0), shooting, jnp.asarray(continuity, work), bool(polish),
        None if lm else optimizer, int(max_steps), rtol, atol, integrator, forward,
    )  # fmt: skip
    return _cast(fit, dtype)


def _cast(tree, dtype):
    """`tree` with its floating arrays in `dtype`."""
    return jax.tree.map(
        lambda a: a.astype(dtype) if eqx.is_inexact_array(a) else a, tree
    )


def _forward_mode(integrator: Integrator) -> Integrator:
    """`integrator` made forward-mode differentiable: Jacobians are taken forwards
    (Levenberg-Marquardt, the covariance), and diffrax's default adjoint is
    reverse-mode only. A direct fixed step (`Integrator.fixed_step()`) keeps its
    direct path: an explicit Runge-Kutta step with unrolled stages (the default)
    differentiates forwards as it is, and diffrax's step gets its stage loop as a
    plain loop (what `ForwardMode` would choose, without `diffeqsolve`'s overhead
    per interval); anything else gets `diffrax.ForwardMode()`."""
    solver = integrator.solver
    if direct_step(integrator) and isinstance(solver, diffrax.AbstractRungeKutta):
        if solver.scan_kind is None:
            solver = eqx.tree_at(
                lambda s: s.scan_kind, solver, "lax", is_leaf=lambda x: x is None
            )
        return integrator.replace(solver=solver)
    return integrator.replace(adjoint=diffrax.ForwardMode())


@eqx.filter_jit
def _fit(
    system, problem, free, shapes, names, transform, x0, fit_x0, shooting,
    continuity, polish, optimizer, max_steps, rtol, atol, integrator, forward,
):  # fmt: skip
    dtype = problem.y.dtype
    n = system.n_states
    q = transform.p0.shape[0]
    T = problem.n_times

    def system_of(z_p):
        return _with_values(system, free, shapes, transform(z_p))

    spread = None if problem.x_data is None else jnp.std(problem.x_data, axis=0)
    x_scale = jnp.maximum(jnp.abs(x0), jnp.ones_like(x0) if spread is None else spread)
    x_scale = jnp.maximum(x_scale, jnp.asarray(1e-6, dtype))

    def run(residual_of, z0):
        if optimizer is None:
            return _levenberg_marquardt(residual_of, z0, max_steps, rtol, atol)
        return _optax(optimizer, residual_of, z0, max_steps)

    # Single shooting: z = (z_p, z_x0 if fitted).
    def single(z, integ=integrator):
        sys = system_of(z[:q])
        start = x0 + x_scale * z[q:] if fit_x0 else x0
        xs, code = problem.simulate(sys, start, 0, T - 1, integ)
        err = (problem.outputs(sys, xs) - problem.y) * problem.weights
        return err, code, sys, start

    def single_residual(z, integ=integrator):
        return single(z, integ)[0].reshape(-1)

    def single_assessed(z):
        # The run at `z` and its Jacobian from one forward pass: the primal of the
        # Jacobian's pass is the run itself (a separate run would be another copy of
        # the simulation in the compiled program: longer to compile, longer to run).
        # Only where the fit's integrator is the forward-mode one (Levenberg-
        # Marquardt); an optax fit runs its own integrator, as it was fitted with.
        if optimizer is not None:
            assessed = _assess(lambda z: (single_residual(z, forward), None), z)
            return single(z), assessed[:4]

        def with_run(z):
            err, code, _, start = single(z, forward)
            return err.reshape(-1), (err, code, start)

        cov, bad, jac, m_res, (err, code, start) = _assess(with_run, z)
        return (err, code, system_of(z[:q]), start), (cov, bad, jac, m_res)

    z_init = jnp.zeros((q + (n if fit_x0 else 0),), dtype)
    single_only = shooting is None or shooting >= T - 1
    if single_only:
        z, history, steps, converged = run(single_residual, z_init)
        method = "single shooting"
        polished = jnp.asarray(True)
        (err, code, fitted, start), (cov_z, undetermined, jac, m_res) = (
            single_assessed(z)
        )
        ident = _identifiability(names, jac[:, :q], z[:q], transform)
        n_fitted = q + (n if fit_x0 else 0)
        x0_var = jnp.diagonal(cov_z)[q:] * x_scale**2 if fit_x0 else None
        x0_bad = undetermined[q:] if fit_x0 else None
    else:
        starts, mask, nxt, length = _segments(T, shooting)
        n_seg = len(starts)
        # Segment starts: the measured states where the data have them, else a run at
        # the initial guess (held finite if it escapes).
        if problem.x_data is None:
            data_states, _ = problem.simulate(system, x0, 0, T - 1, integrator)
            s_init = data_states[starts]
            if problem.indices is not None:
                idx = np.asarray(problem.indices)
                s_init = s_init.at[:, idx].set(problem.y[starts])
        else:
            data_states = problem.x_data
            s_init = data_states[starts]
        s_init = s_init.at[0].set(x0)
        scale = jnp.maximum(
            jnp.max(data_states, 0) - jnp.min(data_states, 0), jnp.asarray(1e-6, dtype)
        )
        # The penalty in units of the weighted data: a defect of the size of a
        # state's range weighs like `continuity` samples of typical output error.
        c_weight = (
            jnp.sqrt(continuity)
            * jnp.mean(problem.weights * jnp.std(problem.y, 0))
            / scale
        )
        windows = jnp.asarray(starts[:, None] + np.arange(length + 1)[None, :])
        y_seg, m_seg = problem.y[windows], jnp.asarray(mask)

        def states_of(z):
            s = s_init + scale * z[q:].reshape(n_seg, n)
            return s if fit_x0 else s.at[0].set(x0)

        ctx = _ShootingContext(
            system, problem, transform, jnp.asarray(starts), jnp.asarray(nxt),
            forward,
        )  # fmt: skip
        static = (free, shapes, length)

        def shooting_parts(z):
            sys = system_of(z[:q])
            s = states_of(z)
            ys, ends = _shoot(z[:q], s, ctx, static=static)  # (S, L+1, ny), (S, n)
            err = (ys - y_seg) * problem.weights * m_seg[..., None]
            defects = (ends[:-1] - s[1:]) * c_weight
            return err, defects, sys, s

        def shooting_residual(z):
            err, defects, _, _ = shooting_parts(z)
            return jnp.concatenate([err.reshape(-1), defects.reshape(-1)])

        zs, hist_s, steps_s, conv_s = run(
            shooting_residual, jnp.zeros((q + n * n_seg,), dtype)
        )
        err_s, _, fitted_s, s_fit = shooting_parts(zs)
        # The shooting residual on the record: each sample from its own segment.
        err_s = (
            jnp.zeros_like(problem.y)
            .at[windows.reshape(-1)]
            .add(err_s.reshape(-1, err_s.shape[-1]))
        )
        cov_s, und_s, jac_s, _, _ = _assess(lambda z: (shooting_residual(z), None), zs)
        ident = _identifiability(names, jac_s[:, :q], zs[:q], transform)
        start_s = s_fit[0]
        seg0 = slice(q, q + n)
        x0_var_s = jnp.diagonal(cov_s)[seg0] * scale**2
        method = "multiple shooting"
        z, history, steps, converged = zs[:q], hist_s, steps_s, conv_s
        err, fitted, start, polished = err_s, fitted_s, start_s, jnp.asarray(False)
        # The segments' own statuses at the solution (a failed one holds its
        # states, so the residual alone would not say).
        codes = jax.vmap(
            lambda t0, s_j: problem.simulate(fitted_s, s_j, t0, length, integrator)[1]
        )(jnp.asarray(starts), s_fit)
        code = jnp.max(codes).astype(jnp.int32)
        n_fitted = q + n * n_seg - (0 if fit_x0 else n)
        cov_z, undetermined = cov_s, und_s
        x0_var, x0_bad = x0_var_s, und_s[seg0]
        if polish:
            method = "multiple shooting, then single shooting"
            z_ms = jnp.concatenate(
                [zs[:q], (start_s - x0) / x_scale if fit_x0 else jnp.zeros((0,), dtype)]
            )
            z_p, hist_p, steps_p, conv_p = run(single_residual, z_ms)
            (err_p, code_p, fitted_p, start_p), (cov_p, und_p, jac_p, _) = (
                single_assessed(z_p)
            )
            err_ms, code_ms, _, _ = single(z_ms)
            base = jnp.where(code_ms == st.SUCCESS, jnp.sum(err_ms**2), jnp.inf)
            keep = (code_p == st.SUCCESS) & (jnp.sum(err_p**2) <= base)
            ident_p = _identifiability(names, jac_p[:, :q], z_p[:q], transform)

            def pick(a, b):
                return jax.tree.map(lambda u, v: jnp.where(keep, u, v), a, b)

            z = pick(z_p[:q], zs[:q])
            history, converged = pick(hist_p, hist_s), pick(conv_p, conv_s)
            steps = jnp.where(keep, steps_s + steps_p, steps_s)
            err, fitted, start = pick((err_p, fitted_p, start_p), (err, fitted, start))
            cov_z = pick(cov_p[:q, :q], cov_s[:q, :q])
            undetermined = pick(und_p[:q], und_s[:q])
            if fit_x0:
                x0_var = pick(jnp.diagonal(cov_p)[q:] * x_scale**2, x0_var_s)
                x0_bad = pick(und_p[q:], x0_bad)
            ident = pick(ident_p, ident)
            n_fitted = jnp.where(keep, q + (n if fit_x0 else 0), n_fitted)
            polished = keep
            code = jnp.where(keep, code_p, code)

    p = transform(z[:q])
    dp = jax.jacfwd(transform)(z[:q]).diagonal()
    cov_p = cov_z[:q, :q] * dp[:, None] * dp[None, :]
    bad = undetermined[:q]
    cov_p = jnp.where(bad[:, None] | bad[None, :], jnp.inf, cov_p)
    if fit_x0:
        x0_se = jnp.sqrt(jnp.where(x0_bad, jnp.inf, x0_var))
    else:
        x0_se = jnp.zeros((n,), dtype)
    raw = err / jnp.where(problem.weights > 0, problem.weights, 1.0)
    rmse = jnp.sqrt(jnp.mean(raw**2, axis=0))
    dof = jnp.maximum(err.size - n_fitted, 1)
    noise_std = jnp.sqrt(jnp.sum(err**2) / dof)
    status = jnp.where(
        code != st.SUCCESS, code, jnp.where(converged, st.SUCCESS, st.NOT_CONVERGED)
    ).astype(jnp.int32)
    return ParameterFit(
        system=fitted,
        x0=start,
        names=names,
        values=p,
        covariance=cov_p,
        x0_stderr=x0_se,
        residual=err,
        rmse=rmse,
        noise_std=noise_std,
        history=history,
        num_steps=jnp.asarray(steps, jnp.int32),
        identifiability=ident,
        method=method,
        polished=polished,
        status=status,
    )


class _ShootingContext(eqx.Module):
    """What every shooting segment needs (arrays: passed to `_shoot` as an
    argument, never closed over, so that its custom JVP sees them)."""

    system: AbstractSystem
    problem: _Problem
    transform: _Transform
    starts: jax.Array
    nxt: jax.Array
    integrator: Integrator


def _segment(z_p, s_j, start, nxt_j, ctx: _ShootingContext, static):
    """One segment: its outputs `(L+1, ny)` and its state at the next segment's
    start `(n,)`."""
    free, shapes, length = static
    sys = _with_values(ctx.system, free, shapes, ctx.transform(z_p))
    xs, _ = ctx.problem.simulate(sys, s_j, start, length, ctx.integrator)
    return ctx.problem.outputs(sys, xs), xs[nxt_j]


def _shoot_primal(z_p, s, ctx, static):
    def one(s_j, start, nxt_j):
        return _segment(z_p, s_j, start, nxt_j, ctx, static)

    return jax.vmap(one)(s, ctx.starts, ctx.nxt)


@eqx.filter_custom_jvp
def _shoot(z_p, s, ctx, *, static):
    """Every segment's outputs and end state. Its JVP uses the structure: segment
    ``j`` depends on the parameters and its own start ``s_j`` only, so the
    per-segment Jacobians (``q + n`` forward directions each, all segments in one
    `vmap`) give the Jacobian of the whole shooting residual at the cost of
    ``q + n`` simulations of the record, not ``q + n S``."""
    return _shoot_primal(z_p, s, ctx, static)


@_shoot.def_jvp
def _shoot_jvp(primals, tangents, *, static):
    z_p, s, ctx = primals
    t_p, t_s, _ = tangents
    out = _shoot_primal(z_p, s, ctx, static)

    def one(s_j, start, nxt_j):
        return jax.jacfwd(
            lambda zp, sj: _segment(zp, sj, start, nxt_j, ctx, static), argnums=(0, 1)
        )(z_p, s_j)

    # For each output (outputs, end state): its Jacobians (d/dz_p, d/ds_j).
    jac_ys, jac_end = jax.vmap(one)(s, ctx.starts, ctx.nxt)
    t_p = jnp.zeros_like(z_p) if t_p is None else t_p
    t_s = jnp.zeros_like(s) if t_s is None else t_s

    def apply(jac):
        d_p, d_s = jac
        return jnp.einsum("s...q,q->s...", d_p, t_p) + jnp.einsum(
            "s...n,sn->s...", d_s, t_s
        )

    return out, (apply(jac_ys), apply(jac_end))


def _assess(residual, z):
    """Gauss-Newton covariance, undetermined entries, Jacobian and residual size at
    `z`, and the `aux` of ``residual(z) -> (r, aux)``. The residual itself (and
    `aux`) come from the Jacobian's own forward pass: one run, not two."""

    def both(z):
        r, aux = residual(z)
        return r, (r, aux)

    jac, (r, aux) = jax.jacfwd(both, has_aux=True)(z)
    cov, bad = _gauss_newton_covariance(jac, jnp.sum(r**2), r.size)
    return cov, bad, jac, r.size, aux


def _identifiability(names, jac, z_p, transform) -> Identifiability:
    """Singular values of the relative Jacobian ``p dr/dp / sqrt(M)`` from the
    Jacobian `jac` `(M, q)` with respect to the transformed parameters `z_p`."""
    p = transform(z_p)
    dp = jax.jacfwd(transform)(z_p).diagonal()
    safe = jnp.where(dp != 0, dp, 1.0)
    # d r / d log p = p dr/dp = (p / dp) dr/dz; a zero parameter: dr/dp itself.
    col = jnp.where(p == 0, 1.0, p) / safe
    _, sv, vt = jnp.linalg.svd(jac * col / jnp.sqrt(jac.shape[0]), full_matrices=False)
    return Identifiability(names, sv, vt)


def _gauss_newton_covariance(jac, rss, m_res, rtol=None):
    """``s^2 (J^T J)^-1`` by the SVD of `J` `(M, q)`, and which of the `q` entries
    load on a direction the data do not determine (``sigma <= rtol sigma_max``,
    default ``rtol = sqrt(eps)``): their variance is infinite, not the pseudo-
    inverse's zero."""
    q = jac.shape[1]
    eps = jnp.finfo(jac.dtype).eps
    rtol = jnp.sqrt(eps) if rtol is None else rtol
    _, s, vt = jnp.linalg.svd(jac, full_matrices=False)
    ok = s > rtol * s[0]
    inv = jnp.where(ok, 1.0 / jnp.where(ok, s, 1.0) ** 2, 0.0)
    s2 = rss / jnp.maximum(m_res - q, 1)
    cov = (vt.T * inv) @ vt * s2
    loads = jnp.any(~ok[:, None] & (jnp.abs(vt) > 1e-6), axis=0)
    return cov, loads


def parameter_identifiability(
    system: AbstractSystem,
    data: Dataset | IODataset | None = None,
    *,
    free: Sequence[str],
    ts=None,
    states=None,
    outputs=None,
    u_fn: Callable | None = None,
    x0=None,
    weights=None,
    measure: Sequence[int] | Callable | None = None,
    integrator: Integrator | None = None,
) -> Identifiability:
    """The [`jaxcmsd.Identifiability`][] of `free` at the parameters of `system`,
    without fitting: which combinations an experiment like `data` can determine
    (experiment design). Arguments as for `fit_parameters`; only the inputs,
    times and the shape of the data matter, not their values.

    It is [`jaxcmsd.fit_parameters`][] with ``max_steps=0``: one simulation and its
    Jacobian at the parameters of `system` (where `x0` is not given, it is the
    first measured state, so that value of the data is used). How to read the
    result: [gray-box fitting](../guides/greybox.md#identifiability).

    **Arguments** (as for [`jaxcmsd.fit_parameters`][]):

    - `system`: any [`jaxcmsd.AbstractSystem`][], at the parameters to assess.
    - `data`: a [`jaxcmsd.Dataset`][] or [`jaxcmsd.IODataset`][] (with
      `measure`), or `None` with `ts` `(T,)`, `states` `(T, n)` (or `outputs`
      `(T, ny)` with `measure`) and `u_fn(t) -> (m,)`.
    - `free`: the parameter names (as for [`jaxcmsd.get_param`][]); floating
      scalars or arrays, an array contributing one entry per element.
    - `x0`: the initial state `(n,)` (default: the first measured state; required
      when the data do not measure every state).
    - `weights`: `(ny,)` non-negative output weights (default ones).
    - `measure`: `None`, state indices, or ``h(system, x) -> (ny,)``.
    - `integrator`: a [`jaxcmsd.Integrator`][] (its adjoint becomes forward mode).

    **Returns:** a [`jaxcmsd.Identifiability`][] over the ``q`` entries of `free`:
    `names` (``"k1"``, or ``"name[i]"`` for the elements of an array parameter),
    `singular_values` `(q,)` (descending) and `directions` `(q, q)` of the
    relative Jacobian, in the data's dtype.

    **Raises:** as [`jaxcmsd.fit_parameters`][]: `ValueError` at trace time for an
    unknown or non-floating parameter, shapes that do not fit or a missing `x0`;
    `eqx.error_if` for non-finite data or bad weights.
    """
    fit = fit_parameters(
        system, data, free=free, ts=ts, states=states, outputs=outputs, u_fn=u_fn,
        x0=x0, weights=weights, measure=measure, max_steps=0, integrator=integrator,
    )  # fmt: skip
    return fit.identifiability
