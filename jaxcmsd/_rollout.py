"""Closed-loop rollouts: a feedback law on an identified `PolynomialModel` (eq. (13))
and, sampled-data, on the true plant (eq. (21) integrated by diffrax).

Both evaluate the controller at each sample ``k``, apply ``U_k`` for one sample
(zero-order hold on the plant), and return the states, the inputs, the quadratic cost
``sum_{k=0}^{N-1} (X_k^T Q X_k + U_k^T R U_k)`` (eq. (17) without the 1/2, over the
horizon) and a status. Write one run; `jax.vmap` gives Monte-Carlo sweeps over initial
states, plant parameters or controllers.
"""

from collections.abc import Callable
from typing import Any

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, ArrayLike, Bool, Float, Int, PyTree, Real

from . import _status as st
from ._controllers import AbstractDynamicController, design_status
from ._custom_types import ScalarLike, check_fits, escape_radius_checked
from ._integrator import Integrator, forward_mode_hint, resolve_integrator
from ._linalg import quadratic_form
from ._model import PolynomialModel
from ._simulate import (
    check_dt,
    check_finite,
    check_output_shape,
    check_state,
    check_system,
    check_vector_field,
    float_dtype,
    prepared,
    zoh_scan,
)
from ._system import AbstractSystem
from ._weights import check_weight, default_weights

#: A feedback law: a callable ``X (n,) -> U (m,)`` (e.g. a `LinearController`), or a
#: controller with memory (`jaxcmsd.AbstractDynamicController`).
Controller = Callable[..., Any] | AbstractDynamicController


class Rollout(eqx.Module):
    """One closed-loop run.

    **Fields:**

    - `states`: `(N+1, n)`, ``X_0 .. X_N``; after a failure, held at the last good
      sample (finite).
    - `inputs`: `(N, m)`, the inputs applied (zero after a failure).
    - `cost`: ``sum_{k<N} X_k^T Q X_k + U_k^T R U_k`` (meaningful only for a run
      that did not fail).
    - `status`: `0` converged (``max |X_N| <= tol``), `4` not converged (bounded,
      finite, not within `tol`), `1` escaped / diverged (left the escape radius),
      `2` solver failed (plant only), `3` non-finite (see `jaxcmsd.status_name`).
    - `records`: `None`, or for a controller with memory
      (`jaxcmsd.AbstractDynamicController`) what it records at each sample, stacked
      `(N, ...)` (an observer's estimates, an adaptive law's gains).
    - `controller_state`: `None`, or that controller's state after the run (held
      from a failure on), e.g. an `AdaptiveState` with its counts of frozen updates
      and rejected redesigns.
    """

    # (T = N + 1 sample times; a field cannot refer to another's size.)
    states: Float[Array, "*batch T n"]
    inputs: Float[Array, "*batch N m"]
    cost: Float[Array, "*batch"]
    status: Int[Array, "*batch"]
    records: PyTree = None
    controller_state: PyTree = None

    @property
    def converged(self) -> Bool[Array, "*batch"]:
        """Whether each run converged (`status` is `SUCCESS`)."""
        return self.status == st.SUCCESS


def check_weights(q, r, n: int, m: int, dtype):
    """``Q`` `(n, n)` and ``R`` `(m, m)` in `dtype`; `None` gives the default
    weights (`jaxcmsd.DiagonalWeights.paper()`'s ``I`` and ``0.01 I``).

    **Raises:** `ValueError` for shapes that do not fit, or a weight that is not
    finite, symmetric and positive semi-definite (`jaxcmsd._weights.check_weight`;
    under `jit` an `eqx.error_if` on the weight, so on every cost computed from it).
    """
    q0, r0 = default_weights(n, m, dtype)
    q_shape = q0.shape if q is None else np.shape(q)
    r_shape = r0.shape if r is None else np.shape(r)
    if q_shape != (n, n) or r_shape != (m, m):
        raise ValueError(
            f"Q must have shape ({n}, {n}) and R ({m}, {m}); got {q_shape} and "
            f"{r_shape}"
        )
    # The given weights are checked (on the arguments as given, see `checked`);
    # the defaults need not be.
    q = q0 if q is None else check_weight(q, "Q", dtype=dtype)
    r = r0 if r is None else check_weight(r, "R", dtype=dtype)
    return q, r


def _stage_cost(x, u, q, r):
    """``x^T Q x + u^T R u`` for `x` `(n,)`, `u` `(m,)`: as sums written out
    (`jaxcmsd._linalg.quadratic_form`; an einsum under `vmap` is a batched dot of tiny
    matrices, which XLA:CPU runs as a slow loop)."""
    return quadratic_form(x, q) + quadratic_form(u, r)


def _finish(states, inputs, code, cost, final, tol, records=None,
            controller_state=None):  # fmt: skip
    # `final` is ``states[-1]`` from the scan's carry: a caller that keeps only the
    # summaries then does not need the stacked states.
    unsettled = jnp.max(jnp.abs(final)) > tol
    code = jnp.where((code == st.SUCCESS) & unsettled, st.NOT_CONVERGED, code)
    return Rollout(
        states, inputs, cost, code.astype(jnp.int32), records, controller_state
    )


def check_controller(controller, x0, m: int):
    """Trace-time check that `controller` maps a state to an input of shape (m,)
    (for a controller with memory: that its `step` does, from its `init`)."""
    if isinstance(controller, AbstractDynamicController):
        n = x0.shape[0]
        sizes = (controller.n_states, controller.n_inputs)
        if sizes != (n, m):
            raise ValueError(
                f"the controller reads {sizes[0]} states and gives {sizes[1]} inputs; "
                f"the plant has {n} states and {m} inputs"
            )
        k = jnp.zeros((), jnp.int32)
        # One trace of the step serves both checks (a step can be a large program:
        # an adaptive law's RLS update and DARE).
        after = check_output_shape(
            lambda x: controller.step(k, x, controller.init(x.dtype))[:2],
            (x0,),
            (m,),
            "the controller's step",
            f"a state of shape {x0.shape}",
            part=0,
        )[1]
        # The state a step returns must be the state it was given (the scan's
        # carry): say so here, naming the controller, not as a scan's TypeError.
        name = type(controller).__name__
        before = jax.eval_shape(lambda x: controller.init(x.dtype), x0)
        if jax.tree.structure(before) != jax.tree.structure(after) or any(
            (a.shape, a.dtype) != (b.shape, b.dtype)
            for a, b in zip(jax.tree.leaves(before), jax.tree.leaves(after))
        ):
            raise ValueError(
                f"{name}.step must return a state of the structure, shapes and "
                f"dtypes that {name}.init({x0.dtype}) gives: {before} -> {after}"
            )
        return
    check_output_shape(
        controller, (x0,), (m,), "the controller", f"a state of shape {x0.shape}"
    )


def check_steps(n_steps):
    if not isinstance(n_steps, int) or n_steps < 1:
        raise ValueError(f"n_steps must be a positive int, got {n_steps!r}")


def rollout_model(
    model: PolynomialModel,
    controller: Controller,
    x0: Real[ArrayLike, " n"],
    n_steps: int,
    *,
    Q: Real[ArrayLike, "n n"] | None = None,
    R: Real[ArrayLike, "m m"] | None = None,
    tol: float = 1e-3,
    escape_radius: ScalarLike = st.ESCAPE_RADIUS,
) -> Rollout:
    """The closed loop ``X_{k+1} = f(X_k, c(X_k))`` on a polynomial model (eq. (13)),
    by `lax.scan`.

    **Arguments:**

    - `model`: a [`jaxcmsd.PolynomialModel`][].
    - `controller`: a callable ``X (n,) -> U (m,)``, e.g. a `LinearController` or
      `PolynomialController`.
    - `x0`: shape `(n,)`; `n_steps`: the horizon N (a Python int).
    - `Q`, `R`: cost weights `(n, n)`, `(m, m)`, finite, symmetric and positive
      semi-definite (so that the cost is never negative); default ``I`` and
      ``0.01 I``.
    - `tol`: a run converged if ``max |X_N| <= tol``.
    - `escape_radius`: a run with ``max |X_k| > escape_radius`` diverged; a scalar
      ``> 0`` (`inf`: no escape check, only the non-finite one).

    **Returns:** a `Rollout`. Never raises for a failed run: the status says.

    **Raises:** `ValueError` for arguments of the wrong shape or kind, an
    `escape_radius` that is NaN or not ``> 0``, and for
    weights `Q`, `R` that are not finite, symmetric and positive semi-definite
    (under `jit`, traced weights get an `eqx.error_if` on the cost instead).
    """
    return model_run(model, controller, x0, n_steps, Q, R, tol, escape_radius)[0]


def model_run(model, controller, x0, n_steps, Q, R, tol, escape_radius):
    """`rollout_model` (its arguments positional), and the final state from the
    scan's carry: `(Rollout, X_N)` (a sweep's summaries need no trajectory)."""
    check_steps(n_steps)
    escape_radius = escape_radius_checked(escape_radius, "rollout_model")
    x0 = check_state(x0, model.n)
    return model_run_unchecked(model, controller, x0, n_steps, Q, R, tol,
                               escape_radius)  # fmt: skip


def model_run_unchecked(model, controller, x0, n_steps, Q, R, tol, escape_radius):
    """`model_run` for arguments its caller has checked at its door (a sweep's:
    `n_steps`, the escape radius of its resolved `Integrator`, and `x0` of shape
    `(n,)`, a row of a checked `Scenarios`). The checks that depend on the run (its
    dtype, the weights, the controller) and the run-time checks stay."""
    dtype = float_dtype(x0, model.B[0], name="rollout_model")
    x0 = check_finite(x0.astype(dtype), "x0")
    check_fits(f"rollout_model: n_steps={n_steps}", (n_steps + 1, model.n), dtype)
    q, r = check_weights(Q, R, model.n, model.m, dtype)
    if isinstance(controller, AbstractDynamicController):
        raise ValueError(
            f"a controller with memory ({type(controller).__name__}) runs on a true "
            "plant (rollout_plant, or Scenarios with an AbstractSystem), not on a "
            "PolynomialModel"
        )
    check_controller(controller, x0, model.m)

    def step(x, u):
        y = model.step(x, u)
        return y, st.bounded_status(y, escape_radius)

    def body(carry, _):
        x, code, cost = carry
        x_next, u, code = st.held_step(step, x, jnp.asarray(controller(x), dtype), code)
        # The cost is a carry, not a sum over the stacked states: a sweep that only
        # asks for costs and statuses then never materialises the trajectories.
        cost = cost + _stage_cost(x, u, q, r)
        return (x_next, code, cost), (x_next, u)

    init = (x0, design_status(controller), jnp.zeros((), dtype))
    (x_final, code, cost), (xs, us) = lax.scan(body, init, None, length=n_steps)
    states = jnp.concatenate([x0[None], xs])
    return _finish(states, us, code, cost, x_final, tol), x_final


def rollout_plant(
    system: AbstractSystem,
    controller: Controller,
    x0: Real[ArrayLike, " n"],
    n_steps: int,
    dt: ScalarLike,
    *,
    Q: Real[ArrayLike, "n n"] | None = None,
    R: Real[ArrayLike, "m m"] | None = None,
    tol: float = 1e-3,
    integrator: Integrator | None = None,
    escape_radius: ScalarLike | None = None,
    solver: diffrax.AbstractSolver | None = None,
    rtol: ScalarLike | None = None,
    atol: ScalarLike | None = None,
    stepsize_controller: diffrax.AbstractStepSizeController | None = None,
    max_steps: int | None = None,
    adjoint: diffrax.AbstractAdjoint | None = None,
) -> Rollout:
    """The sampled-data closed loop on a true plant: at ``t = k dt`` the controller
    sees ``X_k``, its output is held on ``[k dt, (k+1) dt)`` and the system is
    integrated by diffrax over the interval (as [`jaxcmsd.simulate_plant`][], whose
    integrator arguments these are).

    **Arguments:** `system` any [`jaxcmsd.AbstractSystem`][]; `controller`, `x0`
    `(n,)`, `n_steps`, `Q`, `R`, `tol` as in `rollout_model`; `dt` the sample time;
    `integrator` (default `Integrator()`) and its per-call overrides as in
    `simulate_plant`.

    **Returns:** a `Rollout` (states `(N+1, n)`, inputs `(N, m)`). Never raises for
    a failed run; differentiable in the system's parameters, `x0` and the
    controller's gains.

    **Raises:** as `rollout_model` (bad shapes, or weights `Q`, `R` that are not
    finite, symmetric and positive semi-definite), and for a `dt` that is not
    positive.

    **Example:**

    ```python
    import jax.numpy as jnp
    import jaxcmsd as jc
    from jaxcmsd.systems import Duffing

    system, dt = Duffing(), 0.05
    A, B = system.discretise(dt)  # the zero-order-hold linearisation at the origin
    K, _, _ = jc.dlqr(A, B, jnp.eye(2), 0.1 * jnp.eye(1))
    x0 = jnp.array([1.0, 0.0])
    run = jc.rollout_plant(system, jc.LinearController(K), x0, 200, dt)
    print(run.states.shape, run.cost, jc.status_name(run.status))  # (201, 2), "success"
    ```
    """
    system = check_system(system)
    integrator = resolve_integrator(
        integrator,
        escape_radius=escape_radius,
        solver=solver,
        rtol=rtol,
        atol=atol,
        stepsize_controller=stepsize_controller,
        max_steps=max_steps,
        adjoint=adjoint,
    )
    with forward_mode_hint(integrator, "rollout_plant"):
        return plant_run(system, controller, x0, n_steps, dt, Q, R, tol, integrator)[0]


def plant_run(system, controller, x0, n_steps, dt, Q, R, tol, integrator):
    """`rollout_plant` with its arguments resolved, and the final state from the
    scan's carry: `(Rollout, X_N)`.
    The cost is summed in the scan's carry too, so a sweep that keeps only costs,
    statuses and final states never materialises the trajectories (which would
    otherwise be most of a sweep's run time)."""
    check_steps(n_steps)
    x0 = check_state(x0, system.n_states)
    dt = check_dt(dt)
    return plant_run_unchecked(system, controller, x0, n_steps, dt, Q, R, tol,
                               integrator, check_field=True)  # fmt: skip


def plant_run_unchecked(system, controller, x0, n_steps, dt, Q, R, tol, integrator,
                        check_field: bool = False):  # fmt: skip
    """`plant_run` for arguments its caller has checked at its door (the form
    vmapped by sweeps): `n_steps`; `x0` of shape `(n,)` and a plant whose vector
    field maps `(n,)`, `(m,)` to `(n,)` (a row and the plant of a checked
    `Scenarios`); a scalar `dt`, given for a true plant. The checks that depend on
    the run (its dtype and size, the weights, the controller) and the run-time
    checks (`prepared`) stay; `check_field` (`plant_run`'s) checks the vector field
    too, in its place among them."""
    n, m = system.n_states, system.n_inputs
    dtype = float_dtype(x0, dt, name="rollout_plant")
    check_fits(f"rollout_plant: n_steps={n_steps}", (n_steps + 1, n), dtype)
    if check_field:
        check_vector_field(system, x0.astype(dtype), m)
    system, x0, dt = prepared(system, x0, dt, dtype)
    q, r = check_weights(Q, R, n, m, dtype)
    check_controller(controller, x0, m)
    cost_fn = lambda x, u: _stage_cost(x, u, q, r)  # noqa: E731
    if isinstance(controller, AbstractDynamicController):
        run = zoh_scan(
            system,
            x0,
            dt,
            integrator,
            lambda x, _, k, c: controller.step(k, x, c),
            None,
            length=n_steps,
            code=design_status(controller),
            controller_state=controller.init(dtype),
            stateful=True,
            stage_cost=cost_fn,
        )
    else:
        run = zoh_scan(
            system,
            x0,
            dt,
            integrator,
            lambda x, _: controller(x),
            None,
            length=n_steps,
            code=design_status(controller),
            stage_cost=cost_fn,
        )
    rollout = _finish(run.states, run.inputs, run.code, run.cost, run.final_state,
                      tol, run.records, run.controller_state)  # fmt: skip
    return rollout, run.final_state
