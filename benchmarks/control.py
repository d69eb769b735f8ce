"""Benchmark: DARE, closed-loop Monte-Carlo on the model, and on the true plant.

(a) DARE: 1024 random stabilizable 4x2 problems, `jax.jit(jax.vmap(solve_dare))`
    against a loop of `scipy.linalg.solve_discrete_are`. Target >= 20x.
(b) Closed-loop Monte-Carlo on the paper-structure model (degree 2 with B1,
    identified on a multisine; the printed K1 + our K2, unsaturated): `--states`
    initial states (default 10^5) x 3000 steps, the cost and status of every run.
    Formulations:
    - `vmap(rollout_model)`: the generic batch-major `lax.scan` (controller, then
      the model's Kronecker products), run on `--vmap-states` states and scaled;
    - `PolynomialClosedLoop.rollout_batch`: the closed loop as one polynomial map
      on unique monomials, state-major, chunked, fused;
    - NumPy, vectorized over the batch, the same arithmetic as the fused form
      (state-major features, then ``C @ F`` by BLAS), timed on `--numpy-steps`
      steps and scaled to 3000.
    GFLOP/s count the multiplies and adds each formulation executes per state and
    step (printed), as a fraction of a float64 2048x2048 matrix product measured in
    the same run. Targets: >= 20 % of the matmul, >= 5x NumPy.
(c) True-plant sampled-data closed loop (printed K1, Table III convention), 1024
    initial states x 30 s, `jax.jit(jax.vmap(rollout_plant))` against a loop of
    SciPy `solve_ivp(DOP853)` per sample interval at the same tolerances, timed on
    `--scipy-runs` trajectories and scaled; jaxcmsd as one vmapped batch and as
    `lax.map(..., batch_size=256)` (chunks of vmapped runs: an adaptive solver under
    vmap steps as often as its hardest member needs), the faster counting. Target
    >= 50x.
Run: `.venv/bin/python benchmarks/control.py [--json out.json]`.
"""

import argparse
import json
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import scipy.linalg  # noqa: E402
from _scipy_cmsd import cmsd_rhs  # noqa: E402
from scipy.integrate import solve_ivp  # noqa: E402

import jaxcmsd as jc  # noqa: E402
from jaxcmsd import paper  # noqa: E402

RTOL, ATOL = 1e-10, 1e-12


def timed(fn, repeats=1):
    jax.block_until_ready(fn())  # compile and warm up
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t0)
    return best


def matmul_gflops():
    m = jax.random.normal(jax.random.key(1), (2048, 2048))
    mm = jax.jit(lambda a: a @ a)
    return 2 * 2048**3 / timed(lambda: mm(m), 5) / 1e9


def bench_dare(n_problems):
    rng = np.random.default_rng(0)
    a = rng.normal(size=(n_problems, 4, 4)) / 2.0
    b = rng.normal(size=(n_problems, 4, 2))
    q = np.broadcast_to(np.eye(4), (n_problems, 4, 4))
    r = np.broadcast_to(np.eye(2), (n_problems, 2, 2))
    f = jax.jit(jax.vmap(jc.solve_dare))
    args = tuple(jnp.asarray(v) for v in (a, b, q, r))
    t0 = time.perf_counter()
    x = jax.block_until_ready(f(*args))
    compile_s = time.perf_counter() - t0
    jax_s = timed(lambda: f(*args), 5)
    t0 = time.perf_counter()
    ref = np.stack(
        [scipy.linalg.solve_discrete_are(a[i], b[i], q[i], r[i]) for i in range(len(a))]
    )
    scipy_s = time.perf_counter() - t0
    rel = np.linalg.norm(np.asarray(x) - ref, axis=(1, 2)) / np.linalg.norm(
        ref, axis=(1, 2)
    )
    return {
        "problems": n_problems,
        "jax_s": jax_s,
        "jax_compile_s": compile_s,
        "scipy_s": scipy_s,
        "ratio": scipy_s / jax_s,
        "max_relative_error": float(rel.max()),
    }


def _paper_design():
    """The paper's structure identified on a multisine (Table III convention), with
    the printed K1 and our K2: the design `jaxcmsd reproduce` reports as stabilising
    the true plant."""
    model = paper.multisine_models(3000, jnp.float64).paper_structure
    gains = jc.kronecker_gains(model, jnp.asarray(paper.K1), 2)
    return model, gains


def _numpy_closed_loop(loop, x0s, n_steps):
    """The fused form's arithmetic in NumPy: state-major features, BLAS products."""
    c = np.asarray(loop.state_coefficients)
    k = np.asarray(loop.input_coefficients)
    n = c.shape[0]
    monos = [jc.monomials(n, p) for p in range(2, loop.degree + 1)]
    x = np.array(x0s.T)
    cost = np.zeros(x.shape[1])
    alive = np.ones(x.shape[1], bool)
    feats = np.empty((c.shape[1], x.shape[1]))
    for _ in range(n_steps):
        feats[:n] = x
        values = {(i,): x[i] for i in range(n)}
        row = n
        for group in monos:
            for mono in group:
                v = values[mono[:-1]] * x[mono[-1]]
                values[mono] = v
                feats[row] = v
                row += 1
        y = c @ feats
        u = k @ feats[: k.shape[1]]
        u[:, ~alive] = 0.0
        cost += np.einsum("ib,ib->b", x, x) + 0.01 * np.einsum("ib,ib->b", u, u)
        big = np.abs(y).max(axis=0)
        alive &= np.isfinite(big) & (big <= 1e6)
        x = np.where(alive, y, x)
    return x.T, cost


def bench_monte_carlo(n_states, n_vmap, numpy_steps, chunk, peak):
    model, gains = _paper_design()
    loop = jc.PolynomialClosedLoop.from_design(model, gains)
    n_steps = 3000
    key = jax.random.key(2)
    x0s = jax.random.uniform(key, (n_states, 4), minval=-0.5, maxval=0.5)
    n, f_all = 4, loop.state_coefficients.shape[1]
    f_in = loop.input_coefficients.shape[1]
    # Multiplies and adds per state and step.
    fused_flops = (
        (f_all - n)  # one product per monomial of degree >= 2
        + n * (2 * f_all - 1)  # the state map
        + 2 * (2 * f_in - 1)  # the input
        + (3 * 16 - 1)
        + (3 * 4 - 1)
        + 2  # x^T Q x + u^T R u, accumulated
    )
    generic_flops = (
        16  # X^[2] for the controller
        + 2 * (2 * 4 + 2 * 16)  # K1 X + K2 X^[2]
        + 16
        + 2 * 4 * (4 + 16)
        + 2 * 4 * 2  # A1 X + A2 X^[2] + B0 U
        + 8
        + 2 * 4 * 8  # (U (x) X) and B1 times it
        + 2 * (4 * 4)
        + 2 * (2 * 2)
        + 2  # cost (einsum with Q and R)
    )

    fused = jax.jit(lambda x: loop.rollout_batch(x, n_steps, chunk_size=chunk))
    fused_s = timed(lambda: fused(x0s))
    out = fused(x0s)

    controller = jc.PolynomialController(gains)
    generic = jax.jit(
        jax.vmap(
            lambda x0: (lambda r: (r.cost, r.status, r.states[-1]))(
                jc.rollout_model(model, controller, x0, n_steps)
            )
        )
    )
    sub = x0s[:n_vmap]
    generic_s = timed(lambda: generic(sub)) * n_states / n_vmap
    g_cost, g_status, _ = generic(sub)
    agree = float(
        np.max(np.abs(np.asarray(g_cost) - np.asarray(out.cost[:n_vmap])))
        / np.max(np.abs(np.asarray(g_cost)))
    )

    t0 = time.perf_counter()
    _numpy_closed_loop(loop, np.asarray(x0s), numpy_steps)
    numpy_s = (time.perf_counter() - t0) * n_steps / numpy_steps

    updates = n_states * n_steps
    return {
        "states": n_states,
        "steps": n_steps,
        "statuses": {
            str(jc.status_name(int(c))): int((np.asarray(out.status) == c).sum())
            for c in np.unique(np.asarray(out.status))
        },
        "fused_s": fused_s,
        "fused_flops_per_state_step": fused_flops,
        "fused_gflops": fused_flops * updates / fused_s / 1e9,
        "fused_fraction_of_matmul": fused_flops * updates / fused_s / 1e9 / peak,
        "rollouts_per_s": n_states / fused_s,
        "vmap_rollout_model_s": generic_s,
        "vmap_states_timed": n_vmap,
        "generic_flops_per_state_step": generic_flops,
        "vmap_gflops": generic_flops * updates / generic_s / 1e9,
        "vmap_fraction_of_matmul": generic_flops * updates / generic_s / 1e9 / peak,
        "numpy_s": numpy_s,
        "numpy_steps_timed": numpy_steps,
        "ratio_vs_numpy": numpy_s / fused_s,
        "max_relative_cost_difference_fused_vs_vmap": agree,
    }


def _scipy_loop(params, k, x0, n_steps, dt):
    p = params

    def rhs(t, y, u):
        return cmsd_rhs(p, y, u)

    x = np.asarray(x0, float)
    for _ in range(n_steps):
        u = -k @ x
        sol = solve_ivp(
            rhs, (0.0, dt), x, method="DOP853", rtol=RTOL, atol=ATOL, args=(u,)
        )
        x = sol.y[:, -1]
    return x


def bench_plant(n_states, scipy_runs, chunk=256):
    params = jc.CMSDParams.paper("table3")
    k = np.asarray(paper.K1)
    rng = np.random.default_rng(3)
    x0s = np.zeros((n_states, 4))
    x0s[:, [0, 2]] = rng.uniform(-2, 2, size=(n_states, 2))
    ctrl = jc.LinearController(k)

    def one(x0):
        out = jc.rollout_plant(params, ctrl, x0, 3000, paper.TE, rtol=RTOL, atol=ATOL)
        return out.states[-1], out.status

    f = jax.jit(jax.vmap(one))
    chunked = jax.jit(lambda x: jax.lax.map(one, x, batch_size=chunk))
    x0j = jnp.asarray(x0s)
    t0 = time.perf_counter()
    final, status = jax.block_until_ready(f(x0j))
    compile_s = time.perf_counter() - t0
    vmap_s = timed(lambda: f(x0j))
    chunked_s = timed(lambda: chunked(x0j))
    jax_s = min(vmap_s, chunked_s)
    p = jax.tree.map(float, params)
    t0 = time.perf_counter()
    ref = [_scipy_loop(p, k, x0s[i], 3000, paper.TE) for i in range(scipy_runs)]
    per_traj = (time.perf_counter() - t0) / scipy_runs
    err = max(np.abs(np.asarray(final[i]) - ref[i]).max() for i in range(scipy_runs))
    return {
        "states": n_states,
        "jax_s": jax_s,
        "vmap_s": vmap_s,
        f"lax_map_batch_{chunk}_s": chunked_s,
        "jax_first_call_s": compile_s,
        "scipy_s_per_trajectory": per_traj,
        "scipy_runs_timed": scipy_runs,
        "ratio": per_traj * n_states / jax_s,
        "max_abs_final_state_difference": float(err),
        "statuses": {
            str(jc.status_name(int(c))): int((np.asarray(status) == c).sum())
            for c in np.unique(np.asarray(status))
        },
    }


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--problems", type=int, default=1024)
    parser.add_argument("--states", type=int, default=100_000)
    parser.add_argument("--vmap-states", type=int, default=10_000)
    parser.add_argument("--numpy-steps", type=int, default=300)
    parser.add_argument("--chunk", type=int, default=4096)
    parser.add_argument("--plant-states", type=int, default=1024)
    parser.add_argument("--scipy-runs", type=int, default=4)
    parser.add_argument("--only", choices=("dare", "mc", "plant"))
    parser.add_argument("--json")
    args = parser.parse_args()

    result = {"benchmark": "control", "device": str(jax.devices()[0])}
    peak = matmul_gflops()
    result["matmul_gflops"] = peak
    if args.only in (None, "dare"):
        d = bench_dare(args.problems)
        result["dare"] = d
        print(
            f"(a) DARE x{d['problems']}: jax {d['jax_s'] * 1e3:.1f} ms (compile "
            f"{d['jax_compile_s']:.1f} s), SciPy loop {d['scipy_s'] * 1e3:.0f} ms -> "
            f"{d['ratio']:.0f}x (target >= 20x); max rel. error "
            f"{d['max_relative_error']:.1e}"
        )
    if args.only in (None, "mc"):
        mc = bench_monte_carlo(
            args.states, args.vmap_states, args.numpy_steps, args.chunk, peak
        )
        result["monte_carlo"] = mc
        print(
            f"(b) {mc['states']} states x {mc['steps']} steps on the model "
            f"(float64 matmul {peak:.1f} GFLOP/s); statuses {mc['statuses']}"
        )
        print(
            f"    PolynomialClosedLoop.rollout_batch: {mc['fused_s']:.2f} s, "
            f"{mc['rollouts_per_s']:.3g} rollouts/s, {mc['fused_gflops']:.1f} GFLOP/s"
            f" ({mc['fused_flops_per_state_step']} flops/state/step) = "
            f"{100 * mc['fused_fraction_of_matmul']:.1f} % of matmul (target >= 20 %)"
        )
        print(
            f"    vmap(rollout_model): {mc['vmap_rollout_model_s']:.2f} s (timed on "
            f"{mc['vmap_states_timed']}, scaled), {mc['vmap_gflops']:.1f} GFLOP/s "
            f"({mc['generic_flops_per_state_step']} flops/state/step) = "
            f"{100 * mc['vmap_fraction_of_matmul']:.1f} % of matmul"
        )
        print(
            f"    NumPy, same arithmetic as the fused form: {mc['numpy_s']:.1f} s "
            f"(timed on {mc['numpy_steps_timed']} steps, scaled) -> "
            f"{mc['ratio_vs_numpy']:.1f}x (target >= 5x); fused vs vmap cost "
            f"agree to {mc['max_relative_cost_difference_fused_vs_vmap']:.1e}"
        )
    if args.only in (None, "plant"):
        pl = bench_plant(args.plant_states, args.scipy_runs)
        result["plant"] = pl
        print(
            f"(c) true plant, {pl['states']} states x 30 s: vmap {pl['vmap_s']:.2f} s,"
            f" lax.map(batch_size=256) {pl['lax_map_batch_256_s']:.2f} s (first call "
            f"{pl['jax_first_call_s']:.1f} s); SciPy "
            f"{pl['scipy_s_per_trajectory']:.2f} s per trajectory (timed on "
            f"{pl['scipy_runs_timed']}) -> {pl['ratio']:.0f}x (target >= 50x); max "
            f"|diff| {pl['max_abs_final_state_difference']:.1e}; {pl['statuses']}"
        )
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(result, fh, indent=2)


if __name__ == "__main__":
    main()
