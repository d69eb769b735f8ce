"""What the command line's parsers share: the argument parser whose usage errors are
one line (`Parser`), a pipeline command's parser with the epilog on files and sizes
(`command`), the options that several pipeline commands take (`SHARED`, added by
`shared`) and the column lists of a data file (`columns`).

Each subcommand's module (`_simulate`, `_identify`, `_predict`, `_design`, `_sweep`,
`_tune`, `_reproduce`) builds its own parser with these in its `add_parser`;
`jaxcmsd.cli` gathers them under the program's. Only the public API of jaxcmsd is
used here.
"""

import argparse
import textwrap

from . import _args
from ._args import LIMITS_HELP, MAX_STEPS, SYSTEMS, decimal, integer


class Parser(argparse.ArgumentParser):
    """An argument parser whose usage errors can be one line,
    ``jaxcmsd <command>: error: ...`` (exit code 2), like the command's own errors."""

    def __init__(self, *args, one_line_errors: bool = False, **kwargs):
        super().__init__(*args, **kwargs)
        self.one_line_errors = one_line_errors

    def error(self, message):
        if not self.one_line_errors:
            super().error(message)
        self.exit(2, f"{self.prog}: error: {_args.brief(message)} (see --help)\n")


# What every pipeline command guarantees about files and sizes (its --help epilog).
FILES_HELP = (
    "files: an output is never one of the inputs nor another output; every output is\n"
    "checked writable before the work starts and written atomically (no partial or\n"
    "temporary file is left after an error, Ctrl-C or SIGTERM), with the permissions\n"
    "of open(..., 'w') (an overwritten file keeps its mode).\n"
    + "\n".join(textwrap.wrap(LIMITS_HELP, 80, break_on_hyphens=False))
    + "\n(each checked before anything is allocated; past a limit, use the library)"
)


# Options that several pipeline commands share, added by `shared`.
SHARED = {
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


def shared(parser, *flags: str, **defaults) -> None:
    """Add the shared options `flags`; `defaults` (by dest, e.g. ``integrator=``)
    replace their defaults."""
    for flag in flags:
        options = dict(SHARED[flag])
        dest = flag.lstrip("-").replace("-", "_")
        if dest in defaults:
            options["default"] = defaults[dest]
        parser.add_argument(flag, **options)


def command(sub, name: str, help_: str, description: str) -> Parser:
    """The parser of the pipeline command `name` among the subcommands `sub`: its
    description shown as written, `FILES_HELP` as its epilog, its usage errors one
    line."""
    return sub.add_parser(
        name,
        help=help_,
        description=description,
        epilog=FILES_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        one_line_errors=True,
    )


def columns(parser, flags, metavar: str, help_: str, required: bool = False) -> None:
    """A comma-separated list of column names (or 0-based indices) of a data file;
    `flags`: the option and its aliases."""
    flags = (flags,) if isinstance(flags, str) else tuple(flags)
    parser.add_argument(*flags, dest=flags[0][2:], default=None, metavar=metavar,
                        required=required, help=help_)  # fmt: skip
