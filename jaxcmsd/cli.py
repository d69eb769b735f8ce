"""The `jaxcmsd` command line."""

import argparse
import sys


class _UserError(Exception):
    """A mistake in the command line or its inputs: one line, non-zero exit."""


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="jaxcmsd",
        description="Identify and control the coupled mass-spring-damper with "
        "Kronecker-power polynomial models (JAX).",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    rep = sub.add_parser(
        "reproduce",
        help="reproduce the paper end to end into a folder",
        description="Run the paper's study and write data (.npz), figures (.png) and "
        "report.json into --out.",
    )
    rep.add_argument("--out", required=True, help="output folder (created if missing)")
    rep.add_argument(
        "--quick", action="store_true", help="small sizes, for smoke tests"
    )
    tune = rep.add_argument_group(
        "tuning comparison", "sizes of the Q/R tuning stage (defaults keep it short)"
    )
    for flag, kind, help_ in (
        ("--tuning-train", int, "training initial states per seed (default 32)"),
        ("--tuning-test", int, "held-out initial states per seed (default 128)"),
        ("--tuning-iterations", int, "Adam steps per run (default 12)"),
        ("--tuning-seeds", int, "seeds per objective (default 5)"),
        ("--tuning-learning-rate", float, "Adam learning rate (default 0.1)"),
    ):
        tune.add_argument(flag, type=kind, default=None, help=help_)
    return parser


def _reproduce(args) -> int:
    from pathlib import Path

    from ._report import ReproduceConfig, reproduce

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise _UserError(f"--out {out}: exists and is not a folder")
    sizes = {
        name: getattr(args, name)
        for name in (
            "tuning_train",
            "tuning_test",
            "tuning_iterations",
            "tuning_seeds",
            "tuning_learning_rate",
        )
        if getattr(args, name) is not None
    }
    try:
        config = ReproduceConfig(quick=args.quick, **sizes)
    except ValueError as e:
        raise _UserError(str(e)) from e
    reproduce(out, config)
    return 0


def main(argv=None) -> int:
    """Entry point of the `jaxcmsd` console script; returns the exit code."""
    import jax

    args = _parser().parse_args(argv)
    try:
        # A scoped switch for this command only: the library never flips precision.
        # `reproduce` is float64 only: in float32 the paper's own experiment cannot
        # be identified (see `ReproduceConfig`).
        with jax.enable_x64(True):
            return {"reproduce": _reproduce}[args.command](args)
    except _UserError as e:
        print(f"jaxcmsd {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
