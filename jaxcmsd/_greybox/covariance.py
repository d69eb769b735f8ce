"""The uncertainty of a gray-box estimate: the Gauss-Newton covariance
``s^2 (J^T J)^-1`` and the singular values of the relative Jacobian, from one
forward-mode Jacobian of the residual."""

import jax
import jax.numpy as jnp

from .results import Identifiability


def _assess(residual, z):
    """Gauss-Newton covariance, undetermined entries, Jacobian and residual size at
    `z`, and the `aux` of ``residual(z) -> (r, aux)``. The residual itself (and
    `aux`) come from the Jacobian's own forward pass: one run, not two."""

    def both(z):
        r, aux = residual(z)
        return r, (r, aux)

    jac, (r, aux) = jax.jacfwd(both, has_aux=True)(z)
    cov, bad = _gauss_newton_covariance(jac, jnp.sum(r**2), r.size)
    return cov, bad, jac, r.size, aux


def _identifiability(names, jac, z_p, transform) -> Identifiability:
    """Singular values of the relative Jacobian ``p dr/dp / sqrt(M)`` from the
    Jacobian `jac` `(M, q)` with respect to the transformed parameters `z_p`."""
    p = transform(z_p)
    dp = jax.jacfwd(transform)(z_p).diagonal()
    safe = jnp.where(dp != 0, dp, 1.0)
    # d r / d log p = p dr/dp = (p / dp) dr/dz; a zero parameter: dr/dp itself.
    col = jnp.where(p == 0, 1.0, p) / safe
    _, sv, vt = jnp.linalg.svd(jac * col / jnp.sqrt(jac.shape[0]), full_matrices=False)
    return Identifiability(names, sv, vt)


def _gauss_newton_covariance(jac, rss, m_res, rtol=None):
    """``s^2 (J^T J)^-1`` by the SVD of `J` `(M, q)`, and which of the `q` entries
    load on a direction the data do not determine (``sigma <= rtol sigma_max``,
    default ``rtol = sqrt(eps)``): their variance is infinite, not the pseudo-
    inverse's zero."""
    q = jac.shape[1]
    eps = jnp.finfo(jac.dtype).eps
    rtol = jnp.sqrt(eps) if rtol is None else rtol
    _, s, vt = jnp.linalg.svd(jac, full_matrices=False)
    ok = s > rtol * s[0]
    inv = jnp.where(ok, 1.0 / jnp.where(ok, s, 1.0) ** 2, 0.0)
    s2 = rss / jnp.maximum(m_res - q, 1)
    cov = (vt.T * inv) @ vt * s2
    loads = jnp.any(~ok[:, None] & (jnp.abs(vt) > 1e-6), axis=0)
    return cov, loads
