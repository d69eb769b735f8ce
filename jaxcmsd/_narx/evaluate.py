"""Judging a NARX model on a record: the metrics of `jaxcmsd._metrics` one step ahead
(from the measured outputs) and in free run (from the inputs alone), as
`evaluate_model` does for state-space models."""

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, Int, Real

from .. import _status as st
from .._custom_types import ScalarLike, escape_radius_checked
from .._data import IODataset
from .._metrics import fit_percent, mse, nrmse, r2, rmse, vaf
from .model import NARXModel
from .structure import _check_io


class FitMetrics(eqx.Module):
    """The metrics of one prediction against the measured outputs, per output.

    **Fields:** `mse`, `rmse`, `nrmse`, `r2`, `fit_percent` and `vaf` (see
    `jaxcmsd.mse` etc.), each of shape `(q,)` for `q` outputs.

    Build one with `FitMetrics.of(y, y_hat)`.
    """

    mse: Float[Array, "*q"]
    rmse: Float[Array, "*q"]
    nrmse: Float[Array, "*q"]
    r2: Float[Array, "*q"]
    fit_percent: Float[Array, "*q"]
    vaf: Float[Array, "*q"]

    @classmethod
    def of(
        cls, y: Real[ArrayLike, " N *q"], y_hat: Real[ArrayLike, " N *q"]
    ) -> "FitMetrics":
        """The metrics of `y_hat` against `y`, both of shape `(N, q)` (or `(N,)`:
        then every field is a scalar). **Raises:** as `jaxcmsd.vaf`."""
        return cls(
            mse(y, y_hat),
            rmse(y, y_hat),
            nrmse(y, y_hat),
            r2(y, y_hat),
            fit_percent(y, y_hat),
            vaf(y, y_hat),
        )


class NARXFit(eqx.Module):
    """What `evaluate_narx` returns.

    **Fields:**

    - `one_step`: `FitMetrics` of the one-step-ahead prediction, against
      ``y[max_lag:]``.
    - `free_run`: `FitMetrics` of the free run, against ``y[init:]``.
    - `free_run_status`: the free run's status (`jaxcmsd.RESULTS` code; `SUCCESS`,
      `ESCAPED` or `NONFINITE`). A free run that diverged is flagged here, not
      raised, and its metrics are those of the outputs held at the last good value.
    - `simulated`: the free run's outputs, shape `(N, ny)`: the first `init`
      measured outputs, then the simulated ones.
    - `init`: the number of measured outputs the free run started from (static).
    """

    one_step: FitMetrics
    free_run: FitMetrics
    free_run_status: Int[Array, "*batch"]
    simulated: Float[Array, "*batch N ny"]
    init: int = eqx.field(static=True)


def evaluate_narx(
    model: NARXModel,
    data: IODataset,
    init: int | None = None,
    *,
    escape_radius: ScalarLike | None = None,
) -> NARXFit:
    """Judge a NARX model on a record, one step ahead and in free run.

    One step ahead: `model.predict(data)`, ``y_hat[k]`` from the measured outputs
    and inputs, compared with ``y[k]``, ``k = max_lag .. N-1``. Free run:
    `model.free_run(data, init, return_status=True)`, the outputs simulated from the
    inputs alone after the first `init` measured ones, compared with ``y[k]``,
    ``k = init .. N-1``.

    **Arguments:**

    - `model`: a `jaxcmsd.NARXModel`; `data`: a `jaxcmsd.IODataset` with its numbers
      of outputs and inputs.
    - `init`: the measured outputs that start the free run (default `max_lag`, at
      least 1); ``max(max_lag, 1) <= init < N``.
    - `escape_radius`: a free run with ``max |y| > escape_radius`` has diverged
      (`ESCAPED`); a scalar ``> 0`` (`inf`: no escape check, only the non-finite
      one). Default: 10 times the largest measured ``|y|`` (as
      `jaxcmsd.refine_free_run`'s default `escape_factor`), or
      `jaxcmsd.ESCAPE_RADIUS` if the outputs are all zero.

    **Returns:** a `NARXFit`.

    **Raises:** `ValueError` for a model or data of the wrong type, channel counts
    that differ, a record no longer than `max_lag`, an `init` outside its range, or
    an `escape_radius` that is NaN, ``<= 0`` or not a scalar; as `jaxcmsd.vaf` for
    non-finite data.
    """
    if not isinstance(model, NARXModel):
        raise ValueError(
            f"evaluate_narx: model must be a NARXModel, got {type(model).__name__}"
        )
    s = model.structure
    _check_io(data, s, "evaluate_narx", owner="model")
    n, first = data.n_samples, max(s.max_lag, 1)
    if n <= first:
        raise ValueError(
            f"evaluate_narx: the data need more than max(max_lag, 1) = {first} "
            f"samples, got {n}"
        )
    init = first if init is None else init
    if isinstance(init, bool) or int(init) != init or not first <= int(init) < n:
        raise ValueError(
            f"evaluate_narx: init must be an integer in [max(max_lag, 1) = {first}, "
            f"N = {n}), got {init!r}"
        )
    if escape_radius is not None:
        escape_radius = escape_radius_checked(escape_radius, "evaluate_narx")
    return _evaluate(model, data, int(init), escape_radius)


@eqx.filter_jit
def _evaluate(model, data, init, escape_radius):
    y = data.outputs
    if escape_radius is None:
        top = 10.0 * jnp.max(jnp.abs(y))
        escape_radius = jnp.where(top > 0, top, st.ESCAPE_RADIUS)
    one = model.predict(data)
    free, status = model.free_run(
        data, init, escape_radius=escape_radius, return_status=True
    )
    return NARXFit(
        one_step=FitMetrics.of(y[model.structure.max_lag :], one),
        free_run=FitMetrics.of(y[init:], free[init:]),
        free_run_status=status,
        simulated=free,
        init=init,
    )
