"""State estimation from measurements: the time-varying Kalman filter of a linear
discrete system, and the extended Kalman filter (EKF) of any `AbstractSystem`
sampled with a zero-order hold.

Both are one `lax.scan` (jit-, vmap- and grad-able, float32 and float64). Each step
predicts, then corrects with the measurement taken at the new sample:

    x-[k+1] = f(x[k], u[k]),      P-[k+1] = F P[k] F^T + QN
    S = H P- H^T + RN,   K = P- H^T S^-1,   x[k+1] = x- + K (y[k+1] - h(x-))
    P[k+1] = (I - K H) P- (I - K H)^T + K RN K^T            (Joseph form)

with ``F = df/dx`` and ``H = dh/dx`` (constant `A`, `C` for the linear filter; for the
EKF by `jax.jacfwd` through one sample interval of the plant's diffrax integration,
and through the measurement function). The Joseph form keeps ``P`` symmetric and
positive semi-definite in float32 too; ``S`` is factored by jaxcmsd's LAPACK-free
Cholesky. A step whose innovation covariance is not positive definite, or whose
plant interval fails (escape, solver failure), flags the run's `status` and holds the
estimate (the rest of the run is the last good estimate), so no NaN is returned.

**Bad values.** The noise covariances `QN`, `RN` and the prior covariance `P0` must
be finite, symmetric and positive semi-definite, the prior `x0`, the inputs and the
measurements finite. A concrete value that is not is a `ValueError` naming it, before
anything is compiled. A traced one cannot be refused: a traced `QN`, `RN`, `P0` or
`x0` that is not valid fails the whole run (status `NONFINITE`; the estimates are
zeros, the covariances zeros, the innovations zeros: finite placeholders), and a
non-finite traced input or measurement fails its own step (the estimate before it is
held).
"""

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, ArrayLike, Float, Int, Real

from . import _status as st
from ._custom_types import ScalarLike, all_finite, is_concrete, positive_finite
from ._estimation import _matrix
from ._linalg import cho_solve, cholesky
from ._simulate import (
    Integrator,
    check_dt,
    check_system,
    check_vector_field,
    prepared,
    zoh_scan,
)
from ._system import AbstractSystem
from ._weights import check_weight, weight_is_bad


class KalmanResult(eqx.Module):
    """A filter's run over ``N`` measurements ``y[1..N]``.

    **Fields:** `states` `(N+1, n)`: the estimates ``x[0] .. x[N]`` (``x[0]`` the
    prior); `covariances` `(N+1, n, n)`; `innovations` `(N, q)`, ``y[k] - h(x-[k])``;
    `status` the run's status (`SUCCESS`, or the first failure: `NONFINITE` for an
    innovation covariance that is not positive definite, a non-finite input or
    measurement, or a traced `QN`, `RN`, `P0` or `x0` that is not valid; or the
    plant's). Every array is finite, also after a failure.
    """

    # N1 = N + 1 (the estimates x[0] .. x[N]): a symbolic "N+1" cannot come first,
    # before N is bound.
    states: Float[Array, "N1 n"]
    covariances: Float[Array, "N1 n n"]
    innovations: Float[Array, "N q"]
    status: Int[Array, ""]


def _update(x_pred, p_pred, y, h_x, h_jac, rn):
    """The measurement update (Joseph form); returns (x, P, innovation, ok)."""
    s = h_jac @ p_pred @ h_jac.T + rn
    s = 0.5 * (s + s.T)
    low = cholesky(s)
    ok = jnp.all(jnp.isfinite(low)) & jnp.all(jnp.diagonal(low) > 0)
    low = jnp.where(ok, low, jnp.eye(s.shape[0], dtype=s.dtype))
    gain = cho_solve(low, h_jac @ p_pred).T  # P- H^T S^-1 (S symmetric)
    innovation = y - h_x
    x = x_pred + gain @ innovation
    eye = jnp.eye(p_pred.shape[0], dtype=p_pred.dtype)
    ikh = eye - gain @ h_jac
    p = ikh @ p_pred @ ikh.T + gain @ rn @ gain.T
    return x, 0.5 * (p + p.T), innovation, ok


def _checked_values(fn, qn, rn, x0, p0, inputs, outputs, dtype):
    """The filter's values checked in its `dtype`: `QN`, `RN`, `P0` finite,
    symmetric and positive semi-definite, `x0`, `inputs`, `outputs` finite.

    A concrete value that fails is a `ValueError` naming it (now, before anything
    is compiled). Returns whether the traced `QN`, `RN`, `P0` and `x0` are valid (a
    boolean scalar; `True` where all are concrete): the run is made only if they
    are. (A traced non-finite input or measurement fails its own step instead.)
    """
    valid = jnp.ones((), bool)
    for name, value in (("QN", qn), ("RN", rn), ("P0", p0)):
        if is_concrete(value):
            check_weight(value, f"{fn}: {name}", dtype=dtype)
        else:
            valid = valid & ~weight_is_bad(value.astype(dtype))
    for name, value in (("x0", x0), ("inputs", inputs), ("outputs", outputs)):
        if is_concrete(value):
            all_finite(value, f"{fn}: {name}", dtype)
    if not is_concrete(x0):
        valid = valid & jnp.all(jnp.isfinite(x0))
    return valid


def _placeholders(valid, qn, rn, x0, p0):
    """`QN`, `RN`, `x0`, `P0`, or where they are not `valid` the finite values of
    a run that is not made (zeros; ``RN = I``, so that its steps stay finite)."""
    eye = jnp.eye(rn.shape[0], dtype=rn.dtype)
    return (jnp.where(valid, qn, 0), jnp.where(valid, rn, eye),
            jnp.where(valid, x0, 0), jnp.where(valid, p0, 0))  # fmt: skip


def _filter(step, x0, p0, inputs, outputs, valid):
    """The filter's scan from the prior (`x0`, `p0` already `_placeholders`); a run
    whose values are not `valid` starts failed, and so holds its placeholders."""

    def body(carry, kuy):
        x, p, code = carry
        k, u, y = kuy
        x_pred, p_pred, y_pred, h_jac, plant_code = step(x, p, u, k)
        x_new, p_new, innovation, ok = _update(x_pred, p_pred, y, y_pred, h_jac,
                                               step.rn)  # fmt: skip
        good = (code == st.SUCCESS) & (plant_code == st.SUCCESS) & ok
        good = good & jnp.all(jnp.isfinite(x_new)) & jnp.all(jnp.isfinite(p_new))
        new_code = jnp.where(
            code != st.SUCCESS,
            code,
            jnp.where(plant_code != st.SUCCESS, plant_code,
                      jnp.where(good, st.SUCCESS, st.NONFINITE)),
        )  # fmt: skip
        x = jnp.where(good, x_new, x)
        p = jnp.where(good, p_new, p)
        innovation = jnp.where(good, innovation, 0.0)
        return (x, p, new_code.astype(jnp.int32)), (x, p, innovation)

    code0 = jnp.where(valid, st.SUCCESS, st.NONFINITE).astype(jnp.int32)
    init = (x0, p0, code0)
    ks = jnp.arange(inputs.shape[0], dtype=jnp.int32)
    (_, _, code), (xs, ps, innovations) = lax.scan(body, init, (ks, inputs, outputs))
    return KalmanResult(
        states=jnp.concatenate([x0[None], xs]),
        covariances=jnp.concatenate([p0[None], ps]),
        innovations=innovations,
        status=code,
    )


class _LinearStep(eqx.Module):
    a: jax.Array
    b: jax.Array
    c: jax.Array
    qn: jax.Array
    rn: jax.Array

    def __call__(self, x, p, u, k):
        del k  # time-invariant
        x_pred = self.a @ x + self.b @ u
        p_pred = self.a @ p @ self.a.T + self.qn
        return x_pred, 0.5 * (p_pred + p_pred.T), self.c @ x_pred, self.c, st.SUCCESS


def _io(fn, x0, p0, inputs, outputs, n, m, q):
    x0 = jnp.asarray(x0)
    if x0.shape != (n,):
        raise ValueError(f"{fn}: x0 must have shape ({n},), got {x0.shape}")
    p0 = _matrix(p0, "P0", (n, n), fn)
    outputs = jnp.asarray(outputs)
    if outputs.ndim == 1 and q == 1:
        outputs = outputs[:, None]
    if outputs.ndim != 2 or outputs.shape[1] != q:
        raise ValueError(f"{fn}: outputs must have shape (N, {q}), got {outputs.shape}")
    big_n = outputs.shape[0]
    if inputs is None:
        inputs = jnp.zeros((big_n, m), jnp.result_type(float, outputs))
    inputs = jnp.asarray(inputs)
    if inputs.ndim == 1 and m == 1:
        inputs = inputs[:, None]
    if inputs.shape != (big_n, m):
        raise ValueError(
            f"{fn}: inputs must have shape ({big_n}, {m}) (one per measurement), got "
            f"{inputs.shape}"
        )
    return x0, p0, inputs, outputs


def kalman_filter(
    A: Real[ArrayLike, "n n"],
    B: Real[ArrayLike, "n m"],
    C: Real[ArrayLike, "q n"],
    QN: Real[ArrayLike, "n n"],
    RN: Real[ArrayLike, "q q"] | ScalarLike,
    outputs: Real[ArrayLike, "N q"] | Real[ArrayLike, " N"],
    inputs: Real[ArrayLike, "N m"] | Real[ArrayLike, " N"] | None = None,
    *,
    x0: Real[ArrayLike, " n"],
    P0: Real[ArrayLike, "n n"],
) -> KalmanResult:
    """The time-varying Kalman filter of ``x[k+1] = A x[k] + B u[k] + w[k]``,
    ``y[k] = C x[k] + v[k]`` (``cov w = QN`` on the state, ``cov v = RN``), from the
    prior ``x0``, ``P0``: one `lax.scan` (jit-, vmap- and grad-able) that predicts,
    then corrects with the measurement of the new sample (Joseph form, so ``P`` stays
    symmetric and positive semi-definite in float32 too). A step whose innovation
    covariance is not positive definite flags the run's `status` and holds the
    estimate, so no NaN is returned. The guide: [output feedback and adaptive
    control](../guides/output-feedback.md).

    **Arguments:** `A` `(n, n)`, `B` `(n, m)`, `C` `(q, n)`, `QN` `(n, n)`, `RN`
    `(q, q)`; `outputs` `(N, q)`: ``y[1] .. y[N]``; `inputs` `(N, m)`:
    ``u[0] .. u[N-1]`` (default zeros); `x0` `(n,)`, `P0` `(n, n)`.

    **Returns:** a `KalmanResult`. Its covariances equal the Riccati recursion's, and
    they converge to `jaxcmsd.dlqe`'s steady state (tested).

    **Raises:** `ValueError` at trace time for shapes that do not fit, and for a
    concrete `QN`, `RN` or `P0` that is not finite, symmetric and positive
    semi-definite or a concrete `x0`, `inputs` or `outputs` that is not finite
    (naming it and the value). A traced `QN`, `RN`, `P0` or `x0` that is not valid
    fails the whole run (status `NONFINITE`, finite placeholders); a non-finite traced
    input or measurement fails its own step (the estimate before it is held).

    **Example:**

    ```python
    import jax
    import jax.numpy as jnp
    import jaxcmsd as jc

    A = jnp.array([[1.0, 0.1], [0.0, 1.0]])  # position and velocity, dt = 0.1
    B = jnp.array([[0.005], [0.1]])
    C = jnp.array([[1.0, 0.0]])  # the position is measured
    x = jnp.stack([jnp.arange(51) * 0.1, jnp.ones(51)], axis=1)  # a constant velocity
    y = x[1:, :1] + 0.05 * jax.random.normal(jax.random.key(0), (50, 1))
    result = jc.kalman_filter(A, B, C, 1e-4 * jnp.eye(2), 0.05**2 * jnp.eye(1), y,
                              x0=jnp.zeros(2), P0=jnp.eye(2))
    print(result.states[-1], jc.status_name(result.status))  # about (5, 1)
    ```
    """
    a = jnp.asarray(A)
    if a.ndim != 2 or a.shape[0] != a.shape[1]:
        raise ValueError(f"kalman_filter: A must be square (n, n), got {a.shape}")
    n = a.shape[0]
    b, c = jnp.asarray(B), jnp.asarray(C)
    if b.ndim != 2 or b.shape[0] != n:
        raise ValueError(f"kalman_filter: B must have shape ({n}, m), got {b.shape}")
    if c.ndim != 2 or c.shape[1] != n:
        raise ValueError(f"kalman_filter: C must have shape (q, {n}), got {c.shape}")
    m, q = b.shape[1], c.shape[0]
    qn = _matrix(QN, "QN", (n, n), "kalman_filter")
    rn = _matrix(RN, "RN", (q, q), "kalman_filter")
    x0, p0, inputs, outputs = _io("kalman_filter", x0, P0, inputs, outputs, n, m, q)
    dtype = jnp.result_type(float, a, b, c, qn, rn, x0, p0, inputs, outputs)
    valid = _checked_values("kalman_filter", qn, rn, x0, p0, inputs, outputs, dtype)
    return _kalman(*(t.astype(dtype) for t in (a, b, c, qn, rn, x0, p0, inputs,
                                                outputs)), valid)  # fmt: skip


@eqx.filter_jit
def _kalman(a, b, c, qn, rn, x0, p0, inputs, outputs, valid):
    qn, rn, x0, p0 = _placeholders(valid, qn, rn, x0, p0)
    return _filter(_LinearStep(a, b, c, qn, rn), x0, p0, inputs, outputs, valid)


class _PlantStep(eqx.Module):
    system: AbstractSystem
    measure: Callable = eqx.field(static=True)
    dt: jax.Array
    qn: jax.Array
    rn: jax.Array
    integrator: Integrator

    def transition(self, x, u, k):
        # Interval k from its own start, t = k dt: a time-varying system (`Switched`,
        # `Disturbed`) sees its true time, as in `simulate_plant`.
        run = zoh_scan(self.system, x, self.dt, self.integrator,
                       lambda _, u_k: u_k, u[None], k0=k)  # fmt: skip
        return run.final_state, run.code

    def __call__(self, x, p, u, k):
        x_pred, code = self.transition(x, u, k)
        f_jac = jax.jacfwd(lambda z: self.transition(z, u, k)[0])(x)
        p_pred = f_jac @ p @ f_jac.T + self.qn
        y_pred = self.measure(x_pred)
        h_jac = jax.jacfwd(self.measure)(x_pred)
        return x_pred, 0.5 * (p_pred + p_pred.T), y_pred, h_jac, code


def extended_kalman_filter(
    system: AbstractSystem,
    outputs: Real[ArrayLike, "N q"] | Real[ArrayLike, " N"],
    inputs: Real[ArrayLike, "N m"] | Real[ArrayLike, " N"],
    dt: ScalarLike,
    *,
    measure: Callable[[Float[Array, " n"]], Float[Array, " q"]],
    QN: Real[ArrayLike, "n n"],
    RN: Real[ArrayLike, "q q"] | ScalarLike,
    x0: Real[ArrayLike, " n"],
    P0: Real[ArrayLike, "n n"],
    integrator: Integrator | None = None,
) -> KalmanResult:
    """The extended Kalman filter of `system` sampled every `dt` with its input held
    (zero-order hold), measured by ``y[k] = measure(x[k]) + v[k]``. Each step predicts
    through one sample interval of the plant's integration, linearised by
    `jax.jacfwd` (``F = df/dx``, ``H = dh/dx``), then corrects as
    [`jaxcmsd.kalman_filter`][] does; a failed plant interval flags the run's status
    and holds the estimate. The guide: [output feedback and adaptive
    control](../guides/output-feedback.md).

    **Arguments:**

    - `system`: any `jaxcmsd.AbstractSystem`.
    - `outputs` `(N, q)`: ``y[1] .. y[N]``; `inputs` `(N, m)`: ``u[0] .. u[N-1]``.
    - `dt`: the sample time.
    - `measure`: ``x (n,) -> y (q,)``, differentiable (e.g.
      ``lambda x: x[jnp.array([0, 2])]`` for the CMSD's two positions).
    - `QN` `(n, n)`: process noise covariance per sample, on the state; `RN`
      `(q, q)`: measurement noise covariance.
    - `x0`, `P0`: the prior.
    - `integrator`: how each interval is integrated (default
      `Integrator.fixed_step()`: one Tsit5 step per sample, which
      `jax.jacfwd` differentiates directly; an adaptive integrator gets
      `diffrax.ForwardMode()` so that its Jacobian can be taken forwards).

    **Returns:** a `KalmanResult` (a failed plant interval flags its status).

    **Raises:** `ValueError` at trace time for shapes that do not fit, and for
    concrete values as `kalman_filter` (and a concrete `dt` that is not positive and
    finite); a traced `dt` that is not, or a system whose own `check()` fails, is an
    `eqx.error_if` on the returned arrays.
    """
    import diffrax

    system = check_system(system, "extended_kalman_filter: system")
    if not callable(measure):
        raise ValueError("extended_kalman_filter: measure must be a function x -> y")
    n, m = system.n_states, system.n_inputs
    y_shape = jax.eval_shape(measure, jax.ShapeDtypeStruct((n,), jnp.float32))
    if len(y_shape.shape) != 1:
        raise ValueError(
            f"extended_kalman_filter: measure must return shape (q,), got "
            f"{y_shape.shape}"
        )
    q = y_shape.shape[0]
    qn = _matrix(QN, "QN", (n, n), "extended_kalman_filter")
    rn = _matrix(RN, "RN", (q, q), "extended_kalman_filter")
    x0, p0, inputs, outputs = _io("extended_kalman_filter", x0, P0, inputs, outputs,
                                  n, m, q)  # fmt: skip
    if integrator is None:
        integrator = Integrator.fixed_step()
    direct = integrator.max_steps == 1 and isinstance(
        integrator.stepsize_controller, diffrax.ConstantStepSize
    )
    if not direct:
        integrator = integrator.replace(adjoint=diffrax.ForwardMode())
    elif (
        isinstance(integrator.solver, diffrax.AbstractRungeKutta)
        and integrator.solver.scan_kind is None
    ):
        # The direct step's stage loop as a plain loop: forward-mode differentiable
        # (used by diffrax's step, `unroll_stages=False`; unrolled stages need none).
        solver = eqx.tree_at(lambda s: s.scan_kind, integrator.solver, "lax",
                             is_leaf=lambda x: x is None)  # fmt: skip
        integrator = integrator.replace(solver=solver)
    dtype = jnp.result_type(float, qn, rn, x0, p0, inputs, outputs)
    fn = "extended_kalman_filter"
    valid = _checked_values(fn, qn, rn, x0, p0, inputs, outputs, dtype)
    if is_concrete(check_dt(dt)):
        # Now: inside the compiled `_ekf` an array `dt` is a tracer.
        positive_finite(dt, f"{fn}: dt", dtype)
    cast = lambda t: jnp.asarray(t).astype(dtype)  # noqa: E731
    return _ekf(system, measure, cast(dt), cast(qn), cast(rn), integrator, cast(x0),
                cast(p0), cast(inputs), cast(outputs), valid)  # fmt: skip


@eqx.filter_jit
def _ekf(system, measure, dt, qn, rn, integrator, x0, p0, inputs, outputs, valid):
    # The rest of `simulate_plant`'s checks, once: the system's own (`check()`), its
    # vector field's shape, a positive finite traced dt. (A traced x0 that is not
    # finite is a placeholder here, its run failed; a non-finite input fails its
    # step, as in `kalman_filter`.)
    qn, rn, x0, p0 = _placeholders(valid, qn, rn, x0, p0)
    check_vector_field(system, x0, system.n_inputs)
    system, x0, dt = prepared(system, x0, dt, x0.dtype)
    step = _PlantStep(system, measure, dt, qn, rn, integrator)
    return _filter(step, x0, p0, inputs, outputs, valid)
