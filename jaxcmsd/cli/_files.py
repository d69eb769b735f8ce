"""The files of the pipeline subcommands, as several of them read, write and report
them.

The files are the saved results of `jaxcmsd.save_dataset`, `jaxcmsd.save_model` and
`jaxcmsd.save_gains`, so that one command's output is the next one's input:

    simulate -> data.npz -> identify -> model.npz -> design -> gains.npz -> sweep
                                        model.npz -> tune -> tuned.json (+ gains.npz)
    io.csv -> identify --structure narx:... -> narx.npz -> predict -> pred.csv

Each saved result records in its header the command and the options that produced
it. Here: results as JSON (`jsonable`), rows of numbers (`row`) and where a NARX free
run diverged (`diverged_at`); outputs written all or none (`write`); the readers of
the input files (`read_inputs`, `is_saved`, `column_list`, `load_columns`,
`state_space_model`); the checkpoint folder of ``sweep`` and ``tune``
(`checkpoint_folder`, `checkpointed`). Every mistake in a file raises `UserError`
(`jaxcmsd.cli._args`), which the command line turns into one line on stderr and exit
code 2. Only the public API of jaxcmsd is used here.
"""

import csv
import hashlib
import zipfile
from pathlib import Path

import jax
import numpy as np

import jaxcmsd as jc
from jaxcmsd.io import (
    FORMAT_KEY,
    MAX_FILE_BYTES_ENV,
    check_folder_writable,
    check_readable,
    max_file_bytes,
    read_npz,
    write_together,
)

from . import _args
from ._args import UserError, load as _load, positive as _positive

# --- results ----------------------------------------------------------------------


def jsonable(x):
    """Arrays as nested lists, NumPy scalars as Python numbers, non-finite as null."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, (np.ndarray, jax.Array)):
        return jsonable(np.asarray(x).tolist())
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if np.isfinite(x) else None
    return x


def row(values) -> str:
    return "".join(f"{v:>12.6g}" for v in np.asarray(values).tolist())


def write(writes, flags: str) -> None:
    """Write a command's outputs all or none (`jaxcmsd.io.write_together`: each to a
    temporary name, then all moved into place), a failure as a user error."""
    _args.interrupted()
    try:
        write_together(writes)
    except OSError as e:
        paths = ", ".join(str(p) for p, _ in writes)
        raise UserError(f"{flags} {paths}: cannot write ({e.strerror or e})") from None
    except ValueError as e:  # e.g. a NaN the savers refuse
        raise UserError(f"{flags}: {e}") from None


def diverged_at(fit: "jc.NARXFit") -> int:
    """The first sample a failed free run could not simulate: from there on its
    outputs are held at the last good value (`NARXModel.simulate`)."""
    y = np.asarray(fit.simulated)
    init = fit.init
    changed = np.flatnonzero(np.any(y[init:] != y[init - 1 : -1], axis=1))
    return init + (int(changed[-1]) + 1 if changed.size else 0)


# --- input files ------------------------------------------------------------------


def _numbers(m: int) -> str:
    return {1: "one number", 2: "two numbers"}.get(m, f"{m} numbers")


def _check_file_size(path: Path, flag: str) -> None:
    limit = max_file_bytes()
    size = path.stat().st_size
    if size > limit:
        raise UserError(
            f"{flag} {path}: {size} bytes, more than the limit of {limit} bytes "
            f"(raise it with {MAX_FILE_BYTES_ENV})"
        )


def _read_csv_inputs(path: Path, names: tuple[str, ...]) -> np.ndarray:
    """The rows of a CSV of inputs, every one of them checked: `m` decimal numbers
    (`_args.decimal`: no ``1_0``, ``inf`` or ``nan``), except blank lines, lines
    starting with ``#`` and, as the first other line, a header that is exactly the
    input names (e.g. ``u1,u2``). Anything else is an error naming the line."""
    m = len(names)
    columns = ",".join(names)
    _check_file_size(path, "--inputs")
    try:
        with open(path, newline="", encoding="utf-8") as f:
            text = f.read()
    except UnicodeDecodeError:
        raise UserError(f"--inputs {path}: not a UTF-8 text (CSV) file") from None
    rows = []
    first = True  # the first line that is not blank or a comment
    for number, line in enumerate(text.splitlines(), start=1):
        where = f"--inputs {path} line {number}"
        if "\x00" in line:
            raise UserError(f"{where}: holds a NUL byte (not a text line)")
        bom = number == 1 and line.startswith("\ufeff")
        line = line.removeprefix("\ufeff") if bom else line
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        cells = [c.strip() for c in next(csv.reader([line]))]
        if first and tuple(cells) == names:
            first = False
            continue  # the header line, e.g. "u1,u2"
        if bom:
            raise UserError(
                f"{where}: starts with a UTF-8 byte-order mark but is not the header "
                f"{columns!r}; save the file without a BOM, or start it with the header"
            )
        first = False
        try:
            values = [_args.decimal(c) for c in cells]
        except ValueError:
            raise UserError(
                f"{where}: expected {_numbers(m)} ({columns}), got {','.join(cells)!r}"
            ) from None
        if len(values) != m:
            raise UserError(
                f"{where}: expected {m} column{'s' * (m != 1)} ({columns}), "
                f"got {len(values)}"
            )
        rows.append(values)
        _args.limit(len(rows), _args.MAX_SAMPLES, f"--inputs {path}: the samples")
    if not rows:
        raise UserError(f"--inputs {path}: no input rows")
    return np.asarray(rows, np.float64)


def _read_npz_inputs(path: Path) -> np.ndarray:
    arrays = _load(read_npz, path, "--inputs")
    if FORMAT_KEY in arrays:  # a saved dataset: its checksum is verified
        inputs = np.asarray(_load(jc.load_dataset, path, "--inputs").inputs)
    elif "inputs" in arrays:
        inputs = arrays["inputs"]
    else:
        raise UserError(
            f"--inputs {path}: no array named 'inputs' (it holds {sorted(arrays)})"
        )
    if inputs.dtype not in (np.float32, np.float64):
        raise UserError(
            f"--inputs {path}: array 'inputs' is {inputs.dtype}; expected float32 "
            "or float64"
        )
    return inputs.astype(np.float64)


def read_inputs(path, plant: _args.Plant) -> np.ndarray:
    path = Path(path)
    m = plant.m
    _load(check_readable, path, "--inputs")
    if path.suffix.lower() == ".csv":
        u = _read_csv_inputs(path, tuple(plant.system.input_names))
    elif path.suffix.lower() == ".npz":
        u = _read_npz_inputs(path)
    else:
        raise UserError(f"--inputs {path}: expected a .csv or .npz file")
    if u.ndim != 2 or u.shape[1] != m or u.shape[0] < 1:
        raise UserError(
            f"--inputs {path}: inputs must have shape (N, {m}), got {u.shape} "
            f"({plant.label} has {m} input{'s' * (m != 1)})"
        )
    if not np.all(np.isfinite(u)):
        raise UserError(f"--inputs {path}: the inputs must be finite")
    return u


def is_saved(path, flag: str = "--data") -> bool:
    """Whether `path` is a saved jaxcmsd result (else a plain CSV or .npz file)."""
    path = _load(check_readable, path, flag)
    if path.suffix.lower() != ".npz" and not zipfile.is_zipfile(path):
        return False
    try:
        with zipfile.ZipFile(path) as z:
            return f"{FORMAT_KEY}.npy" in z.namelist()
    except (OSError, zipfile.BadZipFile, ValueError):
        _load(read_npz, path, flag)  # its one-line reason (not a zip file, ...)
        raise UserError(f"{flag} {path}: not a readable .npz file") from None


def column_list(text: str | None, flag: str) -> tuple[str, ...] | None:
    if text is None:
        return None
    names = tuple(c.strip() for c in text.split(","))
    if not all(names):
        raise UserError(
            f"{flag} {text}: expected comma-separated column names, e.g. V1 or x1,x2"
        )
    return names


def file_sha256(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def load_columns(
    args, outputs, inputs, dt, *, untimed: bool = False
) -> jc.IODataset | tuple[jc.IODataset, bool]:
    """The chosen columns of ``--data`` (`jaxcmsd.load_io_data`), its errors as one
    line. `untimed`: a file without a sample time (and no `dt`) is read with
    ``dt = 1`` instead of refused; returns `(data, whether dt is known)`."""
    if dt is not None:
        dt = _positive(dt, "--dt")

    def load(dt):
        return jc.load_io_data(
            args.data,
            inputs=inputs,
            outputs=outputs,
            dt=dt,
            max_samples=_args.MAX_SAMPLES,
        )

    try:
        data = load(dt)
        return (data, True) if untimed else data
    except (OSError, ValueError) as e:
        if untimed and "no sample time" in str(e):  # the loader's message for it
            return load(1.0), False
        if "max_samples" in str(e):
            raise UserError(
                f"--data {args.data}: more than {_args.MAX_SAMPLES:,} samples, the "
                f"command line's limit; {_args.BEYOND}"
            ) from None
        if dt is not None and "sample times k dt" in str(e):
            # Name where the sample time came from: --dt, or the model's record.
            where = (
                f"--dt {args.dt}"
                if args.dt is not None
                else f"--model {args.model}: its sample time {dt:g} is"
            )
            raise UserError(
                f"{where}: too large for the {args.data} record's sample times "
                "k dt to be finite numbers"
                + ("" if args.dt is not None else " (give --dt)")
            ) from None
        hint = " (give --dt)" if "no sample time" in str(e) else ""
        raise UserError(f"--data {e}{hint}") from None


def state_space_model(path) -> "jc.PolynomialModel":
    """A saved PolynomialModel (a NARX model is refused: design and tune act on
    states)."""
    model = _load(jc.load_model, path, "--model")
    if isinstance(model, jc.NARXModel):
        raise UserError(
            f"--model {path}: holds an input-output (NARX) model; design and tune "
            "need a state-space model (jaxcmsd identify on state data)"
        )
    return model


# --- checkpoints (sweep, tune) ----------------------------------------------------


def checkpoint_folder(path, inputs: dict, outputs: dict) -> Path | None:
    """``--checkpoint DIR`` (`sweep`, `tune`) checked before any work, creating
    nothing: not an empty path (which would mean the current folder), none of the
    inputs (flag -> path), holding none of the outputs (flag -> Path or None: the
    folder holds the run's records only, and an output there could overwrite one),
    and a folder, or one that can be made, where new files can be written
    (`jaxcmsd.io.check_folder_writable`). `None` without the option."""
    if path is None:
        return None
    if path == "":  # (as a Path, the current folder)
        raise UserError(
            "--checkpoint '': an empty path; give a folder (. for the current one)"
        )
    path = Path(path)
    flag = f"--checkpoint {path}"
    for in_flag, source in inputs.items():
        if source is not None and _args.same_file(path, Path(source)):
            raise UserError(
                f"{flag}: is the input {in_flag} {source}; give the checkpoint a "
                "folder of its own"
            )
    for out_flag, out in outputs.items():
        if out is None:
            continue
        if _args.same_file(out, path):
            raise UserError(
                f"{out_flag} {out}: is the --checkpoint folder; give the checkpoint "
                "a folder of its own"
            )
        if any(_args.same_file(above, path) for above in out.absolute().parents):
            raise UserError(
                f"{out_flag} {out}: is inside the --checkpoint folder {path}; write "
                "it elsewhere (that folder holds the run's records only)"
            )
    try:
        check_folder_writable(path)
    except OSError as e:
        raise UserError(f"{flag}: {e.strerror or e}") from None
    return path


def checkpointed(run, *args, checkpoint_dir, **kwargs):
    """`run(*args, checkpoint_dir=..., **kwargs)` (`jaxcmsd.sweep`,
    `jaxcmsd.tune_qr`), the library's refusals of its checkpoint (a record of other
    arguments, one that does not fit the run) and a record that cannot be written
    (a full disk) as user errors naming ``--checkpoint``."""
    try:
        return run(*args, checkpoint_dir=checkpoint_dir, **kwargs)
    except ValueError as e:
        text = str(e)
        if text.startswith("checkpoint_dir "):
            raise UserError(
                f"--checkpoint {text.removeprefix('checkpoint_dir ')}"
            ) from None
        raise
    except OSError as e:
        if checkpoint_dir is None:
            raise
        text = str(e.strerror or e)
        if text.startswith("checkpoint_dir "):  # `Checkpoint.save`: names the record
            raise UserError(
                f"--checkpoint {text.removeprefix('checkpoint_dir ')}"
            ) from None
        raise UserError(
            f"--checkpoint {checkpoint_dir}: cannot write a record there ({text})"
        ) from None
