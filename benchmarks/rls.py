"""Benchmark: compiled RLS against NumPy and padasip, and batched throughput.

(a) The paper-size problem: 3000 samples x 19 parameters x 4 outputs (the paper's
    structure on the paper's experiment), float64.
    - jaxcmsd: `jax.jit(rls)` (information form; by default all samples absorbed
      as one exact block, i.e. one product ``Psi^T [Psi, Y]``, then one Cholesky
      solve; `--block B` runs a `lax.scan` over blocks of B samples instead);
    - NumPy: eq. (7) sample by sample (covariance form, the cheapest per-sample
      arithmetic: two matrix-vector products and two rank-1 updates); also the same
      information-form arithmetic per sample, for reference;
    - padasip `FilterRLS` (mu = 1, one filter per output), if padasip is installed.
    Ratios are NumPy time / jaxcmsd time. Target: >= 100x eq. (7) in NumPy.
(b) 1024 datasets of that size, in two formulations: `jax.vmap(rls)`, and
    `lax.map(rls, batch_size=16)` (vmap inside chunks of 16 datasets, chunks in
    sequence: each chunk's data stay in cache between the products that read them).
    Sample-updates per second and the achieved GFLOP/s as a fraction of the GFLOP/s
    of a float64 2048x2048 matrix product measured in the same run. Flops counted:
    the products as executed, 2Np(p+q) per dataset for ``Psi^T [Psi, Y]``, plus
    p^3/3 + 2p^2 q per Cholesky solve (one per segment; the covariance P is not
    asked for); also printed is the stricter count that credits only what a
    symmetric rank-k update needs for the Gram matrix, Np(p+1) + 2Npq. Target: >= 10 %.
Run: `.venv/bin/python benchmarks/rls.py [--json out.json]`.
"""

import argparse
import json
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp
import numpy as np

import jaxcmsd as jc


def best_of(fn, repeats):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return min(times)


def numpy_eq7(x, y, p0=1e6):
    n, p = x.shape
    P, th = p0 * np.eye(p), np.zeros((p, y.shape[1]))
    for k in range(n):
        psi = x[k]
        g = P @ psi
        kk = g / (1.0 + psi @ g)
        th += np.outer(kk, y[k] - psi @ th)
        P -= np.outer(kk, g)
    return th


def numpy_information(x, y, p0=1e6):
    n, p = x.shape
    r, th = np.eye(p) / p0, np.zeros((p, y.shape[1]))
    for k in range(n):
        psi = x[k]
        r += np.outer(psi, psi)
        c = np.linalg.cholesky(r)
        rhs = np.outer(psi, y[k] - psi @ th)
        th += np.linalg.solve(c.T, np.linalg.solve(c, rhs))
    return th


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=1024)
    parser.add_argument("--block", type=int, default=None)
    parser.add_argument("--chunk", type=int, default=16)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--json")
    args = parser.parse_args()

    data = jc.paper_experiment(convention="table3")
    structure = jc.Structure.paper()
    x = structure.regressors(data.states, data.inputs)
    y = data.states[1:]
    n, p = x.shape
    q = y.shape[1]
    xn, yn = np.asarray(x), np.asarray(y)

    f = jax.jit(lambda a, b: jc.rls(a, b, block_size=args.block).theta)
    t0 = time.perf_counter()
    theta = jax.block_until_ready(f(x, y))
    compile_s = time.perf_counter() - t0
    jax_s = best_of(lambda: f(x, y), args.repeats)
    np7_s = best_of(lambda: numpy_eq7(xn, yn), 3)
    npinf_s = best_of(lambda: numpy_information(xn, yn), 1)
    err = float(np.max(np.abs(numpy_eq7(xn, yn) - np.asarray(theta))))
    result = {
        "benchmark": "rls",
        "problem": f"{n} samples x {p} parameters x {q} outputs",
        "block_size": args.block,
        "jaxcmsd_s": jax_s,
        "jaxcmsd_compile_s": compile_s,
        "numpy_eq7_s": np7_s,
        "numpy_information_s": npinf_s,
        "ratio_vs_numpy_eq7": np7_s / jax_s,
        "ratio_vs_numpy_information": npinf_s / jax_s,
        "max_abs_difference_vs_eq7": err,
    }
    try:
        import padasip as pa

        def run_padasip():
            out = []
            for j in range(q):
                filt = pa.filters.FilterRLS(n=p, mu=1.0, eps=1e-6, w="zeros")
                filt.run(yn[:, j], xn)
                out.append(filt.w)
            return np.stack(out, axis=1)

        pad_s = best_of(run_padasip, 1)
        result["padasip_s"] = pad_s
        result["ratio_vs_padasip"] = pad_s / jax_s
    except ImportError:
        result["padasip_s"] = None

    # (b) batched throughput and GFLOP/s.
    xs = jnp.broadcast_to(x, (args.batch, n, p)) * (
        1 + 1e-3 * jax.random.normal(jax.random.key(0), (args.batch, 1, 1))
    )
    ys = jnp.broadcast_to(y, (args.batch, n, q))

    def one(a, b):
        return jc.rls(a, b, block_size=args.block).theta

    formulations = {
        "vmap": jax.jit(jax.vmap(one)),
        f"lax.map(batch_size={args.chunk})": jax.jit(
            lambda a, b: jax.lax.map(lambda ab: one(*ab), (a, b), batch_size=args.chunk)
        ),
    }
    batch_times = {}
    for name, fb in formulations.items():
        out = jax.block_until_ready(fb(xs, ys))
        assert np.all(np.isfinite(np.asarray(out)))
        batch_times[name] = best_of(lambda fb=fb: fb(xs, ys), 3)
    blocks = 1 if args.block is None else -(-n // args.block)
    solve_flops = p**3 / 3 + 2 * p * p * q
    flops = args.batch * (2 * n * p * (p + q) + solve_flops)
    strict_flops = args.batch * (n * p * (p + 1) + 2 * n * p * q + solve_flops)
    if args.block is not None:
        flops += args.batch * blocks * 2 * p * p  # the p x p recursion per block
    m = jax.random.normal(jax.random.key(1), (2048, 2048))
    mm = jax.jit(lambda a: a @ a)
    jax.block_until_ready(mm(m))
    mm_s = best_of(lambda: mm(m), 5)
    mm_gflops = 2 * 2048**3 / mm_s / 1e9
    best_name = min(batch_times, key=batch_times.get)
    batch_s = batch_times[best_name]
    result |= {
        "batch": args.batch,
        "batch_s": batch_times,
        "best_formulation": best_name,
        "sample_updates_per_s": args.batch * n / batch_s,
        "gflops": flops / batch_s / 1e9,
        "matmul_gflops": mm_gflops,
        "fraction_of_matmul": flops / batch_s / 1e9 / mm_gflops,
        "fraction_of_matmul_strict": strict_flops / batch_s / 1e9 / mm_gflops,
        "device": str(jax.devices()[0]),
    }
    print(f"(a) {result['problem']}, float64")
    print(
        f"    jaxcmsd jit(rls), block {args.block or 'all'}: {jax_s * 1e3:.3f} ms "
        f"(compile {compile_s:.2f} s)"
    )
    print(
        f"    NumPy eq. (7) loop: {np7_s * 1e3:.1f} ms -> ratio "
        f"{result['ratio_vs_numpy_eq7']:.0f}x (target >= 100x); max |diff| {err:.1e}"
    )
    print(
        f"    NumPy information-form loop: {npinf_s * 1e3:.1f} ms -> ratio "
        f"{result['ratio_vs_numpy_information']:.0f}x"
    )
    if result.get("padasip_s"):
        print(
            f"    padasip FilterRLS x{q}: {result['padasip_s'] * 1e3:.1f} ms -> ratio "
            f"{result['ratio_vs_padasip']:.0f}x"
        )
    print(f"(b) {args.batch} datasets; float64 matmul {mm_gflops:.1f} GFLOP/s")
    for name, t in batch_times.items():
        print(
            f"    {name}: {t:.3f} s, {args.batch * n / t:.3g} sample-updates/s, "
            f"{flops / t / 1e9:.2f} GFLOP/s = {100 * flops / t / 1e9 / mm_gflops:.1f} "
            f"% of matmul (strict count {100 * strict_flops / t / 1e9 / mm_gflops:.1f}"
            " %)"
        )
    print(
        f"    best: {best_name}, {100 * result['fraction_of_matmul']:.1f} % "
        "(target >= 10 %)"
    )
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(result, fh, indent=2)


if __name__ == "__main__":
    main()
