"""Gray-box identification: the physical parameters of any `AbstractSystem` from
measured trajectories, by simulation error, with gradients through diffrax.

`fit_parameters` minimises the (weighted) output error of a simulation of `system`
against the data over the parameters named in `free`, by Levenberg-Marquardt
(optimistix; the Jacobian by forward-mode differentiation through the integrator),
another optimistix Gauss-Newton solver, or an optax optimizer (the gradient by
reverse mode). What it returns carries the covariance of the estimate from the
Gauss-Newton approximation at the solution, ``cov = s^2 (J^T J)^-1`` with ``s^2 =
RSS / (M - q)`` (M residuals, q fitted values, the initial and shooting states
included), and the singular values of the relative Jacobian that say which
parameter combinations the data cannot determine (`Identifiability`).

**Parametrisation (the documented transform).** The optimizer works on a vector
``z`` of order one, zero at the initial guess ``p0``:

- default: ``p = p0 + s z`` with ``s = |p0|`` (``s = 1`` for ``p0 = 0``);
- `positive`: ``p = p0 exp(z)`` (``p0 > 0`` required; ``p`` stays positive);
- `bounds` ``(lo, hi)``: ``p = lo + (hi - lo) sigmoid(z + logit((p0 - lo) / (hi -
  lo)))`` (``lo < p0 < hi`` required; ``p`` stays inside).

The covariance is mapped to the natural parameters by the transform's derivative
(the delta method).

**Multiple shooting** (`shooting=MultipleShooting(L)`): the record is cut into
segments of `L` sample intervals, each simulated from its own initial state, which
is fitted too (started from the measured state where the data measure it, else from
a simulation at the initial guess). Continuity between segments is imposed by
residuals ``sqrt(continuity) (x_end_j - s_{j+1}) / scale`` (a quadratic penalty:
``scale`` is the range of each state over the initial simulation and the data, so
that the weight is in units of the data's). A segment that escapes cannot spoil
the others, which is what makes long or sensitive records (softening springs,
chaotic responses) fit from poor guesses. The penalty leaves the estimate slightly
off the least-squares one on noisy data, so by default (`polish=True`) the
shooting solution is then refined by single shooting over the whole record; if
that run fails (a chaotic record), the shooting solution is kept and
`ParameterFit.method` says so.

Nothing fails silently: a simulation that escapes or fails during the fit holds
its states (`jaxcmsd.simulate_plant`'s statuses) and gives a large finite residual
that the trust region rejects; the returned fit has a `status` (`SUCCESS`,
`NOT_CONVERGED` when the optimizer ran out of steps, or the failure of the
simulation at the returned parameters) and finite values throughout.

The modules, one concept each: `results` (what a fit returns), `problem` (the data
in one form and their simulation), `parametrisation` (the transform), `shooting`
(the strategies and the segments' structured Jacobian), `optimisers`,
`covariance`, `stages` (the stages of one compiled fit) and `fit` (the entry
points).
"""

from .fit import (
    fit_parameters as fit_parameters,
    parameter_identifiability as parameter_identifiability,
)
from .results import Identifiability as Identifiability, ParameterFit as ParameterFit
from .shooting import (
    MultipleShooting as MultipleShooting,
    SingleShooting as SingleShooting,
)

__all__ = [
    "Identifiability",
    "MultipleShooting",
    "ParameterFit",
    "SingleShooting",
    "fit_parameters",
    "parameter_identifiability",
]
