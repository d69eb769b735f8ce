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
import math
import warnings
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from . import _status as st
from ._checkpoint import (
    Checkpoint,
    fingerprint,
    mismatch,
    nonfinite,
    tree_arrays,
    tree_from,
    tree_spec,
)
from ._design import LQRDesign
from ._progress import ProgressBar
from ._rollout import check_steps
from ._scenarios import Scenarios
from ._simulate import Integrator, resolve_integrator
from ._sweep import (
    _pad,
    check_scenarios,
    devices_list,
    require_single_process,
    vmapped_runs,
)
from ._weights import CholeskyWeights, DiagonalWeights, check_weight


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

    loss: np.ndarray
    test_loss: np.ndarray
    n_failed: np.ndarray
    test_n_failed: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    K: np.ndarray
    accepted: np.ndarray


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
    Q: np.ndarray
    R: np.ndarray
    gains: tuple
    controller: object
    best_iteration: int
    best_loss: float
    final_weights: DiagonalWeights | CholeskyWeights
    history: TuningHistory
    stop_reason: str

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
    controller,
    objective,
    scenarios: Scenarios,
    *,
    n_steps: int,
    dt=None,
    tol: float = 1e-3,
    integrator: Integrator | None = None,
):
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
    return Scenarios(x0s, plant, scenarios.per_scenario_plant), size if pad else None


def tune_qr(
    design: LQRDesign,
    objective,
    weights: DiagonalWeights | CholeskyWeights,
    optimizer: optax.GradientTransformation,
    train: Scenarios,
    test: Scenarios | None = None,
    *,
    n_steps: int,
    dt=None,
    iterations: int = 60,
    patience: int | None = None,
    min_delta: float = 0.0,
    progress: bool = True,
    devices=None,
    tol: float = 1e-3,
    integrator: Integrator | None = None,
    solver=None,
    stepsize_controller=None,
    max_steps=None,
    checkpoint_dir=None,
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
    if test is not None:
        check_scenarios(test, dt)
    dt = check_scenarios(train, dt)
    sizes = (train.size, 0 if test is None else test.size)
    train, n_train = _shard(train, devices)
    test, n_test = (None, None) if test is None else _shard(test, devices)
    integrator = resolve_integrator(
        integrator,
        solver=solver,
        stepsize_controller=stepsize_controller,
        max_steps=max_steps,
    )
    statics = _run_statics(n_steps, dt, tol, integrator)

    opt_state = optax.with_extra_args_support(optimizer).init(
        eqx.filter(weights, eqx.is_array)
    )
    rows = []
    best = (np.inf, 0, weights)
    since_best, stop_reason = 0, "iterations"
    start = 0
    checkpoint = None
    if checkpoint_dir is not None:
        require_single_process("tune_qr")
        checkpoint = Checkpoint(
            checkpoint_dir,
            "tune_qr",
            fingerprint(
                design, objective, weights, optimizer, train, test, statics,
                iterations, patience, float(min_delta), len(devices_list(devices)),
            ),
        )  # fmt: skip
        run = _Run(iterations, patience, *sizes, test is not None)
        saved = checkpoint.load("tune_qr")
        if saved is not None:
            (weights, opt_state, best, since_best, stop_reason, start, rows) = _restore(
                checkpoint, saved, weights, opt_state, design, run
            )

    # For optimizers that evaluate the objective themselves (optax.lbfgs's line
    # search): the training objective, as a pytree (`Partial`), so that `_update`
    # is not recompiled for every call of `tune_qr`.
    value_fn = jax.tree_util.Partial(
        _train_value, design, objective, train, *statics, n_train
    )

    bar = ProgressBar(iterations, progress)
    finished = start > 0 and (stop_reason != "iterations" or start > iterations)
    if checkpoint is not None and not finished:
        checkpoint.require_writable()  # before the first iteration it would keep
    for i in range(start, iterations + 1):
        if finished:
            break
        loss, aux, grads = _value_and_grad(
            weights, design, objective, train, *statics, n_train
        )
        row = {k: np.asarray(v) for k, v in aux.items()}
        row["loss"] = float(loss)
        if test is not None:
            controller, ok = design.from_weights(weights)
            test_loss, status, _ = _held_out(
                controller, objective, test, *statics, n_test
            )
            row["test_loss"] = float(test_loss)
            row["test_n_failed"] = int(np.sum(st.run_failed(np.asarray(status))))
            accepted = bool(row["accepted"]) and bool(ok)
            monitored = row["test_loss"]
        else:
            row["test_loss"], row["test_n_failed"] = np.nan, 0
            accepted, monitored = bool(row["accepted"]), row["loss"]
        rows.append(row)
        if not accepted:
            # The step left the region where the design exists (DARE not solvable)
            # or the objective is finite: stepping on from here would only follow
            # momentum further out, so the run ends with the best iterate so far.
            stop_reason = "rejected"
            warnings.warn(
                f"tune_qr: iterate {i} rejected (the DARE was not solvable or the "
                "objective or its gradient was not finite); stopping with the best "
                f"iterate so far ({best[1]}). A smaller learning rate may help.",
                stacklevel=2,
            )
            break
        if monitored < best[0] - min_delta:
            best, since_best = (monitored, i, weights), 0
        else:
            since_best += 1
        if patience is not None and since_best >= patience:
            stop_reason = "patience"
            break
        if i == iterations:
            break
        weights, opt_state = _update(
            optimizer, grads, opt_state, weights, loss, value_fn
        )
        if checkpoint is not None:
            _save(checkpoint, run, weights, opt_state, best, since_best, stop_reason,
                  i + 1, rows)  # fmt: skip
        fields = {"loss": row["loss"]}
        if test is not None:
            fields["test"] = row["test_loss"]
        bar.update(i + 1, **fields)
    bar.close()
    if checkpoint is not None and not finished:
        # The final state: a rerun returns this result without computing anything.
        _save(checkpoint, run, weights, opt_state, best, since_best, stop_reason,
              iterations + 1, rows)  # fmt: skip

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
    best_loss, best_i, best_w = best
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
        final_weights=weights,
        history=history,
        stop_reason=stop_reason,
    )


_ROW_KEYS = ("ok", "n_failed", "Q", "R", "K", "accepted", "loss", "test_loss",
             "test_n_failed")  # fmt: skip
_META_KEYS = ("next", "rows", "best_loss", "best_iteration", "since_best",
              "stop_reason")  # fmt: skip
_INT_KEYS = ("next", "rows", "best_iteration", "since_best")
_STOP_REASONS = ("iterations", "patience", "rejected")


class _Run(NamedTuple):
    """What a `tune_qr` record is checked against besides its shapes and dtypes."""

    iterations: int
    patience: int | None
    n_train: int  # training runs (without padding)
    n_test: int  # held-out runs (0 without a held-out set)
    with_test: bool


def _save(checkpoint, run, weights, opt_state, best, since_best, stop_reason, next_i,
          rows):  # fmt: skip
    """`tune_qr`'s state after iteration ``next_i - 1`` (rows ``0 .. len(rows)-1``)."""
    arrays = {
        **tree_arrays(eqx.filter(weights, eqx.is_array), "w"),
        **tree_arrays(opt_state, "o"),
        **tree_arrays(eqx.filter(best[2], eqx.is_array), "b"),
    }
    for k in _ROW_KEYS:
        arrays[f"row_{k}"] = np.stack([np.asarray(r[k]) for r in rows])
    meta = {
        "next": int(next_i),
        "rows": len(rows),
        "best_loss": float(best[0]),
        "best_iteration": int(best[1]),
        "since_best": int(since_best),
        "stop_reason": stop_reason,
    }
    problem = _meta_problem(meta, run) or _values_problem(arrays, meta, run)
    if problem is not None:
        # A state the checks of a resumed run would refuse (an optimizer that
        # stepped to weights that are not finite) is not written: a resumed run
        # starts again from the record before it.
        warnings.warn(
            f"tune_qr: the state after iteration {next_i - 1} is not checkpointed: "
            f"it {problem}",
            stacklevel=3,
        )
        return
    checkpoint.save("tune_qr", arrays, meta)


def _meta_problem(meta, run: _Run) -> str | None:
    """What is wrong with a record's metadata for `run`, or `None`."""
    if set(meta) != set(_META_KEYS):
        return f"has metadata fields {sorted(meta)[:8]}, not {sorted(_META_KEYS)}"
    if (
        any(type(meta[k]) is not int for k in _INT_KEYS)
        or type(meta["best_loss"]) is not float
        or meta["stop_reason"] not in _STOP_REASONS
    ):
        return (
            f"has metadata {str(meta)[:160]} (needs ints next, rows, best_iteration "
            f"and since_best, a float best_loss, stop_reason one of {_STOP_REASONS})"
        )
    rows, stop, since = meta["rows"], meta["stop_reason"], meta["since_best"]
    if not 1 <= rows <= run.iterations + 1:
        return (
            f"has {rows} history rows; a run of {run.iterations} iterations has "
            f"1 .. {run.iterations + 1}"
        )
    # Written after iteration next - 1 with a row per iteration, or finished.
    if meta["next"] != (rows if stop == "iterations" else run.iterations + 1):
        return f"has next = {meta['next']} with {rows} rows and stop_reason {stop!r}"
    if not 0 <= meta["best_iteration"] < rows:
        return f"has best_iteration {meta['best_iteration']} of {rows} rows"
    if math.isnan(meta["best_loss"]):
        return "has a NaN best_loss"
    if stop == "patience" and since != run.patience:
        return (
            f"stopped by patience after {since} iterates without improvement; this "
            f"run's patience is {run.patience}"
        )
    if stop != "patience" and run.patience is not None and since >= run.patience:
        return (
            f"has {since} iterates without improvement and stop_reason {stop!r}; "
            f"with patience {run.patience} the run stops there"
        )
    return None


def _values_problem(arrays, meta, run: _Run) -> str | None:
    """What is wrong with a record's arrays (of the shapes and dtypes the run writes)
    for its metadata `meta` and `run`, or `None`: the history as the loop writes it
    (only the last iterate can be rejected, and it is iff the run stopped there; an
    accepted iterate has a successful design, finite loss, weights and gain; counts
    within the sets; the best-so-far and the count since it as the loop keeps
    them), and finite weights."""
    rows, stop = meta["rows"], meta["stop_reason"]
    accepted, ok = arrays["row_accepted"], arrays["row_ok"]
    if not np.all(accepted[:-1]):
        return "has a rejected iterate before the last (a run stops at the first)"
    if (stop == "rejected") == bool(accepted[-1]):
        was = "accepted" if accepted[-1] else "rejected"
        return f"has stop_reason {stop!r}, but its last iterate was {was}"
    if np.any(accepted & ~ok):
        return "has an accepted iterate whose design failed"
    problem = nonfinite(
        {f"row_{k}": arrays[f"row_{k}"][accepted] for k in ("loss", "Q", "R", "K")},
        ("row_loss", "row_Q", "row_R", "row_K"),
    ) or nonfinite(arrays, [k for k in arrays if k[0] in "wb" and k[1:].isdigit()])
    if problem is not None:
        return problem
    for k, most in (("n_failed", run.n_train), ("test_n_failed", run.n_test)):
        counts = arrays[f"row_{k}"]
        if np.any((counts < 0) | (counts > most)):
            return f"has row_{k} outside 0 .. {most}: {counts.tolist()[:8]}"
    if not run.with_test and not np.all(np.isnan(arrays["row_test_loss"])):
        return "has held-out losses, but this run has no held-out set"
    monitored = arrays["row_test_loss" if run.with_test else "row_loss"]
    best, best_i = meta["best_loss"], meta["best_iteration"]
    compared = rows - (stop == "rejected")  # the iterates compared with the best
    if best == math.inf:  # never improved on the start
        since = compared
        if best_i != 0:
            return f"has best_iteration {best_i} but no best loss"
    else:
        since = compared - 1 - best_i
        if not (bool(accepted[best_i]) and monitored[best_i] == best):
            return (
                f"has best_loss {best!r}, but iterate {best_i}'s monitored loss is "
                f"{float(monitored[best_i])!r}"
            )
    if meta["since_best"] != since:
        return (
            f"has since_best {meta['since_best']}; its history has {since} iterates "
            f"after the best"
        )
    return None


def _restore(checkpoint, saved, weights, opt_state, design, run: _Run):
    """The loop's state from a record, once it is certain that it is this run's:
    refused (`checkpoint.refused`) otherwise."""
    arrays, meta = saved
    w_arr, w_static = eqx.partition(weights, eqx.is_array)
    problem = _meta_problem(meta, run)
    if problem is None:
        n = meta["rows"]
        q, r = weights.matrices()
        # The dtype of K1 as the design computes it: a trace, nothing runs.
        k = eqx.filter_eval_shape(lambda w: design.from_weights(w)[0].gains[0], weights)
        row = jax.ShapeDtypeStruct
        spec = {
            **tree_spec(w_arr, "w"),
            **tree_spec(opt_state, "o"),
            **tree_spec(w_arr, "b"),
            "row_ok": row((n,), np.bool_),
            "row_accepted": row((n,), np.bool_),
            # A count over a batch (`jnp.sum`: JAX's default int), a Python int and
            # Python floats, as `tune_qr` stacks them.
            "row_n_failed": row((n,), jax.dtypes.canonicalize_dtype(np.int64)),
            "row_test_n_failed": row((n,), np.asarray(0).dtype),
            "row_loss": row((n,), np.asarray(0.0).dtype),
            "row_test_loss": row((n,), np.asarray(0.0).dtype),
            "row_Q": row((n, *q.shape), q.dtype),
            "row_R": row((n, *r.shape), r.dtype),
            "row_K": row((n, *k.shape), k.dtype),
        }
        problem = mismatch(arrays, spec) or _values_problem(arrays, meta, run)
    if problem is not None:
        raise checkpoint.refused("tune_qr", problem)
    weights_now = eqx.combine(tree_from(arrays, "w", w_arr), w_static)
    best_w = eqx.combine(tree_from(arrays, "b", w_arr), w_static)
    opt_state = tree_from(arrays, "o", opt_state)
    rows = [{k: arrays[f"row_{k}"][j] for k in _ROW_KEYS} for j in range(n)]
    for r in rows:
        r["loss"], r["test_loss"] = float(r["loss"]), float(r["test_loss"])
        r["test_n_failed"] = int(r["test_n_failed"])
    best = (meta["best_loss"], meta["best_iteration"], best_w)
    return (weights_now, opt_state, best, meta["since_best"], meta["stop_reason"],
            meta["next"], rows)  # fmt: skip
