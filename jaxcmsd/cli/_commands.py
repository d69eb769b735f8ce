"""The command line's pipeline subcommands: `simulate`, `identify`, `design`, `sweep`,
`tune` and `predict`, each from files to files.

The files are the saved results of `jaxcmsd.save_dataset`, `jaxcmsd.save_model` and
`jaxcmsd.save_gains`, so that one command's output is the next one's input:

    simulate -> data.npz -> identify -> model.npz -> design -> gains.npz -> sweep
                                        model.npz -> tune -> tuned.json (+ gains.npz)
    io.csv -> identify --structure narx:... -> narx.npz -> predict -> pred.csv

The true plant of `simulate`, `sweep` and `tune` is any shipped system (``--system``,
default the paper's CMSD) with parameters set by ``--param``; shapes (inputs, states,
models, gains) come from it. Each saved result records in its header the command and
the options that produced it. Every mistake in the arguments or the input files
raises `UserError` (`jaxcmsd.cli._args`), which the command line turns into one line
on stderr and exit code 2; the checks come before any computation, so a mistake costs
no compile time.

The parsers (options, defaults, help) are in `jaxcmsd.cli`. Only the public API of
jaxcmsd is used here.
"""

import csv
import hashlib
import io
import math
import sys
import zipfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

import jaxcmsd as jc
from jaxcmsd.io import (
    FORMAT_KEY,
    MAX_FILE_BYTES_ENV,
    atomic_write,
    check_folder_writable,
    check_readable,
    max_file_bytes,
    read_npz,
    save_json,
    write_together,
)

from . import _args
from ._args import (
    UserError,
    at_least as _at_least,
    decimal as _decimal,
    floats as _floats,
    integer as _integer,
    load as _load,
    positive as _positive,
    save as _save,
    u_max as _u_max,
)

#: The paper's initial state X0 (`jaxcmsd.paper.PAPER_X0`), the default of
#: ``simulate --x0`` for the CMSD.
_CMSD_X0 = "0.7,0,0.1,0"


def _jsonable(x):
    """Arrays as nested lists, NumPy scalars as Python numbers, non-finite as null."""
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.ndarray, jax.Array)):
        return _jsonable(np.asarray(x).tolist())
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if np.isfinite(x) else None
    return x


def _row(values) -> str:
    return "".join(f"{v:>12.6g}" for v in np.asarray(values).tolist())


def _write(writes, flags: str) -> None:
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


# --- simulate --------------------------------------------------------------------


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


def _read_inputs(path, plant: _args.Plant) -> np.ndarray:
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


def _multisine_design(n: int, dt: float, m: int) -> dict:
    """The main job's multisine (`jaxcmsd.paper.multisine_design`), with fewer tones
    per channel when `m` channels would not find distinct frequency lines (the same
    design for the CMSD's two inputs)."""
    from jaxcmsd.paper import multisine_design

    design = dict(multisine_design(n, dt))
    lines = int(design["f_max"] * n * dt)
    design["n_tones"] = min(design["n_tones"], max(1, lines // m - 1))
    return design


def _limit_samples(n: int, plant: _args.Plant, what: str, dt: float) -> None:
    _args.limit(n, _args.MAX_SAMPLES, what)
    values = (n + 1) * plant.n
    _args.limit(values, _args.MAX_VALUES, f"{what}: {values:,} states x samples")
    if not math.isfinite(n * dt):  # the states are sampled at k dt, k = 0..N
        raise UserError(
            f"--dt {dt:g}: too large for {what}: the sample times k dt, k up to {n}, "
            "are not finite numbers"
        )


def simulate_command(args) -> int:
    """`jaxcmsd simulate`: run the true plant (eq. (21) by default) on an input, save
    the dataset."""
    out = _args.paths({"--inputs": args.inputs}, {"--out": args.out})["--out"]
    dt = _positive(args.dt, "--dt")
    plant = _args.plant(args)
    x0_text = args.x0
    if x0_text is None:
        x0_text = _CMSD_X0 if plant.is_cmsd else ",".join(["0"] * plant.n)
    x0 = _floats(x0_text, "--x0", plant.n)
    if args.paper or args.multisine:
        n = _at_least(3000 if args.samples is None else args.samples, 1, "--samples")
        _limit_samples(n, plant, f"--samples {n}", dt)
    if args.seed is not None and not args.multisine:
        raise UserError("--seed: only with --multisine")
    if args.seed is not None:
        _args.seed(args.seed)
    if args.paper:
        if not plant.is_cmsd:
            raise UserError(
                f"--paper: the paper's input is for --system cmsd; for {plant.spec} "
                "use --multisine or --inputs"
            )
        u = np.asarray(jc.paper_input(n, dt, jnp.float64))
        source = "paper"
    elif args.multisine:
        seed = 0 if args.seed is None else args.seed
        design = _multisine_design(n, dt, plant.m)
        try:
            u = jc.multisine(
                jax.random.key(seed),
                n,
                dt,
                n_channels=plant.m,
                dtype=jnp.float64,
                **design,
            )
        except ValueError as e:
            raise UserError(
                f"--multisine: {e} (use more --samples or a smaller --dt)"
            ) from None
        u = np.asarray(u)
        source = {"multisine": design, "seed": seed}
    else:
        if args.samples is not None:
            raise UserError(
                "--samples: only with --paper or --multisine (the input file sets N)"
            )
        u = _read_inputs(args.inputs, plant)
        _limit_samples(
            u.shape[0], plant, f"--inputs {args.inputs}: {u.shape[0]} samples", dt
        )
        source = str(args.inputs)
    states, status = jc.simulate_plant(
        plant.system,
        jnp.asarray(x0),
        u,
        dt,
        integrator=_args.integrator(args.integrator),
        return_status=True,
    )
    if int(status) == jc.ESCAPED:
        why = (
            "the masses ran away past the softening springs' range (|x1| ~ 1.55 m)"
            if plant.is_cmsd
            else f"a state left the escape box (max |x_i| > {jc.ESCAPE_RADIUS:g})"
        )
        raise UserError(
            f"the plant's run failed (escaped): {why}; use a smaller input or --x0"
        )
    if int(status) != jc.SUCCESS:
        raise UserError(f"the plant's run failed ({jc.status_name(int(status))})")
    data = jc.Dataset(states, u, dt)
    config = {
        "command": "simulate",
        "system": plant.spec,
        "inputs": source,
        "n_samples": int(u.shape[0]),
        "dt": dt,
        "x0": x0.tolist(),
        **({"convention": args.convention or "printed"} if plant.is_cmsd else {}),
        "params": plant.params_json(),
        "param_overrides": plant.overrides,
        "integrator": args.integrator,
    }
    _save(jc.save_dataset, out, "--out", data, config)
    label = (args.convention or "printed") if plant.is_cmsd else plant.spec
    print(f"simulated {u.shape[0]} samples (dt = {dt} s, {label} plant) -> {out}")
    return 0


# --- identify --------------------------------------------------------------------


def _structure(spec: str, n: int, m: int) -> jc.Structure:
    if spec == "paper":
        if (n, m) != (4, 2):
            raise UserError(
                f"--structure paper: needs n=4 states and m=2 inputs, the data have "
                f"n={n} and m={m}"
            )
        return jc.Structure.paper()
    parts = spec.split(":")
    try:
        if parts[0] != "unique" or len(parts) != 3:
            raise ValueError
        degree, input_degree = int(parts[1]), int(parts[2])
    except ValueError:
        raise UserError(
            f"--structure {spec!r}: expected 'paper' or 'unique:DEGREE:INPUT_DEGREE' "
            "(e.g. unique:3:1)"
        ) from None
    if degree < 1 or input_degree < 0:
        raise UserError(f"--structure {spec!r}: need DEGREE >= 1 and INPUT_DEGREE >= 0")
    size = _args.entries(n, n, degree) + _args.entries(n, n * m, input_degree, 0)
    _args.limit(
        size, _args.MAX_ENTRIES, f"--structure {spec}: a model of {size:,} entries"
    )
    return jc.Structure.unique(n, m, degree, input_degree)


def _state_names(config: dict, n: int) -> tuple[str, ...]:
    """The state names of the system that `simulate` recorded in a dataset's header
    (a dataset from elsewhere: the CMSD's for n = 4, else x1..xn)."""
    spec = (config or {}).get("system", "cmsd" if n == 4 else None)
    try:
        names = _args.state_names(_args.parse_system(spec)) if spec else ()
    except (UserError, TypeError, AttributeError, ValueError):
        names = ()
    return tuple(names) if len(names) == n else tuple(f"x{i + 1}" for i in range(n))


def _is_saved(path, flag: str = "--data") -> bool:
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


def _column_list(text: str | None, flag: str) -> tuple[str, ...] | None:
    if text is None:
        return None
    names = tuple(c.strip() for c in text.split(","))
    if not all(names):
        raise UserError(
            f"{flag} {text}: expected comma-separated column names, e.g. V1 or x1,x2"
        )
    return names


def _file_sha256(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _load_columns(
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


def identify_command(args) -> int:
    """`jaxcmsd identify`: RLS (eq. (7)) on state data, or least squares of a NARX
    structure on input-output data; save the model."""
    files = _args.paths(
        {"--data": args.data}, {"--out": args.out, "--report": args.report}
    )
    states = _column_list(args.states, "--states")
    outputs = _column_list(args.output, "--output")
    inputs = _column_list(args.input, "--input")
    narx = (args.structure or "").strip().lower().startswith("narx")
    if states is not None and outputs is not None:
        raise UserError("--states, --output: give one (state or input-output data)")
    if outputs is not None or narx:
        return _identify_narx(args, files, outputs, inputs)
    if args.select is not None:
        raise UserError(f"--select {args.select}: only with --structure narx:...")
    saved = _is_saved(args.data)
    if states is None and not saved:
        raise UserError(
            f"--data {args.data}: a plain CSV or .npz file, not a saved dataset; "
            "choose its columns: --states X1,.. --input U1,.. (state data) or "
            "--output Y1,.. --input U1,.. with --structure narx:NA:NB:DEGREE"
        )
    if states is not None:
        if inputs is None:
            raise UserError("--states: give the input columns too (--input U1,...)")
        io_data = _load_columns(args, states, inputs, args.dt)
        n, m = len(states), len(inputs)
        values = io_data.n_samples * n
        _args.limit(
            values, _args.MAX_VALUES, f"--data {args.data}: {values:,} states x samples"
        )
        try:
            data = jc.Dataset(io_data.outputs, io_data.inputs[:-1], io_data.dt)
        except ValueError as e:
            raise UserError(f"--data {args.data}: {e}") from None
        names = states
        data_info = {
            "data_sha256": _file_sha256(args.data),
            "data_config": {"states": list(states), "inputs": list(inputs)},
            "dt": float(data.dt),
        }
    else:
        if inputs is not None:
            raise UserError("--input: only with --states or --output (a plain file)")
        if args.dt is not None:
            raise UserError("--dt: only for a plain file (a saved dataset has its dt)")
        data = _load(jc.load_dataset, args.data, "--data")
        n, m = data.states.shape[1], data.inputs.shape[1]
        data_header = jc.read_header(args.data)
        names = _state_names(data_header.config, n)
        data_info = {
            "data_sha256": data_header.sha256,
            "data_config": data_header.config,
        }
    structure = _structure(args.structure or "paper", n, m)
    for name in ("states", "inputs"):
        if not np.all(np.isfinite(np.asarray(getattr(data, name)))):
            raise UserError(f"--data {args.data}: its {name} are not all finite")
    model, result = jc.identify(data, structure, throw=False)
    spec = args.structure or "paper"
    if not bool(result.ok):
        raise UserError(
            f"--data {args.data}: RLS failed (the regressors are too ill-conditioned "
            f"for structure {spec!r}; try a lower degree)"
        )
    fit = jc.evaluate_model(model, data)
    diag = jc.regressor_diagnostics(
        structure.regressors(data.states, data.inputs), structure.column_names()
    )
    config = {
        "command": "identify",
        "data": str(args.data),
        **data_info,
        "structure": spec,
        "n_params": structure.n_params,
    }
    status = jc.status_name(int(fit.free_run_status))
    body = {
        "config": config,
        "model": str(files["--out"]),
        "states": list(names),
        "one_step": {"mse": fit.one_step_mse, "vaf": fit.one_step_vaf},
        "free_run": {
            "mse": fit.free_run_mse,
            "vaf": fit.free_run_vaf,
            "status": status,
        },
        "regressor": {
            "rank": diag.rank,
            "n_columns": diag.n_columns,
            "condition": diag.to_json()["condition"],
            "warnings": list(diag.warnings),
        },
    }
    out = _write_model(files, model, config, body)
    print(
        f"identified {structure.n_params} parameters per state ({spec}) "
        f"from {data.n_samples} samples -> {out}"
    )
    print(f"{'':16}" + "".join(f"{s:>12}" for s in names))
    print(f"{'one-step VAF %':16}" + _row(fit.one_step_vaf))
    print(f"{'one-step MSE':16}" + _row(fit.one_step_mse))
    print(f"{'free-run VAF %':16}" + _row(fit.free_run_vaf))
    print(f"{'free-run MSE':16}" + _row(fit.free_run_mse))
    if status != "success":
        print(f"the free run did not finish: {status} (metrics on the held states)")
    if not diag.full_rank:
        # The fit can look perfect and the model still be wrong off the data (the
        # paper's own input has u2 = 0.6 u1: docs/ERRATA.md note 7); say so, on stderr.
        relations = [g.relation for g in diag.collinear_groups]
        example = f"; e.g. {relations[0]}" if relations else ""
        print(
            f"jaxcmsd identify: warning: {diag.warnings[0]}{example}. Use a "
            "persistently exciting input (jaxcmsd simulate --multisine) before "
            "designing gains.",
            file=sys.stderr,
        )
    return 0


def _write_model(files, model, config, body) -> Path:
    """Save the model and, with --report, the report: both or neither."""
    out, report = files["--out"], files["--report"]
    writes = [(out, lambda p: jc.save_model(p, model, config))]
    if report is not None:
        writes.append((report, lambda p: save_json(p, _jsonable(body))))
    _write(writes, "--out" if report is None else "--out, --report")
    return out


# --- identify: NARX ----------------------------------------------------------------

_NARX_SPEC = "narx:NA:NB:DEGREE[:nocurrent] (e.g. narx:2:2:3)"
_CRITERIA = ("aic", "bic", "fpe")


def _narx_spec(spec: str) -> tuple[int, int, int, bool]:
    """``narx:NA:NB:DEGREE[:nocurrent]`` -> (NA, NB, DEGREE, current input)."""
    parts = [p.strip() for p in spec.strip().split(":")]
    try:
        if parts[0].lower() != "narx" or len(parts) not in (4, 5):
            raise ValueError
        if len(parts) == 5 and parts[4].lower() != "nocurrent":
            raise ValueError
        na, nb, degree = (_integer(p) for p in parts[1:4])
    except ValueError:
        raise UserError(f"--structure {spec}: expected {_NARX_SPEC}") from None
    if na < 0 or nb < 0 or degree < 1:
        raise UserError(f"--structure {spec}: need NA >= 0, NB >= 0 and DEGREE >= 1")
    current = len(parts) == 4
    if na == 0 and nb == 0 and not current:
        raise UserError(f"--structure {spec}: no regressor (NA = NB = 0, nocurrent)")
    return na, nb, degree, current


#: What the messages of the NARX size limits say to do.
_NARX_BEYOND = (
    "use a lower DEGREE, NA or NB (for more, build the structure in Python: "
    "jaxcmsd.NARXStructure takes any size that fits in memory)"
)


def _n_terms(n_vars: int, degree: int) -> int | None:
    """``C(n_vars + degree, degree)``, the monomials of degree 0..degree: exact, or
    None where it is certainly past `MAX_TERMS` (so a huge spec costs nothing)."""
    k = min(n_vars, degree)
    if k <= 64:  # exact and cheap, however large the other number
        return math.comb(n_vars + degree, k)
    # C(n + d, k) >= C(2k, k) > 4^k / (2k + 1), far past the limit for k > 64.
    return None


def _check_narx_size(spec: str, n_vars: int, degree: int) -> int:
    """The number of terms of ``--structure narx:...``, or a user error past
    `MAX_TERMS` or (terms x degree) past `MAX_ENTRIES`, before anything is built."""
    n_terms = _n_terms(n_vars, degree)
    if n_terms is None or n_terms > _args.MAX_TERMS:
        shown = f"over {_args.MAX_TERMS:,}" if n_terms is None else f"{n_terms:,}"
        raise UserError(
            f"--structure {spec}: {shown} terms: more than the command line's limit "
            f"of {_args.MAX_TERMS:,} terms; {_NARX_BEYOND}"
        )
    table = n_terms * degree
    if table > _args.MAX_ENTRIES:
        raise UserError(
            f"--structure {spec}: {n_terms:,} terms of degree up to {degree:,}, a "
            f"table of {table:,} variable indices: more than the command line's "
            f"limit of {_args.MAX_ENTRIES:,} entries; {_NARX_BEYOND}"
        )
    return n_terms


def _select_spec(spec: str | None, n_terms: int):
    """``frols:MAX_TERMS[:CRITERION]`` or ``stlsq:THRESHOLD`` -> (method, value,
    criterion), or None."""
    if spec is None:
        return None
    parts = [p.strip() for p in spec.strip().split(":")]
    method = parts[0].lower()
    if method == "frols" and len(parts) in (2, 3):
        try:
            max_terms = _integer(parts[1])
        except ValueError:
            max_terms = 0
        criterion = parts[2].lower() if len(parts) == 3 else "aic"
        if criterion not in _CRITERIA:
            raise UserError(
                f"--select {spec}: the criterion must be one of {', '.join(_CRITERIA)}"
            )
        if not 1 <= max_terms <= n_terms:
            raise UserError(
                f"--select {spec}: MAX_TERMS must be an integer in [1, {n_terms}] "
                "(the structure's terms)"
            )
        return "frols", max_terms, criterion
    if method == "stlsq" and len(parts) == 2:
        try:
            threshold = _decimal(parts[1])
        except ValueError:
            threshold = -1.0
        if threshold < 0:
            raise UserError(f"--select {spec}: THRESHOLD must be a number >= 0")
        return "stlsq", threshold, None
    raise UserError(
        f"--select {spec}: expected frols:MAX_TERMS[:aic|bic|fpe] or stlsq:THRESHOLD"
    )


def _metrics_json(m: "jc.FitMetrics") -> dict:
    return {
        name: getattr(m, name)
        for name in ("rmse", "nrmse", "r2", "fit_percent", "mse", "vaf")
    }


def _identify_narx(args, files, outputs, inputs) -> int:
    """`jaxcmsd identify --structure narx:...`: least squares (optionally FROLS or
    STLSQ term selection) of a polynomial NARX structure on input-output data."""
    if args.structure is None:
        raise UserError(f"--output: input-output data need --structure {_NARX_SPEC}")
    if outputs is None or inputs is None:
        raise UserError(
            f"--structure {args.structure}: needs the data's columns, --output "
            "Y1,... and --input U1,..."
        )
    if not args.structure.strip().lower().startswith("narx:"):
        raise UserError(
            f"--structure {args.structure}: input-output data (--output) need "
            f"{_NARX_SPEC}"
        )
    na, nb, degree, current = _narx_spec(args.structure)
    ny, nu = len(outputs), len(inputs)
    n_vars = ny * na + nu * (nb + current)
    n_terms = _check_narx_size(args.structure, n_vars, degree)
    selection = _select_spec(args.select, n_terms)
    data = _load_columns(args, outputs, inputs, args.dt)
    n = data.n_samples
    max_lag = max(na, nb)
    if n <= max(max_lag, 1) + 1:
        raise UserError(
            f"--data {args.data}: {n} samples, too few for --structure "
            f"{args.structure} (largest lag {max_lag})"
        )
    values = (n - max_lag) * n_terms
    _args.limit(
        values,
        _args.MAX_VALUES,
        f"--structure {args.structure} on {n:,} samples: a regressor of "
        f"{values:,} values",
    )
    structure = jc.NARXStructure.polynomial(
        na, nb, degree, n_outputs=ny, n_inputs=nu, current_input=current
    )
    extra = {}
    try:
        if selection is None:
            model = jc.fit_narx(data, structure)
        elif selection[0] == "frols":
            result = jc.frols(
                data, structure, max_terms=selection[1], criterion=selection[2]
            )
            model = result.model
            extra["frols"] = {
                "order": [structure.term_names(outputs, inputs)[j] for j in
                          result.order],
                "err": list(result.err),
                "criterion": list(result.criterion),
            }  # fmt: skip
        else:
            model = jc.stlsq(data, structure, threshold=selection[1])
    except ValueError as e:
        # Name what the user gave: the selection, else the data and the structure.
        given = (
            f"--select {args.select}"
            if args.select is not None
            else f"--data {args.data} with --structure {args.structure}"
        )
        raise UserError(f"{given}: {e}") from None
    if not np.all(np.isfinite(np.asarray(model.theta))):
        raise UserError(
            f"--data {args.data}: the least-squares coefficients are not finite "
            f"for --structure {args.structure}; try a lower degree"
        )
    fit = jc.evaluate_narx(model, data)
    status = jc.status_name(int(fit.free_run_status))
    config = {
        "command": "identify",
        "data": str(args.data),
        "data_sha256": _file_sha256(args.data),
        "outputs": list(outputs),
        "inputs": list(inputs),
        "dt": float(data.dt),
        "n_samples": n,
        "structure": args.structure,
        "select": args.select,
        "n_terms": model.structure.n_terms,
    }
    body = {
        "config": config,
        "model": str(files["--out"]),
        "outputs": list(outputs),
        "terms": model.structure.term_names(outputs, inputs),
        "equations": model.equations(outputs, inputs).splitlines(),
        "one_step": _metrics_json(fit.one_step),
        "free_run": {**_metrics_json(fit.free_run), "init": fit.init,
                     "status": status},
        **extra,
    }  # fmt: skip
    out = _write_model(files, model, config, body)
    how = "" if args.select is None else f", {args.select}"
    print(
        f"identified a NARX model of {model.structure.n_terms} terms "
        f"({args.structure}{how}) from {n} samples -> {out}"
    )
    print(f"{'':16}" + "".join(f"{s:>12}" for s in outputs))
    for label, m in (("one-step", fit.one_step), ("free-run", fit.free_run)):
        print(f"{label + ' RMSE':16}" + _row(m.rmse))
        print(f"{label + ' fit %':16}" + _row(m.fit_percent))
        print(f"{label + ' R2':16}" + _row(m.r2))
    if status != "success":
        print(
            f"the free run diverged: {status} at sample {_diverged_at(fit)} "
            "(metrics on the held outputs)"
        )
    if model.structure.n_terms <= 20:
        print(model.equations(outputs, inputs))
    return 0


def _diverged_at(fit: "jc.NARXFit") -> int:
    """The first sample a failed free run could not simulate: from there on its
    outputs are held at the last good value (`NARXModel.simulate`)."""
    y = np.asarray(fit.simulated)
    init = fit.init
    changed = np.flatnonzero(np.any(y[init:] != y[init - 1 : -1], axis=1))
    return init + (int(changed[-1]) + 1 if changed.size else 0)


# --- predict ---------------------------------------------------------------------


def _csv_line(cells) -> str:
    buffer = io.StringIO()
    csv.writer(buffer, lineterminator="\n").writerow(cells)
    return buffer.getvalue()


def predict_command(args) -> int:
    """`jaxcmsd predict`: the free run of a saved NARX model on a data file's inputs,
    written as CSV beside the measured outputs."""
    out = _args.paths(
        {"--model": args.model, "--data": args.data}, {"--out": args.out}
    )["--out"]
    outputs = _column_list(args.output, "--output")
    inputs = _column_list(args.input, "--input")
    if args.init is not None:
        _at_least(args.init, 1, "--init")
    model = _load(jc.load_model, args.model, "--model")
    if not isinstance(model, jc.NARXModel):
        raise UserError(
            f"--model {args.model}: holds a state-space PolynomialModel; predict needs "
            "an input-output (NARX) model (jaxcmsd identify --structure narx:...)"
        )
    s = model.structure
    for flag, names, count, what in (
        ("--output", outputs, s.n_outputs, "output"),
        ("--input", inputs, s.n_inputs, "input"),
    ):
        if len(names) != count:
            raise UserError(
                f"{flag} {','.join(names)}: {len(names)} column"
                f"{'s' * (len(names) != 1)}; the model has {count} {what}"
                f"{'s' * (count != 1)}"
            )
    first = max(s.max_lag, 1)
    init = first if args.init is None else args.init
    if init < first:
        raise UserError(
            f"--init {init}: below the model's largest lag, max_lag = {s.max_lag} "
            f"(the free run starts from at least {first} measured outputs)"
        )
    dt = args.dt
    if dt is None:
        recorded = jc.read_header(args.model).config.get("dt")
        if isinstance(recorded, (int, float)) and not isinstance(recorded, bool):
            if math.isfinite(recorded) and recorded > 0:
                dt = float(recorded)
    data, timed = _load_columns(args, outputs, inputs, dt, untimed=True)
    n = data.n_samples
    if init >= n:
        raise UserError(
            f"--init {init}: the data have {n} samples; the free run needs more than "
            "--init"
        )
    fit = jc.evaluate_narx(model, data, init)
    if int(fit.free_run_status) != jc.SUCCESS:
        raise UserError(
            f"the free run diverged at sample {_diverged_at(fit)} of {n} "
            f"({jc.status_name(int(fit.free_run_status))}: |y| beyond 10 times the "
            f"largest measured |y|); nothing written to {out}"
        )
    measured = np.asarray(data.outputs)
    predicted = np.asarray(fit.simulated)
    table = np.empty((n, 1 + 2 * s.n_outputs), measured.dtype)
    table[:, 0] = np.asarray(data.ts)
    table[:, 1::2], table[:, 2::2] = measured, predicted
    # Without a sample time, the first column is the sample index k.
    time = "t" if timed else "k"
    header = [time] + [c for name in outputs for c in (name, f"{name}_predicted")]

    def write(f):
        f.write(_csv_line(header).encode())
        if table.dtype == np.float64:  # the shortest text that reads back exactly
            rows = (",".join(map(repr, row)) + "\n" for row in table.tolist())
            f.write("".join(rows).encode())
        else:  # float32: 9 significant digits read back exactly
            np.savetxt(f, table, delimiter=",", fmt="%.9g")

    _save(atomic_write, out, "--out", write)
    scores = ", ".join(
        f"{name} RMSE {float(r):.6g}, fit {float(p):.4g} %"
        for name, r, p in zip(outputs, fit.free_run.rmse, fit.free_run.fit_percent)
    )
    print(f"free run from the first {init} of {n} samples: {scores} -> {out}")
    return 0


# --- design ----------------------------------------------------------------------


def _limit_degree(degree: int, n: int, m: int) -> None:
    size = _args.entries(n, m, degree)
    _args.limit(
        size, _args.MAX_ENTRIES, f"--degree {degree}: gains of {size:,}+ entries"
    )


def _state_space_model(path) -> "jc.PolynomialModel":
    """A saved PolynomialModel (a NARX model is refused: design and tune act on
    states)."""
    model = _load(jc.load_model, path, "--model")
    if isinstance(model, jc.NARXModel):
        raise UserError(
            f"--model {path}: holds an input-output (NARX) model; design and tune "
            "need a state-space model (jaxcmsd identify on state data)"
        )
    return model


def design_command(args) -> int:
    """`jaxcmsd design`: the paper's design (DLQR K1, eq. (18); K2.. by eq. (20))."""
    out = _args.paths({"--model": args.model}, {"--out": args.out})["--out"]
    degree = _at_least(args.degree, 1, "--degree")
    model = _state_space_model(args.model)
    n, m = model.n, model.m
    _limit_degree(degree, n, m)
    q = np.ones(n) if args.q_diag is None else _floats(args.q_diag, "--q-diag", n)
    r = np.full(m, 0.01) if args.r_diag is None else _floats(args.r_diag, "--r-diag", m)
    if np.any(q < 0):
        raise UserError(f"--q-diag {args.q_diag}: the weights must be >= 0")
    if np.any(r <= 0):
        raise UserError(f"--r-diag {args.r_diag}: the weights must be > 0")
    dtype = model.B[0].dtype
    Q, R = jnp.diag(jnp.asarray(q, dtype)), jnp.diag(jnp.asarray(r, dtype))
    gains, ok = jc.LQRDesign(model, degree).gains(Q, R)
    if not bool(ok):
        raise UserError(
            f"--model {args.model}: the DARE of (A1, B0) has no stabilising solution "
            "for these weights (is (A1, B0) stabilisable?)"
        )
    if not all(np.all(np.isfinite(np.asarray(k))) for k in gains):
        raise UserError(
            f"--model {args.model}: the higher gains are not finite (B0 does not have "
            "full column rank); use --degree 1"
        )
    model_header = jc.read_header(args.model)
    config = {
        "command": "design",
        "model": str(args.model),
        "model_sha256": model_header.sha256,
        "q_diag": q.tolist(),
        "r_diag": r.tolist(),
        "degree": degree,
    }
    _save(jc.save_gains, out, "--out", gains, config)
    closed = np.asarray(model.A[0] - model.B[0] @ gains[0])
    radius = float(np.max(np.abs(np.linalg.eigvals(closed))))
    print(f"designed K1..K{degree} -> {out}")
    print(f"spectral radius of A1 - B0 K1: {radius:.6g}")
    # Eq. (20) applies the pseudo-inverse of B0: a large condition number means
    # large higher gains (the paper's own input gives a nearly rank-deficient B0).
    print(f"condition number of B0: {np.linalg.cond(np.asarray(model.B[0])):.3g}")
    print("K1 =")
    for row in np.asarray(gains[0]):
        print("  " + _row(row))
    return 0


# --- sweep -----------------------------------------------------------------------


def _n_runs(args, n_steps: int) -> int:
    """The runs of ``--grid N`` (N * N) or ``--random N``, within the load limits."""
    _args.seed(args.seed)  # checked even where unused: a typo is still a typo
    if args.grid is not None:
        n = _at_least(args.grid, 1, "--grid")
        runs, what = n * n, f"--grid {n}: {n * n:,} runs"
    else:
        runs = _at_least(args.random, 1, "--random")
        what = f"--random {runs}: {runs:,} runs"
    _args.limit(runs, _args.MAX_RUNS, what)
    _args.limit(runs * n_steps, _args.MAX_VALUES, f"{what} x {n_steps:,} steps")
    return runs


def _initial_states(args, plant: _args.Plant, coords, extent, dtype):
    grid = dict(n_states=plant.n, coords=coords)
    if args.grid is not None:
        x0s = jc.initial_state_grid(extent, args.grid, dtype, **grid)
        return x0s, {"grid": args.grid, "extent": extent}
    key = jax.random.key(args.seed)
    x0s = jc.sample_initial_states(key, args.random, extent, dtype, **grid)
    return x0s, {"random": args.random, "extent": extent, "seed": args.seed}


def _plant_config(args, plant: _args.Plant) -> dict:
    """What the header records of the true plant."""
    return {
        "system": plant.spec,
        **({"convention": args.convention or "printed"} if plant.is_cmsd else {}),
        "params": plant.params_json(),
        "param_overrides": plant.overrides,
    }


def _limit_steps(steps: int) -> int:
    steps = _at_least(steps, 1, "--steps")
    return _args.limit(steps, _args.MAX_STEPS, f"--steps {steps}")


def _checkpoint_folder(path, inputs: dict, outputs: dict) -> Path | None:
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


def _checkpointed(run, *args, checkpoint_dir, **kwargs):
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


def sweep_command(args) -> int:
    """`jaxcmsd sweep`: saved gains in closed loop with the true plant, many x0."""
    out = _args.paths({"--gains": args.gains}, {"--out": args.out})["--out"]
    checkpoint = _checkpoint_folder(args.checkpoint, {"--gains": args.gains},
                                    {"--out": out})  # fmt: skip
    n_steps = _limit_steps(args.steps)
    _n_runs(args, n_steps)
    extent = _positive(args.extent, "--extent")
    dt = _positive(args.dt, "--dt")
    u_max = _u_max(args.u_max)
    plant = _args.plant(args)
    coords = _args.coords(args.coords, plant)
    gains = _load(jc.load_gains, args.gains, "--gains")
    m, n = gains[0].shape
    plant.require(n, m, "--gains", args.gains)
    # load_gains admits float32 and float64 only: the initial states are floats.
    x0s, where = _initial_states(args, plant, coords, extent, gains[0].dtype)
    controller = jc.PolynomialController(gains, u_max)
    result = _checkpointed(
        jc.sweep,
        controller,
        jc.Scenarios(x0s, plant.system),
        n_steps,
        dt=dt,
        integrator=_args.integrator(args.integrator),
        checkpoint_dir=checkpoint,
    )
    summary = jc.summarise(result)
    config = {
        "command": "sweep",
        "gains": str(args.gains),
        "gains_sha256": jc.read_header(args.gains).sha256,
        **_plant_config(args, plant),
        "initial_states": where,
        "coords": list(coords),
        "n_steps": n_steps,
        "dt": dt,
        "u_max": u_max,
        "integrator": args.integrator,
    }
    body = {
        "config": config,
        "summary": summary,
        "runs": {
            "x0": x0s,
            "status": [str(s) for s in jc.status_name(np.asarray(result.status))],
            "cost": result.cost,
            "final_state": result.final_states,
        },
    }
    _save(save_json, out, "--out", _jsonable(body))
    counts = ", ".join(f"{k} {v}" for k, v in summary["counts"].items())
    print(f"{summary['n']} runs of {n_steps} steps: {counts} -> {out}")
    print(
        f"success rate {summary['success_rate']:.3g}, failure rate "
        f"{summary['failure_rate']:.3g}"
    )
    if summary["cost_mean"] is not None:
        print(
            f"cost of the runs that did not fail: mean {summary['cost_mean']:.6g}, "
            f"median {summary['cost_quantiles']['0.5']:.6g}"
        )
    return 0


# --- tune ------------------------------------------------------------------------

_OBJECTIVES = {"quadratic": jc.quadratic_cost, "settling": jc.settling_cost}


def tune_command(args) -> int:
    """`jaxcmsd tune`: gradient tuning of diagonal Q, R (`jaxcmsd.tune_qr`)."""
    files = _args.paths(
        {"--model": args.model}, {"--out": args.out, "--gains-out": args.gains_out}
    )
    out, gains_out = files["--out"], files["--gains-out"]
    checkpoint = _checkpoint_folder(args.checkpoint, {"--model": args.model}, files)
    degree = _at_least(args.degree, 1, "--degree")
    n_train = _at_least(args.train, 1, "--train")
    n_test = _at_least(args.test, 1, "--test")
    iterations = _args.limit(
        _at_least(args.iterations, 0, "--iterations"),
        _args.MAX_ITERATIONS,
        f"--iterations {args.iterations}",
    )
    lr = _positive(args.learning_rate, "--learning-rate")
    n_steps = _limit_steps(args.steps)
    dt = _positive(args.dt, "--dt")
    extent = _positive(args.extent, "--extent")
    u_max = _u_max(args.u_max)
    _args.seed(args.seed)
    plant = _args.plant(args)
    coords = _args.coords(args.coords, plant)
    runs = n_train + n_test
    what = f"--train {n_train} + --test {n_test}: {runs:,} runs"
    _args.limit(runs, _args.MAX_RUNS, what)
    values = runs * (n_steps + 1) * plant.n
    _args.limit(
        values, _args.MAX_VALUES, f"{what} x {n_steps:,} steps x {plant.n} states"
    )
    # tune_qr shards each set of initial states over every device.
    devices = len(jax.devices())
    for flag, size in (("--train", n_train), ("--test", n_test)):
        if size % devices:
            raise UserError(
                f"{flag} {size}: must be a multiple of the {devices} devices"
            )
    model = _state_space_model(args.model)
    plant.require(model.n, model.m, "--model", args.model)
    n, m = model.n, model.m
    _limit_degree(degree, n, m)
    dtype = model.B[0].dtype
    grid = dict(n_states=n, coords=coords)
    k_train, k_test = jax.random.split(jax.random.key(args.seed))
    train = jc.Scenarios(
        jc.sample_initial_states(k_train, n_train, extent, dtype, **grid), plant.system
    )
    test = jc.Scenarios(
        jc.sample_initial_states(k_test, n_test, extent, dtype, **grid), plant.system
    )
    design = jc.LQRDesign(model, degree, u_max)
    # The stage cost X^T X + 0.01 U^T U, with the plant's dimensions.
    objective = _OBJECTIVES[args.objective](
        dt, Q=jnp.eye(n, dtype=dtype), R=0.01 * jnp.eye(m, dtype=dtype)
    )
    start = jc.DiagonalWeights.paper(n, m, dtype=dtype)
    result = _checkpointed(
        jc.tune_qr,
        design,
        objective,
        start,
        optax.adam(lr),
        train,
        test,
        n_steps=n_steps,
        dt=dt,
        iterations=iterations,
        progress=True,
        integrator=_args.integrator(args.integrator),
        checkpoint_dir=checkpoint,
    )
    h = result.history
    config = {
        "command": "tune",
        "model": str(args.model),
        "model_sha256": jc.read_header(args.model).sha256,
        "objective": args.objective,
        "degree": degree,
        "train": n_train,
        "test": n_test,
        "extent": extent,
        "coords": list(coords),
        "seed": args.seed,
        "iterations": iterations,
        "learning_rate": lr,
        "n_steps": n_steps,
        "dt": dt,
        "u_max": u_max,
        "integrator": args.integrator,
        **_plant_config(args, plant),
    }
    q0, r0 = start.matrices()
    body = {
        "config": config,
        "baseline": {
            "Q": q0,
            "R": r0,
            "test_loss": h.test_loss[0],
            "test_n_failed": h.test_n_failed[0],
        },
        "tuned": {
            "Q": result.Q,
            "R": result.R,
            "test_loss": result.best_loss,
            "best_iteration": result.best_iteration,
            "test_n_failed": h.test_n_failed[result.best_iteration],
            "gains": list(result.gains),
        },
        "stopped_early": result.stopped_early,
        "history": {
            "loss": h.loss,
            "test_loss": h.test_loss,
            "n_failed": h.n_failed,
            "test_n_failed": h.test_n_failed,
            "accepted": h.accepted,
            "q_diag": np.diagonal(h.Q, axis1=1, axis2=2),
            "r_diag": np.diagonal(h.R, axis1=1, axis2=2),
        },
    }
    writes = [(out, lambda p: save_json(p, _jsonable(body)))]
    if gains_out is not None:
        writes.append((gains_out, lambda p: jc.save_gains(p, result.gains, config)))
    _write(writes, "--out" if gains_out is None else "--out, --gains-out")
    print(
        f"held-out {args.objective} objective: paper weights {h.test_loss[0]:.6g} "
        f"-> tuned {result.best_loss:.6g} (iteration {result.best_iteration}) "
        f"-> {out}"
    )
    print("tuned Q diagonal:" + _row(np.diagonal(result.Q)))
    print("tuned R diagonal:" + _row(np.diagonal(result.R)))
    return 0


#: The pipeline subcommands: name -> function of the parsed arguments, returning the
#: exit code (``reproduce`` is `main`'s own).
COMMANDS = {
    "simulate": simulate_command,
    "identify": identify_command,
    "design": design_command,
    "sweep": sweep_command,
    "tune": tune_command,
    "predict": predict_command,
}
