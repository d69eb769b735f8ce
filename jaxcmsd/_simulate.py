"""Integration of any [`jaxcmsd.AbstractSystem`][] with diffrax.

Two forms share one implementation of the solver, the escape test and the status:

- **Sampled inputs, zero-order hold.** ``u`` has shape ``(N, m)`` and ``u[k]`` is
  held on ``[k dt, (k+1) dt)``. Each sample interval is its own
  `diffrax.diffeqsolve` (one fixed step: that step, taken directly), chained by
  `lax.scan`. The solver therefore never steps across an input switch, and nothing
  has to decide which side of a switching instant a stage evaluation falls on (the
  failure mode of a searchsorted-based ZOH control, diffrax issue #766): the
  switching instants are handled exactly by construction.
- **Continuous forcing.** ``u`` is a function ``t -> (m,)`` (e.g. ``F cos(w t)``) and
  the states are returned at the requested times ``ts``; one solve, dense output.

A run that escapes (``max |x_i| > escape_radius``), whose solver fails, or whose state
turns non-finite is not returned as silent ``inf``/``NaN``: the states are held at the
last good sample and an integer status (see `jaxcmsd.status_name`) says what happened.

**One integrator.** How a plant is integrated is an `Integrator`
(`jaxcmsd._integrator`), the same for `simulate_plant`, `rollout_plant`,
`closed_loop_runs`, `sweep` and `tune_qr`, with one default (`Integrator()`: adaptive
`Dopri8`, tolerances by dtype, escape radius 1e3) and one explicit switch to a fixed
step (`Integrator.fixed_step()`).
"""

from collections.abc import Callable
from typing import NamedTuple

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, ArrayLike, Float, Int, Real

from . import _status as st
from ._custom_types import (
    ScalarLike,
    increasing_times,
    is_concrete,
    positive_finite,
)
from ._integrator import (
    Integrator,
    direct_step,
    forward_mode_hint,
    resolve_integrator,
    unrolled_step,
)
from ._system import AbstractSystem, as_parameters


def check_system(system, name: str = "system") -> AbstractSystem:
    """Trace-time check that `system` is an `AbstractSystem` with Python-int
    dimensions; its float parameters become arrays (`as_parameters`)."""
    if not isinstance(system, AbstractSystem):
        raise ValueError(
            f"{name} must be a jaxcmsd.AbstractSystem (e.g. CMSDParams, Duffing, or an "
            f"ODESystem wrapping a function), got {type(system).__name__}"
        )
    for dim in ("n_states", "n_inputs"):
        value = getattr(system, dim)
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise ValueError(
                f"{type(system).__name__}.{dim} must be a positive Python int (a class "
                f"attribute, a static field or a property), got {value!r}"
            )
    return as_parameters(system)


def float_dtype(*arrays, name: str = "simulate_plant"):
    dtype = jnp.result_type(float, *arrays)
    if not jnp.issubdtype(dtype, jnp.floating):
        raise ValueError(f"{name} needs real floating inputs, got {dtype}")
    return dtype


def check_finite(x, name):
    return eqx.error_if(x, ~jnp.all(jnp.isfinite(x)), f"{name} must be finite")


def check_state(x0, n: int, name: str = "x0"):
    """`x0` as an array of shape `(n,)` (trace-time `ValueError` otherwise)."""
    x0 = jnp.asarray(x0)
    if x0.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {x0.shape}")
    return x0


def check_dt(dt):
    """`dt` given and a scalar (trace time); its value is checked by `prepared`, in
    the run's dtype."""
    if dt is None:
        raise ValueError("dt (sample time) is required for sampled inputs")
    if np.ndim(dt) != 0:
        raise ValueError(f"dt must be a scalar, got shape {np.shape(dt)}")
    return dt


def prepared(system, x0, dt, dtype):
    """The system, initial state and sample time in `dtype`, with their run-time
    checks (`system.check()`, finite `x0`, positive finite `dt`)."""
    system = system.check().astype(dtype)
    x0 = check_finite(x0.astype(dtype), "x0")
    if dt is not None:
        # In `dtype`: a dt finite in float64 can overflow float32.
        dt = positive_finite(dt, "dt", dtype)
    return system, x0, dt


def check_output_shape(fn, args, shape, what: str, given: str, hint: str = "",
                       part: int | None = None):  # fmt: skip
    """Trace-time check (`jax.eval_shape`) that `fn(*args)` (or its element `part`,
    for a function returning a tuple) has `shape`; the `ValueError` names `what` is
    evaluated and on what (`given`). Returns the shapes of `fn(*args)`."""
    try:
        out = jax.eval_shape(fn, *args)
    except Exception as e:  # a shape error inside fn
        raise ValueError(f"{what} cannot be evaluated on {given}: {e}") from e
    checked = out if part is None else out[part]
    if getattr(checked, "shape", None) != shape:
        raise ValueError(
            f"{what} must return shape {shape} for {given}; it returns "
            f"{getattr(checked, 'shape', type(checked))}{hint}"
        )
    return out


def check_vector_field(system, x0, n_inputs: int):
    """Trace-time check that the vector field maps shapes `(n,)`, `(m,)` to `(n,)`."""
    u = jnp.zeros((n_inputs,), x0.dtype)
    check_output_shape(
        lambda s: s.vector_field(0.0, x0, u),
        (system,),
        (system.n_states,),
        f"{type(system).__name__}.vector_field",
        f"a state of shape {x0.shape} and an input of shape ({n_inputs},)",
        " (a batch of systems is run with jax.vmap, or as the per-scenario plant of "
        "Scenarios)",
    )


def _classify(result, y, escaped=None):
    """Map a diffrax result and the final state to a jaxcmsd status code."""
    ok = result == diffrax.RESULTS.successful
    if escaped is None:
        escaped = result == diffrax.RESULTS.event_occurred
    finite = jnp.all(jnp.isfinite(y))
    code = jnp.where(ok, st.SUCCESS, st.SOLVER_FAILED)
    code = jnp.where(escaped, st.ESCAPED, code)
    code = jnp.where(finite, code, st.NONFINITE)
    return code.astype(jnp.int32)


def simulate_plant(
    system: AbstractSystem,
    x0: Real[ArrayLike, " n"],
    u: Real[ArrayLike, "N m"] | Callable[..., Real[ArrayLike, " m"]],
    dt: ScalarLike | None = None,
    *,
    ts: Real[ArrayLike, " T"] | None = None,
    integrator: Integrator | None = None,
    solver: diffrax.AbstractSolver | None = None,
    rtol: ScalarLike | None = None,
    atol: ScalarLike | None = None,
    stepsize_controller: diffrax.AbstractStepSizeController | None = None,
    max_steps: int | None = None,
    escape_radius: ScalarLike | None = None,
    adjoint: diffrax.AbstractAdjoint | None = None,
    return_status: bool = False,
) -> Float[Array, "T n"] | tuple[Float[Array, "T n"], Int[Array, ""]]:
    """Simulate a system with diffrax.

    **Sampled input (zero-order hold):** `simulate_plant(system, x0, u, dt)` with `u`
    of shape `(N, m)`; `u[k]` acts on ``[k dt, (k+1) dt)`` and the states at
    ``t = k dt``, ``k = 0..N``, are returned, shape `(N+1, n)`. Each interval is
    solved separately, so the input switches are handled exactly.

    **Continuous forcing:** `simulate_plant(system, x0, u_fn, ts=ts)` with `u_fn(t)`
    returning shape `(m,)` and `ts` increasing output times of shape `(T,)`, the
    first being the initial time; returns shape `(T, n)`. `u_fn` must be smooth
    between output times for the adaptive solver to be accurate (use the sampled
    form for piecewise-constant inputs).

    **Arguments:**

    - `system`: any [`jaxcmsd.AbstractSystem`][] (e.g. [`jaxcmsd.CMSDParams`][]);
      ``n = system.n_states``, ``m = system.n_inputs``.
    - `x0`: initial state, shape `(n,)`.
    - `u`: inputs of shape `(N, m)`, or a callable `t -> (m,)`.
    - `dt`: sample time (> 0) of the sampled form; must be omitted with a callable.
    - `ts`: output times of the continuous form; must be omitted with sampled `u`.
    - `integrator`: an [`jaxcmsd.Integrator`][] (default `Integrator()`, adaptive
      Dopri8); `solver`, `rtol`, `atol`, `stepsize_controller`, `max_steps`,
      `escape_radius`, `adjoint` override its fields for this call. `max_steps` is
      per sample interval (sampled form, default 512) or in total (continuous form,
      default ``max(4096, 64 T)``).
    - `return_status`: if `False` (default), return only the states and raise an
      error if the run escaped or failed. If `True`, return `(states, status)` and
      never raise for a failed run: this is the form for vmapped sweeps, where one
      failed member must not abort the batch.

    **Returns:** the states, shape `(N+1, n)` or `(T, n)`, in the floating dtype of
    `x0` and `u` (the system's parameters are cast to it). With `return_status=True`,
    also an `int32` status: `0` success, `1` escaped, `2` solver failed, `3`
    non-finite (see [`jaxcmsd.status_name`][]); after a failure the states are held
    at the last good sample, so they stay finite.

    **Raises:** `ValueError` at trace time for a system that is not an
    `AbstractSystem`, wrong shapes, a missing or superfluous `dt`/`ts`, a concrete
    `dt` (a Python number, a NumPy or JAX scalar) that is not positive and finite in
    the run's dtype, or concrete `ts` that are not finite or not strictly increasing
    (naming the first time that is not); at run time (`eqx.error_if`) for non-finite
    `x0`, `u` or parameters, the system's own `check()` (e.g. non-positive masses),
    and a traced `dt` or `ts` that is not valid.

    **Example:**

    ```python
    import jax.numpy as jnp
    import jaxcmsd as jc
    from jaxcmsd.systems import CMSDParams

    u = jnp.zeros((300, 2))  # 3 s of zero input, held over each 0.01 s sample
    x = jc.simulate_plant(CMSDParams(), jnp.array([0.7, 0.0, 0.1, 0.0]), u, 0.01)
    x.shape  # (301, 4): the states at t = 0, 0.01, ..., 3
    x, status = jc.simulate_plant(CMSDParams(), jnp.array([5.0, 0, 0, 0]), u, 0.01,
                                  return_status=True)
    print(x.shape, jc.status_name(status))  # a run that escapes is flagged, not raised
    ```
    """
    system = check_system(system)
    integrator = resolve_integrator(
        integrator,
        solver=solver,
        rtol=rtol,
        atol=atol,
        stepsize_controller=stepsize_controller,
        max_steps=max_steps,
        escape_radius=escape_radius,
        adjoint=adjoint,
    )
    check_times_now(x0, u, dt, ts)
    with forward_mode_hint(integrator, "simulate_plant", sampled=not callable(u)):
        return _simulate_plant(system, x0, u, dt, ts, integrator, bool(return_status))


def check_times_now(x0, u, dt, ts):
    """A concrete `dt` (sampled `u`) or `ts` (callable `u`) checked now, in the
    run's dtype, before the run is compiled: inside the compiled run a NumPy or JAX
    array is a tracer, whose check is an error only once the run has been compiled
    and runs. (Traced values, and the arguments' shapes, are checked in the run.)"""
    if callable(u):
        if dt is None and ts is not None and is_concrete(ts) and np.ndim(ts) == 1:
            dtype = float_dtype(jnp.asarray(x0), jnp.asarray(ts))
            increasing_times(ts, "ts", dtype)
    elif ts is None and dt is not None and is_concrete(dt):
        # The run's dtype from the arguments' dtypes (no device copy of a large `u`).
        dtype = float_dtype(*(np.asarray(a) if isinstance(a, (list, tuple)) else a
                              for a in (x0, u)))  # fmt: skip
        positive_finite(check_dt(dt), "dt", dtype)


@eqx.filter_jit
def _simulate_plant(system, x0, u, dt, ts, integrator, return_status):
    n, m = system.n_states, system.n_inputs
    x0 = check_state(x0, n)
    continuous = callable(u)
    if continuous:
        if dt is not None:
            raise ValueError("dt must be omitted when u is a function of t (give ts)")
        if ts is None:
            raise ValueError("ts (output times) is required when u is a function of t")
        ts = jnp.asarray(ts)
        if ts.ndim != 1 or ts.shape[0] < 1:
            raise ValueError(f"ts must have shape (T,) with T >= 1, got {ts.shape}")
        dtype = float_dtype(x0, ts)
    else:
        if ts is not None:
            raise ValueError("ts is only for a callable u; sampled inputs take dt")
        u = jnp.asarray(u)
        if u.ndim != 2 or u.shape[1] != m:
            raise ValueError(f"u must have shape (N, {m}), got {u.shape}")
        dt = check_dt(dt)
        dtype = float_dtype(x0, u)
    check_vector_field(system, x0.astype(dtype), m)
    system, x0, dt = prepared(system, x0, dt, dtype)

    if continuous:
        states, code = _simulate_continuous(system, x0, u, ts.astype(dtype), integrator)
    else:
        u = check_finite(u.astype(dtype), "u")
        run = zoh_scan(system, x0, dt, integrator, lambda x, u_k: u_k, u)
        states, code = run.states, run.code
    if return_status:
        return states, code
    return st.raise_on_failure(states, code, "simulate_plant")


def zoh_scan(
    system,
    x0,
    dt,
    integrator: Integrator,
    input_fn,
    xs,
    length=None,
    code=None,
    controller_state=None,
    stateful: bool = False,
    k0=0,
    stage_cost=None,
) -> "ZOHRun":
    """Integrate `system` over sample intervals with the input held on each.

    `input_fn(x_k, xs_k)` gives the input held on ``[k dt, (k+1) dt)`` from the
    state at its start (a feedback law) and the scanned `xs_k` (a given input
    sequence); `xs` may be `None` with `length` steps; `code` is the status to start
    from (default `SUCCESS`; a failed design's run is never made). Returns the states
    `(N+1, n)`, the inputs applied `(N, m)` and the status; after a failure the
    states are held and the inputs are zero (`jaxcmsd._status.held_step`). `k0`:
    the index of the first interval (it starts at ``t = k0 dt``; the extended Kalman
    filter integrates one interval at a time).

    With `stateful=True`, a controller with memory (an observer's estimate, an
    adaptive law's model): `controller_state` is its initial state (a pytree) and
    `input_fn(x_k, xs_k, k, c_k)` returns ``(u_k, c_{k+1}, record_k)``; the state is
    carried, and from a failure on held, and the records (stacked) and the final
    controller state are returned (`ZOHRun.records`, `ZOHRun.controller_state`).
    (A controller whose step computes a non-finite value fails its run, and that
    run's reverse-mode gradient is NaN: a
    controller must keep its own arithmetic finite, as `jaxcmsd.AdaptiveLQR` does
    for refused redesigns.)

    With `stage_cost(x_k, u_k) -> scalar`, the sum of the stage costs over the
    intervals (``u_k`` the input applied) is carried and returned as `cost`: a caller
    that keeps only the cost and the final state (a sweep's summaries) then never
    materialises the trajectory (XLA drops the unused stacked outputs, which would
    otherwise be most of a sweep's run time).

    **Returns:** a `ZOHRun`.
    """
    solver, solve_kwargs = integrator.setup(dt.dtype)
    max_steps = 512 if integrator.max_steps is None else integrator.max_steps

    # Every interval is integrated over [0, dt] in local time s, and the system sees
    # t = t_k + s: the same steps (bitwise) for every interval of an autonomous
    # system, and the true time for a time-varying one.
    def field(s, y, args):
        return args[0].vector_field(args[2] + s, y, args[1])

    term = diffrax.ODETerm(field)
    zero = jnp.zeros((), dt.dtype)
    # A fixed step as long as the interval is one step of the solver: taken directly,
    # without diffeqsolve's adaptive loop and its checkpointing (the same result,
    # tested; much cheaper forward and backward, what Monte-Carlo tuning needs).
    one_step = direct_step(integrator)
    # An explicit Runge-Kutta step is then taken from the solver's Butcher tableau,
    # its stages a plain Python loop (`_explicit_rk_step`).
    unrolled = unrolled_step(integrator)

    def solve(y0, args):
        if unrolled:
            y1 = _explicit_rk_step(solver.tableau, field, dt, y0, args)
            escaped = solve_kwargs["event"].cond_fn(dt, y1, args)
            return y1, _classify(diffrax.RESULTS.successful, y1, escaped)
        if one_step:
            state = solver.init(term, zero, dt, y0, args)
            y1, _, _, _, result = solver.step(
                term, zero, dt, y0, args, state, made_jump=False
            )
            escaped = solve_kwargs["event"].cond_fn(dt, y1, args)
            return y1, _classify(result, y1, escaped)
        sol = diffrax.diffeqsolve(
            term, solver, zero, dt, dt, y0, args, max_steps=max_steps, **solve_kwargs
        )
        y1 = sol.ys[-1]
        return y1, _classify(sol.result, y1)

    c0 = controller_state

    def where(alive, a, b):
        return jax.tree.map(lambda p, q: jnp.where(alive, p, q), a, b)

    def interval(carry, xs_k):
        k, x, code, c, cost = carry
        if stateful:
            u_k, c_next, record = input_fn(x, xs_k, k, c)
        else:
            u_k, c_next, record = input_fn(x, xs_k), None, None
        u_k = jnp.asarray(u_k, x.dtype)
        t0 = k.astype(dt.dtype) * dt
        sys_k = system.on_interval(k, t0, dt)
        x_next, u_k, code = st.held_step(
            lambda y0, u: solve(y0, (sys_k, u, t0)), x, u_k, code
        )
        if stage_cost is not None:
            cost = cost + stage_cost(x, u_k)
        if stateful:
            # A failed run keeps the controller's last good state (finite).
            c_next = where(code == st.SUCCESS, c_next, c)
        return (k + 1, x_next, code, c_next, cost), (x_next, u_k, record)

    code = jnp.asarray(st.SUCCESS if code is None else code, jnp.int32)
    cost0 = None if stage_cost is None else jnp.zeros((), x0.dtype)
    init = (jnp.asarray(k0, jnp.int32), x0, code, c0 if stateful else None, cost0)
    (_, x_final, code, c_final, cost), (xs_out, us, records) = lax.scan(
        interval, init, xs, length=length
    )
    states = jnp.concatenate([x0[None], xs_out])
    return ZOHRun(states, us, code, records, c_final, cost, x_final)


class ZOHRun(NamedTuple):
    """What `zoh_scan` returns: the states `(N+1, n)`, the inputs applied `(N, m)`,
    the status; for a controller with memory its records (stacked) and final state
    (else `None`); the carried cost (`None` without `stage_cost`); the final state
    ``states[-1]``, from the scan's carry."""

    states: jax.Array
    inputs: jax.Array
    code: jax.Array
    records: object
    controller_state: object
    cost: jax.Array | None
    final_state: jax.Array


def _explicit_rk_step(tableau: diffrax.ButcherTableau, field, dt, y0, args):
    """One step of length `dt` from local time 0 of the explicit Runge-Kutta method
    with Butcher `tableau`, for ``y' = field(s, y, args)``.

    diffrax's `AbstractERK.step` runs the stages as a loop (a checkpointed while loop
    by default, reverse mode only; `scan_kind="lax"` a `lax.scan`) and computes what a
    step inside `diffeqsolve` needs: the error estimate, the dense-output stages and,
    for an FSAL method such as Tsit5, the vector field at the new state. One fixed
    step per sample interval needs none of them. Here the stages are a Python loop,
    so each is its own traced call that XLA fuses with its neighbours, a stage whose
    weight is zero everywhere it would be used is not evaluated (Tsit5: 6 evaluations
    instead of 7), and the step differentiates in forward and reverse mode alike.
    Same method, the same stages ``f(t_i, y_i)``: the result equals
    diffrax's step to rounding (1e-14 absolute on the CMSD in float64, tested), and
    is faster to run on the CMSD's closed loops and their gradients
    (`benchmarks/adaptive.py`, `benchmarks/tuning.py` measure it)."""
    n = tableau.num_stages
    # Stage i is needed if the solution weighs it or a needed later stage uses it.
    needed = [False] * n
    for i in reversed(range(n)):
        needed[i] = bool(tableau.b_sol[i] != 0) or any(
            needed[j] and tableau.a_lower[j - 1][i] != 0 for j in range(i + 1, n)
        )

    def combine(coefficients, fs):
        # ``y0 + sum_j (a_j dt) f_j``: each coefficient scaled by `dt` once, as a
        # scalar (Python floats: weakly typed, so the state's dtype is kept). Not
        # ``sum_j a_j (dt f_j)``: the same to rounding, but with a `dt` that is a
        # run-time value XLA:CPU then compiled the stages into much slower loops
        # (docs/guides/precision-and-speed.md, "Fast vmapped loops on CPU").
        terms = [(float(a) * dt) * f for a, f in zip(coefficients, fs) if a != 0]
        return y0 + sum(terms[1:], terms[0]) if terms else y0

    fs = []
    for i in range(n):
        if needed[i]:
            if i == 0:
                t_i, y_i = float(tableau.c1) * dt, y0
            else:
                t_i = float(tableau.c[i - 1]) * dt
                y_i = combine(tableau.a_lower[i - 1], fs)
            fs.append(field(t_i, y_i, args))
        else:
            fs.append(None)
    return combine(tableau.b_sol, fs)


def _simulate_continuous(system, x0, u_fn: Callable, ts, integrator: Integrator):
    ts = increasing_times(ts, "ts")
    n_out = ts.shape[0]
    if n_out == 1:
        return x0[None], jnp.asarray(st.SUCCESS, jnp.int32)
    max_steps = integrator.max_steps
    if max_steps is None:
        max_steps = max(4096, 64 * n_out)
    solver, kw = integrator.setup(x0.dtype)
    if isinstance(kw["stepsize_controller"], diffrax.ConstantStepSize):
        raise ValueError(
            "the continuous-forcing form of simulate_plant needs an adaptive "
            "integrator (Integrator.fixed_step() takes one step per sample interval "
            "of the sampled form); sample the forcing, or pass Integrator()"
        )
    m = system.n_inputs

    def field(t, y, sys):
        u_t = jnp.asarray(u_fn(t), y.dtype)
        if u_t.shape != (m,):
            raise ValueError(f"u(t) must return shape ({m},), got {u_t.shape}")
        return sys.vector_field(t, y, u_t)

    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(field),
        solver,
        ts[0],
        ts[-1],
        None,
        x0,
        system,
        saveat=diffrax.SaveAt(ts=ts),
        max_steps=max_steps,
        **kw,
    )
    # ts[0] is the initial time: its row is x0 even when the very first step fails.
    ys = sol.ys.at[0].set(x0)
    good = jnp.all(jnp.isfinite(ys), axis=1)
    code = _classify(sol.result, x0)
    code = jnp.where((code == st.SUCCESS) & ~jnp.all(good), st.NONFINITE, code)
    # Rows after an early stop are inf in diffrax: hold the last good one instead.
    last_good = lax.cummax(jnp.where(good, jnp.arange(n_out), 0))
    return ys[last_good], code
