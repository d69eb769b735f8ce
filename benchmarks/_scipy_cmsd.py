"""Eq. (21) in plain Python for the SciPy baselines of the benchmarks (written again,
independently of jaxcmsd, so that the baseline does not run jaxcmsd code)."""


def cmsd_rhs(p, y, u):
    """d/dt (x1, Omega1, x2, Omega2) for parameters `p` (attributes m1, ..., mu2) and
    input `u` = (u1, u2)."""
    x1, v1, x2, v2 = y
    d = x1 - x2
    a1 = (
        -p.delta1 * v1 - p.k1 * x1 + p.mu1 * x1**3 - p.k2 * d + p.mu2 * d**3 + u[0]
    ) / p.m1
    a2 = (-p.delta2 * v2 + p.k2 * d - p.mu2 * d**3 + u[1]) / p.m2
    return [v1, a1, v2, a2]
