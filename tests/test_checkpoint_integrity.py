"""Checkpoint records are verified against the run that reads them (issue 37, items 3
and 4): a record of `sweep(checkpoint_dir=)` or `tune_qr(checkpoint_dir=)` that is
swapped, renamed, shortened, retyped, edited (NaN, inf, an unknown status), has keys
dropped or added, its metadata changed or its bytes truncated is refused with a
one-line `ValueError` naming the file (on the command line: exit 2, one line), never
accepted into a result; and checkpoint paths that cannot hold records (a file, under
a file, a dangling symbolic link, unwritable, empty, an input, an output or a folder
holding one) are refused before any work.

Each defect is tried twice: *edited* (the file rewritten with its old header, as an
editor or a disk would leave it: the checksum no longer fits) and *re-signed* (the
corrupted content written through the library's own writer, so that the checksum
fits and only the checks of the content against the run can refuse it). The
hypothesis property draws such corruptions at random; what it does not refuse must
resume to the uninterrupted result, bitwise."""

import contextlib
import io
import json
import os
import shutil
import tempfile
import warnings
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from hypothesis import event, given, strategies as st
from test_fuzz import budget
from test_hostile_cli import _rng_model, _user_error, no_work  # noqa: F401 (a fixture)

import jaxcmsd as jc
from jaxcmsd import cli, paper
from jaxcmsd._checkpoint import Checkpoint
from jaxcmsd.io import FORMAT_KEY

N_STEPS = 20
ITERATIONS = 2


@pytest.fixture(scope="module")
def model():
    a1, a2, b0 = paper.table3_matrices(3000)
    return jc.PolynomialModel([a1, a2], [b0])


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A saved model and gains of the CMSD's shapes, for the command line."""
    d = tmp_path_factory.mktemp("inputs")
    rng = np.random.default_rng(1)
    jc.save_model(d / "model.npz", _rng_model())
    gains = (0.1 * rng.standard_normal((2, 4)), 0.01 * rng.standard_normal((2, 16)))
    jc.save_gains(d / "gains.npz", gains)
    return d


class _Run:
    """One checkpointed run: `call(directory)` runs it, `reference` is its
    uninterrupted result, `directory` its finished checkpoint (never modified:
    tests copy it)."""

    def __init__(self, call, directory):
        self.call = call
        self.directory = directory
        self.reference = call(directory)


@pytest.fixture(scope="module")
def sweep_run(model, tmp_path_factory):
    """Seven runs in blocks of two (the last of one), one of them escaping."""
    x0s = jc.sample_initial_states(jax.random.key(3), 6)
    x0s = jnp.concatenate([x0s, jnp.asarray([[300.0, 0.0, -300.0, 0.0]])])
    scenarios = jc.Scenarios(x0s, model)
    controller = jc.LinearController(jnp.asarray(paper.K1), 5.0)
    objective = jc.settling_cost(paper.TE)

    def call(directory):
        return jc.sweep(controller, scenarios, N_STEPS, objective=objective,
                        chunk_size=2, checkpoint_every=1,
                        checkpoint_dir=directory)  # fmt: skip

    run = _Run(call, tmp_path_factory.mktemp("sweep") / "ck")
    status = np.asarray(run.reference.status)
    assert bool(np.any(jc.run_failed(status))) and not bool(
        np.all(jc.run_failed(status))
    ), status
    assert sorted(p.name for p in run.directory.iterdir()) == [
        f"block-00000{b}.npz" for b in range(4)
    ]
    return run


@pytest.fixture(scope="module")
def tune_run(model, tmp_path_factory):
    """A tuning of two iterations; `snapshots` holds its record as written after
    iteration 0, after iteration 1, and finished (files outside the directory)."""
    design = jc.LQRDesign(model, 1, u_max=5.0)
    sc = jc.Scenarios(jc.sample_initial_states(jax.random.key(0), 6), model)
    objective = jc.settling_cost(paper.TE)

    def call(directory):
        return jc.tune_qr(design, objective, jc.DiagonalWeights.paper(),
                          optax.adam(0.1), sc[:4], sc[4:], n_steps=N_STEPS,
                          iterations=ITERATIONS, progress=False,
                          checkpoint_dir=directory)  # fmt: skip

    base = tmp_path_factory.mktemp("tune")
    snapshots = []
    save = Checkpoint.save

    def saved(self, name, arrays, meta=None):
        path = save(self, name, arrays, meta)
        snapshots.append(shutil.copy(path, base / f"snapshot-{len(snapshots)}.npz"))
        return path

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(Checkpoint, "save", saved)
        run = _Run(call, base / "ck")
    assert [_read(Path(p))[1]["meta"]["meta"]["next"] for p in snapshots] == [1, 2, 3]
    run.snapshots = [Path(p) for p in snapshots]
    return run


# --- reading and rewriting records ---------------------------------------------------


def _read(path: Path):
    """A record's arrays and header (the header's JSON as a dict)."""
    with np.load(path, allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    return arrays, json.loads(str(arrays.pop(FORMAT_KEY)))


def _edit(path: Path, arrays: dict, header: dict) -> None:
    """Rewrite a record with `arrays` under the header `header` as it is."""
    with open(path, "wb") as f:
        np.savez(f, **arrays, **{FORMAT_KEY: np.asarray(json.dumps(header))})


def _resign(path: Path, arrays: dict, header: dict) -> None:
    """Rewrite a record with `arrays` and metadata through the library's own writer
    (its kind and fingerprint as the header says): the checksum fits the content."""
    record = header["meta"]
    checkpoint = Checkpoint(path.parent, record["kind"], record["fingerprint"])
    checkpoint.save(path.stem, arrays, record["meta"])


def _copy(run, tmp_path) -> Path:
    directory = tmp_path / "ck"
    shutil.copytree(run.directory, directory)
    return directory


def _corrupt(path: Path, change, signed: bool) -> None:
    """`change(arrays, meta)` (the record's inner metadata, modified in place)
    applied to the record at `path`, edited or re-signed."""
    arrays, header = _read(path)
    arrays = change(arrays, header["meta"]["meta"]) or arrays
    (_resign if signed else _edit)(path, arrays, header)


def _refused(call, directory, names) -> str:
    """`call(directory)` must raise a one-line `ValueError` naming one of the files
    `names`; returns the message."""
    with pytest.raises(ValueError) as info:
        call(directory)
    message = str(info.value)
    assert "\n" not in message, message
    assert any(name in message for name in names), message
    return message


def _same_sweep(a, b) -> None:
    assert (a.value is None) == (b.value is None)
    for k in ("cost", "value", "status", "final_states"):
        if getattr(a, k) is not None:
            np.testing.assert_array_equal(getattr(a, k), getattr(b, k), err_msg=k)
            assert getattr(a, k).dtype == getattr(b, k).dtype, k


def _same_tune(a, b) -> None:
    for k in ("loss", "test_loss", "n_failed", "test_n_failed", "Q", "R", "K",
              "accepted"):  # fmt: skip
        np.testing.assert_array_equal(
            getattr(a.history, k), getattr(b.history, k), err_msg=k
        )
    np.testing.assert_array_equal(a.Q, b.Q)
    np.testing.assert_array_equal(a.R, b.R)
    for x, y in zip(a.gains, b.gains, strict=True):
        np.testing.assert_array_equal(x, y)
    for x, y in zip(jax.tree.leaves(eqx.filter(a.final_weights, eqx.is_array)),
                    jax.tree.leaves(eqx.filter(b.final_weights, eqx.is_array)),
                    strict=True):  # fmt: skip
        np.testing.assert_array_equal(x, y)
    assert (a.best_iteration, a.best_loss, a.stop_reason) == (
        b.best_iteration, b.best_loss, b.stop_reason,
    )  # fmt: skip


# --- item 3: sweep records -----------------------------------------------------------


def test_swapped_sweep_blocks_are_refused(sweep_run, tmp_path):
    d = _copy(sweep_run, tmp_path)
    a, b = d / "block-000000.npz", d / "block-000001.npz"
    os.replace(a, d / "x"), os.replace(b, a), os.replace(d / "x", b)
    _refused(sweep_run.call, d, ["block-000000.npz", "block-000001.npz"])


def test_a_sweep_block_copied_over_another_is_refused(sweep_run, tmp_path):
    d = _copy(sweep_run, tmp_path)
    # Blocks 0 and 2 have the same sizes: only their names and positions differ.
    shutil.copy(d / "block-000000.npz", d / "block-000002.npz")
    _refused(sweep_run.call, d, ["block-000002.npz"])


def _short(arrays, meta):
    meta["runs"] -= 1
    return {k: v[:-1] for k, v in arrays.items()}


def _set(key, index, value):
    def change(arrays, meta):
        arrays[key] = arrays[key].copy()
        arrays[key][index] = value

    return change


def _astype(key, dtype):
    def change(arrays, meta):
        arrays[key] = arrays[key].astype(dtype)

    return change


def _wider(arrays, meta):
    f = arrays["final_states"]
    arrays["final_states"] = np.concatenate([f, np.zeros((f.shape[0], 1))], axis=1)


def _meta(key, value):
    def change(arrays, meta):
        if value is _DELETE:
            del meta[key]
        else:
            meta[key] = value(meta[key]) if callable(value) else value

    return change


_DELETE = object()

SWEEP_DEFECTS = {
    "a record a few runs short": _short,
    "a NaN cost": _set("cost", 0, np.nan),
    "an infinite final state": _set("final_states", (1, 2), np.inf),
    "a float32 record": _astype("cost", np.float32),
    "int64 statuses": _astype("status", np.int64),
    "a wrong final-state width": _wider,
    "an unknown status": _set("status", 0, 9),
    "a missing array": lambda a, m: {k: v for k, v in a.items() if k != "value"},
    "an extra array": lambda a, m: {**a, "extra": np.zeros(2)},
    "another start": _meta("start", lambda s: s + 2),
    "more runs than the block": _meta("runs", 3),
    "a start that is not a number": _meta("start", "2"),
    "no start": _meta("start", _DELETE),
}


@pytest.mark.parametrize("signed", [False, True], ids=["edited", "re-signed"])
@pytest.mark.parametrize("defect", SWEEP_DEFECTS)
def test_a_sweep_record_that_does_not_fit_its_run_is_refused(
    sweep_run, tmp_path, defect, signed
):
    d = _copy(sweep_run, tmp_path)
    _corrupt(d / "block-000001.npz", SWEEP_DEFECTS[defect], signed)
    _refused(sweep_run.call, d, ["block-000001.npz"])


def test_a_truncated_or_headerless_sweep_record_is_refused(sweep_run, tmp_path):
    d = _copy(sweep_run, tmp_path)
    path = d / "block-000002.npz"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    _refused(sweep_run.call, d, ["block-000002.npz"])
    # A record without a checksum (as the library wrote before it had one, or a
    # forger who drops it) is not trusted either.
    d = _copy(sweep_run, tmp_path / "again")
    arrays, header = _read(d / "block-000002.npz")
    header["meta"].pop("sha256", None)
    arrays["cost"] = arrays["cost"] + 1.0
    _edit(d / "block-000002.npz", arrays, header)
    _refused(sweep_run.call, d, ["block-000002.npz"])


def test_sweep_blocks_the_library_wrote_resume_bit_exactly(sweep_run, tmp_path):
    """An interrupted checkpoint (blocks 1 and 3 missing) resumes to the
    uninterrupted result, bitwise: the checks refuse no record the library wrote."""
    d = _copy(sweep_run, tmp_path)
    (d / "block-000001.npz").unlink()
    (d / "block-000003.npz").unlink()
    _same_sweep(sweep_run.call(d), sweep_run.reference)
    assert sorted(p.name for p in d.iterdir()) == [
        f"block-00000{b}.npz" for b in range(4)
    ]
    _same_sweep(sweep_run.call(d), sweep_run.reference)


# --- item 3: tune_qr records ---------------------------------------------------------


def _rows(change_rows):
    def change(arrays, meta):
        for k in [k for k in arrays if k.startswith("row_")]:
            arrays[k] = change_rows(arrays[k])

    return change


TUNE_DEFECTS = {
    "a NaN leaf of the best weights": _set("b0", 0, np.nan),
    "an infinite leaf of the weights": _set("w1", 1, np.inf),
    "a NaN in the history's gains": _set("row_K", (1, 0, 2), np.nan),
    "a NaN loss of an accepted iterate": _set("row_loss", 1, np.nan),
    "a shortened history array": lambda a, m: {**a, "row_loss": a["row_loss"][:-1]},
    "a history longer than its rows": _rows(lambda r: np.concatenate([r, r[-1:]])),
    "a history without rows": _rows(lambda r: r[:0]),
    "a leaf of another dtype": _astype("w0", np.float32),
    "a leaf of another shape": lambda a, m: {**a, "o1": a["o1"][:-1]},
    "a dropped leaf": lambda a, m: {k: v for k, v in a.items() if k != "o4"},
    "an extra leaf": lambda a, m: {**a, "w9": np.zeros(2)},
    "an unaccepted iterate before the last": _set("row_accepted", 0, False),
    "failed runs beyond the training set": _set("row_n_failed", 0, 99),
    "rows that are not a number": _meta("rows", "3"),
    "more rows than iterations": _meta("rows", 7),
    "next beyond the iterations": _meta("next", ITERATIONS + 5),
    "next that is a bool": _meta("next", True),
    "a best iteration beyond the rows": _meta("best_iteration", 5),
    "another best iteration": _meta("best_iteration", lambda b: (b + 1) % 3),
    "another best loss": _meta("best_loss", lambda x: x * 0.5),
    "another count since the best": _meta("since_best", lambda s: s + 1),
    "a NaN best loss": _meta("best_loss", float("nan")),
    "an unknown stop reason": _meta("stop_reason", "done"),
    "stopped by patience without patience": _meta("stop_reason", "patience"),
    "rejected although accepted": _meta("stop_reason", "rejected"),
    "a missing meta field": _meta("since_best", _DELETE),
}


@pytest.mark.parametrize("signed", [False, True], ids=["edited", "re-signed"])
@pytest.mark.parametrize("defect", TUNE_DEFECTS)
def test_a_tune_record_that_does_not_fit_its_run_is_refused(
    tune_run, tmp_path, defect, signed
):
    d = _copy(tune_run, tmp_path)
    _corrupt(d / "tune_qr.npz", TUNE_DEFECTS[defect], signed)
    _refused(tune_run.call, d, ["tune_qr.npz"])


def test_tune_records_the_library_wrote_resume_bit_exactly(tune_run, tmp_path):
    """Each record the run wrote (after iterations 0 and 1, and the finished one)
    resumes to the uninterrupted result, bitwise."""
    for i, snapshot in enumerate(tune_run.snapshots):
        d = tmp_path / f"ck{i}"
        d.mkdir()
        shutil.copy(snapshot, d / "tune_qr.npz")
        _same_tune(tune_run.call(d), tune_run.reference)


@pytest.mark.parametrize("stop", ["patience", "rejected"])
def test_tune_records_of_runs_that_stopped_early_resume_bit_exactly(
    model, tune_run, tmp_path, stop
):
    """The records of a run stopped by patience (no improvement by `min_delta`
    after the first iterate) or by a rejected iterate (a step so long that ``Q``
    overflows) resume to that run's result: the checks of the metadata and the
    history hold for every way the loop ends."""
    design = jc.LQRDesign(model, 1, u_max=5.0)
    sc = jc.Scenarios(jc.sample_initial_states(jax.random.key(0), 6), model)
    if stop == "patience":
        optimizer, kw = optax.adam(0.1), dict(patience=1, min_delta=1e9)
    else:
        optimizer, kw = optax.adam(1e3), {}

    def call(directory):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the warning of the rejected iterate
            return jc.tune_qr(design, jc.settling_cost(paper.TE),
                              jc.DiagonalWeights.paper(), optimizer, sc[:4], sc[4:],
                              n_steps=N_STEPS, iterations=3, progress=False,
                              checkpoint_dir=directory, **kw)  # fmt: skip

    snapshots = []
    save = Checkpoint.save

    def saved(self, name, arrays, meta=None):
        path = save(self, name, arrays, meta)
        snapshots.append(shutil.copy(path, tmp_path / f"snapshot-{len(snapshots)}"))
        return path

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(Checkpoint, "save", saved)
        reference = call(tmp_path / "ck")
    assert reference.stop_reason == stop and len(reference.history.loss) == 2
    assert len(snapshots) == 2  # after iteration 0, and finished
    for i, snapshot in enumerate(snapshots):
        d = tmp_path / f"ck{i}"
        d.mkdir()
        shutil.copy(snapshot, d / "tune_qr.npz")
        _same_tune(call(d), reference)
    # The finished record re-signed with its last iterate accepted: refused.
    _corrupt(d / "tune_qr.npz", _set("row_accepted", 1, stop == "rejected"), True)
    _refused(call, d, ["tune_qr.npz"])


# --- item 3: stream_sweep records and records the library declines to write --------


def _stream_call(model):
    controller = jc.LinearController(jnp.asarray(paper.K1), 5.0)
    key = jax.random.key(5)

    def sample(indices):
        def one(i):
            return jax.random.uniform(jax.random.fold_in(key, i), (4,), minval=-3.0,
                                      maxval=3.0)  # fmt: skip

        x0 = jax.vmap(one)(indices)
        return jc.Scenarios(x0, model)

    def call(directory):
        return jc.stream_sweep(controller, sample, 7, N_STEPS, chunk_size=2,
                               chunks_per_block=1, progress=False,
                               objective=jc.settling_cost(paper.TE),
                               checkpoint_dir=directory)  # fmt: skip

    return call


def _add(key, index, amount):
    def change(arrays, meta):
        arrays[key] = arrays[key].copy()
        arrays[key][index] += amount

    return change


STREAM_DEFECTS = {
    "a run more of one status": _add("counts", 4, 1),
    "a sum that is not finite": _set("cost_sum", 0, np.nan),
    "more summed runs than counted": _add("value_sum_n", (), 1),
    "a sketch count of zero": lambda a, m: {
        **a,
        "cost_pos_counts": np.zeros_like(a["cost_pos_counts"]),
    },
    "blocks beyond the sweep": _meta("blocks", 9),
    "blocks that disagree with the arrays": _meta("blocks", lambda b: b + 1),
    "a dropped array": lambda a, m: {k: v for k, v in a.items() if k != "nonfinite"},
}


@pytest.fixture(scope="module")
def stream_run(model, tmp_path_factory):
    base = tmp_path_factory.mktemp("stream")
    snapshots = []
    save = Checkpoint.save

    def saved(self, name, arrays, meta=None):
        path = save(self, name, arrays, meta)
        snapshots.append(shutil.copy(path, base / f"snapshot-{len(snapshots)}.npz"))
        return path

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(Checkpoint, "save", saved)
        run = _Run(_stream_call(model), base / "ck")
    run.snapshots = [Path(p) for p in snapshots]
    assert len(run.snapshots) == 4  # one record per block
    return run


@pytest.mark.parametrize("signed", [False, True], ids=["edited", "re-signed"])
@pytest.mark.parametrize("defect", STREAM_DEFECTS)
def test_a_stream_record_that_does_not_fit_its_sweep_is_refused(
    stream_run, tmp_path, defect, signed
):
    d = tmp_path / "ck"
    d.mkdir()
    shutil.copy(stream_run.snapshots[1], d / "stream.npz")  # after two blocks
    _corrupt(d / "stream.npz", STREAM_DEFECTS[defect], signed)
    _refused(stream_run.call, d, ["stream.npz"])


def test_stream_records_the_library_wrote_resume_bit_exactly(stream_run, tmp_path):
    for i, snapshot in enumerate(stream_run.snapshots):
        d = tmp_path / f"ck{i}"
        d.mkdir()
        shutil.copy(snapshot, d / "stream.npz")
        assert stream_run.call(d) == stream_run.reference


def test_a_sweep_block_whose_costs_overflow_is_recomputed_not_refused(
    sweep_run, model, tmp_path
):
    """Weights so large that the costs overflow: the library would refuse such a
    record on resume, so it does not write it (a warning says so), and a rerun
    computes it again, to the same result."""
    controller = jc.LinearController(jnp.asarray(paper.K1), 5.0)
    scenarios = jc.Scenarios(jc.sample_initial_states(jax.random.key(3), 3), model)
    q = np.finfo(np.float64).max / 4 * np.eye(4)
    kw = dict(Q=q, chunk_size=2, checkpoint_every=1, checkpoint_dir=tmp_path / "ck")
    with pytest.warns(UserWarning, match=r"block-00000\d is not checkpointed: it has "
                      r"cost with \d value\(s\) that are not finite"):  # fmt: skip
        first = jc.sweep(controller, scenarios, N_STEPS, **kw)
    assert np.isinf(np.asarray(first.cost)).any()
    plain = jc.sweep(controller, scenarios, N_STEPS, Q=q, chunk_size=2)
    np.testing.assert_array_equal(first.cost, plain.cost)
    written = sorted(p.name for p in (tmp_path / "ck").iterdir())
    cost = np.asarray(first.cost)
    kept = [b for b in range(2) if np.isfinite(cost[2 * b : 2 * b + 2]).all()]
    assert written == [f"block-00000{b}.npz" for b in kept]
    with pytest.warns(UserWarning, match="not checkpointed"):
        again = jc.sweep(controller, scenarios, N_STEPS, **kw)
    _same_sweep(again, first)


def test_a_tuning_state_with_weights_that_are_not_finite_is_not_written(
    model, tune_run, tmp_path
):
    """An optimizer that steps to NaN weights: the next iterate is rejected, as in
    any run; the states holding those weights are not checkpointed (a resumed run
    would refuse them), so a rerun computes the run again, to the same result."""
    # The settings of `tune_run` (whose programs are compiled) but the optimizer.
    design = jc.LQRDesign(model, 1, u_max=5.0)
    sc = jc.Scenarios(jc.sample_initial_states(jax.random.key(0), 6), model)

    def nan_update(updates, state, params=None):
        return jax.tree.map(lambda u: u * jnp.nan, updates), state

    wild = optax.GradientTransformation(lambda params: optax.EmptyState(), nan_update)

    def call():
        return jc.tune_qr(design, jc.settling_cost(paper.TE),
                          jc.DiagonalWeights.paper(), wild, sc[:4], sc[4:],
                          n_steps=N_STEPS, iterations=3, progress=False,
                          checkpoint_dir=tmp_path)  # fmt: skip

    with pytest.warns(UserWarning) as caught:
        first = call()
    messages = [str(w.message) for w in caught]
    assert any("not checkpointed: it has w0 with" in m for m in messages), messages
    assert first.stop_reason == "rejected" and len(first.history.loss) == 2
    assert not (tmp_path / "tune_qr.npz").exists()
    with pytest.warns(UserWarning) as caught:
        again = call()
    assert any("not checkpointed" in str(w.message) for w in caught)
    _same_tune(again, first)


# --- item 3 on the command line ------------------------------------------------------


def _cli(argv) -> int:
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = cli.main([str(a) for a in argv])
    assert code == 0, err.getvalue()
    return code


def test_cli_sweep_refuses_a_swapped_or_edited_block_in_one_line(files, tmp_path):
    # 65 x 65 = 4225 runs: two blocks of the command's 16 chunks of 256 runs.
    ck = tmp_path / "ck"
    argv = ["sweep", "--gains", files / "gains.npz", "--grid", 65, "--steps", 3,
            "--checkpoint", ck, "--out", tmp_path / "s.json"]  # fmt: skip
    _cli(argv)
    assert sorted(p.name for p in ck.iterdir()) == ["block-000000.npz",
                                                    "block-000001.npz"]  # fmt: skip
    a, b = ck / "block-000000.npz", ck / "block-000001.npz"
    os.replace(a, ck / "x"), os.replace(b, a), os.replace(ck / "x", b)
    (tmp_path / "s.json").unlink()
    _user_error(argv, rf"error: --checkpoint {ck}: block-00000[01]\.npz ")
    assert not (tmp_path / "s.json").exists()
    os.replace(a, ck / "x"), os.replace(b, a), os.replace(ck / "x", b)
    _corrupt(b, _set("cost", 3, np.nan), signed=True)
    _user_error(argv, rf"error: --checkpoint {ck}: block-000001\.npz .*not finite")


def test_cli_sweep_with_a_record_it_cannot_write_is_one_line(
    files, tmp_path, monkeypatch
):
    """A disk that fills up while a record is written: a user error naming the
    folder, not an internal error (the program as in the test above: compiled)."""
    import jaxcmsd._checkpoint

    def full(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(jaxcmsd._checkpoint, "save_npz", full)
    ck = tmp_path / "ck"
    _user_error(
        ["sweep", "--gains", files / "gains.npz", "--grid", 65, "--steps", 3,
         "--checkpoint", ck, "--out", tmp_path / "s.json"],
        rf"error: --checkpoint {ck}: cannot write block-000000.npz \(No space left",
    )  # fmt: skip
    assert not (tmp_path / "s.json").exists()


@pytest.mark.slow
def test_cli_tune_refuses_a_record_with_a_nan_leaf_in_one_line(files, tmp_path):
    ck = tmp_path / "ck"
    argv = ["tune", "--model", files / "model.npz", "--train", 1, "--test", 1,
            "--iterations", 1, "--steps", 5, "--checkpoint", ck,
            "--out", tmp_path / "t.json"]  # fmt: skip
    _cli(argv)
    (tmp_path / "t.json").unlink()
    for signed in (False, True):
        saved = (ck / "tune_qr.npz").read_bytes()
        _corrupt(ck / "tune_qr.npz", _set("b0", 0, np.nan), signed)
        _user_error(argv, rf"error: --checkpoint {ck}: tune_qr\.npz ")
        assert not (tmp_path / "t.json").exists()
        (ck / "tune_qr.npz").write_bytes(saved)
    _cli(argv)  # the record as written resumes


# --- item 4: checkpoint paths on the command line ------------------------------------


def _path_cases(files, tmp_path):
    """case -> (extra arguments, the message), the checkpoint's path and the output."""
    plain = tmp_path / "plain.txt"
    plain.write_text("not a folder\n")
    (tmp_path / "dangling").symlink_to(tmp_path / "nowhere")
    ck = tmp_path / "ck"
    ck.mkdir()
    out = tmp_path / "out.json"
    return (
        {
            "a file": ([plain], rf"--checkpoint {plain}: .*a file, not a folder"),
            "under a file": (
                [plain / "ck"],
                rf"--checkpoint {plain}/ck: .*{plain} is a file",
            ),
            "a dangling symlink": (
                [tmp_path / "dangling" / "ck"],
                rf"--checkpoint {tmp_path}/dangling/ck: .*symbolic link .*not exist",
            ),
            "empty": ([""], r"--checkpoint '': an empty path"),
            "unwritable": (
                ["/sys/jaxcmsd-checkpoint"],
                "--checkpoint /sys/jaxcmsd-checkpoint: cannot write",
            ),
            "an input": ([files / "PLACEHOLDER"], r"--checkpoint .*: is the input --"),
            "the output": ([out], rf"--out {out}: is the --checkpoint folder"),
            "holding the output": (
                [tmp_path],
                rf"--out {out}: is inside the --checkpoint folder {tmp_path}",
            ),
            "holding a record name as output": (
                [ck],
                rf"--out {ck}/block-000000\.npz: is inside the --checkpoint folder",
            ),
        },
        out,
        ck,
    )


_PATH_CASES = ["a file", "under a file", "a dangling symlink", "empty", "unwritable",
               "an input", "the output", "holding the output",
               "holding a record name as output"]  # fmt: skip


@pytest.mark.usefixtures("no_work")
@pytest.mark.parametrize("command", ["sweep", "tune"])
@pytest.mark.parametrize("case", _PATH_CASES)
def test_cli_checkpoint_paths_are_checked_before_the_work(
    files, tmp_path, command, case
):
    if (
        case == "unwritable"
        and os.access("/sys", os.W_OK)
        and not os.path.ismount("/sys")
    ):
        pytest.skip("/sys is writable here")
    cases, out, ck = _path_cases(files, tmp_path)
    extra, message = cases[case]
    if command == "sweep":
        argv = ["sweep", "--gains", files / "gains.npz", "--grid", 3]
        source = files / "gains.npz"
    else:
        argv = ["tune", "--model", files / "model.npz"]
        source = files / "model.npz"
    if case == "an input":
        extra = [source]
    if case == "holding a record name as output":
        out = ck / ("block-000000.npz" if command == "sweep" else "tune_qr.npz")
        message = message.replace("block-000000", out.stem)
    before = sorted(p.name for p in tmp_path.iterdir())
    _user_error([*argv, "--checkpoint", *extra, "--out", out], message)
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # nothing created
    assert list(ck.iterdir()) == []


@pytest.mark.usefixtures("no_work")
def test_cli_tune_gains_out_inside_the_checkpoint_is_refused(files, tmp_path):
    ck = tmp_path / "ck"
    _user_error(
        ["tune", "--model", files / "model.npz", "--out", tmp_path / "t.json",
         "--gains-out", ck / "g.npz", "--checkpoint", ck],
        rf"--gains-out {ck}/g\.npz: is inside the --checkpoint folder {ck}",
    )  # fmt: skip
    assert not ck.exists()


# --- item 4: checkpoint paths in the library -----------------------------------------


def _library_paths(tmp_path):
    plain = tmp_path / "plain.txt"
    plain.write_text("not a folder\n")
    (tmp_path / "dangling").symlink_to(tmp_path / "nowhere")
    return {
        "a file": (plain, "is a file, not a folder"),
        "under a file": (plain / "ck", f"{plain} is a file"),
        "a dangling symlink": (tmp_path / "dangling", "symbolic link"),
        "under a dangling symlink": (tmp_path / "dangling" / "ck", "symbolic link"),
        "empty": ("", "an empty path"),
        "unwritable": (Path("/sys/jaxcmsd-checkpoint"), "cannot write"),
    }


_LIBRARY_CASES = ["a file", "under a file", "a dangling symlink",
                  "under a dangling symlink", "empty", "unwritable"]  # fmt: skip


@pytest.mark.parametrize("case", _LIBRARY_CASES)
def test_checkpoint_dir_that_cannot_hold_records_is_a_value_error(
    sweep_run, model, tmp_path, monkeypatch, case
):
    if (
        case == "unwritable"
        and os.access("/sys", os.W_OK)
        and not os.path.ismount("/sys")
    ):
        pytest.skip("/sys is writable here")
    monkeypatch.chdir(tmp_path)  # an empty path must not mean this folder
    path, message = _library_paths(tmp_path)[case]
    before = sorted(p.name for p in tmp_path.iterdir())
    with pytest.raises(ValueError, match=f"checkpoint_dir .*{message}"):
        sweep_run.call(path)
    design = jc.LQRDesign(model, 1, u_max=5.0)
    sc = jc.Scenarios(jc.sample_initial_states(jax.random.key(0), 2), model)
    with pytest.raises(ValueError, match=f"checkpoint_dir .*{message}"):
        jc.tune_qr(design, jc.settling_cost(paper.TE), jc.DiagonalWeights.paper(),
                   optax.adam(0.1), sc, n_steps=N_STEPS, iterations=1,
                   progress=False, checkpoint_dir=path)  # fmt: skip
    controller = jc.LinearController(jnp.asarray(paper.K1), 5.0)

    def sample(indices):
        return jc.Scenarios(jnp.zeros((indices.shape[0], 4)) + 0.1, model)

    for arg in ("checkpoint_dir", "runs_dir"):
        with pytest.raises(ValueError, match=f"{arg} .*{message}"):
            jc.stream_sweep(controller, sample, 4, N_STEPS, chunk_size=2,
                            progress=False, **{arg: path})  # fmt: skip
    assert sorted(p.name for p in tmp_path.iterdir()) == before


# --- the property --------------------------------------------------------------------

_POISON = [np.nan, np.inf, -np.inf, 0.0, -1.0, 1e300, 7.0]
_DTYPES = [np.float64, np.float32, np.float16, np.int64, np.int32, np.bool_,
           np.complex64, np.dtype(">f8")]  # fmt: skip
_META_VALUES = [None, -1, 0, 1, 2, 3, 7, 10**6, "x", "1", 1.5, True, False, [], {},
                float("nan"), float("inf")]  # fmt: skip

#: What only the content checks can catch once a forger re-signs the record: the
#: arrays whose values the run requires finite (and valid statuses, counts, flags).
_MUST_BE_FINITE = {"cost", "final_states", "row_Q", "row_R", "row_K", "row_loss"}


_SIGNABLE = ("value", "shape", "dtype", "drop", "extra", "meta")


@st.composite
def _corruption(draw, arrays: dict, header: dict, others: list):
    """A function `(directory, path)` that corrupts the record at `path`, and whether
    its change of content could go unseen by anything but the checksum (so that a
    re-signed copy would be a record the run cannot tell from its own)."""
    keys = sorted(arrays)
    what = draw(st.sampled_from(
        ["value", "shape", "dtype", "drop", "extra", "meta", "header", "rename",
         "truncate", "flip", "foreign"]
    ))  # fmt: skip
    signed = draw(st.booleans())
    arrays = {k: v.copy() for k, v in arrays.items()}
    header = json.loads(json.dumps(header))
    meta = header["meta"]
    if what == "value":
        key = draw(st.sampled_from(keys))
        a = arrays[key]
        if a.size == 0:
            return None
        i = draw(st.integers(0, a.size - 1))
        flat = a.reshape(-1)
        if a.dtype.kind == "b":
            flat[i] = not flat[i]
            signed = signed and key == "row_accepted"
        elif a.dtype.kind in "iu":
            flat[i] = draw(st.sampled_from([-1, 6, 9, 99, 2**31 - 1]))
            signed = signed and key in ("status", "row_n_failed", "row_test_n_failed")
        else:
            flat[i] = draw(st.sampled_from(_POISON))
            finite = key in _MUST_BE_FINITE or key[0] in "wb" and key[1:].isdigit()
            signed = signed and finite and not np.isfinite(flat[i])
        arrays[key] = flat.reshape(a.shape)
    elif what == "shape":
        key = draw(st.sampled_from(keys))
        a = arrays[key]
        how = draw(st.sampled_from(["short", "long", "axis", "flat"]))
        if how == "short" and a.ndim:
            arrays[key] = a[:-1]
        elif how == "long" and a.ndim:
            arrays[key] = np.concatenate([a, a[-1:]])
        elif how == "axis":
            arrays[key] = a[..., None]
        else:
            arrays[key] = a.reshape(-1) if a.ndim != 1 else a[None]
    elif what == "dtype":
        key = draw(st.sampled_from(keys))
        dtype = np.dtype(draw(st.sampled_from(_DTYPES)))
        if dtype == arrays[key].dtype:
            return None
        with np.errstate(all="ignore"):  # e.g. 1e30 as float16: inf, as it should
            arrays[key] = arrays[key].astype(dtype)
    elif what == "drop":
        del arrays[draw(st.sampled_from(keys))]
    elif what == "extra":
        name = draw(st.sampled_from(["extra", "w9", "o99", "row_extra", "cost2"]))
        arrays[name] = np.zeros(draw(st.sampled_from([(), (2,), (3, 4)])))
    elif what == "meta":
        inner = meta["meta"]
        key = draw(st.sampled_from(sorted(inner) + ["extra"]))
        if draw(st.integers(0, 4)) == 0 and key in inner:
            del inner[key]
        else:
            value = draw(st.sampled_from(_META_VALUES))
            if key in inner and type(value) is type(inner[key]) and value == inner[key]:
                return None
            inner[key] = value
    elif what == "header":
        key = draw(st.sampled_from(sorted(meta)))
        if draw(st.booleans()):
            del meta[key]
        else:
            value = draw(st.sampled_from(
                ["sweep", "tune_qr", "block-000000", "block-000001", "0" * 64, None, 1]
            ))  # fmt: skip
            if meta[key] == value:
                return None
            meta[key] = value
        signed = False  # the writer makes its own header
    else:
        signed = False
    op = (what, signed, arrays, header)
    if what == "rename":
        op = (what, draw(st.sampled_from(others + ["gone.npz"])))
    elif what == "truncate":
        op = (what, draw(st.floats(0, 0.999)))
    elif what == "flip":
        op = (what, draw(st.floats(0, 0.999)), draw(st.integers(1, 255)))
    return op


def _apply(op, path: Path) -> None:
    what = op[0]
    if what == "rename":
        target = path.parent / op[1]
        if target == path:
            return
        if target.exists():  # a swap
            os.replace(target, path.parent / "x")
            os.replace(path, target)
            os.replace(path.parent / "x", path)
        else:
            os.replace(path, target)
        return
    if what in ("truncate", "flip"):
        data = bytearray(path.read_bytes())
        at = int(op[1] * len(data))
        if what == "truncate":
            del data[at:]
        else:
            data[at] ^= op[2]
        path.write_bytes(bytes(data))
        return
    if what == "foreign":  # a record of the other kind of run under this name
        shutil.copy(op[1], path)
        return
    _, signed, arrays, header = op
    if signed:
        record = header["meta"]
        Checkpoint(path.parent, record["kind"], record["fingerprint"]).save(
            path.stem, arrays, record["meta"]
        )
    else:
        _edit(path, arrays, header)


@given(data=st.data())
@budget(40)
def test_corrupted_checkpoint_records_are_refused_or_resume_exactly(
    sweep_run, tune_run, data
):
    """Any record, any corruption: refused with a one-line `ValueError` naming the
    file, or resumed to the uninterrupted result, bitwise."""
    kind = data.draw(st.sampled_from(["sweep", "tune"]))
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp) / "ck"
        if kind == "sweep":
            run, same = sweep_run, _same_sweep
            shutil.copytree(run.directory, d)
            names = sorted(p.name for p in d.iterdir())
            name = data.draw(st.sampled_from(names))
            foreign = tune_run.snapshots[-1]
        else:
            run, same = tune_run, _same_tune
            d.mkdir()
            snapshot = data.draw(st.sampled_from(run.snapshots))
            shutil.copy(snapshot, d / "tune_qr.npz")
            names, name = ["tune_qr.npz"], "tune_qr.npz"
            foreign = sweep_run.directory / "block-000000.npz"
        path = d / name
        arrays, header = _read(path)
        others = [n for n in names if n != name]
        op = data.draw(_corruption(arrays, header, others))
        if op is None:
            event("no change")
            return
        if op[0] == "foreign":
            op = ("foreign", foreign)
        _apply(op, path)
        touched = [name] + ([op[1]] if op[0] == "rename" else [])
        label = f"{kind}: {op[0]}" + (" re-signed" if op[0] in _SIGNABLE and op[1]
                                      else "")  # fmt: skip
        try:
            got = run.call(d)
        except ValueError as e:
            message = str(e)
            assert "\n" not in message, message
            assert any(n in message for n in touched), message
            event(f"{label}: refused")
            return
        same(got, run.reference)
        event(f"{label}: resumed exactly")
