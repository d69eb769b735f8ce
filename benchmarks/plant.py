"""Benchmark: batched diffrax simulation of the CMSD against a loop of SciPy.

256 trajectories of the paper's experiment (N = 3000 ZOH samples, Te = 0.01 s,
paper input) from random initial states, float64, at the same tolerances
(rtol = 1e-10, atol = 1e-12) for both:

- jaxcmsd: `jax.jit(jax.vmap(simulate_plant))`, compile time reported separately;
- SciPy: `solve_ivp(DOP853)` over each sample interval, looped in Python (the way one
  writes a ZOH simulation with SciPy). SciPy is timed on `--scipy-runs` of the 256
  initial states (default 16: the full 256 take minutes) and its time per trajectory
  is scaled to the batch; both are measured in this run.

Prints the ratio (SciPy time per batch / jaxcmsd time per batch). Target: >= 50x.
Run: `.venv/bin/python benchmarks/plant.py [--json out.json]`.
"""

import argparse
import json
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
from _scipy_cmsd import cmsd_rhs  # noqa: E402
from scipy.integrate import solve_ivp  # noqa: E402

import jaxcmsd as jc  # noqa: E402

RTOL, ATOL = 1e-10, 1e-12


def scipy_zoh(p, x0, u, dt):
    def rhs(t, y, uk):
        return cmsd_rhs(p, y, uk)

    xs = [np.asarray(x0)]
    for k in range(u.shape[0]):
        sol = solve_ivp(
            rhs, (0.0, dt), xs[-1], method="DOP853", rtol=RTOL, atol=ATOL, args=(u[k],)
        )
        xs.append(sol.y[:, -1])
    return np.array(xs)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--scipy-runs", type=int, default=16)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", help="write the measurements to this JSON file")
    args = parser.parse_args()

    params = jc.CMSDParams()
    dt, n = 0.01, 3000
    u = jc.paper_input(n, dt)
    key = jax.random.key(0)
    x0s = jax.random.uniform(key, (args.batch, 4), minval=-0.3, maxval=0.3)

    def one(x0):
        return jc.simulate_plant(
            params, x0, u, dt, rtol=RTOL, atol=ATOL, return_status=True
        )

    batched = jax.jit(jax.vmap(one))
    t0 = time.perf_counter()
    compiled = batched.lower(x0s).compile()
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        states, status = jax.block_until_ready(compiled(x0s))
        times.append(time.perf_counter() - t0)
    jax_s = min(times)
    # Random states near the origin stay inside the softening springs' wells.
    assert np.all(np.asarray(status) == jc.SUCCESS), "some benchmark runs escaped"

    u_np = np.asarray(u)
    t0 = time.perf_counter()
    ref = [
        scipy_zoh(params, np.asarray(x0s[i]), u_np, dt) for i in range(args.scipy_runs)
    ]
    scipy_per_traj = (time.perf_counter() - t0) / args.scipy_runs
    scipy_s = scipy_per_traj * args.batch
    err = max(np.max(np.abs(np.asarray(states[i]) - ref[i])) for i in range(len(ref)))

    result = {
        "benchmark": "plant",
        "batch": args.batch,
        "n_samples": n,
        "jaxcmsd_compile_s": round(compile_s, 3),
        "jaxcmsd_run_s": round(jax_s, 4),
        "scipy_s_per_trajectory": round(scipy_per_traj, 4),
        "scipy_runs_timed": args.scipy_runs,
        "scipy_s_for_batch": round(scipy_s, 2),
        "ratio": round(scipy_s / jax_s, 1),
        "target_ratio": 50,
        "max_abs_difference": float(err),
        "device": str(jax.devices()[0]),
    }
    print(
        f"jaxcmsd  vmap+jit, {args.batch} trajectories: {jax_s:.3f} s "
        f"(best of {args.repeats}); compile {compile_s:.2f} s"
    )
    print(
        f"SciPy    DOP853 loop: {scipy_per_traj:.3f} s per trajectory "
        f"(timed on {args.scipy_runs}) -> {scipy_s:.1f} s for {args.batch}"
    )
    print(f"ratio    {result['ratio']}x (target >= 50x); max |diff| {err:.2e}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)


if __name__ == "__main__":
    main()
