"""Input-output data in and out: `load_io_data` on plain CSV and NPZ files and saved
datasets (column choice, strict numbers, the sample time, the errors), the real
Silverbox file, and NARX models through `save_model` / `load_model` (exact round
trips in float32 and float64; a tampered file refused)."""

import json
import re
import time

import numpy as np
import pytest
from helpers import silverbox_path

import jaxcmsd as jc
from jaxcmsd.io import FORMAT_KEY

DT = 0.01


def _write(tmp_path, text, name="d.csv"):
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


# --- CSV -----------------------------------------------------------------------------


def test_csv_with_a_quoted_header_and_trailing_commas(tmp_path):
    # The Silverbox file's layout: quoted names, a trailing comma, a last blank line.
    path = _write(tmp_path, '"V1","V2",\n0.5,-1.25,\n1e-3,2,\n-3,.5,\n\n')
    data = jc.load_io_data(path, inputs=("V1",), outputs=("V2",), dt=DT)
    assert isinstance(data, jc.IODataset) and data.outputs.dtype == np.float64
    np.testing.assert_array_equal(data.inputs[:, 0], [0.5, 1e-3, -3])
    np.testing.assert_array_equal(data.outputs[:, 0], [-1.25, 2, 0.5])
    assert float(data.dt) == DT


@pytest.mark.parametrize("bom", ["", "\ufeff"], ids=["plain", "bom"])
def test_csv_names_indices_and_several_channels(tmp_path, bom):
    text = bom + "# a comment\n t , u1, u2 ,y\n0,1,2,3\n\n# another\n1, 4 ,5,6\n"
    path = _write(tmp_path, text)
    data = jc.load_io_data(path, inputs=("u2", 1), outputs="y", dt=DT)
    np.testing.assert_array_equal(data.inputs, [[2, 1], [5, 4]])
    np.testing.assert_array_equal(data.outputs, [[3], [6]])
    # A string of digits that is no column's name is an index too.
    again = jc.load_io_data(path, inputs=("2", "1"), outputs=("3",), dt=DT)
    np.testing.assert_array_equal(again.inputs, data.inputs)


def test_csv_columns_not_chosen_are_not_read(tmp_path):
    path = _write(tmp_path, "when,u,y\nmonday,1,2\ntuesday,3,4\n")
    data = jc.load_io_data(path, inputs=("u",), outputs=("y",), dt=DT)
    np.testing.assert_array_equal(data.outputs[:, 0], [2, 4])


BAD_CELLS = {
    "underscore": "1_0",
    "nan": "nan",
    "inf": "inf",
    "empty": "",
    "letter": "0.1O",
    "comma decimal": '"0,1"',
    "overflow": "1e999",
}


@pytest.mark.parametrize("name", list(BAD_CELLS))
def test_csv_bad_numbers_name_the_line_and_column(tmp_path, name):
    path = _write(tmp_path, f"u,y\n0.1,0.2\n0.3,{BAD_CELLS[name]}\n")
    with pytest.raises(
        ValueError, match=rf"^{re.escape(str(path))} line 3, column 'y'"
    ):
        jc.load_io_data(path, inputs=("u",), outputs=("y",), dt=DT)


def test_csv_structural_errors(tmp_path):
    def fails(text, match, **columns):
        path = _write(tmp_path, text)
        columns = columns or dict(inputs=("u",), outputs=("y",))
        with pytest.raises(ValueError, match=match):
            jc.load_io_data(path, dt=DT, **columns)

    fails("u,y\n1,2\n3\n", "line 3: expected 2 cells")
    fails("u,y\n1,2\n3,4,5\n", "line 3: expected 2 cells")
    fails(
        "u,y\n1,2\n",
        r"no column 'v'; its columns are 'u', 'y'",
        inputs="v",
        outputs="y",
    )
    fails("u,y\n1,2\n", r"no column 5: it has 2 columns", inputs=5, outputs="y")
    fails("0.1,0.2\n0.3,0.4\n", "line 1: expected a header of column names")
    fails("u,,y\n1,2,3\n", "column 1 of the header has no name")
    fails("u,y\n", "no data rows")
    fails("\n# nothing\n", "empty")
    fails("u,u\n1,2\n", "names column 'u' more than once", inputs="u", outputs="u")
    fails('u,y\n"1,2\n', "line 2: not a CSV line")
    path = tmp_path / "latin.csv"
    path.write_bytes(b"u,y\n1,2\xe9\n")
    with pytest.raises(ValueError, match="not a UTF-8 text"):
        jc.load_io_data(path, inputs="u", outputs="y", dt=DT)
    path.write_bytes(b"u,y\n1,2\n3,\x004\n")
    with pytest.raises(ValueError, match="line 3: holds a NUL byte"):
        jc.load_io_data(path, inputs="u", outputs="y", dt=DT)
    with pytest.raises(ValueError, match="no such file"):
        jc.load_io_data(tmp_path / "missing.csv", inputs="u", outputs="y", dt=DT)
    with pytest.raises(ValueError, match="inputs must be"):
        jc.load_io_data(path, inputs=(), outputs="y", dt=DT)


def test_csv_sample_time(tmp_path):
    path = _write(tmp_path, "u,y,dt\n1,2,0.5\n3,4,0.5\n")
    assert float(jc.load_io_data(path, inputs="u", outputs="y").dt) == 0.5
    # The argument wins over the file.
    assert float(jc.load_io_data(path, inputs="u", outputs="y", dt=0.1).dt) == 0.1
    path = _write(tmp_path, "u,y,dt\n1,2,0.5\n3,4,0.25\n")
    with pytest.raises(ValueError, match="'dt' column is not constant"):
        jc.load_io_data(path, inputs="u", outputs="y")
    path = _write(tmp_path, "u,y\n1,2\n")
    with pytest.raises(ValueError, match="no sample time: the file has no 'dt' column"):
        jc.load_io_data(path, inputs="u", outputs="y")
    with pytest.raises(ValueError, match="dt must be positive and finite"):
        jc.load_io_data(path, inputs="u", outputs="y", dt=-1.0)


def test_max_samples_is_checked_before_parsing(tmp_path):
    path = _write(tmp_path, "u,y\n" + "1,x\n" * 11)  # the bad cells are not reached
    with pytest.raises(ValueError, match="11 samples, more than max_samples = 10"):
        jc.load_io_data(path, inputs="u", outputs="y", dt=DT, max_samples=10)


# --- NPZ and saved datasets ----------------------------------------------------------


def test_npz_keys_and_columns(tmp_path):
    rng = np.random.default_rng(0)
    table = rng.normal(size=(20, 3))
    path = tmp_path / "d.npz"
    np.savez(
        path,
        u=rng.normal(size=20).astype(np.float32),
        y=rng.normal(size=(20, 1)).astype(np.float32),
        table=table,
        counts=np.arange(20),
        dt=np.float64(0.5),
    )
    data = jc.load_io_data(path, inputs=("u",), outputs=("y",))
    assert data.outputs.dtype == np.float32 and float(data.dt) == 0.5
    data = jc.load_io_data(path, inputs=("table:2", "counts"), outputs=("table:0",))
    assert data.inputs.dtype == np.float64
    np.testing.assert_array_equal(
        data.inputs, np.stack([table[:, 2], np.arange(20)], 1)
    )
    np.testing.assert_array_equal(data.outputs[:, 0], table[:, 0])

    def fails(match, **columns):
        with pytest.raises(ValueError, match=match):
            jc.load_io_data(path, **columns)

    fails(r"no array 'v'; it holds 'counts' \(20,\)", inputs="v", outputs="y")
    fails(r"array 'table' has shape \(20, 3\).*'table:0'", inputs="table", outputs="y")
    fails(r"'table:3': .*shape \(20, 3\), no column 3", inputs="table:3", outputs="y")
    fails("chosen by key", inputs=0, outputs="y")
    np.savez(path, u=np.ones(5), y=np.ones(4), b=np.ones(5, bool), n=[1.0, np.nan])
    fails("different lengths", inputs="u", outputs="y", dt=DT)
    fails("array 'b' is bool", inputs="b", outputs="u", dt=DT)
    fails(r"'n' is not finite \(sample 1: nan\)", inputs="n", outputs="n", dt=DT)
    np.savez(path, u=np.ones(5), v=np.ones(5))
    fails("no sample time: the file has no 'dt' key", inputs="u", outputs="v")
    np.savez(path, u=np.ones((20, 2)))
    with pytest.raises(ValueError, match="20 samples, more than max_samples = 5"):
        jc.load_io_data(path, inputs="u:0", outputs="u:1", dt=DT, max_samples=5)


def test_saved_datasets_and_other_results(tmp_path):
    rng = np.random.default_rng(1)
    saved = jc.Dataset(rng.normal(size=(11, 2)), rng.normal(size=(10, 1)), 0.05)
    jc.save_dataset(tmp_path / "data.npz", saved)
    data = jc.load_io_data(
        tmp_path / "data.npz", inputs=("inputs:0",), outputs=("states:1", "states:0")
    )
    np.testing.assert_array_equal(data.outputs, np.asarray(saved.states)[:10, ::-1])
    np.testing.assert_array_equal(data.inputs, saved.inputs)
    assert float(data.dt) == 0.05
    jc.save_gains(tmp_path / "gains.npz", (np.ones((1, 2)),))
    with pytest.raises(ValueError, match="holds gains, not a dataset"):
        jc.load_io_data(tmp_path / "gains.npz", inputs="inputs", outputs="states:0")


def test_the_silverbox_file():
    path = silverbox_path()
    start = time.perf_counter()
    data = jc.load_io_data(path, inputs=("V1",), outputs=("V2",), dt=1 / 610.3515625)
    seconds = time.perf_counter() - start
    assert data.n_samples == 131072
    assert data.outputs.shape == (131072, 1) and data.inputs.shape == (131072, 1)
    # The first line of the published file: 0.0057756,0.0093978,
    assert float(data.inputs[0, 0]) == 0.0057756
    assert float(data.outputs[0, 0]) == 0.0093978
    assert seconds < 3.0, f"{seconds:.2f} s to load the Silverbox file"


# --- NARX models through save_model / load_model -------------------------------------


def _narx_model(dtype):
    structure = jc.NARXStructure.polynomial(2, 1, 2, n_outputs=2, n_inputs=1)
    structure = structure.select([0, 3, 1, 7, 12])  # not in the original order
    rng = np.random.default_rng(2)
    theta = rng.normal(size=(5, 2)).astype(dtype)
    theta[0, 0] = -0.0  # bits that == would not distinguish
    theta[1, 1] = np.finfo(dtype).smallest_subnormal
    return jc.NARXModel(structure, theta)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_narx_model_round_trip_is_exact(tmp_path, dtype):
    model = _narx_model(dtype)
    jc.save_model(tmp_path / "m.npz", model, {"command": "test"})
    got = jc.load_model(tmp_path / "m.npz")
    assert isinstance(got, jc.NARXModel)
    assert got.structure == model.structure
    assert got.theta.dtype == dtype
    np.testing.assert_array_equal(
        np.asarray(got.theta).view(np.uint8), np.asarray(model.theta).view(np.uint8)
    )
    header = jc.read_header(tmp_path / "m.npz")
    assert header.kind == "model" and header.config == {"command": "test"}
    assert header.narx_structure["terms"] == [list(t) for t in model.structure.terms]
    assert set(header.arrays) == {"theta"}
    # The old kind still loads as a PolynomialModel, and has no NARX structure.
    poly = model.to_polynomial_model()
    jc.save_model(tmp_path / "p.npz", poly)
    assert isinstance(jc.load_model(tmp_path / "p.npz"), jc.PolynomialModel)
    assert jc.read_header(tmp_path / "p.npz").narx_structure is None


def _edit(source, target, change, *, rehash):
    """Copy a saved file with its header edited by `change(meta)`; `rehash`: the
    checksum recomputed, so that only the content checks can catch it."""
    from jaxcmsd._saved import _digest

    with np.load(source, allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    header = json.loads(str(arrays.pop(FORMAT_KEY)))
    change(header["meta"])
    if rehash:
        structure = header["meta"].get("narx_structure")
        header["meta"]["sha256"] = _digest(arrays, structure)
    np.savez(target, **arrays, **{FORMAT_KEY: np.asarray(json.dumps(header))})
    return target


def test_a_tampered_narx_model_is_refused(tmp_path):
    source = tmp_path / "m.npz"
    jc.save_model(source, _narx_model(np.float64))

    def other_term(meta):
        meta["narx_structure"]["terms"][1] = [0, 0]

    # The structure is covered by the checksum, though it lives in the header.
    path = _edit(source, tmp_path / "a.npz", other_term, rehash=False)
    with pytest.raises(ValueError, match="checksum mismatch"):
        jc.load_model(path)

    def lags(meta):
        meta["narx_structure"]["output_lags"] = 1

    path = _edit(source, tmp_path / "b.npz", lags, rehash=True)
    with pytest.raises(ValueError, match=r"b\.npz: NARX term .* outside"):
        jc.load_model(path)

    def bad_type(meta):
        meta["narx_structure"]["current_input"] = 1

    path = _edit(source, tmp_path / "c.npz", bad_type, rehash=True)
    with pytest.raises(ValueError, match="malformed header.*current_input"):
        jc.load_model(path)

    def dropped(meta):
        del meta["narx_structure"]

    # Without its structure the file is a model with an array 'theta' only: no
    # PolynomialModel, and refused (the checksum first).
    path = _edit(source, tmp_path / "d.npz", dropped, rehash=False)
    with pytest.raises(ValueError, match="checksum mismatch"):
        jc.load_model(path)
    with pytest.raises(ValueError, match="must be a PolynomialModel or a NARXModel"):
        jc.save_model(tmp_path / "e.npz", "model")


def test_the_silverbox_gate(monkeypatch, tmp_path):
    """`helpers.silverbox_path`: a missing file skips, naming it, except in CI."""
    import helpers

    monkeypatch.setattr(helpers, "SILVERBOX", tmp_path)
    monkeypatch.delenv("CI", raising=False)
    with pytest.raises(pytest.skip.Exception, match="SNLS80mV.csv is missing"):
        helpers.silverbox_path()
    monkeypatch.setenv("CI", "true")
    with pytest.raises(pytest.fail.Exception, match="CI=true"):
        helpers.silverbox_path()
