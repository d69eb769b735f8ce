"""`jaxcmsd reproduce`: the paper's study end to end into a folder
(`jaxcmsd.paper.reproduce`), its parser and its handler."""

from pathlib import Path

from jaxcmsd.io import check_writable

from . import _args
from ._args import UserError, decimal, integer


def add_parser(sub) -> None:
    """Add ``reproduce`` to the subcommands `sub`."""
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


def reproduce_command(args) -> int:
    """`jaxcmsd reproduce`: check the folder and the sizes, then run the study."""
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
