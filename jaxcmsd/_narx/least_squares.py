"""Fitting every term of a NARX structure by one-step least squares (the equation
error), in batch or by RLS; the scaled solve and the under-determination warning
that the selection methods (FROLS, STLSQ) share.
"""

import warnings
from typing import Any

import equinox as eqx
import jax.numpy as jnp

from .._custom_types import is_concrete
from .._data import IODataset
from .._rls import rls
from .model import NARXModel
from .structure import NARXStructure, _check_io

_METHODS = ("lstsq", "rls")


def _scaled(phi):
    """Columns scaled to unit RMS (a zero column keeps scale 1): least squares on
    monomials of different degrees is then far better conditioned."""
    rms = jnp.sqrt(jnp.mean(phi**2, axis=0))
    scale = jnp.where(rms > 0, rms, 1.0)
    return phi / scale, scale


@eqx.filter_jit
def _lstsq(phi, y):
    """Least squares on the column-scaled regressors: the coefficients and the
    numerical rank that `jnp.linalg.lstsq` used."""
    scaled, scale = _scaled(phi)
    theta, _, rank, _ = jnp.linalg.lstsq(scaled, y)
    return theta / scale[:, None], rank


def _warn_if_undetermined(what, n_terms, n_equations, max_lag, rank=None):
    """A `UserWarning` when the data cannot determine the coefficients, for which a
    one-step fit near 100 % is no evidence: without `rank` (before the fit, from the
    shapes), at least as many terms as equations, so that the fit interpolates
    whatever the data; with it (after the fit, when concrete), fewer equations but
    a numerical rank below the number of terms."""
    if rank is None:
        if n_terms < n_equations:
            return
        reason = (
            f"{n_terms} terms but only {n_equations} equations (the samples after "
            f"max_lag = {max_lag}): the least-squares fit interpolates the data, so "
            "its near-perfect one-step fit says nothing about the model"
        )
    else:
        if n_terms >= n_equations or not is_concrete(rank) or int(rank) >= n_terms:
            return
        reason = (
            f"rank-deficient regressors, rank {int(rank)} of {n_terms} terms "
            f"({n_equations} equations): the data do not determine every "
            "coefficient (the minimum-norm solution is returned)"
        )
    warnings.warn(
        f"{what}: {reason}; use fewer terms (a lower degree, frols or stlsq), more "
        "data or a richer input",
        UserWarning,
        stacklevel=3,
    )


def fit_narx(
    data: IODataset,
    structure: NARXStructure,
    *,
    method: str = "lstsq",
    **rls_kwargs: Any,
) -> NARXModel:
    """One-step (equation-error) least squares of a NARX structure on a record.

    **Arguments:**

    - `data`: an `IODataset`; `structure`: a `NARXStructure` whose channel counts
      match it.
    - `method`: `"lstsq"` (default): batch least squares on column-scaled regressors
      (SVD, `jnp.linalg.lstsq`; the minimum-norm solution when the regressor is rank
      deficient); `"rls"`: the compiled recursive least squares `jaxcmsd.rls`,
      whose keyword arguments (`forgetting`, `forgetting_mode`, `p0`, ...) follow.
      With `forgetting=1` and a large `p0` the two agree to rounding. Under
      `jax.vmap` (many records at once) use `"rls"`: batched LAPACK kernels can
      deadlock on CPU (a known issue of jaxlib 0.10: [precision, compilation and
      speed](../guides/precision-and-speed.md)).

    **Returns:** the `NARXModel`.

    **Warns:** `UserWarning` when the data cannot determine the coefficients: at
    least as many terms as equations (samples after `max_lag`), or (`"lstsq"`, when
    called eagerly) regressors of numerical rank below the number of terms.

    **Raises:** `ValueError` for data and structure that do not fit, a record no
    longer than the structure's `max_lag`, a regressor beyond memory, or an unknown
    `method`; the `rls` errors for `method="rls"`.

    **Example:**

    ```python
    import jax
    import jaxcmsd as jc
    from jaxcmsd.systems import Duffing

    with jax.enable_x64(True):  # in float32 these regressors are rank deficient
        u = jc.multisine(jax.random.key(0), 2000, 0.05, n_channels=1, amplitude=2.0)
        states = jc.simulate_plant(Duffing(), jax.numpy.zeros(2), u, 0.05)
        data = jc.IODataset(outputs=states[:-1, :1], inputs=u, dt=0.05)  # position
        structure = jc.NARXStructure.polynomial(2, 2, 3, max_input_degree=1)
        model = jc.fit_narx(data, structure)
        print(jc.evaluate_narx(model, data).free_run.fit_percent)  # fit %, free run
    ```
    """
    _check_io(data, structure, "fit_narx")
    if method not in _METHODS:
        raise ValueError(f"fit_narx: method must be one of {_METHODS}, got {method!r}")
    if method == "lstsq" and rls_kwargs:
        raise ValueError(
            f"fit_narx: {sorted(rls_kwargs)} are arguments of method='rls' only"
        )
    if not bool(rls_kwargs.get("throw", True)):
        # A failed RLS has no coefficients a NARXModel could hold (they are finite).
        raise ValueError(
            "fit_narx: throw=False is not supported (a failed fit has no model); "
            "call jaxcmsd.rls(*structure.regressors(data), throw=False) for a flag"
        )
    phi, y = structure.regressors(data)
    shape = ("fit_narx", structure.n_terms, phi.shape[0], structure.max_lag)
    _warn_if_undetermined(*shape)
    if method == "rls":
        # RLS on the scaled columns too: its prior P0 = p0 I is then the same in
        # every direction.
        scaled, scale = _scaled(phi)
        theta = rls(scaled, y, **rls_kwargs).theta / scale[:, None]
    else:
        theta, rank = _lstsq(phi, y)
        _warn_if_undetermined(*shape, rank)
    return NARXModel(structure, theta)
