"""Identification: a structure, a dataset and RLS give a `PolynomialModel`; the
model is then judged by MSE and VAF (eq. (9)-(10)) one step ahead and in free run."""

from collections.abc import Iterable

import equinox as eqx
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int, Real

from ._custom_types import ScalarLike
from ._data import Dataset
from ._metrics import mse, vaf
from ._model import PolynomialModel
from ._rls import RLSResult, rls
from ._structure import Structure


def identify(
    dataset: Dataset,
    structure: Structure,
    *,
    forgetting: ScalarLike = 1.0,
    p0: ScalarLike | Real[ArrayLike, "n_params n_params"] = 1e6,
    theta0: Real[ArrayLike, "n_params n"] | None = None,
    checkpoints: Iterable[int | np.integer] = (),
    block_size: int | None = None,
    throw: bool = True,
    forgetting_mode: str = "exponential",
) -> tuple[PolynomialModel, RLSResult]:
    """Estimate the free coefficients of `structure` from `dataset` by RLS (eq. (7)).

    The targets are ``X_{k+1}`` and the regressors ``psi(X_k, U_k)``, ``k = 0..N-1``;
    the state equations share one covariance. jit- and vmap-able (e.g. over noise
    realisations). The guide: [identification from
    states](../guides/identification.md).

    **Arguments:**

    - `dataset`: a [`jaxcmsd.Dataset`][], states `(N+1, n)` and inputs `(N, m)`.
    - `structure`: a [`jaxcmsd.Structure`][] for the same `n` and `m`: which
      coefficients of ``A_1..A_D``, ``B_0..B_I`` are free.
    - `forgetting`, `p0`, `theta0`, `checkpoints`, `block_size`, `throw`,
      `forgetting_mode`: those of [`jaxcmsd.rls`][] (`theta0` in the structure's
      parameter order, `(n_params, n)`).

    **Returns:** `(model, result)`: the `PolynomialModel` of the final estimate and the
    `RLSResult` (checkpointed estimates as theta, shape `(c, n_params, n)`; turn one
    into a model with `structure.to_model`).

    **Example:**

    ```python
    import jax
    import jax.numpy as jnp
    import jaxcmsd as jc
    from jaxcmsd.systems import Duffing

    u = jc.multisine(jax.random.key(0), 1000, 0.05, n_channels=1, amplitude=2.0)
    data = jc.run_experiment(Duffing(), jnp.zeros(2), u, 0.05)
    model, result = jc.identify(data, jc.Structure.unique(2, 1, 3, 0))  # A1..A3, B0
    print(jc.evaluate_model(model, data).free_run_vaf)  # % per state
    ```
    """
    if (
        dataset.states.shape[-1] != structure.n
        or dataset.inputs.shape[-1] != structure.m
    ):
        raise ValueError(
            f"the structure has n={structure.n}, m={structure.m}; the dataset has "
            f"states {dataset.states.shape} and inputs {dataset.inputs.shape}"
        )
    psi = structure.regressors(dataset.states, dataset.inputs)
    result = rls(
        psi,
        dataset.states[1:],
        forgetting=forgetting,
        p0=p0,
        theta0=theta0,
        checkpoints=checkpoints,
        block_size=block_size,
        throw=throw,
        forgetting_mode=forgetting_mode,
    )
    return structure.to_model(result.theta), result


class ModelFit(eqx.Module):
    """MSE and VAF per state, one step ahead and in free run, on one dataset.

    **Fields:** `one_step_mse`, `one_step_vaf`, `free_run_mse`, `free_run_vaf`, each
    shape `(n,)`; `free_run_status`, the free run's status (0 = success; a model that
    diverges is flagged and its metrics are computed on the held states).
    """

    one_step_mse: Float[Array, "*batch n"]
    one_step_vaf: Float[Array, "*batch n"]
    free_run_mse: Float[Array, "*batch n"]
    free_run_vaf: Float[Array, "*batch n"]
    free_run_status: Int[Array, "*batch"]


@eqx.filter_jit
def evaluate_model(model: PolynomialModel, dataset: Dataset) -> ModelFit:
    """Judge `model` on `dataset` (eq. (9)-(10)).

    One step ahead: ``X_hat_{k+1} = f(X_k, U_k)`` from the measured states, compared
    with ``X_{k+1}``, ``k = 0..N-1``. Free run: the model iterated from ``X_0`` on the
    inputs alone, compared with ``X_1..X_N``. jit- and vmap-able.

    **Arguments:**

    - `model`: a [`jaxcmsd.PolynomialModel`][] with `n` states and `m` inputs.
    - `dataset`: a [`jaxcmsd.Dataset`][] of the same sizes, states `(N+1, n)` and
      inputs `(N, m)`; judge a model on data it was not fitted to.

    **Returns:** a [`jaxcmsd.ModelFit`][]: MSE and VAF (%) per state, shape `(n,)`,
    one step ahead and in free run, and the free run's status (a model whose free run
    diverges is flagged, never NaN).

    **Raises:** `ValueError` when the model's and the dataset's sizes differ.
    """
    y = dataset.states[1:]
    one = model.predict(dataset.states, dataset.inputs)
    free, status = model.simulate(dataset.states[0], dataset.inputs, return_status=True)
    return ModelFit(
        mse(y, one), vaf(y, one), mse(y, free[1:]), vaf(y, free[1:]), status
    )
