"""Benchmark: one Q/R tuning step, and sweep throughput against the device count.

(a) One tuning step: the value and gradient, with respect to diagonal log-weights, of
    the settling objective of 256 initial states (uniform in +-2 m at rest) x 10 s
    (1000 samples) on the true plant (Table III convention), through the design
    ``K1 + K2`` (DLQR on the paper's structure identified from a multisine, eq. (20)),
    saturated at 5 N. `Integrator.fixed_step()` (Tsit5, one step per sample interval:
    the fast form for sweeps and tuning) against the default `Integrator()` (adaptive
    Dopri8, rtol 1e-10), measured in the same run, with the difference of their values.
    The full `tune_qr` iteration (step, held-out evaluation of 1024 states, update)
    is timed too. Target: one step <= 1 s on a 2-core machine.
(b) Sweep throughput: `jaxcmsd.sweep` of `--sweep-states` initial states x 10 s on
    the true plant with the tuned-size design, in subprocesses with
    ``XLA_FLAGS=--xla_force_host_platform_device_count=D`` for D = 1, 2, 4 (fake CPU
    devices: they share this machine's cores, so expect gains only up to the core
    count); runs per second and the ratio to D = 1.
Run: `.venv/bin/python benchmarks/tuning.py [--json out.json]`.
"""

import argparse
import json
import os
import subprocess
import sys
import textwrap
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import optax  # noqa: E402

import jaxcmsd as jc  # noqa: E402
from jaxcmsd import paper  # noqa: E402

N_STEPS = 1000


def best_of(fn, repeats):
    out = jax.block_until_ready(fn())  # compile and warm up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return min(times), out


def _design():
    plant = jc.CMSDParams.paper("table3")
    u = jc.multisine(
        jax.random.key(0), 3000, paper.TE, n_tones=39, f_max=3.0, amplitude=0.5
    )
    data = jc.run_experiment(plant, jnp.asarray(paper.PAPER_X0), u, paper.TE)
    model, _ = jc.identify(data, jc.Structure.paper())
    return plant, jc.LQRDesign(model, degree=2, u_max=5.0)


def tuning_step(n_states, repeats):
    plant, design = _design()
    train = jc.Scenarios(jc.sample_initial_states(jax.random.key(1), n_states), plant)
    objective = jc.settling_cost(paper.TE)
    w = jc.DiagonalWeights.paper()

    def step(integrator, memory=False):
        def loss(w):
            ctrl, _ = design.from_weights(w)
            runs = jc.closed_loop_runs(
                ctrl, train, N_STEPS, dt=paper.TE, integrator=integrator
            )
            return objective(runs)

        f = jax.jit(jax.value_and_grad(loss))
        t0 = time.perf_counter()
        jax.block_until_ready(f(w))
        compile_s = time.perf_counter() - t0
        best, (value, _) = best_of(lambda: f(w), repeats)
        if not memory:
            return best, compile_s, float(value)
        # XLA's temporary buffers of the compiled value and gradient (one more
        # compile, outside the timings).
        temp = f.lower(w).compile().memory_analysis().temp_size_in_bytes
        return best, compile_s, float(value), temp / 2**20

    fast, fast_compile, fast_value, fast_mb = step(jc.Integrator.fixed_step(), True)
    # The same fixed step by diffrax's own `Tsit5.step` (its stage loop).
    looped, looped_compile, looped_value, looped_mb = step(
        jc.Integrator.fixed_step(unroll_stages=False), True
    )
    # The default integrator: adaptive Dopri8 (rtol 1e-10, atol 1e-12 in float64).
    slow, slow_compile, slow_value = step(jc.Integrator())
    # A whole tune_qr iteration, held-out evaluation included.
    test = jc.Scenarios(jc.sample_initial_states(jax.random.key(2), 1024), plant)
    kw = dict(
        n_steps=N_STEPS,
        dt=paper.TE,
        progress=False,
        integrator=jc.Integrator.fixed_step(),
    )
    opt = optax.adam(0.1)
    jc.tune_qr(design, objective, w, opt, train, test, iterations=1, **kw)  # compile
    t0 = time.perf_counter()
    jc.tune_qr(design, objective, w, opt, train, test, iterations=4, **kw)
    per_iteration = (time.perf_counter() - t0) / 5  # 5 iterates visited
    return {
        "states": n_states,
        "horizon_steps": N_STEPS,
        "step_s_fixed_tsit5": fast,
        "compile_s_fixed_tsit5": fast_compile,
        "step_s_adaptive_dopri8": slow,
        "compile_s_adaptive_dopri8": slow_compile,
        "speedup_vs_adaptive": slow / fast,
        "step_s_fixed_tsit5_diffrax_step": looped,
        "compile_s_fixed_tsit5_diffrax_step": looped_compile,
        "speedup_vs_diffrax_step": looped / fast,
        "temp_mb_fixed_tsit5": fast_mb,
        "temp_mb_fixed_tsit5_diffrax_step": looped_mb,
        "relative_value_difference_to_diffrax_step": abs(fast_value - looped_value)
        / abs(looped_value),
        "relative_value_difference": abs(fast_value - slow_value) / abs(slow_value),
        "tune_qr_iteration_s_with_1024_held_out": per_iteration,
    }


_SWEEP = textwrap.dedent(
    """
    import json, sys, time, jax
    jax.config.update("jax_enable_x64", True)
    sys.path.insert(0, "benchmarks")
    from tuning import _design, N_STEPS
    import jaxcmsd as jc
    from jaxcmsd import paper
    n = int(sys.argv[1])
    plant, design = _design()
    ctrl = design(*jc.DiagonalWeights.paper().matrices())
    sc = jc.Scenarios(jc.sample_initial_states(jax.random.key(3), n), plant)
    fixed = jc.Integrator.fixed_step()
    run = lambda: jc.sweep(  # noqa: E731
        ctrl, sc, N_STEPS, dt=paper.TE, chunk_size=256, integrator=fixed
    ).cost
    jax.block_until_ready(run())
    best = float("inf")
    for _ in range(2):
        t0 = time.perf_counter(); jax.block_until_ready(run())
        best = min(best, time.perf_counter() - t0)
    print(json.dumps({"devices": len(jax.devices()), "seconds": best}))
    """
)


def sweep_throughput(n_states, device_counts):
    rows = []
    for d in device_counts:
        env = dict(os.environ)
        env["XLA_FLAGS"] = (
            env.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={d}"
        )
        env["JAX_PLATFORMS"] = "cpu"
        out = subprocess.run(
            [sys.executable, "-c", _SWEEP, str(n_states)],
            env=env, capture_output=True, text=True, check=True,
        )  # fmt: skip
        row = json.loads(out.stdout.strip().splitlines()[-1])
        row["runs_per_s"] = n_states / row["seconds"]
        rows.append(row)
    for row in rows:
        row["ratio_to_1_device"] = row["runs_per_s"] / rows[0]["runs_per_s"]
    return rows


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--states", type=int, default=256)
    parser.add_argument("--sweep-states", type=int, default=4096)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json")
    args = parser.parse_args()
    print(f"backend: {jax.default_backend()}, {os.cpu_count()} CPU cores")
    a = tuning_step(args.states, args.repeats)
    print(
        f"(a) tuning step, {a['states']} states x {N_STEPS} steps, value + gradient:"
        f"\n    fixed-step Tsit5 {a['step_s_fixed_tsit5']:.3f} s "
        f"(compile {a['compile_s_fixed_tsit5']:.1f} s); adaptive Dopri8 "
        f"{a['step_s_adaptive_dopri8']:.3f} s (compile "
        f"{a['compile_s_adaptive_dopri8']:.1f} s): {a['speedup_vs_adaptive']:.1f}x; "
        f"values differ by {a['relative_value_difference']:.1e} relative"
        f"\n    the fixed step by diffrax's Tsit5.step (unroll_stages=False) "
        f"{a['step_s_fixed_tsit5_diffrax_step']:.3f} s (compile "
        f"{a['compile_s_fixed_tsit5_diffrax_step']:.1f} s): unrolled stages "
        f"{a['speedup_vs_diffrax_step']:.2f}x faster, values differ by "
        f"{a['relative_value_difference_to_diffrax_step']:.1e}; XLA temporary "
        f"buffers {a['temp_mb_fixed_tsit5']:.1f} MB unrolled, "
        f"{a['temp_mb_fixed_tsit5_diffrax_step']:.1f} MB diffrax's step"
        f"\n    one tune_qr iteration incl. 1024 held-out states: "
        f"{a['tune_qr_iteration_s_with_1024_held_out']:.3f} s   (target: step <= 1 s)"
    )
    b = sweep_throughput(args.sweep_states, (1, 2, 4))
    print(f"(b) sweep of {args.sweep_states} states x {N_STEPS} steps, true plant:")
    for row in b:
        print(
            f"    {row['devices']} device(s): {row['seconds']:.2f} s, "
            f"{row['runs_per_s']:.0f} runs/s, {row['ratio_to_1_device']:.2f}x"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"tuning_step": a, "sweep": b}, f, indent=2)


if __name__ == "__main__":
    main()
