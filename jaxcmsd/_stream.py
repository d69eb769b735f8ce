"""Streaming sweeps: closed loops over more initial states than fit in memory
(``10^7`` and beyond), in blocks, with the statistics reduced on the fly.

`stream_sweep(controller, sample, n_runs, n_steps, ...)` never holds more than one
block: the scenarios of a block are *generated on the device* by `sample(indices)`
from the runs' indices (so not even the initial states of all runs exist at once),
run by the same program as `jaxcmsd.sweep` (chunked, sharded over the devices), and
reduced on the host into a `StreamSummary`:

- the number of runs per status (exact);
- the mean of the cost (and of the objective's value) over the runs that did not
  fail, summed exactly: each block's sum by `math.fsum` (correctly rounded), the
  blocks' sums accumulated with Neumaier's compensated summation;
- quantiles by a *relative-error log histogram* (the DDSketch of Masson, Rim and
  Lee, VLDB 2019): a value ``x > 0`` is counted in bucket
  ``ceil(log(x) / log(gamma))`` with ``gamma = (1 + a) / (1 - a)``, negative values
  in a mirrored store, zeros apart; the q-quantile (the run of rank
  ``floor(q (n - 1))`` in sorted order) is reported as its bucket's centre
  ``2 gamma^k / (gamma + 1)``, within relative error `a` (`accuracy`, default
  0.5 %) of the exact one whatever the number of runs (tested against
  `numpy.quantile`). Memory: one count per occupied bucket, about
  ``log(max / min) / (2 a)`` buckets (2 000 for ten decades at 0.5 %).

Optionally every run's results are written to `runs_dir` as shards, one `.npz` per
block (`runs-NNNNNN.npz`: `index` (first run), `cost`, `status`, `final_states`,
`value`), with a `manifest.json` (run count, block size, fields); `load_runs` reads
them back as one `SweepResult`. With `checkpoint_dir` the reduction's state is
written atomically after every block, and a run killed at any moment continues from
the last block written, ending with the uninterrupted summary, bitwise.
"""

import dataclasses
import json
import math
import os
from collections.abc import Callable, Sequence
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh
from jaxtyping import ArrayLike, Int, Real

from . import _status as st
from ._checkpoint import Checkpoint, checked_directory, fingerprint, mismatch
from ._custom_types import ScalarLike, positive_finite
from ._integrator import Integrator, resolve_integrator
from ._model import PolynomialModel
from ._objectives import PerRunObjective
from ._progress import ProgressBar
from ._rollout import Controller, check_steps
from ._scenarios import Scenarios
from ._simulate import check_dt
from ._sweep import (
    Devices,
    SweepResult,
    _sweep,
    check_scenarios_given,
    concatenated,
    devices_list,
    gathered,
    per_run,
    require_single_process,
)
from .io import atomic_write, load_npz, save_npz

_QUANTILES = (0.05, 0.25, 0.5, 0.75, 0.95)


class _Sketch:
    """The relative-error log histogram of the module docstring."""

    def __init__(self, accuracy: float):
        self.gamma = (1 + accuracy) / (1 - accuracy)
        self.log_gamma = math.log(self.gamma)
        self.pos: dict[int, int] = {}
        self.neg: dict[int, int] = {}
        self.zeros = 0
        self.n = 0

    def add(self, values: np.ndarray) -> None:
        values = np.asarray(values, np.float64)
        self.n += values.size
        tiny = np.finfo(np.float64).tiny
        self.zeros += int(np.sum(np.abs(values) < tiny))
        for store, v in ((self.pos, values[values >= tiny]),
                         (self.neg, -values[values <= -tiny])):  # fmt: skip
            if v.size:
                keys, counts = np.unique(
                    np.ceil(np.log(v) / self.log_gamma).astype(np.int64),
                    return_counts=True,
                )
                for k, c in zip(keys.tolist(), counts.tolist()):
                    store[k] = store.get(k, 0) + c

    def quantile(self, q: float) -> float | None:
        if self.n == 0:
            return None
        rank = math.floor(q * (self.n - 1))
        # Ascending: the negative store from its largest magnitude, zeros, positive.
        seen = 0
        for k in sorted(self.neg, reverse=True):
            seen += self.neg[k]
            if seen > rank:
                return -2 * self.gamma**k / (self.gamma + 1)
        seen += self.zeros
        if seen > rank:
            return 0.0
        for k in sorted(self.pos):
            seen += self.pos[k]
            if seen > rank:
                return 2 * self.gamma**k / (self.gamma + 1)
        return None  # pragma: no cover - rank < n always lands above

    def arrays(self, prefix: str) -> dict:
        out = {}
        for name, store in (("pos", self.pos), ("neg", self.neg)):
            keys = np.array(sorted(store), np.int64)
            out[f"{prefix}{name}_keys"] = keys
            out[f"{prefix}{name}_counts"] = np.array(
                [store[k] for k in keys.tolist()], np.int64
            )
        out[f"{prefix}zeros_n"] = np.array([self.zeros, self.n], np.int64)
        return out

    def restore(self, arrays: dict, prefix: str) -> None:
        for name in ("pos", "neg"):
            keys = arrays[f"{prefix}{name}_keys"].tolist()
            counts = arrays[f"{prefix}{name}_counts"].tolist()
            setattr(self, name, dict(zip(keys, counts)))
        self.zeros, self.n = (int(x) for x in arrays[f"{prefix}zeros_n"])


class _Sum:
    """Neumaier's compensated sum of correctly rounded block sums."""

    def __init__(self):
        self.total, self.compensation, self.n = 0.0, 0.0, 0

    def add(self, values: np.ndarray) -> None:
        x = math.fsum(np.asarray(values, np.float64).tolist())
        self.n += int(np.size(values))
        t = self.total + x
        if abs(self.total) >= abs(x):
            self.compensation += (self.total - t) + x
        else:
            self.compensation += (x - t) + self.total
        self.total = t

    def mean(self) -> float | None:
        return None if self.n == 0 else (self.total + self.compensation) / self.n


@dataclasses.dataclass(frozen=True)
class StreamSummary:
    """What `stream_sweep` reduced, as plain Python numbers (the keys of
    `jaxcmsd.summarise`, plus the method).

    **Fields:** `n` runs; `success_rate`, `failure_rate`; `counts` (status name ->
    runs); `cost_mean` (exact, over the runs that did not fail; `None` if all
    failed) and `cost_quantiles` (``{q: value}``, relative error at most
    `accuracy`); `value_mean`, `value_quantiles` likewise for the objective (`None`
    without one); `nonfinite` (``{"cost": k, "value": k}``): values of runs that did
    not fail but are not finite (a user objective's inf), left out of the means and
    quantiles; `accuracy`; `blocks`.
    """

    n: int
    success_rate: float
    failure_rate: float
    counts: dict
    cost_mean: float | None
    cost_quantiles: dict | None
    value_mean: float | None
    value_quantiles: dict | None
    nonfinite: dict
    accuracy: float
    blocks: int

    def to_json(self) -> dict:
        """This result as plain Python values (dicts, lists, numbers), ready for
        `json.dump`."""
        return dataclasses.asdict(self)


class _Reduction:
    def __init__(self, accuracy, with_value):
        self.accuracy = accuracy
        self.counts = np.zeros(16, np.int64)
        self.sums = {"cost": _Sum(), "value": _Sum()}
        self.sketches = {"cost": _Sketch(accuracy), "value": _Sketch(accuracy)}
        self.with_value = with_value
        self.nonfinite = {"cost": 0, "value": 0}
        self.blocks = 0

    def add(self, part: dict) -> None:
        status = part["status"]
        self.counts += np.bincount(status, minlength=16)[:16].astype(np.int64)
        ok = ~np.asarray(st.run_failed(status))
        for name in ("cost", "value") if self.with_value else ("cost",):
            v = np.asarray(part[name], np.float64)[ok]
            finite = np.isfinite(v)
            # A value that is not finite (a user objective's inf) is counted apart:
            # it would poison the mean and has no bucket.
            self.nonfinite[name] += int(np.sum(~finite))
            self.sums[name].add(v[finite])
            self.sketches[name].add(v[finite])
        self.blocks += 1

    def arrays(self) -> dict:
        out = {
            "counts": self.counts,
            "blocks": np.array(self.blocks),
            "nonfinite": np.array([self.nonfinite["cost"], self.nonfinite["value"]]),
        }
        for name in ("cost", "value"):
            s = self.sums[name]
            out[f"{name}_sum"] = np.array([s.total, s.compensation])
            out[f"{name}_sum_n"] = np.array(s.n)
            out.update(self.sketches[name].arrays(f"{name}_"))
        return out

    def problem(self, arrays: dict, meta: dict, n_runs: int, block: int) -> str | None:
        """What is wrong with a record of this reduction after `meta["blocks"]`
        blocks of `block` runs of a sweep of `n_runs`, or `None`: the arrays
        `arrays()` writes, counts that add up (runs per status, the runs summed and
        counted in each sketch), finite sums."""
        n_blocks = -(-n_runs // block)
        blocks = meta.get("blocks")
        if set(meta) != {"blocks"} or type(blocks) is not int:
            return f"has metadata {str(meta)[:80]}, not the int blocks"
        if not 1 <= blocks <= n_blocks:
            return f"has {blocks} blocks; this sweep has 1 .. {n_blocks}"
        i, f = np.asarray(0).dtype, np.asarray(0.0).dtype  # as `arrays` makes them
        want = {"counts": ((16,), np.int64), "blocks": ((), i), "nonfinite": ((2,), i)}
        for name in ("cost", "value"):
            want[f"{name}_sum"], want[f"{name}_sum_n"] = ((2,), f), ((), i)
            want[f"{name}_zeros_n"] = ((2,), np.int64)
            for store in ("pos", "neg"):
                size = np.shape(arrays.get(f"{name}_{store}_keys"))[:1]
                want[f"{name}_{store}_keys"] = (size, np.int64)
                want[f"{name}_{store}_counts"] = (size, np.int64)
        problem = mismatch(
            arrays, {k: jax.ShapeDtypeStruct(*v) for k, v in want.items()}
        )
        if problem is not None:
            return problem
        counts, nonfinite = arrays["counts"], arrays["nonfinite"]
        done = min(blocks * block, n_runs)
        if int(arrays["blocks"]) != blocks or int(counts.sum()) != done:
            return (
                f"counts {int(counts.sum())} runs in {int(arrays['blocks'])} blocks; "
                f"{blocks} blocks are {done} runs"
            )
        ok = int(sum(counts[c] for c in range(16) if not st.run_failed(c)))
        for j, name in enumerate(("cost", "value")):
            n = int(arrays[f"{name}_sum_n"])
            zeros, sketched = (int(x) for x in arrays[f"{name}_zeros_n"])
            stored = [arrays[f"{name}_{s}_{p}"] for s in ("pos", "neg")
                      for p in ("keys", "counts")]  # fmt: skip
            summed = ok - int(nonfinite[j]) if name == "cost" or self.with_value else 0
            if (
                np.any(counts < 0)
                or not 0 <= int(nonfinite[j]) <= ok
                or n != summed
                or sketched != n
                or not 0 <= zeros <= n
                or zeros + int(stored[1].sum() + stored[3].sum()) != n
                or np.any(stored[1] <= 0)
                or np.any(stored[3] <= 0)
                or np.any(np.diff(stored[0]) <= 0)
                or np.any(np.diff(stored[2]) <= 0)
                or not np.all(np.isfinite(arrays[f"{name}_sum"]))
            ):
                return f"has {name} statistics that do not add up to its counts"
        return None

    def restore(self, arrays: dict) -> None:
        self.counts = arrays["counts"].astype(np.int64)
        self.blocks = int(arrays["blocks"])
        self.nonfinite = dict(zip(("cost", "value"), map(int, arrays["nonfinite"])))
        for name in ("cost", "value"):
            s = self.sums[name]
            s.total, s.compensation = (float(x) for x in arrays[f"{name}_sum"])
            s.n = int(arrays[f"{name}_sum_n"])
            self.sketches[name].restore(arrays, f"{name}_")

    def summary(self, quantiles) -> StreamSummary:
        n = int(self.counts.sum())
        codes = np.nonzero(self.counts)[0]
        failed = int(sum(self.counts[c] for c in codes if bool(st.run_failed(c))))
        stats = {}
        for name in ("cost", "value"):
            if name == "value" and not self.with_value:
                stats[name] = (None, None)
                continue
            sk = self.sketches[name]
            qs = None if sk.n == 0 else {str(q): sk.quantile(q) for q in quantiles}
            stats[name] = (self.sums[name].mean(), qs)
        return StreamSummary(
            n=n,
            success_rate=float(self.counts[st.SUCCESS] / n),
            failure_rate=float(failed / n),
            counts={str(st.status_name(int(c))): int(self.counts[c]) for c in codes},
            cost_mean=stats["cost"][0],
            cost_quantiles=stats["cost"][1],
            value_mean=stats["value"][0],
            value_quantiles=stats["value"][1],
            nonfinite=dict(self.nonfinite)
            if self.with_value
            else {"cost": self.nonfinite["cost"]},
            accuracy=self.accuracy,
            blocks=self.blocks,
        )


@eqx.filter_jit
def _block(controller, objective, sample, start, block, n_steps, dt, Q, R, tol,
           options, chunk_size, mesh):  # fmt: skip
    scenarios = sample(start + jnp.arange(block))
    if not isinstance(scenarios, Scenarios):
        raise ValueError(
            "stream_sweep: sample(indices) must return a jaxcmsd.Scenarios, got "
            f"{type(scenarios).__name__}"
        )
    if scenarios.size != block:
        raise ValueError(
            f"stream_sweep: sample(indices) must return {block} scenarios for "
            f"{block} indices, got {scenarios.size}"
        )
    # What the vmapped runs trust (`plant_run_unchecked`), checked once, here.
    check_scenarios_given(scenarios)
    if not isinstance(scenarios.plant, PolynomialModel):
        check_dt(dt)
    return _sweep(controller, objective, scenarios, n_steps, dt, Q, R, tol, options,
                  chunk_size, mesh)  # fmt: skip


def stream_sweep(
    controller: Controller,
    sample: Callable[[Int[ArrayLike, " K"]], Scenarios],
    n_runs: int,
    n_steps: int,
    *,
    dt: ScalarLike | None = None,
    objective: PerRunObjective | None = None,
    Q: Real[ArrayLike, "n n"] | None = None,
    R: Real[ArrayLike, "m m"] | None = None,
    tol: float = 1e-3,
    chunk_size: int = 256,
    chunks_per_block: int = 16,
    devices: Devices = None,
    integrator: Integrator | None = None,
    quantiles: Sequence[float] = _QUANTILES,
    accuracy: float = 0.005,
    runs_dir: str | os.PathLike | None = None,
    checkpoint_dir: str | os.PathLike | None = None,
    progress: bool = True,
) -> StreamSummary:
    """A sweep over `n_runs` generated scenarios, reduced on the fly: memory does not
    grow with `n_runs`. The scenarios of a block are generated on the device by
    `sample(indices)`, run by the program of [`jaxcmsd.sweep`][] (chunked, sharded),
    and reduced on the host: the runs per status (exact), the mean cost over the
    runs that did not fail (exactly summed), and quantiles within relative error
    `accuracy` (a relative-error log histogram, DDSketch). The guide: [sweeps,
    sharding, streaming and checkpoints](../guides/sweeps.md).

    **Arguments:**

    - `controller`, `n_steps`, `dt`, `objective`, `Q`, `R`, `tol`, `chunk_size`,
      `devices`, `integrator`: as `jaxcmsd.sweep`.
    - `sample`: ``indices (K,) int -> Scenarios`` of K runs, traced inside the
      block's compiled program: run ``i``'s scenario must depend on ``i`` only
      (e.g. drawn with ``jax.random.fold_in(key, i)``), so that the result does
      not depend on the block size. The same function object for every block (one
      compile).
    - `n_runs`: how many runs (indices ``0 .. n_runs - 1``).
    - `chunks_per_block`: a block is ``chunk_size * chunks_per_block * devices``
      runs; the last one is padded (its extra runs are dropped).
    - `quantiles`, `accuracy`: the quantiles reported and their relative accuracy.
    - `runs_dir`: optional folder; every run's results written there as shards.
    - `checkpoint_dir`: optional folder; the reduction's state written after every
      block (a rerun with the same arguments resumes; other arguments are refused,
      and so is a record that does not fit this sweep: its checksum, its arrays, or
      counts that do not add up).
    - `progress`: a progress bar (terminal, notebook or log).

    **Returns:** a `StreamSummary`.

    **Raises:** `ValueError` for bad sizes or accuracy, a `sample` that does not
    return a `Scenarios` of the block's size, a `runs_dir` or `checkpoint_dir` that
    cannot be a folder written to (a file, under a file, a dangling symbolic link,
    unwritable, an empty path), or a checkpoint of other arguments or that does not
    fit.

    **Example:**

    ```python
    import jax
    import jax.numpy as jnp
    import jaxcmsd as jc
    from jaxcmsd.systems import Duffing

    system, dt = Duffing(), 0.05
    A, B = system.discretise(dt)
    controller = jc.LinearController(jc.dlqr(A, B, jnp.eye(2), 0.1 * jnp.eye(1))[0])
    key = jax.random.key(0)


    def draw(i):  # run i's initial state depends on i only
        return jax.random.uniform(jax.random.fold_in(key, i), (2,), None, -1.5, 1.5)


    def sample(indices):  # the scenarios of a block of runs
        return jc.Scenarios(jax.vmap(draw)(indices), system)


    summary = jc.stream_sweep(controller, sample, 1000, 200, dt=dt, progress=False)
    print(summary.n, summary.success_rate, summary.cost_quantiles)
    ```
    """
    check_steps(n_steps)
    for name, value in (("n_runs", n_runs), ("chunk_size", chunk_size),
                        ("chunks_per_block", chunks_per_block)):  # fmt: skip
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(
                f"stream_sweep: {name} must be a positive int, got {value!r}"
            )
    if n_runs > np.iinfo(np.int32).max and jnp.asarray(0).dtype == jnp.int32:
        raise ValueError(
            f"stream_sweep: n_runs = {n_runs} needs 64-bit run indices; turn on "
            "JAX's 64-bit mode in your script (or split the sweep)"
        )
    if not 0 < accuracy < 1:
        raise ValueError(f"stream_sweep: accuracy must be in (0, 1), got {accuracy!r}")
    if not callable(sample):
        raise ValueError("stream_sweep: sample must be a function indices -> Scenarios")
    if any(not 0 <= q <= 1 for q in quantiles):
        raise ValueError(f"stream_sweep: quantiles must be in [0, 1], got {quantiles}")
    if objective is not None and not hasattr(objective, "per_run"):
        raise ValueError("stream_sweep: objective must have a per_run(runs) method")
    devices = devices_list(devices)
    mesh = Mesh(np.asarray(devices), ("scenarios",)) if len(devices) > 1 else None
    integrator = resolve_integrator(integrator)
    # Checked now: the blocks are compiled with dt as an argument, where a bad one
    # would be found only at run time.
    dt_arr = None if dt is None else positive_finite(dt, "stream_sweep: dt")
    block = chunk_size * chunks_per_block * len(devices)
    n_blocks = -(-n_runs // block)
    reduction = _Reduction(float(accuracy), objective is not None)
    start_block = 0
    checkpoint = None
    key = None
    if checkpoint_dir is not None or runs_dir is not None:
        key = fingerprint(
            controller, objective, sample, n_runs, n_steps, dt, Q, R, tol,
            integrator, block, len(devices), float(accuracy),
        )  # fmt: skip
    runs = None if runs_dir is None else checked_directory(runs_dir, "runs_dir")
    if checkpoint_dir is not None:
        require_single_process("stream_sweep")
        checkpoint = Checkpoint(checkpoint_dir, "stream_sweep", key)
        saved = checkpoint.load("stream")
        if saved is not None:
            problem = reduction.problem(*saved, n_runs, block)
            if problem is not None:
                raise checkpoint.refused("stream", problem)
            reduction.restore(saved[0])
            start_block = reduction.blocks
        if start_block < n_blocks:
            checkpoint.require_writable()  # before the blocks it would keep
    if runs is not None:
        manifest = {
            "format": "jaxcmsd stream_sweep shards: runs-NNNNNN.npz per block "
            "(index = first run; cost, status, final_states, value)",
            "n_runs": n_runs,
            "block": block,
            "n_blocks": n_blocks,
            "fingerprint": key,
        }
        text = json.dumps(manifest, indent=2) + "\n"
        atomic_write(runs / "manifest.json", lambda f: f.write(text.encode()))
    bar = ProgressBar(n_blocks, progress)
    for b in range(start_block, n_blocks):
        start = b * block
        out = gathered(_block(controller, objective, sample, jnp.asarray(start),
                              block, n_steps, dt_arr, Q, R, tol, integrator,
                              chunk_size, mesh))  # fmt: skip
        keep = min(block, n_runs - start)
        part = {k: np.asarray(v)[:keep] for k, v in per_run(out).items()}
        if runs is not None:
            save_npz(runs / f"runs-{b:06d}.npz", {"index": np.array(start), **part},
                     {"fingerprint": key})  # fmt: skip
        reduction.add(part)
        if checkpoint is not None:
            checkpoint.save("stream", reduction.arrays(), {"blocks": reduction.blocks})
        bar.update(b + 1, success=float(reduction.counts[st.SUCCESS])
                   / max(int(reduction.counts.sum()), 1))  # fmt: skip
    bar.close()
    return reduction.summary(tuple(quantiles))


def load_runs(runs_dir: str | os.PathLike) -> SweepResult:
    """The per-run results `stream_sweep(..., runs_dir=)` wrote into the folder
    `runs_dir`, as one [`jaxcmsd.SweepResult`][] (in run order).

    **Arguments:**

    - `runs_dir`: the folder given to [`jaxcmsd.stream_sweep`][] as `runs_dir`
      (its ``manifest.json`` and one ``runs-NNNNNN.npz`` shard per block).

    **Returns:** a [`jaxcmsd.SweepResult`][] of JAX arrays over all ``N`` runs of
    the sweep, in run order: `cost` `(N,)`, `value` `(N,)` (`None` if the sweep had
    no objective), `status` `(N,)`, `final_states` `(N, n)`. Everything is read into
    memory at once.

    **Raises:** `ValueError` if shards are missing (an unfinished sweep), if
    ``manifest.json`` is missing or not JSON, if a shard cannot be read (as
    [`jaxcmsd.io.load_npz`][]), or if a shard belongs to another sweep (its
    fingerprint or first run differs from the manifest's: a run with other
    arguments wrote over part of the folder)."""
    runs = Path(runs_dir)
    try:
        manifest = json.loads((runs / "manifest.json").read_text())
    except (OSError, ValueError) as e:
        raise ValueError(
            f"load_runs: {runs} has no readable manifest.json ({e})"
        ) from None
    parts = []
    for b in range(int(manifest["n_blocks"])):
        path = runs / f"runs-{b:06d}.npz"
        if not path.exists():
            raise ValueError(f"load_runs: {path} is missing (an unfinished sweep?)")
        arrays, header = load_npz(path)
        if header["meta"].get("fingerprint") != manifest["fingerprint"] or int(
            arrays["index"]
        ) != b * int(manifest["block"]):
            raise ValueError(
                f"load_runs: {path} belongs to another sweep than {runs}/manifest.json "
                "(a run with other arguments wrote over part of this folder)"
            )
        parts.append(arrays)
    return concatenated(parts)
