"""The tuning comparison of `jaxcmsd reproduce`: the paper's hand-picked weights
(``Q = I4``, ``R = 0.01 I2``, ERRATA note 5) against ``Q``, ``R`` tuned by
`jaxcmsd.tune_qr`, on held-out initial states, for three objectives:

- ``quadratic``: ``sum_k X_k^T X_k + 0.01 U_k^T U_k``, the cost LQR minimises on its
  own linear model (so little to gain: a reasoned check, not a target);
- ``settling``: ``sum_k t_k X_k^T X_k + 0.01 U_k^T U_k``, a settling-time proxy;
- ``robust settling``: the same over plants with masses and linear stiffnesses
  drawn within +-20 % of nominal (a plant per initial state).

Every run: inputs saturated at ``|u_i| <= 5``, initial displacements uniform in
``+-2 m`` at rest, a 10 s horizon, the Table III plant (ERRATA note 4), the design
``K_1 + K_2`` (eq. (18), (20)) on the paper's structure identified from a multisine,
diagonal weights, Adam. Each seed draws new training and held-out sets.
"""

import jax
import jax.numpy as jnp
import numpy as np
import optax

from . import paper
from ._controllers import PolynomialController
from ._design import LQRDesign
from ._objectives import failed, quadratic_cost, settling_cost
from ._plant import CMSDParams
from ._scenarios import Scenarios, sample_initial_states, sample_params
from ._tuning import _held_out, _run_statics, tune_qr
from ._weights import DiagonalWeights

U_MAX = 5.0
EXTENT = 2.0
HORIZON_S = 10.0
CONVENTION = "table3"


def _objectives(dt):
    return (
        ("quadratic", quadratic_cost(dt), 0.0),
        ("settling", settling_cost(dt), 0.0),
        ("robust settling (+-20 % masses and stiffnesses)", settling_cost(dt), 0.2),
    )


def _scenarios(key, n, spread, dtype):
    kx, kp = jax.random.split(key)
    # Always one plant per scenario (spread 0: all nominal), so that the three
    # objectives share one compiled tuning step.
    plants = sample_params(kp, n, CMSDParams.paper(CONVENTION).astype(dtype), spread)
    return Scenarios(sample_initial_states(kx, n, EXTENT, dtype), plants)


def _held_out_value(design, weights, objective, scenarios, n_steps, *, k1_only=False):
    # `tune_qr`'s held-out program with its settings: the 45 test evaluations of a
    # reproduce reuse what the tuning runs compiled. K1 alone is passed as (K1, 0),
    # the same pytree as K1 + K2, and gives the same inputs exactly.
    controller, _ = design.from_weights(weights)
    if k1_only:
        k1, k2 = controller.gains
        controller = PolynomialController((k1, jnp.zeros_like(k2)), controller.u_max)
    statics = _run_statics(n_steps, paper.TE)
    value, status, first = _held_out(controller, objective, scenarios, *statics)
    return float(value), status, first


def tuning_comparison(
    model,
    *,
    n_train: int,
    n_test: int,
    iterations: int,
    seeds: int,
    learning_rate: float,
    dtype,
    seed: int = 0,
):
    """Run the three comparisons; return `(rows, figure_data)`: the report's
    ``tuning`` list and what the figures need (loss histories and the held-out
    trajectories of seed 0)."""
    n_steps = int(round(HORIZON_S / paper.TE))
    design = LQRDesign(model, 2, u_max=U_MAX)
    start = DiagonalWeights.paper(dtype=dtype)
    rows, histories, trajectories = [], {}, {}
    optimizer = optax.adam(learning_rate)  # one object: one compiled update
    for index, (name, objective, spread) in enumerate(_objectives(paper.TE)):
        per_seed = []
        for s in range(seeds):
            key = jax.random.fold_in(jax.random.key(seed), 1000 * index + s)
            k_train, k_val, k_test = jax.random.split(key, 3)
            train = _scenarios(k_train, n_train, spread, dtype)
            # The best iterate is chosen on a validation set and judged on a test set
            # it never saw, so the reported improvement carries no selection bias.
            validation = _scenarios(k_val, n_test, spread, dtype)
            test = _scenarios(k_test, n_test, spread, dtype)
            result = tune_qr(
                design, objective, start, optimizer, train, validation,
                n_steps=n_steps, dt=paper.TE, iterations=iterations, progress=False,
            )  # fmt: skip
            baseline_k1, _, _ = _held_out_value(design, start, objective, test,
                                                n_steps, k1_only=True)  # fmt: skip
            baseline, base_status, base_first = _held_out_value(
                design, start, objective, test, n_steps)  # fmt: skip
            tuned, tuned_status, tuned_first = _held_out_value(
                design, result.weights, objective, test, n_steps)  # fmt: skip
            per_seed.append(
                {
                    "seed": s,
                    "baseline_k1": baseline_k1,
                    "baseline": baseline,
                    "tuned": tuned,
                    "improvement_pct": 100 * (baseline - tuned) / baseline,
                    "validation_improvement_pct": 100
                    * (1 - result.best_loss / result.history.test_loss[0]),
                    "best_iteration": result.best_iteration,
                    "stop_reason": result.stop_reason,
                    "failed_baseline": int(np.sum(failed(base_status))),
                    "failed_tuned": int(np.sum(failed(tuned_status))),
                    "Q_diag": np.diag(result.Q).tolist(),
                    "R_diag": np.diag(result.R).tolist(),
                }
            )
            if s == 0:
                histories[name] = result.history
                if spread == 0.0 and "settling" in name:
                    trajectories = {
                        "paper Q, R (K1 + K2)": base_first,
                        "tuned Q, R (K1 + K2)": tuned_first,
                    }
        imp = np.array([r["improvement_pct"] for r in per_seed])
        rows.append(
            {
                "objective": name,
                "baseline": float(np.mean([r["baseline"] for r in per_seed])),
                "tuned": float(np.mean([r["tuned"] for r in per_seed])),
                "improvement_pct": float(imp.mean()),
                "spread_pct": float(imp.std(ddof=1)) if seeds > 1 else 0.0,
                "improvement_pct_range": [float(imp.min()), float(imp.max())],
                "baseline_k1": float(np.mean([r["baseline_k1"] for r in per_seed])),
                "seeds": per_seed,
            }
        )
    setup = {
        "convention": CONVENTION,
        "design": "K1 + K2 (eq. (18), (20)) on the paper structure identified from a "
        "multisine; baseline_k1 is K1 alone with the paper's Q, R",
        "baseline": "Q = I4, R = 0.01 I2 (ERRATA note 5)",
        "parametrisation": "diagonal, log-weights",
        "optimizer": f"adam({learning_rate})",
        "iterations": iterations,
        "n_train": n_train,
        "n_test": n_test,
        "seeds": seeds,
        "horizon_s": HORIZON_S,
        "u_max": U_MAX,
        "initial_states": f"(x1, 0, x2, 0), x1, x2 uniform in +-{EXTENT} m",
        "values": "test-set means over seeds; a failed run (escaped) counts 1e4",
        "spread_pct": "sample standard deviation of improvement_pct over seeds",
        "selection": "tuned = the iterate with the lowest value on a validation set "
        "(best so far), evaluated on a separate test set of the same size",
    }
    return rows, setup, {"histories": histories, "trajectories": trajectories}


def tuning_finding(rows) -> str:
    """The account of the measured improvements, in words."""
    by = {r["objective"]: r for r in rows}
    q, s = by.get("quadratic"), by.get("settling")
    text = []
    if q:
        text.append(
            f"Quadratic cost: tuning improves it by {q['improvement_pct']:.2f} +- "
            f"{q['spread_pct']:.2f} % on test states. This is expected to be "
            "small: with Q = I, R = 0.01 I the DLQR gain already minimises exactly "
            "this cost for the linear part of the model, so tuning can only "
            "correct for what the linear design does not see (saturation at 5 N, "
            "the softening springs at +-2 m, the model's errors). "
        )
    if s:
        text.append(
            f"Settling proxy: {s['baseline']:.1f} -> {s['tuned']:.1f}, "
            f"{s['improvement_pct']:.1f} +- {s['spread_pct']:.1f} %: here the paper's "
            "weights are not optimal, and the gradient finds weights that penalise "
            "the states more against the inputs. "
        )
    return "".join(text).strip()
