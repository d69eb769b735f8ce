"""The identification studies of the reproduction: the paper's Tables II and III, the
diagnostics of its experiment, and what a persistently exciting experiment with a
degree-3 structure achieves. Each returns a typed result (a frozen dataclass of named
fields); `to_json()` gives its section of ``report.json``."""

import dataclasses
import math
from collections.abc import Sequence
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import DTypeLike
from jaxtyping import Float, PRNGKeyArray

import jaxcmsd as jc
from jaxcmsd.systems import CMSDParams

from ._constants import (
    MULTISINE,
    N_SAMPLES,
    P0,
    STATE_NAMES,
    TABLE2,
    TABLE3_A,
    TABLE3_B0,
    TABLE3_B1_AS_PRINTED,
    TABLE3_ITERATIONS,
    TE,
)
from ._experiment import PAPER_X0, paper_experiment

__all__ = [
    "BeyondPaper",
    "Estimate",
    "Excitation",
    "FitSummary",
    "Indicators",
    "NoiseRow",
    "NoiseStudy",
    "PaperIdentification",
    "PrintedEntry",
    "StateFit",
    "StructureComparison",
    "Table2",
    "Table2Row",
    "Table3",
    "Table3Row",
    "beyond_paper",
    "checkpoints_for",
    "identify_paper",
    "multisine_design",
    "noise_study",
    "table2",
    "table3",
]


# --- Fit indicators ------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Indicators:
    """MSE and VAF (%) of one state (eq. (9)-(10))."""

    mse: float
    vaf: float

    def to_json(self) -> dict:
        """This result as plain Python values (dicts, lists, numbers), ready for
        `json.dump`."""
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class StateFit:
    """One state's indicators one step ahead and in free run."""

    one_step: Indicators
    free_run: Indicators

    def to_json(self) -> dict:
        """This result as plain Python values (dicts, lists, numbers), ready for
        `json.dump`."""
        return {
            "one_step": self.one_step.to_json(),
            "free_run": self.free_run.to_json(),
        }


@dataclasses.dataclass(frozen=True)
class FitSummary:
    """A model's fit: `states` (state name -> `StateFit`) and the status of its free
    run (`jaxcmsd.SUCCESS` if it did not diverge)."""

    states: dict[str, StateFit]
    free_run_status: int

    @classmethod
    def of(cls, fit: jc.ModelFit) -> "FitSummary":
        """The summary of a [`jaxcmsd.ModelFit`][] of the CMSD (states in the order
        `STATE_NAMES`)."""
        states = {
            state: StateFit(
                Indicators(float(fit.one_step_mse[i]), float(fit.one_step_vaf[i])),
                Indicators(float(fit.free_run_mse[i]), float(fit.free_run_vaf[i])),
            )
            for i, state in enumerate(STATE_NAMES)
        }
        return cls(states, int(fit.free_run_status))

    def to_json(self) -> dict:
        """This result as plain Python values (dicts, lists, numbers), ready for
        `json.dump`."""
        return {s: f.to_json() for s, f in self.states.items()} | {
            "free_run_status": self.free_run_status
        }


# --- The paper's experiment and identification ------------------------------------


def checkpoints_for(n_samples: int) -> tuple[int, ...]:
    """Table III's iterations 1000, 2500, 3000, scaled to a shorter run."""
    return tuple(max(1, k * n_samples // N_SAMPLES) for k in TABLE3_ITERATIONS)


@dataclasses.dataclass(frozen=True)
class PaperIdentification:
    """The paper's experiment in one mass convention and what RLS made of it.

    **Fields:** `convention`; `dataset` the experiment (a `jaxcmsd.Dataset`);
    `model` the identified `jaxcmsd.PolynomialModel`; `theta_at` the RLS estimates
    at the `checkpoints`, shape `(K, 19, 4)`; `fit` the `jaxcmsd.ModelFit` on the
    identification data; `diagnostics` the `jaxcmsd.RegressorDiagnostics` of the
    experiment's regressor.
    """

    convention: str
    dataset: jc.Dataset
    model: jc.PolynomialModel
    theta_at: Float[np.ndarray, "K p n"]
    checkpoints: tuple[int, ...]
    fit: jc.ModelFit
    diagnostics: jc.RegressorDiagnostics


def identify_paper(
    convention: str, n_samples: int, dtype: DTypeLike
) -> PaperIdentification:
    """The paper's experiment and structure, RLS with P0 = 1e6 I, theta0 = 0."""
    data = paper_experiment(convention=convention, n_samples=n_samples, dtype=dtype)
    structure = jc.Structure.paper()
    checkpoints = checkpoints_for(n_samples)
    model, result = jc.identify(data, structure, p0=P0, checkpoints=checkpoints)
    diag = jc.regressor_diagnostics(
        structure.regressors(data.states, data.inputs), structure.column_names()
    )
    return PaperIdentification(
        convention,
        data,
        model,
        np.asarray(result.theta_at),
        checkpoints,
        jc.evaluate_model(model, data),
        diag,
    )


# --- Table II ------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Table2Row:
    """One state of Table II: the printed indicators beside ours."""

    paper: Indicators
    one_step: Indicators
    free_run: Indicators

    def to_json(self) -> dict:
        """This result as plain Python values (dicts, lists, numbers), ready for
        `json.dump`."""
        return {
            "paper": self.paper.to_json(),
            "one_step": self.one_step.to_json(),
            "free_run": self.free_run.to_json(),
        }


@dataclasses.dataclass(frozen=True)
class Table2:
    """The paper's Table II beside our one-step and free-run indicators (on the
    identification data): `rows` (state name -> `Table2Row`), the free run's status
    and the variance of each state (what a VAF is relative to)."""

    convention: str
    rows: dict[str, Table2Row]
    free_run_status: int
    state_variance: dict[str, float]

    def to_json(self) -> dict:
        """This result as plain Python values (dicts, lists, numbers), ready for
        `json.dump`."""
        return {
            "convention": self.convention,
            "rows": {s: r.to_json() for s, r in self.rows.items()},
            "free_run_status": self.free_run_status,
            "state_variance": dict(self.state_variance),
        }


def table2(ident: PaperIdentification) -> Table2:
    """Paper's Table II beside our one-step and free-run MSE/VAF (on the
    identification data)."""
    ours = FitSummary.of(ident.fit)
    rows = {
        s: Table2Row(
            Indicators(TABLE2[s][0], TABLE2[s][1]),
            ours.states[s].one_step,
            ours.states[s].free_run,
        )
        for s in STATE_NAMES
    }
    variance = np.var(np.asarray(ident.dataset.states[1:]), axis=0)
    return Table2(
        ident.convention,
        rows,
        ours.free_run_status,
        {s: float(v) for s, v in zip(STATE_NAMES, variance)},
    )


# --- Table III -----------------------------------------------------------------


def _paper_theta_names() -> list[str]:
    """Paper names of the 19 rows of theta for `Structure.paper()`, per state r:
    a_r1..a_r9, b0_r1, b0_r2, b1_r1..b1_r4 (u1·X), b2_r1..b2_r4 (u2·X)."""
    return (
        [f"a{{r}}{c}" for c in range(1, 10)]
        + [f"b0_{{r}}{j}" for j in (1, 2)]
        + [f"b1_{{r}}{c}" for c in range(1, 5)]
        + [f"b2_{{r}}{c}" for c in range(1, 5)]
    )


@dataclasses.dataclass(frozen=True)
class Table3Row:
    """One coefficient: ours at the checkpoints, and the paper's (`None` where the
    paper prints none)."""

    name: str
    ours: tuple[float, ...]
    paper: tuple[float, ...] | None

    def to_json(self) -> dict:
        """This result as plain Python values (dicts, lists, numbers), ready for
        `json.dump`."""
        out = {"name": self.name, "ours": list(self.ours)}
        if self.paper is not None:
            out["paper"] = list(self.paper)
        return out


@dataclasses.dataclass(frozen=True)
class PrintedEntry:
    """An entry of Table III's garbled B1 part, under its printed label."""

    label: str
    paper: tuple[float, ...]

    def to_json(self) -> dict:
        """This result as plain Python values (dicts, lists, numbers), ready for
        `json.dump`."""
        return {"printed_label": self.label, "paper": list(self.paper)}


@dataclasses.dataclass(frozen=True)
class Table3:
    """Our theta at the checkpoints beside the paper's Table III, by paper name."""

    convention: str
    iterations: tuple[int, ...]
    rows: tuple[Table3Row, ...]
    b1_as_printed: tuple[PrintedEntry, ...]

    note: ClassVar[str] = (
        "a_r5..a_r9 are the A2 columns x1·x1, x1·Ω1, x1·x2, x1·Ω2, x2·x1; "
        "a_39 is not printed (the paper shows 0). The paper's B1 rows are garbled "
        "(b2_23 twice, entries missing) and are listed as printed, not matched."
    )

    def row(self, name: str) -> Table3Row:
        """The row of coefficient `name` (e.g. ``"a41"``)."""
        for r in self.rows:
            if r.name == name:
                return r
        raise KeyError(name)

    def to_json(self) -> dict:
        """This result as plain Python values (dicts, lists, numbers), ready for
        `json.dump`."""
        return {
            "convention": self.convention,
            "iterations": list(self.iterations),
            "rows": [r.to_json() for r in self.rows],
            "b1_as_printed": [b.to_json() for b in self.b1_as_printed],
            "note": self.note,
        }


def table3(ident: PaperIdentification) -> Table3:
    """Our theta at the checkpoints beside the paper's Table III, by paper name."""
    printed = TABLE3_A | TABLE3_B0
    rows = []
    for r in range(1, 5):
        for row, pattern in enumerate(_paper_theta_names()):
            name = pattern.format(r=r)
            ours = tuple(float(t[row, r - 1]) for t in ident.theta_at)
            rows.append(Table3Row(name, ours, printed.get(name)))
    return Table3(
        ident.convention,
        tuple(ident.checkpoints),
        tuple(rows),
        tuple(PrintedEntry(label, v) for label, v in TABLE3_B1_AS_PRINTED),
    )


# --- Beyond the paper: a persistently exciting experiment --------------------------


def multisine_design(n_samples: int, dt: float = TE) -> dict:
    """`MULTISINE`, with fewer tones when a short run has fewer frequency lines: the
    keyword arguments of [`jaxcmsd.multisine`][] (also the input of
    `jaxcmsd simulate --multisine`)."""
    span = n_samples * dt
    if not (math.isfinite(span) and span > 0):
        raise ValueError(
            f"multisine_design: n_samples * dt must be a finite duration > 0, got "
            f"{n_samples} * {dt}"
        )
    lines = int(MULTISINE["f_max"] * span)
    return MULTISINE | {"n_tones": min(MULTISINE["n_tones"], max(1, lines // 2 - 1))}


@dataclasses.dataclass(frozen=True)
class Excitation:
    """The multisine of an experiment (`multisine_design`) and its length."""

    n_tones: int
    f_max: float
    amplitude: float
    n_samples: int

    def to_json(self) -> dict:
        """This result as plain Python values (dicts, lists, numbers), ready for
        `json.dump`."""
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class StructureComparison:
    """One structure identified on the multisine, judged on a fresh one.

    **Fields:** `n_params` per state; `rank` and `condition` of its regressor
    (`condition` infinite where rank deficient); `validation` its free-run fit on the
    validation multisine; `b0` the identified ``B0`` `(4, 2)` and its relative
    (Frobenius) error against the exact ZOH discretisation of the linearised plant;
    `model` the identified `jaxcmsd.PolynomialModel`.
    """

    n_params: int
    rank: int
    condition: float
    validation: FitSummary
    b0: Float[np.ndarray, "n m"]
    b0_relative_error: float
    model: jc.PolynomialModel = dataclasses.field(repr=False)

    def to_json(self) -> dict:
        """This result as plain Python values (dicts, lists, numbers), ready for
        `json.dump`."""
        return {
            "n_params": self.n_params,
            "rank": self.rank,
            "condition": self.condition if np.isfinite(self.condition) else "inf",
            "validation": self.validation.to_json(),
            "B0": self.b0.tolist(),
            "B0_relative_error": self.b0_relative_error,
        }


@dataclasses.dataclass(frozen=True)
class BeyondPaper:
    """The degree-3 unique-monomial structure with B1 against the paper's structure,
    both identified on one multisine experiment (`dataset`) and judged on another;
    `b0_exact_zoh` is the ``B0`` they aim at."""

    convention: str
    excitation: Excitation
    degree3: StructureComparison
    paper_structure: StructureComparison
    b0_exact_zoh: Float[np.ndarray, "n m"]
    dataset: jc.Dataset = dataclasses.field(repr=False)

    def to_json(self) -> dict:
        """This result as plain Python values (dicts, lists, numbers), ready for
        `json.dump`."""
        return {
            "convention": self.convention,
            "excitation": self.excitation.to_json(),
            "degree3_unique_B1": self.degree3.to_json(),
            "paper_structure": self.paper_structure.to_json(),
            "B0_exact_zoh": self.b0_exact_zoh.tolist(),
        }


def _exact_b0(params: CMSDParams, dtype) -> np.ndarray:
    """``B0`` of the exact ZOH discretisation of the linearised plant at ``Te``."""
    a, b = jc.linearised_plant(params, dtype)
    return np.asarray(jc.zoh_discretise(a, b, TE)[1])


def beyond_paper(
    convention: str, n_samples: int, dtype: DTypeLike, key: PRNGKeyArray
) -> BeyondPaper:
    """Multisine identification, degree-3 unique-monomial structure with B1 against the
    paper's structure on the same data, judged on a fresh validation multisine."""
    params = CMSDParams.paper(convention)
    k_id, k_val = jax.random.split(key)
    x0 = jnp.asarray(PAPER_X0, dtype)
    design = multisine_design(n_samples)
    u_id = jc.multisine(k_id, n_samples, TE, dtype=dtype, **design)
    u_val = jc.multisine(k_val, n_samples, TE, dtype=dtype, **design)
    data = jc.run_experiment(params, x0, u_id, TE)
    val = jc.run_experiment(params, x0, u_val, TE)
    bd = _exact_b0(params, dtype)

    def compare(structure: jc.Structure) -> StructureComparison:
        model, _ = jc.identify(data, structure)
        diag = jc.regressor_diagnostics(
            structure.regressors(data.states, data.inputs), structure.column_names()
        )
        b0 = np.asarray(model.B[0])
        return StructureComparison(
            n_params=structure.n_params,
            rank=diag.rank,
            condition=diag.condition,
            validation=FitSummary.of(jc.evaluate_model(model, val)),
            b0=b0,
            b0_relative_error=float(np.linalg.norm(b0 - bd) / np.linalg.norm(bd)),
            model=model,
        )

    return BeyondPaper(
        convention=convention,
        excitation=Excitation(**design, n_samples=n_samples),
        degree3=compare(jc.Structure.unique(4, 2, 3, 1)),
        paper_structure=compare(jc.Structure.paper()),
        b0_exact_zoh=bd,
        dataset=data,
    )


# --- Measurement noise and forgetting -----------------------------------------------


@dataclasses.dataclass(frozen=True)
class Estimate:
    """The mean and standard deviation of an estimate beside the truth."""

    truth: float
    mean: float
    std: float

    def to_json(self) -> dict:
        """This result as plain Python values (dicts, lists, numbers), ready for
        `json.dump`."""
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class NoiseRow:
    """One noise level and forgetting factor over the realisations: how many failed,
    the bias and spread of ``B0`` (max over entries, relative to ``max |B0|``) and
    the estimates of two of its entries."""

    noise_std: float
    forgetting: float
    realisations: int
    failed: int
    b0_bias_rel: float
    b0_spread_rel: float
    b0_21: Estimate
    b0_42: Estimate

    def to_json(self) -> dict:
        """This result as plain Python values (dicts, lists, numbers), ready for
        `json.dump`."""
        return {
            "noise_std": self.noise_std,
            "forgetting": self.forgetting,
            "realisations": self.realisations,
            "failed": self.failed,
            "B0_bias_rel": self.b0_bias_rel,
            "B0_spread_rel": self.b0_spread_rel,
            "b0_21": self.b0_21.to_json(),
            "b0_42": self.b0_42.to_json(),
        }


@dataclasses.dataclass(frozen=True)
class NoiseStudy:
    """Bias and spread of ``B0`` under measurement noise, one row per noise level and
    forgetting factor."""

    convention: str
    structure: str
    rows: tuple[NoiseRow, ...]

    note: ClassVar[str] = (
        "Noise is added to the measured states, so it enters both regressors "
        "and targets (errors in variables): least squares is biased, and the "
        "bias grows with the noise. RLS is eq. (7)-(8) (exponential forgetting, "
        "the default forgetting_mode): a forgetting factor below 1 shortens the "
        "memory to ~1/(1-lam) samples, which widens the spread and, at lam = 0.99 "
        "(~100 samples for the 44 parameters), the bias too."
    )

    def to_json(self) -> dict:
        """This result as plain Python values (dicts, lists, numbers), ready for
        `json.dump`."""
        return {
            "convention": self.convention,
            "structure": self.structure,
            "note": self.note,
            "rows": [r.to_json() for r in self.rows],
        }


def noise_study(
    convention: str,
    n_samples: int,
    dtype: DTypeLike,
    key: PRNGKeyArray,
    *,
    stds: Sequence[float] = (1e-4, 1e-3),
    forgettings: Sequence[float] = (1.0, 0.999, 0.99),
    n_realisations: int = 100,
) -> NoiseStudy:
    """Bias and spread of B0 (degree-3 structure) over seeded noise realisations,
    vmapped, for each noise level and forgetting factor."""
    params = CMSDParams.paper(convention)
    design = multisine_design(n_samples)
    u = jc.multisine(jax.random.key(0), n_samples, TE, dtype=dtype, **design)
    data = jc.run_experiment(params, jnp.asarray(PAPER_X0, dtype), u, TE)
    bd = _exact_b0(params, dtype)
    structure = jc.Structure.unique(4, 2, 3, 1)

    @eqx.filter_jit
    def estimates(keys, std, lam):
        def one(k):
            noisy = jc.add_measurement_noise(data, std, k)
            model, result = jc.identify(noisy, structure, forgetting=lam, throw=False)
            return model.B[0], result.ok

        return jax.vmap(one)(keys)

    def estimate(good, r, c) -> Estimate:
        return Estimate(
            float(bd[r, c]), float(good[:, r, c].mean()), float(good[:, r, c].std())
        )

    keys = jax.random.split(key, n_realisations)
    rows = []
    for std in stds:
        for lam in forgettings:
            # Every lam is passed traced: one compiled program for the six rows
            # (lam = 1 traced scales by lam^k = 1, so it gives the plain-RLS sums;
            # the report's values agree to the last digit).
            b0, ok = estimates(keys, jnp.asarray(std, dtype), jnp.asarray(lam, dtype))
            b0, ok = np.asarray(b0), np.asarray(ok)
            good = b0[ok]
            scale = np.abs(bd).max()
            rows.append(
                NoiseRow(
                    noise_std=std,
                    forgetting=lam,
                    realisations=int(ok.size),
                    failed=int((~ok).sum()),
                    b0_bias_rel=float(np.abs(good.mean(0) - bd).max() / scale),
                    b0_spread_rel=float(good.std(0).max() / scale),
                    b0_21=estimate(good, 1, 0),
                    b0_42=estimate(good, 3, 1),
                )
            )
    return NoiseStudy(convention, "degree3_unique_B1", tuple(rows))
