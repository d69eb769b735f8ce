"""Output feedback: a sensor, a steady-state Kalman observer on any polynomial model,
and the controller that joins them to a state-feedback law (LQG when the law is the
LQR gain ``K_1``; the paper's ``K_2``, ``K_3`` act on the estimate as well).

The loop at sample ``k`` (filter form, so the input uses the measurement of its own
sample):

    y_k       = C x_k + v_k                         (sensor; v_k ~ N(0, diag(std^2)))
    xf_k      = xp_k + M (y_k - C xp_k)             (measurement update)
    u_k       = feedback(xf_k)                      (e.g. -K_1 xf_k - K_2 xf_k^[2])
    xp_{k+1}  = f(xf_k, u_k)                        (prediction by the model)

With a linear model ``f(x, u) = A x + B u`` and the steady-state gain
``M = P C^T (C P C^T + RN)^-1`` (``P`` the a-priori covariance of `jaxcmsd.dlqe`)
this is the stationary Kalman filter, and python-control's predictor gain is
``L = A M``. With a polynomial model it is the constant-gain extended filter: the
gain from the model's linear part, the prediction through the whole model.
"""

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
from jax.typing import DTypeLike
from jaxtyping import Array, ArrayLike, Float, Int, PRNGKeyArray, Real

from ._controllers import AbstractDynamicController, design_status
from ._custom_types import ScalarLike, is_concrete
from ._estimation import dlqe
from ._linalg import solve
from ._model import PolynomialModel


class LinearSensor(eqx.Module):
    """``y_k = C x_k + v_k``, with ``v_k`` Gaussian, independent over samples.

    **Fields:** `C` `(q, n)`; `noise_std` a scalar or `(q,)` (0 for none); `key` a
    JAX PRNG key (the noise of sample ``k`` is drawn from ``fold_in(key, k)``, so a run
    is reproducible and a batch of keys gives independent noise), or `None` for a
    noise-free sensor.

    In `closed_loop_runs`, `sweep` and `region_of_attraction` one controller, and so
    one sensor, serves every scenario: every run sees the same noise sequence. For
    independent noise, `vmap` over controllers built with different keys.

    **Raises:** `ValueError` for a `C` that is not 2-D, a `noise_std` of the wrong
    shape, negative, or positive without a `key`.
    """

    C: Float[Array, "q n"]
    noise_std: Real[Array, ""] | Real[Array, " q"] = 0.0
    key: PRNGKeyArray | None = None

    def __init__(
        self,
        C: Real[ArrayLike, "q n"],
        noise_std: ScalarLike | Real[ArrayLike, " q"] = 0.0,
        key: PRNGKeyArray | None = None,
    ):
        self.C = jnp.asarray(C)
        if self.C.ndim != 2:
            raise ValueError(
                f"LinearSensor: C must have shape (q, n), got {self.C.shape}"
            )
        std = jnp.asarray(noise_std)
        if std.shape not in ((), (self.C.shape[0],)):
            raise ValueError(
                f"LinearSensor: noise_std must be a scalar or of shape "
                f"({self.C.shape[0]},), got {std.shape}"
            )
        if is_concrete(std):
            if not bool(jnp.all(std >= 0)):
                raise ValueError(
                    f"LinearSensor: noise_std must be >= 0, got {noise_std}"
                )
            if key is None and bool(jnp.any(std > 0)):
                raise ValueError(
                    "LinearSensor: noise_std > 0 needs a key "
                    "(key=jax.random.key(...)); with key=None the sensor would be "
                    "noise-free"
                )
        self.noise_std = std
        self.key = key

    def __call__(
        self, k: Int[ArrayLike, ""], x: Real[ArrayLike, " n"]
    ) -> Float[Array, " q"]:
        """The measurement ``y_k = C x_k + v_k`` of state `x` at sample `k`."""
        y = self.C.astype(x.dtype) @ x
        if self.key is None:
            return y
        v = jax.random.normal(jax.random.fold_in(self.key, k), y.shape, x.dtype)
        return y + jnp.asarray(self.noise_std, x.dtype) * v


def filter_gain(P, C, RN):
    """``M = P C^T (C P C^T + RN)^-1``, the measurement-update gain for the a-priori
    covariance `P`."""
    cp = C @ P
    s = cp @ C.T + RN
    return solve(0.5 * (s + s.T), cp).T


class KalmanObserver(eqx.Module):
    """A constant-gain observer on a polynomial model. At each sample, in filter
    form (the input uses the measurement of its own sample):

        xf_k      = xp_k + M (y_k - C xp_k)     (measurement update)
        xp_{k+1}  = f(xf_k, u_k)                (prediction by the model)

    With a linear model and the steady-state Kalman gain `M` this is the stationary
    Kalman filter (python-control's predictor gain is ``L = A M``); with a polynomial
    model, the constant-gain extended filter. The guide: [output feedback and
    adaptive control](../guides/output-feedback.md).

    **Fields:** `model` a [`jaxcmsd.PolynomialModel`][] (its prediction
    ``f(x, u)``); `C` `(q, n)`; `gain` the measurement-update gain `M` `(n, q)`.

    `KalmanObserver.design(model, C, QN, RN)` makes the steady-state Kalman gain of the
    model's linear part.
    """

    model: PolynomialModel
    C: Real[ArrayLike, "q n"]
    gain: Real[ArrayLike, "n q"]

    def __check_init__(self):
        n = self.model.n
        q = self.C.shape[0] if jnp.ndim(self.C) == 2 else None
        if jnp.ndim(self.C) != 2 or self.C.shape[1] != n:
            raise ValueError(f"KalmanObserver: C must have shape (q, {n}), got "
                             f"{jnp.shape(self.C)}")  # fmt: skip
        if jnp.shape(self.gain) != (n, q):
            raise ValueError(f"KalmanObserver: gain must have shape ({n}, {q}), got "
                             f"{jnp.shape(self.gain)}")  # fmt: skip

    @classmethod
    def design(
        cls,
        model: PolynomialModel,
        C: Real[ArrayLike, "q n"] | Real[ArrayLike, " n"],
        QN: Real[ArrayLike, "p p"] | ScalarLike,
        RN: Real[ArrayLike, "q q"] | ScalarLike,
        G: Real[ArrayLike, "n p"] | None = None,
    ) -> "KalmanObserver":
        """The steady-state Kalman observer of the model's linear part
        ``x+ = A_1 x + B_0 u + G w``, ``y = C x + v`` (`jaxcmsd.dlqe`'s problem;
        `G` defaults to the identity, `QN`, `RN` the covariances of ``w`` and ``v``).
        Raises as `dlqe` (bad shapes, no stabilising solution)."""
        a = model.A[0]
        n = model.n
        g = jnp.eye(n, dtype=a.dtype) if G is None else jnp.asarray(G, a.dtype)
        c = jnp.asarray(C, a.dtype)
        c = c.reshape(1, n) if c.ndim == 1 else c
        _, p, _ = dlqe(a, g, c, QN, RN)
        rn = jnp.asarray(RN, a.dtype)
        rn = rn.reshape(1, 1) if rn.ndim == 0 else rn
        return cls(model, c, filter_gain(p, c, rn))

    def correct(
        self, x_pred: Float[Array, " n"], y: Real[ArrayLike, " q"]
    ) -> Float[Array, " n"]:
        """The measurement update ``x_pred + M (y - C x_pred)``."""
        return x_pred + self.gain.astype(x_pred.dtype) @ (
            y - self.C.astype(x_pred.dtype) @ x_pred
        )

    def predict(
        self, x_filt: Real[ArrayLike, " n"], u: Real[ArrayLike, " m"]
    ) -> Float[Array, " n"]:
        """The model's prediction ``f(x_filt, u)``, in the estimate's dtype."""
        return self.model.step(x_filt, u).astype(x_filt.dtype)


class OutputFeedback(AbstractDynamicController):
    """A state-feedback law applied to an observer's estimate: at sample ``k`` the
    sensor measures ``y_k = C x_k + v_k``, the observer (a `KalmanObserver`) corrects
    its prediction into ``xf_k``, the law gives ``u_k = feedback(xf_k)``, and the
    observer predicts ``xp_{k+1}`` through its model. With a linear model and the LQR
    gain this is the LQG loop. The guide: [output feedback and adaptive
    control](../guides/output-feedback.md).

    **Fields:** `feedback` a memoryless law ``X -> U`` (e.g. a
    `jaxcmsd.PolynomialController` with ``K_1`` or ``K_1, K_2, K_3``); `observer` a
    `KalmanObserver`; `sensor` a `LinearSensor` (default: the observer's `C`,
    noise-free); `x0_estimate` the first prediction (default zero: the true initial
    state is not known).

    Its `Rollout.records` are the filtered estimates ``xf_k`` `(N, n)`.

    **Example:**

    ```python
    import jax
    import jax.numpy as jnp
    import jaxcmsd as jc
    from jaxcmsd.systems import Duffing

    system, dt = Duffing(), 0.05
    A, B = system.discretise(dt)
    K = jc.dlqr(A, B, jnp.eye(2), 0.1 * jnp.eye(1))[0]
    C = jnp.array([[1.0, 0.0]])  # only the position is measured
    observer = jc.KalmanObserver.design(jc.PolynomialModel([A], [B]), C,
                                        1e-4 * jnp.eye(2), 1e-4 * jnp.eye(1))
    sensor = jc.LinearSensor(C, 0.01, jax.random.key(0))  # with noise of std 0.01
    lqg = jc.OutputFeedback(jc.LinearController(K), observer, sensor)
    run = jc.rollout_plant(system, lqg, jnp.array([1.0, 0.0]), 200, dt, tol=0.05)
    print(jc.status_name(run.status), run.records.shape)  # the estimates, (200, 2)
    ```
    """

    feedback: Callable[[Float[Array, " n"]], Float[Array, " m"]]
    observer: KalmanObserver
    sensor: LinearSensor
    x0_estimate: Float[Array, " n"]

    def __init__(
        self,
        feedback: Callable[[Float[Array, " n"]], Float[Array, " m"]],
        observer: KalmanObserver,
        sensor: LinearSensor | None = None,
        x0_estimate: Real[ArrayLike, " n"] | None = None,
    ):
        self.feedback = feedback
        self.observer = observer
        n = observer.model.n
        self.sensor = LinearSensor(observer.C) if sensor is None else sensor
        if self.sensor.C.shape != observer.C.shape:
            raise ValueError(
                f"OutputFeedback: the sensor measures {self.sensor.C.shape[0]} outputs "
                f"of {self.sensor.C.shape[1]} states, the observer expects "
                f"{observer.C.shape}"
            )
        x0e = jnp.zeros(n) if x0_estimate is None else jnp.asarray(x0_estimate)
        if x0e.shape != (n,):
            raise ValueError(f"OutputFeedback: x0_estimate must have shape ({n},), "
                             f"got {x0e.shape}")  # fmt: skip
        self.x0_estimate = x0e

    @property
    def n_states(self) -> int:
        return self.observer.model.n

    @property
    def n_inputs(self) -> int:
        return self.observer.model.m

    def design_status(self) -> Int[Array, ""]:
        return design_status(self.feedback)

    def init(self, dtype: DTypeLike) -> Float[Array, " n"]:
        return self.x0_estimate.astype(dtype)

    def step(
        self,
        k: Int[ArrayLike, ""],
        x: Real[ArrayLike, " n"],
        state: Float[Array, " n"],
    ) -> tuple[Float[Array, " m"], Float[Array, " n"], Float[Array, " n"]]:
        y = self.sensor(k, x)
        xf = self.observer.correct(state, y)
        u = jnp.asarray(self.feedback(xf), x.dtype)
        return u, self.observer.predict(xf, u), xf


class ScheduledController(AbstractDynamicController):
    """``before(x)`` for samples ``k < k_switch``, ``after(x)`` from then on: e.g. an
    oracle that is given a plant's change the moment it happens.

    **Fields:** `before`, `after` memoryless laws ``X -> U``; `k_switch` the sample
    index (an int or an int array, vmappable); `n_states`, `n_inputs` (static).
    """

    before: Callable[[Float[Array, " n"]], Float[Array, " m"]]
    after: Callable[[Float[Array, " n"]], Float[Array, " m"]]
    k_switch: Int[ArrayLike, ""]
    n_states: int = eqx.field(static=True)
    n_inputs: int = eqx.field(static=True)

    def design_status(self) -> Int[Array, ""]:
        return jnp.maximum(design_status(self.before), design_status(self.after))

    def init(self, dtype: DTypeLike) -> tuple[()]:
        return ()

    def step(
        self, k: Int[ArrayLike, ""], x: Real[ArrayLike, " n"], state: tuple[()]
    ) -> tuple[Float[Array, " m"], tuple[()], None]:
        early = k < self.k_switch
        u = jnp.where(early, self.before(x), self.after(x))
        return u, state, None
