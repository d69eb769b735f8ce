"""Benchmark: gray-box fit of the CMSD's eight parameters, jaxcmsd against SciPy.

The paper's experiment (`jaxcmsd.paper.paper_experiment`, its input and initial state,
Te = 0.01 s) shortened to `--samples` N (default 500) ZOH samples, float64, every
state measured, the initial state known (not fitted). Every fit starts from every
field of `CMSDParams` (m1, m2, k1, k2, delta1, delta2, mu1, mu2) 30 % above Table I
and fits all eight in log form (``p = p0 exp(z)``, z = 0 at the start) by simulation
error over the whole record (single shooting).

(a) One fit on the noise-free data:
    - SciPy: `scipy.optimize.least_squares` (`--scipy-method`, default "trf"; its
      default 2-point finite-difference Jacobian; ftol = xtol = gtol = `--scipy-tol`)
      over a SciPy simulation: `solve_ivp(DOP853, rtol=1e-10, atol=1e-12)` once per
      sample interval with the input held (zero-order hold), looped in Python;
    - jaxcmsd: `fit_parameters(guess, data, free=FIELDS, positive=FIELDS)` (default
      adaptive integrator, Dopri8 at rtol 1e-10, atol 1e-12, Levenberg-Marquardt
      with a forward-mode Jacobian); the first call (trace, compile, run) and the
      best of `--repeats` warm calls are timed separately.
    Reported: wall time, iterations and function / simulation evaluations, the final
    max relative parameter error against Table I, and the ratios SciPy / jaxcmsd
    (warm, and including the compile).
(b) `--batch` (default 64) noisy versions of the same experiment (noise std 0.01 on
    every state sample, a different key each), fitted by `jax.jit(jax.vmap(fit))` in
    one call (compile timed on its own), against SciPy fits in sequence. SciPy is
    timed on the first `--scipy-fits` K datasets (default 8) and its total for the
    batch is extrapolated linearly (labelled as such); the estimates of the two are
    compared on those K.

Target (the issue's): jaxcmsd at least 20x faster at equal or better accuracy; the
script prints whether each ratio meets it. Run:
`.venv/bin/python benchmarks/greybox.py [--samples N] [--scipy-fits K] [--json F]`.
"""

import argparse
import json
import os
import time
from types import SimpleNamespace

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from _machine import machine  # noqa: E402
from _scipy_cmsd import cmsd_rhs  # noqa: E402
from scipy.integrate import solve_ivp  # noqa: E402
from scipy.optimize import least_squares  # noqa: E402

import jaxcmsd as jc  # noqa: E402
from jaxcmsd.paper import PAPER_X0, paper_experiment  # noqa: E402

FIELDS = ("m1", "m2", "k1", "k2", "delta1", "delta2", "mu1", "mu2")
START_FACTOR = 1.3
NOISE_STD = 0.01
RTOL, ATOL = 1e-10, 1e-12
ESCAPE = 1e3  # jaxcmsd's escape radius: a run beyond it holds its state
TARGET = 20.0


# --- SciPy side --------------------------------------------------------------------


class ScipyCMSD:
    """The ZOH simulation of eq. (21) with SciPy and the residual of a fit in log
    parameters, counting the simulations of the record."""

    def __init__(self, x0, u, dt, p0):
        self.x0 = np.asarray(x0, float)
        self.u = np.asarray(u, float)
        self.dt = float(dt)
        self.p0 = np.asarray(p0, float)
        self.simulations = 0

    def simulate(self, values):
        p = SimpleNamespace(**dict(zip(FIELDS, (float(v) for v in values))))

        def rhs(t, y, uk):
            return cmsd_rhs(p, y, uk)

        self.simulations += 1
        n = self.u.shape[0]
        xs = np.empty((n + 1, 4))
        xs[0] = self.x0
        for k in range(n):
            sol = solve_ivp(
                rhs,
                (0.0, self.dt),
                xs[k],
                method="DOP853",
                rtol=RTOL,
                atol=ATOL,
                args=(self.u[k],),
            )
            end = sol.y[:, -1]
            if (
                not sol.success
                or not np.all(np.isfinite(end))
                or np.max(np.abs(end)) > ESCAPE
            ):
                xs[k + 1 :] = xs[k]  # held, as jaxcmsd does: a large finite residual
                break
            xs[k + 1] = end
        return xs

    def fit(self, states, method, tol):
        states = np.asarray(states, float)

        def residual(z):
            return (self.simulate(self.p0 * np.exp(z)) - states).ravel()

        self.simulations = 0
        t0 = time.perf_counter()
        res = least_squares(
            residual,
            np.zeros(len(FIELDS)),
            method=method,
            ftol=tol,
            xtol=tol,
            gtol=tol,
        )
        seconds = time.perf_counter() - t0
        return {
            "values": self.p0 * np.exp(res.x),
            "seconds": seconds,
            "nfev": int(res.nfev),
            "njev": None if res.njev is None else int(res.njev),
            "simulations": self.simulations,
            "status": int(res.status),
            "message": str(res.message),
            "cost": float(res.cost),
        }


# --- helpers -----------------------------------------------------------------------


def values_of(params):
    return np.array([float(getattr(params, f)) for f in FIELDS])


def max_rel_error(values, true):
    return float(np.max(np.abs(np.asarray(values) / true - 1)))


def fit_jax(guess, data, x0):
    return jc.fit_parameters(guess, data, free=FIELDS, positive=FIELDS, x0=x0)


def timed(fn):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn())
    return out, time.perf_counter() - t0


def verdict(ratio, accurate):
    ok = ratio >= TARGET and accurate
    return ("met" if ok else "NOT met"), ok


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=500)
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument(
        "--scipy-fits",
        type=int,
        default=8,
        help="SciPy fits timed for the batch (the rest extrapolated linearly)",
    )
    parser.add_argument("--scipy-method", choices=("trf", "lm"), default="trf")
    parser.add_argument("--scipy-tol", type=float, default=1e-10)
    parser.add_argument("--repeats", type=int, default=2, help="warm jaxcmsd runs")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-batch", action="store_true", help="skip part (b)")
    parser.add_argument("--json", help="write the measurements to this JSON file")
    args = parser.parse_args()
    wall0 = time.perf_counter()
    load_start = os.getloadavg()

    n = args.samples
    true = jc.CMSDParams.paper()
    true_v = values_of(true)
    guess = jc.replace_params(
        true, {f: START_FACTOR * getattr(true, f) for f in FIELDS}
    )
    guess_v = values_of(guess)
    data = paper_experiment(n_samples=n)
    x0 = np.asarray(PAPER_X0, float)
    sp = ScipyCMSD(x0, data.inputs, data.dt, guess_v)
    states = np.asarray(data.states)
    # How far SciPy's simulation is from the data (made by jaxcmsd's integrator) at
    # Table I: the floor of what a SciPy fit can reach on these data.
    model_gap = float(np.max(np.abs(sp.simulate(true_v) - states)))
    print(
        f"CMSD gray-box fit: paper experiment, N = {n} samples, 8 parameters from "
        f"{START_FACTOR:.1f} x Table I, float64; device {jax.devices()[0]}"
    )
    print(f"SciPy simulation at Table I vs the data: max |diff| {model_gap:.2e}")

    # (a) One noise-free fit.
    s1 = sp.fit(states, args.scipy_method, args.scipy_tol)
    s1_err = max_rel_error(s1["values"], true_v)
    fit, first_s = timed(lambda: fit_jax(guess, data, x0))
    warm = []
    for _ in range(args.repeats):
        fit, t = timed(lambda: fit_jax(guess, data, x0))
        warm.append(t)
    warm_s = min(warm)
    j1_err = max_rel_error(fit.values, true_v)
    j1_steps = int(fit.num_steps)
    j1_status = str(jc.status_name(fit.status))
    ratio_warm = s1["seconds"] / warm_s
    ratio_first = s1["seconds"] / first_s
    accurate1 = j1_err <= s1_err
    njev = "" if s1["njev"] is None else f", njev {s1['njev']}"
    print("\n(a) one fit, noise-free data")
    print(
        f"SciPy    least_squares({args.scipy_method}, FD Jacobian) + solve_ivp ZOH: "
        f"{s1['seconds']:.2f} s; nfev {s1['nfev']}{njev}, {s1['simulations']} "
        f"simulations of the record; max rel error {s1_err:.2e} ({s1['message']})"
    )
    print(
        f"jaxcmsd  fit_parameters (LM, Dopri8): warm {warm_s:.3f} s (best of "
        f"{args.repeats}), first call incl. compile {first_s:.2f} s; {j1_steps} "
        f"iterations; max rel error {j1_err:.2e}; {j1_status}"
    )
    s_iters = s1["njev"] if s1["njev"] is not None else None
    per_iter_s = None if not s_iters else s1["seconds"] / s_iters
    per_iter_j = warm_s / max(j1_steps, 1)
    if per_iter_s is not None:
        print(
            f"per iteration: SciPy {per_iter_s:.3f} s (one FD Jacobian: "
            f"{len(FIELDS) + 1} simulations), jaxcmsd {per_iter_j:.4f} s "
            f"({per_iter_s / per_iter_j:.1f}x); iterations {s_iters} vs {j1_steps}"
        )
    v_w, _ = verdict(ratio_warm, accurate1)
    v_f, _ = verdict(ratio_first, accurate1)
    acc = "equal or better" if accurate1 else "WORSE"
    print(
        f"ratio    SciPy / jaxcmsd: {ratio_warm:.1f}x warm, {ratio_first:.1f}x incl. "
        f"compile; accuracy {acc} ({j1_err:.1e} vs {s1_err:.1e})"
    )
    print(
        f"target   >= {TARGET:.0f}x at equal or better accuracy: warm {v_w}, "
        f"incl. compile {v_f}"
    )
    single = {
        "scipy": {
            "method": args.scipy_method,
            "tol": args.scipy_tol,
            "seconds": s1["seconds"],
            "nfev": s1["nfev"],
            "njev": s1["njev"],
            "simulations": s1["simulations"],
            "status": s1["status"],
            "message": s1["message"],
            "values": dict(zip(FIELDS, s1["values"].tolist())),
            "max_relative_error": s1_err,
        },
        "jaxcmsd": {
            "first_call_incl_compile_s": first_s,
            "warm_s": warm_s,
            "warm_runs_s": warm,
            "iterations": j1_steps,
            "status": j1_status,
            "values": dict(zip(FIELDS, np.asarray(fit.values).tolist())),
            "max_relative_error": j1_err,
        },
        "seconds_per_iteration": {"scipy": per_iter_s, "jaxcmsd": per_iter_j},
        "ratio_warm": ratio_warm,
        "ratio_incl_compile": ratio_first,
        "accuracy_equal_or_better": accurate1,
        "target_met_warm": ratio_warm >= TARGET and accurate1,
        "target_met_incl_compile": ratio_first >= TARGET and accurate1,
    }

    batch = None
    if not args.no_batch:
        B, K = args.batch, min(args.scipy_fits, args.batch)
        keys = jax.random.split(jax.random.key(args.seed), B)
        noise = jax.vmap(lambda k: NOISE_STD * jax.random.normal(k, data.states.shape))(
            keys
        )
        noisy = data.states[None] + noise
        # Everything but the noisy states is passed as an argument too (in_axes None),
        # not closed over: with the initial guess and x0 closed over (constants of
        # the XLA program) XLA compiled this about 10x slower on this machine
        # (210-230 s against 12-25 s); the inputs and dt alone closed over did not.
        b_args = (noisy, data.inputs, data.dt, guess, jnp.asarray(x0))

        def one(s, inputs, dt, guess, x0):
            return fit_jax(guess, jc.Dataset(s, inputs, dt), x0)

        batched = jax.jit(jax.vmap(one, in_axes=(0, None, None, None, None)))
        t0 = time.perf_counter()
        lowered = batched.lower(*b_args)
        b_lower = time.perf_counter() - t0
        t0 = time.perf_counter()
        compiled = lowered.compile()
        b_compile = time.perf_counter() - t0 + b_lower
        fits, b_run = timed(lambda: compiled(*b_args))
        b_vals = np.asarray(fits.values)
        b_steps = np.asarray(fits.num_steps)
        b_status = np.asarray(fits.status)
        b_se = np.sqrt(np.diagonal(np.asarray(fits.covariance), axis1=1, axis2=2))
        b_err = np.max(np.abs(b_vals / true_v - 1), axis=1)

        noisy_np = np.asarray(noisy)
        sfits = [
            sp.fit(noisy_np[i], args.scipy_method, args.scipy_tol) for i in range(K)
        ]
        s_secs = np.array([f["seconds"] for f in sfits])
        s_vals = np.array([f["values"] for f in sfits])
        s_err = np.max(np.abs(s_vals / true_v - 1), axis=1)
        s_total = float(s_secs.sum())
        s_batch = s_total / K * B
        extrapolated = K < B
        diff_rel = np.abs(b_vals[:K] - s_vals) / true_v
        diff_se = np.abs(b_vals[:K] - s_vals) / b_se[:K]
        b_ratio = s_batch / b_run
        b_ratio_c = s_batch / (b_run + b_compile)
        # Equal accuracy on noisy data: the two estimates are the same least-squares
        # minimum (they differ by far less than their standard errors), or jaxcmsd's
        # is closer to the truth on the datasets both fitted.
        accurate_b = bool(
            np.all(diff_se <= 0.01) or np.mean(b_err[:K]) <= np.mean(s_err)
        )
        label = (
            f"timed on {K} of {B}, EXTRAPOLATED linearly to {B}"
            if extrapolated
            else f"all {B} timed"
        )
        print(f"\n(b) {B} noisy datasets (noise std {NOISE_STD} on every state)")
        print(
            f"jaxcmsd  jit(vmap(fit_parameters)): {b_run:.2f} s for {B} fits "
            f"({b_run / B:.2f} s per fit), compile {b_compile:.2f} s (of which "
            f"tracing {b_lower:.2f} s); iterations mean {b_steps.mean():.1f}, max "
            f"{b_steps.max()}; {int(np.sum(b_status == jc.SUCCESS))}/{B} SUCCESS; "
            f"max rel error vs Table I: median {np.median(b_err):.2e}, max "
            f"{b_err.max():.2e}"
        )
        s_njev = [f["njev"] for f in sfits if f["njev"] is not None]
        s_it = f", njev mean {np.mean(s_njev):.1f}" if s_njev else ""
        print(
            f"SciPy    {K} sequential fits: {s_total:.1f} s ({s_secs.mean():.2f} s per "
            f"fit; nfev mean {np.mean([f['nfev'] for f in sfits]):.1f}{s_it}) -> "
            f"{s_batch:.1f} s for {B} ({label}); max rel error vs Table I: median "
            f"{np.median(s_err):.2e} (jaxcmsd on the same {K}: "
            f"{np.median(b_err[:K]):.2e})"
        )
        print(
            f"agree    on the {K} datasets both fitted: max |jaxcmsd - SciPy| "
            f"{diff_rel.max():.2e} relative to Table I, {diff_se.max():.2e} of "
            f"jaxcmsd's standard error"
        )
        print(
            f"ratio    SciPy ({'extrapolated' if extrapolated else 'measured'}) / "
            f"jaxcmsd: {b_ratio:.1f}x run, {b_ratio_c:.1f}x incl. compile"
        )
        vb, _ = verdict(b_ratio, accurate_b)
        vbc, _ = verdict(b_ratio_c, accurate_b)
        print(
            f"target   >= {TARGET:.0f}x at equal accuracy: run {vb}, "
            f"incl. compile {vbc}"
        )
        batch = {
            "datasets": B,
            "noise_std": NOISE_STD,
            "seed": args.seed,
            "jaxcmsd": {
                "compile_s": b_compile,
                "trace_lower_s": b_lower,
                "run_s": b_run,
                "iterations_mean": float(b_steps.mean()),
                "iterations_max": int(b_steps.max()),
                "success": int(np.sum(b_status == jc.SUCCESS)),
                "statuses": sorted(set(str(s) for s in jc.status_name(b_status))),
                "max_relative_error_median": float(np.median(b_err)),
                "max_relative_error_max": float(b_err.max()),
            },
            "scipy": {
                "fits_timed": K,
                "extrapolated": extrapolated,
                "timed_s": s_total,
                "per_fit_s": s_secs.tolist(),
                "batch_s_extrapolated" if extrapolated else "batch_s": s_batch,
                "nfev": [f["nfev"] for f in sfits],
                "njev": [f["njev"] for f in sfits],
                "simulations": [f["simulations"] for f in sfits],
                "statuses": [f["status"] for f in sfits],
                "max_relative_error_median": float(np.median(s_err)),
                "max_relative_error_max": float(s_err.max()),
            },
            "max_abs_difference_relative_to_true": float(diff_rel.max()),
            "max_abs_difference_over_stderr": float(diff_se.max()),
            "ratio_run": b_ratio,
            "ratio_incl_compile": b_ratio_c,
            "ratio_scipy_side": "extrapolated" if extrapolated else "measured",
            "accuracy_equal": accurate_b,
            "target_met_run": b_ratio >= TARGET and accurate_b,
            "target_met_incl_compile": b_ratio_c >= TARGET and accurate_b,
        }

    wall = time.perf_counter() - wall0
    print(f"\nwall {wall:.0f} s; load average at start {load_start[0]:.2f}")
    result = {
        "benchmark": "greybox",
        "n_samples": n,
        "dt": float(data.dt),
        "fields": list(FIELDS),
        "start": f"{START_FACTOR} x Table I",
        "true": dict(zip(FIELDS, true_v.tolist())),
        "x0": x0.tolist(),
        "tolerances": {"rtol": RTOL, "atol": ATOL},
        "scipy_simulation_gap_at_true": model_gap,
        "target_ratio": TARGET,
        "single": single,
        "batch": batch,
        "wall_s": wall,
        "machine": machine(load_start),
    }
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)
            f.write("\n")


if __name__ == "__main__":
    main()
