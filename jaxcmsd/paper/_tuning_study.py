"""The tuning comparison of the reproduction: the paper's hand-picked weights
(``Q = I4``, ``R = 0.01 I2``, docs/ERRATA.md, note 5) against ``Q``, ``R`` tuned by
`jaxcmsd.tune_qr`, on held-out initial states, for three objectives:

- ``quadratic``: ``sum_k X_k^T X_k + 0.01 U_k^T U_k``, the cost LQR minimises on its
  own linear model (so little to gain: a reasoned check, not a target);
- ``settling``: ``sum_k t_k X_k^T X_k + 0.01 U_k^T U_k``, a settling-time proxy;
- ``robust settling``: the same over plants with masses and linear stiffnesses
  drawn within +-20 % of nominal (a plant per initial state).

Every run: inputs saturated at ``|u_i| <= 5``, initial displacements uniform in
``+-2 m`` at rest, a 10 s horizon, the Table III plant (docs/ERRATA.md, note 4), the
design ``K_1 + K_2`` (eq. (18), (20)) on the paper's structure identified from a
multisine, diagonal weights, Adam. Each seed draws new training and held-out sets.
The numbers are those of `jaxcmsd.paper`'s constants (`TUNING_U_MAX`, ...).
"""

import dataclasses
from collections.abc import Iterable
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.typing import DTypeLike

import jaxcmsd as jc
from jaxcmsd.systems import CMSDParams

from ._constants import (
    CONTROL_CONVENTION,
    PERTURBED_FIELDS,
    TE,
    THIRD_ORDER_STEP,
    TUNING_EXTENT,
    TUNING_HORIZON_S,
    TUNING_SPREAD,
    TUNING_U_MAX,
)

__all__ = [
    "ObjectiveComparison",
    "SeedResult",
    "TuningComparison",
    "TuningSetup",
    "tuning_comparison",
    "tuning_finding",
]

#: How every closed loop of the study is integrated (see `THIRD_ORDER_STEP`).
_INTEGRATOR = THIRD_ORDER_STEP


def _objectives(dt):
    return (
        ("quadratic", jc.quadratic_cost(dt), 0.0),
        ("settling", jc.settling_cost(dt), 0.0),
        ("robust settling (+-20 % masses and stiffnesses)", jc.settling_cost(dt),
         TUNING_SPREAD),
    )  # fmt: skip


def _scenarios(key, n, spread, dtype) -> jc.Scenarios:
    kx, kp = jax.random.split(key)
    # Always one plant per scenario (spread 0: all nominal), so that the three
    # objectives share one compiled tuning step.
    nominal = CMSDParams.paper(CONTROL_CONVENTION).astype(dtype)
    plants = jc.sample_params(kp, n, nominal, spread, fields=PERTURBED_FIELDS)
    return jc.Scenarios(jc.sample_initial_states(kx, n, TUNING_EXTENT, dtype), plants)


def _held_out_value(design, weights, objective, scenarios, n_steps, *, k1_only=False):
    # `tune_qr`'s held-out program with its settings: the 45 test evaluations of a
    # reproduce reuse what the tuning runs compiled. K1 alone is passed as (K1, 0),
    # the same pytree as K1 + K2 (the design's status included), and gives the same
    # inputs exactly.
    controller, _ = design.from_weights(weights)
    if k1_only:
        k1, k2 = controller.gains
        controller = jc.PolynomialController(
            (k1, jnp.zeros_like(k2)), controller.u_max, controller.status
        )
    value, status, first = jc.evaluate_controller(
        controller, objective, scenarios, n_steps=n_steps, dt=TE,
        integrator=_INTEGRATOR,
    )  # fmt: skip
    return float(value), status, first


@dataclasses.dataclass(frozen=True)
class SeedResult:
    """One seed of one objective: the test-set values of K1 alone and of K1 + K2
    with the paper's weights (`baseline_k1`, `baseline`) and with the tuned ones
    (`tuned`), the improvement on the test and on the validation set (%), where
    and why the tuning stopped, the failed runs, and the tuned diagonals."""

    seed: int
    baseline_k1: float
    baseline: float
    tuned: float
    improvement_pct: float
    validation_improvement_pct: float
    best_iteration: int
    stop_reason: str
    failed_baseline: int
    failed_tuned: int
    q_diag: tuple[float, ...]
    r_diag: tuple[float, ...]

    def to_json(self) -> dict:
        """This result as plain Python values (dicts, lists, numbers), ready for
        `json.dump`."""
        return {
            "seed": self.seed,
            "baseline_k1": self.baseline_k1,
            "baseline": self.baseline,
            "tuned": self.tuned,
            "improvement_pct": self.improvement_pct,
            "validation_improvement_pct": self.validation_improvement_pct,
            "best_iteration": self.best_iteration,
            "stop_reason": self.stop_reason,
            "failed_baseline": self.failed_baseline,
            "failed_tuned": self.failed_tuned,
            "Q_diag": list(self.q_diag),
            "R_diag": list(self.r_diag),
        }


@dataclasses.dataclass(frozen=True)
class ObjectiveComparison:
    """One objective over the seeds: the means of the test-set values, the mean
    improvement (%), its sample standard deviation (`spread_pct`) and range, and
    every seed."""

    objective: str
    baseline: float
    tuned: float
    improvement_pct: float
    spread_pct: float
    improvement_pct_range: tuple[float, float]
    baseline_k1: float
    seeds: tuple[SeedResult, ...]

    @classmethod
    def of(cls, objective: str, per_seed: list[SeedResult]) -> "ObjectiveComparison":
        """The comparison of `objective` over its seeds' results."""
        imp = np.array([r.improvement_pct for r in per_seed])
        return cls(
            objective=objective,
            baseline=float(np.mean([r.baseline for r in per_seed])),
            tuned=float(np.mean([r.tuned for r in per_seed])),
            improvement_pct=float(imp.mean()),
            spread_pct=float(imp.std(ddof=1)) if len(per_seed) > 1 else 0.0,
            improvement_pct_range=(float(imp.min()), float(imp.max())),
            baseline_k1=float(np.mean([r.baseline_k1 for r in per_seed])),
            seeds=tuple(per_seed),
        )

    def to_json(self) -> dict:
        """This result as plain Python values (dicts, lists, numbers), ready for
        `json.dump`."""
        return {
            "objective": self.objective,
            "baseline": self.baseline,
            "tuned": self.tuned,
            "improvement_pct": self.improvement_pct,
            "spread_pct": self.spread_pct,
            "improvement_pct_range": list(self.improvement_pct_range),
            "baseline_k1": self.baseline_k1,
            "seeds": [s.to_json() for s in self.seeds],
        }


@dataclasses.dataclass(frozen=True)
class TuningSetup:
    """The settings of the tuning comparison (the rest are the constants
    `CONTROL_CONVENTION`, `TUNING_HORIZON_S`, `TUNING_U_MAX`, `TUNING_EXTENT`)."""

    learning_rate: float
    iterations: int
    n_train: int
    n_test: int
    seeds: int

    convention: ClassVar[str] = CONTROL_CONVENTION
    horizon_s: ClassVar[float] = TUNING_HORIZON_S
    u_max: ClassVar[float] = TUNING_U_MAX
    extent: ClassVar[float] = TUNING_EXTENT

    def to_json(self) -> dict:
        """This result as plain Python values (dicts, lists, numbers), ready for
        `json.dump`."""
        return {
            "convention": self.convention,
            "design": "K1 + K2 (eq. (18), (20)) on the paper structure identified "
            "from a multisine; baseline_k1 is K1 alone with the paper's Q, R",
            "baseline": "Q = I4, R = 0.01 I2 (ERRATA note 5)",
            "parametrisation": "diagonal, log-weights",
            "optimizer": f"adam({self.learning_rate})",
            "iterations": self.iterations,
            "n_train": self.n_train,
            "n_test": self.n_test,
            "seeds": self.seeds,
            "horizon_s": self.horizon_s,
            "u_max": self.u_max,
            "initial_states": f"(x1, 0, x2, 0), x1, x2 uniform in +-{self.extent} m",
            "values": "test-set means over seeds; a failed run (escaped) counts 1e4",
            "spread_pct": "sample standard deviation of improvement_pct over seeds",
            "selection": "tuned = the iterate with the lowest value on a validation "
            "set (best so far), evaluated on a separate test set of the same size",
        }


@dataclasses.dataclass(frozen=True)
class TuningComparison:
    """The three comparisons: `setup`, `objectives` (one `ObjectiveComparison`
    each), and what the figures need: `histories` (objective -> the
    `jaxcmsd.TuningHistory` of seed 0) and `trajectories` (label -> the first
    held-out `jaxcmsd.Rollout` of the settling objective, seed 0, paper and tuned
    weights)."""

    setup: TuningSetup
    objectives: tuple[ObjectiveComparison, ...]
    histories: dict[str, jc.TuningHistory] = dataclasses.field(repr=False)
    trajectories: dict[str, jc.Rollout] = dataclasses.field(repr=False)

    @property
    def finding(self) -> str:
        """The account of the measured improvements, in words (`tuning_finding`)."""
        return tuning_finding(self.objectives)


def tuning_comparison(
    model: jc.PolynomialModel,
    *,
    n_train: int,
    n_test: int,
    iterations: int,
    seeds: int,
    learning_rate: float,
    dtype: DTypeLike,
    seed: int = 0,
) -> TuningComparison:
    """Run the three comparisons on `model` (the paper's structure identified from a
    multisine)."""
    n_steps = int(round(TUNING_HORIZON_S / TE))
    design = jc.LQRDesign(model, 2, u_max=TUNING_U_MAX)
    start = jc.DiagonalWeights.paper(dtype=dtype)
    objectives, histories, trajectories = [], {}, {}
    optimizer = optax.adam(learning_rate)  # one object: one compiled update
    for index, (name, objective, spread) in enumerate(_objectives(TE)):
        per_seed = []
        for s in range(seeds):
            key = jax.random.fold_in(jax.random.key(seed), 1000 * index + s)
            k_train, k_val, k_test = jax.random.split(key, 3)
            train = _scenarios(k_train, n_train, spread, dtype)
            # The best iterate is chosen on a validation set and judged on a test set
            # it never saw, so the reported improvement carries no selection bias.
            validation = _scenarios(k_val, n_test, spread, dtype)
            test = _scenarios(k_test, n_test, spread, dtype)
            result = jc.tune_qr(
                design, objective, start, optimizer, train, validation,
                n_steps=n_steps, dt=TE, iterations=iterations, progress=False,
                integrator=_INTEGRATOR,
            )  # fmt: skip
            baseline_k1, _, _ = _held_out_value(design, start, objective, test,
                                                n_steps, k1_only=True)  # fmt: skip
            baseline, base_status, base_first = _held_out_value(
                design, start, objective, test, n_steps)  # fmt: skip
            tuned, tuned_status, tuned_first = _held_out_value(
                design, result.weights, objective, test, n_steps)  # fmt: skip
            per_seed.append(
                SeedResult(
                    seed=s,
                    baseline_k1=baseline_k1,
                    baseline=baseline,
                    tuned=tuned,
                    improvement_pct=100 * (baseline - tuned) / baseline,
                    validation_improvement_pct=float(
                        100 * (1 - result.best_loss / result.history.test_loss[0])
                    ),
                    best_iteration=result.best_iteration,
                    stop_reason=result.stop_reason,
                    failed_baseline=int(np.sum(jc.run_failed(base_status))),
                    failed_tuned=int(np.sum(jc.run_failed(tuned_status))),
                    q_diag=tuple(np.diag(result.Q).tolist()),
                    r_diag=tuple(np.diag(result.R).tolist()),
                )
            )
            if s == 0:
                histories[name] = result.history
                if spread == 0.0 and "settling" in name:
                    trajectories = {
                        "paper Q, R (K1 + K2)": base_first,
                        "tuned Q, R (K1 + K2)": tuned_first,
                    }
        objectives.append(ObjectiveComparison.of(name, per_seed))
    setup = TuningSetup(
        learning_rate=learning_rate,
        iterations=iterations,
        n_train=n_train,
        n_test=n_test,
        seeds=seeds,
    )
    return TuningComparison(setup, tuple(objectives), histories, trajectories)


def tuning_finding(objectives: Iterable[ObjectiveComparison]) -> str:
    """The account of the measured improvements (`ObjectiveComparison`s), in words."""
    by = {r.objective: r for r in objectives}
    q, s = by.get("quadratic"), by.get("settling")
    text = []
    if q:
        text.append(
            f"Quadratic cost: tuning improves it by {q.improvement_pct:.2f} +- "
            f"{q.spread_pct:.2f} % on test states. This is expected to be "
            "small: with Q = I, R = 0.01 I the DLQR gain already minimises exactly "
            "this cost for the linear part of the model, so tuning can only "
            "correct for what the linear design does not see (saturation at 5 N, "
            "the softening springs at +-2 m, the model's errors). "
        )
    if s:
        text.append(
            f"Settling proxy: {s.baseline:.1f} -> {s.tuned:.1f}, "
            f"{s.improvement_pct:.1f} +- {s.spread_pct:.1f} %: here the paper's "
            "weights are not optimal, and the gradient finds weights that penalise "
            "the states more against the inputs. "
        )
    return "".join(text).strip()
