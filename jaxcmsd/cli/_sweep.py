"""`jaxcmsd sweep`: saved gains in closed loop with the true plant from many initial
states (a grid or drawn at random), the runs and their summary as JSON; its parser
and its handler."""

import jax
import numpy as np

import jaxcmsd as jc
from jaxcmsd.io import save_json

from . import _args
from ._args import (
    MAX_RUNS,
    at_least as _at_least,
    integer,
    limit_steps as _limit_steps,
    load as _load,
    plant_config as _plant_config,
    positive as _positive,
    save as _save,
    u_max as _u_max,
)
from ._files import (
    checkpoint_folder as _checkpoint_folder,
    checkpointed as _checkpointed,
    jsonable as _jsonable,
)
from ._options import command as _command, shared as _shared


def add_parser(sub) -> None:
    """Add ``sweep`` to the subcommands `sub`."""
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
