"""Saved models, gains and datasets: exact round trips, and every way a file can be
wrong (tampered, foreign, other version, other kind, malformed, half-written) is
refused with a one-line error naming the file."""

import json

import jax
import numpy as np
import pytest

import jaxcmsd
from jaxcmsd._saved import _save
from jaxcmsd.io import FORMAT_KEY, save_npz

DTYPES = (np.float32, np.float64)


def _random_model(rng, dtype):
    n, m = 4, 2
    A = [rng.standard_normal((n, n**i)).astype(dtype) for i in (1, 2, 3)]
    B = [rng.standard_normal((n, m * n**i)).astype(dtype) for i in (0, 1)]
    # Values whose bits == would not distinguish: signed zero, a subnormal.
    A[0][0, 0], A[0][0, 1] = -0.0, np.finfo(dtype).smallest_subnormal
    return jaxcmsd.PolynomialModel(A, B)


def _random_gains(rng, dtype):
    return tuple(rng.standard_normal((2, 4**j)).astype(dtype) for j in (1, 2, 3))


def _random_dataset(rng, dtype):
    clean = rng.standard_normal((11, 4)).astype(dtype)
    noisy = clean + (0.01 * rng.standard_normal((11, 4))).astype(dtype)
    inputs = rng.standard_normal((10, 2)).astype(dtype)
    return jaxcmsd.Dataset(noisy, inputs, 0.01, clean)


def _assert_bitwise(got, want):
    got, want = np.asarray(got), np.asarray(want)
    assert got.dtype == want.dtype and got.shape == want.shape
    assert got.tobytes() == want.tobytes()


def _rewrite(path, change_arrays=None, change_header=None):
    """Rewrite a saved file with NumPy alone, as someone editing it by hand would."""
    with np.load(path, allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    header = json.loads(str(arrays.pop(FORMAT_KEY)))
    if change_arrays is not None:
        change_arrays(arrays)
    if change_header is not None:
        change_header(header)
    np.savez(path, **arrays, **{FORMAT_KEY: np.asarray(json.dumps(header))})


def _raises(load, path, match):
    with pytest.raises(ValueError, match=match) as info:
        load(path)
    message = str(info.value)
    assert message.startswith(str(path)) and "\n" not in message
    return message


@pytest.mark.parametrize("dtype", DTYPES, ids=lambda d: np.dtype(d).name)
def test_model_round_trip_is_bitwise(tmp_path, dtype):
    model = _random_model(np.random.default_rng(0), dtype)
    config = {"command": "test", "structure": "unique:3:1", "weights": [1.0, 0.5]}
    jaxcmsd.save_model(tmp_path / "model.npz", model, config)
    back = jaxcmsd.load_model(tmp_path / "model.npz")
    assert isinstance(back, jaxcmsd.PolynomialModel)
    assert len(back.A) == 3 and len(back.B) == 2
    for got, want in zip(back.A + back.B, model.A + model.B):
        _assert_bitwise(got, want)
    header = jaxcmsd.read_header(tmp_path / "model.npz")
    assert header.kind == "model" and header.version == jaxcmsd.__version__
    assert header.config == config
    assert header.arrays["A2"] == (np.dtype(dtype).str, (4, 16))
    assert len(header.sha256) == 64
    assert not list(tmp_path.glob(".*.tmp"))


@pytest.mark.parametrize("dtype", DTYPES, ids=lambda d: np.dtype(d).name)
def test_gains_round_trip_is_bitwise(tmp_path, dtype):
    gains = _random_gains(np.random.default_rng(1), dtype)
    jaxcmsd.save_gains(tmp_path / "gains.npz", gains)
    back = jaxcmsd.load_gains(tmp_path / "gains.npz")
    assert isinstance(back, tuple) and len(back) == 3
    for got, want in zip(back, gains):
        _assert_bitwise(got, want)
    assert jaxcmsd.read_header(tmp_path / "gains.npz").config == {}
    # What a controller holds saves as it is.
    controller = jaxcmsd.PolynomialController(back, 5.0)
    jaxcmsd.save_gains(tmp_path / "again.npz", controller.gains)
    for got, want in zip(jaxcmsd.load_gains(tmp_path / "again.npz"), gains):
        _assert_bitwise(got, want)


@pytest.mark.parametrize("dtype", DTYPES, ids=lambda d: np.dtype(d).name)
def test_dataset_round_trip_is_bitwise(tmp_path, dtype):
    data = _random_dataset(np.random.default_rng(2), dtype)
    jaxcmsd.save_dataset(tmp_path / "data.npz", data, {"noise_std": 0.01})
    back = jaxcmsd.load_dataset(tmp_path / "data.npz")
    assert isinstance(back, jaxcmsd.Dataset)
    for name in ("states", "inputs", "dt", "clean_states"):
        _assert_bitwise(getattr(back, name), getattr(data, name))
    assert not np.array_equal(back.states, back.clean_states)
    assert jaxcmsd.read_header(tmp_path / "data.npz").config == {"noise_std": 0.01}


def test_tampered_arrays_are_detected(tmp_path):
    path = tmp_path / "model.npz"
    jaxcmsd.save_model(path, _random_model(np.random.default_rng(3), np.float64))

    def nudge(arrays):
        a = arrays["B1"].copy()
        a[2, 5] = np.nextafter(a[2, 5], np.inf)  # one ulp
        arrays["B1"] = a

    _rewrite(path, nudge)
    _raises(jaxcmsd.load_model, path, "checksum mismatch")
    _raises(jaxcmsd.read_header, path, "checksum mismatch")

    jaxcmsd.save_model(path, _random_model(np.random.default_rng(3), np.float64))
    _rewrite(path, lambda a: a.update(A1=a["A1"].astype(np.float32)))
    _raises(jaxcmsd.load_model, path, r"array 'A1' is <f4 \(4, 4\), the header says")

    jaxcmsd.save_model(path, _random_model(np.random.default_rng(3), np.float64))
    _rewrite(path, lambda a: a.pop("A3"))
    _raises(jaxcmsd.load_model, path, "the header lists arrays")


def test_consistent_forgery_with_a_bad_shape_is_refused(tmp_path):
    # Arrays and header rewritten together (checksum recomputed): still a bad model.
    path = tmp_path / "model.npz"
    arrays = {"A1": np.zeros((4, 4)), "A2": np.zeros((4, 15)), "B0": np.zeros((4, 2))}
    _save(path, "model", arrays, None)
    _raises(jaxcmsd.load_model, path, r"A_2 must have shape \(4, 16\)")
    _save(path, "model", {"A1": np.zeros((4, 4)), "B1": np.zeros((4, 8))}, None)
    _raises(jaxcmsd.load_model, path, "a saved model holds arrays")


def test_foreign_missing_and_broken_files_are_refused(tmp_path):
    np.savez(tmp_path / "foreign.npz", A1=np.zeros((4, 4)))
    _raises(jaxcmsd.load_model, tmp_path / "foreign.npz", "not a jaxcmsd file")
    save_npz(tmp_path / "plain.npz", {"states": np.zeros((3, 4))}, meta={"x": 1})
    _raises(jaxcmsd.load_dataset, tmp_path / "plain.npz", "not a saved jaxcmsd result")
    (tmp_path / "broken.npz").write_bytes(b"PK\x03\x04 half a zip")
    _raises(jaxcmsd.load_gains, tmp_path / "broken.npz", "not a readable .npz")
    np.save(tmp_path / "array.npy", np.zeros(3))
    _raises(jaxcmsd.load_gains, tmp_path / "array.npy", "not a readable .npz")
    _raises(jaxcmsd.load_model, tmp_path / "missing.npz", "no such file")
    _raises(jaxcmsd.load_model, tmp_path, "a folder, not a file")


def test_a_file_from_another_version_is_refused(tmp_path):
    path = tmp_path / "gains.npz"
    jaxcmsd.save_gains(path, _random_gains(np.random.default_rng(4), np.float64))
    _rewrite(path, change_header=lambda h: h.update(version="0.0.1"))
    message = _raises(jaxcmsd.load_gains, path, "written by jaxcmsd 0.0.1")
    assert f"written by jaxcmsd 0.0.1, this is {jaxcmsd.__version__}" in message
    # The header stays readable, to find out what the file is.
    assert jaxcmsd.read_header(path).version == "0.0.1"


@pytest.mark.parametrize(
    "save, obj, load, match",
    [
        ("gains", _random_gains, jaxcmsd.load_model, "holds gains, not a model"),
        ("model", _random_model, jaxcmsd.load_dataset, "holds a model, not a dataset"),
        ("dataset", _random_dataset, jaxcmsd.load_gains, "holds a dataset, not gains"),
    ],
)
def test_a_file_of_another_kind_is_refused(tmp_path, save, obj, load, match):
    path = tmp_path / f"{save}.npz"
    getattr(jaxcmsd, f"save_{save}")(path, obj(np.random.default_rng(5), np.float64))
    _raises(load, path, match)
    assert jaxcmsd.read_header(path).kind == save


@pytest.mark.parametrize(
    "change, match",
    [
        (lambda h: h["meta"].pop("sha256"), "malformed header"),
        (lambda h: h["meta"].update(kind="controller"), "malformed header"),
        (lambda h: h["meta"].update(arrays={"K1": {"dtype": "<f8"}}), "malformed"),
        (lambda h: h["meta"].update(config=[1, 2]), "malformed header"),
        (lambda h: h.update(meta="gains"), "not a saved jaxcmsd result"),
        (lambda h: h.pop("meta"), "malformed __jaxcmsd__ header"),
    ],
)
def test_a_malformed_header_is_refused(tmp_path, change, match):
    path = tmp_path / "gains.npz"
    jaxcmsd.save_gains(path, _random_gains(np.random.default_rng(6), np.float64))
    _rewrite(path, change_header=change)
    _raises(jaxcmsd.load_gains, path, match)


def test_a_header_that_is_not_json_is_refused(tmp_path):
    path = tmp_path / "gains.npz"
    jaxcmsd.save_gains(path, _random_gains(np.random.default_rng(6), np.float64))
    with np.load(path, allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    arrays[FORMAT_KEY] = np.asarray("{not json")
    np.savez(path, **arrays)
    _raises(jaxcmsd.load_gains, path, "malformed __jaxcmsd__ header")


def test_float64_file_in_32_bit_mode_is_refused_not_truncated(tmp_path):
    path = tmp_path / "gains.npz"
    gains = _random_gains(np.random.default_rng(7), np.float64)
    jaxcmsd.save_gains(path, gains)
    with jax.enable_x64(False):
        _raises(jaxcmsd.load_gains, path, "64-bit mode")
    jaxcmsd.save_gains(path, tuple(k.astype(np.float32) for k in gains))
    with jax.enable_x64(False):
        for got, want in zip(jaxcmsd.load_gains(path), gains):
            _assert_bitwise(got, want.astype(np.float32))


def test_bad_arguments_to_save_write_nothing(tmp_path):
    rng = np.random.default_rng(8)
    with pytest.raises(ValueError, match="JSON-serialisable"):
        jaxcmsd.save_model(tmp_path / "m.npz", _random_model(rng, float), {"f": print})
    with pytest.raises(ValueError, match="JSON-serialisable"):
        jaxcmsd.save_gains(tmp_path / "g.npz", _random_gains(rng, float), {"x": np.nan})
    with pytest.raises(ValueError, match="config must be a dict"):
        jaxcmsd.save_gains(tmp_path / "g.npz", _random_gains(rng, float), [1])
    with pytest.raises(ValueError, match="must be a PolynomialModel"):
        jaxcmsd.save_model(tmp_path / "m.npz", _random_gains(rng, float))
    with pytest.raises(ValueError, match=r"K_2 must have shape \(2, 16\)"):
        jaxcmsd.save_gains(tmp_path / "g.npz", (np.zeros((2, 4)), np.zeros((2, 4))))
    with pytest.raises(ValueError, match="must be a Dataset"):
        jaxcmsd.save_dataset(tmp_path / "d.npz", {"states": np.zeros((2, 4))})
    assert list(tmp_path.iterdir()) == []


def test_an_interrupted_write_leaves_no_file_under_the_final_name(
    tmp_path, monkeypatch
):
    path = tmp_path / "model.npz"
    rng = np.random.default_rng(9)
    old = _random_model(rng, np.float64)
    real = np.savez_compressed

    def crash(f, **arrays):
        real(f, **arrays)  # the whole archive reaches the temporary file...
        raise KeyboardInterrupt  # ...and the run dies before it is moved into place

    monkeypatch.setattr(np, "savez_compressed", crash)
    with pytest.raises(KeyboardInterrupt):
        jaxcmsd.save_model(path, old)
    assert list(tmp_path.iterdir()) == []

    monkeypatch.setattr(np, "savez_compressed", real)
    jaxcmsd.save_model(path, old)
    monkeypatch.setattr(np, "savez_compressed", crash)
    with pytest.raises(KeyboardInterrupt):
        jaxcmsd.save_model(path, _random_model(rng, np.float64))
    # The previous file is intact and nothing else is left behind.
    assert [p.name for p in tmp_path.iterdir()] == ["model.npz"]
    for got, want in zip(jaxcmsd.load_model(path).A, old.A):
        _assert_bitwise(got, want)
