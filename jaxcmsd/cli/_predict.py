"""`jaxcmsd predict`: the free run of a saved NARX model on the inputs of a data file,
written as CSV beside the measured outputs; its parser and its handler."""

import csv
import io
import math

import numpy as np

import jaxcmsd as jc
from jaxcmsd.io import atomic_write

from . import _args
from ._args import (
    UserError,
    at_least as _at_least,
    decimal,
    integer,
    load as _load,
    save as _save,
)
from ._files import (
    column_list as _column_list,
    diverged_at as _diverged_at,
    load_columns as _load_columns,
)
from ._options import columns as _columns, command as _command


def add_parser(sub) -> None:
    """Add ``predict`` to the subcommands `sub`."""
    p = _command(
        sub,
        "predict",
        "free-run prediction of a NARX model on data, as CSV",
        "Simulate a saved input-output (NARX) model (jaxcmsd identify --structure\n"
        "narx:...) on the inputs of a data file, from its first --init measured\n"
        "outputs on, and write the measured and predicted outputs as CSV:\n\n"
        "  t,Y,Y_predicted          one pair of columns per output; t = k dt (s),\n"
        "                           dt from --dt, else the model's (recorded by\n"
        "                           identify), else the data file's 'dt' (with\n"
        "                           none of them the first column is k, the\n"
        "                           sample index); the first --init rows:\n"
        "                           predicted = measured\n\n"
        "Prints the free-run RMSE and fit % (MATLAB compare's) per output, on the\n"
        "samples after the first --init. The data file is read as identify reads\n"
        "a plain file (CSV with a header row, plain .npz, or a saved dataset with\n"
        "columns such as states:0), the columns chosen by --input and --output.\n\n"
        "A free run that diverges (|y| beyond 10 times the largest measured |y|)\n"
        "is an error: nothing is written, and the one line says at which sample it\n"
        "diverged (exit code 2).\n\n"
        "example: jaxcmsd predict --model narx.npz --data SNLS80mV.csv --input V1\n"
        "           --output V2 --out pred.csv --init 50",
    )
    p.add_argument(
        "--model", required=True, metavar="FILE", help="saved NARX model (.npz)"
    )
    p.add_argument(
        "--data", required=True, metavar="FILE", help="data file (.csv or .npz)"
    )
    _columns(p, "--input", "U1,...", "the model's input columns", required=True)
    _columns(p, "--output", "Y1,...", "the model's output columns", required=True)
    p.add_argument(
        "--init",
        type=integer,
        default=None,
        metavar="K",
        help="measured outputs that start the free run (default and minimum: the "
        "model's largest lag, at least 1)",
    )
    p.add_argument(
        "--dt",
        type=decimal,
        default=None,
        help="sample time in s for the t column (default: the model's, else the "
        "data file's)",
    )
    p.add_argument(
        "--out", required=True, metavar="FILE", help="prediction to write (.csv)"
    )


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
