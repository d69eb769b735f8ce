"""Closed-loop objectives: scalar functions of a batch of closed-loop runs that stay
finite, with finite gradients, when some runs fail.

An objective is any callable ``objective(runs) -> scalar`` where `runs` is a batched
[`jaxcmsd.Rollout`][] (states `(B, N+1, n)`, inputs `(B, N, m)`, status `(B,)`):
`jaxcmsd.tune_qr` minimises it. `ClosedLoopObjective` is the built-in family:

    J = mean_b  j_b,     j_b = sum_{k<N} t_k^p X_k^T Q X_k + U_k^T R U_k
                               + w sum_{k<N} sum_i max(|u_ki| - u_lim, 0)^2

with ``t_k = k dt``: ``p = 0`` is the quadratic cost of eq. (17) (`quadratic_cost`),
``p = 1`` a settling-time proxy that weights late errors more (`settling_cost`);
the last term penalises inputs beyond a limit (saturation itself belongs to the
controller, `u_max`).

**Failed runs.** A run that escaped, whose solver failed or that turned non-finite
contributes the constant `failure_penalty` instead of ``j_b``. Its states are held at
the last good sample (finite), and the penalty is selected by `jnp.where` *after*
``j_b`` is computed from those finite states, so the run's cotangent is exactly zero
and no ``0 * inf`` can reach the gradient. (The naive mean of per-run costs of a
diverging run is ``inf`` or NaN, and so is its gradient.) Runs that stayed bounded but
did not reach the tolerance (`not_converged`) count with their cost.
"""

from typing import Any, Protocol, runtime_checkable

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int, Real

from . import _status as st
from ._custom_types import ScalarLike, checked, positive_finite
from ._rollout import Rollout
from ._weights import check_weight, default_weights


@runtime_checkable
class PerRunObjective(Protocol):
    """What [`jaxcmsd.sweep`][] and [`jaxcmsd.stream_sweep`][] take as an
    `objective`: anything with a `per_run(runs)` method that gives one value per run
    of a batched `Rollout` (e.g. a `ClosedLoopObjective`)."""

    def per_run(self, runs: Rollout) -> Float[Array, "*batch"]:
        """One value per run, shape `(B,)`."""
        ...


def mean_over_runs(
    values: Real[ArrayLike, " B"],
    status: Int[ArrayLike, " B"],
    failure_penalty: ScalarLike,
) -> Float[Array, ""]:
    """``mean_b (failure_penalty if run b failed else values[b])``.

    The building block for user objectives: `values` `(B,)` per-run values computed
    from the (finite, held) trajectories, `status` `(B,)`. NaN-free in value and
    gradient as long as `values` is finite for every run.

    **Arguments:**

    - `values`: per-run values, shape `(B,)`, floating.
    - `status`: the runs' status codes, shape `(B,)` (a batched `Rollout.status`).
    - `failure_penalty`: the value that replaces a failed run's (escaped, solver
      failed, non-finite, design failed: [`jaxcmsd.run_failed`][]), a scalar; runs
      that are only not converged keep their value.

    **Returns:** a scalar in the dtype of `values`. A failed run's value is
    replaced by `jnp.where` before the mean, so its cotangent is exactly zero.
    jit-, vmap- and grad-able.
    """
    bad = st.run_failed(status)
    safe = jnp.where(bad, 0.0, values)  # a failed run's cotangent is exactly 0
    return jnp.mean(jnp.where(bad, jnp.asarray(failure_penalty, safe.dtype), safe))


def _non_negative(value, name):
    return checked(
        value,
        lambda x: ~(jnp.isfinite(x) & (x >= 0)),
        f"ClosedLoopObjective: {name} must be finite and >= 0",
    )


class ClosedLoopObjective(eqx.Module):
    """A closed-loop objective for [`jaxcmsd.tune_qr`][]: over a batch of runs,

        J = mean_b  j_b,     j_b = sum_{k<N} t_k^p X_k^T Q X_k + U_k^T R U_k
                                   + w sum_{k<N} sum_i max(|u_ki| - u_lim, 0)^2

    with ``t_k = k dt``: ``p = 0`` is the quadratic cost of eq. (17)
    ([`jaxcmsd.quadratic_cost`][]), ``p = 1`` a settling-time proxy that weights late
    errors more ([`jaxcmsd.settling_cost`][]); the last term penalises inputs beyond a
    limit. A run that failed (escaped, solver failed, non-finite) contributes
    `failure_penalty` instead of ``j_b``, selected after ``j_b`` is computed from its
    finite, held states, so that the value and the gradient stay finite when some runs
    fail. How tuning uses it: [control design](../guides/control-design.md).

    **Fields:**

    - `Q` `(n, n)`, `R` `(m, m)`: weights of the stage cost; `None` for the default
      weights ``I_n`` and ``0.01 I_m`` of the runs' dimensions.
    - `dt`: sample time (for ``t_k = k dt``).
    - `time_power`: ``p``; `0.0` quadratic cost, `1.0` settling-time proxy.
    - `input_limit`, `input_weight`: the input penalty (`input_weight = 0` off).
    - `failure_penalty`: the value of a failed run (default `1e4`; choose it above any
      cost a run that does not fail can have).

    All fields are arrays, so objectives that differ only in their values share one
    compiled program.

    **Raises:** `ValueError` for shapes that do not fit, and for values that do
    not make a cost: `Q`, `R` not finite, symmetric and positive semi-definite,
    `dt` not positive and finite, `time_power` not finite, `input_limit` not
    positive (`inf` is allowed: no limit), `input_weight` or `failure_penalty`
    negative or not finite (traced values get an `eqx.error_if` instead).
    """

    Q: Real[Array, "n n"] | None
    R: Real[Array, "m m"] | None
    dt: Real[Array, ""]
    time_power: Real[Array, ""]
    input_limit: Real[Array, ""] | Real[Array, " m"]
    input_weight: Real[Array, ""]
    failure_penalty: Real[Array, ""]

    def __init__(
        self,
        Q: Real[ArrayLike, "n n"] | None,
        R: Real[ArrayLike, "m m"] | None,
        dt: ScalarLike,
        time_power: ScalarLike = 0.0,
        input_limit: ScalarLike | Real[ArrayLike, " m"] = jnp.inf,
        input_weight: ScalarLike = 0.0,
        failure_penalty: ScalarLike = 1e4,
    ):
        for name, a in (("Q", Q), ("R", R)):
            shape = None if a is None else np.shape(a)
            if shape is not None and (len(shape) != 2 or shape[0] != shape[1]):
                raise ValueError(f"{name} must be square, got shape {shape}")
        for name, a in (
            ("dt", dt),
            ("time_power", time_power),
            ("input_weight", input_weight),
            ("failure_penalty", failure_penalty),
        ):
            if np.shape(a) != ():
                raise ValueError(f"{name} must be a scalar, got shape {np.shape(a)}")
        self.Q = None if Q is None else check_weight(Q, "ClosedLoopObjective: Q")
        self.R = None if R is None else check_weight(R, "ClosedLoopObjective: R")
        self.dt = positive_finite(dt, "ClosedLoopObjective: dt")
        self.time_power = checked(
            time_power,
            lambda x: ~jnp.isfinite(x),
            "ClosedLoopObjective: time_power must be finite",
        )
        self.input_limit = checked(
            input_limit,
            lambda x: ~jnp.all(x > 0),
            "ClosedLoopObjective: input_limit must be positive (inf: no limit)",
        )
        self.input_weight = _non_negative(input_weight, "input_weight")
        self.failure_penalty = _non_negative(failure_penalty, "failure_penalty")
        m = None if self.R is None else self.R.shape[0]
        if self.input_limit.ndim > 1 or (
            m is not None and self.input_limit.shape not in ((), (m,))
        ):
            raise ValueError(
                f"input_limit must be a scalar or of shape (m,) = ({m},), got "
                f"{self.input_limit.shape}"
            )

    def per_run(self, runs: Rollout) -> Float[Array, "*batch"]:
        """``j_b`` for every run, shape `(B,)` (not yet replaced for failed runs)."""
        x, u = runs.states[..., :-1, :], runs.inputs
        n, m = x.shape[-1], u.shape[-1]
        dtype = x.dtype
        q0, r0 = default_weights(n, m, dtype)
        q = q0 if self.Q is None else self.Q
        r = r0 if self.R is None else self.R
        if q.shape != (n, n) or r.shape != (m, m):
            raise ValueError(
                f"the objective's Q {q.shape} and R {r.shape} do not fit "
                f"states of size {n} and inputs of size {m}"
            )
        t = jnp.arange(x.shape[-2], dtype=dtype) * self.dt.astype(dtype)
        # t^0 = 1 also at t = 0 (jnp.power(0, 0) = 1).
        w = jnp.power(t, self.time_power.astype(dtype))
        xq = jnp.einsum("...ki,ij,...kj->...k", x, q.astype(dtype), x)
        ur = jnp.einsum("...ki,ij,...kj->...k", u, r.astype(dtype), u)
        excess = jnp.maximum(jnp.abs(u) - self.input_limit.astype(dtype), 0.0)
        over = jnp.sum(excess**2, axis=(-2, -1))
        return jnp.sum(w * xq + ur, axis=-1) + self.input_weight.astype(dtype) * over

    def __call__(self, runs: Rollout) -> Float[Array, ""]:
        """The objective, a scalar."""
        return mean_over_runs(self.per_run(runs), runs.status, self.failure_penalty)


def quadratic_cost(
    dt: ScalarLike,
    Q: Real[ArrayLike, "n n"] | None = None,
    R: Real[ArrayLike, "m m"] | None = None,
    **kwargs: Any,
) -> ClosedLoopObjective:
    """``mean_b sum_k X_k^T Q X_k + U_k^T R U_k`` (eq. (17) without the 1/2; default
    ``Q = I``, ``R = 0.01 I`` of the runs' dimensions, as the paper's); `kwargs` as
    `ClosedLoopObjective`.

    **Arguments:**

    - `dt`: the sample time, positive and finite.
    - `Q`: state weight `(n, n)`, symmetric positive semi-definite; `None`
      (default) for ``I_n``.
    - `R`: input weight `(m, m)`, symmetric positive semi-definite; `None`
      (default) for ``0.01 I_m``.
    - `kwargs`: `input_limit`, `input_weight`, `failure_penalty`, as the fields of
      [`jaxcmsd.ClosedLoopObjective`][].

    **Returns:** a [`jaxcmsd.ClosedLoopObjective`][] with ``time_power = 0``:
    called on a batched [`jaxcmsd.Rollout`][], a scalar (a failed run counts as
    `failure_penalty`).

    **Raises:** `ValueError` as [`jaxcmsd.ClosedLoopObjective`][] (shapes, and
    weights or values that do not make a cost); `TypeError` for a `time_power` in
    `kwargs`.
    """
    return ClosedLoopObjective(Q, R, dt, time_power=0.0, **kwargs)


def settling_cost(
    dt: ScalarLike,
    Q: Real[ArrayLike, "n n"] | None = None,
    R: Real[ArrayLike, "m m"] | None = None,
    **kwargs: Any,
) -> ClosedLoopObjective:
    """``mean_b sum_k t_k X_k^T Q X_k + U_k^T R U_k``: a settling-time proxy (errors
    that persist cost more the later they occur); `dt` the sample time (``t_k = k
    dt``), `Q`, `R` and `kwargs` as `quadratic_cost`.

    **Arguments:**

    - `dt`: the sample time, positive and finite (``t_k = k dt``).
    - `Q`: state weight `(n, n)`; `None` (default) for ``I_n``.
    - `R`: input weight `(m, m)`; `None` (default) for ``0.01 I_m``.
    - `kwargs`: `input_limit`, `input_weight`, `failure_penalty`, as the fields of
      [`jaxcmsd.ClosedLoopObjective`][].

    **Returns:** a [`jaxcmsd.ClosedLoopObjective`][] with ``time_power = 1``. Only
    the state term is weighted by ``t_k``, not the input term; the first sample
    (``t_0 = 0``) has no state cost.

    **Raises:** as [`jaxcmsd.quadratic_cost`][].
    """
    return ClosedLoopObjective(Q, R, dt, time_power=1.0, **kwargs)
