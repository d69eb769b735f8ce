"""State-feedback laws as pytrees: linear ``U = -K_1 X`` (eq. (15)) and polynomial
``U = -sum_j K_j X^[j]`` (eq. (12), (23)), optionally saturated.

A controller is an `eqx.Module` whose gains are leaves: it can be vmapped over
(a batch of designs), differentiated (the tuning of Q/R differentiates through the
gains) and passed to the rollouts of `jaxcmsd._rollout`.
"""

import abc
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import DTypeLike
from jaxtyping import Array, ArrayLike, Float, Int, PyTree, Real

from . import _status as st
from ._custom_types import ScalarLike
from ._kron import kron_power


def _saturate(u, u_max):
    if u_max is None:
        return u
    u_max = jnp.asarray(u_max, u.dtype)
    return jnp.clip(u, -u_max, u_max)


def check_u_max(u_max, m: int):
    if u_max is None:
        return None
    u_max = jnp.asarray(u_max)
    if u_max.shape not in ((), (m,)):
        raise ValueError(
            f"u_max must be a scalar or of shape ({m},), got {u_max.shape}"
        )
    if isinstance(u_max, jax.core.Tracer):
        # Checked once here, not at every evaluation inside a rollout's loop.
        return eqx.error_if(
            u_max, ~jnp.all(u_max >= 0), "u_max must be >= 0 (NaN is not allowed)"
        )
    if not np.all(np.asarray(u_max) >= 0):
        raise ValueError(f"u_max must be >= 0 (and not NaN), got {u_max}")
    return u_max


class LinearController(eqx.Module):
    """``U = sat(-K X)``, eq. (15).

    **Fields:** `K` shape `(m, n)`; `u_max` `None` (no saturation), a scalar or
    shape `(m,)`: each input is clipped to ``[-u_max_i, u_max_i]``.
    """

    K: Float[Array, "m n"]
    u_max: Real[Array, ""] | Real[Array, " m"] | None = None

    def __init__(
        self,
        K: Real[ArrayLike, "m n"],
        u_max: ScalarLike | Real[ArrayLike, " m"] | None = None,
    ):
        self.K = jnp.asarray(K)
        if self.K.ndim != 2:
            raise ValueError(f"K must have shape (m, n), got {self.K.shape}")
        self.u_max = check_u_max(u_max, self.K.shape[0])

    def __call__(self, x: Real[ArrayLike, " n"]) -> Float[Array, " m"]:
        """The input for state `x` `(n,)`; returns shape `(m,)`."""
        return _saturate(-self.K @ x, self.u_max)


class PolynomialController(eqx.Module):
    """``U = sat(-sum_{j=1}^r K_j X^[j])``, eq. (12) (eq. (23) is ``r = 2``).

    **Fields:** `gains` a tuple ``(K_1, ..., K_r)``, ``K_j`` of shape `(m, n^j)`
    (e.g. from [`jaxcmsd.kronecker_gains`][]); `u_max` as in `LinearController`;
    `status`: `None` for gains given by hand, or the `int32` status of the design
    that made them (`jaxcmsd.LQRDesign` sets it): a controller whose design failed
    (`DESIGN_FAILED`) is never run, and every rollout with it reports that status.

    **Raises:** `ValueError` if the gains' shapes do not fit.
    """

    gains: tuple[Float[Array, "m _"], ...]
    u_max: Real[Array, ""] | Real[Array, " m"] | None = None
    status: Int[Array, ""] | None = None

    def __init__(
        self,
        gains: Sequence[Real[ArrayLike, "m _"]],
        u_max: ScalarLike | Real[ArrayLike, " m"] | None = None,
        status: Int[ArrayLike, ""] | None = None,
    ):
        gains = tuple(jnp.asarray(k) for k in gains)
        if not gains or gains[0].ndim != 2:
            raise ValueError("gains must start with K_1 of shape (m, n)")
        m, n = gains[0].shape
        for j, k in enumerate(gains, start=1):
            if k.shape != (m, n**j):
                raise ValueError(f"K_{j} must have shape ({m}, {n**j}), got {k.shape}")
        self.gains = gains
        self.u_max = check_u_max(u_max, m)
        self.status = None if status is None else jnp.asarray(status, jnp.int32)

    def __call__(self, x: Real[ArrayLike, " n"]) -> Float[Array, " m"]:
        """The input for state `x` `(n,)`; returns shape `(m,)`."""
        u = -sum(k @ kron_power(x, j) for j, k in enumerate(self.gains, start=1))
        return _saturate(u, self.u_max)


class AbstractDynamicController(eqx.Module):
    """A feedback law with memory: an observer's estimate, an adaptive law's model.

    The sampled-data loops ([`jaxcmsd.rollout_plant`][], and so
    [`jaxcmsd.closed_loop_runs`][], [`jaxcmsd.sweep`][],
    [`jaxcmsd.region_of_attraction`][]) call `init(dtype)` once, with the run's
    floating dtype (that of `x0` and `dt`), then at each sample
    `step(k, x_k, state)`, and hold the input it returns over the interval.
    The controller is given the plant's true state ``x_k`` and decides itself what it
    sees of it (its sensor: [`jaxcmsd.OutputFeedback`][] measures ``C x + v``; an
    adaptive state-feedback law, [`jaxcmsd.AdaptiveLQR`][], sees ``x``). It runs on
    true plants only: [`jaxcmsd.rollout_model`][] refuses it. How to write one:
    [extending jaxcmsd](../guides/extending.md#a-new-controller).

    **Fields** (abstract; a subclass gives them as class attributes, static fields
    or properties):

    - `n_states`: the size of the plant's state it reads, a Python int.
    - `n_inputs`: the size of ``u``, a Python int.

    **Subclasses define:**

    - `init(dtype) -> state`: its state before the first sample, a pytree of arrays.
    - `step(k, x, state) -> (u, new_state, record)`: `k` the sample index (an
      `int32` scalar), `x` `(n_states,)`; `u` `(n_inputs,)`; `new_state` of the
      structure, shapes and dtypes that `init` gives (it is the carry of the loop's
      `lax.scan`); `record` a small pytree stacked over the run into
      `Rollout.records` (e.g. the estimate), with `Rollout.controller_state` the
      final state.
    - optionally `design_status()`: the status its loops start from, an `int32`
      scalar; the default is `SUCCESS`. A controller whose design can fail returns
      `DESIGN_FAILED` there, so that its runs are not made and report that status.

    A failed run (escape, non-finite input) holds the controller's state from then on.

    **Raises:** nothing itself; the loops that run it raise `ValueError` at trace
    time when its `n_states` and `n_inputs` do not match the plant's, when `step`
    cannot be evaluated on a state or gives a `u` not of shape `(n_inputs,)`, or
    (naming the class) when `step` returns a state whose structure, shapes or
    dtypes differ from `init`'s.
    """

    n_states: eqx.AbstractVar[int]
    n_inputs: eqx.AbstractVar[int]

    def design_status(self) -> Int[Array, ""]:
        """The status its loops start from (`SUCCESS` unless a design failed)."""
        return jnp.asarray(st.SUCCESS, jnp.int32)

    @abc.abstractmethod
    def init(self, dtype: DTypeLike) -> PyTree:
        """The controller's state before the first sample."""

    @abc.abstractmethod
    def step(
        self, k: Int[ArrayLike, ""], x: Real[ArrayLike, " n"], state: PyTree
    ) -> tuple[Float[Array, " m"], PyTree, PyTree]:
        """``(u_k, state_{k+1}, record_k)`` at sample `k` for true state `x`."""


def design_status(controller):
    """The status a closed loop with `controller` starts from: the design's status
    for a `PolynomialController` made by a design, `SUCCESS` otherwise."""
    if isinstance(controller, PolynomialController) and controller.status is not None:
        return controller.status
    if isinstance(controller, AbstractDynamicController):
        return controller.design_status()
    return jnp.asarray(st.SUCCESS, jnp.int32)
