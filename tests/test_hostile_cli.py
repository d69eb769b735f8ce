"""The command line against a careless or hostile user (issue 12): malformed input
files, sizes past the load limits, outputs that are inputs or cannot be written,
Ctrl-C and kills during a write, huge or mistyped archives. Each case is one line on
stderr and exit code 2 (130 for Ctrl-C), refused before any work starts, and
leaves no file behind.

The "before any work" cases replace the library's expensive entry points with a
function that fails the test (`no_work`), so they cost no compile time."""

import contextlib
import io
import json
import os
import re
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest
from test_cli_commands import _run

import jaxcmsd
import jaxcmsd.paper
from jaxcmsd import cli
from jaxcmsd.io import FORMAT_KEY

ROOT = Path(__file__).resolve().parents[1]

# The library's entry points that start a command's work (compiles, allocations).
_WORK = (
    "simulate_plant",
    "multisine",
    "paper_input",
    "identify",
    "LQRDesign",
    "initial_state_grid",
    "sample_initial_states",
    "sweep",
    "tune_qr",
)


@pytest.fixture
def no_work(monkeypatch):
    """Any of the library's work in the command fails the test."""

    def started(*args, **kwargs):
        raise AssertionError("the work started")

    for name in _WORK:
        monkeypatch.setattr(jaxcmsd, name, started)
    monkeypatch.setattr(jaxcmsd.paper, "reproduce", started)


def _user_error(argv, message: str, code: int = 2) -> str:
    """`jaxcmsd ARGV` in-process must fail with one line on stderr matching
    `message` and exit code `code`; returns the line."""
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            got = cli.main([str(a) for a in argv])
        except SystemExit as e:  # argparse's own checks
            got = e.code
    lines = err.getvalue().splitlines()
    assert got == code, err.getvalue()
    assert len(lines) == 1 and "Traceback" not in err.getvalue(), err.getvalue()
    assert lines[0].startswith(f"jaxcmsd {argv[0]}: "), lines[0]
    assert re.search(message, lines[0]), lines[0]
    return lines[0]


def _rng_model():
    rng = np.random.default_rng(0)
    A = [0.9 * np.eye(4) + 0.01 * rng.standard_normal((4, 4))]
    A.append(0.01 * rng.standard_normal((4, 16)))
    B = [rng.standard_normal((4, 2)), 0.01 * rng.standard_normal((4, 8))]
    return jaxcmsd.PolynomialModel(A, B)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A saved model, gains and dataset of the CMSD's shapes (made directly, not by
    the commands), and an inputs CSV."""
    d = tmp_path_factory.mktemp("hostile")
    rng = np.random.default_rng(1)
    jaxcmsd.save_model(d / "model.npz", _rng_model())
    gains = (0.1 * rng.standard_normal((2, 4)), 0.01 * rng.standard_normal((2, 16)))
    jaxcmsd.save_gains(d / "gains.npz", gains)
    data = jaxcmsd.Dataset(
        rng.standard_normal((41, 4)), rng.standard_normal((40, 2)), 0.01
    )
    jaxcmsd.save_dataset(d / "data.npz", data)
    (d / "u.csv").write_text("u1,u2\n" + "0.1,0.2\n" * 5)
    return d


def _resave(path, target, change):
    """Copy a saved result with `change(arrays)` applied and its header (dtypes,
    shapes, checksum) made to match: a file the checksum does not catch."""
    from jaxcmsd._saved import _digest

    with np.load(path, allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    header = json.loads(str(arrays.pop(FORMAT_KEY)))
    arrays = change(arrays)
    header["meta"]["arrays"] = {
        k: {"dtype": a.dtype.str, "shape": list(a.shape)} for k, a in arrays.items()
    }
    header["meta"]["sha256"] = _digest(arrays)
    np.savez(target, **arrays, **{FORMAT_KEY: np.asarray(json.dumps(header))})
    return target


# --- simulate --inputs FILE.csv: every row is checked --------------------------------

BAD_FIRST_ROWS = {
    "letter": ("0.1,0.2O\n", "line 1: expected two numbers"),
    "empty cell": ("0.1,\n", "line 1: expected two numbers"),
    "nul": ("0.1,0\x002\n", "line 1: holds a NUL byte"),
    "bom": ("\ufeff0.1,0.2\n", "line 1: starts with a UTF-8 byte-order mark"),
    "underscore": ("1_0,0.2\n", "line 1: expected two numbers .*'1_0,0.2'"),
    "nan": ("nan,0.2\n", "line 1: expected two numbers"),
    "inf": ("0.1,inf\n", "line 1: expected two numbers"),
    "commas": (",,\n", "line 1: expected two numbers"),
    "other header": ("x,y\n", "line 1: expected two numbers .*'x,y'"),
}


@pytest.mark.parametrize("name", list(BAD_FIRST_ROWS))
def test_csv_first_row_is_never_dropped(files, tmp_path, no_work, name):
    first, message = BAD_FIRST_ROWS[name]
    path = tmp_path / "u.csv"
    path.write_text(first + "0.1,0.2\n" * 200, encoding="utf-8")
    line = _user_error(
        ["simulate", "--inputs", path, "--out", tmp_path / "o.npz"], message
    )
    assert str(path) in line
    assert not (tmp_path / "o.npz").exists()


def test_csv_underscores_are_refused_on_any_line(tmp_path, no_work):
    path = tmp_path / "u.csv"
    path.write_text("u1,u2\n0.1,0.2\n0.1,1_0\n")
    _user_error(["simulate", "--inputs", path, "--out", tmp_path / "o.npz"], "line 3")


def test_csv_header_and_bom_header_are_read(tmp_path):
    u = np.array([[0.1, -0.2], [0.3, 1e-3], [0.0, 2.5e-1]])
    rows = "\n".join(f"{a!r},{b!r}" for a, b in u.tolist())
    for name, text in (("h.csv", "u1,u2\n" + rows), ("b.csv", "\ufeffu1, u2\n" + rows)):
        (tmp_path / name).write_text(text, encoding="utf-8")
        _run(f"simulate --inputs {tmp_path / name} --integrator fixed "
             f"--out {tmp_path / name}.npz")  # fmt: skip
        np.testing.assert_array_equal(
            jaxcmsd.load_dataset(tmp_path / f"{name}.npz").inputs, u
        )


def test_numbers_in_options_are_strict_decimals(files, tmp_path, no_work):
    o = tmp_path / "o.npz"
    _user_error(["simulate", "--paper", "--dt", "1_0", "--out", o], "invalid float")
    _user_error(["simulate", "--paper", "--x0", "1_0,0,0,0", "--out", o], "--x0")
    _user_error(
        ["sweep", "--gains", files / "gains.npz", "--grid", "1_0", "--out", o],
        "invalid int value: '1_0'",
    )


# --- Tracebacks that are now one line ------------------------------------------------


def test_seeds_out_of_range_are_one_line(files, tmp_path, no_work):
    big, o = "99999999999999999999999", tmp_path / "o.json"
    _user_error(
        ["simulate", "--multisine", "--samples", "100", "--seed", big, "--out", o],
        r"--seed 9+: must be in \[0, 2\*\*32\)",
    )
    _user_error(
        ["sweep", "--gains", files / "gains.npz", "--random", "3", "--seed", big,
         "--out", o],
        r"must be in \[0, 2\*\*32\)",
    )  # fmt: skip
    _user_error(
        ["tune", "--model", files / "model.npz", "--seed", "-1", "--out", o],
        r"--seed -1: must be in \[0, 2\*\*32\)",
    )


def test_multisine_nyquist_is_one_line(tmp_path):
    o = tmp_path / "o.npz"
    _user_error(["simulate", "--multisine", "--samples", "10", "--out", o], "Nyquist")
    _user_error(["simulate", "--multisine", "--dt", "0.2", "--out", o], "smaller --dt")


def test_empty_and_text_npz_are_not_zip_files(files, tmp_path, no_work):
    (tmp_path / "empty.npz").write_bytes(b"")
    (tmp_path / "text.npz").write_text("just some text\n")
    o = tmp_path / "o.npz"
    for name in ("empty.npz", "text.npz"):
        for argv in (
            ["simulate", "--inputs", tmp_path / name, "--out", o],
            ["identify", "--data", tmp_path / name, "--out", o],
        ):
            line = _user_error(argv, r"not an \.npz archive \(not a zip file\)")
            assert "pickle" not in line


@pytest.mark.parametrize(
    "dtype, name",
    [
        (np.complex128, "complex128"),
        (np.int64, "int64"),
        (np.bool_, "bool"),
        (np.float16, "float16"),
        ("U3", "<U3"),
    ],
)
def test_arrays_that_are_not_float32_or_64_are_refused(files, tmp_path, dtype, name):
    def change(arrays):
        return {**arrays, "K2": arrays["K2"].astype(dtype)}

    path = _resave(files / "gains.npz", tmp_path / "g.npz", change)
    with pytest.raises(ValueError, match=rf"array 'K2' is {re.escape(name)}"):
        jaxcmsd.load_gains(path)
    model = _resave(
        files / "model.npz", tmp_path / "m.npz",
        lambda a: {**a, "A1": a["A1"].astype(dtype)},
    )  # fmt: skip
    o = tmp_path / "o.npz"
    _user_error(["design", "--model", model, "--out", o], f"array 'A1' is {name}")


def test_int_gains_never_make_integer_initial_states(files, tmp_path, no_work):
    path = _resave(
        files / "gains.npz", tmp_path / "g.npz",
        lambda a: {k: np.round(v).astype(np.int64) for k, v in a.items()},
    )  # fmt: skip
    _user_error(
        ["sweep", "--gains", path, "--grid", "3", "--out", tmp_path / "s.json"],
        "array 'K1' is int64; saved results hold float32 or float64",
    )


@pytest.mark.parametrize("what", ["gains", "model", "dataset"])
def test_saving_nan_or_inf_is_refused_naming_the_array(tmp_path, what):
    if what == "gains":
        save, value, name = (
            jaxcmsd.save_gains,
            (np.ones((2, 4)), np.full((2, 16), np.nan)),
            "K2",
        )
    elif what == "model":
        # PolynomialModel refuses a concrete inf itself; one put in afterwards (as a
        # traced estimate could be) must still not be saved.
        model = jaxcmsd.PolynomialModel(
            [np.eye(4), np.zeros((4, 16))], [np.ones((4, 2))]
        )
        bad = eqx.tree_at(
            lambda m: m.A[1], model, jnp.zeros((4, 16)).at[0, 3].set(np.inf)
        )
        save, value, name = (jaxcmsd.save_model, bad, "A2")
    else:
        states = np.zeros((6, 4))
        states[2, 1] = np.nan
        save, value, name = (
            jaxcmsd.save_dataset,
            jaxcmsd.Dataset(states, np.zeros((5, 2)), 0.01),
            "states",
        )
    with pytest.raises(ValueError, match=f"array '{name}' holds NaN or inf"):
        save(tmp_path / "x.npz", value)
    assert list(tmp_path.iterdir()) == []


def test_nan_in_a_file_with_a_valid_checksum_is_refused(files, tmp_path):
    path = _resave(
        files / "model.npz", tmp_path / "m.npz",
        lambda a: {**a, "B0": np.full_like(a["B0"], np.nan)},
    )  # fmt: skip
    with pytest.raises(ValueError, match="array 'B0' holds NaN or inf"):
        jaxcmsd.load_model(path)


# --- Load limits: checked from the arguments, before any allocation ------------------

LIMIT_CASES = [
    (
        "sweep --gains {g} --grid 100000 --out {o}",
        r"--grid 100000: 10,000,000,000 runs",
    ),
    ("sweep --gains {g} --grid 317 --out {o}", r"100,489 runs: more than .* 100,000"),
    ("sweep --gains {g} --random 1000000000000 --out {o}", "--random 1000000000000"),
    ("sweep --gains {g} --random 100000 --steps 2000 --out {o}", r"x 2,000 steps"),
    ("sweep --gains {g} --grid 3 --steps 2000000 --out {o}", "--steps 2000000"),
    ("design --model {m} --degree 40 --out {o}", "--degree 40: gains of"),
    ("tune --model {m} --degree 40 --out {o}", "--degree 40: gains of"),
    ("tune --model {m} --train 100000 --test 1 --out {o}", "100,001 runs"),
    ("tune --model {m} --iterations 1000000000000 --out {o}", "--iterations 10"),
    ("simulate --multisine --samples 2000000 --out {o}", "--samples 2000000"),
    ("simulate --system chain:100000 --multisine --out {o}", "200000 states"),
    ("identify --data {d} --structure unique:40:1 --out {o}", "unique:40:1: a model"),
]


@pytest.mark.parametrize(
    "line, message", LIMIT_CASES, ids=[c[0][:40] for c in LIMIT_CASES]
)
def test_load_limits_before_any_allocation(files, tmp_path, no_work, line, message):
    argv = line.format(
        g=files / "gains.npz", m=files / "model.npz", d=files / "data.npz",
        o=tmp_path / "o.npz",
    ).split()  # fmt: skip
    text = _user_error(argv, message)
    assert "limit" in text and "library" in text  # the limit, and how to go past it
    assert not (tmp_path / "o.npz").exists()


@pytest.mark.parametrize("command", ["simulate", "sweep", "tune"])
def test_help_states_the_load_limits(command, capsys):
    with pytest.raises(SystemExit):
        cli.main([command, "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "load limits:" in text and "runs <= 100,000" in text and "2**32" in text
    assert "JAXCMSD_MAX_FILE_BYTES" in text


def test_reproduce_arguments_are_checked_before_any_stage(tmp_path, no_work):
    out = tmp_path / "results"
    for value in ("nan", "0", "-1", "inf"):
        _user_error(
            ["reproduce", "--out", out, "--quick", "--tuning-learning-rate", value],
            "--tuning-learning-rate",
        )
    _user_error(["reproduce", "--out", out, "--tuning-train", "0"], "must be >= 1")
    _user_error(
        ["reproduce", "--out", out, "--tuning-test", "1000000"], "1,000,000 runs"
    )
    _user_error(
        ["reproduce", "--out", out, "--tuning-iterations", "1000000000000"],
        "1,000,000,000,000 iterations: more than",
    )
    assert not out.exists()
    with pytest.raises(ValueError, match="tuning_learning_rate must be a finite"):
        jaxcmsd.paper.ReproduceConfig(tuning_learning_rate=float("nan"))


def test_a_huge_archive_is_refused_before_it_is_decompressed(
    files, tmp_path, monkeypatch
):
    from jaxcmsd.io import read_npz

    bomb = tmp_path / "bomb.npz"
    np.savez_compressed(bomb, inputs=np.zeros((200_000, 2)))  # 3.2 MB in ~3 kB
    assert bomb.stat().st_size < 20_000
    monkeypatch.setenv("JAXCMSD_MAX_FILE_BYTES", "1000000")
    with pytest.raises(ValueError, match="more than the limit of 1000000 bytes"):
        read_npz(bomb)
    _user_error(
        ["simulate", "--inputs", bomb, "--out", tmp_path / "o.npz"],
        "limit of 1000000 bytes .*JAXCMSD_MAX_FILE_BYTES",
    )
    monkeypatch.delenv("JAXCMSD_MAX_FILE_BYTES")
    with pytest.raises(ValueError, match="limit of 1000 bytes"):
        read_npz(bomb, max_bytes=1000)
    assert read_npz(bomb)["inputs"].shape == (200_000, 2)


def test_an_npy_header_larger_than_its_data_is_refused(files, tmp_path, no_work):
    # A member whose .npy header claims 10^12 float64 (8 TB) but holds 16 bytes.
    header = {"descr": "<f8", "fortran_order": False, "shape": (10**12,)}
    buffer = io.BytesIO()
    np.lib.format.write_array_header_1_0(buffer, header)
    path = tmp_path / "liar.npz"
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("inputs.npy", buffer.getvalue() + bytes(16))
    _user_error(
        ["simulate", "--inputs", path, "--out", tmp_path / "o.npz"],
        r"claims shape \(1000000000000,\).*truncated or corrupt",
    )


# --- Outputs: never an input, never twice, writable before the work -----------------


def test_an_output_that_is_an_input_is_refused(files, tmp_path, no_work):
    data = tmp_path / "d.npz"
    data.write_bytes((files / "data.npz").read_bytes())
    model = tmp_path / "m.npz"
    model.write_bytes((files / "model.npz").read_bytes())
    (tmp_path / "link.npz").symlink_to(model)
    os.link(model, tmp_path / "hard.npz")
    csv = tmp_path / "u.csv"
    csv.write_text("u1,u2\n0.1,0.2\n")
    before = {p: p.read_bytes() for p in (data, model, csv)}
    cases = [
        (["identify", "--data", data, "--out", data], "--out .*is the input --data"),
        (["identify", "--data", data, "--out", tmp_path / "x", "--report", data],
         "--report .*is the input --data"),
        (["design", "--model", model, "--out", model], "is the input --model"),
        (["design", "--model", tmp_path / "link.npz", "--out", model], "is the input"),
        (["design", "--model", model, "--out", tmp_path / "hard.npz"], "is the input"),
        (["simulate", "--inputs", csv, "--out", csv], "is the input --inputs"),
        (["tune", "--model", model, "--out", tmp_path / "t", "--gains-out", model],
         "--gains-out .*is the input --model"),
        (["sweep", "--gains", files / "gains.npz", "--grid", "2",
          "--out", files / "gains.npz"], "is the input --gains"),
    ]  # fmt: skip
    for argv, message in cases:
        _user_error(argv, message)
    assert {p: p.read_bytes() for p in before} == before
    assert not (tmp_path / "x").exists() and not (tmp_path / "t").exists()


def test_two_outputs_with_one_path_are_refused(files, tmp_path, no_work):
    x = tmp_path / "x"
    _user_error(
        ["identify", "--data", files / "data.npz", "--out", x, "--report", x],
        "--report .*is also --out",
    )
    _user_error(
        ["tune", "--model", files / "model.npz", "--out", x, "--gains-out",
         f"{tmp_path}/./x"],
        "is also --out",
    )  # fmt: skip
    assert not x.exists()


@pytest.mark.parametrize("bad", ["/sys/t.json", "/proc/t.json"])
def test_an_unwritable_output_fails_before_the_work(files, tmp_path, no_work, bad):
    if os.access(Path(bad).parent, os.W_OK) and not Path(bad).parent.is_mount():
        pytest.skip(f"{Path(bad).parent} is writable here")
    gains = tmp_path / "tg.npz"
    _user_error(
        ["tune", "--model", files / "model.npz", "--out", bad, "--gains-out", gains],
        f"--out {bad}: cannot write",
    )
    assert list(tmp_path.iterdir()) == []


def test_several_outputs_are_written_all_or_none(tmp_path):
    from jaxcmsd.io import save_json, write_together

    first, second = tmp_path / "a.json", tmp_path / "b.json"
    save_json(first, {"old": 1})

    def broken(path):
        raise OSError(28, "No space left on device")

    with pytest.raises(OSError, match="No space"):
        write_together([(first, lambda p: save_json(p, {"new": 1})), (second, broken)])
    assert json.loads(first.read_text()) == {"old": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json"]
    write_together(
        [
            (first, lambda p: save_json(p, {"new": 1})),
            (second, lambda p: save_json(p, 2)),
        ]
    )
    assert json.loads(first.read_text()) == {"new": 1} and second.read_text() == "2\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json", "b.json"]


# --- Permissions, kills, Ctrl-C ------------------------------------------------------


@contextlib.contextmanager
def _umask(mask):
    old = os.umask(mask)
    try:
        yield
    finally:
        os.umask(old)


def test_permissions_follow_the_umask_and_an_overwrite_keeps_the_mode(tmp_path):
    from jaxcmsd.io import save_json, save_npz, write_together

    for mask in (0o022, 0o027):
        with _umask(mask):
            save_npz(tmp_path / f"{mask}.npz", {"a": np.ones(2)})
            save_json(tmp_path / f"{mask}.json", [1])
            write_together([(tmp_path / f"{mask}.t", lambda p: save_json(p, 1))])
        for suffix in ("npz", "json", "t"):
            mode = (tmp_path / f"{mask}.{suffix}").stat().st_mode & 0o777
            assert mode == 0o666 & ~mask, (suffix, oct(mode))
    target = tmp_path / "kept.json"
    save_json(target, [1])
    target.chmod(0o640)
    with _umask(0o022):
        save_json(target, [2])
        write_together([(target, lambda p: save_json(p, [3]))])
    assert target.stat().st_mode & 0o777 == 0o640 and json.loads(
        target.read_text()
    ) == [3]


_KILLED_WRITER = """
import sys, time
from jaxcmsd.io import atomic_write

def write(f):
    f.write(bytes(2_000_000))
    f.flush()
    print("writing", flush=True)
    time.sleep(60)

atomic_write(sys.argv[1], write)
"""


def test_sigterm_during_a_write_leaves_no_temporary_file(tmp_path):
    proc = subprocess.Popen(
        [sys.executable, "-c", _KILLED_WRITER, str(tmp_path / "big.npz")],
        stdout=subprocess.PIPE, text=True, cwd=ROOT,
    )  # fmt: skip
    try:
        assert proc.stdout.readline().strip() == "writing"
        assert any(tmp_path.iterdir())  # the temporary file, while it is written
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == -signal.SIGTERM  # killed as it would have been
    finally:
        proc.kill()
        proc.stdout.close()
    assert list(tmp_path.iterdir()) == []


def test_a_stale_temporary_file_of_a_killed_write_is_removed_next_time(tmp_path):
    from jaxcmsd.io import save_json

    stale = tmp_path / ".r.json.abcd1234.jaxcmsd-tmp"
    fresh = tmp_path / ".r.json.efgh5678.jaxcmsd-tmp"  # maybe a write still running
    other = tmp_path / ".q.json.abcd1234.jaxcmsd-tmp"  # another destination's
    for p in (stale, fresh, other):
        p.write_bytes(b"half")
    hour_ago = time.time() - 3600
    for p in (stale, other):
        os.utime(p, (hour_ago, hour_ago))
    save_json(tmp_path / "r.json", [1])
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        ["r.json", fresh.name, other.name]
    )


_CTRL_C = """
import sys
import jaxcmsd.cli, jaxcmsd_console
print("ready", flush=True)
sys.exit(jaxcmsd_console.main(sys.argv[1:]))
"""


def test_ctrl_c_during_a_sweep_is_one_line_exit_130(files, tmp_path):
    out = tmp_path / "s.json"
    argv = ["sweep", "--gains", str(files / "gains.npz"), "--random", "2000",
            "--steps", "3000", "--extent", "0.5", "--out", str(out)]  # fmt: skip
    proc = subprocess.Popen(
        [sys.executable, "-c", _CTRL_C, *argv],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
    )  # fmt: skip
    try:
        assert proc.stdout.readline().strip() == "ready"
        time.sleep(1.0)  # into the checks and the compile
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 130, err
    assert err.strip() == "jaxcmsd sweep: interrupted", err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("damage", ["unknown-method", "encrypted"])
def test_a_zip_claiming_an_unknown_method_or_encryption_is_a_clear_error(
    tmp_path, damage
):
    # Found by the fuzz harness's nightly profile: one flipped bit in the zip
    # directory made loading raise NotImplementedError or RuntimeError.
    path = tmp_path / "g.npz"
    jaxcmsd.save_gains(path, (np.ones((2, 4)),))
    blob = bytearray(path.read_bytes())
    for signature, flags_at, method_at in (
        (b"PK\x03\x04", 6, 8),
        (b"PK\x01\x02", 8, 10),
    ):
        start = 0
        while (i := blob.find(signature, start)) >= 0:
            if damage == "encrypted":
                blob[i + flags_at] |= 1
            else:
                blob[i + method_at : i + method_at + 2] = (99).to_bytes(2, "little")
            start = i + 4
    path.write_bytes(bytes(blob))
    for load in (jaxcmsd.load_gains, jaxcmsd.read_header, jaxcmsd.io.load_npz):
        with pytest.raises(ValueError, match=f"{path}: not a readable .npz file"):
            load(path)
    _user_error(
        ["sweep", "--gains", path, "--grid", "2", "--out", tmp_path / "s.json"],
        "not a readable",
    )


def test_an_unused_seed_is_still_checked(files, tmp_path, no_work):
    _user_error(
        f"sweep --gains {files / 'gains.npz'} --grid 2 --seed 99999999999999999999999 "
        f"--out {tmp_path / 's.json'}".split(),
        r"--seed 99999999999999999999999: must be in \[0, 2\*\*32\)",
    )


def test_a_value_only_the_library_can_judge_is_one_line(files, tmp_path):
    # --extent 1e308 passes the CLI's own checks (finite, > 0); the library refuses
    # the box (its width overflows), and that is one line, not a traceback.
    text = _user_error(
        f"sweep --gains {files / 'gains.npz'} --random 2 --steps 2 --extent 1e308 "
        f"--out {tmp_path / 's.json'}".split(),
        "extent must be at most",
    )
    assert "Traceback" not in text
    assert not (tmp_path / "s.json").exists()


# --- Found by the review of this change ----------------------------------------------

_HANDLED_WRITER = """
import signal, sys, time
from jaxcmsd.io import atomic_write

got = []
signal.signal(signal.SIGTERM, lambda s, f: got.append(s))  # e.g. "checkpoint, go on"

def write(f):
    f.write(b"kept")
    f.flush()
    print("writing", flush=True)
    time.sleep(2)  # the SIGTERM arrives here

atomic_write(sys.argv[1], write)
print("handled", got, flush=True)
"""


def test_an_application_sigterm_handler_is_left_alone_and_the_write_kept(tmp_path):
    proc = subprocess.Popen(
        [sys.executable, "-c", _HANDLED_WRITER, str(tmp_path / "a.txt")],
        stdout=subprocess.PIPE, text=True, cwd=ROOT,
    )  # fmt: skip
    try:
        assert proc.stdout.readline().strip() == "writing"
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == 0
        assert proc.stdout.readline().strip() == f"handled [{int(signal.SIGTERM)}]"
    finally:
        proc.kill()
        proc.stdout.close()
    assert (tmp_path / "a.txt").read_bytes() == b"kept"
    assert [p.name for p in tmp_path.iterdir()] == ["a.txt"]


def test_a_stale_staging_folder_of_write_together_is_removed_next_time(tmp_path):
    from jaxcmsd.io import save_json, write_together

    # What a SIGKILL during write_together leaves: its private staging folder,
    # holding the nested temporary file of the saver.
    stale = tmp_path / ".r.json.abcd1234.jaxcmsd-tmp"
    stale.mkdir()
    (stale / ".r.json.efgh5678.jaxcmsd-tmp").write_bytes(b"half")
    hour_ago = time.time() - 3600
    os.utime(stale, (hour_ago, hour_ago))
    write_together([(tmp_path / "r.json", lambda p: save_json(p, [1]))])
    assert [p.name for p in tmp_path.iterdir()] == ["r.json"]
    assert json.loads((tmp_path / "r.json").read_text()) == [1]


def test_a_symlink_loop_as_an_output_is_one_line(files, tmp_path):
    loop = tmp_path / "loop"
    loop.symlink_to(loop)
    _user_error(
        ["design", "--model", files / "model.npz", "--out", loop], "--out .*loop"
    )


@pytest.mark.parametrize("argv", [["bogus"], []], ids=["bogus", "nothing"])
def test_top_level_usage_errors_are_one_line(argv, capsys):
    with pytest.raises(SystemExit) as info:
        cli.main(argv)
    assert info.value.code == 2
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("jaxcmsd: error: "), lines
