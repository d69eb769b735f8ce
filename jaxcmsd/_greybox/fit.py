"""`fit_parameters` and `parameter_identifiability`: the options checked once,
then one compiled fit (`_fit`) made of the stages in `stages`."""

import warnings
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Real

from .._custom_types import nonnegative_finite
from .._data import Dataset, IODataset
from .._simulate import Integrator, direct_step
from .._system import AbstractSystem, as_parameters
from .optimisers import _optimiser
from .parametrisation import _free_entries, _Transform
from .problem import _Problem, _problem
from .results import Identifiability, ParameterFit
from .shooting import MultipleShooting, SingleShooting
from .stages import _Fitter, _polish_stage, _result, _shooting_stage, _single_stage


def fit_parameters(
    system: AbstractSystem,
    data: Dataset | IODataset | None = None,
    *,
    free: Sequence[str],
    ts: Real[ArrayLike, " T"] | None = None,
    states: Real[ArrayLike, "T n"] | None = None,
    outputs: Real[ArrayLike, "T ny"] | Real[ArrayLike, " T"] | None = None,
    u_fn: Callable[[Any], Real[ArrayLike, " m"]] | None = None,
    x0: Real[ArrayLike, " n"] | None = None,
    fit_x0: bool = False,
    positive: Sequence[str] = (),
    bounds: Mapping[str, tuple[float, float]] | None = None,
    weights: Real[ArrayLike, " ny"] | None = None,
    measure: Sequence[int] | Callable[[AbstractSystem, Any], Any] | None = None,
    shooting: SingleShooting | MultipleShooting | int | None = None,
    continuity: float | None = None,
    polish: bool | None = None,
    optimizer: Any = None,
    max_steps: int = 100,
    rtol: float | None = None,
    atol: float | None = None,
    integrator: Integrator | None = None,
) -> ParameterFit:
    """Fit the parameters `free` of `system` to measured trajectories by
    simulation error: Levenberg-Marquardt (optimistix; the Jacobian by forward-mode
    differentiation through the integrator) or an optax optimizer, with the
    covariance of the estimate from the Gauss-Newton approximation at the solution
    and the identifiability of the parameters. How to set up a fit, multiple
    shooting and what the statuses mean: [gray-box fitting](../guides/greybox.md).

    The optimizer works on a vector ``z`` of order one, zero at the initial guess
    ``p0``: by default ``p = p0 + |p0| z`` (``p0 + z`` for ``p0 = 0``); with
    `positive`, ``p = p0 exp(z)`` (``p0 > 0``; ``p`` stays positive); with `bounds`
    ``(lo, hi)``, ``p = lo + (hi - lo) sigmoid(z + logit((p0 - lo) / (hi - lo)))``
    (``lo < p0 < hi``; ``p`` stays inside). The covariance is mapped back by the
    transform's derivative.

    ```python
    import jax
    import jax.numpy as jnp
    import jaxcmsd as jc
    from jaxcmsd.systems import CMSDParams

    truth = CMSDParams()
    u = jc.multisine(jax.random.key(0), 300, 0.01, n_channels=2)
    data = jc.run_experiment(truth, jnp.zeros(4), u, 0.01)
    guess = jc.replace_params(truth, {"k1": 1.3 * truth.k1, "k2": 0.7 * truth.k2})
    fit = jc.fit_parameters(guess, data, free=("k1", "k2"), positive=("k1", "k2"))
    print(fit.names, fit.values, fit.stderr)  # the estimates, their standard errors
    ```

    **Arguments:**

    - `system`: any [`jaxcmsd.AbstractSystem`][], holding the initial guess; the
      parameters not in `free` stay fixed.
    - `data`: a [`jaxcmsd.Dataset`][] (measured states ``(N+1, n)``, inputs
      ``(N, m)`` held by zero-order hold over `dt`) or a [`jaxcmsd.IODataset`][]
      (outputs ``(N, ny)`` at ``k dt``, inputs held likewise; needs `measure`).
      Or `None` with the continuous form: `ts` `(T,)`, `states` `(T, n)` (or
      `outputs` `(T, ny)` with `measure`) and `u_fn(t) -> (m,)`.
    - `free`: parameter names as for `jaxcmsd.get_param` (``"k1"``,
      ``"params.k"``); floating scalars or arrays.
    - `x0`: the initial state (default: the first measured state; required when
      the data do not measure every state). `fit_x0=True` fits it too.
    - `positive`: names of parameters kept positive; `bounds`: name -> ``(lo,
      hi)`` (the transforms above).
    - `weights`: `(ny,)` non-negative weights of the outputs (e.g. ``1 / noise
      std``); default ones. The covariance assumes the weighted errors share one
      variance, which `noise_std` estimates.
    - `measure`: `None` (every state measured), state indices (only those
      measured), or ``h(system, x) -> (ny,)`` (outputs; the map may use the
      system's fields, e.g. an output offset).
    - `shooting`: how the record is simulated: [`jaxcmsd.SingleShooting`][]
      (`None`, the default: the whole record from `x0`) or
      [`jaxcmsd.MultipleShooting`][] ``(segment_length, continuity=100.0,
      polish=True)`` (segments from fitted states, joined by a penalty, then
      refined by single shooting). Deprecated, for one release: an int
      `shooting` with `continuity=` and `polish=` beside it (a
      `DeprecationWarning`; the same fit as ``MultipleShooting(shooting,
      continuity, polish)``).
    - `optimizer`: `None` (the default: optimistix's Levenberg-Marquardt with a
      bolder trust region, tolerances `rtol`, `atol`), any optimistix solver of
      the Gauss-Newton family (`optimistix.LevenbergMarquardt(rtol, atol)`,
      `optimistix.GaussNewton`, `optimistix.Dogleg`, ...; its own tolerances),
      or an optax `GradientTransformation` (run for `max_steps`, the best
      iterate kept). Deprecated: the string ``"levenberg_marquardt"`` (same as
      `None`, with a `DeprecationWarning`).
    - `max_steps`: optimizer iterations (per stage; 0 evaluates the covariance
      and identifiability at the initial guess); `rtol`, `atol`: the
      default Levenberg-Marquardt's tolerances, finite and ``>= 0`` (default
      ``1e-10, 1e-12`` in float64, ``1e-5, 1e-7`` in float32).
    - `integrator`: a [`jaxcmsd.Integrator`][] (default `Integrator()`); with a
      Gauss-Newton optimiser its adjoint becomes `diffrax.ForwardMode()` (the
      Jacobian is taken forwards, also for the covariance).

    **Returns:** a [`jaxcmsd.ParameterFit`][] (`.system`, `.stderr`, `.status`,
    ...), in the data's dtype. `vmap` it over datasets for a batch of fits; inside
    your own `jax.jit`, pass the system and the data as arguments rather than
    closing over them (closed-over arrays become constants that XLA folds through
    the simulation, which makes the compile much slower).

    **Raises:** `ValueError` at trace time for an unknown or non-floating
    parameter, shapes that do not fit, a missing `x0`, a transform on a
    parameter not in `free` or an initial value outside its transform's range,
    or bad options (among them an `rtol` or `atol` that is negative, NaN or
    infinite, or given beside an optimistix solver, and `continuity` or `polish`
    given beside a shooting object); `eqx.error_if` for non-finite data or bad
    weights.
    """
    if not isinstance(system, AbstractSystem):
        raise ValueError(
            f"system must be a jaxcmsd.AbstractSystem, got {type(system).__name__}"
        )
    if isinstance(max_steps, bool) or not isinstance(max_steps, int | np.integer):
        raise ValueError(f"max_steps must be an int, got {max_steps!r}")
    if max_steps < 0:
        raise ValueError(f"max_steps must be >= 0, got {max_steps}")
    shooting = _shooting(shooting, continuity, polish)
    rtol = None if rtol is None else nonnegative_finite(rtol, "rtol")
    atol = None if atol is None else nonnegative_finite(atol, "atol")
    free, shapes, names, p0, kinds, los, his = _free_entries(
        system, free, positive, bounds
    )
    problem = _problem(system, data, ts, states, outputs, u_fn, measure, weights)
    dtype = problem.y.dtype
    optimiser = _optimiser(optimizer, rtol, atol, dtype, int(max_steps))
    # Work in float64 when it is on (float32 data get a float32 fit back): the
    # optimizers' internal scalars are float64 then, and optimistix cannot mix.
    work = jnp.result_type(float)
    problem = _cast(problem, work)
    x0 = _initial_state(x0, problem, system.n_states, work)
    integrator = Integrator() if integrator is None else integrator
    if not isinstance(integrator, Integrator):
        raise ValueError(
            f"integrator must be a jaxcmsd.Integrator, got {type(integrator).__name__}"
        )
    forward = _forward_mode(integrator)
    if optimiser.forward:
        integrator = forward
    if isinstance(shooting, MultipleShooting):  # a traced weight: one compile
        continuity = jnp.asarray(shooting.continuity, work)
        shooting = eqx.tree_at(lambda s: s.continuity, shooting, continuity)
    transform = _Transform(
        p0.astype(work), kinds, jnp.asarray(los, work), jnp.asarray(his, work)
    )
    fit = _fit(
        as_parameters(system), problem, free, shapes, names, transform, x0,
        bool(fit_x0), shooting, optimiser, integrator, forward,
    )  # fmt: skip
    return _cast(fit, dtype)


def _shooting(shooting, continuity, polish) -> SingleShooting | MultipleShooting:
    """The shooting strategy of `fit_parameters(shooting=, continuity=, polish=)`;
    the int form (and `continuity=`, `polish=`) deprecated for one release."""
    given = [
        n for n, v in (("continuity", continuity), ("polish", polish)) if v is not None
    ]
    if isinstance(shooting, SingleShooting | MultipleShooting):
        if given:
            raise ValueError(
                f"{' and '.join(given)} belong to MultipleShooting(segment_length, "
                f"continuity=, polish=), not beside shooting={shooting!r}"
            )
        return shooting
    if shooting is not None and (
        isinstance(shooting, bool) or not isinstance(shooting, int | np.integer)
    ):
        raise ValueError(
            "shooting must be None, jaxcmsd.SingleShooting() or "
            f"jaxcmsd.MultipleShooting(segment_length, ...), got {shooting!r}"
        )
    if shooting is not None and shooting < 1:
        raise ValueError(f"shooting must be >= 1, got {shooting}")
    continuity = 100.0 if continuity is None else continuity
    if not (np.isfinite(continuity) and continuity > 0):
        raise ValueError(f"continuity must be positive and finite, got {continuity}")
    if shooting is None and not given:
        return SingleShooting()
    warnings.warn(
        "fit_parameters(shooting=<int>, continuity=, polish=) is deprecated and will "
        "be removed in the next release: pass shooting=jaxcmsd.MultipleShooting("
        "segment_length, continuity=..., polish=...) (or leave shooting out for "
        "single shooting)",
        DeprecationWarning,
        stacklevel=3,
    )
    if shooting is None:
        return SingleShooting()
    # As the old form read them: any integer length, any truthy `polish`.
    return MultipleShooting(
        int(shooting), continuity, True if polish is None else bool(polish)
    )


def _initial_state(x0, problem: _Problem, n: int, dtype):
    """`x0` `(n,)` in `dtype`, by default the first measured state."""
    if x0 is None:
        if problem.x_data is None:
            raise ValueError(
                "x0 is required when the data do not measure every state (give the "
                "initial state, or a guess of it with fit_x0=True)"
            )
        x0 = problem.x_data[0]
    x0 = jnp.asarray(x0, dtype)
    if x0.shape != (n,):
        raise ValueError(f"x0 must have shape ({n},), got {x0.shape}")
    return x0


def _cast(tree, dtype):
    """`tree` with its floating arrays in `dtype`."""
    return jax.tree.map(
        lambda a: a.astype(dtype) if eqx.is_inexact_array(a) else a, tree
    )


def _forward_mode(integrator: Integrator) -> Integrator:
    """`integrator` made forward-mode differentiable: Jacobians are taken forwards
    (Levenberg-Marquardt, the covariance), and diffrax's default adjoint is
    reverse-mode only. A direct fixed step (`Integrator.fixed_step()`) keeps its
    direct path: an explicit Runge-Kutta step with unrolled stages (the default)
    differentiates forwards as it is, and diffrax's step gets its stage loop as a
    plain loop (what `ForwardMode` would choose, without `diffeqsolve`'s overhead
    per interval); anything else gets `diffrax.ForwardMode()`."""
    solver = integrator.solver
    if direct_step(integrator) and isinstance(solver, diffrax.AbstractRungeKutta):
        if solver.scan_kind is None:
            solver = eqx.tree_at(
                lambda s: s.scan_kind, solver, "lax", is_leaf=lambda x: x is None
            )
        return integrator.replace(solver=solver)
    return integrator.replace(adjoint=diffrax.ForwardMode())


@eqx.filter_jit
def _fit(
    system, problem, free, shapes, names, transform, x0, fit_x0, shooting,
    optimiser, integrator, forward,
):  # fmt: skip
    """One fit, compiled: single shooting, or multiple shooting and (with
    `polish`) its refinement by single shooting; then the result."""
    f = _Fitter(
        system, problem, free, shapes, names, transform, x0, fit_x0, optimiser,
        integrator, forward,
    )  # fmt: skip
    if isinstance(shooting, SingleShooting) or shooting.segment_length >= f.T - 1:
        return _result(f, _single_stage(f), "single shooting")
    stage = _shooting_stage(f, shooting)
    if not shooting.polish:
        return _result(f, stage, "multiple shooting")
    stage = _polish_stage(f, stage)
    return _result(f, stage, "multiple shooting, then single shooting")


def parameter_identifiability(
    system: AbstractSystem,
    data: Dataset | IODataset | None = None,
    *,
    free: Sequence[str],
    ts: Real[ArrayLike, " T"] | None = None,
    states: Real[ArrayLike, "T n"] | None = None,
    outputs: Real[ArrayLike, "T ny"] | Real[ArrayLike, " T"] | None = None,
    u_fn: Callable[[Any], Real[ArrayLike, " m"]] | None = None,
    x0: Real[ArrayLike, " n"] | None = None,
    weights: Real[ArrayLike, " ny"] | None = None,
    measure: Sequence[int] | Callable[[AbstractSystem, Any], Any] | None = None,
    integrator: Integrator | None = None,
) -> Identifiability:
    """The [`jaxcmsd.Identifiability`][] of `free` at the parameters of `system`,
    without fitting: which combinations an experiment like `data` can determine
    (experiment design). Arguments as for `fit_parameters`; only the inputs,
    times and the shape of the data matter, not their values.

    It is [`jaxcmsd.fit_parameters`][] with ``max_steps=0``: one simulation and its
    Jacobian at the parameters of `system` (where `x0` is not given, it is the
    first measured state, so that value of the data is used). How to read the
    result: [gray-box fitting](../guides/greybox.md#identifiability).

    **Arguments** (as for [`jaxcmsd.fit_parameters`][]):

    - `system`: any [`jaxcmsd.AbstractSystem`][], at the parameters to assess.
    - `data`: a [`jaxcmsd.Dataset`][] or [`jaxcmsd.IODataset`][] (with
      `measure`), or `None` with `ts` `(T,)`, `states` `(T, n)` (or `outputs`
      `(T, ny)` with `measure`) and `u_fn(t) -> (m,)`.
    - `free`: the parameter names (as for [`jaxcmsd.get_param`][]); floating
      scalars or arrays, an array contributing one entry per element.
    - `x0`: the initial state `(n,)` (default: the first measured state; required
      when the data do not measure every state).
    - `weights`: `(ny,)` non-negative output weights (default ones).
    - `measure`: `None`, state indices, or ``h(system, x) -> (ny,)``.
    - `integrator`: a [`jaxcmsd.Integrator`][] (its adjoint becomes forward mode).

    **Returns:** a [`jaxcmsd.Identifiability`][] over the ``q`` entries of `free`:
    `names` (``"k1"``, or ``"name[i]"`` for the elements of an array parameter),
    `singular_values` `(q,)` (descending) and `directions` `(q, q)` of the
    relative Jacobian, in the data's dtype.

    **Raises:** as [`jaxcmsd.fit_parameters`][]: `ValueError` at trace time for an
    unknown or non-floating parameter, shapes that do not fit or a missing `x0`;
    `eqx.error_if` for non-finite data or bad weights.
    """
    fit = fit_parameters(
        system, data, free=free, ts=ts, states=states, outputs=outputs, u_fn=u_fn,
        x0=x0, weights=weights, measure=measure, max_steps=0, integrator=integrator,
    )  # fmt: skip
    return fit.identifiability
