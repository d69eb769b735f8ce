"""Figures (matplotlib is an optional dependency: `pip install jaxcmsd[plots]`)."""

from pathlib import Path

import numpy as np

from ._io import _atomic_write


def _pyplot():
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as e:  # pragma: no cover - exercised without the extra
        raise ImportError(
            "figures need matplotlib: pip install 'jaxcmsd[plots]'"
        ) from e
    return plt


def _save(fig, path, plt) -> Path:
    """Write `fig` as a PNG atomically and close it."""
    try:
        return _atomic_write(
            Path(path), lambda f: fig.savefig(f, format="png", dpi=110)
        )
    finally:
        plt.close(fig)


_LABELS = (r"$x_1$ (m)", r"$\Omega_1$ (m/s)", r"$x_2$ (m)", r"$\Omega_2$ (m/s)")


def plot_open_loop(datasets: dict, path) -> Path:
    """The open-loop states of one or more datasets (name -> `Dataset`) over time."""
    plt = _pyplot()
    fig, axes = plt.subplots(4, 1, figsize=(8, 8), sharex=True)
    for name, data in datasets.items():
        ts = np.asarray(data.ts)
        states = np.asarray(data.states)
        for i, ax in enumerate(axes):
            ax.plot(ts, states[:, i], label=name, lw=1.2)
    for ax, label in zip(axes, _LABELS):
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("t (s)")
    fig.suptitle(
        "CMSD open loop, paper excitation u1 = sin(k pi Te)/3, u2 = sin(k pi Te)/5"
    )
    fig.tight_layout()
    return _save(fig, path, plt)


def plot_identification(ts, real, models: dict, state: int, path, title: str) -> Path:
    """Figures 2 and 3: one state of the real system beside free-run models (top) and
    the model errors (bottom)."""
    plt = _pyplot()
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    ts = np.asarray(ts)
    real = np.asarray(real)
    top.plot(ts, real[:, state], "k", lw=2.0, label="plant (diffrax)")
    for name, states in models.items():
        states = np.asarray(states)
        top.plot(ts, states[:, state], "--", lw=1.2, label=name)
        bottom.plot(ts, states[:, state] - real[:, state], lw=1.0, label=name)
    top.set_ylabel(_LABELS[state])
    bottom.set_ylabel("model - plant")
    bottom.set_xlabel("t (s)")
    for ax in (top, bottom):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="upper right")
    fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path, plt)


def _two_panel_transient(ts, runs: dict, draw, ylabels, title, path) -> Path:
    """Two stacked panels over the first 10 s (the transient; the rest is ~0):
    `draw(ax, ts, run, panel, name)` plots one run on one panel."""
    plt = _pyplot()
    fig, axes = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True)
    ts = np.asarray(ts)
    for name, out in runs.items():
        for panel, ax in enumerate(axes):
            draw(ax, ts, out, panel, name)
    for ax, label in zip(axes, ylabels):
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, loc="upper right")
    axes[-1].set_xlabel("t (s)")
    axes[-1].set_xlim(0, min(10.0, ts[-1]))
    fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path, plt)


def plot_control_signals(ts, runs: dict, path) -> Path:
    """Figure 4: the control signals u1, u2 of closed loops (name -> `Rollout`)."""

    def draw(ax, ts, out, i, name):
        ax.step(ts[:-1], np.asarray(out.inputs)[:, i], where="post", lw=1.1, label=name)

    return _two_panel_transient(
        ts,
        runs,
        draw,
        ("$u_1$ (N)", "$u_2$ (N)"),
        "Figure 4: control signals on the true plant (Table III convention)",
        path,
    )


def plot_closed_loop_states(
    ts, runs: dict, path, title="Figure 5: closed-loop x1, x2 on the true plant"
) -> Path:
    """Figure 5: closed-loop x1 and x2 (name -> `Rollout`); also the tuning figure."""

    def draw(ax, ts, out, panel, name):
        ax.plot(ts, np.asarray(out.states)[:, 2 * panel], lw=1.1, label=name)

    return _two_panel_transient(
        ts,
        runs,
        draw,
        (_LABELS[0], _LABELS[2]),
        title,
        path,
    )


def plot_region_of_attraction(grid, maps: dict, path, horizon_s: float) -> Path:
    """Converged (filled) initial displacements (x1, x2) per design."""
    plt = _pyplot()
    k = len(maps)
    fig, axes = plt.subplots(1, k, figsize=(3.2 * k, 3.4), sharey=True)
    axes = np.atleast_1d(axes)
    g = np.asarray(grid)
    extent = (g[0], g[-1], g[0], g[-1])
    for ax, (name, status) in zip(axes, maps.items()):
        ok = (np.asarray(status) == 0).astype(float)
        ax.imshow(ok.T, origin="lower", extent=extent, cmap="Greens", vmin=0, vmax=1.3)
        ax.set_title(f"{name}\n{100 * ok.mean():.1f} % converge", fontsize=8)
        ax.set_xlabel(r"$x_1(0)$ (m)")
    axes[0].set_ylabel(r"$x_2(0)$ (m)")
    fig.suptitle(
        f"Region of attraction on the true plant ({horizon_s:g} s, max |x| < 1e-3)"
    )
    fig.tight_layout()
    return _save(fig, path, plt)


def plot_tuning_history(histories: dict, path) -> Path:
    """The objective along each tuning run (name -> `TuningHistory`): training and
    held-out values per iteration, relative to the start (the paper's Q, R)."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(histories), figsize=(4 * len(histories), 3.6))
    axes = np.atleast_1d(axes)
    for ax, (name, h) in zip(axes, histories.items()):
        it = np.arange(len(h.loss))
        ax.plot(it, h.loss / h.loss[0], label="training")
        if np.all(np.isfinite(h.test_loss)):
            ax.plot(it, h.test_loss / h.test_loss[0], label="held-out")
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("Adam iteration")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("objective / objective with the paper's Q, R")
    axes[0].legend(fontsize=8)
    fig.suptitle("Tuning Q, R by gradient descent on the true plant")
    fig.tight_layout()
    return _save(fig, path, plt)
