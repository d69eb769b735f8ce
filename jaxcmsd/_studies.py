"""The identification studies behind `jaxcmsd reproduce`: the paper's Tables II and III,
the diagnostics of its experiment, and what a persistently exciting experiment with a
degree-3 structure achieves. Each returns plain data (JSON-ready dicts and arrays);
`_report.py` turns them into files."""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import paper
from ._diagnostics import regressor_diagnostics
from ._experiments import (
    PAPER_X0,
    Dataset,
    add_measurement_noise,
    paper_experiment,
    run_experiment,
)
from ._identify import evaluate_model, identify
from ._plant import CMSDParams, linearised_plant, zoh_discretise
from ._signals import multisine
from ._structure import Structure

STATES = paper.STATE_NAMES


def _paper_theta_names() -> list[str]:
    """Paper names of the 19 rows of theta for `Structure.paper()`, per state r:
    a_r1..a_r9, b0_r1, b0_r2, b1_r1..b1_r4 (u1·X), b2_r1..b2_r4 (u2·X)."""
    return (
        [f"a{{r}}{c}" for c in range(1, 10)]
        + [f"b0_{{r}}{j}" for j in (1, 2)]
        + [f"b1_{{r}}{c}" for c in range(1, 5)]
        + [f"b2_{{r}}{c}" for c in range(1, 5)]
    )


def _fit_json(fit) -> dict:
    return {
        state: {
            "one_step": {
                "mse": float(fit.one_step_mse[i]),
                "vaf": float(fit.one_step_vaf[i]),
            },
            "free_run": {
                "mse": float(fit.free_run_mse[i]),
                "vaf": float(fit.free_run_vaf[i]),
            },
        }
        for i, state in enumerate(STATES)
    } | {"free_run_status": int(fit.free_run_status)}


def checkpoints_for(n_samples: int) -> tuple[int, ...]:
    """Table III's iterations 1000, 2500, 3000, scaled to a shorter run."""
    return tuple(
        max(1, k * n_samples // paper.N_SAMPLES) for k in paper.TABLE3_ITERATIONS
    )


@dataclasses.dataclass
class PaperIdentification:
    convention: str
    dataset: Dataset
    model: object
    theta_at: np.ndarray
    checkpoints: tuple
    fit: object
    diagnostics: object


def identify_paper(convention: str, n_samples: int, dtype) -> PaperIdentification:
    """The paper's experiment and structure, RLS with P0 = 1e6 I, theta0 = 0."""
    data = paper_experiment(convention=convention, n_samples=n_samples, dtype=dtype)
    structure = Structure.paper()
    checkpoints = checkpoints_for(n_samples)
    model, result = identify(data, structure, p0=1e6, checkpoints=checkpoints)
    diag = regressor_diagnostics(
        structure.regressors(data.states, data.inputs), structure.column_names()
    )
    return PaperIdentification(
        convention,
        data,
        model,
        np.asarray(result.theta_at),
        checkpoints,
        evaluate_model(model, data),
        diag,
    )


def table3(ident: PaperIdentification) -> dict:
    """Our theta at the checkpoints beside the paper's Table III, by paper name."""
    names = _paper_theta_names()
    ours = {}
    for r in range(1, 5):
        for row, pattern in enumerate(names):
            ours[pattern.format(r=r)] = [float(t[row, r - 1]) for t in ident.theta_at]
    printed = paper.TABLE3_A | paper.TABLE3_B0
    rows = []
    for name, values in ours.items():
        entry = {"name": name, "ours": values}
        if name in printed:
            entry["paper"] = list(printed[name])
        rows.append(entry)
    b1_printed = [
        {"printed_label": label, "paper": list(v)}
        for label, v in paper.TABLE3_B1_AS_PRINTED
    ]
    return {
        "convention": ident.convention,
        "iterations": list(ident.checkpoints),
        "rows": rows,
        "b1_as_printed": b1_printed,
        "note": (
            "a_r5..a_r9 are the A2 columns x1·x1, x1·Ω1, x1·x2, x1·Ω2, x2·x1; "
            "a_39 is not printed (the paper shows 0). The paper's B1 rows are garbled "
            "(b2_23 twice, entries missing) and are listed as printed, not matched."
        ),
    }


def table2(ident: PaperIdentification) -> dict:
    """Paper's Table II beside our one-step and free-run MSE/VAF (on the
    identification data)."""
    ours = _fit_json(ident.fit)
    return {
        "convention": ident.convention,
        "rows": {
            s: {"paper": {"mse": paper.TABLE2[s][0], "vaf": paper.TABLE2[s][1]}}
            | ours[s]
            for s in STATES
        },
        "free_run_status": ours["free_run_status"],
        "state_variance": {
            s: float(v)
            for s, v in zip(
                STATES, np.var(np.asarray(ident.dataset.states[1:]), axis=0)
            )
        },
    }


#: The persistently exciting design used beyond the paper (chosen so that both mass
#: conventions stay well inside the springs' wells: max |x| < 0.9 m).
MULTISINE = dict(n_tones=39, f_max=3.0, amplitude=0.5)


def multisine_design(n_samples: int, dt: float = paper.TE) -> dict:
    """`MULTISINE`, with fewer tones when a short run has fewer frequency lines
    (also the input of `jaxcmsd simulate --multisine`)."""
    lines = int(MULTISINE["f_max"] * n_samples * dt)
    return MULTISINE | {"n_tones": min(MULTISINE["n_tones"], max(1, lines // 2 - 1))}


def beyond_paper(convention: str, n_samples: int, dtype, key) -> dict:
    """Multisine identification, degree-3 unique-monomial structure with B1 against the
    paper's structure on the same data, judged on a fresh validation multisine."""
    params = CMSDParams.paper(convention)
    k_id, k_val = jax.random.split(key)
    x0 = jnp.asarray(PAPER_X0, dtype)
    design = multisine_design(n_samples)
    u_id = multisine(k_id, n_samples, paper.TE, dtype=dtype, **design)
    u_val = multisine(k_val, n_samples, paper.TE, dtype=dtype, **design)
    data = run_experiment(params, x0, u_id, paper.TE)
    val = run_experiment(params, x0, u_val, paper.TE)
    a, b = linearised_plant(params, dtype)
    _, bd = zoh_discretise(a, b, paper.TE)
    out = {"convention": convention, "excitation": design | {"n_samples": n_samples}}
    models = {}
    for label, structure in (
        ("degree3_unique_B1", Structure.unique(4, 2, 3, 1)),
        ("paper_structure", Structure.paper()),
    ):
        model, _ = identify(data, structure)
        diag = regressor_diagnostics(
            structure.regressors(data.states, data.inputs), structure.column_names()
        )
        fit = evaluate_model(model, val)
        b0 = np.asarray(model.B[0])
        out[label] = {
            "n_params": structure.n_params,
            "rank": diag.rank,
            "condition": diag.to_json()["condition"],
            "validation": _fit_json(fit),
            "B0": b0.tolist(),
            "B0_relative_error": float(np.linalg.norm(b0 - bd) / np.linalg.norm(bd)),
        }
        models[label] = model
    out["B0_exact_zoh"] = np.asarray(bd).tolist()
    return out, data, models


def noise_study(
    convention: str,
    n_samples: int,
    dtype,
    key,
    *,
    stds=(1e-4, 1e-3),
    forgettings=(1.0, 0.999, 0.99),
    n_realisations: int = 100,
) -> dict:
    """Bias and spread of B0 (degree-3 structure) over seeded noise realisations,
    vmapped, for each noise level and forgetting factor."""
    params = CMSDParams.paper(convention)
    design = multisine_design(n_samples)
    u = multisine(jax.random.key(0), n_samples, paper.TE, dtype=dtype, **design)
    data = run_experiment(params, jnp.asarray(PAPER_X0, dtype), u, paper.TE)
    a, b = linearised_plant(params, dtype)
    _, bd = zoh_discretise(a, b, paper.TE)
    bd = np.asarray(bd)
    structure = Structure.unique(4, 2, 3, 1)

    @eqx.filter_jit
    def estimates(keys, std, lam):
        def one(k):
            noisy = add_measurement_noise(data, std, k)
            model, result = identify(noisy, structure, forgetting=lam, throw=False)
            return model.B[0], result.ok

        return jax.vmap(one)(keys)

    keys = jax.random.split(key, n_realisations)
    rows = []
    for std in stds:
        for lam in forgettings:
            # Every lam is passed traced: one compiled program for the six rows
            # (lam = 1 traced adds lam^k = 1 and (1 - 1) P0^-1 = 0, so it gives the
            # plain-RLS sums; the report's values agree to the last digit).
            b0, ok = estimates(keys, jnp.asarray(std, dtype), jnp.asarray(lam, dtype))
            b0, ok = np.asarray(b0), np.asarray(ok)
            good = b0[ok]
            scale = np.abs(bd).max()
            rows.append(
                {
                    "noise_std": std,
                    "forgetting": lam,
                    "realisations": int(ok.size),
                    "failed": int((~ok).sum()),
                    "B0_bias_rel": float(np.abs(good.mean(0) - bd).max() / scale),
                    "B0_spread_rel": float(good.std(0).max() / scale),
                    "b0_21": {
                        "truth": float(bd[1, 0]),
                        "mean": float(good[:, 1, 0].mean()),
                        "std": float(good[:, 1, 0].std()),
                    },
                    "b0_42": {
                        "truth": float(bd[3, 1]),
                        "mean": float(good[:, 3, 1].mean()),
                        "std": float(good[:, 3, 1].std()),
                    },
                }
            )
    return {
        "convention": convention,
        "structure": "degree3_unique_B1",
        "note": (
            "Noise is added to the measured states, so it enters both regressors "
            "and targets (errors in variables): least squares is biased, and the "
            "bias grows with the noise. A forgetting factor below 1 shortens the "
            "memory (~1/(1-lam) samples), which widens the spread."
        ),
        "rows": rows,
    }
