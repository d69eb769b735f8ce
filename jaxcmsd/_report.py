"""The `jaxcmsd reproduce` pipeline: run the paper's study stage by stage and write
the data, the figures and `report.json` into one folder."""

import dataclasses
import platform
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from . import _studies, paper
from ._io import _atomic_write, save_json, save_npz
from ._plant import CMSDParams


@dataclasses.dataclass(frozen=True)
class ReproduceConfig:
    """What `jaxcmsd reproduce` runs. `quick` shrinks every stage for smoke tests.

    `precision` must be float64. In float32 the paper's own identification cannot
    run: its regressor has rank 13 of 19, so the information matrix
    ``P0^-1 + Psi^T Psi`` has eigenvalues from 1e-6 (the prior, in the six unmeasured
    directions) to ~1e3, a condition number ~1e9 beyond single precision, and RLS
    reports it not positive definite (measured). The library itself runs in float32
    wherever the problem allows it (simulation, identification on persistently
    exciting data, control; see the tests).
    """

    quick: bool = False
    precision: str = "float64"
    n_samples: int = 3000
    n_realisations: int = 100
    seed: int = 0
    roa_grid: int = 41
    roa_extent: float = 6.0
    control_steps: int = 3000
    tuning_train: int = 32
    tuning_test: int = 96
    tuning_iterations: int = 7
    tuning_seeds: int = 5
    tuning_learning_rate: float = 0.1

    def __post_init__(self):
        if self.precision != "float64":
            raise ValueError(
                f"precision must be 'float64' (see ReproduceConfig), got "
                f"{self.precision!r}"
            )
        if self.quick:
            object.__setattr__(self, "n_samples", min(self.n_samples, 500))
            object.__setattr__(self, "n_realisations", min(self.n_realisations, 8))
            object.__setattr__(self, "roa_grid", min(self.roa_grid, 7))
            object.__setattr__(self, "control_steps", min(self.control_steps, 1000))
            object.__setattr__(self, "tuning_train", min(self.tuning_train, 8))
            object.__setattr__(self, "tuning_test", min(self.tuning_test, 16))
            object.__setattr__(
                self, "tuning_iterations", min(self.tuning_iterations, 2)
            )
            object.__setattr__(self, "tuning_seeds", min(self.tuning_seeds, 2))
        for name in ("tuning_train", "tuning_test", "tuning_seeds"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.tuning_iterations < 0:
            raise ValueError(
                f"tuning_iterations must be >= 0, got {self.tuning_iterations}"
            )


class _Stages:
    """Prints each stage as it starts and ends, with its time; keeps the timings."""

    def __init__(self, stream):
        self.timings = {}
        self.stream = stream

    def run(self, name, fn, *args, **kwargs):
        print(f"[jaxcmsd] {name} ...", end="", flush=True, file=self.stream)
        start = time.perf_counter()
        out = fn(*args, **kwargs)
        out = jax.block_until_ready(out)
        elapsed = time.perf_counter() - start
        self.timings[name] = round(elapsed, 3)
        print(f" done in {elapsed:.2f} s", flush=True, file=self.stream)
        return out


def _versions():
    import diffrax
    import equinox
    import optax

    from . import __version__

    return {
        "jaxcmsd": __version__,
        "python": platform.python_version(),
        "jax": jax.__version__,
        "diffrax": diffrax.__version__,
        "equinox": equinox.__version__,
        "optax": optax.__version__,
        "numpy": np.__version__,
        "backend": jax.default_backend(),
        "default_float": str(jax.numpy.asarray(0.0).dtype),
    }


def _params_json(params: CMSDParams) -> dict:
    return {f.name: float(getattr(params, f.name)) for f in dataclasses.fields(params)}


def reproduce(
    out_dir, config: ReproduceConfig = ReproduceConfig(), stream=None
) -> dict:
    """Run the pipeline and write its files into `out_dir`; return the report dict.

    Files: ``paper_experiment_<convention>.npz`` (states, inputs, dt, parameters),
    ``fig_open_loop.png``, ``fig2_x1.png``, ``fig3_x2.png``, ``fig4_control.png``,
    ``fig5_closed_loop.png``, ``fig_region_of_attraction.png``,
    ``fig_tuning_history.png``, ``fig_tuning_trajectories.png``, ``report.json`` and
    ``report.md``.
    """
    stream = sys.stdout if stream is None else stream
    dtype = jnp.dtype(config.precision)
    if jnp.asarray(0.0, dtype).dtype != dtype:
        raise ValueError(
            "precision float64 needs 64-bit JAX: enable it in your script (or set "
            "JAX_ENABLE_X64=1), as the `jaxcmsd` command does"
        )
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    stages = _Stages(stream)
    start = time.perf_counter()
    n = config.n_samples

    # 1. The paper's experiment and identification, in both mass conventions.
    idents, experiment = {}, {}
    for convention in ("printed", "table3"):
        ident = stages.run(
            f"paper experiment + RLS, paper structure ({convention} convention)",
            _studies.identify_paper,
            convention,
            n,
            dtype,
        )
        idents[convention] = ident
        data = ident.dataset
        params = CMSDParams.paper(convention)
        fname = f"paper_experiment_{convention}.npz"
        save_npz(
            out / fname,
            {"states": data.states, "inputs": data.inputs, "dt": data.dt},
            meta={"convention": convention, "params": _params_json(params)},
        )
        states = np.asarray(data.states)
        experiment[convention] = {
            "params": _params_json(params),
            "file": fname,
            "max_abs_state": np.max(np.abs(states), axis=0).tolist(),
            "final_state": states[-1].tolist(),
        }
    table2 = {c: _studies.table2(i) for c, i in idents.items()}
    table3 = {c: _studies.table3(i) for c, i in idents.items()}
    diagnostics = {c: i.diagnostics.to_json() for c, i in idents.items()}
    diagnostics["explanation"] = _DIAGNOSTICS_EXPLANATION

    # 2. Beyond the paper: persistently exciting input, degree-3 structure, noise.
    beyond, _, models = stages.run(
        "multisine identification, degree 3 vs paper structure",
        _studies.beyond_paper,
        "printed",
        n,
        dtype,
        jax.random.key(config.seed),
    )
    noise = stages.run(
        "noise study (vmapped RLS over seeded realisations)",
        _studies.noise_study,
        "printed",
        n,
        dtype,
        jax.random.key(config.seed + 1),
        n_realisations=config.n_realisations,
    )

    # 3. Control: K1, K2, K3; the paper's loop; the region of attraction.
    from . import _control_studies as cs

    ms_models = stages.run(
        "multisine identification on the Table III plant: paper structure, degree 3",
        cs.multisine_models,
        n,
        dtype,
    )
    gains = stages.run(
        "design: dlqr K1 (eq. (18)), Kronecker gains K2, K3 (eq. (20))",
        cs.gains,
        idents[cs.CONVENTION].model,
        ms_models,
        dtype,
    )
    designs = cs.designs_for(gains)
    loop_designs = {
        k: designs[k]
        for k in (
            "printed K1",
            "printed K1 + printed K2",
            "printed K1 + our K2",
            "printed K1 + K2 of the paper-experiment model",
        )
    }
    closed_loop, loop_runs = stages.run(
        "the paper's closed loop on the true plant",
        cs.paper_loop,
        loop_designs,
        config.control_steps,
        dtype,
    )
    roa_designs = {
        k: designs[k]
        for k in (
            "printed K1",
            "printed K1 + printed K2",
            "paper-structure model: K1 + K2",
            "degree-3 model: K1",
            "degree-3 model: K1 + K2 + K3",
        )
    }
    roa, (roa_grid, roa_maps) = stages.run(
        f"region of attraction ({config.roa_grid}x{config.roa_grid} grid x "
        f"{len(roa_designs)} designs, vmapped)",
        cs.region_of_attraction,
        roa_designs,
        config.roa_grid,
        config.roa_extent,
        config.control_steps,
        dtype,
    )
    roa["finding"] = cs.roa_finding(roa)

    # 4. Tuning Q, R by gradient descent against the paper's weights.
    from . import _tuning_study as tst

    tuning, tuning_setup, tuning_figs = stages.run(
        f"tuning Q, R by Adam on the true plant (3 objectives x "
        f"{config.tuning_seeds} seeds, {config.tuning_train} training / "
        f"{config.tuning_test} validation + test states, {config.tuning_iterations} "
        "steps)",
        tst.tuning_comparison,
        ms_models["paper_structure"],
        n_train=config.tuning_train,
        n_test=config.tuning_test,
        iterations=config.tuning_iterations,
        seeds=config.tuning_seeds,
        learning_rate=config.tuning_learning_rate,
        dtype=dtype,
        seed=config.seed,
    )

    # 5. Figures.
    from ._plots import (
        plot_closed_loop_states,
        plot_control_signals,
        plot_identification,
        plot_open_loop,
        plot_region_of_attraction,
        plot_tuning_history,
    )

    paper_ident = idents["printed"]
    data = paper_ident.dataset
    runs = {
        "paper structure, RLS on the paper's input": paper_ident.model.simulate(
            data.states[0], data.inputs, return_status=True
        )[0],
        "degree 3, RLS on a multisine": models["degree3_unique_B1"].simulate(
            data.states[0], data.inputs, return_status=True
        )[0],
    }

    def figures():
        plot_open_loop(
            {f"{c} convention": i.dataset for c, i in idents.items()},
            out / "fig_open_loop.png",
        )
        for state, fname, label in ((0, "fig2_x1.png", "x1"), (2, "fig3_x2.png", "x2")):
            plot_identification(
                data.ts,
                data.states,
                runs,
                state,
                out / fname,
                f"Open loop {label}: plant vs free-run models (printed convention)",
            )

        loop_ts = np.arange(config.control_steps + 1) * paper.TE
        # Failed runs (they escape: |u| ~ 1e10) would flatten the others' curves;
        # they are in the report's table.
        shown = {k: r for k, r in loop_runs.items() if int(r.status) == 0}
        plot_control_signals(loop_ts, shown, out / "fig4_control.png")
        plot_closed_loop_states(loop_ts, shown, out / "fig5_closed_loop.png")
        plot_region_of_attraction(
            roa_grid,
            roa_maps,
            out / "fig_region_of_attraction.png",
            horizon_s=config.control_steps * paper.TE,
        )
        plot_tuning_history(tuning_figs["histories"], out / "fig_tuning_history.png")
        traj = tuning_figs["trajectories"]
        n_traj = next(iter(traj.values())).inputs.shape[1]
        plot_closed_loop_states(
            np.arange(n_traj + 1) * paper.TE,
            {k: jax.tree.map(lambda a: a[0], r) for k, r in traj.items()},
            out / "fig_tuning_trajectories.png",
            "Settling objective: paper vs tuned Q, R (a test-set initial state)",
        )

    stages.run("figures", figures)
    stages.timings["total"] = round(time.perf_counter() - start, 3)
    report = {
        "experiment": experiment,
        "table2": table2,
        "table3": table3,
        "diagnostics": diagnostics,
        "beyond_paper": beyond,
        "noise_study": noise,
        "K1": gains["json"],
        "K2": gains["k2_json"],
        "closed_loop": closed_loop,
        "region_of_attraction": roa,
        "tuning": tuning,
        "tuning_setup": {**tuning_setup, "finding": tst.tuning_finding(tuning)},
        "figures": {
            "open_loop": "fig_open_loop.png",
            "fig2_x1": "fig2_x1.png",
            "fig3_x2": "fig3_x2.png",
            "fig4_control": "fig4_control.png",
            "fig5_closed_loop": "fig5_closed_loop.png",
            "region_of_attraction": "fig_region_of_attraction.png",
            "tuning_history": "fig_tuning_history.png",
            "tuning_trajectories": "fig_tuning_trajectories.png",
        },
        "timings": stages.timings,
        "versions": _versions(),
        "config": dataclasses.asdict(config),
    }
    save_json(out / "report.json", report)
    from ._markdown import report_markdown

    _atomic_write(
        out / "report.md", lambda f: f.write(report_markdown(report).encode())
    )
    print(f"[jaxcmsd] wrote {out / 'report.json'} and {out / 'report.md'}", file=stream)
    return report


_DIAGNOSTICS_EXPLANATION = (
    "The paper's input has u2 = 0.6 u1 at every sample and its structure holds x1·x2 "
    "twice, so six directions of the 19-dimensional parameter space are not measured "
    "by the data at all. Along them RLS keeps what the prior (P0 = 1e6 I, theta0 = 0) "
    "says: only the combination b0_r1 + 0.6 b0_r2 of each row of B0 is identified, "
    "and the split between b0_r1 and b0_r2 is set by the prior, not by the plant. An "
    "LQR designed on that B0 rests on an input matrix the experiment never measured."
)
