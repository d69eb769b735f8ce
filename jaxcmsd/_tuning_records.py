"""`tune_qr`'s loop state and its checkpoint records: what a record holds
(`save_state`), and the checks a record must pass before a resumed run uses it
(`restore_state`: its metadata, and its history as the loop writes it)."""

import dataclasses
import math
import warnings
from typing import Any, NamedTuple

import equinox as eqx
import jax
import numpy as np

from ._checkpoint import mismatch, nonfinite, tree_arrays, tree_from, tree_spec


@dataclasses.dataclass
class LoopState:
    """The loop's state: the iterate and its optimizer state, the best so far
    `(loss, iteration, weights)`, iterates since it, why the loop stopped, the next
    iteration and the history rows."""

    weights: Any
    opt_state: Any
    best: tuple
    since_best: int
    stop_reason: str
    start: int
    rows: list


_ROW_KEYS = ("ok", "n_failed", "Q", "R", "K", "accepted", "loss", "test_loss",
             "test_n_failed")  # fmt: skip
_META_KEYS = ("next", "rows", "best_loss", "best_iteration", "since_best",
              "stop_reason")  # fmt: skip
_INT_KEYS = ("next", "rows", "best_iteration", "since_best")
_STOP_REASONS = ("iterations", "patience", "rejected")


class TuningRun(NamedTuple):
    """What a `tune_qr` record is checked against besides its shapes and dtypes."""

    iterations: int
    patience: int | None
    n_train: int  # training runs (without padding)
    n_test: int  # held-out runs (0 without a held-out set)
    with_test: bool


def save_state(checkpoint, run, state: LoopState, next_i) -> None:
    """`tune_qr`'s `state` after iteration ``next_i - 1`` (its rows ``0 ..
    len(rows) - 1``), unless the checks of a resumed run would refuse it."""
    weights, opt_state, best = state.weights, state.opt_state, state.best
    since_best, stop_reason, rows = state.since_best, state.stop_reason, state.rows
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
            stacklevel=4,
        )
        return
    checkpoint.save("tune_qr", arrays, meta)


def _meta_problem(meta, run: TuningRun) -> str | None:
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


def _values_problem(arrays, meta, run: TuningRun) -> str | None:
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


def restore_state(checkpoint, saved, weights, opt_state, design,
                  run: TuningRun) -> LoopState:  # fmt: skip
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
    return LoopState(weights_now, opt_state, best, meta["since_best"],
                     meta["stop_reason"], meta["next"], rows)  # fmt: skip
