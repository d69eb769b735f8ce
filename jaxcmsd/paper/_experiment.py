"""The paper's identification experiment (Section IV-A-3): the CMSD plant of Table I,
the paper's input, from the paper's initial state."""

from typing import Any

import jax.numpy as jnp
from jax.typing import DTypeLike
from jaxtyping import ArrayLike, PRNGKeyArray, Real

import jaxcmsd as jc
from jaxcmsd.systems import CMSDParams

from ._constants import N_SAMPLES, TE, X0

__all__ = ["PAPER_X0", "paper_experiment"]

#: The paper's initial state X0 = (x1, Omega1, x2, Omega2) (Section IV-A-2): the
#: constant `X0`.
PAPER_X0 = X0


def paper_experiment(
    params: CMSDParams | None = None,
    *,
    convention: str = "printed",
    n_samples: int = N_SAMPLES,
    dt: float = TE,
    x0: Real[ArrayLike, "4"] | tuple[float, ...] = PAPER_X0,
    noise_std: Real[ArrayLike, ""] = 0.0,
    key: PRNGKeyArray | None = None,
    dtype: DTypeLike | None = None,
    **simulate_kwargs: Any,
) -> jc.Dataset:
    """The paper's identification experiment (Section IV-A-3).

    Inputs ``u1 = sin(k pi Te)/3``, ``u2 = sin(k pi Te)/5``, ``Te = 0.01 s``,
    ``N = 3000``, from ``X0 = (0.7, 0, 0.1, 0)``. Note that ``u2 = 0.6 u1``: this
    experiment is not persistently exciting (docs/ERRATA.md, note 7).

    **Arguments:**

    - `params`: the plant; default `CMSDParams.paper(convention)`.
    - `convention`: `"printed"` (default) or `"table3"` (docs/ERRATA.md, note 4);
      ignored when `params` is given.
    - `n_samples`, `dt`, `x0`: the experiment, defaulting to the paper's.
    - `noise_std`, `key`: optional additive measurement noise.
    - `dtype`: floating dtype (default: JAX's default float).
    - `simulate_kwargs`: passed to [`jaxcmsd.simulate_plant`][].

    **Returns:** a [`jaxcmsd.Dataset`][] with `.states` `(N+1, 4)`, `.inputs`
    `(N, 2)`, `.dt`.
    """
    params = CMSDParams.paper(convention) if params is None else params
    u = jc.paper_input(n_samples, dt, dtype)
    x0 = jnp.asarray(x0, u.dtype)
    return jc.run_experiment(
        params, x0, u, dt, noise_std=noise_std, key=key, **simulate_kwargs
    )
