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
    try:
        return _atomic_write(
            Path(path), lambda f: fig.savefig(f, format="png", dpi=110)
        )
    finally:
        plt.close(fig)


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
    try:
        return _atomic_write(
            Path(path), lambda f: fig.savefig(f, format="png", dpi=110)
        )
    finally:
        plt.close(fig)
