"""Refinement of a NARX model's free-run (simulation) error by gradients through
`lax.scan`: multiple-shooting segments, growing windows, Levenberg-Marquardt or
L-BFGS, unstable iterates rejected.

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

import functools
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, Float, Int

from .. import _status as st
from .._custom_types import check_fits, nonnegative_finite
from .._data import IODataset
from .model import NARXModel, _simulate as _narx_simulate
from .structure import _check_io, _integer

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
    rmse: Float[Array, " k"]
    statuses: Int[Array, " k"]
    losses: Float[Array, " stages"]
    steps: Int[Array, " stages"]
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


def _refine_plan(
    model,
    data,
    init,
    optimizer,
    segments,
    windows,
    max_steps,
    rtol,
    atol,
    validation,
    escape_factor,
):
    """`refine_free_run`'s checks of its arguments, and its plan from them: the
    structure, `init`, the stages `(segment length or None, window)` with their
    step counts, the tolerances, the judging record and the working dtype (float64
    when it is on); the memory of Levenberg-Marquardt's Jacobians is checked here."""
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
    return structure, init, stages, steps_per, rtol, atol, judge_data, work


def refine_free_run(
    model: NARXModel,
    data: IODataset,
    *,
    init: int | None = None,
    optimizer: str = "levenberg_marquardt",
    segments: int | None = None,
    windows: Sequence[int] | None = None,
    max_steps: int | Sequence[int] = 30,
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
    structure, init, stages, steps_per, rtol, atol, judge_data, work = _refine_plan(
        model,
        data,
        init,
        optimizer,
        segments,
        windows,
        max_steps,
        rtol,
        atol,
        validation,
        escape_factor,
    )
    dtype = model.theta.dtype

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
