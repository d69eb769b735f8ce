"""Structure selection by forward-regression orthogonal least squares (FROLS): terms
chosen greedily by their error-reduction ratio, the model size by an information
criterion or by the free-run error on validation data.
"""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from .. import _status as st
from .._custom_types import check_fits
from .._data import IODataset
from .least_squares import _scaled, _warn_if_undetermined
from .model import NARXModel
from .structure import NARXStructure, _check_io, _integer


@dataclasses.dataclass(frozen=True)
class FROLSResult:
    """What `frols` returns.

    **Fields:**

    - `model`: the `NARXModel` of the chosen terms, least-squares coefficients.
    - `order`: indices (into the candidate structure's terms) in the order selected.
    - `err`: the error-reduction ratio of each selected term (summed over outputs
      divided by their number: a fraction of the output energy), in that order.
    - `criterion`: the stopping value after each number of terms (the information
      criterion, or the validation RMSE).
    - `n_terms`: the number of terms chosen.
    - `names`: the chosen terms' names.
    """

    model: NARXModel
    order: tuple[int, ...]
    err: tuple[float, ...]
    criterion: tuple[float, ...]
    n_terms: int
    names: tuple[str, ...]


def _mean_err(wy, ww, alive, yy):
    """Each candidate's error-reduction ratio, averaged over the outputs that have
    energy (an all-zero output has nothing to explain)."""
    has = yy > 0
    ratio = wy**2 / (jnp.where(alive, ww, 1.0)[:, None] * jnp.where(has, yy, 1.0))
    return jnp.sum(jnp.where(has, ratio, 0.0), axis=1) / jnp.maximum(jnp.sum(has), 1)


@eqx.filter_jit
def _frols_path(phi, y, max_terms: int):
    """Orthogonal forward regression: `max_terms` steps of modified Gram-Schmidt over
    all candidates, each choosing the candidate of largest error-reduction ratio."""
    n, m = phi.shape
    dtype = phi.dtype
    yy = jnp.sum(y * y, axis=0)  # (q,)
    norms0 = jnp.sum(phi * phi, axis=0)
    tol = jnp.finfo(dtype).eps ** 0.5 if dtype == jnp.float32 else 1e-10

    def step(carry, _):
        q, chosen = carry
        ww = jnp.sum(q * q, axis=0)
        wy = q.T @ y  # (m, q)
        alive = (
            (~chosen) & (ww > tol * jnp.where(norms0 > 0, norms0, 1.0)) & (norms0 > 0)
        )
        err = _mean_err(wy, ww, alive, yy)
        err = jnp.where(alive, err, -jnp.inf)
        j = jnp.argmax(err)
        g = q[:, j]
        gg = ww[j]
        a = (g @ q) / gg  # projections of every column on g (MGS)
        q = q - g[:, None] * a[None, :]  # the chosen column becomes 0
        chosen = chosen.at[j].set(True)
        gy = wy[j] / gg
        return (q, chosen), (j, err[j], a, gy, gg, jnp.any(alive))

    init = (phi, jnp.zeros((m,), bool))
    _, path = lax.scan(step, init, None, length=max_terms)
    return (*path, yy)


@eqx.filter_jit
def _frols_gram_path(phi, y, max_terms: int):
    """The same forward regression in the Gram domain: with ``G = Phi^T Phi`` and
    ``c = Phi^T y``, orthogonalising every column against the chosen one is the
    rank-one downdate ``G <- G - G[:, j] G[j, :] / G[j, j]`` (and likewise ``c``),
    ``O(M^2)`` per term instead of ``O(N M)``: the data are read once, for ``G``.
    It squares the condition number, so it is for float64 and column-scaled data."""
    m = phi.shape[1]
    dtype = phi.dtype
    gram, cross = phi.T @ phi, phi.T @ y
    yy = jnp.sum(y * y, axis=0)
    norms0 = jnp.diagonal(gram)
    tol = jnp.finfo(dtype).eps ** 0.5 if dtype == jnp.float32 else 1e-10

    def step(carry, _):
        g, c, chosen = carry
        ww = jnp.diagonal(g)
        alive = (
            (~chosen) & (ww > tol * jnp.where(norms0 > 0, norms0, 1.0)) & (norms0 > 0)
        )
        err = _mean_err(c, ww, alive, yy)
        err = jnp.where(alive, err, -jnp.inf)
        j = jnp.argmax(err)
        gg = ww[j]
        a = g[j] / gg
        gy = c[j] / gg
        g = g - jnp.outer(g[:, j], a)
        c = c - a[:, None] * c[j][None, :]
        chosen = chosen.at[j].set(True)
        return (g, c, chosen), (j, err[j], a, gy, gg, jnp.any(alive))

    init = (gram, cross, jnp.zeros((m,), bool))
    _, path = lax.scan(step, init, None, length=max_terms)
    return (*path, yy)


def _triangular_theta(order, a, gy, k):
    """Coefficients of the first `k` selected terms from the MGS factors: solve
    ``U theta = g`` with ``U[r, s] = a_r[order[s]]`` (unit upper triangular)."""
    u = np.eye(k) + np.triu(np.asarray(a)[:k][:, list(order[:k])], 1)
    # Back substitution (NumPy: k is at most a few hundred and this runs once).
    theta = np.zeros((k, gy.shape[1]))
    for r in range(k - 1, -1, -1):
        theta[r] = gy[r] - u[r, r + 1 :] @ theta[r + 1 :]
    return theta


_CRITERIA = ("aic", "bic", "fpe")


def _information(rss, n, k, criterion):
    """Information criteria of a fit with `k` terms and residual sum of squares
    `rss` per output, summed over outputs."""
    var = np.maximum(rss, np.finfo(float).tiny) / n
    if criterion == "aic":
        return float(np.sum(n * np.log(var) + 2 * k))
    if criterion == "bic":
        return float(np.sum(n * np.log(var) + k * np.log(n)))
    return float(np.sum(n * np.log(var) + n * np.log((n + k) / (n - k))))  # fpe


def frols(
    data: IODataset,
    structure: NARXStructure,
    *,
    max_terms: int,
    criterion: str = "aic",
    validation: IODataset | None = None,
    validation_init: int | None = None,
    method: str = "mgs",
) -> FROLSResult:
    """Forward regression with orthogonal least squares (FROLS, Billings): choose
    terms of `structure` one at a time by their error-reduction ratio (ERR), the
    fraction of the output energy each explains once orthogonalised against those
    already chosen.

    **Arguments:**

    - `data`: the estimation record; `structure`: the candidate terms.
    - `max_terms`: the most terms to choose (at most `structure.n_terms`).
    - `criterion`: how many of the ranked terms to keep: `"aic"` (default),
      `"bic"` or `"fpe"`, the information criterion of the one-step residual,
      minimised over ``1..max_terms``; or `"validation"`: the free-run RMSE on
      `validation` (from its first `validation_init` outputs, default `max_lag`),
      minimised over the same range (unstable candidates are skipped).

    - `method`: `"mgs"` (default), modified Gram-Schmidt over the data columns, the
      numerically robust classic; or `"gram"`, the same recursion on the Gram matrix
      ``Phi^T Phi`` (the data read once: several times faster on long records,
      at the cost of squaring the condition number; float64, and the candidates
      then rank as by `"mgs"` as long as the chosen terms are well determined).

    Selection runs as one compiled program; the stopping rule runs eagerly, so
    `frols` is not itself jitted.
    ERR is invariant to the columns' scales, so no scaling is needed. With several
    outputs the ERR is averaged over them (one structure for all).

    **Returns:** a `FROLSResult`.

    **Warns:** `UserWarning` when the chosen model has as many terms as equations
    (it interpolates the estimation data).

    **Raises:** `ValueError` for a bad `max_terms` or `criterion`,
    `criterion="validation"` without `validation` data, or a regressor or selection
    path beyond memory.
    """
    _check_io(data, structure, "frols")
    max_terms = _integer(max_terms, "frols: max_terms")
    if not 1 <= max_terms <= structure.n_terms:
        raise ValueError(
            f"frols: max_terms must be in [1, {structure.n_terms}], got {max_terms}"
        )
    if criterion not in _CRITERIA + ("validation",):
        raise ValueError(
            f"frols: criterion must be one of {_CRITERIA + ('validation',)}, got "
            f"{criterion!r}"
        )
    if criterion == "validation":
        if validation is None:
            raise ValueError("frols: criterion='validation' needs validation data")
        _check_io(validation, structure, "frols (validation)")
        lowest = max(structure.max_lag, 1)
        validation_init = (
            lowest
            if validation_init is None
            else _integer(validation_init, "frols: validation_init")
        )
        if not lowest <= validation_init < validation.n_samples:
            raise ValueError(
                f"frols: validation_init must be in [{lowest}, {validation.n_samples})"
                f" (the validation record's length), got {validation_init}"
            )
    if method not in ("mgs", "gram"):
        raise ValueError(f"frols: method must be 'mgs' or 'gram', got {method!r}")
    n_cand, dtype = structure.n_terms, data.outputs.dtype
    if method == "gram":
        check_fits(
            f"frols: the Gram matrix of {n_cand:,} candidates", (n_cand, n_cand), dtype
        )
    check_fits(
        f"frols: the selection path of {max_terms:,} steps over {n_cand:,} candidates",
        (max_terms, n_cand),
        dtype,
    )
    phi, y = structure.regressors(data)
    n = phi.shape[0]
    if not bool(jnp.any(y != 0)):
        raise ValueError("frols: every output is zero on these data")
    if criterion == "fpe" and max_terms >= n:
        raise ValueError(f"frols: fpe needs max_terms < {n} samples")
    # Unit-RMS columns: ERR does not change, the factors are better conditioned, and
    # the coefficients are scaled back after the triangular solves.
    phi, col = _scaled(phi)
    path = (_frols_path if method == "mgs" else _frols_gram_path)(phi, y, max_terms)
    order, err, a, gy, gg, alive, yy = jax.device_get(path)
    col = np.asarray(col)
    # Stop where no candidate was left (all the rest dependent on those chosen).
    usable = int(np.argmin(alive)) if not alive.all() else max_terms
    if usable == 0:
        raise ValueError("frols: every candidate term is zero on these data")
    order = [int(j) for j in order[:usable]]
    # The residual energy after k terms: ||y||^2 - sum_i (g_i . y)^2 / (g_i . g_i).
    rss = yy[None, :] - np.cumsum(gy[:usable] ** 2 * gg[:usable, None], axis=0)
    thetas = [
        _triangular_theta(order, a, gy, k) / col[order[:k], None]
        for k in range(1, usable + 1)
    ]
    if criterion == "validation":
        values = _validation_rmse(structure, order, thetas, validation, validation_init)
    else:
        values = [
            _information(np.maximum(rss[k - 1], 0.0), n, k, criterion)
            for k in range(1, usable + 1)
        ]
    if not np.isfinite(values).any():
        raise ValueError(
            "frols: every candidate model is unstable in free run on the validation "
            "data (criterion='validation'); use an information criterion, or check "
            "the data"
        )
    best = int(np.nanargmin(values)) + 1
    _warn_if_undetermined("frols", best, n, structure.max_lag)
    chosen = structure.select(order[:best])
    model = NARXModel(chosen, jnp.asarray(thetas[best - 1], phi.dtype))
    return FROLSResult(
        model=model,
        order=tuple(order),
        err=tuple(float(e) for e in err[:usable]),
        criterion=tuple(float(v) for v in values),
        n_terms=best,
        names=tuple(chosen.term_names()),
    )


def _validation_rmse(structure, order, thetas, validation, init):
    """Free-run RMSE on `validation` of the models with the first k ranked terms,
    k = 1..len(order), all simulated at once (`vmap`); inf for unstable ones."""
    sub = structure.select(order)
    k = len(order)
    padded = np.zeros((k, k, thetas[0].shape[1]))
    for i, t in enumerate(thetas):
        padded[i, : i + 1] = t
    dtype = validation.outputs.dtype
    rmse, code = _batched_free_run_rmse(
        sub, jnp.asarray(padded, dtype), validation, init
    )
    rmse, code = np.asarray(rmse), np.asarray(code)
    return [float(r) if c == st.SUCCESS else np.inf for r, c in zip(rmse, code)]


@eqx.filter_jit
def _batched_free_run_rmse(structure, thetas, data, init):
    radius = 10.0 * jnp.max(jnp.abs(data.outputs)) + 1.0

    def one(theta):
        model = NARXModel(structure, theta)
        y, code = model.simulate(
            data.inputs, data.outputs[:init], escape_radius=radius, return_status=True
        )
        err = y[init:] - data.outputs[init:]
        return jnp.sqrt(jnp.mean(err**2)), code

    return jax.vmap(one)(thetas)
