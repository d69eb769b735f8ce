"""The reproduction's figures, drawn with `jaxcmsd.plot` where it fits (matplotlib is
an optional dependency: ``pip install 'jaxcmsd[plots]'``).

Each figure is a `matplotlib.figure.Figure` made directly, not through pyplot: saving
a PNG needs no GUI, so nothing here selects a backend (a notebook that runs the
reproduction keeps its own) and no figure stays registered with pyplot. The paper's
titles are added to what `jaxcmsd.plot` returns; each figure is written atomically
(`jaxcmsd.io.atomic_write`) and closed once saved.
"""

import math
import os
from pathlib import Path

import jax
import numpy as np
from jaxtyping import ArrayLike, Int, Real

import jaxcmsd as jc
import jaxcmsd.plot as jplot
from jaxcmsd.io import atomic_write

from ._adaptive_study import AdaptiveStudy, OutputFeedbackStudy
from ._constants import ADAPTIVE_T_CHANGE, TE
from ._control_studies import PaperLoop, RegionOfAttractionStudy
from ._studies import BeyondPaper, PaperIdentification
from ._tuning_study import TuningComparison

__all__ = [
    "FIGURES",
    "plot_adaptive",
    "plot_closed_loop_states",
    "plot_control_signals",
    "plot_identification",
    "plot_open_loop",
    "plot_region_of_attraction",
    "plot_tuning_history",
    "write_adaptive_figure",
    "write_figures",
]

#: The figures of a reproduction: report name -> file name.
FIGURES = {
    "open_loop": "fig_open_loop.png",
    "fig2_x1": "fig2_x1.png",
    "fig3_x2": "fig3_x2.png",
    "fig4_control": "fig4_control.png",
    "fig5_closed_loop": "fig5_closed_loop.png",
    "region_of_attraction": "fig_region_of_attraction.png",
    "tuning_history": "fig_tuning_history.png",
    "tuning_trajectories": "fig_tuning_trajectories.png",
    "output_feedback": "fig_output_feedback_roa.png",
    "adaptive": "fig_adaptive.png",
}

_LABELS = (r"$x_1$ (m)", r"$\Omega_1$ (m/s)", r"$x_2$ (m)", r"$\Omega_2$ (m/s)")


def _figure(figsize):
    """A new figure with constrained layout, outside pyplot."""
    try:
        from matplotlib.figure import Figure
    except ImportError as e:  # pragma: no cover - exercised without the extra
        raise ImportError(
            "figures need matplotlib: pip install 'jaxcmsd[plots]'"
        ) from e
    return Figure(figsize=figsize, layout="constrained")


def _save(fig, path) -> Path:
    """Write `fig` as a PNG atomically and close it."""
    try:
        return atomic_write(Path(path), lambda f: fig.savefig(f, format="png", dpi=110))
    finally:
        import matplotlib.pyplot as plt

        plt.close(fig)  # a no-op for a figure pyplot does not manage
        fig.clear()


def plot_open_loop(
    datasets: dict[str, jc.Dataset], path: str | os.PathLike[str]
) -> Path:
    """The open-loop states of one or more datasets (name -> `jaxcmsd.Dataset`)
    over time."""
    fig = _figure((8, 8))
    axes = fig.subplots(4, 1, sharex=True)
    for name, data in datasets.items():
        jplot.trajectory(
            np.asarray(data.ts),
            np.asarray(data.states),
            state_names=_LABELS,
            label=name,
            axes=axes,
        )
    axes[-1].set_xlabel("t (s)")
    fig.suptitle(
        "CMSD open loop, paper excitation u1 = sin(k pi Te)/3, u2 = sin(k pi Te)/5"
    )
    return _save(fig, path)


def plot_identification(
    ts: Real[ArrayLike, " T"],
    real: Real[ArrayLike, "T n"],
    models: dict[str, Real[ArrayLike, "T n"]],
    state: int,
    path: str | os.PathLike[str],
    title: str,
) -> Path:
    """Figures 2 and 3: one state of the real system beside the free run of each
    model (top) and the model's error (bottom), one column per model (name ->
    states `(T, 4)`)."""
    k = len(models)
    fig = _figure((4.4 * k, 5.6))
    axes = fig.subplots(2, k, sharex=True, squeeze=False)
    real = np.asarray(real)
    for j, (name, states) in enumerate(models.items()):
        jplot.identification_fit(
            np.asarray(ts),
            real[:, [state]],
            free_run=np.asarray(states)[:, [state]],
            state_names=[_LABELS[state]],
            axes=axes[:, j],
        )
        axes[0, j].set_title(name, fontsize=9)
        axes[1, j].set_xlabel("t (s)")
    fig.suptitle(title)
    return _save(fig, path)


def _transient(ax, ts):
    """The first 10 s (the transient; the rest is ~0)."""
    ax.set_xlabel("t (s)")
    ax.set_xlim(0, min(10.0, float(ts[-1])))


def plot_control_signals(
    ts: Real[ArrayLike, " T"], runs: dict[str, jc.Rollout], path: str | os.PathLike[str]
) -> Path:
    """Figure 4: the control signals u1, u2 of closed loops (name ->
    `jaxcmsd.Rollout`), zero-order hold."""
    fig = _figure((8, 5.5))
    axes = fig.subplots(2, 1, sharex=True)
    ts = np.asarray(ts)
    for name, out in runs.items():
        inputs = np.asarray(out.inputs)
        for i, ax in enumerate(axes):
            ax.step(ts[:-1], inputs[:, i], where="post", lw=1.1, label=name)
    for ax, label in zip(axes, ("$u_1$ (N)", "$u_2$ (N)")):
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, loc="upper right")
    _transient(axes[-1], ts)
    fig.suptitle("Figure 4: control signals on the true plant (Table III convention)")
    return _save(fig, path)


def plot_closed_loop_states(
    ts: Real[ArrayLike, " T"],
    runs: dict[str, jc.Rollout],
    path: str | os.PathLike[str],
    title: str = "Figure 5: closed-loop x1, x2 on the true plant",
) -> Path:
    """Figure 5: closed-loop x1 and x2 (name -> `jaxcmsd.Rollout`); also the tuning
    figure."""
    fig = _figure((8, 5.5))
    axes = fig.subplots(2, 1, sharex=True)
    ts = np.asarray(ts)
    for name, out in runs.items():
        jplot.trajectory(
            ts,
            np.asarray(out.states)[:, [0, 2]],
            state_names=(_LABELS[0], _LABELS[2]),
            label=name,
            axes=axes,
        )
    _transient(axes[-1], ts)
    fig.suptitle(title)
    return _save(fig, path)


def plot_region_of_attraction(
    grid: Real[ArrayLike, " G"],
    maps: dict[str, Int[ArrayLike, "G G"]],
    path: str | os.PathLike[str],
    horizon_s: float,
    tol: float = 1e-3,
) -> Path:
    """The status of every initial displacement (x1, x2) per design (name -> status
    `(G, G)`, x1 along rows), converged in green."""
    k = len(maps)
    ncols = min(k, 3)
    nrows = math.ceil(k / ncols)
    fig = _figure((5.4 * ncols, 3.7 * nrows))
    axes = fig.subplots(nrows, ncols, sharex=True, sharey=True, squeeze=False)
    codes = np.unique(np.concatenate([np.ravel(s) for s in maps.values()]))
    names = {int(c): str(jc.status_name(int(c))) for c in codes}
    g = np.asarray(grid)
    for ax, (name, status) in zip(axes.flat, maps.items()):
        jplot.region_of_attraction(
            g, g, np.asarray(status), success=jc.SUCCESS, names=names,
            xlabel=r"$x_1(0)$ (m)", ylabel=r"$x_2(0)$ (m)", ax=ax, title=name,
        )  # fmt: skip
        ax.title.set_fontsize(9)
    for ax in axes.flat[k:]:
        ax.set_visible(False)
    fig.suptitle(
        f"Region of attraction on the true plant ({horizon_s:g} s, max |x| < {tol:g})"
    )
    return _save(fig, path)


def plot_adaptive(example: dict, path, dt: float, t_change: float) -> Path:
    """The adaptive law's gains over time in one scenario per change (change name ->
    ``{"adaptive": (N, m, n), "oracle_before", "oracle_after": (m, n)}``), with the
    oracle's gains dashed."""
    k = len(example)
    fig = _figure((5.6 * k, 3.8))
    axes = fig.subplots(1, k, squeeze=False)[0]
    for ax, (name, ex) in zip(axes, example.items()):
        gains = np.asarray(ex["adaptive"])
        ts = np.arange(gains.shape[0]) * dt
        for (i, j), c in zip(((0, 0), (0, 1), (1, 2), (1, 3)),
                             ("C0", "C1", "C2", "C3")):  # fmt: skip
            ax.plot(ts, gains[:, i, j], color=c, label=f"K[{i + 1},{j + 1}]")
            oracle = np.where(ts < t_change, ex["oracle_before"][i, j],
                              ex["oracle_after"][i, j])  # fmt: skip
            ax.plot(ts, oracle, color=c, ls="--", lw=1)
        ax.axvline(t_change, color="k", lw=0.8)
        ax.set_title(f"{name} at t = {t_change:g} s", fontsize=9)
        ax.set_xlabel("t (s)")
        ax.set_ylabel("gain")
    axes[0].legend(fontsize=7, ncol=2)
    fig.suptitle("Adaptive LQR: gains in use (solid) and the oracle's (dashed)")
    return _save(fig, path)


def plot_tuning_history(
    histories: dict[str, jc.TuningHistory], path: str | os.PathLike[str]
) -> Path:
    """The objective along each tuning run (name -> `jaxcmsd.TuningHistory`):
    training and held-out values per iteration, from the paper's Q, R."""
    k = len(histories)
    fig = _figure((4.6 * k, 3.8))
    axes = fig.subplots(1, k, squeeze=False)[0]
    for ax, (name, h) in zip(axes, histories.items()):
        jplot.tuning_history(h, ax=ax)
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("Adam iteration")
        ax.set_ylabel("objective")
    fig.suptitle(
        "Tuning Q, R by gradient descent on the true plant (iteration 0: the "
        "paper's Q, R)"
    )
    return _save(fig, path)


def write_figures(
    out: str | os.PathLike[str],
    *,
    identifications: dict[str, PaperIdentification],
    beyond: BeyondPaper,
    closed_loop: PaperLoop,
    region: RegionOfAttractionStudy,
    tuning: TuningComparison,
    control_steps: int,
    output_feedback: OutputFeedbackStudy,
    adaptive: AdaptiveStudy | None = None,
) -> dict[str, str]:
    """Every figure of a reproduction (`FIGURES`) into the folder `out`, from the
    studies' results; returns the part of `FIGURES` written: all of it, or all but
    the adaptive study's when `adaptive` is None (`reproduce` draws that one in the
    process that ran the study, `write_adaptive_figure`)."""
    out = Path(out)
    plot_open_loop(
        {f"{c} convention": i.dataset for c, i in identifications.items()},
        out / FIGURES["open_loop"],
    )
    paper_ident = identifications["printed"]
    data = paper_ident.dataset
    runs = {
        "paper structure, RLS on the paper's input": paper_ident.model.simulate(
            data.states[0], data.inputs, return_status=True
        )[0],
        "degree 3, RLS on a multisine": beyond.degree3.model.simulate(
            data.states[0], data.inputs, return_status=True
        )[0],
    }
    for state, key, label in ((0, "fig2_x1", "x1"), (2, "fig3_x2", "x2")):
        plot_identification(
            data.ts,
            data.states,
            runs,
            state,
            out / FIGURES[key],
            f"Open loop {label}: plant vs free-run models (printed convention)",
        )

    loop_ts = np.arange(control_steps + 1) * TE
    # Failed runs (they escape: |u| ~ 1e10) would flatten the others' curves; they
    # are in the report's table.
    shown = {
        k: r for k, r in closed_loop.rollouts.items() if int(r.status) == jc.SUCCESS
    }
    plot_control_signals(loop_ts, shown, out / FIGURES["fig4_control"])
    plot_closed_loop_states(loop_ts, shown, out / FIGURES["fig5_closed_loop"])
    plot_region_of_attraction(
        region.grid,
        region.maps,
        out / FIGURES["region_of_attraction"],
        horizon_s=region.horizon_s,
    )
    plot_tuning_history(tuning.histories, out / FIGURES["tuning_history"])
    traj = tuning.trajectories
    n_traj = next(iter(traj.values())).inputs.shape[1]
    plot_closed_loop_states(
        np.arange(n_traj + 1) * TE,
        {k: jax.tree.map(lambda a: a[0], r) for k, r in traj.items()},
        out / FIGURES["tuning_trajectories"],
        "Settling objective: paper vs tuned Q, R (a test-set initial state)",
    )
    plot_region_of_attraction(
        output_feedback.grid,
        output_feedback.maps,
        out / FIGURES["output_feedback"],
        horizon_s=output_feedback.horizon_s,
        tol=output_feedback.tol,
    )
    if adaptive is None:
        return {k: v for k, v in FIGURES.items() if k != "adaptive"}
    write_adaptive_figure(out, adaptive)
    return dict(FIGURES)


def write_adaptive_figure(
    out: str | os.PathLike[str], adaptive: AdaptiveStudy
) -> dict[str, str]:
    """The adaptive study's figure (`FIGURES["adaptive"]`) into the folder `out`;
    returns ``{"adaptive": file name}``."""
    plot_adaptive(
        adaptive.example, Path(out) / FIGURES["adaptive"], TE, ADAPTIVE_T_CHANGE
    )
    return {"adaptive": FIGURES["adaptive"]}
