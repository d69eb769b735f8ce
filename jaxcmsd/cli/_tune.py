"""`jaxcmsd tune`: the diagonal LQR weights Q, R tuned by Adam against a closed-loop
objective of the true plant (`jaxcmsd.tune_qr`), through the paper's design on a
saved model; its parser and its handler."""

import jax
import jax.numpy as jnp
import numpy as np
import optax

import jaxcmsd as jc
from jaxcmsd.io import save_json

from . import _args
from ._args import (
    UserError,
    at_least as _at_least,
    decimal,
    integer,
    limit_degree as _limit_degree,
    limit_steps as _limit_steps,
    plant_config as _plant_config,
    positive as _positive,
    u_max as _u_max,
)
from ._files import (
    checkpoint_folder as _checkpoint_folder,
    checkpointed as _checkpointed,
    jsonable as _jsonable,
    row as _row,
    state_space_model as _state_space_model,
    write as _write,
)
from ._options import command as _command, shared as _shared


def add_parser(sub) -> None:
    """Add ``tune`` to the subcommands `sub`."""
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
    body = _report(config, start, result)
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


def _report(config: dict, start, result) -> dict:
    """What ``tune --out`` writes: the run's `config`, the held-out objective of the
    paper's weights (`start`) and of the tuned ones, and the history of `result`
    (`jaxcmsd.tune_qr`'s)."""
    h = result.history
    q0, r0 = start.matrices()
    return {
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
