"""Monte-Carlo closed-loop sweeps: one controller over a batch of `Scenarios` (initial
states, and plants), vmapped, chunked for batches larger than memory and sharded over
every available device.

``closed_loop_runs`` returns the trajectories (what objectives and `tune_qr` need);
``sweep`` returns per-run costs, objective values, statuses and final states only, so
that ``10^5`` runs never hold their trajectories at once, and `summarise` turns that
into success rates and cost quantiles.

**Sharding.** With several devices (GPUs, or CPU devices from
``XLA_FLAGS=--xla_force_host_platform_device_count=4``) `sweep` splits the scenarios
over a one-axis `jax.sharding.Mesh` with `jax.shard_map`: each device runs its share in
chunks, and the results are the unsharded ones (tested). Across machines the same
code runs under `jax.distributed.initialize()`, after which `jax.devices()` lists the
devices of every host (docs/guides/sweeps.md, "Across processes and machines").

**Integrator.** True plants are integrated by an [`jaxcmsd.Integrator`][], by
default `Integrator()` (adaptive Dopri8, as `jaxcmsd.simulate_plant`). For large
sweeps and tuning pass `integrator=Integrator.fixed_step()`: one Tsit5 step per
sample interval, at the CMSD's ``dt = 0.01 s`` within ~1e-13 of the adaptive costs
(tested) at a fraction of the time; check it against the default at your ``dt``.
"""

import os
import warnings
from collections.abc import Sequence
from typing import Any

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, PartitionSpec as P
from jaxtyping import Array, ArrayLike, Float, Int, Real

from . import _status as st
from ._checkpoint import Checkpoint, fingerprint, mismatch, nonfinite
from ._custom_types import ScalarLike, positive_finite
from ._integrator import Integrator, forward_mode_hint, resolve_integrator
from ._model import PolynomialModel
from ._objectives import PerRunObjective
from ._rollout import (
    Controller,
    Rollout,
    check_steps,
    model_run_unchecked,
    plant_run_unchecked,
)
from ._scenarios import (
    Scenarios,
    initial_state_grid,
    plant_dims,
    unchecked_scenarios,
    unchecked_sub_batch,
)
from ._system import AbstractSystem, batch_axes


def check_scenarios(scenarios, dt, *, check_value: bool = True):
    """Check `scenarios` (and that the true plant has a `dt`); return `dt` as an
    array (or `None`; as given without `check_value`: a `dt` checked already, for
    another set of scenarios). With `n_steps` checked (`check_steps`) and the
    integrator resolved (`resolve_integrator`), the door of the vmapped runs: they
    trust what is checked here (`model_run_unchecked`, `plant_run_unchecked`)."""
    check_scenarios_given(scenarios)
    if not isinstance(scenarios.plant, PolynomialModel) and dt is None:
        raise ValueError("dt (the sample time) is required to run the true plant")
    if dt is None or not check_value:
        return dt
    return positive_finite(dt, "dt")


def check_scenarios_given(scenarios) -> None:
    """`scenarios` checked to be a non-empty `Scenarios` whose initial states are
    rows `(n,)` of its plant (as its constructor leaves it)."""
    if not isinstance(scenarios, Scenarios):
        raise ValueError(
            f"scenarios must be a jaxcmsd.Scenarios, got {type(scenarios).__name__}"
        )
    if scenarios.size == 0:
        # Every rate and mean over no runs would be 0/0.
        raise ValueError("scenarios holds no initial states (x0s of shape (0, n))")
    n, _ = plant_dims(scenarios.plant)
    if scenarios.x0s.ndim != 2 or scenarios.x0s.shape[1] != n:
        raise ValueError(f"x0s must have shape (B, {n}), got {scenarios.x0s.shape}")


def _one_run(controller, x0, plant, n_steps, dt, Q, R, tol, integrator):
    """`(Rollout, X_N)`, the final state from the scan's carry; the arguments as
    checked at a sweep's door (`check_steps`, `check_scenarios`,
    `resolve_integrator`)."""
    if isinstance(plant, PolynomialModel):
        return model_run_unchecked(plant, controller, x0, n_steps, Q, R, tol,
                                   integrator.escape_radius)  # fmt: skip
    return plant_run_unchecked(plant, controller, x0, n_steps, dt, Q, R, tol,
                               integrator)  # fmt: skip


def vmapped_runs_and_finals(controller, scenarios, n_steps, dt, Q, R, tol,
                            integrator):  # fmt: skip
    """Every scenario's closed loop and final state, vmapped: `(Rollout, (B, n))`.
    The final states come from the scans' carries, so a caller that keeps only
    them, the costs and the statuses never materialises the trajectories."""
    plant = scenarios.plant
    plant_axes = batch_axes(plant) if scenarios.per_scenario_plant else None
    return eqx.filter_vmap(
        lambda x0, plant: _one_run(
            controller, x0, plant, n_steps, dt, Q, R, tol, integrator
        ),  # fmt: skip
        in_axes=(0, plant_axes),
    )(scenarios.x0s, plant)


def vmapped_runs(controller, scenarios, n_steps, dt, Q, R, tol, integrator):
    """Every scenario's closed loop, vmapped (not jitted: the building block of
    `closed_loop_runs`, `sweep` and `tune_qr`)."""
    return vmapped_runs_and_finals(
        controller, scenarios, n_steps, dt, Q, R, tol, integrator
    )[0]


def closed_loop_runs(
    controller: Controller,
    scenarios: Scenarios,
    n_steps: int,
    *,
    dt: ScalarLike | None = None,
    Q: Real[ArrayLike, "n n"] | None = None,
    R: Real[ArrayLike, "m m"] | None = None,
    tol: float = 1e-3,
    integrator: Integrator | None = None,
    solver: diffrax.AbstractSolver | None = None,
    stepsize_controller: diffrax.AbstractStepSizeController | None = None,
    max_steps: int | None = None,
) -> Rollout:
    """The closed loop of `controller` in every scenario, vmapped.

    **Arguments:**

    - `controller`: ``X (n,) -> U (m,)``, e.g. a [`jaxcmsd.PolynomialController`][].
    - `scenarios`: a [`jaxcmsd.Scenarios`][] of `B` runs.
    - `n_steps`: the horizon N (samples); `dt`: sample time (true plant only).
    - `Q`, `R`, `tol`: as [`jaxcmsd.rollout_plant`][].
    - `integrator`: how a true plant is integrated, a [`jaxcmsd.Integrator`][]
      (default `Integrator()`, adaptive; `Integrator.fixed_step()` is much cheaper
      in large sweeps); its `escape_radius` applies to model plants too. `solver`,
      `stepsize_controller`, `max_steps` override its fields.

    **Returns:** a batched [`jaxcmsd.Rollout`][]: states `(B, N+1, n)`, inputs
    `(B, N, m)`, cost `(B,)`, status `(B,)`. Differentiable in the controller, the
    initial states and the plants; failed runs are flagged, never raised.
    """
    check_steps(n_steps)
    dt = check_scenarios(scenarios, dt)
    integrator = resolve_integrator(
        integrator,
        solver=solver,
        stepsize_controller=stepsize_controller,
        max_steps=max_steps,
    )
    with forward_mode_hint(integrator, "closed_loop_runs"):
        return _jit_runs(controller, scenarios, n_steps, dt, Q, R, tol, integrator)


_jit_runs = eqx.filter_jit(vmapped_runs)


class SweepResult(eqx.Module):
    """Per-run results of a sweep.

    **Fields:** `cost` `(B,)` (``sum_k X_k^T Q X_k + U_k^T R U_k``); `value` `(B,)`,
    the objective's per-run value (`None` without an objective); `status` `(B,)`;
    `final_states` `(B, n)`.
    """

    cost: Float[Array, " B"]
    value: Real[Array, " B"] | None
    status: Int[Array, " B"]
    final_states: Float[Array, "B n"]


def _summaries(controller, objective, scenarios, n_steps, dt, Q, R, tol, options):
    runs, finals = vmapped_runs_and_finals(
        controller, scenarios, n_steps, dt, Q, R, tol, options
    )
    value = None if objective is None else objective.per_run(runs)
    return SweepResult(runs.cost, value, runs.status, finals)


@eqx.filter_jit
def _sweep(controller, objective, scenarios, n_steps, dt, Q, R, tol, options,
           chunk_size, mesh):  # fmt: skip
    batched = scenarios.per_scenario_plant
    # The plant's floating arrays are carried (split into chunks and shards when it
    # is one plant per scenario); its static parts are closed over.
    p_arr, p_static = eqx.partition(scenarios.plant, eqx.is_inexact_array)

    def local(controller, objective, x0s, p_arr, dt, Q, R):
        def chunk(x0s, p_arr):
            plant = eqx.combine(p_arr, p_static)
            # A chunk of the checked scenarios: not checked again.
            return _summaries(controller, objective,
                              unchecked_scenarios(x0s, plant, batched),
                              n_steps, dt, Q, R, tol, options)  # fmt: skip

        size = x0s.shape[0]
        if size <= chunk_size:
            return chunk(x0s, p_arr)
        # Chunks of vmapped runs, one after the other: bounded memory, and an
        # adaptive solver under vmap steps only as often as the chunk's hardest run.
        n_chunks = -(-size // chunk_size)
        x0s, p_arr = _pad(x0s, p_arr, batched, n_chunks * chunk_size - size)
        split = lambda a: a.reshape(n_chunks, chunk_size, *a.shape[1:])  # noqa: E731
        if batched:
            out = jax.lax.map(lambda xp: chunk(*xp), jax.tree.map(split, (x0s, p_arr)))
        else:
            out = jax.lax.map(lambda x: chunk(x, p_arr), split(x0s))
        return jax.tree.map(lambda a: a.reshape(-1, *a.shape[2:])[:size], out)

    x0s = scenarios.x0s
    if mesh is None:
        return local(controller, objective, x0s, p_arr, dt, Q, R)
    size = x0s.shape[0]
    x0s, p_arr = _pad(x0s, p_arr, batched, (-size) % mesh.devices.size)
    spec = P(mesh.axis_names[0])
    # Only arrays cross the shard_map boundary; the rest (functions, strings, static
    # fields of the controller or objective) is closed over.
    (c_arr, o_arr), (c_static, o_static) = eqx.partition(
        (controller, objective), eqx.is_array
    )

    def sharded(c_arr, o_arr, x0s, p_arr, dt, Q, R):
        c, o = eqx.combine((c_arr, o_arr), (c_static, o_static))
        return local(c, o, x0s, p_arr, dt, Q, R)

    out = jax.shard_map(
        sharded,
        mesh=mesh,
        in_specs=(P(), P(), spec, spec if batched else P(), P(), P(), P()),
        out_specs=spec,
        check_vma=False,
    )(c_arr, o_arr, x0s, p_arr, dt, Q, R)
    return jax.tree.map(lambda a: a[:size], out)


def _pad(x0s, p_arr, batched: bool, pad: int):
    """The last scenario repeated `pad` times (a valid run, cut off afterwards)."""
    if pad == 0:
        return x0s, p_arr
    grow = lambda a: jnp.concatenate([a, jnp.repeat(a[-1:], pad, axis=0)])  # noqa: E731
    return grow(x0s), jax.tree.map(grow, p_arr) if batched else p_arr


def per_run(result) -> dict:
    """The per-run arrays of a `SweepResult` (or of its shapes), by name: `cost`,
    `status`, `final_states` and, with an objective, `value` (a block's record, a
    streaming sweep's shard)."""
    fields = ("cost", "status", "final_states", "value")
    return {k: getattr(result, k) for k in fields if getattr(result, k) is not None}


def concatenated(parts) -> SweepResult:
    """One `SweepResult` from blocks of per-run arrays (dicts with `cost`, `status`,
    `final_states` and, with an objective, `value`), in order."""

    def cat(k):
        return jnp.asarray(np.concatenate([p[k] for p in parts]))

    return SweepResult(
        cost=cat("cost"),
        value=cat("value") if "value" in parts[0] else None,
        status=cat("status"),
        final_states=cat("final_states"),
    )


def gathered(tree):
    """`tree` with every array that spans several processes (a sweep sharded over
    the devices of all processes under `jax.distributed`) gathered whole into each
    process: the results are then read as in a single-process program. Inside the
    caller's `jit` (tracers) the tree is returned as it is."""

    def gather(a):
        # A tracer (a sweep inside the caller's `jit`) is gathered by its jit.
        if isinstance(a, jax.core.Tracer):
            return a
        if isinstance(a, jax.Array) and not a.is_fully_addressable:
            from jax.experimental import multihost_utils

            return jnp.asarray(multihost_utils.process_allgather(a, tiled=True))
        return a

    return jax.tree.map(gather, tree)


def require_single_process(what: str) -> None:
    """Checkpoints are per process: under `jax.distributed` the processes could
    disagree about what is done and then wait for each other forever."""
    if jax.process_count() > 1:
        raise ValueError(
            f"{what}: checkpoint_dir is not supported in a multi-process program "
            f"(jax.process_count() = {jax.process_count()}) yet"
        )


#: The devices to shard over: `None` (all of `jax.devices()`), `1` (no sharding) or
#: a sequence of devices.
Devices = Sequence[jax.Device] | int | None


def devices_list(devices) -> list:
    """`None` (all of `jax.devices()`), `1` (no sharding) or a sequence of devices."""
    if devices is None:
        return list(jax.devices())
    if isinstance(devices, int) and not isinstance(devices, bool):
        if devices != 1:
            raise ValueError(
                f"devices must be None, 1 or a sequence of devices, got {devices}; "
                "for the first k devices pass jax.devices()[:k]"
            )
        return list(jax.devices())[:1]
    devices = list(devices)
    if not devices:
        raise ValueError("devices must not be empty")
    return devices


def sweep(
    controller: Controller,
    scenarios: Scenarios,
    n_steps: int,
    *,
    dt: ScalarLike | None = None,
    objective: PerRunObjective | None = None,
    Q: Real[ArrayLike, "n n"] | None = None,
    R: Real[ArrayLike, "m m"] | None = None,
    tol: float = 1e-3,
    chunk_size: int = 256,
    devices: Devices = None,
    integrator: Integrator | None = None,
    solver: diffrax.AbstractSolver | None = None,
    stepsize_controller: diffrax.AbstractStepSizeController | None = None,
    max_steps: int | None = None,
    checkpoint_dir: str | os.PathLike | None = None,
    checkpoint_every: int = 16,
) -> SweepResult:
    """Run `controller` in every scenario; keep per-run summaries only.

    **Arguments:** `controller`, `scenarios`, `n_steps`, `dt`, `Q`, `R`, `tol` and the
    integrator as `closed_loop_runs`;

    - `objective`: optional, an objective with a `per_run` method (e.g.
      [`jaxcmsd.ClosedLoopObjective`][]), whose per-run values are returned as
      `value`.
    - `chunk_size`: runs vmapped at once (per device); the chunks run in sequence.
    - `devices`: the devices to shard over: `None` (default) means all of
      `jax.devices()`, a sequence of devices, or `1` for no sharding.
    - `checkpoint_dir`: optional directory. The sweep then runs in blocks of
      `checkpoint_every` chunks per device (the last block padded, so that every
      block runs one compiled program), and each finished block's results are
      written there atomically (`block-NNNNNN.npz`). Started again with the same
      arguments after an interruption (even SIGKILL), it computes only the blocks
      that are missing and returns the result an uninterrupted checkpointed run
      gives, bitwise on the same machine (tested by killing a process); a
      checkpoint of other arguments is refused with a `ValueError`. Every record
      is verified before it is used, and one that does not fit its block (another
      block's, a renamed or swapped file, other runs, sizes or dtypes, costs or
      final states that are not finite, unknown statuses, a checksum that does not
      fit its content) is refused with a `ValueError` naming the file. (Blocked
      runs agree with an unblocked `sweep` to rounding, not necessarily bitwise:
      XLA may vectorise a different batch size differently.)

    **Returns:** a `SweepResult` of `B` runs, in the order of `scenarios`.

    **Example:**

    ```python
    import jax
    import jax.numpy as jnp
    import jaxcmsd as jc
    from jaxcmsd.systems import Duffing

    system, dt = Duffing(), 0.05
    A, B = system.discretise(dt)
    controller = jc.LinearController(jc.dlqr(A, B, jnp.eye(2), 0.1 * jnp.eye(1))[0])
    x0s = jc.sample_initial_states(jax.random.key(0), 64, 1.5, n_states=2,
                                   coords=(0, 1))
    plants = jc.sample_params(jax.random.key(1), 64, system, spread=0.2, fields=["k"])
    result = jc.sweep(controller, jc.Scenarios(x0s, plants), 200, dt=dt)
    print(result.status.shape, jc.summarise(result)["success_rate"])
    ```
    """
    check_steps(n_steps)
    dt = check_scenarios(scenarios, dt)
    if not isinstance(chunk_size, int) or chunk_size < 1:
        raise ValueError(f"chunk_size must be a positive int, got {chunk_size!r}")
    if objective is not None and not hasattr(objective, "per_run"):
        raise ValueError(
            "objective must have a per_run(runs) -> (B,) method (e.g. a "
            "ClosedLoopObjective)"
        )
    devices = devices_list(devices)
    mesh = Mesh(np.asarray(devices), ("scenarios",)) if len(devices) > 1 else None
    integrator = resolve_integrator(
        integrator,
        solver=solver,
        stepsize_controller=stepsize_controller,
        max_steps=max_steps,
    )
    if checkpoint_dir is None:
        return gathered(_sweep(controller, objective, scenarios, n_steps, dt, Q, R,
                               tol, integrator, chunk_size, mesh))  # fmt: skip
    if (
        isinstance(checkpoint_every, bool)
        or not isinstance(checkpoint_every, int)
        or checkpoint_every < 1
    ):
        raise ValueError(
            f"checkpoint_every must be a positive int, got {checkpoint_every!r}"
        )
    require_single_process("sweep")
    block = chunk_size * checkpoint_every * len(devices)
    checkpoint = Checkpoint(
        checkpoint_dir,
        "sweep",
        fingerprint(
            controller,
            objective,
            scenarios,
            n_steps,
            dt,
            Q,
            R,
            tol,
            integrator,
            chunk_size,
            block,
            len(devices),
        ),  # fmt: skip
    )
    size = scenarios.size

    def block_args(start):
        # The last block padded with its last scenario: one compiled program.
        index = np.minimum(np.arange(start, start + block), size - 1)
        # A block of the checked scenarios: not checked again.
        block_scenarios = unchecked_sub_batch(scenarios, index)
        return (controller, objective, block_scenarios, n_steps, dt, Q, R, tol,
                integrator, chunk_size, mesh)  # fmt: skip

    parts = []
    expected = None
    writing = False
    for b, start in enumerate(range(0, size, block)):
        name = f"block-{b:06d}"
        runs = min(block, size - start)
        saved = checkpoint.load(name)
        if saved is None:
            if not writing:  # before the first block this run computes
                checkpoint.require_writable()
                writing = True
            out = _sweep(*block_args(start))
            arrays = {k: np.asarray(v)[:runs] for k, v in per_run(out).items()}
            problem = _block_values_problem(arrays)
            if problem is None:
                checkpoint.save(name, arrays, {"start": start, "runs": runs})
            else:
                # A record the checks below would refuse is not written (costs that
                # overflowed): a resumed run computes this block again.
                warnings.warn(
                    f"sweep: {name} is not checkpointed: it {problem}", stacklevel=2
                )
        else:
            if expected is None:
                # What this run writes, from a trace (no compile, no run).
                expected = eqx.filter_eval_shape(_sweep, *block_args(start))
            arrays, meta = saved
            problem = _block_problem(arrays, meta, start, runs, expected)
            if problem is not None:
                raise checkpoint.refused(name, problem)
        parts.append(arrays)
    return concatenated(parts)


#: Every status a run can have.
_STATUSES = (st.SUCCESS, st.ESCAPED, st.SOLVER_FAILED, st.NONFINITE,
             st.NOT_CONVERGED, st.DESIGN_FAILED)  # fmt: skip


def _block_problem(arrays, meta, start, runs, expected) -> str | None:
    """What is wrong with a sweep block's record `(arrays, meta)` for the block at
    `start` of `runs` runs of a sweep whose `_sweep` returns `expected` (shapes and
    dtypes, the block padded), or `None`."""
    if set(meta) != {"start", "runs"} or any(type(meta[k]) is not int for k in meta):
        return f"has metadata {str(meta)[:80]}, not the ints start and runs"
    if (meta["start"], meta["runs"]) != (start, runs):
        return (
            f"holds runs {meta['start']} .. {meta['start'] + meta['runs'] - 1}, this "
            f"block is runs {start} .. {start + runs - 1}"
        )
    want = {
        k: jax.ShapeDtypeStruct((runs, *v.shape[1:]), v.dtype)
        for k, v in per_run(expected).items()
    }
    return mismatch(arrays, want) or _block_values_problem(arrays)


def _block_values_problem(arrays) -> str | None:
    """What a sweep block's values cannot be: final states and costs that are not
    finite (held states are finite; costs are sums of finite stage costs unless
    they overflow), statuses that are not codes. (An objective's values are the
    user's: a per-run value may be anything, and only the checksum covers it.)"""
    unknown = sorted(set(np.unique(arrays["status"]).tolist()) - set(_STATUSES))
    if unknown:
        return f"has statuses {unknown[:5]} that are no status codes"
    return nonfinite(arrays, ("final_states", "cost"))


def summarise(
    result: SweepResult, quantiles: Sequence[float] = (0.05, 0.25, 0.5, 0.75, 0.95)
) -> dict[str, Any]:
    """Summary statistics of a sweep, as plain Python numbers.

    **Arguments:** `result`, a [`jaxcmsd.SweepResult`][]; `quantiles`, the
    quantiles of the cost (and value) to report.

    **Returns:** a dict with `n`, `success_rate` (converged within `tol`),
    `failure_rate` (escaped, solver failed or non-finite), `counts` per status name,
    and for the runs that did not fail: `cost_mean` and `cost_quantiles`
    (``{str(q): value}``, e.g. ``summary["cost_quantiles"]["0.5"]``), and the same
    for `value` when the sweep had an objective. When every run failed, the means
    and quantiles are `None`.

    **Raises:** `ValueError` for a result that holds no runs.

    **Example:**

    ```python
    import jax
    import jaxcmsd as jc
    from jaxcmsd.paper import K1

    plant = jc.CMSDParams.paper("table3")
    controller = jc.LinearController(K1)
    x0s = jc.sample_initial_states(jax.random.key(0), 32, 1.0)
    result = jc.sweep(controller, jc.Scenarios(x0s, plant), 2000, dt=0.01,
                      integrator=jc.Integrator.fixed_step())
    summary = jc.summarise(result)
    print(summary["success_rate"], summary["cost_quantiles"]["0.5"])
    ```
    """
    status = np.asarray(result.status)
    if status.size == 0:
        raise ValueError("summarise: result holds no runs (an empty sweep)")
    bad = np.asarray(st.run_failed(status))
    out = {
        "n": int(status.size),
        "success_rate": float(np.mean(status == st.SUCCESS)),
        "failure_rate": float(np.mean(bad)),
        "counts": {
            str(st.status_name(int(c))): int(np.sum(status == c))
            for c in np.unique(status)
        },
    }
    for name in ("cost", "value"):
        v = getattr(result, name)
        if v is None:
            continue
        v = np.asarray(v)[~bad]
        if v.size == 0:
            out[f"{name}_mean"], out[f"{name}_quantiles"] = None, None
            continue
        out[f"{name}_mean"] = float(v.mean())
        out[f"{name}_quantiles"] = {
            str(q): float(x) for q, x in zip(quantiles, np.quantile(v, quantiles))
        }
    return out


class RegionOfAttraction(eqx.Module):
    """Which initial states on a grid a closed loop brings to the origin.

    **Fields:** `grid` `(G,)` the values of each of the two coordinates; `coords` the
    two state indices (static); `status` `(G, G)` each run's status (first
    coordinate along rows); `result` the `SweepResult` of the `G^2` runs.
    """

    grid: Float[Array, " G"]
    coords: tuple[int, int] = eqx.field(static=True)
    status: Int[Array, "G G"]
    result: SweepResult

    @property
    def fraction(self) -> float:
        """The fraction of the grid that converged (status `SUCCESS`)."""
        return float(np.mean(np.asarray(self.status) == st.SUCCESS))


def region_of_attraction(
    controller: Controller,
    plant: AbstractSystem | PolynomialModel,
    n_steps: int,
    *,
    extent: ScalarLike,
    n_grid: int,
    coords: Sequence[int],
    dt: ScalarLike | None = None,
    tol: float = 1e-3,
    chunk_size: int = 256,
    devices: Devices = None,
    integrator: Integrator | None = None,
) -> RegionOfAttraction:
    """The region of attraction of `controller` on `plant` over two chosen state
    coordinates: every initial state of an `n_grid` x `n_grid` grid over
    ``[-extent, extent]^2`` in coordinates `coords` (the others zero) is run for
    `n_steps` samples by [`jaxcmsd.sweep`][]; a run converged if
    ``max |X_N| <= tol``.

    **Arguments:** `controller`; `plant` any [`jaxcmsd.AbstractSystem`][] (or a
    `PolynomialModel`); `n_steps`; `extent`, `n_grid`, `coords` the grid (two state
    indices, e.g. ``(0, 1)`` for a position and its velocity, ``(0, 2)`` for the
    CMSD's displacements); `dt`, `tol`, `chunk_size`, `devices`,
    `integrator` as `sweep`.

    **Returns:** a `RegionOfAttraction`.

    **Example:**

    ```python
    import jax.numpy as jnp
    import jaxcmsd as jc
    from jaxcmsd.systems import Duffing

    system, dt = Duffing(), 0.05
    A, B = system.discretise(dt)
    controller = jc.LinearController(jc.dlqr(A, B, jnp.eye(2), 0.1 * jnp.eye(1))[0])
    roa = jc.region_of_attraction(controller, system, 200, extent=3.0, n_grid=11,
                                  coords=(0, 1), dt=dt)
    print(roa.fraction)  # the share of the 11 x 11 grid of (x, v) brought to rest
    ```
    """
    n, _ = plant_dims(plant)
    x0s = initial_state_grid(extent, n_grid, n_states=n, coords=coords)
    dtype = jnp.result_type(
        float, *jax.tree.leaves(eqx.filter(plant, eqx.is_inexact_array))
    )
    result = sweep(
        controller,
        Scenarios(x0s.astype(dtype), plant),
        n_steps,
        dt=dt,
        tol=tol,
        chunk_size=chunk_size,
        devices=devices,
        integrator=integrator,
    )
    grid = jnp.linspace(-extent, extent, n_grid, dtype=dtype)
    status = result.status.reshape(n_grid, n_grid)
    return RegionOfAttraction(grid, tuple(coords), status, result)
