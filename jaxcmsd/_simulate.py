"""Integration of the CMSD plant (eq. (21)) with diffrax.

Two forms share one implementation of the solver, the escape test and the status:

- **Sampled inputs, zero-order hold.** ``u`` has shape ``(N, 2)`` and ``u[k]`` is
  held on ``[k dt, (k+1) dt)``. Each sample interval is its own
  `diffrax.diffeqsolve`, chained by `lax.scan`. The solver therefore never steps
  across an input switch, and nothing has to decide which side of a switching instant
  a stage evaluation falls on (the failure mode of a searchsorted-based ZOH control,
  diffrax issue #766): the switching instants are handled exactly by construction.
- **Continuous forcing.** ``u`` is a function ``t -> (2,)`` (e.g. ``F cos(w t)``) and
  the states are returned at the requested times ``ts``; one solve, dense output.

A run that escapes (``max |x_i| > escape_radius``), whose solver fails, or whose state
turns non-finite is not returned as silent ``inf``/``NaN``: the states are held at the
last good sample and an integer status (see `jaxcmsd.status_name`) says what happened.
"""

from collections.abc import Callable
from numbers import Real

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
from jax import lax

from . import _status as st
from ._plant import CMSDParams, cmsd_vector_field

_DEFAULT_TOLERANCES = {
    # (rtol, atol). Float64 defaults meet the 1e-8 agreement with SciPy DOP853 at
    # rtol=1e-11 on the paper's experiment (tests/test_plant_accuracy.py); float32 ones
    # sit above its rounding floor so that the controller does not chase noise.
    8: (1e-10, 1e-12),
    4: (1e-6, 1e-8),
    2: (1e-3, 1e-4),
}


def _float_dtype(*arrays):
    dtype = jnp.result_type(float, *arrays)
    if not jnp.issubdtype(dtype, jnp.floating):
        raise ValueError(f"simulate_plant needs real floating inputs, got {dtype}")
    return dtype


def _check_finite(x, name):
    return eqx.error_if(x, ~jnp.all(jnp.isfinite(x)), f"{name} must be finite")


def _checked_state(params, x0, dtype):
    """Parameters and initial state in `dtype`, with their run-time checks."""
    return params.check().astype(dtype), _check_finite(x0.astype(dtype), "x0")


def _checked_dt(dt, dtype):
    """The sample time in `dtype`, checked positive at run time."""
    dt = dt.astype(dtype)
    return eqx.error_if(dt, ~(dt > 0), "dt must be positive and finite")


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


def _raise_on_failure(states, code):
    states = eqx.error_if(
        states,
        code == st.ESCAPED,
        "simulate_plant: the state left the escape box (max |x_i| > escape_radius); "
        "pass return_status=True to get a status instead of an error",
    )
    states = eqx.error_if(
        states,
        code == st.SOLVER_FAILED,
        "simulate_plant: the ODE solver failed (max_steps reached); raise max_steps "
        "or loosen rtol/atol, or pass return_status=True",
    )
    return eqx.error_if(
        states,
        code == st.NONFINITE,
        "simulate_plant: the state became non-finite; pass return_status=True",
    )


def simulate_plant(
    params: CMSDParams,
    x0,
    u,
    dt=None,
    *,
    ts=None,
    solver: diffrax.AbstractSolver | None = None,
    rtol: float | None = None,
    atol: float | None = None,
    stepsize_controller: diffrax.AbstractStepSizeController | None = None,
    max_steps: int | None = None,
    escape_radius: float = 1e3,
    adjoint: diffrax.AbstractAdjoint | None = None,
    return_status: bool = False,
):
    """Simulate the CMSD of eq. (21) with diffrax.

    **Sampled input (zero-order hold):** `simulate_plant(params, x0, u, dt)` with `u` of
    shape `(N, 2)`; `u[k]` acts on ``[k dt, (k+1) dt)`` and the states at ``t = k dt``,
    ``k = 0..N``, are returned, shape `(N+1, 4)`. Each interval is solved separately,
    so the input switches are handled exactly.

    **Continuous forcing:** `simulate_plant(params, x0, u_fn, ts=ts)` with `u_fn(t)`
    returning shape `(2,)` and `ts` increasing output times of shape `(T,)`, the first
    being the initial time; returns shape `(T, 4)`. `u_fn` must be smooth between
    output times for the adaptive solver to be accurate (use the sampled form for
    piecewise-constant inputs).

    **Arguments:**

    - `params`: a [`jaxcmsd.CMSDParams`][].
    - `x0`: initial state ``(x1, Omega1, x2, Omega2)``, shape `(4,)`.
    - `u`: inputs of shape `(N, 2)`, or a callable `t -> (2,)`.
    - `dt`: sample time (> 0) of the sampled form; must be omitted with a callable.
    - `ts`: output times of the continuous form; must be omitted with sampled `u`.
    - `solver`: a diffrax solver; default `diffrax.Dopri8()`.
    - `rtol`, `atol`: tolerances of the default `PIDController`; defaults depend on
      the dtype: ``(1e-10, 1e-12)`` in float64, ``(1e-6, 1e-8)`` in float32.
    - `stepsize_controller`: overrides the default `PIDController(rtol, atol)`.
    - `max_steps`: solver steps allowed per sample interval (sampled form, default 512)
      or in total (continuous form, default ``max(4096, 64 T)``).
    - `escape_radius`: a run whose state leaves ``max_i |x_i| <= escape_radius``
      (default 1e3) has escaped and is stopped.
    - `adjoint`: a diffrax adjoint (default `RecursiveCheckpointAdjoint()`, which makes
      the result reverse-mode differentiable in `params`, `x0` and `u`).
    - `return_status`: if `False` (default), return only the states and raise an
      error if the run escaped or failed. If `True`, return `(states, status)` and never
      raise for a failed run: this is the form for vmapped sweeps, where one failed
      member must not abort the batch.

    **Returns:** the states, shape `(N+1, 4)` or `(T, 4)`, in the floating dtype of
    `x0` and `u` (`params` are cast to it). With `return_status=True`, also an `int32`
    status: `0` success, `1` escaped, `2` solver failed, `3` non-finite (see
    [`jaxcmsd.status_name`][]); after a failure the states are held at the last good
    sample, so they stay finite.

    **Raises:** `ValueError` at trace time for wrong shapes, a missing or superfluous
    `dt`/`ts` or a non-positive Python `dt`; at run time (`eqx.error_if`) for
    non-finite `x0`, `u` or `params`, non-positive masses or `dt`, decreasing `ts`.
    """
    if not isinstance(params, CMSDParams):
        raise ValueError(f"params must be a CMSDParams, got {type(params).__name__}")
    # Parameters become arrays so that new values never trigger a recompile.
    params = jax.tree.map(jnp.asarray, params)
    return _simulate_plant(
        params,
        x0,
        u,
        dt,
        ts=ts,
        solver=solver,
        rtol=rtol,
        atol=atol,
        stepsize_controller=stepsize_controller,
        max_steps=max_steps,
        escape_radius=escape_radius,
        adjoint=adjoint,
        return_status=return_status,
    )


@eqx.filter_jit
def _simulate_plant(
    params,
    x0,
    u,
    dt,
    *,
    ts,
    solver,
    rtol,
    atol,
    stepsize_controller,
    max_steps,
    escape_radius,
    adjoint,
    return_status,
):
    x0 = jnp.asarray(x0)
    if x0.shape != (4,):
        raise ValueError(f"x0 must have shape (4,), got {x0.shape}")
    continuous = callable(u)
    if continuous:
        if dt is not None:
            raise ValueError("dt must be omitted when u is a function of t (give ts)")
        if ts is None:
            raise ValueError("ts (output times) is required when u is a function of t")
        ts = jnp.asarray(ts)
        if ts.ndim != 1 or ts.shape[0] < 1:
            raise ValueError(f"ts must have shape (T,) with T >= 1, got {ts.shape}")
        dtype = _float_dtype(x0, ts)
    else:
        if ts is not None:
            raise ValueError("ts is only for a callable u; sampled inputs take dt")
        if dt is None:
            raise ValueError("dt (sample time) is required for sampled inputs u")
        u = jnp.asarray(u)
        if u.ndim != 2 or u.shape[1] != 2:
            raise ValueError(f"u must have shape (N, 2), got {u.shape}")
        if isinstance(dt, Real) and not dt > 0:
            raise ValueError(f"dt must be positive, got {dt}")
        dt = jnp.asarray(dt)
        if dt.shape != ():
            raise ValueError(f"dt must be a scalar, got shape {dt.shape}")
        dtype = _float_dtype(x0, u)

    solver, solve_kwargs = _solver_setup(
        dtype, solver, rtol, atol, stepsize_controller, adjoint, escape_radius
    )
    params, x0 = _checked_state(params, x0, dtype)

    if continuous:
        states, code = _simulate_continuous(
            params, x0, u, ts.astype(dtype), solver, max_steps, solve_kwargs
        )
    else:
        u = _check_finite(u.astype(dtype), "u")
        dt = _checked_dt(dt, dtype)
        states, _, code = zoh_scan(
            params,
            x0,
            dt,
            solver,
            512 if max_steps is None else max_steps,
            solve_kwargs,
            lambda x, u_k: u_k,
            u,
        )
    if return_status:
        return states, code
    return _raise_on_failure(states, code)


def _solver_setup(dtype, solver, rtol, atol, stepsize_controller, adjoint, radius):
    """The solver and `diffeqsolve` keywords shared by every plant integration:
    defaults by dtype, and the escape event."""
    default_rtol, default_atol = _DEFAULT_TOLERANCES[jnp.dtype(dtype).itemsize]
    if stepsize_controller is None:
        stepsize_controller = diffrax.PIDController(
            rtol=default_rtol if rtol is None else rtol,
            atol=default_atol if atol is None else atol,
        )
    solver = diffrax.Dopri8() if solver is None else solver
    adjoint = diffrax.RecursiveCheckpointAdjoint() if adjoint is None else adjoint
    event = diffrax.Event(lambda t, y, args, **kw: jnp.max(jnp.abs(y)) > radius)
    return solver, dict(
        stepsize_controller=stepsize_controller,
        adjoint=adjoint,
        event=event,
        throw=False,
    )


def zoh_scan(
    params, x0, dt, solver, max_steps, solve_kwargs, input_fn, xs, length=None
):
    """Integrate the plant over sample intervals with the input held on each.

    `input_fn(x_k, xs_k)` gives the input held on ``[k dt, (k+1) dt)`` from the
    state at its start (a feedback law) and the scanned `xs_k` (a given input
    sequence); `xs` may be `None` with `length` steps. Returns the states
    `(N+1, 4)`, the inputs applied `(N, 2)` and the status; after a failure the
    states are held and the inputs are zero.
    """
    term = diffrax.ODETerm(lambda t, y, args: cmsd_vector_field(args[0], y, args[1]))
    zero = jnp.zeros((), dt.dtype)
    # A fixed step as long as the interval is one step of the solver: taken directly,
    # without diffeqsolve's adaptive loop and its checkpointing (the same result,
    # tested; ~3x cheaper forward and backward, what Monte-Carlo tuning needs).
    # (Only with the default adjoint: the step is then differentiated directly, which
    # is what RecursiveCheckpointAdjoint would do with one step.)
    one_step = (
        max_steps == 1
        and isinstance(solve_kwargs["stepsize_controller"], diffrax.ConstantStepSize)
        and type(solve_kwargs["adjoint"]) is diffrax.RecursiveCheckpointAdjoint
    )

    def solve(y0, args):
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

    def interval(carry, xs_k):
        x, code = carry
        u_k = jnp.asarray(input_fn(x, xs_k), x.dtype)
        # A non-finite input (e.g. from a feedback law) fails the run here, before it
        # reaches the solver, where it would only exhaust max_steps.
        code = jnp.where(
            (code == st.SUCCESS) & ~jnp.all(jnp.isfinite(u_k)), st.NONFINITE, code
        )
        alive = code == st.SUCCESS
        u_k = jnp.where(alive, u_k, 0.0)
        # A member that has already failed integrates the zero state (one cheap step),
        # so that under vmap it does not hold the batch's while-loop hostage.
        y0 = jnp.where(alive, x, 0.0)
        # The plant is autonomous: every interval is integrated over [0, dt].
        y1, new_code = solve(y0, (params, u_k))
        code = jnp.where(alive, new_code, code).astype(jnp.int32)
        x = jnp.where(code == st.SUCCESS, y1, x)
        return (x, code), (x, u_k)

    init = (x0, jnp.asarray(st.SUCCESS, jnp.int32))
    (_, code), (xs_out, us) = lax.scan(interval, init, xs, length=length)
    return jnp.concatenate([x0[None], xs_out]), us, code


def _simulate_continuous(params, x0, u_fn: Callable, ts, solver, max_steps, kw):
    ts = eqx.error_if(ts, ~jnp.all(jnp.isfinite(ts)), "ts must be finite")
    ts = eqx.error_if(ts, jnp.any(jnp.diff(ts) <= 0), "ts must be strictly increasing")
    n_out = ts.shape[0]
    if n_out == 1:
        return x0[None], jnp.asarray(st.SUCCESS, jnp.int32)
    if max_steps is None:
        max_steps = max(4096, 64 * n_out)

    def field(t, y, args):
        u_t = jnp.asarray(u_fn(t), y.dtype)
        if u_t.shape != (2,):
            raise ValueError(f"u(t) must return shape (2,), got {u_t.shape}")
        return cmsd_vector_field(args, y, u_t)

    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(field),
        solver,
        ts[0],
        ts[-1],
        None,
        x0,
        params,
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
