"""Gradient-based tuning of the LQR weights ``Q``, ``R`` (eq. (17)) against a
closed-loop objective on the true plant.

The paper chooses ``Q = I4``, ``R = 0.01 I2`` by hand (docs/ERRATA.md, note 5).
`tune_qr` instead minimises what the user asks of the closed loop: the objective of the
closed loop designed from ``(Q, R)`` by `jaxcmsd.LQRDesign` (DLQR ``K_1``, eq.
(18)-(19), and the Kronecker gains of eq. (20)), averaged over a training set of
scenarios, by any optax optimizer. The gradient is exact: through the sampled-data
rollout (diffrax, reverse mode), eq. (20), eq. (18) and the implicit gradient of the
DARE.
"""

import dataclasses
import os
import warnings
from collections.abc import Callable
from typing import Any, Literal, NamedTuple

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
from jaxtyping import Array, Bool, Float, Int, Real

from . import _status as st
from ._checkpoint import Checkpoint, fingerprint
from ._custom_types import ScalarLike
from ._design import LQRDesign
from ._integrator import Integrator, resolve_integrator
from ._progress import ProgressBar
from ._rollout import Controller, Rollout, check_steps
from ._scenarios import Scenarios, unchecked_scenarios
from ._sweep import (
    Devices,
    _pad,
    check_scenarios,
    devices_list,
    require_single_process,
    vmapped_runs,
)
from ._tuning_records import LoopState, TuningRun, restore_state, save_state
from ._weights import CholeskyWeights, DiagonalWeights, check_weight

#: A closed-loop objective: a batched `Rollout` -> a scalar (e.g. a
#: `ClosedLoopObjective`).
Objective = Callable[[Rollout], Any]


@dataclasses.dataclass(frozen=True)
class TuningHistory:
    """One row per visited iterate ``i = 0 .. I`` (NumPy arrays).

    **Fields:** `loss` `(I+1,)` training objective; `test_loss` `(I+1,)` held-out
    objective (NaN without a held-out set); `n_failed` and `test_n_failed` `(I+1,)`
    failed runs; `Q` `(I+1, n, n)`, `R` `(I+1, m, m)`, `K` `(I+1, m, n)` (``K_1``);
    `accepted` `(I+1,)`: whether the design was solvable and the objective and its
    gradient finite. Only the last row can be `False`: the run stops there (its
    `loss` is then that of the zero gains a failed design has, not meaningful).
    """

    # (I rows: the iterates 0 .. I.)
    loss: Float[np.ndarray, " I"]
    test_loss: Float[np.ndarray, " I"]
    n_failed: Int[np.ndarray, " I"]
    test_n_failed: Int[np.ndarray, " I"]
    Q: Float[np.ndarray, "I n n"]
    R: Float[np.ndarray, "I m m"]
    K: Float[np.ndarray, "I m n"]
    accepted: Bool[np.ndarray, " I"]


@dataclasses.dataclass(frozen=True)
class TuningResult:
    """What `tune_qr` found.

    **Fields:** `weights` the best iterate (lowest held-out objective, or training
    objective without a held-out set); `Q`, `R`, `gains` (``K_1 .. K_r``) and
    `controller` of that iterate; `best_iteration`; `best_loss` its monitored
    objective; `final_weights` the last iterate; `history` a `TuningHistory`;
    `stop_reason`: `"iterations"` (all done), `"patience"` (early stopping) or
    `"rejected"` (an iterate where the DARE had no solution or the objective or its
    gradient was not finite; a warning says so); `stopped_early` is
    ``stop_reason != "iterations"``.
    """

    weights: DiagonalWeights | CholeskyWeights
    Q: Float[np.ndarray, "n n"]
    R: Float[np.ndarray, "m m"]
    gains: tuple[Float[np.ndarray, "m _"], ...]
    controller: Controller
    best_iteration: int
    best_loss: float
    final_weights: DiagonalWeights | CholeskyWeights
    history: TuningHistory
    stop_reason: Literal["iterations", "patience", "rejected"]

    @property
    def stopped_early(self) -> bool:
        return self.stop_reason != "iterations"


def _real_runs(runs, size):
    """The first `size` runs: the scenarios padded to a multiple of the device count
    are cut off before the objective sees them, so they count in no mean and get a
    zero gradient (whatever the objective)."""
    if size is None or size == runs.status.shape[0]:
        return runs
    return jax.tree.map(lambda a: a[:size], runs)


def _evaluate(weights, design, objective, scenarios, n_steps, dt, tol, options,
              size=None):  # fmt: skip
    controller, ok = design.from_weights(weights)
    runs = vmapped_runs(controller, scenarios, n_steps, dt, None, None, tol, options)
    runs = _real_runs(runs, size)
    loss = objective(runs)
    if jnp.shape(loss) != ():
        raise ValueError(
            f"the objective must return a scalar, got shape {jnp.shape(loss)}"
        )
    q, r = weights.matrices()
    aux = dict(
        ok=ok,
        n_failed=jnp.sum(st.run_failed(runs.status)),
        Q=q,
        R=r,
        K=controller.gains[0],
    )
    return loss, aux


def _train_value(design, objective, scenarios, n_steps, dt, tol, options, size,
                 weights):  # fmt: skip
    return _evaluate(
        weights, design, objective, scenarios, n_steps, dt, tol, options, size
    )[0]


@eqx.filter_jit
def _value_and_grad(weights, design, objective, scenarios, n_steps, dt, tol, options,
                    size=None):  # fmt: skip
    (loss, aux), grads = eqx.filter_value_and_grad(_evaluate, has_aux=True)(
        weights, design, objective, scenarios, n_steps, dt, tol, options, size
    )
    finite = jnp.isfinite(loss) & jnp.all(
        jnp.stack([jnp.all(jnp.isfinite(g)) for g in jax.tree.leaves(grads)])
    )
    aux["accepted"] = aux["ok"] & finite
    return loss, aux, grads


def _run_statics(n_steps, dt, tol, integrator) -> tuple:
    """The trailing arguments `(n_steps, dt, tol, integrator)` of `_value_and_grad`
    and `_held_out`, built one way so that calls with the same settings share their
    compiled programs (`evaluate_controller` and `tune_qr`'s held-out evaluation)."""
    return n_steps, None if dt is None else jnp.asarray(dt), tol, integrator


@eqx.filter_jit
def _held_out(controller, objective, scenarios, n_steps, dt, tol, options, size=None):
    """The held-out evaluation: `(value, status, first)`, the objective of
    `controller`'s closed loops, every run's status `(B,)` and the first run (a
    `Rollout` with a leading axis of 1, for plots; the others' trajectories stay
    inside the program). It takes a controller, not weights, so that one compiled
    program serves every design with gains of the same shapes (the main job
    evaluates K1 alone as ``(K1, 0)`` with it too)."""
    runs = vmapped_runs(controller, scenarios, n_steps, dt, None, None, tol, options)
    runs = _real_runs(runs, size)
    return objective(runs), runs.status, jax.tree.map(lambda a: a[:1], runs)


def evaluate_controller(
    controller: Controller,
    objective: Objective,
    scenarios: Scenarios,
    *,
    n_steps: int,
    dt: ScalarLike | None = None,
    tol: float = 1e-3,
    integrator: Integrator | None = None,
) -> tuple[Real[Array, ""], Int[Array, " B"], Rollout]:
    """A controller's objective over a set of scenarios, as `tune_qr` judges its
    held-out set (the same compiled program, for the same settings).

    **Arguments:** `controller` ``X -> U``; `objective` ``runs -> scalar``;
    `scenarios`; `n_steps`, `dt`, `tol`, `integrator` as [`jaxcmsd.sweep`][].

    **Returns:** `(value, status, first)`: the objective, every run's status `(B,)`
    and the first run (a `Rollout` with a leading axis of 1, e.g. for a plot).
    """
    check_steps(n_steps)
    dt = check_scenarios(scenarios, dt)
    statics = _run_statics(n_steps, dt, tol, resolve_integrator(integrator))
    # `size` passed as `tune_qr` passes it (None: every run is real): an omitted
    # default would be another static signature, hence another compile.
    return _held_out(controller, objective, scenarios, *statics, None)


@eqx.filter_jit
def _update(optimizer, grads, opt_state, weights, value, value_fn):
    # Extra arguments for the optimizers that use them (e.g. optax.lbfgs,
    # reduce_on_plateau); plain transformations ignore them.
    opt = optax.with_extra_args_support(optimizer)
    updates, opt_state = opt.update(
        grads, opt_state, weights, value=value, grad=grads, value_fn=value_fn
    )
    return optax.apply_updates(weights, updates), opt_state


def _shard(scenarios: Scenarios, devices) -> tuple[Scenarios, int | None]:
    """`scenarios` split over `devices` along the batch axis (GSPMD then partitions
    the vmapped runs; the objective's mean is an all-reduce), and their number if
    they were padded (else `None`, so that unpadded calls share one compiled program
    with `evaluate_controller`). A size that the device count does not divide is
    padded by repeating the last scenario; `_real_runs` cuts the padding off before
    the objective."""
    devices = devices_list(devices)
    size = scenarios.size
    if len(devices) == 1:
        return scenarios, None
    pad = (-size) % len(devices)
    batched = scenarios.per_scenario_plant
    arrays, static = eqx.partition(scenarios.plant, eqx.is_inexact_array)
    x0s, arrays = _pad(scenarios.x0s, arrays, batched, pad)
    mesh = Mesh(np.asarray(devices), ("scenarios",))
    batch = NamedSharding(mesh, P("scenarios"))
    x0s = jax.device_put(x0s, batch)
    if batched:
        arrays = jax.device_put(arrays, batch)
    plant = eqx.combine(arrays, static)
    # A padded, sharded copy of the checked scenarios: not checked again.
    sharded = unchecked_scenarios(x0s, plant, scenarios.per_scenario_plant)
    return sharded, size if pad else None


def tune_qr(
    design: LQRDesign,
    objective: Objective,
    weights: DiagonalWeights | CholeskyWeights,
    optimizer: optax.GradientTransformation,
    train: Scenarios,
    test: Scenarios | None = None,
    *,
    n_steps: int,
    dt: ScalarLike | None = None,
    iterations: int = 60,
    patience: int | None = None,
    min_delta: float = 0.0,
    progress: bool = True,
    devices: Devices = None,
    tol: float = 1e-3,
    integrator: Integrator | None = None,
    solver: diffrax.AbstractSolver | None = None,
    stepsize_controller: diffrax.AbstractStepSizeController | None = None,
    max_steps: int | None = None,
    checkpoint_dir: str | os.PathLike | None = None,
) -> TuningResult:
    """Tune ``Q``, ``R`` by gradient descent on a closed-loop objective.

    **Arguments:**

    - `design`: a [`jaxcmsd.LQRDesign`][] (model, degree of the feedback, `u_max`):
      how ``(Q, R)`` becomes a controller.
    - `objective`: ``runs -> scalar`` for a batched [`jaxcmsd.Rollout`][], e.g.
      [`jaxcmsd.settling_cost`][]; any JAX-differentiable function of the states,
      inputs and statuses (use [`jaxcmsd.mean_over_runs`][] to average safely).
    - `weights`: the starting [`jaxcmsd.DiagonalWeights`][] or
      [`jaxcmsd.CholeskyWeights`][] (e.g. `DiagonalWeights.paper()`).
    - `optimizer`: any optax `GradientTransformation`, e.g. `optax.adam(0.1)`;
      those that take extra arguments (`optax.lbfgs()`) get the training objective's
      `value`, `grad` and `value_fn`.
    - `train`, `test`: [`jaxcmsd.Scenarios`][]: initial states and plants to train
      on, and held-out ones to select the best iterate and stop early on.
    - `n_steps`, `dt`: horizon (samples) and sample time.
    - `iterations`: optimizer steps; `patience`: stop after this many iterates
      without an improvement of the monitored objective by more than `min_delta`
      (default `None`: never). The best iterate is the first that improved on all
      before it by more than `min_delta` (`0`: simply the lowest).
    - `progress`: show a progress bar (`False`: silent).
    - `devices`: shard each set of scenarios over these devices (`None`: all of
      `jax.devices()`; `1`: no sharding). Any set size works: a size the device
      count does not divide is padded by repeating the last scenario, and the
      padded runs are cut off before the objective, so they change neither its
      value nor its gradient (tested).
    - `tol`, `integrator` (and its overrides `solver`, `stepsize_controller`,
      `max_steps`): as [`jaxcmsd.closed_loop_runs`][] (for speed, pass
      `Integrator.fixed_step()` where it is accurate enough).
    - `checkpoint_dir`: optional directory; after every iteration the run's state
      (iteration, weights, optimizer state, best-so-far, history) is written there
      atomically (`tune_qr.npz`). Started again with the same arguments after an
      interruption (even SIGKILL), the run continues from the last iteration written
      and ends with the result an uninterrupted run gives, bitwise on the same
      machine (tested by killing a process). A finished run's checkpoint returns its
      result at once. A checkpoint of other arguments (a fingerprint of the design,
      objective, starting weights, optimizer, scenarios, `iterations` and the other
      settings; `progress` aside) is refused with a `ValueError`, and so is a record
      that does not fit this run (a checksum that does not fit its content, leaves
      or history of other shapes or dtypes, weights that are not finite, metadata
      that the loop could not have written), naming the file.

    **Returns:** a `TuningResult` (best iterate, history).

    **Raises:** `ValueError` for arguments of the wrong kind or shape, or starting
    `weights` whose ``Q`` is not finite, symmetric and positive semi-definite or
    whose ``R`` is not finite, symmetric and positive definite (no design exists
    there, so there would be nothing to tune from).

    **Example:**

    ```python
    import jax
    import jax.numpy as jnp
    import optax
    import jaxcmsd as jc
    from jaxcmsd.systems import Duffing

    system, dt = Duffing(), 0.05
    u = jc.multisine(jax.random.key(0), 1000, dt, n_channels=1, amplitude=2.0)
    model, _ = jc.identify(jc.run_experiment(system, jnp.zeros(2), u, dt),
                           jc.Structure.unique(2, 1, 3, 0))
    x0s = jc.sample_initial_states(jax.random.key(1), 16, 1.5, n_states=2,
                                   coords=(0, 1))
    result = jc.tune_qr(jc.LQRDesign(model, degree=3), jc.settling_cost(dt),
                        jc.DiagonalWeights.paper(2, 1), optax.adam(0.1),
                        jc.Scenarios(x0s, system), n_steps=200, dt=dt, iterations=5,
                        progress=False, integrator=jc.Integrator.fixed_step())
    print(result.history.loss[0], result.best_loss, jnp.diag(result.Q))
    ```
    """
    _check_tuning(design, objective, weights, optimizer, n_steps, iterations,
                  patience, min_delta)  # fmt: skip
    if test is not None:
        dt = check_scenarios(test, dt)
    # dt's value is checked once, for both sets.
    dt = check_scenarios(train, dt, check_value=test is None)
    sizes = (train.size, 0 if test is None else test.size)
    train, n_train = _shard(train, devices)
    test, n_test = (None, None) if test is None else _shard(test, devices)
    integrator = resolve_integrator(
        integrator,
        solver=solver,
        stepsize_controller=stepsize_controller,
        max_steps=max_steps,
    )
    job = _Job(design, objective, optimizer, train, test,
               _run_statics(n_steps, dt, tol, integrator), n_train, n_test,
               iterations, patience, min_delta)  # fmt: skip
    state, checkpoint, run = _start(job, weights, checkpoint_dir, sizes, devices)
    _iterate(job, state, checkpoint, run, progress)
    return _result(design, state)


def _check_tuning(design, objective, weights, optimizer, n_steps, iterations,
                  patience, min_delta) -> None:  # fmt: skip
    """`tune_qr`'s checks of its arguments but the scenarios and the integrator."""
    if not isinstance(design, LQRDesign):
        raise ValueError(f"design must be a jaxcmsd.LQRDesign, got {type(design)}")
    if not isinstance(weights, (DiagonalWeights, CholeskyWeights)):
        raise ValueError(
            "weights must be a DiagonalWeights or CholeskyWeights, got "
            f"{type(weights).__name__}"
        )
    n, m = design.model.n, design.model.m
    q0, r0 = weights.matrices()
    if q0.shape != (n, n) or r0.shape != (m, m):
        raise ValueError(
            f"weights give Q {q0.shape} and R {r0.shape}; the model needs ({n}, {n}) "
            f"and ({m}, {m})"
        )
    check_weight(q0, "tune_qr: the starting weights' Q")
    check_weight(r0, "tune_qr: the starting weights' R", definite=True)
    if not isinstance(optimizer, optax.GradientTransformation):
        raise ValueError("optimizer must be an optax.GradientTransformation")
    if not callable(objective):
        raise ValueError("objective must be callable: runs -> scalar")
    check_steps(n_steps)
    if not isinstance(iterations, int) or iterations < 0:
        raise ValueError(f"iterations must be an int >= 0, got {iterations!r}")
    if patience is not None and (not isinstance(patience, int) or patience < 1):
        raise ValueError(f"patience must be a positive int or None, got {patience!r}")
    if not min_delta >= 0:
        raise ValueError(f"min_delta must be >= 0, got {min_delta!r}")


class _Job(NamedTuple):
    """What a `tune_qr` call fixes: the design, objective and optimizer, the
    (sharded) scenarios and their real sizes (`None`: not padded), the arguments of
    the runs (`_run_statics`), and the loop's bounds."""

    design: LQRDesign
    objective: Objective
    optimizer: optax.GradientTransformation
    train: Scenarios
    test: Scenarios | None
    statics: tuple
    n_train: int | None
    n_test: int | None
    iterations: int
    patience: int | None
    min_delta: float


def _start(job: _Job, weights, checkpoint_dir, sizes, devices):
    """`(state, checkpoint, run)`: the loop's state before its first iteration,
    fresh or restored from this run's record in `checkpoint_dir`, the checkpoint and
    what its records are checked against (`None` and `None` without one)."""
    opt_state = optax.with_extra_args_support(job.optimizer).init(
        eqx.filter(weights, eqx.is_array)
    )
    state = LoopState(weights, opt_state, (np.inf, 0, weights), 0, "iterations", 0, [])
    if checkpoint_dir is None:
        return state, None, None
    require_single_process("tune_qr")
    checkpoint = Checkpoint(
        checkpoint_dir,
        "tune_qr",
        fingerprint(
            job.design, job.objective, weights, job.optimizer, job.train, job.test,
            job.statics, job.iterations, job.patience, float(job.min_delta),
            len(devices_list(devices)),
        ),
    )  # fmt: skip
    run = TuningRun(job.iterations, job.patience, *sizes, job.test is not None)
    saved = checkpoint.load("tune_qr")
    if saved is not None:
        state = restore_state(checkpoint, saved, weights, opt_state, job.design, run)
    return state, checkpoint, run


def _iterate(job: _Job, state: LoopState, checkpoint, run, progress: bool) -> None:
    """The optimisation loop from `state` (updated in place): evaluate the iterate,
    keep the best, stop (rejected, patience, done) or step; checkpointed after every
    step and at the end."""
    # For optimizers that evaluate the objective themselves (optax.lbfgs's line
    # search): the training objective, as a pytree (`Partial`), so that `_update`
    # is not recompiled for every call of `tune_qr`.
    value_fn = jax.tree_util.Partial(
        _train_value, job.design, job.objective, job.train, *job.statics, job.n_train
    )
    bar = ProgressBar(job.iterations, progress)
    finished = state.start > 0 and (
        state.stop_reason != "iterations" or state.start > job.iterations
    )
    if checkpoint is not None and not finished:
        checkpoint.require_writable()  # before the first iteration it would keep
    for i in range(state.start, job.iterations + 1):
        if finished:
            break
        row, accepted, monitored, loss, grads = _evaluate_iterate(job, state.weights)
        state.rows.append(row)
        if not accepted:
            # The step left the region where the design exists (DARE not solvable)
            # or the objective is finite: stepping on from here would only follow
            # momentum further out, so the run ends with the best iterate so far.
            state.stop_reason = "rejected"
            warnings.warn(
                f"tune_qr: iterate {i} rejected (the DARE was not solvable or the "
                "objective or its gradient was not finite); stopping with the best "
                f"iterate so far ({state.best[1]}). A smaller learning rate may help.",
                stacklevel=3,
            )
            break
        if monitored < state.best[0] - job.min_delta:
            state.best, state.since_best = (monitored, i, state.weights), 0
        else:
            state.since_best += 1
        if job.patience is not None and state.since_best >= job.patience:
            state.stop_reason = "patience"
            break
        if i == job.iterations:
            break
        state.weights, state.opt_state = _update(
            job.optimizer, grads, state.opt_state, state.weights, loss, value_fn
        )
        if checkpoint is not None:
            save_state(checkpoint, run, state, i + 1)
        fields = {"loss": row["loss"]}
        if job.test is not None:
            fields["test"] = row["test_loss"]
        bar.update(i + 1, **fields)
    bar.close()
    if checkpoint is not None and not finished:
        # The final state: a rerun returns this result without computing anything.
        save_state(checkpoint, run, state, job.iterations + 1)


def _evaluate_iterate(job: _Job, weights):
    """`(row, accepted, monitored, loss, grads)` of the iterate `weights`: its
    history row, whether it is accepted, the objective the best is chosen by (the
    held-out one, with a held-out set), the training objective and its gradient."""
    loss, aux, grads = _value_and_grad(
        weights, job.design, job.objective, job.train, *job.statics, job.n_train
    )
    row = {k: np.asarray(v) for k, v in aux.items()}
    row["loss"] = float(loss)
    if job.test is not None:
        controller, ok = job.design.from_weights(weights)
        test_loss, status, _ = _held_out(
            controller, job.objective, job.test, *job.statics, job.n_test
        )
        row["test_loss"] = float(test_loss)
        row["test_n_failed"] = int(np.sum(st.run_failed(np.asarray(status))))
        accepted = bool(row["accepted"]) and bool(ok)
        monitored = row["test_loss"]
    else:
        row["test_loss"], row["test_n_failed"] = np.nan, 0
        accepted, monitored = bool(row["accepted"]), row["loss"]
    return row, accepted, monitored, loss, grads


def _result(design: LQRDesign, state: LoopState) -> TuningResult:
    """The `TuningResult` of the finished loop's `state`."""
    rows = state.rows
    history = TuningHistory(
        loss=np.array([r["loss"] for r in rows]),
        test_loss=np.array([r["test_loss"] for r in rows]),
        n_failed=np.array([int(r["n_failed"]) for r in rows]),
        test_n_failed=np.array([r["test_n_failed"] for r in rows]),
        Q=np.stack([r["Q"] for r in rows]),
        R=np.stack([r["R"] for r in rows]),
        K=np.stack([r["K"] for r in rows]),
        accepted=np.array([bool(r["accepted"]) for r in rows]),
    )
    best_loss, best_i, best_w = state.best
    controller, _ = design.from_weights(best_w)
    q, r = best_w.matrices()
    return TuningResult(
        weights=best_w,
        Q=np.asarray(q),
        R=np.asarray(r),
        gains=tuple(np.asarray(k) for k in controller.gains),
        controller=controller,
        best_iteration=best_i,
        best_loss=float(best_loss),
        final_weights=state.weights,
        history=history,
        stop_reason=state.stop_reason,
    )
