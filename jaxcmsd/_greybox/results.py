"""What a gray-box fit returns: the estimate with its uncertainty
(`ParameterFit`) and which parameter combinations the data determine
(`Identifiability`)."""

from typing import Any

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from .._custom_types import is_concrete, nonnegative_finite
from .._system import AbstractSystem


class Identifiability(eqx.Module):
    """Which parameter combinations the data determine.

    The Jacobian ``J`` of the (weighted) residual with respect to *relative*
    changes of the parameters (column ``i`` is ``p_i dr/dp_i``, so that every
    column is in the units of the data whatever the parameter's scale), divided
    by ``sqrt(M)``: a singular value ``sigma`` is the RMS change of the residual
    caused by a 100 % change along its direction ``v`` (a unit vector over the
    parameters' relative changes). A direction whose singular value is
    negligible against the largest is a combination the data cannot determine:
    e.g. with the input the only excitation, scaling a mass, a damping, the
    stiffnesses and the input's gain together changes nothing.

    **Fields:** `names` (static, the parameters in order); `singular_values`
    `(q,)`, descending; `directions` `(q, q)`, row ``i`` the direction of
    singular value ``i``.
    """

    names: tuple[str, ...] = eqx.field(static=True)
    singular_values: Float[Array, " q"]
    directions: Float[Array, "q q"]

    @property
    def condition(self) -> Float[Array, "*batch"]:
        """``sigma_max / sigma_min`` (inf if the smallest is 0)."""
        s = self.singular_values
        return jnp.where(s[-1] > 0, s[0] / jnp.where(s[-1] > 0, s[-1], 1), jnp.inf)

    def rank(self, rtol: float = 1e-6) -> Int[Array, "*batch"]:
        """How many directions have ``sigma > rtol sigma_max`` (`rtol` finite and
        ``>= 0``)."""
        rtol = nonnegative_finite(rtol, "rtol")
        s = self.singular_values
        return jnp.sum(s > rtol * s[0])

    def weak(self, rtol: float = 1e-3, min_weight: float = 0.05) -> list[str]:
        """The directions with ``sigma <= rtol sigma_max``, each as a string
        ``"sigma/sigma_max = 2e-09: 0.45 dm/m + 0.45 dc/c - ..."`` over the
        parameters whose weight is at least `min_weight` (concrete values only;
        `rtol` finite and ``>= 0``)."""
        rtol = nonnegative_finite(rtol, "rtol")
        s = np.asarray(self.singular_values)
        v = np.asarray(self.directions)
        out = []
        for i in np.flatnonzero(s <= rtol * s[0]):
            w = v[i] * np.sign(v[i][np.argmax(np.abs(v[i]))])
            terms = [
                f"{w[j]:+.3f} d{n}/{n}"
                for j, n in enumerate(self.names)
                if abs(w[j]) >= min_weight
            ]
            out.append(f"sigma/sigma_max = {s[i] / s[0]:.2g}: " + " ".join(terms))
        return out

    def to_json(self, rtol: float = 1e-3) -> dict[str, Any]:
        """This result as plain Python values (dicts, lists, numbers), ready for
        `json.dump`."""
        return {
            "names": list(self.names),
            "singular_values": np.asarray(self.singular_values).tolist(),
            "condition": float(self.condition),
            "weak_directions": self.weak(rtol),
        }


class ParameterFit(eqx.Module):
    """What `fit_parameters` returns.

    **Fields:**

    - `system`: the fitted system (the free parameters replaced, as arrays).
    - `x0`: the initial state of the returned fit, `(n,)` (fitted with
      ``fit_x0=True``, else as given or measured).
    - `names`: the fitted parameter entries (static): the names in `free`, an
      array parameter as ``name[i]``.
    - `values`: their fitted values, `(q,)`.
    - `covariance`: their covariance, `(q, q)` (the initial state's uncertainty
      marginalised); rows of undetermined parameters (loading on a direction the
      data cannot determine) are inf.
    - `x0_stderr`: standard errors of the fitted initial state, `(n,)` (zeros when
      it is not fitted).
    - `residual`: the final weighted residual over the record, `(T, ny)` (zero
      where no data are compared).
    - `rmse`: the RMS of the unweighted output error per output, `(ny,)`.
    - `noise_std`: the estimate ``s = sqrt(RSS / (M - q))`` of the weighted noise.
    - `history`: the loss (sum of squared weighted residuals) after each
      iteration, `(max_steps + 1,)` (entry 0: the initial guess; held after the
      last step).
    - `num_steps`: the iterations taken.
    - `identifiability`: an [`jaxcmsd.Identifiability`][] at the solution.
    - `method`: ``"single shooting"``, ``"multiple shooting"`` or ``"multiple
      shooting, then single shooting"`` (static, what produced the values;
      under `vmap` the last can also mean that some members kept the shooting
      solution: see `polished`).
    - `polished`: whether the single-shooting refinement was kept.
    - `status`: `SUCCESS`; `NOT_CONVERGED` (the optimizer ran out of steps);
      `ESCAPED`, `SOLVER_FAILED` or `NONFINITE` (the simulation at the returned
      parameters failed). See `jaxcmsd.status_name`.

    `stderr` and `correlation` are derived: ``{name: standard error}`` and the
    correlation matrix `(q, q)`.
    """

    system: AbstractSystem
    x0: Float[Array, " n"]
    names: tuple[str, ...] = eqx.field(static=True)
    values: Float[Array, " q"]
    covariance: Float[Array, "q q"]
    x0_stderr: Float[Array, " n"]
    residual: Float[Array, "T ny"]
    rmse: Float[Array, " ny"]
    noise_std: Float[Array, ""]
    history: Float[Array, " steps"]
    num_steps: Int[Array, ""]
    identifiability: Identifiability
    method: str = eqx.field(static=True)
    polished: Bool[Array, ""]
    status: Int[Array, ""]

    @property
    def stderr(self) -> dict[str, float | Float[Array, "*batch"]]:
        """``{name: standard error}``; Python floats for a single concrete fit,
        arrays for a batch of fits (`vmap`); inf for an undetermined parameter."""
        se = jnp.sqrt(jnp.diagonal(self.covariance, axis1=-2, axis2=-1))
        if is_concrete(se) and se.ndim == 1:
            return {n: float(v) for n, v in zip(self.names, np.asarray(se))}
        return {n: se[..., i] for i, n in enumerate(self.names)}

    @property
    def correlation(self) -> Float[Array, "*batch q q"]:
        """The correlation matrix of the fitted parameters, `(q, q)` (rows of
        undetermined parameters are zero off the diagonal)."""
        se = jnp.sqrt(jnp.diagonal(self.covariance, axis1=-2, axis2=-1))
        ok = jnp.isfinite(se) & (se > 0)
        safe = jnp.where(ok, se, 1.0)
        c = self.covariance / (safe[..., :, None] * safe[..., None, :])
        both = ok[..., :, None] & ok[..., None, :]
        eye = jnp.eye(se.shape[-1], dtype=bool)
        return jnp.where(eye, 1.0, jnp.where(both, c, 0.0))

    def intervals(self, level: float = 0.95) -> dict[str, tuple[float, float]]:
        """``{name: (low, high)}``: the normal-approximation confidence intervals
        at `level` (concrete single fits)."""
        from statistics import NormalDist

        z = NormalDist().inv_cdf(0.5 + level / 2)
        se = self.stderr
        return {
            n: (float(v) - z * se[n], float(v) + z * se[n])
            for n, v in zip(self.names, np.asarray(self.values))
        }
