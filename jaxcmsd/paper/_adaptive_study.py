"""Control from measurements: output feedback (an observer on the displacements)
beside state feedback, and the adaptive LQR against the fixed printed K1 and an
oracle, with its forgetting factor and weights tuned by gradient descent. Each
study returns a typed result; `to_json()` gives its section of ``report.json``."""

import dataclasses
import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

import jaxcmsd as jc
from jaxcmsd.systems import CMSDParams, Disturbed, SampledDisturbance, Switched

from ._constants import (
    ADAPTIVE_CHANGES,
    ADAPTIVE_DISTURBANCE_STD,
    ADAPTIVE_HORIZON_S,
    ADAPTIVE_LAW,
    ADAPTIVE_T_CHANGE,
    ADAPTIVE_X0_EXTENT,
    CONTROL_CONVENTION,
    K1,
    OBSERVER_QN,
    OUTPUT_FEEDBACK_TOL,
    OUTPUT_NOISE_STD,
    Q_PAPER,
    R_PAPER,
    TE,
    table3_matrices,
)
from ._control_studies import _gains_of, _padded, status_counts
from ._experiment import PAPER_X0

__all__ = [
    "AdaptiveRow",
    "AdaptiveStudy",
    "AdaptiveTuning",
    "OutputFeedbackStudy",
    "adaptive_study",
    "output_feedback",
]

#: The sensor of the output-feedback study: the two displacements.
MEASURED = ("x1", "x2")
_C = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])


# --- Output feedback -----------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class OutputFeedbackStudy:
    """Regions of attraction with state and with output feedback, and the paper's
    initial state run both ways.

    **Fields:** `grid` `(G,)`, `extent`, `horizon_s`, `tol` (a run is held when
    ``max |x_N| <= tol``); `rows`, one dict per design and feedback (fraction held,
    status counts); `maps` (``"<design> (<feedback>)"`` -> status `(G, G)`);
    `paper_run`, per design and feedback (keys as `maps`'s): cost, largest input,
    status and (output feedback) the RMS estimation error of each state after the
    first second.
    """

    grid: np.ndarray
    extent: float
    horizon_s: float
    tol: float
    rows: tuple
    maps: dict
    paper_run: dict

    def to_json(self) -> dict:
        return {
            "measured": list(MEASURED),
            "noise_std_m": OUTPUT_NOISE_STD,
            "observer": (
                "steady-state Kalman gain of the degree-3 model's linear part "
                f"(QN = {OBSERVER_QN} I4, RN = {OUTPUT_NOISE_STD}^2 I2), prediction by "
                "the whole degree-3 model; the estimate starts at zero"
            ),
            "grid": f"{len(self.grid)}x{len(self.grid)} over x1, x2 in "
            f"[-{self.extent}, {self.extent}] at rest",
            "horizon_s": self.horizon_s,
            "held_if_max_abs_final_state_below": self.tol,
            "rows": list(self.rows),
            "paper_x0_run": self.paper_run,
            "finding": output_feedback_finding(self),
        }


def output_feedback_finding(study: OutputFeedbackStudy) -> str:
    by = {(r["design"], r["feedback"]): r["fraction"] for r in study.rows}
    parts = []
    for design in dict.fromkeys(r["design"] for r in study.rows):
        s, o = by[(design, "state")], by[(design, "output")]
        parts.append(f"{design}: {100 * s:.1f} % with the state, {100 * o:.1f} % "
                     "from the measured displacements")  # fmt: skip
    return "Fractions of the grid held: " + "; ".join(parts) + "."


def output_feedback(designs: dict, observer_model, n_grid: int, extent: float,
                    n_steps: int, dtype, seed: int) -> OutputFeedbackStudy:  # fmt: skip
    """Each design with the true state and with an observer on x1, x2 (1 cm noise):
    the region of attraction over ``(x1, 0, x2, 0)`` and the run from the paper's
    initial state (for every design)."""
    plant = CMSDParams.paper(CONTROL_CONVENTION).astype(dtype)
    integrator = jc.Integrator.fixed_step()
    c = jnp.asarray(_C, dtype)
    observer = jc.KalmanObserver.design(
        observer_model, c, OBSERVER_QN * jnp.eye(4, dtype=dtype),
        OUTPUT_NOISE_STD**2 * jnp.eye(2, dtype=dtype),
    )  # fmt: skip
    sensor = jc.LinearSensor(c, OUTPUT_NOISE_STD, jax.random.key(seed))
    degree = max(len(_gains_of(x)) for x in designs.values())
    grid, maps, rows = None, {}, []
    paper_run = {}
    x0 = jnp.asarray(PAPER_X0, dtype)
    for name, ctrl in designs.items():
        law = _padded(ctrl, degree)
        for feedback, loop in (
            ("state", law),
            ("output", jc.OutputFeedback(law, observer, sensor)),
        ):
            roa = jc.region_of_attraction(
                loop, plant, n_steps, extent=extent, n_grid=n_grid, coords=(0, 2),
                dt=TE, tol=OUTPUT_FEEDBACK_TOL, chunk_size=n_grid**2,
                integrator=integrator,
            )  # fmt: skip
            grid = np.asarray(roa.grid)
            s = np.asarray(roa.status)
            maps[f"{name} ({feedback})"] = s
            rows.append({
                "design": name,
                "feedback": feedback,
                "fraction": float((s == jc.SUCCESS).mean()),
                "counts": status_counts(s),
            })  # fmt: skip
            r = jc.rollout_plant(
                plant, loop, x0, n_steps, TE, tol=OUTPUT_FEEDBACK_TOL,
                integrator=integrator,
            )  # fmt: skip
            run = {
                "status": jc.status_name(int(r.status)),
                "cost": float(r.cost),
                "max_abs_u": float(jnp.max(jnp.abs(r.inputs))),
            }
            if feedback == "output":
                skip = int(round(1.0 / TE))
                err = r.records[skip:] - r.states[skip:-1]
                run["estimate_rms_after_1s"] = dict(zip(
                    ("x1", "Ω1", "x2", "Ω2"),
                    np.sqrt(np.mean(np.asarray(err) ** 2, axis=0)).tolist(),
                ))  # fmt: skip
            paper_run[f"{name} ({feedback})"] = run
    return OutputFeedbackStudy(grid, extent, n_steps * TE, OUTPUT_FEEDBACK_TOL,
                               tuple(rows), maps, paper_run)  # fmt: skip


# --- Adaptive LQR ---------------------------------------------------------------------


def _batched(plant, size: int):
    """One plant as a per-scenario batch of `size` equal ones (copied by NumPy: with
    JAX every batch size compiled a broadcast per parameter shape)."""
    return jax.tree.map(
        lambda p: jnp.asarray(np.broadcast_to(np.asarray(p), (size, *p.shape)))
        if eqx.is_inexact_array(p) else p, plant,
    )  # fmt: skip


def _changed(before, change: str):
    field, factor = ADAPTIVE_CHANGES[change]
    return jc.replace_params(before, {field: factor * jc.get_param(before, field)})


#: The rows of every scenario draw (`_draws`); a set of fewer scenarios takes the
#: first rows. Under JAX's default random-number mode (``jax_threefry_partitionable``)
#: a row's values do not depend on how many rows are drawn, so one compiled
#: program gives every set what a draw of its own size would (bit for bit); in the
#: other mode the sets are still independent draws, only different ones.
_DRAW_ROWS = 512


@functools.partial(jax.jit, static_argnums=(1, 2, 3))
def _draws(key, rows: int, n_steps: int, dtype):
    """Initial states uniform in ``+-ADAPTIVE_X0_EXTENT`` `(rows, 4)` and unit white
    noise `(rows, n_steps, 2)`, from `key`."""
    k_x0, k_w = jax.random.split(key)
    x0s = jax.random.uniform(k_x0, (rows, 4), dtype, -ADAPTIVE_X0_EXTENT,
                             ADAPTIVE_X0_EXTENT)  # fmt: skip
    return x0s, jax.random.normal(k_w, (rows, n_steps, 2), dtype)


def _scenarios(changes, key, n_steps: int, dtype) -> jc.Scenarios:
    """One scenario per entry of `changes` (a change's name each): random initial
    state, white process noise, the plant changing at ``ADAPTIVE_T_CHANGE``."""
    size = len(changes)
    before = CMSDParams.paper(CONTROL_CONVENTION).astype(dtype)
    # Each change's plant once, then one row per scenario (by NumPy: a `jnp.stack`
    # of one plant per scenario was a program of `size` operands to compile).
    names = list(dict.fromkeys(changes))
    rows = np.array([names.index(c) for c in changes])
    afters = [_changed(before, c) for c in names]
    after = jax.tree.map(
        lambda *p: jnp.asarray(np.stack([np.asarray(q) for q in p])[rows]), *afters
    )
    x0s, w = _draws(key, max(size, _DRAW_ROWS), n_steps, jnp.dtype(dtype))
    x0s = jnp.asarray(np.asarray(x0s)[:size])
    w = jnp.asarray(ADAPTIVE_DISTURBANCE_STD * np.asarray(w)[:size])
    one = Disturbed(
        Switched(before, afters[0], jnp.asarray(ADAPTIVE_T_CHANGE, dtype)),
        SampledDisturbance(w[0], jnp.asarray(TE, dtype)),
    )
    # The batch: every parameter with a leading axis, the changed plants and the
    # noise of each scenario in place.
    plant = eqx.tree_at(
        lambda p: (p.system.after, p.disturbance.values), _batched(one, size),
        (after, w),
    )  # fmt: skip
    return jc.Scenarios(x0s, plant, per_scenario_plant=True)


def _true_gain(plant, dtype):
    a, b = plant.discretise(TE, dtype=dtype)
    k, _, _ = jc.dlqr(a, b, jnp.asarray(Q_PAPER, dtype), jnp.asarray(R_PAPER, dtype))
    return k


def _adaptive_law(dtype, key, forgetting=None, q=None, r=None, dither=None):
    a1, _, b0 = (jnp.asarray(m, dtype) for m in table3_matrices(3000))
    law = dict(ADAPTIVE_LAW)
    for name, value in (("forgetting", forgetting), ("dither", dither)):
        if value is not None:
            law[name] = value
    return jc.AdaptiveLQR.from_model(
        a1, b0, jnp.asarray(K1, dtype),
        jnp.asarray(Q_PAPER, dtype) if q is None else q,
        jnp.asarray(R_PAPER, dtype) if r is None else r,
        key=key, **law,
    )  # fmt: skip


@dataclasses.dataclass(frozen=True)
class AdaptiveRow:
    """One controller on one change, over its scenarios: mean cost over the whole
    horizon and after the change, the largest input (over every run, and the mean of
    each run's), the status counts, and (adaptive only) the final gain's distance to
    the oracle's (max-abs, mean over runs) and the mean numbers of rejected
    redesigns and frozen updates per run."""

    change: str
    controller: str
    mean_cost: float
    mean_cost_after_change: float
    max_abs_u: float
    mean_max_abs_u: float
    counts: dict
    final_gain_error: float | None
    rejected_redesigns: float | None = None
    frozen_updates: float | None = None

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class AdaptiveTuning:
    """The adaptive law's forgetting factor and design weights tuned by Adam on
    training scenarios, judged on held-out ones, for each seed."""

    iterations: int
    n_train: int
    n_test: int
    learning_rate: float
    seeds: tuple  # one dict per seed

    def to_json(self) -> dict:
        base = np.array([s["held_out_baseline"] for s in self.seeds])
        tuned = np.array([s["held_out_tuned"] for s in self.seeds])
        return {
            "parameters": "forgetting factor (as log(1 - lam)), log dither, log diag "
            "Q, log diag R of the design",
            "objective": "mean cost after the change (Q = I4, R = 0.01 I2), both "
            "changes alternating",
            "optimizer": f"optax.adam({self.learning_rate})",
            "iterations": self.iterations,
            "n_train": self.n_train,
            "n_test": self.n_test,
            "seeds": list(self.seeds),
            "held_out_baseline_mean": float(base.mean()),
            "held_out_tuned_mean": float(tuned.mean()),
            "held_out_change_percent": (100 * (tuned / base - 1)).tolist(),
        }


@dataclasses.dataclass(frozen=True)
class AdaptiveStudy:
    """The adaptive-vs-fixed comparison and the tuning. `example` holds one
    scenario's gains over time per change (adaptive, oracle), for the figure."""

    n_scenarios: int
    rows: tuple
    tuning: AdaptiveTuning | None
    example: dict

    def to_json(self) -> dict:
        return {
            "scenario": (
                f"Table III plant; at t = {ADAPTIVE_T_CHANGE} s the change named in "
                f"each row; white process noise held per sample, std "
                f"{ADAPTIVE_DISTURBANCE_STD} N on each force; initial states uniform "
                f"in +-{ADAPTIVE_X0_EXTENT} on every coordinate; {ADAPTIVE_HORIZON_S} "
                f"s; {self.n_scenarios} scenarios per change, vmapped"
            ),
            "controllers": {
                "fixed": "the printed K1 throughout",
                "oracle": "DLQR of the true plant's linearisation, redesigned at the "
                "change",
                "adaptive": "jaxcmsd.AdaptiveLQR from the printed Table III model and "
                f"K1: {ADAPTIVE_LAW}",
            },
            "cost": "sum over the samples of x^T Q x + u^T R u, Q = I4, R = 0.01 I2; "
            "after_change from the change's sample on",
            "rows": [r.to_json() for r in self.rows],
            "tuning": None if self.tuning is None else self.tuning.to_json(),
            "finding": adaptive_finding(self),
        }


def adaptive_finding(study: AdaptiveStudy) -> str:
    by = {(r.change, r.controller): r for r in study.rows}
    parts = []
    for change in ADAPTIVE_CHANGES:
        f, o, a = (by[(change, c)] for c in ("fixed", "oracle", "adaptive"))
        parts.append(
            f"{change}: cost after the change {f.mean_cost_after_change:.4g} (fixed "
            f"K1), {o.mean_cost_after_change:.4g} (oracle), "
            f"{a.mean_cost_after_change:.4g} (adaptive, "
            f"{100 * (a.mean_cost_after_change / f.mean_cost_after_change - 1):+.1f} "
            "% against fixed)"
        )
    return "; ".join(parts) + "."


def _post_change_cost(r, k_change, dtype):
    q, rr = jnp.asarray(Q_PAPER, dtype), jnp.asarray(R_PAPER, dtype)
    x, u = r.states[:, k_change:-1], r.inputs[:, k_change:]
    return jnp.einsum("bki,ij,bkj->b", x, q, x) + jnp.einsum("bki,ij,bkj->b", u, rr, u)


def adaptive_study(n_scenarios: int, dtype, seed: int, *, tune_iterations: int = 10,
                   tune_train: int = 16, tune_test: int = 64,
                   tune_seeds: int = 2) -> AdaptiveStudy:  # fmt: skip
    """Fixed K1, oracle and adaptive LQR over `n_scenarios` scenarios of each change;
    then the tuning of the adaptive law (`tune_iterations = 0`: none)."""
    n_steps = int(round(ADAPTIVE_HORIZON_S / TE))
    k_change = int(round(ADAPTIVE_T_CHANGE / TE))
    integrator = jc.Integrator.fixed_step()
    before = CMSDParams.paper(CONTROL_CONVENTION).astype(dtype)
    key = jax.random.key(seed)
    law = _adaptive_law(dtype, jax.random.fold_in(key, 1))
    rows, example = [], {}
    for i, change in enumerate(ADAPTIVE_CHANGES):
        sc = _scenarios([change] * n_scenarios, jax.random.fold_in(key, 10 + i),
                        n_steps, dtype)  # fmt: skip
        k_after = _true_gain(_changed(before, change), dtype)
        oracle = jc.ScheduledController(
            jc.LinearController(_true_gain(before, dtype)),
            jc.LinearController(k_after), k_change, 4, 2,
        )  # fmt: skip
        printed = jc.LinearController(jnp.asarray(K1, dtype))
        controllers = {
            # The fixed law as a schedule that never changes: the oracle's program
            # serves it (one compile less).
            "fixed": jc.ScheduledController(printed, printed, k_change, 4, 2),
            "oracle": oracle,
            "adaptive": law,
        }
        for name, ctrl in controllers.items():
            r = jc.closed_loop_runs(ctrl, sc, n_steps, dt=TE, tol=OUTPUT_FEEDBACK_TOL,
                                    integrator=integrator)  # fmt: skip
            u_max = jnp.max(jnp.abs(r.inputs), axis=(1, 2))
            gain_error = rejected = frozen = None
            if name == "adaptive":
                rejected = float(jnp.mean(r.controller_state.rejected))
                frozen = float(jnp.mean(r.controller_state.frozen))
                err = jnp.max(jnp.abs(r.records[:, -1] - k_after), axis=(1, 2))
                gain_error = float(jnp.mean(err))
                example[change] = {
                    "adaptive": np.asarray(r.records[0]),
                    "oracle_after": np.asarray(k_after),
                    "oracle_before": np.asarray(_true_gain(before, dtype)),
                }
            rows.append(AdaptiveRow(
                change=change,
                controller=name,
                mean_cost=float(jnp.mean(r.cost)),
                mean_cost_after_change=float(jnp.mean(_post_change_cost(r, k_change,
                                                                        dtype))),
                max_abs_u=float(jnp.max(u_max)),
                mean_max_abs_u=float(jnp.mean(u_max)),
                counts=status_counts(r.status),
                final_gain_error=gain_error,
                rejected_redesigns=rejected,
                frozen_updates=frozen,
            ))  # fmt: skip
            del r
    tuning = None
    if tune_iterations > 0:
        tuning = tune_adaptive(dtype, seed, iterations=tune_iterations,
                               n_train=tune_train, n_test=tune_test,
                               seeds=tune_seeds)  # fmt: skip
    return AdaptiveStudy(n_scenarios, tuple(rows), tuning, example)


def _mixed(n: int, key, n_steps: int, dtype) -> jc.Scenarios:
    names = list(ADAPTIVE_CHANGES)
    return _scenarios([names[i % len(names)] for i in range(n)], key, n_steps, dtype)


def _tuned_law(p):
    dtype = p["log_q"].dtype
    # lam = 1 - exp(s), kept >= 0.5 (a step of Adam may not leave (0, 1]).
    lam = 1 - jnp.exp(jnp.minimum(p["log_1m_lam"], jnp.log(0.5)))
    return _adaptive_law(
        dtype, jax.random.key(7), forgetting=lam,
        q=jnp.diag(jnp.exp(p["log_q"])), r=jnp.diag(jnp.exp(p["log_r"])),
        dither=jnp.exp(p["log_dither"]),
    )  # fmt: skip


#: One Tsit5 step per sample, its stages unrolled (the default of a fixed step),
#: which forward mode differentiates: the tuning takes its gradient forwards.
_TUNING_INTEGRATOR = jc.Integrator.fixed_step()


def _tuning_objective(p, sc):
    """The mean cost after the change over the scenarios `sc` (a failed run counts
    1e4, with a zero gradient)."""
    dtype = p["log_q"].dtype
    n_steps = sc.plant.disturbance.values.shape[1]
    r = jc.closed_loop_runs(_tuned_law(p), sc, n_steps, dt=TE, tol=OUTPUT_FEEDBACK_TOL,
                            integrator=_TUNING_INTEGRATOR)  # fmt: skip
    k_change = int(round(ADAPTIVE_T_CHANGE / TE))
    return jc.mean_over_runs(_post_change_cost(r, k_change, dtype), r.status, 1e4)


def _value_and_jacfwd(p, sc):
    """The objective and its gradient by forward mode: 8 parameters, so one
    forward pass with 8 tangents is cheaper to compile and to run than reverse
    mode."""

    def both(p):
        value = _tuning_objective(p, sc)
        return value, value

    grad, value = jax.jacfwd(both, has_aux=True)(p)
    return value, grad


# Module-level, so that every call (every seed, every reproduction in one process)
# shares one compiled program.
_value_and_grad = eqx.filter_jit(_value_and_jacfwd)


@eqx.filter_jit
def _adam_step(optimizer, grad, state, p):
    # One compiled program for the update (eagerly, Adam's few operations on the
    # four parameters compiled one small program each, 23 in all).
    updates, state = optimizer.update(grad, state, p)
    return optax.apply_updates(p, updates), state


def initial_tuning_parameters(dtype) -> dict:
    """The adaptive law of `ADAPTIVE_LAW` with the paper's weights, as the tuned
    parameters: ``log(1 - lam)``, ``log dither``, ``log diag Q``, ``log diag R``."""
    return {
        "log_1m_lam": jnp.log(jnp.asarray(1 - ADAPTIVE_LAW["forgetting"], dtype)),
        "log_dither": jnp.log(jnp.asarray(ADAPTIVE_LAW["dither"], dtype)),
        "log_q": jnp.log(jnp.diag(jnp.asarray(Q_PAPER, dtype))),
        "log_r": jnp.log(jnp.diag(jnp.asarray(R_PAPER, dtype))),
    }


def tune_adaptive(
    dtype, seed: int, *, iterations: int, n_train: int, n_test: int, seeds: int,
    learning_rate: float = 0.1,
) -> AdaptiveTuning:  # fmt: skip
    """Adam on the adaptive law's forgetting factor, dither and design weights
    (`initial_tuning_parameters`), by gradients through the whole loop (RLS, Newton
    DARE, plant; forward mode), minimising the mean cost after the change on
    `n_train` scenarios (both changes alternating); judged on `n_test` held-out
    ones, for `seeds` training sets.
    """
    n_steps = int(round(ADAPTIVE_HORIZON_S / TE))
    p0 = initial_tuning_parameters(dtype)
    optimizer = optax.adam(learning_rate)
    # The held-out set is judged in blocks of the training set's size, through the
    # same compiled program (a second program would cost more to compile than the
    # blocks' gradients to run); `n_test` is rounded up to whole blocks.
    blocks = -(-n_test // n_train)
    n_test = blocks * n_train

    def held_out(p, test):
        return float(np.mean([
            _value_and_grad(p, test[j * n_train:(j + 1) * n_train])[0]
            for j in range(blocks)
        ]))  # fmt: skip

    results = []
    for s in range(seeds):
        key = jax.random.key(1000 + seed + s)
        train = _mixed(n_train, jax.random.fold_in(key, 0), n_steps, dtype)
        test = _mixed(n_test, jax.random.fold_in(key, 1), n_steps, dtype)
        p, state = p0, optimizer.init(p0)
        history = []
        for _ in range(iterations):
            value, grad = _value_and_grad(p, train)
            history.append(float(value))
            p, state = _adam_step(optimizer, grad, state, p)
        results.append({
            "seed": s,
            "train_history": history,
            "forgetting": float(_tuned_law(p).forgetting),
            "dither": float(jnp.exp(p["log_dither"])),
            "Q_diag": np.exp(np.asarray(p["log_q"])).tolist(),
            "R_diag": np.exp(np.asarray(p["log_r"])).tolist(),
            "held_out_baseline": held_out(p0, test),
            "held_out_tuned": held_out(p, test),
        })  # fmt: skip
    return AdaptiveTuning(iterations, n_train, n_test, learning_rate, tuple(results))
