"""The `jaxcmsd` command line, an application of the library (it uses only its
public API: `jaxcmsd`, `jaxcmsd.systems`, `jaxcmsd.io`, `jaxcmsd.paper`).

``jaxcmsd reproduce`` runs the paper's study end to end (`jaxcmsd.paper.reproduce`);
the pipeline subcommands (`COMMANDS`) each do one step, from files to files, on the
paper's CMSD or any shipped system (``--system``):

    jaxcmsd simulate --multisine --out data.npz
    jaxcmsd identify --data data.npz --out model.npz --report fit.json
    jaxcmsd identify --data io.csv --input u --output y --dt 0.01 \\
        --structure narx:2:2:3 --select frols:10 --out narx.npz
    jaxcmsd predict --model narx.npz --data io.csv --input u --output y --out pred.csv
    jaxcmsd design --model model.npz --out gains.npz
    jaxcmsd sweep --gains gains.npz --grid 21 --extent 2 --out sweep.json
    jaxcmsd tune --model model.npz --out tuned.json --gains-out tuned_gains.npz

    jaxcmsd simulate --system duffing --param alpha=1 --multisine --out d.npz
"""

import argparse
import os
import sys
import textwrap
from pathlib import Path

import equinox as eqx
import jax

from jaxcmsd.io import check_writable

from . import _args
from ._args import (
    LIMITS_HELP,
    MAX_RUNS,
    MAX_SAMPLES,
    MAX_STEPS,
    SYSTEMS,
    decimal,
    integer,
    one_line_warnings as one_line_warnings,
)
from ._commands import COMMANDS, UserError

__all__ = [
    "COMMANDS",
    "LIMITS_HELP",
    "MAX_RUNS",
    "MAX_SAMPLES",
    "MAX_STEPS",
    "SYSTEMS",
    "UserError",
    "main",
    "one_line_warnings",
]


class _Parser(argparse.ArgumentParser):
    """An argument parser whose usage errors can be one line,
    ``jaxcmsd <command>: error: ...`` (exit code 2), like the command's own errors."""

    def __init__(self, *args, one_line_errors: bool = False, **kwargs):
        super().__init__(*args, **kwargs)
        self.one_line_errors = one_line_errors

    def error(self, message):
        if not self.one_line_errors:
            super().error(message)
        self.exit(2, f"{self.prog}: error: {_args.brief(message)} (see --help)\n")


def _parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="jaxcmsd",
        description="Identify and control nonlinear systems (by default the paper's "
        "coupled mass-spring-damper) with Kronecker-power polynomial models (JAX).",
        one_line_errors=True,
    )
    sub = parser.add_subparsers(
        dest="command", required=True, metavar="COMMAND", parser_class=_Parser
    )
    rep = sub.add_parser(
        "reproduce",
        help="reproduce the paper end to end into a folder",
        one_line_errors=True,
        description="Run the paper's study and write data (.npz), figures (.png) and "
        "report.json into --out.",
    )
    rep.add_argument("--out", required=True, help="output folder (created if missing)")
    rep.add_argument(
        "--quick", action="store_true", help="small sizes, for smoke tests"
    )
    rep.add_argument(
        "--processes",
        type=integer,
        default=None,
        help="1 or 2 (default 2): with 2 the gray-box and adaptive studies run in a "
        "second process beside the others (faster where two or more cores are free)",
    )
    tune = rep.add_argument_group(
        "tuning comparison", "sizes of the Q/R tuning stage (defaults keep it short)"
    )
    for flag, kind, help_ in (
        ("--tuning-train", integer, "training initial states per seed (default 32)"),
        (
            "--tuning-test",
            integer,
            "validation and test initial states per seed (default 96 each)",
        ),
        ("--tuning-iterations", integer, "Adam steps per run (default 7)"),
        ("--tuning-seeds", integer, "seeds per objective (default 5)"),
        ("--tuning-learning-rate", decimal, "Adam learning rate (default 0.1)"),
    ):
        tune.add_argument(flag, type=kind, default=None, help=help_)
    _add_pipeline(sub)
    return parser


# What every pipeline command guarantees about files and sizes (its --help epilog).
_FILES_HELP = (
    "files: an output is never one of the inputs nor another output; every output is\n"
    "checked writable before the work starts and written atomically (no partial or\n"
    "temporary file is left after an error, Ctrl-C or SIGTERM), with the permissions\n"
    "of open(..., 'w') (an overwritten file keeps its mode).\n"
    + "\n".join(textwrap.wrap(LIMITS_HELP, 80, break_on_hyphens=False))
    + "\n(each checked before anything is allocated; past a limit, use the library)"
)

# Options that several pipeline commands share, added by `_shared`.
_SHARED = {
    "--dt": dict(type=decimal, default=0.01, help="sample time Te in s (default 0.01)"),
    "--system": dict(
        default="cmsd",
        metavar="SYSTEM",
        help=f"the true plant: {SYSTEMS} (default cmsd, the paper's coupled "
        "mass-spring-damper of eq. (21); duffing, pendulum: jaxcmsd.systems.Duffing, "
        "Pendulum; chain:N: MassSpringChain(N), N masses) with its default "
        "parameters; the shapes of inputs, states, models and gains follow it",
    ),
    "--param": dict(
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="set a parameter of the system, by jaxcmsd.replace_params (repeatable; "
        "after --convention), e.g. --param k1=0.5, --param alpha=-0.1, or for an "
        "array parameter one value or one per element: --param masses=1,2,3",
    ),
    "--convention": dict(
        choices=("printed", "table3"),
        default=None,
        help="--system cmsd only: mass convention of the true plant "
        "(docs/ERRATA.md, note 4): "
        "'printed' (m2 = 2, default) or 'table3' (m2 = 0.5, reproduces Table III)",
    ),
    "--steps": dict(
        type=integer,
        default=1000,
        help=f"horizon in samples (default 1000, at most {MAX_STEPS:,})",
    ),
    "--u-max": dict(
        type=decimal,
        default=None,
        help="saturate each input to [-U_MAX, U_MAX] (default: no saturation)",
    ),
    "--extent": dict(
        type=decimal,
        default=2.0,
        help="initial values of the two --coords states in [-EXTENT, EXTENT] (the "
        "others zero; default 2)",
    ),
    "--coords": dict(
        default=None,
        metavar="I,J",
        help="the two state indices (from 0) that the initial states vary, the others "
        "zero (default 0,2, the displacements x1, x2, for cmsd; 0,1 otherwise)",
    ),
    "--integrator": dict(
        choices=("fixed", "adaptive"),
        default="fixed",
        help="how the true plant is integrated (default %(default)s): 'fixed', one "
        "Tsit5 step per sample (jaxcmsd.Integrator.fixed_step(): fast, at the CMSD's "
        "dt = 0.01 s within ~1e-13 of the adaptive costs, but not error-controlled: "
        "check it at other dt) or 'adaptive' (jaxcmsd.Integrator(): Dopri8, "
        "tolerances by dtype)",
    ),
}


def _shared(parser, *flags: str, **defaults) -> None:
    """Add the shared options `flags`; `defaults` (by dest, e.g. ``integrator=``)
    replace their defaults."""
    for flag in flags:
        options = dict(_SHARED[flag])
        dest = flag.lstrip("-").replace("-", "_")
        if dest in defaults:
            options["default"] = defaults[dest]
        parser.add_argument(flag, **options)


def _command(sub, name: str, help_: str, description: str) -> _Parser:
    return sub.add_parser(
        name,
        help=help_,
        description=description,
        epilog=_FILES_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        one_line_errors=True,
    )


def _columns(parser, flags, metavar: str, help_: str, required: bool = False) -> None:
    """A comma-separated list of column names (or 0-based indices) of a data file;
    `flags`: the option and its aliases."""
    flags = (flags,) if isinstance(flags, str) else tuple(flags)
    parser.add_argument(*flags, dest=flags[0][2:], default=None, metavar=metavar,
                        required=required, help=help_)  # fmt: skip


def _add_pipeline(sub) -> None:
    p = _command(
        sub,
        "simulate",
        "simulate the plant on an input and save the dataset",
        "Simulate the true plant (diffrax, zero-order hold; by default the CMSD of\n"
        "eq. (21), or --system) from X0 on an input sequence and save the dataset\n"
        "(states (N+1, n), inputs (N, m), dt; the CMSD has n = 4, m = 2).\n\n"
        "The input is the paper's (--paper, cmsd only: u1 = sin(k pi Te)/3,\n"
        "u2 = sin(k pi Te)/5; u2 = 0.6 u1, not persistently exciting,\n"
        "docs/ERRATA.md note 7),\n"
        "a multisine (--multisine: one channel per input, random phases from --seed,\n"
        "up to 39 tones per channel up to 3 Hz, peak 0.5; what the main job\n"
        "identifies beyond the paper) or a file (--inputs):\n"
        "  .csv  m columns (u1,u2 for the CMSD), one row per sample; an optional\n"
        "        header line (e.g. 'u1,u2') and lines starting with '#' are skipped\n"
        "  .npz  an array named 'inputs' of shape (N, m), or a saved dataset\n"
        "        (whose inputs are used)\n\n"
        "examples: jaxcmsd simulate --multisine --samples 3000 --out data.npz\n"
        "          jaxcmsd simulate --system duffing --param alpha=1 --multisine "
        "--out d.npz",
    )
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--inputs", metavar="FILE", help="input file (.csv or .npz)")
    source.add_argument("--paper", action="store_true", help="the paper's input")
    source.add_argument(
        "--multisine", action="store_true", help="a random-phase multisine input"
    )
    p.add_argument(
        "--samples",
        type=integer,
        default=None,
        help="number of samples N (default 3000; --paper and --multisine only; at most "
        f"{MAX_SAMPLES:,}, as the rows of --inputs)",
    )
    p.add_argument(
        "--seed",
        type=integer,
        default=None,
        help="seed of the multisine's phases, jax.random.key(SEED), 0 <= SEED < 2**32 "
        "(default 0)",
    )
    _shared(p, "--dt")
    p.add_argument(
        "--x0",
        default=None,
        help="initial state, n comma-separated numbers (for cmsd x1,Omega1,x2,Omega2, "
        "default the paper's 0.7,0,0.1,0; other systems: default zero; write "
        "--x0=-0.5,0,0,0 when the first value is negative)",
    )
    _shared(p, "--system", "--param", "--convention")
    _shared(p, "--integrator", integrator="adaptive")
    p.add_argument(
        "--out", required=True, metavar="FILE", help="dataset to write (.npz)"
    )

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

    p = _command(
        sub,
        "design",
        "design the polynomial feedback gains for a model",
        "The paper's controller design on a saved model: K1 = dlqr(A1, B0, Q, R)\n"
        "(eq. (14)-(19)) with diagonal Q and R, then K2..K_DEGREE by the corrected\n"
        "eq. (20), for the law U = -sum_j K_j X^[j] (eq. (12)). Saves the gains and\n"
        "prints K1 and the spectral radius of A1 - B0 K1.\n\n"
        "example: jaxcmsd design --model model.npz --q-diag 1,1,1,1 "
        "--r-diag 0.01,0.01 --out gains.npz",
    )
    p.add_argument("--model", required=True, metavar="FILE", help="saved model (.npz)")
    p.add_argument(
        "--q-diag",
        default=None,
        metavar="Q1,...,Qn",
        help="diagonal of Q, >= 0 (default 1 for every state)",
    )
    p.add_argument(
        "--r-diag",
        default=None,
        metavar="R1,...,Rm",
        help="diagonal of R, > 0 (default 0.01 for every input)",
    )
    p.add_argument(
        "--degree",
        type=integer,
        default=2,
        help="highest power r of the feedback: 1 is DLQR, 2 the paper's K1 + K2 "
        "(default 2)",
    )
    p.add_argument("--out", required=True, metavar="FILE", help="gains to write (.npz)")

    p = _command(
        sub,
        "sweep",
        "run saved gains in closed loop from many initial states",
        "Run the controller U = sat(-sum_j K_j X^[j]) of saved gains in closed loop\n"
        "with the true plant (eq. (21), or --system) from initial states that vary\n"
        "two coordinates (--coords; for the CMSD the displacements, (x1, 0, x2, 0))\n"
        "on a grid or drawn at random, and write the per-run status, cost\n"
        "(sum_k X_k^T X_k + 0.01 U_k^T U_k) and final state with a summary (success\n"
        "and failure rates, counts per status, cost quantiles) as JSON. A run\n"
        "succeeds when it ends within 1e-3 of the origin.\n\n"
        "example: jaxcmsd sweep --gains gains.npz --grid 21 --extent 2 "
        "--out sweep.json",
    )
    p.add_argument("--gains", required=True, metavar="FILE", help="saved gains (.npz)")
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument(
        "--grid",
        type=integer,
        metavar="N",
        help="an N x N grid over [-EXTENT, EXTENT]^2 (the first --coords state "
        f"along rows; N * N <= {MAX_RUNS:,} runs)",
    )
    where.add_argument(
        "--random",
        type=integer,
        metavar="N",
        help="N initial states drawn uniformly (jax.random.key(SEED); "
        f"N <= {MAX_RUNS:,})",
    )
    p.add_argument(
        "--seed",
        type=integer,
        default=0,
        help="seed of --random, 0 <= SEED < 2**32 (default 0)",
    )
    _shared(p, "--coords", "--extent", "--steps", "--dt", "--u-max")
    _shared(p, "--system", "--param", "--convention", "--integrator")
    p.add_argument("--out", required=True, metavar="FILE", help="JSON to write")
    p.add_argument(
        "--checkpoint",
        metavar="DIR",
        help="write progress to DIR, a folder of its own (no output inside it); "
        "rerun the same command to resume after an interruption (a checkpoint of "
        "other arguments, or a record that does not fit the run, is refused)",
    )

    p = _command(
        sub,
        "tune",
        "tune the LQR weights Q, R against a closed-loop objective",
        "Tune diagonal Q and R (from the paper's Q = I_n, R = 0.01 I_m) by Adam on\n"
        "a closed-loop objective of the true plant (eq. (21), or --system;\n"
        "jaxcmsd.tune_qr), through the paper's design on a saved model. The\n"
        "training and held-out initial states (two --coords states, the others\n"
        "zero; for the CMSD (x1, 0, x2, 0)) are drawn uniformly with keys\n"
        "jax.random.split(jax.random.key(SEED)); the iterate with the lowest\n"
        "held-out objective is kept. Writes the baseline (paper weights) and tuned\n"
        "held-out objective, Q, R, the gains and the history as JSON. With several\n"
        "devices the sets are sharded over them: --train and --test must then be\n"
        "multiples of the number of devices.\n\n"
        "objectives (stage cost X^T X + 0.01 U^T U; a failed run costs 1e4):\n"
        "  quadratic  sum_k of the stage cost (eq. (17))\n"
        "  settling   sum_k k Te times the stage cost (late errors cost more)\n\n"
        "example: jaxcmsd tune --model model.npz --out tuned.json "
        "--gains-out tuned_gains.npz",
    )
    p.add_argument("--model", required=True, metavar="FILE", help="saved model (.npz)")
    p.add_argument(
        "--objective",
        choices=("quadratic", "settling"),
        default="settling",
        help="closed-loop objective (default settling)",
    )
    p.add_argument(
        "--degree",
        type=integer,
        default=2,
        help="highest power of the feedback (default 2: K1 + K2)",
    )
    p.add_argument(
        "--train", type=integer, default=32, help="training initial states (default 32)"
    )
    p.add_argument(
        "--test",
        type=integer,
        default=128,
        help="held-out initial states (default 128)",
    )
    p.add_argument(
        "--iterations", type=integer, default=20, help="Adam steps (default 20)"
    )
    p.add_argument(
        "--learning-rate",
        type=decimal,
        default=0.1,
        help="Adam learning rate on log Q, log R (default 0.1)",
    )
    p.add_argument(
        "--seed",
        type=integer,
        default=0,
        help="seed of the initial states, 0 <= SEED < 2**32 (default 0)",
    )
    _shared(p, "--coords", "--extent", "--steps", "--dt", "--u-max")
    _shared(p, "--system", "--param", "--convention", "--integrator")
    p.add_argument("--out", required=True, metavar="FILE", help="JSON to write")
    p.add_argument(
        "--checkpoint",
        metavar="DIR",
        help="write progress to DIR, a folder of its own (no output inside it); "
        "rerun the same command to resume after an interruption (a checkpoint of "
        "other arguments, or a record that does not fit the run, is refused)",
    )
    p.add_argument(
        "--gains-out",
        default=None,
        metavar="FILE",
        help="also save the tuned gains (.npz, for jaxcmsd sweep)",
    )


def _reproduce(args) -> int:
    from jaxcmsd.paper import ReproduceConfig, reproduce

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out}: exists and is not a folder")
    try:
        check_writable(out / "report.json")
    except OSError as e:
        raise UserError(f"--out {out}: cannot write ({e.strerror or e})") from None
    sizes = {
        name: getattr(args, name)
        for name in (
            "tuning_train",
            "tuning_test",
            "tuning_iterations",
            "tuning_seeds",
            "tuning_learning_rate",
            "processes",
        )
        if getattr(args, name) is not None
    }
    # Every value is checked here, before the first stage runs.
    try:
        config = ReproduceConfig(quick=args.quick, **sizes)
    except ValueError as e:
        name, _, rest = str(e).partition(" ")  # e.g. "tuning_train must be >= 1"
        if name in sizes:
            raise UserError(f"--{name.replace('_', '-')} {rest}") from None
        raise UserError(str(e)) from None
    for name, maximum, unit in (
        ("tuning_train", _args.MAX_RUNS, "runs"),
        ("tuning_test", _args.MAX_RUNS, "runs"),
        ("tuning_iterations", _args.MAX_ITERATIONS, "iterations"),
        ("tuning_seeds", _args.MAX_SEEDS, "seeds"),
    ):
        value = getattr(config, name)
        flag = f"--{name.replace('_', '-')}"
        _args.limit(value, maximum, f"{flag} {value}: {value:,} {unit}")
    reproduce(out, config)
    return 0


def main(argv=None) -> int:
    """Run one command; returns the exit code: 0, 2 for a user error (one line on
    stderr: a bad value, a missing, malformed or too large file, an output that is an
    input or cannot be written, a size past the load limits) and 130 for Ctrl-C
    (``interrupted``; no output is left half written). Precision is the caller's:
    the `jaxcmsd` console script (`jaxcmsd_console.main`) runs this in 64-bit mode.
    Every command and option: [the command line](../guides/command-line.md).

    **Arguments:**

    - `argv`: the arguments after the program's name, a list of strings, e.g.
      ``["design", "--model", "model.npz", "--out", "gains.npz"]``; `None`
      (default) for ``sys.argv[1:]``.

    **Returns:** the exit code, an int: 0 on success; 2 for a user error, a value
    the library refuses (its `ValueError` or run-time check, on one line), or
    running out of memory; 1 for an internal error (a bug: one line naming the
    exception); 130 for Ctrl-C.

    **Raises:** `SystemExit` from the argument parser, which exits rather than
    returns: code 2 for a usage error (an unknown command or option, a missing
    required one, a malformed value; one line on stderr) and 0 after ``--help``.
    With the environment variable ``JAXCMSD_TRACEBACK`` set, a library or
    internal error is raised as it is, with its traceback, instead of being
    turned into exit code 2 or 1.
    """
    args = _parser().parse_args(argv)
    try:
        with _args.ctrl_c(), one_line_warnings(f"jaxcmsd {args.command}"):
            return {"reproduce": _reproduce, **COMMANDS}[args.command](args)
    except UserError as e:
        print(f"jaxcmsd {args.command}: error: {_args.brief(str(e))}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"jaxcmsd {args.command}: interrupted", file=sys.stderr)
        return 130
    except MemoryError:
        # The load limits (jaxcmsd.cli._args) are meant to keep this from happening.
        print(
            f"jaxcmsd {args.command}: error: out of memory; use smaller sizes",
            file=sys.stderr,
        )
        return 2
    except (ValueError, eqx.EquinoxRuntimeError, jax.errors.JaxRuntimeError) as e:
        # The last line of defence: the commands check their arguments first, but a
        # value only the library can judge (it names the argument) is still one
        # line, not a traceback. JAXCMSD_TRACEBACK=1 shows the traceback.
        if os.environ.get("JAXCMSD_TRACEBACK"):
            raise
        print(f"jaxcmsd {args.command}: error: {_one_line(e)}", file=sys.stderr)
        return 2
    except Exception as e:  # a bug: still one line, exit code 1, and how to see more
        if os.environ.get("JAXCMSD_TRACEBACK"):
            raise
        print(
            f"jaxcmsd {args.command}: internal error: {type(e).__name__}: "
            f"{_one_line(e)} (JAXCMSD_TRACEBACK=1 shows the traceback; please report "
            "it)",
            file=sys.stderr,
        )
        return 1


def _one_line(error: Exception) -> str:
    """The message of a library error on one line (for a run-time check, the
    message given to `eqx.error_if`, without JAX's explanation around it)."""
    text = str(error)
    marker = "EquinoxRuntimeError: "
    if marker in text:
        text = text[text.index(marker) + len(marker) :]
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    return _args.brief(lines[0]) if lines else type(error).__name__
