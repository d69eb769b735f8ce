"""The control half of the paper for `jaxcmsd reproduce`: K1 and K2 (eq. (18), (20),
(23)), the paper's closed loop on the true plant (Figures 4-5) and the region of
attraction of K1, K1 + K2 and K1 + K2 + K3."""

import jax
import jax.numpy as jnp
import numpy as np

from . import _status as st, paper
from ._controllers import LinearController, PolynomialController
from ._experiments import PAPER_X0, run_experiment
from ._gains import closed_loop_coefficients, kronecker_gains
from ._identify import identify
from ._lqr import dlqr
from ._model import PolynomialModel
from ._plant import CMSDParams
from ._rollout import rollout_plant
from ._signals import multisine
from ._structure import Structure
from ._studies import multisine_design
from ._sweep import _plant_options

#: The weights that reproduce the printed K1 (ERRATA note 5): only Q/R = 100 matters.
Q_PAPER = np.eye(4)
R_PAPER = 0.01 * np.eye(2)
#: The plant convention of every closed loop here: the one Table III was identified
#: on (ERRATA note 4), so that the printed gains act on the plant they were made for.
CONVENTION = "table3"


def _k1(model: PolynomialModel, dtype):
    k, _, _ = dlqr(
        model.A[0], model.B[0], jnp.asarray(Q_PAPER, dtype), jnp.asarray(R_PAPER, dtype)
    )
    return k


def multisine_models(n_samples: int, dtype, convention: str = CONVENTION) -> dict:
    """The paper's structure (eq. (22)) and the degree-3 structure (unique monomials
    with B1, whose A3 holds the cubic springs), both identified on one persistently
    exciting multisine experiment on the plant of `convention`."""
    params = CMSDParams.paper(convention)
    u = multisine(jax.random.key(0), n_samples, paper.TE, dtype=dtype,
                  **multisine_design(n_samples))  # fmt: skip
    data = run_experiment(params, jnp.asarray(PAPER_X0, dtype), u, paper.TE)
    return {
        "paper_structure": identify(data, Structure.paper())[0],
        "degree3": identify(data, Structure.unique(4, 2, 3, 1))[0],
    }


def _b0_json(model: PolynomialModel) -> dict:
    b0 = np.asarray(model.B[0])
    return {
        "B0": b0.tolist(),
        "B0_condition_number": float(np.linalg.cond(b0)),
        "B0_column_ratio": (b0[:, 1] / b0[:, 0]).tolist(),
    }


def gains(experiment_model: PolynomialModel, models: dict, dtype) -> dict:
    """K1 from the printed Table III matrices and from our models; K2 and K3 by the
    corrected eq. (20).

    `experiment_model` is the paper-structure model identified on the paper's own
    experiment (B0 not identifiable, ERRATA note 7); `models` holds the
    paper-structure and degree-3 models identified on a multisine."""
    q, r = jnp.asarray(Q_PAPER, dtype), jnp.asarray(R_PAPER, dtype)
    a1, _, b0 = (jnp.asarray(m, dtype) for m in paper.table3_matrices(3000))
    k1_table3, _, e_table3 = dlqr(a1, b0, q, r)
    printed_k1 = jnp.asarray(paper.K1, dtype)
    ms_paper, cubic = models["paper_structure"], models["degree3"]
    k1_experiment = _k1(experiment_model, dtype)
    k1_ms_paper = _k1(ms_paper, dtype)
    k1_cubic = _k1(cubic, dtype)
    # "Our K2" (eq. (23) with the printed K1): on the paper's structure identified
    # from a multisine, and, to show what goes wrong, from the paper's experiment.
    k2_ours = kronecker_gains(ms_paper, printed_k1, 2)[1]
    k2_experiment = kronecker_gains(experiment_model, printed_k1, 2)[1]
    # The defining property (B0^T C_2 = 0), as a check in the report.
    coeffs = closed_loop_coefficients(ms_paper, (printed_k1, k2_ours))
    residual = float(jnp.max(jnp.abs(ms_paper.B[0].T @ coeffs[1])))
    return {
        "printed_k1": printed_k1,
        "k2_ours": k2_ours,
        "k2_experiment": k2_experiment,
        "paper_gains": kronecker_gains(ms_paper, k1_ms_paper, 2),
        "k1_cubic": k1_cubic,
        "cubic_gains": kronecker_gains(cubic, k1_cubic, 3),
        "json": {
            "Q": Q_PAPER.tolist(),
            "R": R_PAPER.tolist(),
            "paper": paper.K1.tolist(),
            "from_table3_matrices": np.asarray(k1_table3).tolist(),
            "max_abs_error_vs_paper": float(
                np.abs(np.asarray(k1_table3) - paper.K1).max()
            ),
            "closed_loop_eigenvalues_table3": _complex_json(e_table3),
            "from_our_paper_experiment_model": np.asarray(k1_experiment).tolist(),
            "from_our_multisine_paper_structure_model": np.asarray(
                k1_ms_paper
            ).tolist(),
            "from_our_degree3_model": np.asarray(k1_cubic).tolist(),
            "note": (
                "K1 = dlqr(A1, B0, Q = I4, R = 0.01 I2) on Table III (k = 3000) "
                "reproduces the printed K1 (ERRATA note 5). The paper-structure "
                "model identified on the paper's own experiment has an unidentifiable "
                "B0 (rank 13 of 19), so its K1 rests on an input matrix the experiment "
                "never measured; the other two models were identified on a multisine "
                "(Table III convention)."
            ),
        },
        "k2_json": {
            "paper": paper.K2.tolist(),
            "ours_from_printed_k1": np.asarray(k2_ours).tolist(),
            "max_abs_difference": float(np.abs(np.asarray(k2_ours) - paper.K2).max()),
            "range_of_B0_residual": residual,
            "model": "paper structure (eq. (22)) identified on a multisine",
            "multisine_model": _b0_json(ms_paper),
            "from_paper_experiment": {
                "max_abs_entry": float(np.abs(np.asarray(k2_experiment)).max()),
                **_b0_json(experiment_model),
            },
            "note": (
                "K2 by the corrected eq. (20) (ERRATA note 2) with the printed K1, on "
                "the paper's structure identified from a multisine (Table III "
                "convention). The printed K2 cannot be recomputed from Table III, "
                "whose B1 rows are garbled (ERRATA note 10); ours is checked by its "
                "defining property, the part of C_2 in the range of B0 vanishes "
                "(max |B0^T C_2| above). The same computation on the model identified "
                "from the paper's own experiment gives a K2 of order "
                "{experiment_max:.2g}: the paper's input has u2 = 0.6 u1, so RLS only "
                "measures b0_r1 + 0.6 b0_r2, its minimum-norm answer puts the columns "
                "of B0 in the ratio 0.6, B0 is nearly rank one (condition number "
                "{experiment_cond:.3g}) and B0^+ amplifies A2 into K2."
            ).format(
                experiment_max=float(np.abs(np.asarray(k2_experiment)).max()),
                experiment_cond=float(
                    np.linalg.cond(np.asarray(experiment_model.B[0]))
                ),
            ),
        },
    }


def _complex_json(e):
    e = np.asarray(e)
    return [[float(v.real), float(v.imag)] for v in e.ravel()]


def _loop_json(out) -> dict:
    inputs = np.asarray(out.inputs)
    return {
        "status": str(st.status_name(int(out.status))),
        "cost": float(out.cost),
        "max_abs_u": np.abs(inputs).max(axis=0).tolist(),
        "final_max_abs_x": float(np.abs(np.asarray(out.states[-1])).max()),
    }


def paper_loop(designs: dict, n_steps: int, dtype):
    """Each design (name -> controller) on the true plant from the paper's X0."""
    params = CMSDParams.paper(CONVENTION)
    x0 = jnp.asarray(PAPER_X0, dtype)
    degree = max(len(_gains_of(c)) for c in designs.values())
    run = jax.jit(lambda ctrl: rollout_plant(params, ctrl, x0, n_steps, paper.TE))
    runs = {name: run(_padded(ctrl, degree)) for name, ctrl in designs.items()}
    summary = {
        "convention": CONVENTION,
        "x0": list(PAPER_X0),
        "n_steps": n_steps,
        "cost": "sum_k X_k^T X_k + 0.01 U_k^T U_k, k = 0..N-1",
        "independent_check": {"cost": 55.08, "max_abs_u": [5.83, 1.51]},
        "runs": {name: _loop_json(out) for name, out in runs.items()},
    }
    return summary, runs


def region_of_attraction(
    designs: dict, n_grid: int, extent: float, n_steps: int, dtype
):
    """Which initial displacements ``(x1, 0, x2, 0)`` on an `n_grid` x `n_grid` grid
    over ``[-extent, extent]^2`` each design brings to ``max |x| <= 1e-3`` after
    `n_steps` samples on the true plant (vmapped over the grid)."""
    params = CMSDParams.paper(CONVENTION)
    g = np.linspace(-extent, extent, n_grid)
    x1, x2 = np.meshgrid(g, g, indexing="ij")
    zeros = np.zeros(x1.size)
    x0s = jnp.asarray(np.stack([x1.ravel(), zeros, x2.ravel(), zeros], 1), dtype)
    inner = (np.abs(x1.ravel()) <= 4 + 1e-9) & (np.abs(x2.ravel()) <= 4 + 1e-9)

    @jax.jit
    def statuses(ctrl):
        # The integrator of sweeps and tuning (fixed-step Tsit5, one step per sample;
        # equal to the adaptive Dopri8 to ~1e-13 at Te = 0.01, tested), ~5x faster.
        options = _plant_options(None, None, None)

        def run(x0):
            return rollout_plant(params, ctrl, x0, n_steps, paper.TE, **options).status

        return jax.lax.map(run, x0s, batch_size=512)

    maps, rows = {}, []
    # One pytree structure for every design (gains padded with zeros to the highest
    # degree), so that one compiled program serves them all.
    degree = max(len(_gains_of(c)) for c in designs.values())
    for name, ctrl in designs.items():
        s = np.asarray(statuses(_padded(ctrl, degree))).reshape(x1.shape)
        maps[name] = s
        ok = s.ravel() == st.SUCCESS
        rows.append(
            {
                "design": name,
                "fraction": float(ok.mean()),
                "fraction_within_4": float(ok[inner].mean()),
                "counts": {
                    str(st.status_name(int(c))): int((s == c).sum())
                    for c in np.unique(s)
                },
            }
        )
    summary = {
        "convention": CONVENTION,
        "grid": {"n": n_grid, "extent": extent, "x1": "rows", "x2": "columns"},
        "horizon_s": n_steps * paper.TE,
        "converged": "max |x_i| <= 1e-3 at the end of the horizon",
        "integrator": "diffrax Tsit5, one fixed step per sample (Te = 0.01 s)",
        "independent_check": (
            "printed K1 alone, 41x41 grid, 30 s: about 96 % of [-4, 4]^2 and 56 % of "
            "[-8, 8]^2 converge"
        ),
        "rows": rows,
    }
    return summary, (g, maps)


def _gains_of(ctrl):
    return (ctrl.K,) if isinstance(ctrl, LinearController) else ctrl.gains


def _padded(ctrl, degree: int) -> PolynomialController:
    """`ctrl` as a `PolynomialController` of `degree` (zero higher gains): the same
    feedback law."""
    gains = _gains_of(ctrl)
    m, n = gains[0].shape
    zeros = [
        jnp.zeros((m, n**j), gains[0].dtype) for j in range(len(gains) + 1, degree + 1)
    ]
    return PolynomialController((*gains, *zeros), ctrl.u_max)


def designs_for(g: dict, u_max=None):
    """The controllers compared in the report."""
    printed_k1 = g["printed_k1"]
    return {
        "printed K1": LinearController(printed_k1, u_max),
        "printed K1 + printed K2": PolynomialController(
            (printed_k1, jnp.asarray(paper.K2, printed_k1.dtype)), u_max
        ),
        "printed K1 + our K2": PolynomialController((printed_k1, g["k2_ours"]), u_max),
        "printed K1 + K2 of the paper-experiment model": PolynomialController(
            (printed_k1, g["k2_experiment"]), u_max
        ),
        "paper-structure model: K1 + K2": PolynomialController(g["paper_gains"], u_max),
        "degree-3 model: K1": LinearController(g["k1_cubic"], u_max),
        "degree-3 model: K1 + K2 + K3": PolynomialController(g["cubic_gains"], u_max),
    }


def roa_finding(roa: dict) -> str:
    """What the higher-order gains buy, in words, from the measured fractions."""
    f = {r["design"]: 100 * r["fraction"] for r in roa["rows"]}
    text = ["Converged fractions of the grid: "]
    text.append("; ".join(f"{name} {v:.1f} %" for name, v in f.items()) + ". ")
    lin, cub = "degree-3 model: K1", "degree-3 model: K1 + K2 + K3"
    if lin in f and cub in f:
        verb = "raise" if f[cub] > f[lin] else "do not raise"
        text.append(
            f"On the degree-3 model, K2 + K3 {verb} the fraction from {f[lin]:.1f} % "
            f"(its K1 alone) to {f[cub]:.1f} %: the cubic spring forces enter the "
            "accelerations, which both inputs reach, so they lie in the range of B0 "
            "and K3 can cancel them (the part of C_3 outside the range of B0 is "
            "what remains). "
        )
    paper_design = "paper-structure model: K1 + K2"
    if paper_design in f and "printed K1" in f:
        text.append(
            f"K1 + K2 designed on the paper's structure reaches {f[paper_design]:.1f}"
            f" % (the printed K1 alone {f['printed K1']:.1f} %): that structure has no "
            "cubic terms, so K2 has nothing of the springs to cancel. "
        )
    return "".join(text).strip()
