"""`jaxcmsd simulate`: the true plant (``--system``, default the paper's CMSD) run
from X0 on an input (the paper's, a multisine or a file) and saved as a dataset;
its parser and its handler."""

import math

import jax
import jax.numpy as jnp
import numpy as np

import jaxcmsd as jc

from . import _args
from ._args import (
    MAX_SAMPLES,
    UserError,
    at_least as _at_least,
    floats as _floats,
    integer,
    positive as _positive,
    save as _save,
)
from ._files import read_inputs as _read_inputs
from ._options import command as _command, shared as _shared


def add_parser(sub) -> None:
    """Add ``simulate`` to the subcommands `sub`."""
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


#: The paper's initial state X0 (`jaxcmsd.paper.PAPER_X0`), the default of
#: ``simulate --x0`` for the CMSD.
_CMSD_X0 = "0.7,0,0.1,0"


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
