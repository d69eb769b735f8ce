"""Plotting helpers for trajectories, identification fits, regions of attraction and
tuning histories.

matplotlib is an optional dependency (``pip install 'jaxcmsd[plots]'``); it is
imported only when a function here is called, and no backend is chosen here (that is
left to the caller or matplotlib's default). Every function draws into the axes it is
given, or else into a new figure from `matplotlib.pyplot.subplots`, and returns the
figure without saving or closing it. Inputs are anything `numpy.asarray` accepts
(NumPy or JAX arrays, lists).
"""

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
from jaxtyping import ArrayLike, Real, Shaped

if TYPE_CHECKING:  # matplotlib is optional, imported only when a function draws
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = ["identification_fit", "region_of_attraction", "trajectory", "tuning_history"]

_MISSING = "plotting needs matplotlib: pip install 'jaxcmsd[plots]'"


def _pyplot():
    try:
        import matplotlib.pyplot as plt
    except ImportError as e:
        raise ImportError(_MISSING) from e
    return plt


def _figure_of(ax):
    """The (root) figure an axes belongs to, also for axes in a subfigure."""
    fig = ax.figure
    return getattr(fig, "figure", None) or fig


def _axes(given, count: int, name: str, make):
    """`(fig, flat array of count axes)`: the given ones, checked, or `make()`'s."""
    if given is None:
        fig, axs = make()
        return fig, np.asarray(axs, dtype=object).ravel()
    axs = np.empty(1, dtype=object)
    if hasattr(given, "plot"):  # a single Axes
        axs[0] = given
    else:
        axs = np.asarray(given, dtype=object).ravel()
    if axs.size != count:
        raise ValueError(f"{name} must hold {count} axes, got {axs.size}")
    return _figure_of(axs[0]), axs


def _vector(x, name: str) -> np.ndarray:
    x = np.asarray(x)
    if x.ndim != 1 or x.size == 0:
        raise ValueError(f"{name} must have shape (T,) with T >= 1, got {x.shape}")
    return x


def _names(names, count: int, default: str, name: str) -> list:
    if names is None:
        return [f"${default}_{{{i + 1}}}$" for i in range(count)]
    names = list(names)
    if len(names) != count:
        raise ValueError(f"{name} must hold {count} names, got {len(names)}")
    return [str(s) for s in names]


def _draw_series(ax, t, y, label, batched: bool, step: bool):
    """One line, or one thin line per batch member (all in the first one's colour)."""
    draw = (lambda *a, **k: ax.step(*a, where="post", **k)) if step else ax.plot
    if not batched:
        draw(t, y, lw=1.2, label=label)
        return
    (first,) = draw(t, y[0], lw=0.6, alpha=0.6, label=label)
    for yb in y[1:]:
        draw(t, yb, lw=0.6, alpha=0.6, color=first.get_color())


def trajectory(
    ts: Real[ArrayLike, " T"],
    states: Real[ArrayLike, "*batch T n"],
    inputs: Real[ArrayLike, "*ibatch N m"] | None = None,
    *,
    state_names: Sequence[str] | None = None,
    input_names: Sequence[str] | None = None,
    label: str | None = None,
    axes: 'Axes | Sequence[Axes] | Shaped[np.ndarray, "..."] | None' = None,
) -> "Figure":
    """States (and inputs) against time, one panel per state and per input.

    The states are drawn as lines, the inputs as zero-order-hold steps
    (``where="post"``: ``u_k`` holds on ``[t_k, t_{k+1})``) against the first `N`
    sample times, as for a `Rollout`'s `states` `(N+1, n)` and `inputs` `(N, m)`.
    A batch of trajectories (e.g. a vmapped sweep) is drawn as one thin line per
    member, all in one colour. Calling again with the returned figure's axes
    overlays another trajectory (give each a `label` for the legend).

    **Arguments:**

    - `ts`: the sample times, shape `(T,)`.
    - `states`: `(T, n)`, or `(B, T, n)` for a batch of `B` trajectories.
    - `inputs`: optional, `(N, m)` with ``N <= T`` (or `(B', N, m)` for a batch).
    - `state_names`, `input_names`: optional y-axis labels, `n` and `m` strings;
      default ``x_1 .. x_n`` and ``u_1 .. u_m``.
    - `label`: optional legend label of this trajectory (or batch).
    - `axes`: optional `n` (plus `m` with inputs) axes to draw into, the states'
      first; default a new figure with one column of panels sharing the time axis.

    **Returns:** the matplotlib `Figure` (of the first of `axes` when given).

    **Raises:** `ValueError`, naming the argument and the shapes, for `ts`, `states`
    or `inputs` of the wrong shape or length, names of the wrong count, or `axes`
    holding the wrong number of axes; `ImportError` without matplotlib.
    """
    plt = _pyplot()
    ts = _vector(ts, "ts")
    states = np.asarray(states)
    if states.ndim not in (2, 3) or states.shape[-2] != ts.shape[0]:
        raise ValueError(
            f"states must have shape (T, n) or (B, T, n) with T = len(ts) = "
            f"{ts.shape[0]}; got states {states.shape} and ts {ts.shape}"
        )
    n = states.shape[-1]
    m = 0
    if inputs is not None:
        inputs = np.asarray(inputs)
        if inputs.ndim not in (2, 3) or inputs.shape[-2] > ts.shape[0]:
            raise ValueError(
                f"inputs must have shape (N, m) or (B, N, m) with N <= len(ts) = "
                f"{ts.shape[0]}; got inputs {inputs.shape} and ts {ts.shape}"
            )
        m = inputs.shape[-1]
    s_names = _names(state_names, n, "x", "state_names")
    u_names = _names(input_names, m, "u", "input_names")
    fig, axs = _axes(
        axes,
        n + m,
        "axes",
        lambda: plt.subplots(
            n + m,
            1,
            squeeze=False,
            sharex=True,
            figsize=(7.0, 0.6 + 1.7 * (n + m)),
            layout="constrained",
        ),
    )
    batched = states.ndim == 3
    for i in range(n):
        ax = axs[i]
        _draw_series(ax, ts, states[..., i], label, batched, step=False)
        ax.set_ylabel(s_names[i])
        ax.grid(alpha=0.3)
    if inputs is not None:
        tu = ts[: inputs.shape[-2]]
        for j in range(m):
            ax = axs[n + j]
            _draw_series(ax, tu, inputs[..., j], label, inputs.ndim == 3, step=True)
            ax.set_ylabel(u_names[j])
            ax.grid(alpha=0.3)
    if not any(a.get_xlabel() for a in fig.axes):  # not again when overlaying
        axs[-1].set_xlabel("t")
    if label is not None:
        axs[0].legend(fontsize=8, loc="upper right")
    return fig


def identification_fit(
    ts: Real[ArrayLike, " T"],
    measured: Real[ArrayLike, "T n"],
    one_step: Real[ArrayLike, "T n"] | None = None,
    free_run: Real[ArrayLike, "T n"] | None = None,
    *,
    state_names: Sequence[str] | None = None,
    axes: 'Axes | Sequence[Axes] | Shaped[np.ndarray, "..."] | None' = None,
) -> "Figure":
    """Measured states beside a model's one-step and free-run predictions, and the
    prediction errors.

    One column per state: the upper panel shows the measured state, the one-step
    prediction (each sample predicted from the measured previous one) and the
    free-run simulation of the model; the lower panel their errors, prediction
    minus measured. The lines of an upper panel are in the order measured, one-step,
    free-run (those given); of a lower panel one-step, free-run.

    **Arguments:**

    - `ts`: the sample times, shape `(T,)`.
    - `measured`: the measured states, `(T, n)`.
    - `one_step`, `free_run`: optional predictions, each `(T, n)` (a sample with no
      prediction can be NaN: it is left out of the line).
    - `state_names`: optional `n` labels of the states; default ``x_1 .. x_n``.
    - `axes`: optional ``2 n`` axes to draw into, as a `(2, n)` array or a flat
      sequence whose first `n` are the upper panels; default a new figure with a
      `(2, n)` grid of panels sharing each column's time axis.

    **Returns:** the matplotlib `Figure` (of the first of `axes` when given).

    **Raises:** `ValueError`, naming the argument and the shapes, for `ts`,
    `measured`, `one_step` or `free_run` of the wrong shape, names of the wrong
    count, or `axes` holding the wrong number of axes; `ImportError` without
    matplotlib.
    """
    plt = _pyplot()
    ts = _vector(ts, "ts")
    measured = np.asarray(measured)
    if measured.ndim != 2 or measured.shape[0] != ts.shape[0]:
        raise ValueError(
            f"measured must have shape (T, n) with T = len(ts) = {ts.shape[0]}; got "
            f"measured {measured.shape} and ts {ts.shape}"
        )
    n = measured.shape[1]
    predictions = []
    for name, value, style, text in (
        ("one_step", one_step, "--", "one-step"),
        ("free_run", free_run, ":", "free run"),
    ):
        if value is None:
            continue
        value = np.asarray(value)
        if value.shape != measured.shape:
            raise ValueError(
                f"{name} must have the shape of measured {measured.shape}, got "
                f"{value.shape}"
            )
        predictions.append((value, style, text))
    names = _names(state_names, n, "x", "state_names")
    fig, axs = _axes(
        axes,
        2 * n,
        "axes",
        lambda: plt.subplots(
            2,
            n,
            squeeze=False,
            sharex="col",
            figsize=(max(4.5, 3.4 * n), 4.8),
            layout="constrained",
        ),
    )
    for i in range(n):
        top, bottom = axs[i], axs[n + i]
        top.plot(ts, measured[:, i], "k", lw=1.6, label="measured")
        for value, style, text in predictions:
            (line,) = top.plot(ts, value[:, i], style, lw=1.2, label=text)
            bottom.plot(
                ts,
                value[:, i] - measured[:, i],
                style,
                lw=1.0,
                color=line.get_color(),
                label=text,
            )
        top.set_ylabel(names[i])
        bottom.set_ylabel(f"error in {names[i]}")
        bottom.set_xlabel("t")
        for ax in (top, bottom):
            ax.grid(alpha=0.3)
    axs[0].legend(fontsize=8, loc="upper right")
    return fig


# The success colour, then those of the other codes in increasing order.
_SUCCESS_COLOUR = "#2ca02c"
_OTHER_COLOURS = (
    "#d9d9d9",
    "#d62728",
    "#ff7f0e",
    "#9467bd",
    "#8c564b",
    "#1f77b4",
    "#e377c2",
    "#7f7f7f",
    "#bcbd22",
    "#17becf",
)


def region_of_attraction(
    grid_x: Real[ArrayLike, " nx"],
    grid_y: Real[ArrayLike, " ny"],
    status: Real[ArrayLike, " nx*ny"] | Real[ArrayLike, "nx ny"],
    *,
    success: int = 0,
    names: dict[int, str] | None = None,
    xlabel: str = "x",
    ylabel: str = "y",
    ax: "Axes | None" = None,
    title: str | None = None,
) -> "Figure":
    """The status of runs started on a grid of initial conditions, as coloured cells.

    Cell ``(i, j)``, centred on ``(grid_x[i], grid_y[j])``, is coloured by
    ``status[i, j]``: green where it equals `success`, another colour per other
    code that occurs; the legend names the codes present. `status` as returned by a
    sweep over ``meshgrid(grid_x, grid_y, indexing="ij")`` flattened (C order), or
    already of shape `(nx, ny)`. The cells are drawn by `pcolormesh`; its
    colour array holds, per cell, the position of the cell's code in the legend
    (success first, then the other codes present in increasing order).

    **Arguments:**

    - `grid_x`: `(nx,)` increasing values of the first coordinate.
    - `grid_y`: `(ny,)` increasing values of the second coordinate.
    - `status`: integer codes, `(nx * ny,)` (index ``i * ny + j``) or `(nx, ny)`.
    - `success`: the code that counts as success (default `0`, converged).
    - `names`: optional dict code -> legend label; codes it does not name are
      labelled by their number.
    - `xlabel`, `ylabel`: axis labels.
    - `ax`: optional axes to draw into; default a new figure.
    - `title`: optional axes title (default none).

    **Returns:** the matplotlib `Figure` (of `ax` when given).

    **Raises:** `ValueError`, naming the argument and the shapes, for grids that
    are not non-empty vectors, a `status` of another size or shape or with
    non-integer values, or `names` that is not a dict; `ImportError` without
    matplotlib.
    """
    plt = _pyplot()
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch

    gx = np.asarray(grid_x)
    gy = np.asarray(grid_y)
    for name, g in (("grid_x", gx), ("grid_y", gy)):
        if g.ndim != 1 or g.size == 0:
            raise ValueError(f"{name} must have shape (k,) with k >= 1, got {g.shape}")
    nx, ny = gx.size, gy.size
    status = np.asarray(status)
    if status.shape == (nx * ny,):
        status = status.reshape(nx, ny)
    elif status.shape != (nx, ny):
        raise ValueError(
            f"status must have shape ({nx * ny},) or ({nx}, {ny}) for grid_x "
            f"{gx.shape} and grid_y {gy.shape}, got {status.shape}"
        )
    if not np.issubdtype(status.dtype, np.integer):
        if not (
            np.issubdtype(status.dtype, np.number)
            and np.all(np.isfinite(status))
            and np.all(status == np.round(status))
        ):
            raise ValueError("status must hold integer codes")
        status = status.astype(np.int64)
    if names is not None and not isinstance(names, dict):
        raise ValueError(f"names must be a dict code -> label, got {type(names)}")
    names = {} if names is None else names

    others = [int(c) for c in np.unique(status) if c != success]
    codes = [int(success)] + others
    index = np.zeros(status.shape, dtype=np.int64)
    for k, code in enumerate(others, start=1):
        index[status == code] = k
    colours = [_SUCCESS_COLOUR] + [
        _OTHER_COLOURS[k % len(_OTHER_COLOURS)] for k in range(len(others))
    ]

    fig, axs = _axes(
        ax,
        1,
        "ax",
        lambda: plt.subplots(figsize=(5.6, 4.2), layout="constrained"),
    )
    a = axs[0]
    a.pcolormesh(
        gx,
        gy,
        index.T,  # rows along y
        cmap=ListedColormap(colours),
        vmin=-0.5,
        vmax=len(codes) - 0.5,
        shading="nearest",
    )
    present = np.isin(codes, np.unique(status))
    handles = []
    for code, colour, shown in zip(codes, colours, present):
        if not shown:
            continue
        default = f"success ({code})" if code == success else f"status {code}"
        fraction = np.mean(status == code)
        text = f"{names.get(code, default)}: {100 * fraction:.1f} %"
        handles.append(Patch(facecolor=colour, edgecolor="none", label=text))
    a.legend(
        handles=handles,
        fontsize=8,
        loc="upper left",
        bbox_to_anchor=(1.02, 1.0),
        borderaxespad=0.0,
    )
    a.set_xlabel(xlabel)
    a.set_ylabel(ylabel)
    if title is not None:
        a.set_title(title)
    return fig


def tuning_history(history: Any, *, ax: "Axes | None" = None) -> "Figure":
    """The training and held-out objectives along a tuning run.

    Draws `history.loss` (the first line) and, unless it is all NaN,
    `history.test_loss` (the second) against the iteration index, on a logarithmic
    y-axis when every finite value drawn is positive. Iterates with
    ``history.accepted`` false are marked by red crosses on the training curve (a
    dotted vertical line where their loss is not finite).

    **Arguments:**

    - `history`: any object with array attributes `loss` `(I,)`, `test_loss`
      `(I,)` (NaN without a held-out set; may be missing) and optionally
      `accepted` `(I,)` of bools, e.g. a `TuningHistory`.
    - `ax`: optional axes to draw into; default a new figure.

    **Returns:** the matplotlib `Figure` (of `ax` when given).

    **Raises:** `TypeError` if `history` has no `loss`; `ValueError`, naming the
    attribute and the shapes, for a `loss` that is not a non-empty vector or a
    `test_loss` or `accepted` of another shape; `ImportError` without matplotlib.
    """
    plt = _pyplot()
    if not hasattr(history, "loss"):
        raise TypeError(
            f"history must have a loss attribute, got {type(history).__name__}"
        )
    loss = np.asarray(history.loss, dtype=float)
    if loss.ndim != 1 or loss.size == 0:
        raise ValueError(
            f"history.loss must have shape (I,) with I >= 1, got {loss.shape}"
        )
    test = getattr(history, "test_loss", None)
    if test is not None:
        test = np.asarray(test, dtype=float)
        if test.shape != loss.shape:
            raise ValueError(
                f"history.test_loss must have the shape of history.loss "
                f"{loss.shape}, got {test.shape}"
            )
        if np.all(np.isnan(test)):
            test = None
    accepted = getattr(history, "accepted", None)
    if accepted is not None:
        accepted = np.asarray(accepted)
        if accepted.shape != loss.shape:
            raise ValueError(
                f"history.accepted must have the shape of history.loss "
                f"{loss.shape}, got {accepted.shape}"
            )
        accepted = accepted.astype(bool)

    fig, axs = _axes(
        ax, 1, "ax", lambda: plt.subplots(figsize=(5.6, 3.8), layout="constrained")
    )
    a = axs[0]
    it = np.arange(loss.size)
    a.plot(it, loss, lw=1.4, label="training")
    drawn = [loss]
    if test is not None:
        a.plot(it, test, lw=1.4, label="held-out")
        drawn.append(test)
    if accepted is not None and not np.all(accepted):
        rejected = ~accepted
        finite = rejected & np.isfinite(loss)
        if np.any(finite):
            a.plot(
                it[finite],
                loss[finite],
                "x",
                color="tab:red",
                ms=7,
                mew=1.6,
                label="rejected",
            )
        for n, k in enumerate(it[rejected & ~np.isfinite(loss)]):
            text = "rejected (loss not finite)" if n == 0 else None
            a.axvline(k, color="tab:red", ls=":", lw=1.0, label=text)
    values = np.concatenate(drawn)
    values = values[np.isfinite(values)]
    if values.size and np.all(values > 0):
        a.set_yscale("log")
    a.set_xlabel("iteration")
    a.set_ylabel("loss")
    a.grid(alpha=0.3, which="both")
    a.legend(fontsize=8)
    return fig
