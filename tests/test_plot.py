"""The public plotting API (`jaxcmsd.plot`), on plain NumPy inputs."""

import subprocess
import sys
import types

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from jaxcmsd import plot  # noqa: E402


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


def _data(T=11, n=3, m=2, seed=0):
    rng = np.random.default_rng(seed)
    ts = np.linspace(0.0, 1.0, T)
    return ts, rng.normal(size=(T, n)), rng.normal(size=(T - 1, m))


def test_import_does_not_load_pyplot():
    code = "import jaxcmsd.plot, sys; assert 'matplotlib.pyplot' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_missing_matplotlib_message(monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib.pyplot", None)
    ts, xs, _ = _data()
    with pytest.raises(ImportError, match=r"pip install 'jaxcmsd\[plots\]'"):
        plot.trajectory(ts, xs)


# trajectory


def test_trajectory_states_and_inputs():
    ts, xs, us = _data()
    fig = plot.trajectory(ts, xs, us, state_names=["a", "b", "c"], label="run")
    assert isinstance(fig, Figure)
    assert len(fig.axes) == 5
    for i in range(3):
        line = fig.axes[i].lines[0]
        np.testing.assert_array_equal(line.get_xdata(), ts)
        np.testing.assert_array_equal(line.get_ydata(), xs[:, i])
        assert fig.axes[i].get_ylabel() == "abc"[i]
    for j in range(2):
        line = fig.axes[3 + j].lines[0]
        assert line.get_drawstyle() == "steps-post"
        np.testing.assert_array_equal(line.get_xdata(), ts[:-1])
        np.testing.assert_array_equal(line.get_ydata(), us[:, j])
    assert fig.axes[0].get_legend() is not None


def test_trajectory_states_only_and_batched():
    ts, xs, _ = _data()
    assert len(plot.trajectory(ts, xs).axes) == 3
    batch = np.stack([xs, 2 * xs, 3 * xs])
    fig = plot.trajectory(ts, batch)
    assert len(fig.axes) == 3
    for i, ax in enumerate(fig.axes):
        assert len(ax.lines) == 3
        for b in range(3):
            np.testing.assert_array_equal(ax.lines[b].get_ydata(), batch[b, :, i])
        assert len({line.get_color() for line in ax.lines}) == 1


def test_trajectory_draws_into_given_axes():
    ts, xs, us = _data()
    fig, axes = plt.subplots(5, 1)
    out = plot.trajectory(ts, xs, us, axes=axes)
    assert out is fig
    plot.trajectory(ts, 2 * xs, us, axes=list(axes), label="second")
    assert len(fig.axes) == 5
    assert len(axes[0].lines) == 2
    np.testing.assert_array_equal(axes[0].lines[1].get_ydata(), 2 * xs[:, 0])


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(states=np.zeros((10, 3))), "states"),
        (dict(states=np.zeros(11)), "states"),
        (dict(inputs=np.zeros((12, 2))), "inputs"),
        (dict(inputs=np.zeros(5)), "inputs"),
        (dict(ts=np.zeros((11, 1))), "ts"),
        (dict(state_names=["a"]), "state_names"),
        (dict(input_names=["a"]), "input_names"),
    ],
)
def test_trajectory_bad_shapes(kwargs, match):
    ts, xs, us = _data()
    args = dict(ts=ts, states=xs, inputs=us) | kwargs
    with pytest.raises(ValueError, match=match):
        plot.trajectory(**args)


def test_trajectory_wrong_number_of_axes():
    ts, xs, us = _data()
    _, axes = plt.subplots(3, 1)
    with pytest.raises(ValueError, match="axes"):
        plot.trajectory(ts, xs, us, axes=axes)


# identification_fit


def test_identification_fit_lines_and_errors():
    ts, xs, _ = _data()
    one = xs + 0.1
    free = xs - 0.2
    fig = plot.identification_fit(ts, xs, one, free)
    assert isinstance(fig, Figure)
    assert len(fig.axes) == 6
    for i in range(3):
        top, bottom = fig.axes[i], fig.axes[3 + i]
        np.testing.assert_array_equal(top.lines[0].get_ydata(), xs[:, i])
        np.testing.assert_array_equal(top.lines[1].get_ydata(), one[:, i])
        np.testing.assert_array_equal(top.lines[2].get_ydata(), free[:, i])
        np.testing.assert_allclose(bottom.lines[0].get_ydata(), 0.1)
        np.testing.assert_allclose(bottom.lines[1].get_ydata(), -0.2)


def test_identification_fit_one_prediction_into_axes():
    ts, xs, _ = _data(n=2)
    fig, axes = plt.subplots(2, 2)
    out = plot.identification_fit(ts, xs, free_run=xs * 2, axes=axes)
    assert out is fig
    assert len(axes[0, 1].lines) == 2
    np.testing.assert_array_equal(axes[0, 1].lines[1].get_ydata(), 2 * xs[:, 1])
    np.testing.assert_array_equal(axes[1, 1].lines[0].get_ydata(), xs[:, 1])


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(measured=np.zeros((10, 3))), "measured"),
        (dict(one_step=np.zeros((11, 2))), "one_step"),
        (dict(free_run=np.zeros((10, 3))), "free_run"),
        (dict(ts=np.zeros(12)), "measured"),
        (dict(state_names=["a", "b"]), "state_names"),
    ],
)
def test_identification_fit_bad_shapes(kwargs, match):
    ts, xs, _ = _data()
    args = dict(ts=ts, measured=xs, one_step=xs, free_run=xs) | kwargs
    with pytest.raises(ValueError, match=match):
        plot.identification_fit(**args)


def test_identification_fit_wrong_number_of_axes():
    ts, xs, _ = _data()
    _, axes = plt.subplots(1, 3)
    with pytest.raises(ValueError, match="axes"):
        plot.identification_fit(ts, xs, xs, axes=axes)


# region_of_attraction


def _grid_status():
    gx = np.linspace(-1.0, 1.0, 4)
    gy = np.linspace(-2.0, 2.0, 3)
    X, Y = np.meshgrid(gx, gy, indexing="ij")
    status = np.where(X**2 + Y**2 < 1.5, 0, 1)
    status[0, 0] = 4
    return gx, gy, status


def test_region_of_attraction_cells_and_legend():
    gx, gy, status = _grid_status()
    fig = plot.region_of_attraction(
        gx, gy, status.ravel(), names={0: "converged", 1: "escaped"}, title="t"
    )
    assert isinstance(fig, Figure)
    assert len(fig.axes) == 1
    ax = fig.axes[0]
    cells = np.asarray(ax.collections[0].get_array()).reshape(gy.size, gx.size)
    # Legend order: success, then 1, 4; the colour array holds that position.
    expected = np.select([status == 0, status == 1, status == 4], [0, 1, 2])
    np.testing.assert_array_equal(cells, expected.T)
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert len(labels) == 3
    assert labels[0].startswith("converged")
    assert labels[1].startswith("escaped")
    assert labels[2].startswith("status 4")
    assert ax.get_title() == "t"


def test_region_of_attraction_two_dimensional_status_into_ax():
    gx, gy, status = _grid_status()
    fig, ax = plt.subplots()
    out = plot.region_of_attraction(
        gx, gy, status, success=1, xlabel="a", ylabel="b", ax=ax
    )
    assert out is fig
    cells = np.asarray(ax.collections[0].get_array()).reshape(gy.size, gx.size)
    np.testing.assert_array_equal(cells == 0, (status == 1).T)
    assert ax.get_xlabel() == "a" and ax.get_ylabel() == "b"
    assert ax.get_title() == ""


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(status=np.zeros(11, int)), "status"),
        (dict(status=np.zeros((3, 4), int)), "status"),
        (dict(status=np.full(12, 0.5)), "status"),
        (dict(grid_x=np.zeros((4, 1))), "grid_x"),
        (dict(grid_y=np.zeros(0)), "grid_y"),
        (dict(names=["a"]), "names"),
    ],
)
def test_region_of_attraction_bad_inputs(kwargs, match):
    gx, gy, status = _grid_status()
    args = dict(grid_x=gx, grid_y=gy, status=status) | kwargs
    with pytest.raises(ValueError, match=match):
        plot.region_of_attraction(**args)


# tuning_history


def test_tuning_history_log_scale_and_rejected():
    h = types.SimpleNamespace(
        loss=np.array([4.0, 2.0, 1.0, 3.0]),
        test_loss=np.array([5.0, 3.0, 2.0, 2.5]),
        accepted=np.array([True, True, True, False]),
    )
    fig = plot.tuning_history(h)
    assert isinstance(fig, Figure)
    assert len(fig.axes) == 1
    ax = fig.axes[0]
    assert ax.get_yscale() == "log"
    np.testing.assert_array_equal(ax.lines[0].get_xdata(), np.arange(4))
    np.testing.assert_array_equal(ax.lines[0].get_ydata(), h.loss)
    np.testing.assert_array_equal(ax.lines[1].get_ydata(), h.test_loss)
    np.testing.assert_array_equal(ax.lines[2].get_xdata(), [3])
    np.testing.assert_array_equal(ax.lines[2].get_ydata(), [3.0])


def test_tuning_history_nan_test_loss_not_drawn_linear_into_ax():
    h = types.SimpleNamespace(
        loss=np.array([1.0, 0.0, -1.0]), test_loss=np.full(3, np.nan)
    )
    fig, ax = plt.subplots()
    assert plot.tuning_history(h, ax=ax) is fig
    assert len(ax.lines) == 1
    assert ax.get_yscale() == "linear"


@pytest.mark.parametrize(
    "fields, match",
    [
        (dict(loss=np.ones((2, 2)), test_loss=np.ones(2)), "history.loss"),
        (dict(loss=np.ones(3), test_loss=np.ones(2)), "history.test_loss"),
        (
            dict(loss=np.ones(3), test_loss=np.ones(3), accepted=np.ones(2, bool)),
            "history.accepted",
        ),
    ],
)
def test_tuning_history_bad_shapes(fields, match):
    with pytest.raises(ValueError, match=match):
        plot.tuning_history(types.SimpleNamespace(**fields))


def test_tuning_history_without_loss():
    with pytest.raises(TypeError, match="loss"):
        plot.tuning_history(object())


def test_tuning_history_rejected_non_finite_loss_and_single_state_ax():
    h = types.SimpleNamespace(
        loss=np.array([2.0, 1.0, np.nan]),
        test_loss=np.full(3, np.nan),
        accepted=np.array([True, True, False]),
    )
    ax = plot.tuning_history(h).axes[0]
    assert len(ax.lines) == 2  # the training curve and one vertical marker
    np.testing.assert_array_equal(ax.lines[1].get_xdata(), [2, 2])
    assert ax.get_yscale() == "log"

    fig, single = plt.subplots()
    ts, xs, _ = _data(n=1)
    assert plot.trajectory(ts, xs, axes=single) is fig
    np.testing.assert_array_equal(single.lines[0].get_ydata(), xs[:, 0])
