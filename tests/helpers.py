"""Independent NumPy/SciPy references for the tests (no jaxcmsd code inside), and
where the tests find the real data, the README's examples and the public names."""

import os
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp

#: The Silverbox benchmark's CSV, beside the repository (``../shared/data``).
SILVERBOX = Path(__file__).parents[1] / ".." / "shared" / "data" / "silverbox"


def silverbox_path() -> Path:
    """The path of the Silverbox benchmark's ``SNLS80mV.csv`` (resolved). If it is
    missing the calling test is skipped, naming the file, except in CI (the
    environment variable ``CI`` is ``"true"``), where it fails: there the real-data
    tests must run."""
    path = (SILVERBOX / "SNLS80mV.csv").resolve()
    if not path.is_file():
        message = f"the Silverbox data file {path} is missing"
        if os.environ.get("CI") == "true":
            pytest.fail(f"{message} (CI=true: the real-data tests must run)")
        pytest.skip(message)
    return path


def readme_python(start: str, end: str = "\n## ") -> str:
    """The first ```python block of the README between the markers `start` and
    `end` (by default the next section)."""
    import re

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    section = readme.split(start, 1)[1].split(end, 1)[0]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


#: The modules whose public names the API reference renders (tests/test_docs.py).
PUBLIC_MODULES = (
    "jaxcmsd",
    "jaxcmsd.systems",
    "jaxcmsd.io",
    "jaxcmsd.plot",
    "jaxcmsd.paper",
    "jaxcmsd.cli",
)


def public_names(module_name: str) -> list[str]:
    """A module's `__all__`, else its names without a leading underscore that are not
    modules."""
    import importlib
    import inspect

    module = importlib.import_module(module_name)
    names = getattr(module, "__all__", None)
    if names is None:
        names = [
            n
            for n in dir(module)
            if not n.startswith("_") and not inspect.ismodule(getattr(module, n))
        ]
    return sorted(names)


def cmsd_rhs_numpy(p, y, u):
    """Eq. (21) written out again in NumPy, from the paper, for cross-checking."""
    x1, v1, x2, v2 = y
    d = x1 - x2
    a1 = (
        -p["delta1"] * v1
        - p["k1"] * x1
        + p["mu1"] * x1**3
        - p["k2"] * d
        + p["mu2"] * d**3
        + u[0]
    ) / p["m1"]
    a2 = (
        -p["delta2"] * v2 - p["k2"] * (x2 - x1) + p["mu2"] * (x2 - x1) ** 3 + u[1]
    ) / p["m2"]
    return np.array([v1, a1, v2, a2])


def params_dict(params):
    return {
        k: float(getattr(params, k))
        for k in ("m1", "m2", "k1", "k2", "delta1", "delta2", "mu1", "mu2")
    }


def _dop853_interval(p, x, u, dt, rtol, atol):
    """One sample interval with the input `u` held, by SciPy DOP853."""
    sol = solve_ivp(
        lambda t, y: cmsd_rhs_numpy(p, y, u),
        (0.0, dt),
        x,
        method="DOP853",
        rtol=rtol,
        atol=atol,
    )
    return sol.y[:, -1]


def scipy_zoh(params, x0, u, dt, rtol=1e-11, atol=1e-13):
    """ZOH simulation with SciPy DOP853, one solve_ivp per sample interval."""
    p = params_dict(params)
    u = np.asarray(u, dtype=np.float64)
    xs = [np.asarray(x0, dtype=np.float64)]
    for k in range(u.shape[0]):
        xs.append(_dop853_interval(p, xs[-1], u[k], dt, rtol, atol))
    return np.array(xs)


def scipy_continuous(params, x0, u_fn, ts, rtol=1e-11, atol=1e-13):
    p = params_dict(params)
    sol = solve_ivp(
        lambda t, y: cmsd_rhs_numpy(p, y, u_fn(t)),
        (ts[0], ts[-1]),
        np.asarray(x0, dtype=np.float64),
        method="DOP853",
        t_eval=ts,
        rtol=rtol,
        atol=atol,
    )
    return sol.y.T


def scipy_closed_loop(params, gain_fn, x0, n_steps, dt, rtol=1e-11, atol=1e-13):
    """Sampled-data closed loop with SciPy DOP853: u_k = gain_fn(x_k) held over each
    interval. Returns states (N+1, 4) and inputs (N, 2)."""
    p = params_dict(params)
    xs, us = [np.asarray(x0, dtype=np.float64)], []
    for _ in range(n_steps):
        us.append(np.asarray(gain_fn(xs[-1]), dtype=np.float64))
        xs.append(_dop853_interval(p, xs[-1], us[-1], dt, rtol, atol))
    return np.array(xs), np.array(us)


def kron_power_numpy(x, i):
    out = np.ones(1)
    for _ in range(i):
        out = np.kron(out, x)
    return out


def scipy_closed_loop_rhs(rhs, gain_fn, x0, n_steps, dt, rtol=1e-11, atol=1e-13,
                          escape_radius=1e3):  # fmt: skip
    """The sampled-data closed loop of any NumPy right-hand side ``rhs(y, u)`` with
    SciPy DOP853: ``u_k = gain_fn(x_k)`` held over each interval. A run that leaves
    ``max |x| <= escape_radius`` stops there (the last row is then beyond it).
    Returns states (K+1, n) and inputs (K, m), K <= N."""

    def escape(t, y, u):
        return np.max(np.abs(y)) - escape_radius

    escape.terminal = True
    xs, us = [np.asarray(x0, dtype=np.float64)], []
    for _ in range(n_steps):
        u = np.asarray(gain_fn(xs[-1]), dtype=np.float64)
        sol = solve_ivp(
            lambda t, y, u: rhs(y, u), (0.0, dt), xs[-1], method="DOP853",
            rtol=rtol, atol=atol, events=escape, args=(u,),
        )  # fmt: skip
        us.append(u)
        xs.append(sol.y[:, -1])
        if sol.status == 1 or not np.all(np.isfinite(xs[-1])):
            break
    return np.array(xs), np.array(us)


def duffing_rhs_numpy(m, c, k, alpha):
    return lambda y, u: np.array(
        [y[1], (u[0] - c * y[1] - k * y[0] - alpha * y[0] ** 3) / m]
    )


def pendulum_rhs_numpy(m, length, g, b):
    return lambda y, u: np.array(
        [y[1], (u[0] - b * y[1] - m * g * length * np.sin(y[0])) / (m * length**2)]
    )


def chain_rhs_numpy(masses, k, mu, d, forced=None):
    """N masses in a line, spring j between mass j-1 (the wall for j = 0) and j,
    restoring force k e - mu e^3 on the extension e, written out mass by mass; input
    i is the force on mass forced[i] (default every mass)."""
    n = len(masses)
    forced = list(range(n)) if forced is None else list(forced)

    def rhs(y, u):
        force = np.zeros(n)
        for i, j in enumerate(forced):
            force[j] = u[i]
        x, v = y[0::2], y[1::2]
        out = np.zeros(2 * n)
        for j in range(n):
            e_left = x[j] - (x[j - 1] if j > 0 else 0.0)
            f = -(k[j] * e_left - mu[j] * e_left**3)
            if j + 1 < n:
                e_right = x[j + 1] - x[j]
                f += k[j + 1] * e_right - mu[j + 1] * e_right**3
            out[2 * j] = v[j]
            out[2 * j + 1] = (f - d[j] * v[j] + force[j]) / masses[j]
        return out

    return rhs
