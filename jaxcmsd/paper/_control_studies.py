"""The control half of the paper: K1 and K2 (eq. (18), (20), (23)), the paper's closed
loop on the true plant (Figures 4-5) and the region of attraction of K1, K1 + K2 and
K1 + K2 + K3. Each study returns a typed result; `to_json()` gives its section of
``report.json``."""

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import DTypeLike
from jaxtyping import Array, ArrayLike, Complex, Float, Int, Real

import jaxcmsd as jc
from jaxcmsd.systems import CMSDParams

from ._constants import (
    CONTROL_CONVENTION,
    K1,
    K2,
    Q_PAPER,
    R_PAPER,
    TE,
    THIRD_ORDER_STEP,
    table3_matrices,
)
from ._experiment import PAPER_X0
from ._studies import multisine_design

__all__ = [
    "B0Summary",
    "Gains",
    "K1Comparison",
    "K2Comparison",
    "LoopRun",
    "MultisineModels",
    "PaperLoop",
    "RegionOfAttractionRow",
    "RegionOfAttractionStudy",
    "designs_for",
    "gains",
    "multisine_models",
    "paper_loop",
    "region_of_attraction",
    "roa_finding",
    "status_counts",
]


def _k1(model: jc.PolynomialModel, dtype):
    k, _, _ = jc.dlqr(
        model.A[0], model.B[0], jnp.asarray(Q_PAPER, dtype), jnp.asarray(R_PAPER, dtype)
    )
    return k


@dataclasses.dataclass(frozen=True)
class MultisineModels:
    """The paper's structure (eq. (22)) and the degree-3 structure (unique monomials
    with B1, whose A3 holds the cubic springs), identified on one multisine."""

    paper_structure: jc.PolynomialModel
    degree3: jc.PolynomialModel


def multisine_models(
    n_samples: int, dtype: DTypeLike, convention: str = CONTROL_CONVENTION
) -> MultisineModels:
    """The paper's structure (eq. (22)) and the degree-3 structure (unique monomials
    with B1, whose A3 holds the cubic springs), both identified on one persistently
    exciting multisine experiment on the plant of `convention`."""
    params = CMSDParams.paper(convention)
    u = jc.multisine(jax.random.key(0), n_samples, TE, dtype=dtype,
                     **multisine_design(n_samples))  # fmt: skip
    data = jc.run_experiment(params, jnp.asarray(PAPER_X0, dtype), u, TE)
    return MultisineModels(
        paper_structure=jc.identify(data, jc.Structure.paper())[0],
        degree3=jc.identify(data, jc.Structure.unique(4, 2, 3, 1))[0],
    )


# --- K1, K2, K3 -------------------------------------------------------------------


def _complex_json(e) -> list:
    e = np.asarray(e)
    return [[float(v.real), float(v.imag)] for v in e.ravel()]


@dataclasses.dataclass(frozen=True)
class B0Summary:
    """A model's ``B0`` `(4, 2)`, its condition number and the ratio of its columns
    (row by row: ``b0_r2 / b0_r1``)."""

    b0: Float[np.ndarray, "n m"]
    condition_number: float
    column_ratio: Float[np.ndarray, " n"]

    @classmethod
    def of(cls, model: jc.PolynomialModel) -> "B0Summary":
        """The summary of `model`'s input matrix ``B_0``."""
        b0 = np.asarray(model.B[0])
        return cls(b0, float(np.linalg.cond(b0)), b0[:, 1] / b0[:, 0])

    def to_json(self) -> dict:
        """This result as plain Python values (dicts, lists, numbers), ready for
        `json.dump`."""
        return {
            "B0": self.b0.tolist(),
            "B0_condition_number": self.condition_number,
            "B0_column_ratio": self.column_ratio.tolist(),
        }


@dataclasses.dataclass(frozen=True)
class K1Comparison:
    """The printed K1 beside ``dlqr(A1, B0, Q, R)`` on Table III and on our models.

    **Fields:** `q`, `r` the weights; `paper` the printed K1; `from_table3_matrices`
    and `max_abs_error_vs_paper`; `closed_loop_eigenvalues_table3`, of
    ``A1 - B0 K1`` on Table III (complex); `from_paper_experiment_model`,
    `from_multisine_paper_structure_model`, `from_degree3_model`: K1 on our models.
    """

    q: Float[np.ndarray, "n n"]
    r: Float[np.ndarray, "m m"]
    paper: Float[np.ndarray, "m n"]
    from_table3_matrices: Float[np.ndarray, "m n"]
    max_abs_error_vs_paper: float
    closed_loop_eigenvalues_table3: Complex[np.ndarray, " n"]
    from_paper_experiment_model: Float[np.ndarray, "m n"]
    from_multisine_paper_structure_model: Float[np.ndarray, "m n"]
    from_degree3_model: Float[np.ndarray, "m n"]

    note: ClassVar[str] = (
        "K1 = dlqr(A1, B0, Q = I4, R = 0.01 I2) on Table III (k = 3000) "
        "reproduces the printed K1 (ERRATA note 5). The paper-structure "
        "model identified on the paper's own experiment has an unidentifiable "
        "B0 (rank 13 of 19), so its K1 rests on an input matrix the experiment "
        "never measured; the other two models were identified on a multisine "
        "(Table III convention)."
    )

    def to_json(self) -> dict:
        """This result as plain Python values (dicts, lists, numbers), ready for
        `json.dump`."""
        return {
            "Q": self.q.tolist(),
            "R": self.r.tolist(),
            "paper": self.paper.tolist(),
            "from_table3_matrices": self.from_table3_matrices.tolist(),
            "max_abs_error_vs_paper": self.max_abs_error_vs_paper,
            "closed_loop_eigenvalues_table3": _complex_json(
                self.closed_loop_eigenvalues_table3
            ),
            "from_our_paper_experiment_model": (
                self.from_paper_experiment_model.tolist()
            ),
            "from_our_multisine_paper_structure_model": (
                self.from_multisine_paper_structure_model.tolist()
            ),
            "from_our_degree3_model": self.from_degree3_model.tolist(),
            "note": self.note,
        }


@dataclasses.dataclass(frozen=True)
class K2Comparison:
    """Our K2 (the corrected eq. (20) with the printed K1, on the paper's structure
    identified from a multisine) beside the printed one.

    **Fields:** `paper` the printed K2; `ours_from_printed_k1`;
    `max_abs_difference`; `range_of_b0_residual` ``max |B0^T C_2|`` (zero by
    construction); `multisine_model` the ``B0`` of that model;
    `paper_experiment_model` the ``B0`` of the model identified on the paper's own
    experiment, and `paper_experiment_max_abs_entry` of the K2 it gives.
    """

    paper: Float[np.ndarray, "m nn"]
    ours_from_printed_k1: Float[np.ndarray, "m nn"]
    max_abs_difference: float
    range_of_b0_residual: float
    multisine_model: B0Summary
    paper_experiment_model: B0Summary
    paper_experiment_max_abs_entry: float

    model: ClassVar[str] = "paper structure (eq. (22)) identified on a multisine"
    note: ClassVar[str] = (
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
    )

    def to_json(self) -> dict:
        """This result as plain Python values (dicts, lists, numbers), ready for
        `json.dump`."""
        experiment = self.paper_experiment_model
        return {
            "paper": self.paper.tolist(),
            "ours_from_printed_k1": self.ours_from_printed_k1.tolist(),
            "max_abs_difference": self.max_abs_difference,
            "range_of_B0_residual": self.range_of_b0_residual,
            "model": self.model,
            "multisine_model": self.multisine_model.to_json(),
            "from_paper_experiment": {
                "max_abs_entry": self.paper_experiment_max_abs_entry,
                **experiment.to_json(),
            },
            "note": self.note.format(
                experiment_max=self.paper_experiment_max_abs_entry,
                experiment_cond=experiment.condition_number,
            ),
        }


@dataclasses.dataclass(frozen=True)
class Gains:
    """The gains of the control study and how they compare with the paper's.

    **Fields:** `printed_k1` (as an array of the study's dtype); `k2_ours` and
    `k2_experiment`, the K2 of the printed K1 on the multisine paper-structure model
    and on the paper-experiment model; `paper_gains` ``(K1, K2)`` designed on the
    multisine paper-structure model; `k1_cubic` and `cubic_gains` ``(K1, K2, K3)``
    on the degree-3 model; `k1` and `k2`, the comparisons the report prints.
    """

    printed_k1: Float[Array, "m n"]
    k2_ours: Float[Array, "m nn"]
    k2_experiment: Float[Array, "m nn"]
    paper_gains: tuple[Float[Array, "m _"], ...]
    k1_cubic: Float[Array, "m n"]
    cubic_gains: tuple[Float[Array, "m _"], ...]
    k1: K1Comparison
    k2: K2Comparison


def gains(
    experiment_model: jc.PolynomialModel, models: MultisineModels, dtype: DTypeLike
) -> Gains:
    """K1 from the printed Table III matrices and from our models; K2 and K3 by the
    corrected eq. (20).

    `experiment_model` is the paper-structure model identified on the paper's own
    experiment (B0 not identifiable, docs/ERRATA.md, note 7); `models` holds the
    paper-structure and degree-3 models identified on a multisine."""
    q, r = jnp.asarray(Q_PAPER, dtype), jnp.asarray(R_PAPER, dtype)
    a1, _, b0 = (jnp.asarray(m, dtype) for m in table3_matrices(3000))
    k1_table3, _, e_table3 = jc.dlqr(a1, b0, q, r)
    printed_k1 = jnp.asarray(K1, dtype)
    ms_paper, cubic = models.paper_structure, models.degree3
    k1_ms_paper = _k1(ms_paper, dtype)
    k1_cubic = _k1(cubic, dtype)
    # "Our K2" (eq. (23) with the printed K1): on the paper's structure identified
    # from a multisine, and, to show what goes wrong, from the paper's experiment.
    k2_ours = jc.kronecker_gains(ms_paper, printed_k1, 2)[1]
    k2_experiment = jc.kronecker_gains(experiment_model, printed_k1, 2)[1]
    # The defining property (B0^T C_2 = 0), as a check in the report.
    coeffs = jc.closed_loop_coefficients(ms_paper, (printed_k1, k2_ours))
    residual = float(jnp.max(jnp.abs(ms_paper.B[0].T @ coeffs[1])))
    k1_table3 = np.asarray(k1_table3)
    k1_comparison = K1Comparison(
        q=Q_PAPER,
        r=R_PAPER,
        paper=K1,
        from_table3_matrices=k1_table3,
        max_abs_error_vs_paper=float(np.abs(k1_table3 - K1).max()),
        closed_loop_eigenvalues_table3=np.asarray(e_table3),
        from_paper_experiment_model=np.asarray(_k1(experiment_model, dtype)),
        from_multisine_paper_structure_model=np.asarray(k1_ms_paper),
        from_degree3_model=np.asarray(k1_cubic),
    )
    k2_comparison = K2Comparison(
        paper=K2,
        ours_from_printed_k1=np.asarray(k2_ours),
        max_abs_difference=float(np.abs(np.asarray(k2_ours) - K2).max()),
        range_of_b0_residual=residual,
        multisine_model=B0Summary.of(ms_paper),
        paper_experiment_model=B0Summary.of(experiment_model),
        paper_experiment_max_abs_entry=float(np.abs(np.asarray(k2_experiment)).max()),
    )
    return Gains(
        printed_k1=printed_k1,
        k2_ours=k2_ours,
        k2_experiment=k2_experiment,
        paper_gains=jc.kronecker_gains(ms_paper, k1_ms_paper, 2),
        k1_cubic=k1_cubic,
        cubic_gains=jc.kronecker_gains(cubic, k1_cubic, 3),
        k1=k1_comparison,
        k2=k2_comparison,
    )


def designs_for(
    g: Gains, u_max: Real[ArrayLike, ""] | Real[ArrayLike, " m"] | None = None
) -> dict[str, jc.LinearController | jc.PolynomialController]:
    """The controllers compared in the report (design name -> controller)."""
    printed_k1 = g.printed_k1
    return {
        "printed K1": jc.LinearController(printed_k1, u_max),
        "printed K1 + printed K2": jc.PolynomialController(
            (printed_k1, jnp.asarray(K2, printed_k1.dtype)), u_max
        ),
        "printed K1 + our K2": jc.PolynomialController((printed_k1, g.k2_ours), u_max),
        "printed K1 + K2 of the paper-experiment model": jc.PolynomialController(
            (printed_k1, g.k2_experiment), u_max
        ),
        "paper-structure model: K1 + K2": jc.PolynomialController(g.paper_gains, u_max),
        "degree-3 model: K1": jc.LinearController(g.k1_cubic, u_max),
        "degree-3 model: K1 + K2 + K3": jc.PolynomialController(g.cubic_gains, u_max),
    }


def _gains_of(ctrl) -> tuple:
    return (ctrl.K,) if isinstance(ctrl, jc.LinearController) else ctrl.gains


def _padded(ctrl, degree: int) -> jc.PolynomialController:
    """`ctrl` as a `PolynomialController` of `degree` (zero higher gains): the same
    feedback law."""
    gains = _gains_of(ctrl)
    m, n = gains[0].shape
    zeros = [
        jnp.zeros((m, n**j), gains[0].dtype) for j in range(len(gains) + 1, degree + 1)
    ]
    status = getattr(ctrl, "status", None)
    return jc.PolynomialController((*gains, *zeros), ctrl.u_max, status)


# --- The paper's closed loop ---------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class LoopRun:
    """One closed loop: its status name, cost, the largest input of each channel and
    the largest final displacement or velocity."""

    status: str
    cost: float
    max_abs_u: tuple[float, ...]
    final_max_abs_x: float

    @classmethod
    def of(cls, out: jc.Rollout) -> "LoopRun":
        """The summary of a closed-loop run."""
        inputs = np.asarray(out.inputs)
        return cls(
            status=str(jc.status_name(int(out.status))),
            cost=float(out.cost),
            max_abs_u=tuple(np.abs(inputs).max(axis=0).tolist()),
            final_max_abs_x=float(np.abs(np.asarray(out.states[-1])).max()),
        )

    def to_json(self) -> dict:
        """This result as plain Python values (dicts, lists, numbers), ready for
        `json.dump`."""
        return {
            "status": self.status,
            "cost": self.cost,
            "max_abs_u": list(self.max_abs_u),
            "final_max_abs_x": self.final_max_abs_x,
        }


@dataclasses.dataclass(frozen=True)
class PaperLoop:
    """Each design on the true plant from the paper's X0 (Figures 4-5).

    **Fields:** `convention`, `x0`, `n_steps`; `runs` (design name -> `LoopRun`);
    `rollouts` (design name -> `jaxcmsd.Rollout`, the trajectories).
    """

    convention: str
    x0: tuple[float, ...]
    n_steps: int
    runs: dict[str, LoopRun]
    rollouts: dict[str, jc.Rollout] = dataclasses.field(repr=False)

    cost: ClassVar[str] = "sum_k X_k^T X_k + 0.01 U_k^T U_k, k = 0..N-1"
    #: What an independent implementation gives for the printed K1.
    independent_cost: ClassVar[float] = 55.08
    independent_max_abs_u: ClassVar[tuple[float, ...]] = (5.83, 1.51)

    def to_json(self) -> dict:
        """This result as plain Python values (dicts, lists, numbers), ready for
        `json.dump`."""
        return {
            "convention": self.convention,
            "x0": list(self.x0),
            "n_steps": self.n_steps,
            "cost": self.cost,
            "independent_check": {
                "cost": self.independent_cost,
                "max_abs_u": list(self.independent_max_abs_u),
            },
            "runs": {name: r.to_json() for name, r in self.runs.items()},
        }


def paper_loop(
    designs: dict[str, jc.LinearController | jc.PolynomialController],
    n_steps: int,
    dtype: DTypeLike,
) -> PaperLoop:
    """Each design (name -> controller) on the true plant from the paper's X0."""
    params = CMSDParams.paper(CONTROL_CONVENTION)
    x0 = jnp.asarray(PAPER_X0, dtype)
    degree = max(len(_gains_of(c)) for c in designs.values())
    run = jax.jit(lambda ctrl: jc.rollout_plant(params, ctrl, x0, n_steps, TE))
    runs = {name: run(_padded(ctrl, degree)) for name, ctrl in designs.items()}
    return PaperLoop(
        convention=CONTROL_CONVENTION,
        x0=tuple(PAPER_X0),
        n_steps=n_steps,
        runs={name: LoopRun.of(out) for name, out in runs.items()},
        rollouts=runs,
    )


# --- Region of attraction ---------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class RegionOfAttractionRow:
    """One design: the fraction of the grid that converged, the same within
    ``[-4, 4]^2``, and the count of each status (name -> count)."""

    design: str
    fraction: float
    fraction_within_4: float
    counts: dict[str, int]

    def to_json(self) -> dict:
        """This result as plain Python values (dicts, lists, numbers), ready for
        `json.dump`."""
        return {
            "design": self.design,
            "fraction": self.fraction,
            "fraction_within_4": self.fraction_within_4,
            "counts": dict(self.counts),
        }


@dataclasses.dataclass(frozen=True)
class RegionOfAttractionStudy:
    """Which initial displacements ``(x1, 0, x2, 0)`` each design brings to
    ``max |x| <= 1e-3`` on the true plant.

    **Fields:** `convention`; `grid` `(G,)` the values of x1 and of x2; `extent`;
    `horizon_s`; `rows` one `RegionOfAttractionRow` per design; `maps` (design name
    -> status `(G, G)`, x1 along rows).
    """

    convention: str
    grid: Float[np.ndarray, " G"]
    extent: float
    horizon_s: float
    rows: tuple[RegionOfAttractionRow, ...]
    maps: dict[str, Int[np.ndarray, "G G"]] = dataclasses.field(repr=False)

    converged: ClassVar[str] = "max |x_i| <= 1e-3 at the end of the horizon"
    integrator: ClassVar[str] = "diffrax Bosh3, one fixed step per sample (Te = 0.01 s)"
    independent_check: ClassVar[str] = (
        "printed K1 alone, 41x41 grid, 30 s: about 96 % of [-4, 4]^2 and 56 % of "
        "[-8, 8]^2 converge"
    )

    @property
    def n_grid(self) -> int:
        return int(self.grid.shape[0])

    @property
    def finding(self) -> str:
        """What the higher-order gains buy, in words (`roa_finding`)."""
        return roa_finding(self)

    def to_json(self) -> dict:
        """This result as plain Python values (dicts, lists, numbers), ready for
        `json.dump`."""
        return {
            "convention": self.convention,
            "grid": {
                "n": self.n_grid,
                "extent": self.extent,
                "x1": "rows",
                "x2": "columns",
            },
            "horizon_s": self.horizon_s,
            "converged": self.converged,
            "integrator": self.integrator,
            "independent_check": self.independent_check,
            "rows": [r.to_json() for r in self.rows],
            "finding": self.finding,
        }


def status_counts(status: Int[ArrayLike, "..."]) -> dict[str, int]:
    """Status name -> number of runs, for the statuses that occur."""
    s = np.asarray(status)
    return {str(jc.status_name(int(c))): int((s == c).sum()) for c in np.unique(s)}


def region_of_attraction(
    designs: dict[str, jc.LinearController | jc.PolynomialController],
    n_grid: int,
    extent: float,
    n_steps: int,
    dtype: DTypeLike,
) -> RegionOfAttractionStudy:
    """Which initial displacements ``(x1, 0, x2, 0)`` on an `n_grid` x `n_grid` grid
    over ``[-extent, extent]^2`` each design brings to ``max |x| <= 1e-3`` after
    `n_steps` samples on the true plant (by [`jaxcmsd.region_of_attraction`][],
    vmapped over the grid)."""
    params = CMSDParams.paper(CONTROL_CONVENTION).astype(dtype)
    integrator = THIRD_ORDER_STEP  # one fixed Bosh3 step per sample
    # One pytree structure for every design (gains padded with zeros to the highest
    # degree), so that one compiled program serves them all.
    degree = max(len(_gains_of(c)) for c in designs.values())
    # Chunks of at most 512 runs, of equal sizes (the last one is padded).
    n_chunks = -(-(n_grid**2) // 512)
    chunk_size = -(-(n_grid**2) // n_chunks)
    grid, maps, rows = None, {}, []
    for name, ctrl in designs.items():
        roa = jc.region_of_attraction(
            _padded(ctrl, degree), params, n_steps, extent=extent, n_grid=n_grid,
            coords=(0, 2), dt=TE, chunk_size=chunk_size, integrator=integrator,
        )  # fmt: skip
        grid = np.asarray(roa.grid)
        s = np.asarray(roa.status)
        maps[name] = s
        x1, x2 = np.meshgrid(grid, grid, indexing="ij")
        inner = (np.abs(x1) <= 4 + 1e-9) & (np.abs(x2) <= 4 + 1e-9)
        ok = s == jc.SUCCESS
        rows.append(
            RegionOfAttractionRow(
                design=name,
                fraction=float(ok.mean()),
                fraction_within_4=float(ok[inner].mean()),
                counts=status_counts(s),
            )
        )
    return RegionOfAttractionStudy(
        convention=CONTROL_CONVENTION,
        grid=grid,
        extent=extent,
        horizon_s=n_steps * TE,
        rows=tuple(rows),
        maps=maps,
    )


def roa_finding(roa: RegionOfAttractionStudy) -> str:
    """What the higher-order gains buy, in words, from the measured fractions."""
    f = {r.design: 100 * r.fraction for r in roa.rows}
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
