"""Fitting NARX models: one-step least squares (equation error), structure selection
(FROLS with the error-reduction ratio, and sequentially thresholded least squares),
and refinement of the free-run simulation error by gradients through `lax.scan`.

**Equation error and simulation error.** Least squares on the one-step regressors
minimises the *equation* error ``y[k] - theta^T phi(z_k)``, in which the regressors
hold measured outputs. With noise on the measured outputs this is an errors-in-
variables problem and the estimate is biased (the noise sits in the regressors); the
free run, which never sees a measured output after its start, then drifts. Minimising
the *simulation* error, ``y[k] - y_sim[k]`` over the whole record, removes that bias
(the output-error model is the right one for output noise) and optimises what the
model is judged on, at the price of a non-convex problem: it is started from the
least-squares estimate (`refine_free_run`).
"""

import dataclasses
import functools
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from . import _status as st
from ._custom_types import check_fits, is_concrete, nonnegative_finite
from ._data import IODataset
from ._narx import (
    NARXModel,
    NARXStructure,
    _check_io,
    _integer,
    _simulate as _narx_simulate,
)
from ._rls import rls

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
    data: IODataset, structure: NARXStructure, *, method: str = "lstsq", **rls_kwargs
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

    jax.config.update("jax_enable_x64", True)
    u = jc.multisine(jax.random.key(0), 2000, 0.05, n_channels=1, amplitude=2.0)
    states = jc.simulate_plant(Duffing(), jax.numpy.zeros(2), u, 0.05)
    data = jc.IODataset(outputs=states[:-1, :1], inputs=u, dt=0.05)  # position only
    structure = jc.NARXStructure.polynomial(2, 2, 3, max_input_degree=1)  # affine in u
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


# --- FROLS ---------------------------------------------------------------------------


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


# --- STLSQ ---------------------------------------------------------------------------


def stlsq(
    data: IODataset,
    structure: NARXStructure,
    *,
    threshold: float,
    max_iterations: int = 20,
) -> NARXModel:
    """Sequentially thresholded least squares (the sparse regression of SINDy, as
    PySINDy's `STLSQ`): fit, drop the terms whose scaled coefficient is below
    `threshold`, refit on the rest, until nothing changes.

    The coefficients are compared on a common scale: coefficient times the RMS of
    its regressor column divided by the RMS of the output, i.e. the term's
    contribution to the output in units of the output's size (PySINDy thresholds the
    raw coefficients, or those of normalised columns with `normalize_columns`; the
    scale here also makes the threshold independent of the output's units). A term
    is kept if it matters for any output.

    **Arguments:** `data`, `structure` as `fit_narx`; `threshold` >= 0;
    `max_iterations` >= 1.

    **Returns:** the `NARXModel` on the kept terms (least-squares coefficients).

    **Warns:** as `fit_narx`, for the kept terms.

    **Raises:** `ValueError` for a negative `threshold`, or if no term survives it.
    """
    _check_io(data, structure, "stlsq")
    if not float(threshold) >= 0:
        raise ValueError(f"stlsq: threshold must be >= 0, got {threshold}")
    if int(max_iterations) < 1:
        raise ValueError(f"stlsq: max_iterations must be >= 1, got {max_iterations}")
    phi, y = structure.regressors(data)
    scaled, col = _scaled(phi)
    y_rms = jnp.sqrt(jnp.mean(y**2, axis=0))
    y_rms = np.asarray(jnp.where(y_rms > 0, y_rms, 1.0))
    keep = np.arange(structure.n_terms)
    for _ in range(int(max_iterations)):
        theta = np.asarray(_lstsq(scaled[:, keep], y)[0])  # of the scaled columns
        big = np.any(np.abs(theta) / y_rms >= float(threshold), axis=1)
        if not big.any():
            raise ValueError(
                f"stlsq: no term has a scaled coefficient >= threshold = {threshold}"
            )
        if big.all():
            break
        keep = keep[big]
    shape = ("stlsq", len(keep), phi.shape[0], structure.max_lag)
    _warn_if_undetermined(*shape)
    theta, rank = _lstsq(phi[:, keep], y)
    _warn_if_undetermined(*shape, rank)
    return NARXModel(structure.select(keep), theta)


# --- simulation-error refinement -----------------------------------------------------

_OPTIMIZERS = ("levenberg_marquardt", "lbfgs")


class RefineResult(eqx.Module):
    """What `refine_free_run` returns.

    **Fields:**

    - `model`: the best stable model met (the start included), by the free-run
      RMSE on the judging record (the validation data if given, else the training
      record).
    - `rmse`: the judging free-run RMSE after each stage, shape `(1 + stages,)`
      (entry 0: the start); inf where the free run was unstable.
    - `statuses`: the free-run status after each stage (`jaxcmsd.RESULTS` codes).
    - `losses`: the training loss (mean square simulation error over the window,
      in output units squared) at the end of each stage, shape `(stages,)`.
    - `steps`: the optimizer's steps per stage.
    - `stages`: what each stage fitted, e.g. ``("segments of 500", "window 65062")``
      (static).
    - `best`: which entry of `rmse` the model is (0 if no stage improved on the
      start).
    - `status`: `SUCCESS` if the returned model is stable, else `ESCAPED` or
      `NONFINITE` (every candidate, the start included, was unstable).
    """

    model: NARXModel
    rmse: jax.Array
    statuses: jax.Array
    losses: jax.Array
    steps: jax.Array
    stages: tuple[str, ...] = eqx.field(static=True)
    best: int = eqx.field(static=True)
    status: int = eqx.field(static=True)


def _free_run_residuals(model, data, init, radius):
    y, code = model.simulate(
        data.inputs, data.outputs[:init], escape_radius=radius, return_status=True
    )
    return y[init:] - data.outputs[init:], code


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _free_run_in_theta(structure, theta, inputs, y0, radius):
    """The free run's outputs after `y0`, `(N - N0, ny)`, as a function of `theta`
    whose derivative is the *sensitivity recursion*
    ``dy[k] = phi(z_k) dtheta + sum_i (df/dy[k-i]) dy[k-i]``: the explicit part is
    one matrix product over the whole run and the recursion is linear in the lagged
    outputs only, instead of differentiating every monomial inside the `lax.scan`
    for every tangent (``jax.jacfwd`` through `NARXModel.simulate` costs
    ``n_terms^2`` per sample, this ``n_terms * output_lags``). Only `theta` is
    differentiated (the data are constants here)."""
    y, _, _ = _narx_simulate(NARXModel(structure, theta), inputs, y0, radius)
    return y[y0.shape[0] :]


@_free_run_in_theta.defjvp
def _free_run_in_theta_jvp(structure, primals, tangents):
    theta, inputs, y0, radius = primals
    dtheta = tangents[0]
    model = NARXModel(structure, theta)
    y, _, oks = _narx_simulate(model, inputs, y0, radius)
    n0, ny, na = y0.shape[0], structure.n_outputs, structure.output_lags
    z = structure.variables(y, inputs)[n0 - structure.max_lag :]
    # Held (failed) steps contribute nothing: their variables are zeroed, as the
    # forward run does, so that a non-finite input cannot reach a gradient as NaN.
    z = jnp.where(oks[:, None], z, 0)
    phi = structure.phi(z)  # (M, T)
    explicit = phi @ dtheta.astype(phi.dtype)  # (M, ny): linear in the tangent

    def f(zk):
        return structure.phi(zk) @ theta.astype(zk.dtype)

    # df/dz at every sample, restricted to the lagged outputs: (M, ny, ny * na).
    gains = jax.vmap(jax.jacfwd(f))(z)[:, :, : ny * na]

    def body(carry, xs):
        win, last = carry
        a, g, ok = xs
        dy = a + g @ win.reshape(-1)
        # A held step repeats the last good output, so its tangent too.
        dy = jnp.where(ok, dy, last)
        if na:
            win = jnp.where(ok, jnp.concatenate([dy[:, None], win[:, :-1]], 1), win)
        return (win, dy), dy

    zero = jnp.zeros((ny,), explicit.dtype)
    win0 = jnp.zeros((ny, na), explicit.dtype)
    _, dys = lax.scan(body, (win0, zero), (explicit, gains, oks))
    return y[n0:], dys


@eqx.filter_jit
def _judge(model, data, init, radius):
    err, code = _free_run_residuals(model, data, init, radius)
    return jnp.sqrt(jnp.mean(err**2)), code


def _segments(data: IODataset, length: int | None, init: int):
    """The record as `(S, init + L)` segments, each a free run of L samples started
    from the `init` measured outputs before it (`length=None`: one segment, the
    whole record)."""
    n = data.n_samples
    if length is None:
        return data.inputs[None], data.outputs[None]
    count = (n - init) // length
    starts = np.arange(count) * length
    index = starts[:, None] + np.arange(init + length)[None, :]
    return data.inputs[index], data.outputs[index]


def _segment_residuals(structure, theta, inputs, outputs, init, radius):
    """Free-run errors of every segment (`vmap`), flattened."""

    def one(u, y):
        return _free_run_in_theta(structure, theta, u, y[:init], radius) - y[init:]

    return jax.vmap(one)(inputs, outputs).reshape(-1)


@eqx.filter_jit
def _stage_lm(structure, p0, scale, inputs, outputs, init, radius, max_steps, tols):
    import optimistix as optx

    n_res = inputs.shape[0] * (inputs.shape[1] - init) * outputs.shape[2]

    def residual(p, _):
        # Held outputs after an escape keep the residual finite (and large): the
        # trust region then rejects the step instead of meeting a NaN.
        err = _segment_residuals(structure, p * scale, inputs, outputs, init, radius)
        return err / jnp.sqrt(n_res)

    sol = optx.least_squares(
        residual,
        optx.LevenbergMarquardt(rtol=tols[0], atol=tols[1]),
        p0,
        max_steps=max_steps,
        throw=False,
    )
    loss = jnp.sum(residual(sol.value, None) ** 2)
    return sol.value, loss, sol.stats["num_steps"]


@eqx.filter_jit
def _stage_lbfgs(structure, p0, scale, inputs, outputs, init, radius, max_steps):
    import optax

    def loss_fn(p):
        err = _segment_residuals(structure, p * scale, inputs, outputs, init, radius)
        return jnp.mean(err**2)

    opt = optax.lbfgs()
    value_and_grad = optax.value_and_grad_from_state(loss_fn)

    def body(carry, _):
        p, state, best_p, best = carry
        value, grad = value_and_grad(p, state=state)
        # Track the best iterate seen: L-BFGS's line search may pass through worse
        # (or unstable) points.
        better = value < best
        best_p = jnp.where(better, p, best_p)
        best = jnp.where(better, value, best)
        updates, state = opt.update(
            grad, state, p, value=value, grad=grad, value_fn=loss_fn
        )
        p = optax.apply_updates(p, updates)
        return (p, state, best_p, best), value

    carry = (p0, opt.init(p0), p0, jnp.asarray(jnp.inf, p0.dtype))
    (p, _, best_p, best), _ = lax.scan(body, carry, None, length=max_steps)
    final = loss_fn(p)
    p = jnp.where(final < best, p, best_p)
    return p, jnp.minimum(final, best), jnp.asarray(max_steps)


def refine_free_run(
    model: NARXModel,
    data: IODataset,
    *,
    init: int | None = None,
    optimizer: str = "levenberg_marquardt",
    segments: int | None = None,
    windows=None,
    max_steps=30,
    rtol: float = 1e-8,
    atol: float = 1e-12,
    validation: IODataset | None = None,
    escape_factor: float = 10.0,
) -> RefineResult:
    """Refine a NARX model by minimising its free-run (simulation) output error, by
    gradients through the `lax.scan` of `NARXModel.simulate`.

    **Arguments:**

    - `model`: the start, usually `fit_narx`'s or `frols`'s least-squares model.
    - `data`: the training record; the free run starts from its first `init`
      measured outputs (default `max_lag`, at least 1).
    - `optimizer`: `"levenberg_marquardt"` (optimistix, on the residual vector) or
      `"lbfgs"` (optax, on the mean square error).
    - `segments`: if given, a first stage on the record cut into consecutive
      segments of this many samples, each a free run started from the `init`
      measured outputs before it (multiple shooting with the segments' initial
      states taken from the measurements, so no continuity constraint is needed;
      all segments run at once, by `vmap`). Short free runs cannot drift far, so
      this stage is robust from a poor start, and it is much faster than a free run
      over a long record (a short `lax.scan`, batched).
    - `windows`: then growing windows: an increasing tuple of record lengths, each
      one free run from the start of the record, fitted in turn from the previous
      stage's result; a long record's free run is met gradually instead of all at
      once. Default: the whole record, once.
    - `max_steps`: optimizer steps per stage, an int or one per stage.
    - `rtol`, `atol`: Levenberg-Marquardt's tolerances (optimistix), finite and
      ``>= 0``.
    - `validation`: optional; the record by which candidates are judged (else the
      training record, one free run over its full length).
    - `escape_factor`: a free run whose output exceeds `escape_factor` times the
      largest measured output has diverged (`ESCAPED`).

    The parameters are the coefficients scaled by their regressor columns' RMS (and
    the output's), so that the optimizer sees a well-conditioned problem.

    **Unstable iterates.** During a stage a diverging free run is held at its last
    good value, so the loss stays finite and large and the optimizer backs off; after
    every stage the candidate is judged by a full free run, and one that escapes or
    is not finite is rejected (the next stage starts from the last stable one): the
    result is the best *stable* candidate, the start included (`RefineResult.best`,
    `.statuses`).

    **Returns:** a `RefineResult`.

    **Raises:** `ValueError` for a bad `optimizer`, `segments`, `windows`, `init`,
    `max_steps`, `rtol` or `atol` (negative, NaN or infinite), or a
    Levenberg-Marquardt Jacobian beyond memory.
    """
    if not isinstance(model, NARXModel):
        raise ValueError(
            f"refine_free_run: model must be a NARXModel, got {type(model).__name__}"
        )
    structure = model.structure
    _check_io(data, structure, "refine_free_run")
    if optimizer not in _OPTIMIZERS:
        raise ValueError(
            f"refine_free_run: optimizer must be one of {_OPTIMIZERS}, got "
            f"{optimizer!r}"
        )
    rtol = nonnegative_finite(rtol, "refine_free_run: rtol")
    atol = nonnegative_finite(atol, "refine_free_run: atol")
    n = data.n_samples
    init = (
        max(structure.max_lag, 1)
        if init is None
        else _integer(init, "refine_free_run: init")
    )
    if not max(structure.max_lag, 1) <= init < n:
        raise ValueError(
            f"refine_free_run: init must be in [{max(structure.max_lag, 1)}, {n}), "
            f"got {init}"
        )
    windows = (
        (n,)
        if windows is None
        else tuple(_integer(w, "refine_free_run: windows") for w in windows)
    )
    if any(not init < w <= n for w in windows) or list(windows) != sorted(set(windows)):
        raise ValueError(
            f"refine_free_run: windows must be increasing lengths in ({init}, {n}], "
            f"got {windows}"
        )
    stages = [(None, w) for w in windows]
    if segments is not None:
        segments = _integer(segments, "refine_free_run: segments")
        if not 1 <= segments <= n - init:
            raise ValueError(
                f"refine_free_run: segments must be a length in [1, {n - init}], "
                f"got {segments}"
            )
        stages.insert(0, (int(segments), n))
    if not stages:
        raise ValueError("refine_free_run: no stage (windows is empty)")
    steps_per = [
        _integer(k, "refine_free_run: max_steps")
        for k in ([max_steps] * len(stages) if np.ndim(max_steps) == 0 else max_steps)
    ]
    if len(steps_per) != len(stages) or min(steps_per) < 1:
        raise ValueError(
            f"refine_free_run: max_steps must be >= 1, an int or one per stage "
            f"({len(stages)}), got {max_steps}"
        )
    if not (
        np.ndim(escape_factor) == 0 and float(escape_factor) > 0
    ) or not np.isfinite(float(escape_factor)):
        raise ValueError(
            f"refine_free_run: escape_factor must be positive and finite, got "
            f"{escape_factor!r}"
        )
    judge_data = data if validation is None else validation
    if validation is not None:
        _check_io(validation, structure, "refine_free_run (validation)")
        if validation.n_samples <= init:
            raise ValueError(
                f"refine_free_run: validation must be longer than init = {init} "
                f"samples, got {validation.n_samples}"
            )
    dtype = model.theta.dtype
    # Work in float64 when it is on (a float32 model comes back float32): the
    # optimizers' internal scalars are float64 then, and mixing fails in optimistix.
    work = jnp.result_type(float)
    if optimizer == "levenberg_marquardt":
        # Its linear solve holds the Jacobian, residuals x coefficients, per stage.
        ny = structure.n_outputs
        for length, w in stages:
            runs, steps = (1, w - init) if length is None else ((w - init) // length,
                                                                 length)  # fmt: skip
            check_fits(
                f"refine_free_run: the Jacobian of {runs * steps * ny:,} residuals x "
                f"{structure.n_terms * ny:,} coefficients",
                (runs * steps * ny, structure.n_terms * ny),
                work,
            )

    def cast(d):
        if d.outputs.dtype == work and d.inputs.dtype == work:
            return d
        return IODataset(d.outputs.astype(work), d.inputs.astype(work), d.dt)

    model = NARXModel(structure, model.theta.astype(work))
    data, judge_data = cast(data), cast(judge_data)
    phi, y = structure.regressors(data)
    col = jnp.sqrt(jnp.mean(phi**2, axis=0))
    col = jnp.where(col > 0, col, 1.0)
    y_rms = jnp.sqrt(jnp.mean(y**2, axis=0))
    y_rms = jnp.where(y_rms > 0, y_rms, 1.0)
    scale = (y_rms[None, :] / col[:, None]).astype(work)
    # Arrays, not Python floats: one compiled program whatever the data's scale.
    radius = escape_factor * jnp.max(jnp.abs(data.outputs)) + 1e-12
    judge_radius = escape_factor * jnp.max(jnp.abs(judge_data.outputs)) + 1e-12

    p = model.theta / scale
    candidates = [model]
    rmse0, code0 = _judge(model, judge_data, init, judge_radius)
    rmses, codes, losses, steps = [rmse0], [code0], [], []
    for (length, w), k_max in zip(stages, steps_per):
        inputs, outputs = _segments(data[:w], length, init)
        if optimizer == "levenberg_marquardt":
            p_new, loss, k = _stage_lm(
                structure, p, scale, inputs, outputs, init, radius, k_max, (rtol, atol)
            )
        else:
            p_new, loss, k = _stage_lbfgs(
                structure, p, scale, inputs, outputs, init, radius, k_max
            )
        cand = NARXModel(structure, p_new * scale)
        rmse, code = _judge(cand, judge_data, init, judge_radius)
        stable = int(code) == st.SUCCESS and bool(jnp.isfinite(rmse))
        candidates.append(cand)
        rmses.append(rmse)
        codes.append(code)
        losses.append(loss)
        steps.append(k)
        if stable:
            p = p_new  # the next stage starts from a stable iterate only
    rmse = np.array([float(r) for r in rmses])
    codes = np.array([int(c) for c in codes], np.int32)
    rmse = np.where(codes == st.SUCCESS, rmse, np.inf)
    if np.isfinite(rmse).any():
        best = int(np.argmin(rmse))
        status = st.SUCCESS
    else:
        best, status = 0, int(codes[0])
    chosen = candidates[best]
    if chosen.theta.dtype != dtype:
        chosen = NARXModel(structure, chosen.theta.astype(dtype))
    return RefineResult(
        model=chosen,
        rmse=jnp.asarray(rmse),
        statuses=jnp.asarray(codes),
        losses=jnp.asarray(np.array([float(v) for v in losses])),
        steps=jnp.asarray(np.array([int(v) for v in steps])),
        stages=tuple(
            f"window {w}" if length is None else f"segments of {length}"
            for length, w in stages
        ),
        best=best,
        status=status,
    )
