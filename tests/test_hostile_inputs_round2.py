"""The second hostile review (issue 37): numbers that took seconds to refuse, metrics
of nearly constant records, a reproduction interrupted between its files, a bad
environment, and the weak spots around the input-output files (echoed megabytes,
special files, one column as both input and output, messages naming options that
were not given, sample times that overflow).

Each test here failed on the code before its fix. The properties over random
inputs (number parsing, metrics of nearly constant data) are in the fuzz harness,
tests/test_fuzz.py.
"""

import contextlib
import io
import os
import re
import signal
import stat
import subprocess
import sys
import textwrap
import time
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_hostile_cli import _user_error

import jaxcmsd as jc
import jaxcmsd.io as jio
import jaxcmsd.paper
from jaxcmsd import cli
from jaxcmsd.cli import _args

ROOT = Path(__file__).resolve().parents[1]


def _io_csv(path: Path, rows: int = 12, last: str | None = None) -> Path:
    k = np.arange(rows)
    lines = ["V1,V2"] + [f"{np.sin(i):.4f},{np.cos(i):.4f}" for i in k]
    if last is not None:
        lines[-1] = f"0.1,{last}"
    path.write_text("\n".join(lines) + "\n")
    return path


# --- 1. Numbers are refused in time linear in their length ------------------------


def test_a_long_bad_cell_is_refused_at_once_and_not_echoed(tmp_path):
    path = _io_csv(tmp_path / "bad.csv", last="1" * 20_000 + "x")
    start = time.perf_counter()
    with pytest.raises(ValueError, match=r"line 13, column 'V2'") as e:
        jc.load_io_data(path, inputs="V1", outputs="V2", dt=0.01)
    assert time.perf_counter() - start < 1.0
    assert len(str(e.value)) < 400, len(str(e.value))
    assert "20,001 characters" in str(e.value)


def test_a_long_number_on_the_command_line_is_refused_at_once(tmp_path):
    data = _io_csv(tmp_path / "io.csv")
    start = time.perf_counter()
    line = _user_error(
        ["identify", "--data", data, "--input", "V1", "--output", "V2",
         "--dt", "1" * 20_000 + "x", "--structure", "narx:1:1:1",
         "--out", tmp_path / "m.npz"],
        r"--dt: invalid float value",
    )  # fmt: skip
    assert time.perf_counter() - start < 2.0
    assert len(line) < _args.MESSAGE_CHARS + 100


# --- 2. Metrics of a nearly constant record ---------------------------------------

_METRICS = {
    "nrmse": (jc.nrmse, 0.0, 1.0),
    "r2": (jc.r2, 1.0, 0.0),
    "fit": (jc.fit_percent, 100.0, 0.0),
}


def test_the_issue_s_nearly_constant_record():
    y = np.full((198, 1), 0.2)
    y_hat = np.full((198, 1), 0.201)
    np.testing.assert_array_equal(jc.fit_percent(y, y_hat), [0.0])
    np.testing.assert_array_equal(jc.nrmse(y, y_hat), [1.0])
    np.testing.assert_array_equal(jc.r2(y, y_hat), [0.0])
    np.testing.assert_array_equal(jc.fit_percent(y, y), [100.0])
    # The constant offset has no variance: VAF 100 % (its documented meaning).
    np.testing.assert_array_equal(jc.vaf(y, y_hat), [100.0])


def test_metrics_of_near_constant_data_under_jit_vmap_and_grad():
    y = jnp.full((4, 50), 0.3)
    y_hat = y + jnp.linspace(0, 1, 4)[:, None] * 1e-3
    fits = jax.jit(jax.vmap(jc.fit_percent))(y, y_hat)
    np.testing.assert_array_equal(fits, [100.0, 0.0, 0.0, 0.0])
    g = jax.grad(lambda p: jc.fit_percent(y[0], p))(y_hat[1])
    assert np.all(np.isfinite(np.asarray(g)))


def test_predict_reports_a_finite_fit_on_a_constant_record(tmp_path):
    rows = 40
    u = np.sin(np.arange(rows) * 0.3)
    data = tmp_path / "io.csv"
    data.write_text("u,y\n" + "".join(f"{float(a)!r},0.2\n" for a in u))
    model = tmp_path / "m.npz"
    structure = jc.NARXStructure.polynomial(1, 1, 1)
    theta = np.zeros((structure.n_terms, 1))
    names = structure.term_names(("y",), ("u",))
    theta[names.index("1")] = 0.201  # a constant prediction, 0.001 off
    jc.save_model(model, jc.NARXModel(structure, theta))
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = cli.main(
            ["predict", "--model", str(model), "--data", str(data), "--input", "u",
             "--output", "y", "--dt", "0.1", "--out", str(tmp_path / "p.csv")]
        )  # fmt: skip
    assert code == 0
    assert re.search(r"fit 0 %", out.getvalue()), out.getvalue()


# --- 5. An interrupted reproduction never looks complete --------------------------


def _old_run(folder: Path) -> dict:
    folder.mkdir()
    files = {"fig.png": b"old figure", "data.npz": b"old data",
             "report.md": b"old md", "report.json": b"old report"}  # fmt: skip
    for name, content in files.items():
        (folder / name).write_bytes(content)
    (folder / "notes.txt").write_bytes(b"the user's own")
    return files


def _contents(folder: Path) -> dict:
    return {p.name: p.read_bytes() for p in folder.iterdir()}


def test_staged_folder_keeps_the_old_run_until_the_new_one_is_whole(tmp_path):
    out = tmp_path / "out"
    old = _old_run(out)
    with pytest.raises(KeyboardInterrupt):
        with jio.staged_folder(out, "report.json") as staging:
            (staging / "fig.png").write_bytes(b"new figure")
            (staging / "report.md").write_bytes(b"new md")
            raise KeyboardInterrupt  # after the figures, before the report
    assert _contents(out) == {**old, "notes.txt": b"the user's own"}
    new = {"fig.png": b"new", "data.npz": b"new data", "report.md": b"new md",
           "report.json": b"new report"}  # fmt: skip
    os.chmod(out / "fig.png", 0o600)
    with jio.staged_folder(out, "report.json") as staging:
        for name, content in new.items():
            (staging / name).write_bytes(content)
    assert _contents(out) == {**new, "notes.txt": b"the user's own"}
    assert stat.S_IMODE(os.stat(out / "fig.png").st_mode) == 0o600  # its mode kept


def test_staged_folder_moves_the_marker_last_and_removes_it_first(
    tmp_path, monkeypatch
):
    """A failure while the files are moved in leaves no marker: the folder is
    clearly unfinished, never old files under a new report or the reverse."""
    out = tmp_path / "out"
    _old_run(out)
    moved = []
    replace = os.replace

    def failing_replace(src, dst):
        if len(moved) == 1:
            raise OSError(28, "No space left on device")
        moved.append(Path(dst).name)
        replace(src, dst)

    monkeypatch.setattr(os, "replace", failing_replace)
    with pytest.raises(OSError, match="No space"):
        with jio.staged_folder(out, "report.json") as staging:
            for name in ("a.png", "b.png", "report.json"):
                (staging / name).write_bytes(b"new")
    assert not (out / "report.json").exists()
    assert moved == ["a.png"]
    assert not [p for p in out.iterdir() if p.name.endswith(jio.TMP_SUFFIX)]
    monkeypatch.setattr(os, "replace", replace)
    with pytest.raises(ValueError, match="wrote no report.json"):
        with jio.staged_folder(out, "report.json") as staging:
            (staging / "a.png").write_bytes(b"x")


_SIGTERM_SCRIPT = textwrap.dedent(
    """
    import os, signal, sys
    from pathlib import Path
    from jaxcmsd.io import staged_folder
    with staged_folder(Path(sys.argv[1]), "report.json") as staging:
        (staging / "fig.png").write_bytes(b"new figure")
        os.kill(os.getpid(), signal.SIGTERM)
        (staging / "report.json").write_bytes(b"never")
    """
)


def test_sigterm_during_a_staged_run_leaves_the_old_run_and_no_staging(tmp_path):
    out = tmp_path / "out"
    old = _old_run(out)
    proc = subprocess.run(
        [sys.executable, "-c", _SIGTERM_SCRIPT, str(out)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == -signal.SIGTERM, proc.stderr
    assert _contents(out) == {**old, "notes.txt": b"the user's own"}


def test_reproduce_writes_through_a_staging_folder(tmp_path, monkeypatch):
    """`reproduce` interrupted after its figures, over a complete run: the old run
    stays whole (the pipeline itself is replaced by one that writes two files and
    is then interrupted)."""
    out = tmp_path / "out"
    old = _old_run(out)
    from jaxcmsd.paper import _report

    def interrupted(staging, config, stream, dtype):
        (staging / "fig2_x1.png").write_bytes(b"new")
        (staging / "report.md").write_bytes(b"new")
        raise KeyboardInterrupt

    monkeypatch.setattr(_report, "_reproduce", interrupted)
    with pytest.raises(KeyboardInterrupt):
        jaxcmsd.paper.reproduce(out, stream=io.StringIO())
    assert _contents(out) == {**old, "notes.txt": b"the user's own"}

    def finished(staging, config, stream, dtype):
        (staging / "fig2_x1.png").write_bytes(b"new")
        (staging / "report.json").write_bytes(b"new report")
        return "result"

    monkeypatch.setattr(_report, "_reproduce", finished)
    assert jaxcmsd.paper.reproduce(out, stream=io.StringIO()) == "result"
    assert (out / "report.json").read_bytes() == b"new report"
    assert (out / "fig2_x1.png").read_bytes() == b"new"
    assert (out / "fig.png").read_bytes() == b"old figure"  # not this run's: kept


# --- 6. A bad environment ---------------------------------------------------------


def test_a_cache_directory_that_cannot_be_spelled_is_a_warning(monkeypatch):
    monkeypatch.setenv("JAXCMSD_CACHE_DIR", "~no-such-user-jaxcmsd/x")
    with pytest.raises(ValueError, match="cannot expand '~no-such-user-jaxcmsd'"):
        jc.compilation_cache_dir()
    with pytest.warns(UserWarning, match="no compilation cache directory"):
        assert jc.enable_compilation_cache() is None


def test_a_home_pointing_nowhere_is_not_created(tmp_path, monkeypatch):
    nowhere = tmp_path / "no" / "home"
    monkeypatch.delenv("JAXCMSD_CACHE_DIR", raising=False)
    monkeypatch.delenv("XDG_CACHE_HOME", raising=False)
    monkeypatch.setenv("HOME", str(nowhere))
    with pytest.warns(UserWarning, match="home directory .* does not exist"):
        assert jc.enable_compilation_cache() is None
    assert not (tmp_path / "no").exists()
    # An XDG_CACHE_HOME under a missing folder, likewise.
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "gone" / "cache"))
    with pytest.warns(UserWarning, match="does not exist"):
        assert jc.enable_compilation_cache() is None
    assert not (tmp_path / "gone").exists()


@pytest.mark.parametrize("value", ["~no-such-user-jaxcmsd/x", "/proc/jaxcmsd-x"])
def test_the_command_warns_about_the_cache_in_one_line(value, monkeypatch, capsys):
    import jaxcmsd_console

    monkeypatch.setenv("JAXCMSD_CACHE_DIR", value)
    with pytest.raises(SystemExit) as e:
        jaxcmsd_console.main(["predict", "--help"])
    assert e.value.code == 0
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1, err
    assert err[0].startswith("jaxcmsd: warning: "), err
    assert "running without a cache" in err[0]


def test_library_warnings_in_a_command_are_one_line(capsys):
    with _args.one_line_warnings("jaxcmsd identify"):
        warnings.warn("jaxcmsd: rank " + "x" * 5000, stacklevel=1)
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith("jaxcmsd identify: warning: rank ")
    assert len(err[0]) < _args.MESSAGE_CHARS + 100


@pytest.mark.parametrize("text", ["1_000", "1e6", " 1000", "-5", "0x10", ""])
def test_max_file_bytes_reads_digits_only(text, monkeypatch):
    monkeypatch.setenv(jio.MAX_FILE_BYTES_ENV, text)
    with pytest.raises(ValueError, match="JAXCMSD_MAX_FILE_BYTES"):
        jio.max_file_bytes()


def test_max_file_bytes_of_many_digits_is_no_limit(monkeypatch):
    monkeypatch.setenv(jio.MAX_FILE_BYTES_ENV, "1" + "0" * 5000)
    assert jio.max_file_bytes() >= 2**62
    monkeypatch.setenv(jio.MAX_FILE_BYTES_ENV, "0001000")
    assert jio.max_file_bytes() == 1000


# --- 9. Weak spots of the files and messages --------------------------------------


def test_a_header_of_a_million_names_is_not_echoed(tmp_path):
    path = tmp_path / "wide.csv"
    names = [f"c{j}" for j in range(1_000_000)]
    path.write_text(",".join(names) + "\n" + ",".join("0" for _ in names) + "\n")
    with pytest.raises(ValueError, match="no column 'V1'") as e:
        jc.load_io_data(path, inputs="V1", outputs="c0", dt=0.1)
    assert len(str(e.value)) < 1000
    assert "1,000,000 in all" in str(e.value)


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="no FIFOs on this system")
def test_a_fifo_is_not_a_regular_file(tmp_path):
    fifo = tmp_path / "pipe.csv"
    os.mkfifo(fifo)
    for read in (
        lambda: jc.load_io_data(fifo, inputs="u", outputs="y", dt=0.1),
        lambda: jio.read_npz(fifo),
        lambda: jc.load_model(fifo),
    ):
        with pytest.raises(ValueError, match="not a regular file but a FIFO"):
            read()
    _user_error(
        ["identify", "--data", fifo, "--input", "u", "--output", "y", "--dt", "0.1",
         "--structure", "narx:1:1:1", "--out", tmp_path / "m.npz"],
        r"--data .*not a regular file but a FIFO",
    )  # fmt: skip


def test_a_device_is_not_a_regular_file(tmp_path):
    if not Path("/dev/null").exists():
        pytest.skip("no /dev/null on this system")
    with pytest.raises(ValueError, match="not a regular file but a character device"):
        jc.load_io_data("/dev/null", inputs="u", outputs="y", dt=0.1)
    assert "no such file" in str(
        pytest.raises(ValueError, jio.check_readable, tmp_path / "missing").value
    )


def test_one_column_is_never_both_an_input_and_an_output(tmp_path):
    data = _io_csv(tmp_path / "io.csv")
    for inputs, outputs in (("V2", "V2"), ("1", "V2"), ("V1", ("V2", "V2"))):
        with pytest.raises(ValueError, match="choose each column once"):
            jc.load_io_data(data, inputs=inputs, outputs=outputs, dt=0.1)
    npz = tmp_path / "io.npz"
    np.savez(npz, a=np.ones((5, 1)), b=np.ones(5))
    with pytest.raises(ValueError, match=r"'a' is chosen as an output and as an input"):
        jc.load_io_data(npz, inputs="a:0", outputs="a", dt=0.1)
    _user_error(
        ["identify", "--data", data, "--input", "V2", "--output", "V2", "--dt", "0.1",
         "--structure", "narx:1:1:1", "--out", tmp_path / "m.npz"],
        r"--data .*column 'V2' is chosen as an output and as an input",
    )  # fmt: skip


def test_a_library_error_names_the_options_given(tmp_path, monkeypatch):
    """Without --select, a failed fit names the data and the structure, not
    ``--select None``."""
    data = _io_csv(tmp_path / "io.csv")

    def refuses(*args, **kwargs):
        raise ValueError("fit_narx: the data do not fit")

    monkeypatch.setattr(jc, "fit_narx", refuses)
    line = _user_error(
        ["identify", "--data", data, "--input", "V1", "--output", "V2", "--dt", "0.1",
         "--structure", "narx:1:1:1", "--out", tmp_path / "m.npz"],
        r"--data .* with --structure narx:1:1:1: fit_narx",
    )  # fmt: skip
    assert "--select" not in line


def test_sample_times_that_overflow_are_refused(tmp_path):
    with pytest.raises(ValueError, match="sample times k dt finite up to k = 4"):
        jc.IODataset(np.ones(5), np.ones(5), 1e308)
    with pytest.raises(ValueError, match=r"up to k = 5 \(in float32\)"):
        jc.Dataset(np.ones((6, 1), np.float32), np.ones((5, 1), np.float32), 1e38)
    assert float(jc.IODataset(np.ones(1), np.ones(1), 1e308).dt) == 1e308
    with pytest.raises(Exception, match="sample times k dt finite"):
        jax.block_until_ready(
            jax.jit(lambda d: jc.IODataset(np.ones(5), np.ones(5), d).ts)(1e308)
        )
    data = _io_csv(tmp_path / "io.csv")
    _user_error(
        ["identify", "--data", data, "--input", "V1", "--output", "V2", "--dt",
         "1e308", "--structure", "narx:1:1:1", "--out", tmp_path / "m.npz"],
        r"--dt 1e\+308: too large",
    )  # fmt: skip
    assert not (tmp_path / "m.npz").exists()


# --- Beyond the listed items: the same classes elsewhere --------------------------
# Found while fixing the items (by the helpers' reviews of the other modules): every
# escape radius is checked as NARX's is, every concrete dt and ts before compiling.

_MODEL = jc.PolynomialModel([0.9 * np.eye(2)], [np.ones((2, 1))])


def test_no_escape_radius_switches_the_divergence_check_off():
    x0, u = np.ones(2), np.zeros((3, 1))
    controller = jc.LinearController(np.zeros((1, 2)))
    loop = jc.PolynomialClosedLoop.from_design(_MODEL, (np.zeros((1, 2)),))
    for bad in (np.nan, 0.0, -1.0):
        with pytest.raises(ValueError, match="escape_radius must be a scalar > 0"):
            _MODEL.simulate(x0, u, escape_radius=bad)
        with pytest.raises(ValueError, match="rollout_model: escape_radius"):
            jc.rollout_model(_MODEL, controller, x0, 3, escape_radius=bad)
        with pytest.raises(ValueError, match="rollout_batch: escape_radius"):
            loop.rollout_batch(x0[None], 3, escape_radius=bad)
    # inf: no escape check, only the non-finite one.
    _, status = _MODEL.simulate(x0, u, escape_radius=np.inf, return_status=True)
    assert int(status) == jc.SUCCESS


def test_concrete_sample_times_elsewhere_are_checked_before_compiling():
    def sample(idx):
        return jc.Scenarios(jnp.ones((idx.shape[0], 2)), _MODEL)

    controller = jc.LinearController(np.zeros((1, 2)))
    with pytest.raises(ValueError, match="stream_sweep: dt must be positive"):
        jc.stream_sweep(controller, sample, 4, 3, dt=-0.01, progress=False)
    from jaxcmsd.systems import Duffing, SampledDisturbance

    with pytest.raises(ValueError, match="SampledDisturbance: dt must be positive"):
        SampledDisturbance(np.ones((3, 1)), -0.1)
    # NumPy values are held as an array: indexed by a traced sample under jit.
    got = jax.jit(lambda d: SampledDisturbance(np.arange(3.0)[:, None], d)(0.15))(0.1)
    np.testing.assert_array_equal(got, [1.0])
    ts = jnp.array([0.0, 0.2, 0.1, 0.3])
    with pytest.raises(ValueError, match=r"fit_parameters: ts must be strictly incr"):
        jc.fit_parameters(
            Duffing(), None, free=("k",), ts=ts, states=jnp.zeros((4, 2)),
            u_fn=lambda t: jnp.zeros(1),
        )  # fmt: skip


def test_newton_dare_refuses_weights_that_are_not_a_cost():
    a, b, k = 0.9 * np.eye(2), np.ones((2, 1)), np.zeros((1, 2))
    with pytest.raises(ValueError, match="newton_dare: Q must be finite, symmetric"):
        jc.newton_dare(a, b, -np.eye(2), np.eye(1), k)
    with pytest.raises(ValueError, match="newton_dare: R must be .* definite"):
        jc.newton_dare(a, b, np.eye(2), np.zeros((1, 1)), k)


def test_fit_narx_says_it_has_no_flagged_form():
    data = jc.IODataset(np.sin(np.arange(30.0)), np.cos(np.arange(30.0)), 0.1)
    structure = jc.NARXStructure.polynomial(1, 1, 1)
    with pytest.raises(ValueError, match="throw=False is not supported"):
        jc.fit_narx(data, structure, method="rls", throw=False)


def test_check_folder_writable_creates_nothing(tmp_path):
    plain = tmp_path / "plain"
    plain.write_text("x")
    with pytest.raises(ValueError, match="an empty path"):
        jio.check_folder_writable("")
    with pytest.raises(NotADirectoryError, match="is a file, not a folder"):
        jio.check_folder_writable(plain / "ck")
    (tmp_path / "link").symlink_to(tmp_path / "nowhere")
    with pytest.raises(FileNotFoundError, match="symbolic link .* does not exist"):
        jio.check_folder_writable(tmp_path / "link" / "ck")
    assert jio.check_folder_writable(tmp_path / "new" / "ck") == tmp_path / "new" / "ck"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["link", "plain"]


def test_a_finished_checkpoint_in_a_folder_that_takes_no_writes_is_read(
    tmp_path, monkeypatch
):
    """A finished sweep's records are read from a read-only folder; a sweep that
    would write one is refused before its first block is computed."""
    import jaxcmsd._checkpoint as ck

    controller = jc.LinearController(np.zeros((1, 2)))
    scenarios = jc.Scenarios(jnp.ones((4, 2)), _MODEL)

    def run(directory):
        return jc.sweep(controller, scenarios, 3, chunk_size=2, checkpoint_every=1,
                        checkpoint_dir=directory)  # fmt: skip

    first = run(tmp_path / "done")
    (tmp_path / "empty").mkdir()

    def read_only(path):
        raise OSError(30, "cannot write there (Read-only file system)", str(path))

    monkeypatch.setattr(ck, "check_folder_writable", read_only)
    again = run(tmp_path / "done")
    np.testing.assert_array_equal(again.cost, first.cost)
    computed = []
    monkeypatch.setattr(
        jaxcmsd._sweep, "_sweep", lambda *a: computed.append(a) or 1 / 0
    )
    with pytest.raises(ValueError, match="checkpoint_dir .*Read-only file system"):
        run(tmp_path / "empty")  # no records: it would write
    assert computed == []


def test_a_live_staging_folder_is_never_stale(tmp_path):
    """A concurrent run's staging folder is kept however old it looks; one left by
    a killed run is removed once stale."""
    out = tmp_path / "out"
    old = time.time() - 2 * jio.STALE_TMP_SECONDS
    with jio.staged_folder(out, "report.json") as live:
        (live / "report.json").write_bytes(b"live")
        dead = out / ".report.json.abcd1234.jaxcmsd-tmp"
        dead.mkdir()
        for p in (live, dead):
            os.utime(p, (old, old))
        with jio.staged_folder(out, "report.json") as other:  # cleans up first
            (other / "report.json").write_bytes(b"other")
        assert live.is_dir() and not dead.exists()
    assert (out / "report.json").read_bytes() == b"live"


# --- From the independent review of this change ----------------------------------


@pytest.mark.parametrize("home", ["", "relative/home"])
def test_a_home_that_is_empty_or_relative_creates_nothing(home, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("JAXCMSD_CACHE_DIR", raising=False)
    monkeypatch.delenv("XDG_CACHE_HOME", raising=False)
    monkeypatch.setenv("HOME", home)
    with pytest.warns(UserWarning, match="is not an absolute path"):
        assert jc.enable_compilation_cache() is None
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "args", [(100, 100, 5000), (10**4, 10**4, 10**4), (10**6, 10**6, 10**6),
             (2, 2, 10**5000), (10**6, 10**6, 10**6, 3)]
)  # fmt: skip
def test_huge_polynomial_counts_are_refused_at_once_not_computed(args):
    *lags, degree = args[:3]
    cap = args[3] if len(args) > 3 else None
    start = time.perf_counter()
    with pytest.raises(ValueError, match="NARXStructure.polynomial: more than"):
        jc.NARXStructure.polynomial(*lags, degree, max_input_degree=cap)
    assert time.perf_counter() - start < 2.0  # (30 s to compute C(2e6, 1e6))


def test_continuous_lqr_refuses_weights_that_are_no_cost():
    a, b = np.diag([-1.0, -2.0]), np.array([[0.0], [1.0]])
    with pytest.raises(ValueError, match="lqr: Q must be finite, symmetric"):
        jc.lqr(a, b, -np.eye(2), np.eye(1))
    with pytest.raises(ValueError, match="care: R must be .* positive definite"):
        jc.care(a, b, np.eye(2), -np.eye(1))
    k, _, _, ok = jax.jit(lambda q: jc.lqr(a, b, q, np.eye(1), return_status=True))(
        -np.eye(2)
    )
    assert not bool(ok) and np.all(np.asarray(k) == 0)


@pytest.mark.parametrize(
    "field, bad", [("theta0", np.nan), ("gain0", np.nan), ("min_excitation", -1.0),
                   ("min_excitation", np.nan)]
)  # fmt: skip
def test_adaptive_lqr_refuses_a_prior_or_threshold_that_is_not(field, bad):
    a, b = 0.9 * np.eye(2), np.array([[0.0], [0.1]])
    theta0 = np.concatenate([a.T, b.T])
    kw = dict(theta0=theta0, gain0=np.zeros((1, 2)), Q=np.eye(2), R=np.eye(1))
    if field in ("theta0", "gain0"):
        kw[field] = np.where(np.ones_like(kw[field], bool), bad, kw[field])
    else:
        kw[field] = bad
    with pytest.raises(ValueError, match=f"AdaptiveLQR: {field} must be finite"):
        jc.AdaptiveLQR(**kw)
    # Traced: a failed design, not a success that rejects every redesign.
    status = jax.jit(lambda v: jc.AdaptiveLQR(**{**kw, field: v}).design_status())(
        jnp.asarray(kw[field])
    )
    assert int(status) == jc.DESIGN_FAILED


def test_an_integrator_refuses_negative_tolerances():
    from jaxcmsd.systems import Pendulum

    for name in ("rtol", "atol"):
        with pytest.raises(ValueError, match=f"{name} must be a finite number >= 0"):
            jc.simulate_plant(Pendulum(), [0.1, 0.0], np.zeros((3, 1)), 0.1,
                              **{name: -1.0})  # fmt: skip


def test_sample_times_that_overflow_in_the_generators_are_refused(tmp_path):
    with pytest.raises(ValueError, match="sample times k dt finite up to k = 4"):
        jc.paper_input(5, 1e308)
    with pytest.raises(ValueError, match=r"phases pi k dt finite up to k = 1"):
        jc.paper_input(2, 1e308)
    with pytest.raises(ValueError, match="n_samples \\* dt must be a finite"):
        jaxcmsd.paper.multisine_design(5, 1e308)
    for source in ("--multisine", "--paper"):
        _user_error(
            ["simulate", source, "--samples", 5, "--dt", "1e308",
             "--out", tmp_path / "s.npz"],
            r"--dt 1e\+308: too large for --samples 5",
        )  # fmt: skip


def test_metrics_of_an_all_zero_column_need_an_exact_model():
    zeros = np.zeros(10)
    assert float(jc.fit_percent(zeros, zeros)) == 100.0
    assert float(jc.fit_percent(zeros, np.full(10, 1e-15))) == 0.0
    # Data at the ends of the range: scaled by powers of two, exactly.
    for y in (np.array([1.7e308, -1.7e308, 1e308]), np.array([3e-300, 1e-300, 2e-300])):
        z = y / np.max(np.abs(y))  # the reference in units where nothing overflows
        np.testing.assert_allclose(
            jc.nrmse(y, 0.99 * y), 0.01 * np.sqrt(np.mean(z**2) / np.var(z)),
            rtol=1e-9,
        )  # fmt: skip


def test_a_loop_of_symbolic_links_is_named(tmp_path):
    (tmp_path / "loop").symlink_to(tmp_path / "loop")
    with pytest.raises(OSError, match="in a loop of symbolic links"):
        jio.check_folder_writable(tmp_path / "loop")


def test_fit_narx_takes_any_true_throw():
    data = jc.IODataset(np.sin(np.arange(30.0)), np.cos(np.arange(30.0)), 0.1)
    structure = jc.NARXStructure.polynomial(1, 1, 1)
    jc.fit_narx(data, structure, method="rls", throw=np.True_)
