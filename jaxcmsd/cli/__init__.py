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
from collections.abc import Sequence

import equinox as eqx
import jax

from . import (
    _args,
    _design,
    _identify,
    _predict,
    _reproduce,
    _simulate,
    _sweep,
    _tune,
)
from ._args import (
    LIMITS_HELP,
    MAX_RUNS,
    MAX_SAMPLES,
    MAX_STEPS,
    SYSTEMS,
    UserError,
    one_line_warnings as one_line_warnings,
)
from ._design import design_command
from ._identify import identify_command
from ._options import Parser as _Parser
from ._predict import predict_command
from ._simulate import simulate_command
from ._sweep import sweep_command
from ._tune import tune_command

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

# The subcommands in the order of the help; each module adds its own parser.
_SUBCOMMANDS = (_reproduce, _simulate, _identify, _predict, _design, _sweep, _tune)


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
    for command in _SUBCOMMANDS:
        command.add_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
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
            run = {"reproduce": _reproduce.reproduce_command, **COMMANDS}
            return run[args.command](args)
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
