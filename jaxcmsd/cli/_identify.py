"""`jaxcmsd identify`: a Kronecker polynomial model by recursive least squares from
state data, or a polynomial NARX model by least squares (optionally FROLS or STLSQ
term selection) from input-output data, saved with its fit; its parser and its
handler."""

import math
import sys
from pathlib import Path

import numpy as np

import jaxcmsd as jc
from jaxcmsd.io import save_json

from . import _args
from ._args import UserError, decimal, integer, load as _load
from ._files import (
    column_list as _column_list,
    diverged_at as _diverged_at,
    file_sha256 as _file_sha256,
    is_saved as _is_saved,
    jsonable as _jsonable,
    load_columns as _load_columns,
    row as _row,
    write as _write,
)
from ._options import columns as _columns, command as _command


def add_parser(sub) -> None:
    """Add ``identify`` to the subcommands `sub`."""
    p = _command(
        sub,
        "identify",
        "identify a polynomial or NARX model from data",
        "Estimate a Kronecker polynomial model (eq. (1)-(3)) from state data by\n"
        "recursive least squares (eq. (7)), or a polynomial NARX model from\n"
        "input-output data by least squares, save it, and print its one-step and\n"
        "free-run metrics per state or output.\n\n"
        "data (--data):\n"
        "  a saved dataset (.npz, jaxcmsd simulate): its states and inputs\n"
        "  a plain CSV (a header row of column names, then one row per sample;\n"
        "  an empty last column from trailing commas is ignored) or a plain .npz\n"
        "  (1-D arrays by key, or KEY:J for column J of a 2-D array), with the\n"
        "  columns chosen by name (or 0-based index):\n"
        "    --states X1,X2,... --input U1,...  state data (a polynomial model;\n"
        "                       the last row's inputs are unused)\n"
        "    --output Y1,... --input U1,...     input-output data (a NARX model)\n"
        "  and the sample time from --dt or a 'dt' column (key) of the file.\n\n"
        "structures (--structure):\n"
        "  paper                      eq. (22): A1, A2 on 5 columns, B0, B1\n"
        "                             (19 parameters per state; the default)\n"
        "  unique:DEGREE:INPUT_DEGREE each distinct monomial once, A_1..A_DEGREE\n"
        "                             and B_0..B_INPUT_DEGREE (e.g. unique:3:1)\n"
        "  narx:NA:NB:DEGREE[:nocurrent]\n"
        "                             input-output data: every monomial up to\n"
        "                             DEGREE of y[k-1..k-NA], u[k..k-NB] (without\n"
        "                             u[k] if 'nocurrent'), e.g. narx:2:2:3\n"
        "                             (jaxcmsd.NARXStructure.polynomial)\n\n"
        "term selection for narx (--select; default: every term, least squares):\n"
        "  frols:MAX_TERMS[:aic|bic|fpe]  forward orthogonal regression, the number\n"
        "                             of terms by the criterion (default aic)\n"
        "  stlsq:THRESHOLD            thresholded least squares (jaxcmsd.stlsq)\n\n"
        "The free run starts from the first max(NA, NB, 1) measured outputs.\n\n"
        "examples: jaxcmsd identify --data data.npz --out model.npz --report fit.json\n"
        "          jaxcmsd identify --data SNLS80mV.csv --input V1 --output V2\n"
        "            --dt 0.0016384 --structure narx:2:2:3 --select frols:15\n"
        "            --out narx.npz --report fit.json",
    )
    p.add_argument(
        "--data",
        required=True,
        metavar="FILE",
        help="a saved dataset (.npz), or a plain CSV or .npz with --states or --output",
    )
    p.add_argument(
        "--structure",
        default=None,
        help="model structure (default 'paper'; narx:NA:NB:DEGREE for --output)",
    )
    _columns(p, "--states", "X1,X2,...", "the state columns of a plain file")
    _columns(p, "--output", "Y1,...", "the output columns (a NARX model)")
    _columns(
        p,
        ("--input", "--inputs"),
        "U1,...",
        "the input columns (with --states or --output)",
    )
    p.add_argument(
        "--dt",
        type=decimal,
        default=None,
        help="sample time in s of a plain file (default: its 'dt' column or key)",
    )
    p.add_argument(
        "--select",
        default=None,
        metavar="SPEC",
        help="narx term selection: frols:MAX_TERMS[:aic|bic|fpe] or stlsq:THRESHOLD",
    )
    p.add_argument("--out", required=True, metavar="FILE", help="model to write (.npz)")
    p.add_argument(
        "--report", metavar="FILE", default=None, help="also write the fit as JSON"
    )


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


# --- NARX -------------------------------------------------------------------------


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
        na, nb, degree = (integer(p) for p in parts[1:4])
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
            max_terms = integer(parts[1])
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
            threshold = decimal(parts[1])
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
