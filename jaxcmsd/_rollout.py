"""Closed-loop rollouts: a feedback law on an identified `PolynomialModel` (eq. (13))
and, sampled-data, on the true plant (eq. (21) integrated by diffrax).

Both evaluate the controller at each sample ``k``, apply ``U_k`` for one sample
(zero-order hold on the plant), and return the states, the inputs, the quadratic cost
``sum_{k=0}^{N-1} (X_k^T Q X_k + U_k^T R U_k)`` (eq. (17) without the 1/2, over the
horizon) and a status. Write one run; `jax.vmap` gives Monte-Carlo sweeps over initial
states, plant parameters or controllers.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import lax

from . import _status as st
from ._model import PolynomialModel
from ._plant import CMSDParams
from ._simulate import (
    _check_finite,
    _checked_dt,
    _checked_state,
    _float_dtype,
    _solver_setup,
    zoh_scan,
)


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
    """

    states: jax.Array
    inputs: jax.Array
    cost: jax.Array
    status: jax.Array

    @property
    def converged(self):
        return self.status == st.SUCCESS


def _weights(q, r, n: int, m: int, dtype):
    """``Q`` `(n, n)` and ``R`` `(m, m)`; defaults ``I`` and ``0.01 I`` (the paper's
    choice, ERRATA note 5)."""
    q = jnp.eye(n, dtype=dtype) if q is None else jnp.asarray(q, dtype)
    r = 0.01 * jnp.eye(m, dtype=dtype) if r is None else jnp.asarray(r, dtype)
    if q.shape != (n, n) or r.shape != (m, m):
        raise ValueError(
            f"Q must have shape ({n}, {n}) and R ({m}, {m}); got {q.shape} and "
            f"{r.shape}"
        )
    return q, r


def _stage_cost(x, u, q, r):
    """``x^T Q x + u^T R u`` for `x` `(..., n)`, `u` `(..., m)`."""
    return jnp.einsum("...i,ij,...j->...", x, q, x) + jnp.einsum(
        "...i,ij,...j->...", u, r, u
    )


def _finish(states, inputs, code, cost, tol):
    unsettled = jnp.max(jnp.abs(states[-1])) > tol
    code = jnp.where((code == st.SUCCESS) & unsettled, st.NOT_CONVERGED, code)
    return Rollout(states, inputs, cost, code.astype(jnp.int32))


def _check_x0(x0, n: int):
    x0 = jnp.asarray(x0)
    if x0.shape != (n,):
        raise ValueError(f"x0 must have shape ({n},), got {x0.shape}")
    return x0


def _check_controller(controller, x0, m: int):
    """Trace-time check that `controller` maps a state to an input of shape (m,)."""
    try:
        out = jax.eval_shape(controller, x0)
    except Exception as e:  # a shape error inside the controller
        raise ValueError(
            f"the controller cannot be evaluated on a state of shape {x0.shape}: {e}"
        ) from e
    if getattr(out, "shape", None) != (m,):
        raise ValueError(
            f"the controller must return an input of shape ({m},) for a state of "
            f"shape {x0.shape}; it returns {getattr(out, 'shape', type(out))}"
        )


def _check_steps(n_steps):
    if not isinstance(n_steps, int) or n_steps < 1:
        raise ValueError(f"n_steps must be a positive int, got {n_steps!r}")


def rollout_model(
    model: PolynomialModel,
    controller,
    x0,
    n_steps: int,
    *,
    Q=None,
    R=None,
    tol: float = 1e-3,
    escape_radius: float = 1e6,
) -> Rollout:
    """The closed loop ``X_{k+1} = f(X_k, c(X_k))`` on a polynomial model (eq. (13)),
    by `lax.scan`.

    **Arguments:**

    - `model`: a [`jaxcmsd.PolynomialModel`][].
    - `controller`: a callable ``X (n,) -> U (m,)``, e.g. a `LinearController` or
      `PolynomialController`.
    - `x0`: shape `(n,)`; `n_steps`: the horizon N (a Python int).
    - `Q`, `R`: cost weights `(n, n)`, `(m, m)`; default ``I`` and ``0.01 I``.
    - `tol`: a run converged if ``max |X_N| <= tol``.
    - `escape_radius`: a run with ``max |X_k| > escape_radius`` diverged.

    **Returns:** a `Rollout`. Never raises for a failed run: the status says.
    """
    _check_steps(n_steps)
    x0 = _check_x0(x0, model.n)
    dtype = _float_dtype(x0, model.B[0])
    x0 = _check_finite(x0.astype(dtype), "x0")
    q, r = _weights(Q, R, model.n, model.m, dtype)

    _check_controller(controller, x0, model.m)

    def body(carry, _):
        x, code, cost = carry
        u = jnp.asarray(controller(x), dtype)
        code = jnp.where(
            (code == st.SUCCESS) & ~jnp.all(jnp.isfinite(u)), st.NONFINITE, code
        )
        alive = code == st.SUCCESS
        u = jnp.where(alive, u, 0.0)
        y = model.step(x, u)
        new = jnp.where(
            jnp.all(jnp.isfinite(y)),
            jnp.where(jnp.max(jnp.abs(y)) > escape_radius, st.ESCAPED, st.SUCCESS),
            st.NONFINITE,
        )
        code = jnp.where(alive, new, code).astype(jnp.int32)
        # The cost is a carry, not a sum over the stacked states: a sweep that only
        # asks for costs and statuses then never materialises the trajectories.
        cost = cost + _stage_cost(x, u, q, r)
        x = jnp.where(code == st.SUCCESS, y, x)
        return (x, code, cost), (x, u)

    init = (x0, jnp.asarray(st.SUCCESS, jnp.int32), jnp.zeros((), dtype))
    (_, code, cost), (xs, us) = lax.scan(body, init, None, length=n_steps)
    return _finish(jnp.concatenate([x0[None], xs]), us, code, cost, tol)


def rollout_plant(
    params: CMSDParams,
    controller,
    x0,
    n_steps: int,
    dt,
    *,
    Q=None,
    R=None,
    tol: float = 1e-3,
    escape_radius: float = 1e3,
    solver=None,
    rtol=None,
    atol=None,
    stepsize_controller=None,
    max_steps: int = 512,
    adjoint=None,
) -> Rollout:
    """The sampled-data closed loop on the true plant: at ``t = k dt`` the controller
    sees ``X_k``, its output is held on ``[k dt, (k+1) dt)`` and eq. (21) is integrated
    by diffrax over the interval (as [`jaxcmsd.simulate_plant`][], whose solver
    arguments these are).

    **Arguments:** `params` a [`jaxcmsd.CMSDParams`][]; `controller`, `x0` `(4,)`,
    `n_steps`, `Q`, `R`, `tol` as in `rollout_model`; `dt` the sample time;
    `escape_radius` (default 1e3) as in `simulate_plant`.

    **Returns:** a `Rollout` (states `(N+1, 4)`, inputs `(N, 2)`). Never raises for
    a failed run; differentiable in `params`, `x0` and the controller's gains.
    """
    if not isinstance(params, CMSDParams):
        raise ValueError(f"params must be a CMSDParams, got {type(params).__name__}")
    _check_steps(n_steps)
    x0 = _check_x0(x0, 4)
    dt = jnp.asarray(dt)
    if dt.shape != ():
        raise ValueError(f"dt must be a scalar, got shape {dt.shape}")
    dtype = _float_dtype(x0, dt)
    solver, solve_kwargs = _solver_setup(
        dtype, solver, rtol, atol, stepsize_controller, adjoint, escape_radius
    )
    params, x0 = _checked_state(jax.tree.map(jnp.asarray, params), x0, dtype)
    dt = _checked_dt(dt, dtype)
    q, r = _weights(Q, R, 4, 2, dtype)
    _check_controller(controller, x0, 2)
    states, us, code = zoh_scan(
        params,
        x0,
        dt,
        solver,
        max_steps,
        solve_kwargs,
        lambda x, _: controller(x),
        None,
        length=n_steps,
    )
    cost = jnp.sum(_stage_cost(states[:-1], us, q, r))
    return _finish(states, us, code, cost, tol)
