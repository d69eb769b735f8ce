"""`jaxcmsd design`: the paper's feedback gains for a saved model (DLQR K1, eq. (18);
K2..K_DEGREE by the corrected eq. (20)); its parser and its handler."""

import jax.numpy as jnp
import numpy as np

import jaxcmsd as jc

from . import _args
from ._args import (
    UserError,
    at_least as _at_least,
    floats as _floats,
    integer,
    limit_degree as _limit_degree,
    save as _save,
)
from ._files import row as _row, state_space_model as _state_space_model
from ._options import command as _command


def add_parser(sub) -> None:
    """Add ``design`` to the subcommands `sub`."""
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


def design_command(args) -> int:
    """`jaxcmsd design`: the paper's design (DLQR K1, eq. (18); K2.. by eq. (20))."""
    out = _args.paths({"--model": args.model}, {"--out": args.out})["--out"]
    degree = _at_least(args.degree, 1, "--degree")
    model = _state_space_model(args.model)
    n, m = model.n, model.m
    _limit_degree(degree, n, m)
    q = np.ones(n) if args.q_diag is None else _floats(args.q_diag, "--q-diag", n)
    r = np.full(m, 0.01) if args.r_diag is None else _floats(args.r_diag, "--r-diag", m)
    if np.any(q < 0):
        raise UserError(f"--q-diag {args.q_diag}: the weights must be >= 0")
    if np.any(r <= 0):
        raise UserError(f"--r-diag {args.r_diag}: the weights must be > 0")
    dtype = model.B[0].dtype
    Q, R = jnp.diag(jnp.asarray(q, dtype)), jnp.diag(jnp.asarray(r, dtype))
    gains, ok = jc.LQRDesign(model, degree).gains(Q, R)
    if not bool(ok):
        raise UserError(
            f"--model {args.model}: the DARE of (A1, B0) has no stabilising solution "
            "for these weights (is (A1, B0) stabilisable?)"
        )
    if not all(np.all(np.isfinite(np.asarray(k))) for k in gains):
        raise UserError(
            f"--model {args.model}: the higher gains are not finite (B0 does not have "
            "full column rank); use --degree 1"
        )
    model_header = jc.read_header(args.model)
    config = {
        "command": "design",
        "model": str(args.model),
        "model_sha256": model_header.sha256,
        "q_diag": q.tolist(),
        "r_diag": r.tolist(),
        "degree": degree,
    }
    _save(jc.save_gains, out, "--out", gains, config)
    closed = np.asarray(model.A[0] - model.B[0] @ gains[0])
    radius = float(np.max(np.abs(np.linalg.eigvals(closed))))
    print(f"designed K1..K{degree} -> {out}")
    print(f"spectral radius of A1 - B0 K1: {radius:.6g}")
    # Eq. (20) applies the pseudo-inverse of B0: a large condition number means
    # large higher gains (the paper's own input gives a nearly rank-deficient B0).
    print(f"condition number of B0: {np.linalg.cond(np.asarray(model.B[0])):.3g}")
    print("K1 =")
    for row in np.asarray(gains[0]):
        print("  " + _row(row))
    return 0
