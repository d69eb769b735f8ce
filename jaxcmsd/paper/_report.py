"""The reproduction pipeline (``jaxcmsd reproduce``): run the paper's studies stage by
stage, turn their typed results into ``report.json``, and write the data, the figures,
``report.json`` and ``report.md`` into one folder."""

import dataclasses
import os
import platform
import sys
import threading
import time
from pathlib import Path
from typing import TextIO

import jax
import jax.numpy as jnp
import numpy as np

import jaxcmsd as jc
from jaxcmsd.io import atomic_write, save_json, save_npz, staged_folder
from jaxcmsd.systems import CMSDParams

from . import (
    _adaptive_study as ads,
    _chains,
    _control_studies as cs,
    _studies,
    _tuning_study as tst,
)
from ._constants import CONTROL_CONVENTION
from ._figures import FIGURES, write_adaptive_figure, write_figures
from ._greybox_study import GreyboxStudy, greybox_study

__all__ = ["ReproduceConfig", "Reproduction", "experiment_file", "reproduce"]


@dataclasses.dataclass(frozen=True)
class ReproduceConfig:
    """What `jaxcmsd reproduce` runs. `quick` shrinks every stage for smoke tests.

    **Fields** (a frozen dataclass; the defaults are the full reproduction):

    - `quick`: cap every size below at a small value (e.g. `n_samples` at 500,
      `roa_grid` at 7, `control_steps` at 1000, `tuning_iterations` at 2), applied
      when the config is made, so the config holds the sizes that run.
    - `precision`: ``"float64"``, the only value accepted (below).
    - `n_samples`: samples of the paper's experiment and of the other
      identification and gray-box studies (the paper's 3000).
    - `n_realisations`: noise realisations of the noise study.
    - `seed`: the seed of every random stage's PRNG keys.
    - `roa_grid`, `roa_extent`: the region of attraction's grid, `roa_grid` x
      `roa_grid` initial displacements ``(x1, 0, x2, 0)`` over
      ``[-roa_extent, roa_extent]^2`` (the output-feedback study uses the same
      extent).
    - `control_steps`: samples of every closed-loop run of the control studies.
    - `tuning_train`, `tuning_test`, `tuning_iterations`, `tuning_seeds`,
      `tuning_learning_rate`: the tuning of Q, R by Adam: training initial states,
      validation and test states (each), Adam steps, seeds, and Adam's learning
      rate.
    - `greybox_replicates`: noisy replicates of the gray-box coverage study.
    - `output_feedback_grid`: grid points per coordinate of the output-feedback
      study.
    - `adaptive_scenarios`: scenarios per plant change of the adaptive study;
      `adaptive_tuning_iterations`, `adaptive_tuning_train`,
      `adaptive_tuning_test`, `adaptive_tuning_seeds`: the tuning of the adaptive
      law (0 iterations: none).
    - `processes`: 1 or 2 (below).

    Every field is checked when the config is made (so `reproduce` fails before its
    first stage, not after it).

    `precision` must be float64. In float32 the paper's own identification cannot
    run: its regressor has rank 13 of 19, so the information matrix
    ``P0^-1 + Psi^T Psi`` has eigenvalues from 1e-6 (the prior, in the six unmeasured
    directions) to ~1e3, a condition number ~1e9 beyond single precision, and RLS
    reports it not positive definite (measured). The library itself runs in float32
    wherever the problem allows it (simulation, identification on persistently
    exciting data, control; see the tests).

    `processes` (1 or 2, default 2): the pipeline is two independent chains of
    stages (the identification and control studies; the gray-box and adaptive
    studies). With 2 the second runs in a second Python process at the same time
    as the first, so that on a machine with two cores or more the run takes about
    the longer chain's time instead of the sum; with 1 one after the other, in this
    process. The results do not depend on it.

    **Raises:** `ValueError` naming the field: a `precision` other than
    ``"float64"``; a size that is not an int (a `bool` included); `tuning_train`,
    `tuning_test`, `tuning_seeds`, `greybox_replicates`, `output_feedback_grid`,
    `adaptive_scenarios`, `adaptive_tuning_train`, `adaptive_tuning_test` or
    `adaptive_tuning_seeds` below 1; `tuning_iterations` or
    `adaptive_tuning_iterations` below 0; a `roa_extent` or `tuning_learning_rate`
    that is not a finite number > 0; `processes` other than 1 or 2.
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
    greybox_replicates: int = 200
    output_feedback_grid: int = 21
    adaptive_scenarios: int = 500
    adaptive_tuning_iterations: int = 8
    adaptive_tuning_train: int = 8
    adaptive_tuning_test: int = 32
    adaptive_tuning_seeds: int = 2
    processes: int = 2

    def __post_init__(self):
        if self.precision != "float64":
            raise ValueError(
                f"precision must be 'float64' (see ReproduceConfig), got "
                f"{self.precision!r}"
            )
        for name in (
            "n_samples",
            "n_realisations",
            "seed",
            "roa_grid",
            "control_steps",
            "tuning_train",
            "tuning_test",
            "tuning_iterations",
            "tuning_seeds",
            "greybox_replicates",
            "output_feedback_grid",
            "adaptive_scenarios",
            "adaptive_tuning_iterations",
            "adaptive_tuning_train",
            "adaptive_tuning_test",
            "adaptive_tuning_seeds",
            "processes",
        ):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise ValueError(f"{name} must be an int, got {value!r}")
        for name in ("roa_extent", "tuning_learning_rate"):
            value = getattr(self, name)
            if (
                isinstance(value, bool)
                or not isinstance(value, (int, float, np.integer, np.floating))
                or not np.isfinite(value)
                or value <= 0
            ):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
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
            object.__setattr__(
                self, "greybox_replicates", min(self.greybox_replicates, 16)
            )
            object.__setattr__(
                self, "output_feedback_grid", min(self.output_feedback_grid, 5)
            )
            object.__setattr__(
                self, "adaptive_scenarios", min(self.adaptive_scenarios, 8)
            )
            for name, most in (("adaptive_tuning_iterations", 1),
                               ("adaptive_tuning_train", 2),
                               ("adaptive_tuning_test", 2),
                               ("adaptive_tuning_seeds", 1)):  # fmt: skip
                object.__setattr__(self, name, min(getattr(self, name), most))
        for name in (
            "tuning_train",
            "tuning_test",
            "tuning_seeds",
            "greybox_replicates",
            "output_feedback_grid",
            "adaptive_scenarios",
            "adaptive_tuning_train",
            "adaptive_tuning_test",
            "adaptive_tuning_seeds",
        ):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("tuning_iterations", "adaptive_tuning_iterations"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.processes not in (1, 2):
            raise ValueError(f"processes must be 1 or 2, got {self.processes}")


def _printer(stream):
    """`say` for `Stages`: one whole line at a time on `stream` (two chains'
    messages, from two threads, never interleave within a line)."""
    lock = threading.Lock()

    def say(text):
        with lock:
            print(f"[jaxcmsd] {text}", flush=True, file=stream)

    return say


def _versions() -> dict:
    import diffrax
    import equinox
    import optax

    return {
        "jaxcmsd": jc.__version__,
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


def experiment_file(convention: str) -> str:
    """The file name of the paper's experiment in `convention`."""
    return f"paper_experiment_{convention}.npz"


def _experiment_json(ident: _studies.PaperIdentification) -> dict:
    states = np.asarray(ident.dataset.states)
    return {
        "params": _params_json(CMSDParams.paper(ident.convention)),
        "file": experiment_file(ident.convention),
        "max_abs_state": np.max(np.abs(states), axis=0).tolist(),
        "final_state": states[-1].tolist(),
    }


@dataclasses.dataclass(frozen=True)
class Reproduction:
    """Everything a reproduction computed, as the studies' typed results.

    **Fields:** `config`; `identifications` (mass convention -> the paper's
    experiment and its identification); `beyond_paper`; `noise_study`;
    `multisine_models` (of the control study); `gains`; `closed_loop`;
    `region_of_attraction`; `tuning`; `output_feedback` and `adaptive` (control
    from measurements); `figures` (report name -> file name);
    `timings` (stage -> seconds); `versions`. `to_json()` is ``report.json``.
    """

    config: ReproduceConfig
    identifications: dict[str, _studies.PaperIdentification]
    beyond_paper: _studies.BeyondPaper
    noise_study: _studies.NoiseStudy
    greybox: GreyboxStudy
    multisine_models: cs.MultisineModels
    gains: cs.Gains
    closed_loop: cs.PaperLoop
    region_of_attraction: cs.RegionOfAttractionStudy
    tuning: tst.TuningComparison
    output_feedback: ads.OutputFeedbackStudy
    adaptive: ads.AdaptiveStudy
    figures: dict[str, str]
    timings: dict[str, float]
    versions: dict[str, str]

    def to_json(self) -> dict:
        """The report, as written to ``report.json``."""
        idents = self.identifications
        diagnostics = {c: i.diagnostics.to_json() for c, i in idents.items()}
        diagnostics["explanation"] = _DIAGNOSTICS_EXPLANATION
        return {
            "experiment": {c: _experiment_json(i) for c, i in idents.items()},
            "table2": {c: _studies.table2(i).to_json() for c, i in idents.items()},
            "table3": {c: _studies.table3(i).to_json() for c, i in idents.items()},
            "diagnostics": diagnostics,
            "beyond_paper": self.beyond_paper.to_json(),
            "noise_study": self.noise_study.to_json(),
            "greybox": self.greybox.to_json(),
            "K1": self.gains.k1.to_json(),
            "K2": self.gains.k2.to_json(),
            "closed_loop": self.closed_loop.to_json(),
            "region_of_attraction": self.region_of_attraction.to_json(),
            "tuning": [o.to_json() for o in self.tuning.objectives],
            "tuning_setup": {
                **self.tuning.setup.to_json(),
                "finding": self.tuning.finding,
            },
            "output_feedback": self.output_feedback.to_json(),
            "adaptive": self.adaptive.to_json(),
            "figures": dict(self.figures),
            "timings": dict(self.timings),
            "versions": dict(self.versions),
            "config": dataclasses.asdict(self.config),
        }


#: The designs of the paper's closed loop (Figures 4-5) and of the region of
#: attraction, among `designs_for`'s.
_LOOP_DESIGNS = (
    "printed K1",
    "printed K1 + printed K2",
    "printed K1 + our K2",
    "printed K1 + K2 of the paper-experiment model",
)
#: Output feedback beside state feedback: the printed K1 and the degree-3 model's
#: K1 + K2 + K3 (its observer predicts with the same model).
_OUTPUT_FEEDBACK_DESIGNS = ("printed K1", "degree-3 model: K1 + K2 + K3")
_ROA_DESIGNS = (
    "printed K1",
    "printed K1 + printed K2",
    "paper-structure model: K1 + K2",
    "degree-3 model: K1",
    "degree-3 model: K1 + K2 + K3",
)


def _identification_and_control(stages, config, n, dtype, out):
    """The first chain: the paper's identification, beyond it, and the control
    studies (they need its models and gains)."""
    idents = _paper_identifications(stages, n, dtype, out)
    beyond, noise = _beyond_the_paper(stages, config, n, dtype)
    control = _control(stages, config, n, dtype, idents)
    tuning = _tuning(stages, config, dtype, control["multisine_models"])
    figures = stages.run(
        "figures",
        write_figures,
        out,
        identifications=idents,
        beyond=beyond,
        closed_loop=control["closed_loop"],
        region=control["region_of_attraction"],
        tuning=tuning,
        control_steps=config.control_steps,
        output_feedback=control["output_feedback"],
    )
    return dict(
        figures=figures,
        identifications=idents,
        beyond_paper=beyond,
        noise_study=noise,
        **control,
        tuning=tuning,
    )


def _paper_identifications(stages, n, dtype, out) -> dict:
    """1. The paper's experiment and identification, in both mass conventions (each
    experiment also written to `out`)."""
    idents = {}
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
        save_npz(
            out / experiment_file(convention),
            {"states": data.states, "inputs": data.inputs, "dt": data.dt},
            meta={
                "convention": convention,
                "params": _params_json(CMSDParams.paper(convention)),
            },
        )
    return idents


def _beyond_the_paper(stages, config, n, dtype) -> tuple:
    """2. Beyond the paper: persistently exciting input, degree-3 structure, noise."""
    beyond = stages.run(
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
    return beyond, noise


def _control(stages, config, n, dtype, idents) -> dict:
    """3. Control: K1, K2, K3; the paper's loop; the region of attraction; and 5a,
    control from measurements: output feedback. Returns the results by their names
    in `Reproduction`."""
    ms_models = stages.run(
        "multisine identification on the Table III plant: paper structure, degree 3",
        cs.multisine_models,
        n,
        dtype,
    )
    gains = stages.run(
        "design: dlqr K1 (eq. (18)), Kronecker gains K2, K3 (eq. (20))",
        cs.gains,
        idents[CONTROL_CONVENTION].model,
        ms_models,
        dtype,
    )
    designs = cs.designs_for(gains)
    closed_loop = stages.run(
        "the paper's closed loop on the true plant",
        cs.paper_loop,
        {k: designs[k] for k in _LOOP_DESIGNS},
        config.control_steps,
        dtype,
    )
    region = stages.run(
        f"region of attraction ({config.roa_grid}x{config.roa_grid} grid x "
        f"{len(_ROA_DESIGNS)} designs, vmapped)",
        cs.region_of_attraction,
        {k: designs[k] for k in _ROA_DESIGNS},
        config.roa_grid,
        config.roa_extent,
        config.control_steps,
        dtype,
    )
    output_feedback = stages.run(
        f"output feedback: observer on x1, x2 vs the state "
        f"({config.output_feedback_grid}x{config.output_feedback_grid} grid x "
        f"{len(_OUTPUT_FEEDBACK_DESIGNS)} designs x 2, vmapped)",
        ads.output_feedback,
        {k: designs[k] for k in _OUTPUT_FEEDBACK_DESIGNS},
        ms_models.degree3,
        config.output_feedback_grid,
        config.roa_extent,
        config.control_steps,
        dtype,
        config.seed,
    )
    return dict(
        multisine_models=ms_models,
        gains=gains,
        closed_loop=closed_loop,
        region_of_attraction=region,
        output_feedback=output_feedback,
    )


def _tuning(stages, config, dtype, ms_models):
    """4. Tuning Q, R by gradient descent against the paper's weights, on the
    paper's structure identified from a multisine."""
    return stages.run(
        f"tuning Q, R by Adam on the true plant (3 objectives x "
        f"{config.tuning_seeds} seeds, {config.tuning_train} training / "
        f"{config.tuning_test} validation + test states, "
        f"{config.tuning_iterations} steps)",
        tst.tuning_comparison,
        ms_models.paper_structure,
        n_train=config.tuning_train,
        n_test=config.tuning_test,
        iterations=config.tuning_iterations,
        seeds=config.tuning_seeds,
        learning_rate=config.tuning_learning_rate,
        dtype=dtype,
        seed=config.seed,
    )


def _greybox_and_adaptive(stages, config, n, dtype, out):
    """The second chain: the gray-box and adaptive studies (they use no other
    stage's results; `reproduce` may run them in a second process)."""
    greybox = stages.run(
        f"gray-box: Table I from the paper's experiment by simulation error, "
        f"coverage over {config.greybox_replicates} noisy replicates (vmapped), "
        "the plant Table III implies",
        greybox_study,
        n,
        config.greybox_replicates,
        dtype,
        config.seed,
    )
    # 5b. Control from measurements: the adaptive LQR and its tuning.
    adaptive = stages.run(
        f"adaptive LQR vs fixed K1 and oracle ({config.adaptive_scenarios} "
        f"scenarios x 2 changes, vmapped); its forgetting, dither and weights "
        f"tuned by Adam ({config.adaptive_tuning_seeds} seeds x "
        f"{config.adaptive_tuning_iterations} steps)",
        ads.adaptive_study,
        config.adaptive_scenarios,
        dtype,
        config.seed,
        tune_iterations=config.adaptive_tuning_iterations,
        tune_train=config.adaptive_tuning_train,
        tune_test=config.adaptive_tuning_test,
        tune_seeds=config.adaptive_tuning_seeds,
    )
    figure = stages.run(
        "figure of the adaptive study", write_adaptive_figure, out, adaptive
    )
    return dict(greybox=greybox, adaptive=adaptive, figures=figure)


def reproduce(
    out_dir: str | os.PathLike[str],
    config: ReproduceConfig = ReproduceConfig(),
    stream: TextIO | None = None,
) -> Reproduction:
    """Run the pipeline and write its files into `out_dir`; return its results
    (`Reproduction.to_json()` is what ``report.json`` holds).

    Files: ``paper_experiment_<convention>.npz`` (states, inputs, dt, parameters),
    ``fig_open_loop.png``, ``fig2_x1.png``, ``fig3_x2.png``, ``fig4_control.png``,
    ``fig5_closed_loop.png``, ``fig_region_of_attraction.png``,
    ``fig_tuning_history.png``, ``fig_tuning_trajectories.png``,
    ``fig_output_feedback_roa.png``, ``fig_adaptive.png``, ``report.json`` and
    ``report.md``. They are written into a staging folder and moved into `out_dir`
    together at the end, ``report.json`` last (`jaxcmsd.io.staged_folder`): an
    error, Ctrl-C or SIGTERM leaves an earlier run in `out_dir` as it was, and a
    folder without ``report.json`` is an unfinished run.

    **Arguments:**

    - `out_dir`: the folder to write into (created if missing); files of it that
      the run does not write are left alone.
    - `config`: a [`jaxcmsd.paper.ReproduceConfig`][] (default: the full
      reproduction).
    - `stream`: where the stage messages (``[jaxcmsd] ...`` lines) go, a text file;
      default `sys.stdout`.

    **Returns:** a [`jaxcmsd.paper.Reproduction`][], the studies' typed results;
    `to_json()` gives the dict written to ``report.json``.

    **Raises:** `ValueError` before any stage if JAX is not in 64-bit mode
    (``jax_enable_x64``; the `jaxcmsd` command enables it); whatever a stage
    raises, also from the second process with `processes=2` (its traceback added
    as a note), or `RuntimeError` if that process dies (killed, out of memory);
    `ValueError` or `OSError` if the files cannot be moved into `out_dir` (as
    [`jaxcmsd.io.staged_folder`][]). An error before the move (Ctrl-C included)
    leaves the previous run in `out_dir` as it was; a failed move leaves it
    unfinished (without ``report.json``).

    **Example:**

    ```python
    import jax
    from jaxcmsd.paper import ReproduceConfig, reproduce

    with jax.enable_x64(True):  # the reproduction runs in float64
        result = reproduce("results", ReproduceConfig(quick=True))  # small sizes
    report = result.to_json()  # what results/report.json holds
    ```
    """
    stream = sys.stdout if stream is None else stream
    dtype = jnp.dtype(config.precision)
    if jnp.asarray(0.0, dtype).dtype != dtype:
        raise ValueError(
            "precision float64 needs 64-bit JAX: enable it in your script (or set "
            "JAX_ENABLE_X64=1), as the `jaxcmsd` command does"
        )
    # Every file goes into a staging folder inside `out_dir`, and all are moved in
    # at the end, report.json last: the folder is always the previous complete run,
    # this one, or (without report.json) clearly unfinished.
    with staged_folder(Path(out_dir), "report.json") as staging:
        result = _reproduce(staging, config, stream, dtype)
    out = Path(out_dir)
    print(f"[jaxcmsd] wrote {out / 'report.json'} and {out / 'report.md'}", file=stream)
    return result


def _reproduce(out: Path, config: ReproduceConfig, stream, dtype) -> Reproduction:
    start = time.perf_counter()
    n = config.n_samples

    # Two independent chains of stages (see `_chains`): the second runs in a
    # second process at the same time as the first (`config.processes` = 2), or
    # after it (1).
    stages = _chains.Stages(_printer(stream))
    second = (stages, config, n, dtype, out)
    remote = None
    if config.processes == 2:
        remote = _chains.RemoteChain(
            f"{__name__}:_greybox_and_adaptive",
            second[1:],
            stages,
            "gray-box and adaptive studies",
        )
    try:
        studies = _identification_and_control(stages, config, n, dtype, out)
        if remote is None:
            more = _greybox_and_adaptive(*second)
        else:
            more, timings = remote.result()
            stages.timings.update(timings)
        figures = {**studies.pop("figures"), **more.pop("figures")}
        studies.update(more)
    except _chains.Cancelled:
        remote.result()  # raises the second chain's error, which stopped this one
        raise
    finally:
        if remote is not None:  # this chain failed or was interrupted: stop it
            remote.stop()

    timings = dict(stages.timings)
    timings["total"] = round(time.perf_counter() - start, 3)
    result = Reproduction(
        config=config,
        **studies,
        # In FIGURES' order, whichever process drew each.
        figures={k: v for k, v in FIGURES.items() if k in figures},
        timings=timings,
        versions=_versions(),
    )
    report = result.to_json()
    save_json(out / "report.json", report)
    from ._markdown import report_markdown

    atomic_write(out / "report.md", lambda f: f.write(report_markdown(report).encode()))
    return result


_DIAGNOSTICS_EXPLANATION = (
    "The paper's input has u2 = 0.6 u1 at every sample and its structure holds x1·x2 "
    "twice, so six directions of the 19-dimensional parameter space are not measured "
    "by the data at all. Along them RLS keeps what the prior (P0 = 1e6 I, theta0 = 0) "
    "says: only the combination b0_r1 + 0.6 b0_r2 of each row of B0 is identified, "
    "and the split between b0_r1 and b0_r2 is set by the prior, not by the plant. An "
    "LQR designed on that B0 rests on an input matrix the experiment never measured."
)
