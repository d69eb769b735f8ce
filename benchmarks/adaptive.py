"""Benchmark: an adaptive LQR (self-tuning regulator) closed loop, 1024 scenarios
x 30 s, jaxcmsd against a Python loop of NumPy RLS + `scipy.linalg.solve_discrete_are`.

The loop (the same in both): the CMSD in the Table III convention (`CMSDParams.paper(
"table3")`), whose second mass doubles at t = 10 s (`Switched`), driven by an
unmeasured sinusoidal force (`Disturbed`, 8 tones up to 2 Hz, rms 0.01 per input),
sampled at dt = 0.01 s for 3000 samples from `--scenarios` (default 1024) random
initial states in [-0.5, 0.5]^4. The controller starts from the LQR gain of the exact
ZOH discretisation of the linearisation at 0 (Q = I, R = 0.01 I) and at each sample k:

1. for k > 0 absorbs (psi_{k-1} = [x_{k-1}; u_{k-1}], x_k) into an RLS estimate of
   ``x+ = A x + B u`` (information form, exponential forgetting lam = 0.999:
   ``R_k = lam R_{k-1} + psi psi^T``, ``b_k = lam b_{k-1} + psi x_k^T``, prior
   ``R_0 = I / p0``, p0 = 1, ``b_0 = R_0 theta0``, theta0 the prior model);
2. for k > 0 and k % 50 == 0 redesigns the gain for the estimate ``theta = R^-1 b =
   [A^T; B^T]``;
3. applies ``u_k = -K x_k + 0.05 s_k``, s_k a Rademacher dither (+-1 per input);
4. integrates the plant over [k dt, (k+1) dt] with u_k held: one Tsit5 step (the
   plant's time-varying parts, the switch and the disturbance, are evaluated at the
   stage times t_k + c_i dt).

The cost is ``sum_{k<N} x_k^T x_k + 0.01 u_k^T u_k``.

- jaxcmsd: `jaxcmsd.sweep` of `AdaptiveLQR(forgetting_mode="exponential",
  redesign_every=50)` over `Scenarios(x0s, Disturbed(Switched(...), ...))` with
  `Integrator.fixed_step()` (one Tsit5 step per sample, its stages unrolled from
  diffrax's tableau), one chunk of all scenarios (vmapped, jitted). Timed on the
  first call (trace, compile and run) and as the best of `--repeats` later calls
  (run only); float64 (the headline: the baseline is float64), with
  `Integrator.fixed_step(unroll_stages=False)` (diffrax's own `Tsit5.step`, its stage
  loop) beside it unless `--no-diffrax-step`, and with `--float32` also in float32.
- Baseline: the same loop as plain Python over samples with NumPy on the small
  arrays, one scenario after the other: the RLS update as above, theta by a Cholesky
  solve at each redesign, Tsit5 written out in NumPy (diffrax's coefficients, so the
  integrators agree to rounding), eq. (21) from `_scipy_cmsd.py`, the disturbance at
  all stage times vectorised once per run (it depends on time only), the cost from
  the stored run at its end (as jaxcmsd computes it), one OpenBLAS thread (set at the
  top: tiny matrices; with more threads SciPy's DARE was 20x slower here). **Algorithmic
  difference:** the redesign solves the DARE for the estimate from scratch
  (`scipy.linalg.solve_discrete_are`, then ``K = (R + B^T X B)^-1 B^T X A``; the old
  gain is kept if SciPy raises or the gain is not finite), where jaxcmsd takes one
  Newton (Hewer) step warm-started from the gain in use (`jaxcmsd.newton_dare`,
  kept only if there is an estimate (RLS's information matrix positive definite)
  and the step is finite and stabilising for it; one step need not solve the
  DARE, and is kept all the same).
  The dither signs are jaxcmsd's (``rademacher(fold_in(key, k))``, computed with JAX
  in the setup, not timed). The baseline is timed on the first
  `--baseline-scenarios` (default 4) scenarios and its samples/s EXTRAPOLATED
  linearly to all of them (every scenario does the same work).
- A second NumPy loop, the same but with jaxcmsd's redesign (one warm-started Newton
  step with its checks, written in NumPy), is timed on the same subset too: it checks
  that the two implementations compute the same loop (to rounding), and isolates
  what the DARE-from-scratch redesign costs and changes.

Agreement, on the subset: the jaxcmsd float64 sweep's costs and final states against
both NumPy loops (maximum relative cost difference, maximum absolute final-state
difference), and a float64 `closed_loop_runs` of the subset for the whole
trajectories and the gains in use.

Target (the issue's): jaxcmsd >= 100x the baseline's samples per second (float64,
run). Run: `.venv/bin/python benchmarks/adaptive.py [--baseline-scenarios K]
[--float32] [--json F]`.
"""

import argparse
import json
import os
import time
from types import SimpleNamespace

# One BLAS thread for the baseline's tiny matrices, set before NumPy is imported (by
# JAX too). Measured on the 2-core machine: in a process that has run XLA, a
# multi-threaded OpenBLAS takes ~15 ms per `solve_discrete_are` of this size, one
# thread ~0.7 ms (~1.5 ms multi-threaded without JAX). XLA does not use OpenBLAS.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import scipy.linalg as sla  # noqa: E402
from _machine import machine  # noqa: E402
from _scipy_cmsd import cmsd_rhs  # noqa: E402

import jaxcmsd as jc  # noqa: E402
from jaxcmsd.systems import (  # noqa: E402
    CMSDParams,
    Disturbed,
    SinusoidalDisturbance,
    Switched,
)

DT = 0.01
T_SWITCH = 10.0
FORGETTING = 0.999
P0 = 1.0
DITHER = 0.05
REDESIGN_EVERY = 50
MIN_EXCITATION = 0.0
ESCAPE = 1e3  # jaxcmsd's escape radius
TARGET = 100.0
FIELDS = ("m1", "m2", "k1", "k2", "delta1", "delta2", "mu1", "mu2")

# Tsit5 (Tsitouras 2011) as in diffrax/_solver/tsit5.py, rounded to float64; the
# seventh stage only serves the error estimate (its weight is 0) and is not needed.
TSIT5_A = (
    (0.161,),
    (-0.008480655492356989, 0.335480655492357),
    (2.8971530571054935, -6.359448489975075, 4.3622954328695815),
    (5.325864828439257, -11.748883564062828, 7.4955393428898365, -0.09249506636175525),
    (5.86145544294642, -12.92096931784711, 8.159367898576159, -0.071584973281401,
     -0.028269050394068383),
)  # fmt: skip
TSIT5_B = (0.09646076681806523, 0.01, 0.4798896504144996, 1.379008574103742,
           -3.290069515436081, 2.324710524099774)  # fmt: skip
TSIT5_C = (0.0, 0.161, 0.327, 0.9, 0.9800255409045097, 1.0)


# --- setup (shared, not timed) -----------------------------------------------------


def problem(n_scenarios, dtype):
    """The jaxcmsd objects of the loop, in `dtype`."""
    plant = CMSDParams.paper("table3")
    A, B = plant.discretise(DT)
    Q, R = jnp.eye(4), 0.01 * jnp.eye(2)
    K, _, _ = jc.dlqr(A, B, Q, R)
    after = jc.replace_params(plant, {"m2": 2 * plant.m2})
    dist = SinusoidalDisturbance.random(jax.random.key(1), 2, rms=0.01, f_max=2.0)
    system = Disturbed(Switched(plant, after, T_SWITCH), dist)
    cast = lambda a: jnp.asarray(a, dtype)  # noqa: E731
    controller = jc.AdaptiveLQR.from_model(
        cast(A), cast(B), cast(K), cast(Q), cast(R), forgetting=FORGETTING, p0=P0,
        dither=DITHER, key=jax.random.key(2), min_excitation=MIN_EXCITATION,
        forgetting_mode="exponential", redesign_every=REDESIGN_EVERY,
    )  # fmt: skip
    x0s = jax.random.uniform(
        jax.random.key(3), (n_scenarios, 4), jnp.float64, -0.5, 0.5
    ).astype(dtype)
    return SimpleNamespace(
        plant=plant, after=after, dist=dist, system=system, controller=controller,
        x0s=x0s, A=A, B=B, K=K, Q=Q, R=R,
    )  # fmt: skip


def dither_signs(key, n_steps, dtype):
    """jaxcmsd's dither signs, sample by sample, `(N, 2)`."""
    return jax.vmap(
        lambda k: jax.random.rademacher(jax.random.fold_in(key, k), (2,), dtype)
    )(jnp.arange(n_steps, dtype=jnp.int32))


def numpy_problem(pb, n_steps):
    """What the NumPy loop gets: plain floats and float64 arrays."""
    ns = lambda p: SimpleNamespace(**{f: float(getattr(p, f)) for f in FIELDS})  # noqa
    return SimpleNamespace(
        before=ns(pb.plant),
        after=ns(pb.after),
        amplitudes=np.asarray(pb.dist.amplitudes, float),
        frequencies=np.asarray(pb.dist.frequencies, float),
        phases=np.asarray(pb.dist.phases, float),
        theta0=np.concatenate([np.asarray(pb.A).T, np.asarray(pb.B).T]),
        K0=np.asarray(pb.K, float),
        Q=np.asarray(pb.Q, float),
        R=np.asarray(pb.R, float),
        signs=np.asarray(dither_signs(pb.controller.key, n_steps, jnp.float64)),
    )


# --- the baseline: NumPy + SciPy, sample by sample ----------------------------------


def redesign_dare(a, b, q, r, k_old):
    """The DARE for the estimate from scratch (SciPy); the old gain if it fails."""
    try:
        x = sla.solve_discrete_are(a, b, q, r)
    except (np.linalg.LinAlgError, ValueError):
        return k_old, False
    bx = b.T @ x
    k = np.linalg.solve(r + bx @ b, bx @ a)
    if not np.all(np.isfinite(k)):
        return k_old, False
    return k, True


def _stein(ac, rhs):
    """``P = Ac^T P Ac + W`` for each `W` in `rhs` `(k, n, n)`: the Kronecker system."""
    n = ac.shape[0]
    lhs = np.eye(n * n) - np.kron(ac.T, ac.T)
    p = np.linalg.solve(lhs, rhs.reshape(len(rhs), n * n).T).T.reshape(rhs.shape)
    return 0.5 * (p + np.swapaxes(p, 1, 2))


def redesign_newton(a, b, q, r, k_old):
    """jaxcmsd's redesign in NumPy: one Newton (Hewer) step from the gain in use, kept
    if finite and stabilising (the Stein equations solved exactly here, by the
    Kronecker system; jaxcmsd sums 4096 terms of their series)."""
    with np.errstate(all="ignore"):
        x = _stein(a - b @ k_old, (q + k_old.T @ r @ k_old)[None])[0]
        bx = b.T @ x
        k = np.linalg.solve(r + bx @ b, bx @ a)
        x, y = _stein(a - b @ k, np.stack([q + k.T @ r @ k, np.eye(a.shape[0])]))
    if not (np.all(np.isfinite(k)) and np.all(np.isfinite(x))):
        return k_old, False
    try:
        np.linalg.cholesky(y)
    except np.linalg.LinAlgError:
        return k_old, False
    return k, True


def numpy_loop(x0, n_steps, npb, redesign=redesign_dare):
    """One closed-loop run, plain Python over the samples. Returns the cost, the
    states `(N+1, 4)`, the gains in use `(N, 2, 4)`, the rejected redesigns and
    whether the run stayed finite and within the escape radius."""
    n, m = 4, 2
    dt = DT
    # The plant's time-varying parts at every stage time t_k + c_i dt, (N, 6): the
    # disturbance (a known function of time) vectorised once per run, and which
    # plant the switch selects: one per interval, by its midpoint (jaxcmsd's
    # `Switched.on_interval`). diffrax evaluates the stage c_i = 1 at t_k + dt.
    tk = np.arange(n_steps) * dt
    ts = tk[:, None] + np.array([dt if c == 1 else c * dt for c in TSIT5_C])[None]
    arg = (2 * np.pi * npb.frequencies * ts[..., None, None]) + npb.phases
    dists = np.sum(npb.amplitudes * np.sin(arg), axis=-1)  # (N, 6, 2)
    plants = [
        [npb.before if t + 0.5 * dt < T_SWITCH else npb.after] * ts.shape[1]
        for t in tk
    ]
    a_dt = [np.array(row) * dt for row in TSIT5_A]
    b_dt = np.array(TSIT5_B) * dt

    q, r, lam = npb.Q, npb.R, FORGETTING
    dither = DITHER * npb.signs
    # [R_k | b_k] in one (n + m, n + m + n) array, updated by one outer product
    # psi [psi; x]^T per sample (as jaxcmsd's Psi^T [Psi, Y]).
    info0 = np.eye(n + m) / P0
    stats = np.concatenate([info0, info0 @ npb.theta0], axis=1)
    gain = npb.K0.copy()
    psi = np.zeros(n + m)
    x = np.asarray(x0, float).copy()
    x_list = x.tolist()
    states = np.empty((n_steps + 1, n))
    inputs = np.zeros((n_steps, m))
    gains = np.empty((n_steps, m, n))
    states[0] = x
    rejected, ok = 0, True
    stages = np.empty((6, n))
    for k in range(n_steps):
        if k > 0:
            if psi @ psi >= MIN_EXCITATION**2:
                stats *= lam
                stats += psi[:, None] * np.concatenate([psi, x])
            if k % REDESIGN_EVERY == 0:
                chol = sla.cho_factor(stats[:, : n + m])
                theta = sla.cho_solve(chol, stats[:, n + m :])
                gain, good = redesign(theta[:n].T, theta[n:].T, q, r, gain)
                rejected += not good
        u = dither[k] - gain @ x
        gains[k] = gain
        inputs[k] = u
        psi = np.concatenate([x, u])
        # One Tsit5 step with u held (the input seen at each stage: u + d(t_i)).
        w, p_k = (u + dists[k]).tolist(), plants[k]
        stages[0] = cmsd_rhs(p_k[0], x_list, w[0])
        for i in range(1, 6):
            y = x + a_dt[i - 1] @ stages[:i]
            stages[i] = cmsd_rhs(p_k[i], y.tolist(), w[i])
        x = x + b_dt @ stages
        x_list = x.tolist()
        if not all(abs(v) <= ESCAPE for v in x_list):  # also for inf and NaN
            ok = False  # jaxcmsd holds such a run (none is expected here)
            states[k + 1 :] = states[k]
            gains[k + 1 :] = gain
            break
        states[k + 1] = x
    # The cost from the stored run, as jaxcmsd computes it.
    xs = states[:-1]
    cost = float(
        np.einsum("ki,ij,kj->", xs, q, xs) + np.einsum("ki,ij,kj->", inputs, r, inputs)
    )
    return SimpleNamespace(
        cost=cost, states=states, gains=gains, rejected=rejected, ok=ok
    )


def time_numpy(x0s, n_steps, npb, redesign):
    t0 = time.perf_counter()
    runs = [numpy_loop(x0, n_steps, npb, redesign) for x0 in x0s]
    return runs, time.perf_counter() - t0


# --- jaxcmsd -------------------------------------------------------------------------


def run_sweep(pb, n_steps, unroll_stages=True):
    res = jc.sweep(
        pb.controller,
        jc.Scenarios(pb.x0s, pb.system),
        n_steps,
        dt=DT,
        integrator=jc.Integrator.fixed_step(unroll_stages=unroll_stages),
        chunk_size=pb.x0s.shape[0],
    )
    return jax.block_until_ready(res)


def time_jax(pb, n_steps, repeats, unroll_stages=True):
    t0 = time.perf_counter()
    res = run_sweep(pb, n_steps, unroll_stages)
    first = time.perf_counter() - t0
    warm = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = run_sweep(pb, n_steps, unroll_stages)
        warm.append(time.perf_counter() - t0)
    return res, first, warm


def statuses(status):
    names, counts = np.unique(np.asarray(jc.status_name(status)), return_counts=True)
    return {str(a): int(c) for a, c in zip(names, counts)}


def compare(cost_j, final_j, runs):
    cost_n = np.array([r.cost for r in runs])
    final_n = np.array([r.states[-1] for r in runs])
    rel = np.abs(np.asarray(cost_j) - cost_n) / np.abs(cost_n)
    return {
        "max_relative_cost_difference": float(rel.max()),
        "max_abs_final_state_difference": float(
            np.max(np.abs(np.asarray(final_j) - final_n))
        ),
        "max_abs_final_state": float(np.max(np.abs(final_n))),
    }


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", type=int, default=1024)
    parser.add_argument("--steps", type=int, default=3000, help="samples per run")
    parser.add_argument(
        "--baseline-scenarios",
        type=int,
        default=4,
        help="scenarios timed in the NumPy loop (extrapolated linearly to all)",
    )
    parser.add_argument("--repeats", type=int, default=2, help="warm jaxcmsd runs")
    parser.add_argument("--float32", action="store_true", help="also time float32")
    parser.add_argument(
        "--no-diffrax-step",
        action="store_true",
        help="do not also time diffrax's own Tsit5 step (unroll_stages=False)",
    )
    parser.add_argument("--json", help="write the measurements to this JSON file")
    args = parser.parse_args()
    wall0 = time.perf_counter()
    load_start = os.getloadavg()
    n_scen, n_steps = args.scenarios, args.steps
    k_base = min(args.baseline_scenarios, n_scen)
    samples = n_scen * n_steps
    print(
        f"Adaptive LQR closed loop: {n_scen} scenarios x {n_steps} samples "
        f"(dt = {DT} s, {n_steps * DT:g} s), m2 doubles at t = {T_SWITCH:g} s, "
        f"sinusoidal disturbance; RLS lam = {FORGETTING}, redesign every "
        f"{REDESIGN_EVERY} samples, dither {DITHER}; device {jax.devices()[0]}, "
        f"{os.cpu_count()} CPUs, load average {load_start[0]:.2f}"
    )

    # jaxcmsd, float64 (the headline) and optionally float32.
    pb64 = problem(n_scen, jnp.float64)
    res64, first64, warm64 = time_jax(pb64, n_steps, args.repeats)
    jax_rows = {"float64": (res64, first64, warm64)}
    if not args.no_diffrax_step:
        jax_rows["float64, diffrax's step"] = time_jax(
            pb64, n_steps, args.repeats, unroll_stages=False
        )
    if args.float32:
        pb32 = problem(n_scen, jnp.float32)
        jax_rows["float32"] = time_jax(pb32, n_steps, args.repeats)

    # The baselines on the first k_base scenarios.
    npb = numpy_problem(pb64, n_steps)
    x0_sub = np.asarray(pb64.x0s[:k_base], float)
    runs_dare, t_dare = time_numpy(x0_sub, n_steps, npb, redesign_dare)
    runs_newton, t_newton = time_numpy(x0_sub, n_steps, npb, redesign_newton)
    base_sps = k_base * n_steps / t_dare
    newton_sps = k_base * n_steps / t_newton
    extrapolated = k_base < n_scen

    # Agreement: the sweep's results on the subset, and full trajectories.
    cost_j = np.asarray(res64.cost[:k_base])
    final_j = np.asarray(res64.final_states[:k_base])
    agree_dare = compare(cost_j, final_j, runs_dare)
    agree_newton = compare(cost_j, final_j, runs_newton)
    sub = jc.closed_loop_runs(
        pb64.controller,
        jc.Scenarios(pb64.x0s[:k_base], pb64.system),
        n_steps,
        dt=DT,
        integrator=jc.Integrator.fixed_step(),
    )
    states_j, gains_j = np.asarray(sub.states), np.asarray(sub.records)
    for name, runs, agree in (
        ("dare", runs_dare, agree_dare),
        ("newton", runs_newton, agree_newton),
    ):
        agree["max_abs_trajectory_difference"] = float(
            max(np.max(np.abs(states_j[i] - r.states)) for i, r in enumerate(runs))
        )
        agree["max_abs_gain_difference"] = float(
            max(np.max(np.abs(gains_j[i] - r.gains)) for i, r in enumerate(runs))
        )
        agree["rejected_redesigns_numpy"] = [r.rejected for r in runs]
        agree["numpy_runs_ok"] = all(r.ok for r in runs)
    sweep_vs_runs = float(
        np.max(np.abs(np.asarray(sub.cost) - cost_j) / np.abs(cost_j))
    )

    # The table.
    base_label = (
        f"timed on {k_base} of {n_scen} scenarios, EXTRAPOLATED linearly"
        if extrapolated
        else f"all {n_scen} timed"
    )
    print(f"\n{'configuration':<52} {'samples/s':>12} {'ratio':>8} {'s (all)':>9}")
    rows = {}
    for name, (res, first, warm) in jax_rows.items():
        best = min(warm)
        run_sps, comp_sps = samples / best, samples / first
        rows[name] = {
            "first_call_incl_compile_s": first,
            "run_s": best,
            "warm_runs_s": warm,
            "samples_per_s_run": run_sps,
            "samples_per_s_incl_compile": comp_sps,
            "ratio_run": run_sps / base_sps,
            "ratio_incl_compile": comp_sps / base_sps,
            "statuses": statuses(res.status),
            "cost_mean": float(np.mean(np.asarray(res.cost))),
        }
        for label, sps, secs in (
            (f"jaxcmsd {name}, run (best of {len(warm)})", run_sps, best),
            (f"jaxcmsd {name}, first call incl. compile", comp_sps, first),
        ):
            print(f"{label:<52} {sps:>12.4g} {sps / base_sps:>7.1f}x {secs:>9.2f}")
    for label, sps in (
        ("NumPy RLS + scipy solve_discrete_are (baseline)", base_sps),
        ("NumPy RLS + 1 Newton step (jaxcmsd's redesign)", newton_sps),
    ):
        print(f"{label:<52} {sps:>12.4g} {sps / base_sps:>7.2f}x "
              f"{samples / sps:>9.1f}")  # fmt: skip
    print(f"(NumPy loops: {base_label}: {t_dare:.2f} s and {t_newton:.2f} s for "
          f"{k_base} x {n_steps} samples)")  # fmt: skip
    if "float32" in rows:
        c32 = np.asarray(jax_rows["float32"][0].cost, float)
        c64 = np.asarray(res64.cost)
        rows["float32"]["max_relative_cost_difference_to_float64"] = float(
            np.max(np.abs(c32 - c64) / np.abs(c64))
        )
        gap = rows["float32"]["max_relative_cost_difference_to_float64"]
        print(f"float32 vs float64 costs: max relative difference {gap:.2e}")
    looped = "float64, diffrax's step"
    if looped in rows:
        d = jax_rows[looped][0]
        rows[looped]["max_relative_cost_difference_to_unrolled"] = float(
            np.max(np.abs(np.asarray(d.cost) - np.asarray(res64.cost))
                   / np.abs(np.asarray(res64.cost)))
        )  # fmt: skip
        speedup = rows[looped]["run_s"] / rows["float64"]["run_s"]
        rows["float64"]["speedup_over_diffrax_step"] = speedup
        gap = rows[looped]["max_relative_cost_difference_to_unrolled"]
        print(f"unrolled stages vs diffrax's step: {speedup:.2f}x faster to run, "
              f"{rows[looped]['first_call_incl_compile_s']:.2f} s -> "
              f"{rows['float64']['first_call_incl_compile_s']:.2f} s first call; "
              f"max relative cost difference {gap:.1e}")  # fmt: skip
    h = rows["float64"]
    met = h["ratio_run"] >= TARGET
    print(
        f"\nagree    on the {k_base} scenarios, jaxcmsd float64 vs NumPy + DARE: max "
        f"relative cost difference {agree_dare['max_relative_cost_difference']:.2e}, "
        f"final states {agree_dare['max_abs_final_state_difference']:.1e} "
        f"(|x_N| up to {agree_dare['max_abs_final_state']:.1e}), trajectories "
        f"{agree_dare['max_abs_trajectory_difference']:.1e}, gains "
        f"{agree_dare['max_abs_gain_difference']:.1e}"
    )
    print(
        f"agree    jaxcmsd float64 vs NumPy + 1 Newton step (the same algorithm): "
        f"cost {agree_newton['max_relative_cost_difference']:.2e}, final states "
        f"{agree_newton['max_abs_final_state_difference']:.1e}, trajectories "
        f"{agree_newton['max_abs_trajectory_difference']:.1e}, gains "
        f"{agree_newton['max_abs_gain_difference']:.1e}; sweep vs closed_loop_runs "
        f"costs {sweep_vs_runs:.1e}"
    )
    print(
        f"statuses jaxcmsd float64: {h['statuses']}; NumPy rejected redesigns "
        f"(DARE, Newton): {agree_dare['rejected_redesigns_numpy']}, "
        f"{agree_newton['rejected_redesigns_numpy']}"
    )
    print(
        f"ratio    jaxcmsd float64 / baseline ("
        f"{'extrapolated' if extrapolated else 'measured'}): {h['ratio_run']:.1f}x "
        f"run, {h['ratio_incl_compile']:.1f}x incl. compile"
    )
    print(
        f"target   >= {TARGET:.0f}x (float64, run): {'met' if met else 'NOT met'}"
        f"; incl. compile: {'met' if h['ratio_incl_compile'] >= TARGET else 'NOT met'}"
    )
    wall = time.perf_counter() - wall0
    load_end = os.getloadavg()
    print(f"\nwall {wall:.0f} s; load average at start {load_start[0]:.2f}, at end "
          f"{load_end[0]:.2f}")  # fmt: skip

    result = {
        "benchmark": "adaptive",
        "scenarios": n_scen,
        "samples_per_scenario": n_steps,
        "samples": samples,
        "dt": DT,
        "loop": {
            "plant": "CMSDParams.paper('table3'), m2 doubled at t = 10 s "
            "(Switched), SinusoidalDisturbance.random(key(1), 2, rms=0.01, "
            "f_max=2.0) (Disturbed)",
            "controller": {
                "forgetting": FORGETTING,
                "forgetting_mode": "exponential",
                "p0": P0,
                "dither": DITHER,
                "min_excitation": MIN_EXCITATION,
                "redesign_every": REDESIGN_EVERY,
                "Q": "I",
                "R": "0.01 I",
            },
            "integrator": "one Tsit5 step per sample (both sides; jaxcmsd's "
            "stages unrolled, and diffrax's Tsit5.step beside it)",
            "x0": "uniform [-0.5, 0.5]^4, key(3)",
        },
        "jaxcmsd": rows,
        "jax_samples_per_s_run": h["samples_per_s_run"],
        "jax_samples_per_s_incl_compile": h["samples_per_s_incl_compile"],
        "baseline": {
            "what": "Python loop, NumPy RLS + scipy.linalg.solve_discrete_are, "
            "NumPy Tsit5",
            "scenarios_timed": k_base,
            "extrapolated": extrapolated,
            "timed_s": t_dare,
            "samples_per_s": base_sps,
            "all_scenarios_s_extrapolated"
            if extrapolated
            else "all_scenarios_s": samples / base_sps,
        },
        "baseline_samples_per_s": base_sps,
        "numpy_newton": {
            "what": "the same loop with jaxcmsd's redesign (1 Newton step) in NumPy",
            "scenarios_timed": k_base,
            "timed_s": t_newton,
            "samples_per_s": newton_sps,
        },
        "ratio": h["ratio_run"],
        "ratio_incl_compile": h["ratio_incl_compile"],
        "ratio_baseline_side": "extrapolated" if extrapolated else "measured",
        "target": TARGET,
        "met": bool(met),
        "met_incl_compile": bool(h["ratio_incl_compile"] >= TARGET),
        "agreement": {
            "scenarios": k_base,
            "vs_numpy_dare": agree_dare,
            "vs_numpy_newton": agree_newton,
            "sweep_vs_closed_loop_runs_max_relative_cost_difference": sweep_vs_runs,
            "costs_jaxcmsd": cost_j.tolist(),
            "costs_numpy_dare": [r.cost for r in runs_dare],
            "costs_numpy_newton": [r.cost for r in runs_newton],
        },
        "wall_s": wall,
        "machine": machine(
            load_start,
            load_end,
            openblas_num_threads=os.environ.get("OPENBLAS_NUM_THREADS"),
        ),
    }
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)
            f.write("\n")


if __name__ == "__main__":
    main()
