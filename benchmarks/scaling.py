"""Benchmark: how identification, DARE, Kronecker gains and a closed-loop Monte-Carlo
scale with the state dimension, on `jaxcmsd.systems.MassSpringChain`.

A chain of N masses (n = 2N states, N inputs, every mass forced; stiffness 1, cubic
0.1 (softening), damping 0.1), dt = 0.05 s, float64, for N = 1, 2, 4, 8, 16. Stages:

1. identify: `jaxcmsd.identify` of `Structure.unique(n, N, 3, 1)` (degree-3 unique
   monomials with B1, p = sum_{i=1..3} C(n+i-1, i) + N (1 + n) parameters per state)
   on a multisine experiment of max(2000, 3p) samples (500 with `--quick`), so that
   the least-squares problem stays well-posed as p grows. The experiment
   (`multisine` + `run_experiment`) runs in a subprocess of its own and is not timed
   as a stage.
2. dare: `lqr_gain(A1, B0, I, 0.01 I)` on the identified model's linear part.
3. gains: `kronecker_gains(model, K1, 3)`.
4. sweep: `sweep` of `PolynomialController(gains, u_max=5)` on the TRUE chain from
   10^4 initial states (uniform in [-0.5, 0.5]^2 in x_1, x_2; x_1, v_1 for N = 1)
   x 200 steps, `Integrator.fixed_step()`.

Every (stage, N) runs in its own subprocess (`--one STAGE N`) that reads what the
previous stage wrote (small .npz files), so that its memory is its own. Each is
compiled ahead of time (`.lower().compile()`, the compile time reported on its own),
run once to warm up, then timed (best of 3 when a run is under 2 s, one more run when
under 60 s, the warm-up run itself beyond that). Memory, two ways:

- peak RSS: resident memory (the kernel's high-water mark VmHWM, reset through
  /proc/self/clear_refs; ru_maxrss where that is not available) above the process's
  RSS after imports, JAX's start and the stage's inputs, over compile and runs: what
  the stage costs the machine (XLA's compiler alone takes 40-150 MiB);
- XLA buffers: the compiled executable's temporaries and outputs as XLA's buffer
  assignment counts them (`memory_analysis()`): exact and allocator-free, the one to
  read growth from. (tracemalloc does not see XLA's buffers, and on CPU JAX's
  `memory_stats()` is None.)

Each subprocess has a time limit (`--time-limit`, 300 s) and a memory guard (its RSS
polled every 0.1 s against `--mem-limit-gib`); identification is also skipped when an
a-priori estimate of its arrays (`identify_bytes`) exceeds the guard. A stage that
does not fit at some N is not tried at larger N; later stages then fall back to the
true system's ZOH linearisation (dare) and a stand-in model of the same shapes
(gains, whose cost does not depend on the values); gains need dare, the sweep gains.

Prints the tables and the exponents of a least-squares fit of log(time) and
log(memory) against log(n) (over every n that ran, and over the last three), and
writes `benchmarks/scaling.json` (`--json`; `--quick` writes only to `--json`).
`--report FILE` re-prints and re-fits a saved JSON without measuring.
Run: `.venv/bin/python benchmarks/scaling.py [--sizes 1,2,4,8,16] [--quick]`.
"""

import argparse
import datetime
import json
import math
import os
import platform
import re
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import equinox as eqx
import jax.numpy as jnp
import numpy as np

import jaxcmsd as jc

HERE = Path(__file__).parent
STAGES = ("identify", "dare", "gains", "sweep")
NEEDS = {"gains": "dare", "sweep": "gains"}  # identify has fallbacks (see above)
DT = 0.05
CUBIC, DAMPING = 0.1, 0.1
AMPLITUDE = 0.5  # peak force of each multisine channel
N_TONES = 39
N_STEPS = 200
EXTENT = 0.5
U_MAX = 5.0
MIB = 2**20


# --------------------------------------------------------------------- sizes


def n_params(N: int) -> int:
    n = 2 * N
    return sum(math.comb(n + i - 1, i) for i in (1, 2, 3)) + N * (1 + n)


def n_samples(N: int, min_samples: int, factor: int) -> int:
    return max(min_samples, factor * n_params(N))


def identify_bytes(N: int, ns: int) -> int:
    """A-priori estimate of identification's largest arrays (float64): the full cubic
    Kronecker power of every sample (ns x n^3, before the unique columns are
    gathered), the regressors and their copy in [Psi, Y] (2 x ns x p), and the
    information matrix and its Cholesky factor (2 x p^2)."""
    n, p = 2 * N, n_params(N)
    return 8 * (ns * (n**3 + 2 * p) + 2 * p * p)


def chain(N: int):
    return jc.systems.MassSpringChain(N, cubic=CUBIC, damping=DAMPING)


def coords(N: int):
    return (0, 2) if N >= 2 else (0, 1)


# --------------------------------------------------------------------- memory


def _status_kib(field: str):
    try:
        text = Path("/proc/self/status").read_text()
    except OSError:
        return None
    m = re.search(rf"^{field}:\s+(\d+) kB", text, re.M)
    return int(m.group(1)) if m else None


def rss_bytes() -> int:
    kib = _status_kib("VmRSS")
    if kib is None:  # no /proc: the peak so far is the best there is
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    return kib * 1024


def reset_peak() -> bool:
    """Reset the kernel's resident high-water mark (VmHWM); False if not possible."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def peak_bytes() -> int:
    kib = _status_kib("VmHWM")
    if kib is None:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    return kib * 1024


# --------------------------------------------------------------------- one stage


def measure(fn, *args):
    """AOT-compile `fn` (an `eqx.filter_jit`), warm up, time; with peak memory."""
    resettable = reset_peak()
    t0 = time.perf_counter()
    compiled = fn.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    compile_peak = peak_bytes()
    try:  # XLA's buffer assignment for the executable: exact, allocator-free
        ma = compiled.compiled.memory_analysis()
        xla = {
            "xla_temp_mib": ma.temp_size_in_bytes / MIB,
            "xla_output_mib": ma.output_size_in_bytes / MIB,
            "xla_argument_mib": ma.argument_size_in_bytes / MIB,
            "xla_mib": (ma.temp_size_in_bytes + ma.output_size_in_bytes) / MIB,
        }
    except Exception:  # not every backend or JAX version has it
        xla = {"xla_mib": None}
    before_runs = rss_bytes()
    if resettable:
        reset_peak()
    t0 = time.perf_counter()
    out = jax.block_until_ready(compiled(*args))
    first_s = time.perf_counter() - t0
    if first_s < 2.0:
        repeats, timing = 3, "best of 3 after a warm-up run"
    elif first_s < 60.0:
        repeats, timing = 1, "one run after a warm-up run"
    else:
        repeats, timing = 0, "the first run after compiling (over 60 s: no warm-up)"
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t0)
    run_peak = peak_bytes()
    return out, {
        "compile_s": compile_s,
        "run_s": min(times) if times else first_s,
        "first_run_s": first_s,
        "timing": timing,
        "_peak": max(compile_peak, run_peak),
        "_compile_peak": compile_peak,
        # what the runs added to what was resident after compiling (only
        # measurable where the high-water mark can be reset)
        "run_increment_mib": (run_peak - before_runs) / MIB if resettable else None,
        "memory": "VmHWM (reset via clear_refs) - baseline RSS"
        if resettable
        else "ru_maxrss - baseline RSS",
    } | xla


def load_model(path):
    z = np.load(path)
    return jc.PolynomialModel(
        [z[f"A{i}"] for i in range(int(z["na"]))],
        [z[f"B{i}"] for i in range(int(z["nb"]))],
    )


def save_model(path, model, **extra):
    arrays = {f"A{i}": np.asarray(a) for i, a in enumerate(model.A)}
    arrays |= {f"B{i}": np.asarray(b) for i, b in enumerate(model.B)}
    np.savez(path, na=len(model.A), nb=len(model.B), **arrays, **extra)


def stand_in_model(system, N):
    """The true ZOH linearisation with zero nonlinear terms, in the shapes of the
    identified structure: what `kronecker_gains` costs does not depend on values."""
    n, m = 2 * N, N
    ad, bd = system.discretise(DT)
    return jc.PolynomialModel(
        [ad, jnp.zeros((n, n**2)), jnp.zeros((n, n**3))],
        [bd, jnp.zeros((n, m * n))],
    )


def run_one(stage: str, N: int, work: Path, args) -> dict:
    n, m = 2 * N, N
    system = chain(N)
    ns = n_samples(N, args.min_samples, args.samples_factor)
    info = {}

    def f(kind):
        return work / f"{kind}_{N}.npz"

    if stage == "experiment":
        # f_max: 2 Hz (the chain's modes lie below 0.35 Hz), wider when the DFT grid
        # of ns samples holds too few lines for N channels of N_TONES tones.
        df = 1.0 / (ns * DT)
        f_max = min(0.4 / DT, max(2.0, 1.1 * N * N_TONES * df))
        u = jc.multisine(
            jax.random.key(0),
            ns,
            DT,
            n_channels=m,
            n_tones=N_TONES,
            amplitude=AMPLITUDE,
            f_max=f_max,
        )
        t0 = time.perf_counter()
        data = jc.run_experiment(system, jnp.zeros(n), u, DT)
        states = np.asarray(data.states)
        pos = states[:, 0::2]
        ext = np.diff(np.concatenate([np.zeros((len(pos), 1)), pos], axis=1), axis=1)
        info = {
            "experiment_s": time.perf_counter() - t0,
            "n_samples": ns,
            "f_max_hz": f_max,
            "max_abs_spring_extension": float(np.abs(ext).max()),
        }
        np.savez(f("data"), states=states, inputs=np.asarray(u))
        return info

    jnp.zeros(()).block_until_ready()  # JAX's CPU client is part of the baseline
    if stage == "identify":
        z = np.load(f("data"))
        data = jc.Dataset(jnp.asarray(z["states"]), jnp.asarray(z["inputs"]), DT)
        structure = jc.Structure.unique(n, m, 3, 1)
        fn = eqx.filter_jit(lambda ds: jc.identify(ds, structure)[0])
        baseline = rss_bytes()
        model, stats = measure(fn, data)
        save_model(f("model"), model)
        # A check of the fit (after the memory was read), on the first 2000
        # samples: on all of them it would hold ns x n^3 Kronecker powers.
        k = min(2000, data.inputs.shape[0])
        head = jc.Dataset(data.states[: k + 1], data.inputs[:k], DT)
        fit = jc.evaluate_model(model, head)
        ad, bd = system.discretise(DT)
        info = {
            "n_samples": int(data.inputs.shape[0]),
            "fit_checked_on_samples": k,
            "one_step_vaf_min": float(jnp.min(fit.one_step_vaf)),
            "free_run_vaf_min": float(jnp.min(fit.free_run_vaf)),
            "free_run_status": jc.status_name(int(fit.free_run_status)),
            "A1_max_abs_error": float(jnp.max(jnp.abs(model.A[0] - ad))),
            "B0_max_abs_error": float(jnp.max(jnp.abs(model.B[0] - bd))),
        }
    elif stage == "dare":
        path = f("model")
        if path.exists():
            model = load_model(path)
            a1, b0, source = model.A[0], model.B[0], "identified A1, B0"
        else:
            (a1, b0), source = system.discretise(DT), "system.discretise(dt)"
        q, r = jnp.eye(n), 0.01 * jnp.eye(m)
        fn = eqx.filter_jit(lambda a, b: jc.lqr_gain(a, b, q, r))
        baseline = rss_bytes()
        k1, stats = measure(fn, a1, b0)
        np.savez(f("k1"), k1=np.asarray(k1))
        rho = np.max(np.abs(np.linalg.eigvals(np.asarray(a1 - b0 @ k1))))
        info = {"source": source, "closed_loop_spectral_radius": float(rho)}
    elif stage == "gains":
        path = f("model")
        if path.exists():
            model, source = load_model(path), "identified model"
        else:
            model, source = stand_in_model(system, N), "stand-in model (ZOH linear)"
        k1 = jnp.asarray(np.load(f("k1"))["k1"])
        fn = eqx.filter_jit(lambda mod, k: jc.kronecker_gains(mod, k, 3))
        baseline = rss_bytes()
        gains, stats = measure(fn, model, k1)
        np.savez(f("gains"), *[np.asarray(g) for g in gains])
        info = {
            "source": source,
            "gain_shapes": [list(g.shape) for g in gains],
            "max_abs_gain": [float(jnp.max(jnp.abs(g))) for g in gains],
        }
    elif stage == "sweep":
        z = np.load(f("gains"))
        gains = tuple(jnp.asarray(z[f"arr_{i}"]) for i in range(len(z.files)))
        controller = jc.PolynomialController(gains, u_max=U_MAX)
        x0s = jc.sample_initial_states(
            jax.random.key(1), args.states, EXTENT, n_states=n, coords=coords(N)
        )
        scenarios = jc.Scenarios(x0s, system)
        chunk = min(args.chunk_size, args.states)
        fn = eqx.filter_jit(
            lambda c, s: jc.sweep(
                c,
                s,
                N_STEPS,
                dt=DT,
                chunk_size=chunk,
                integrator=jc.Integrator.fixed_step(),
            )
        )
        baseline = rss_bytes()
        result, stats = measure(fn, controller, scenarios)
        summary = jc.summarise(result)
        info = {
            "states": args.states,
            "steps": N_STEPS,
            "chunk_size": chunk,
            "success_rate": summary["success_rate"],
            "failure_rate": summary["failure_rate"],
            "counts": summary["counts"],
        }
    else:
        raise ValueError(f"unknown stage {stage!r}")

    for key in ("_peak", "_compile_peak"):
        stats[key[1:] + "_mib"] = (stats.pop(key) - baseline) / MIB
    stats["baseline_rss_mib"] = baseline / MIB
    return stats | info


# --------------------------------------------------------------------- driver


def child_rss(pid: int):
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    m = re.search(r"^VmRSS:\s+(\d+) kB", text, re.M)
    return int(m.group(1)) * 1024 if m else None


def spawn(stage: str, N: int, work: Path, args) -> dict:
    """Run one (stage, N) in a subprocess under the time limit and memory guard."""
    cmd = [
        sys.executable,
        __file__,
        "--one",
        stage,
        str(N),
        "--work",
        str(work),
        "--min-samples",
        str(args.min_samples),
        "--samples-factor",
        str(args.samples_factor),
        "--states",
        str(args.states),
        "--chunk-size",
        str(args.chunk_size),
    ]
    out_path, err_path = work / f"{stage}_{N}.out", work / f"{stage}_{N}.err"
    limit = args.mem_limit_gib * 2**30
    load = os.getloadavg()[0]  # other work on the machine slows the timings
    start = time.perf_counter()
    watched = 0
    with open(out_path, "w") as out, open(err_path, "w") as err:
        proc = subprocess.Popen(cmd, stdout=out, stderr=err)
        reason = None
        while proc.poll() is None:
            rss = child_rss(proc.pid)
            watched = max(watched, rss or 0)
            if rss is not None and rss > limit:
                reason = f"memory: RSS over the {args.mem_limit_gib} GiB guard"
            elif time.perf_counter() - start > args.time_limit:
                reason = f"time: over the {args.time_limit} s limit"
            if reason:
                proc.kill()
                proc.wait()
                break
            time.sleep(0.1)
    wall = time.perf_counter() - start
    if reason:
        return {
            "fits": False,
            "reason": reason,
            "wall_s": wall,
            "loadavg_1min_at_start": load,
            "watched_rss_mib": watched / MIB,
        }
    lines = [ln for ln in out_path.read_text().splitlines() if ln.startswith("RESULT ")]
    if proc.returncode != 0 or not lines:
        tail = err_path.read_text().strip().splitlines()[-5:]
        return {
            "fits": False,
            "reason": f"failed (exit {proc.returncode})",
            "stderr_tail": tail,
            "wall_s": wall,
            "loadavg_1min_at_start": load,
        }
    return {
        "fits": True,
        "wall_s": wall,
        "loadavg_1min_at_start": load,
        "watched_rss_mib": watched / MIB,
    } | json.loads(lines[-1][len("RESULT ") :])


def fit_exponent(ns, values):
    """Slope of log(value) against log(n) by least squares, with the points used."""
    pts = [(n, v) for n, v in zip(ns, values) if v is not None and v > 0]
    if len(pts) < 2:
        return None, [n for n, _ in pts]
    x, y = np.log([n for n, _ in pts]), np.log([v for _, v in pts])
    return float(np.polyfit(x, y, 1)[0]), [n for n, _ in pts]


def exponents(rows, stage, key, floor=0.0, last=None):
    pts = [(r["n"], r[stage].get(key)) for r in rows if r[stage].get("fits")]
    pts = [(n, v) for n, v in pts if v is not None and v > floor]
    if last:
        pts = pts[-last:]
    slope, used = fit_exponent([n for n, _ in pts], [v for _, v in pts])
    return {"exponent": slope, "n_used": used}


def fmt(x, unit=""):
    if x is None:
        return "-"
    if unit == "s":
        return f"{x:.2e}" if x < 0.01 else f"{x:.3g}"
    if abs(x) >= 10:
        return f"{x:.0f}"
    return f"{x:.1f}" if abs(x) >= 0.1 else f"{x:.2g}"


def print_table(rows):
    """Two tables: time (run, compile) and memory (peak RSS, XLA buffers)."""
    for title, cols in (
        ("time (s): run / compile", (("run_s", "s"), ("compile_s", "s"))),
        ("memory (MiB): peak RSS / XLA buffers", (("peak_mib", ""), ("xla_mib", ""))),
    ):
        print(title)
        head = f"{'N':>3} {'n':>3} {'p':>5} {'samples':>7}"
        for s in STAGES:
            head += f" | {s:>17}"
        print(head)
        for r in rows:
            line = f"{r['N']:>3} {r['n']:>3} {r['p']:>5} {r['n_samples']:>7}"
            for s in STAGES:
                m = r[s]
                if m.get("fits"):
                    cell = " / ".join(fmt(m.get(k), u) for k, u in cols)
                else:
                    cell = "not run" if m.get("skipped_after") else "does not fit"
                line += f" | {cell:>17}"
            print(line)
        print()


def analyse(rows, stopped):
    """Print the tables, the growth exponents, the dominant stage and where each
    stage stopped fitting; return the exponents and the dominant stages."""
    print_table(rows)
    fits = {}
    for s in STAGES:
        fits[s] = {
            "time": exponents(rows, s, "run_s"),
            "time_last3": exponents(rows, s, "run_s", last=3),
            "compile": exponents(rows, s, "compile_s"),
            "peak": exponents(rows, s, "peak_mib", floor=1.0),
            "xla": exponents(rows, s, "xla_mib"),
            "xla_last3": exponents(rows, s, "xla_mib", last=3),
        }
    print("growth exponents (slope of log y vs log n, least squares; points n used):")
    for s in STAGES:
        parts = []
        for key, label in (
            ("time", "time"),
            ("time_last3", "time, last 3"),
            ("peak", "peak RSS >= 1 MiB"),
            ("xla", "XLA buffers"),
            ("xla_last3", "XLA, last 3"),
        ):
            e = fits[s][key]
            val = "-" if e["exponent"] is None else f"{e['exponent']:.2f}"
            parts.append(f"{label} {val} {e['n_used']}")
        print(f"  {s:<9} " + "; ".join(parts))

    dominant = {}
    for key in ("run_s", "peak_mib"):
        for r in reversed(rows):
            ran = {s: r[s][key] for s in STAGES if r[s].get("fits")}
            if ran:
                top = max(ran, key=ran.get)
                dominant[key] = {
                    "N": r["N"],
                    "n": r["n"],
                    "stage": top,
                    "value": ran[top],
                    "share": ran[top] / sum(ran.values()),
                    "stages_run": sorted(ran),
                }
                break
    for key, unit in (("run_s", "s"), ("peak_mib", "MiB")):
        d = dominant.get(key)
        if d:
            print(
                f"largest {key} at n = {d['n']}: {d['stage']} ({d['value']:.4g} "
                f"{unit}, {100 * d['share']:.0f} % of the stages that ran)"
            )
    for s, N in stopped.items():
        print(f"{s} stops fitting at N = {N} (n = {2 * N})")
    if not stopped:
        print("every stage fitted at every size")
    return fits, dominant


def machine():
    mem = Path("/proc/meminfo").read_text() if Path("/proc/meminfo").exists() else ""
    total = re.search(r"MemTotal:\s+(\d+)", mem)
    return {
        "python": platform.python_version(),
        "jax": jax.__version__,
        "platform": platform.platform(),
        "cpus": os.cpu_count(),
        "mem_total_gib": round(int(total.group(1)) / 2**20, 1) if total else None,
        "device": str(jax.devices()[0]),
    }


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default=None, help="N values, e.g. 1,2,4,8,16")
    parser.add_argument(
        "--quick",
        action="store_true",
        help="sizes 1,2,4 and at least 500 samples (not 2000)",
    )
    parser.add_argument("--min-samples", type=int, default=None)
    parser.add_argument("--samples-factor", type=int, default=3)
    parser.add_argument("--states", type=int, default=10_000)
    parser.add_argument("--chunk-size", type=int, default=500)
    parser.add_argument(
        "--time-limit",
        type=float,
        default=300.0,
        help="seconds per (stage, N) subprocess",
    )
    parser.add_argument(
        "--mem-limit-gib",
        type=float,
        default=None,
        help="RSS guard per subprocess (default min(16, 0.75 x available))",
    )
    parser.add_argument(
        "--json",
        default=None,
        help="output (default benchmarks/scaling.json; --quick writes only when given)",
    )
    parser.add_argument(
        "--report",
        metavar="FILE",
        help="no measuring: re-print and re-fit the rows of a saved JSON (rewritten "
        "with the new fits, or written to --json)",
    )
    parser.add_argument(
        "--one", nargs=2, metavar=("STAGE", "N"), help=argparse.SUPPRESS
    )
    parser.add_argument("--work", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.min_samples is None:
        args.min_samples = 500 if args.quick else 2000

    if args.one:
        stage, N = args.one[0], int(args.one[1])
        print(
            "RESULT " + json.dumps(run_one(stage, N, Path(args.work), args)), flush=True
        )
        return

    if args.report:
        saved = json.loads(Path(args.report).read_text())
        print(f"{saved['command']} ({saved['date']}):\n")
        saved["exponents"], saved["dominant"] = analyse(
            saved["rows"], saved["stops_fitting_at_N"]
        )
        Path(args.json or args.report).write_text(json.dumps(saved, indent=2) + "\n")
        return

    sizes = [
        int(s)
        for s in (args.sizes or ("1,2,4" if args.quick else "1,2,4,8,16")).split(",")
    ]
    if args.mem_limit_gib is None:
        avail = re.search(r"MemAvailable:\s+(\d+)", Path("/proc/meminfo").read_text())
        args.mem_limit_gib = round(min(16.0, 0.75 * int(avail.group(1)) / 2**20), 1)
    out_path = args.json or (None if args.quick else str(HERE / "scaling.json"))
    print(
        f"MassSpringChain(N, cubic={CUBIC}, damping={DAMPING}), dt={DT}; sizes "
        f"{sizes}; per subprocess: {args.time_limit:.0f} s, "
        f"{args.mem_limit_gib} GiB RSS",
        flush=True,
    )

    started = time.perf_counter()
    load_start = os.getloadavg()
    rows, stopped = [], {}  # stage -> the N at which it stopped fitting
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        for N in sizes:
            ns = n_samples(N, args.min_samples, args.samples_factor)
            row = {"N": N, "n": 2 * N, "p": n_params(N), "n_samples": ns}
            est = identify_bytes(N, ns)
            row["identify_estimate_gib"] = est / 2**30
            if "identify" in stopped:
                row["experiment"] = {
                    "fits": False,
                    "skipped_after": stopped["identify"],
                }
            elif est > args.mem_limit_gib * 2**30:
                row["experiment"] = {"fits": False, "reason": "identification skipped"}
                stopped["identify"] = N
                row["identify"] = {
                    "fits": False,
                    "reason": (
                        f"a-priori estimate {est / 2**30:.1f} GiB over the "
                        f"{args.mem_limit_gib} GiB guard"
                    ),
                }
            else:
                row["experiment"] = spawn("experiment", N, work, args)
                if not row["experiment"]["fits"]:
                    stopped["identify"] = N
                    row["identify"] = {
                        "fits": False,
                        "reason": "the experiment did not fit",
                    }
            for stage in STAGES:
                if stage in row:
                    pass
                elif stage in stopped:
                    row[stage] = {"fits": False, "skipped_after": stopped[stage]}
                elif NEEDS.get(stage) in stopped:  # gains need K1, the sweep gains
                    row[stage] = {"fits": False, "reason": f"needs {NEEDS[stage]}"}
                    stopped[stage] = N
                else:
                    row[stage] = spawn(stage, N, work, args)
                    if not row[stage]["fits"]:
                        stopped[stage] = N
                m = row[stage]
                what = (
                    f"{m['run_s']:.4g} s (compile {m['compile_s']:.3g} s), "
                    f"peak {m['peak_mib']:.0f} MiB"
                    if m.get("fits")
                    else m.get(
                        "reason",
                        f"not run: stopped fitting at N = {m.get('skipped_after')}",
                    )
                )
                print(f"  N={N:<3} n={2 * N:<3} {stage:<9} {what}", flush=True)
            rows.append(row)

    print()
    fits, dominant = analyse(rows, stopped)

    result = {
        "benchmark": "scaling",
        "date": datetime.date.today().isoformat(),
        "command": "python benchmarks/scaling.py " + " ".join(sys.argv[1:]),
        "system": f"MassSpringChain(N, cubic={CUBIC}, damping={DAMPING}), dt={DT}",
        "time_limit_s": args.time_limit,
        "mem_limit_gib": args.mem_limit_gib,
        "min_samples": args.min_samples,
        "samples_factor": args.samples_factor,
        "rows": rows,
        "exponents": fits,
        "dominant": dominant,
        "stops_fitting_at_N": stopped,
        "wall_s": time.perf_counter() - started,
        "loadavg_start_end": [load_start, os.getloadavg()],
        "machine": machine(),
    }
    if out_path:
        Path(out_path).write_text(json.dumps(result, indent=2) + "\n")
        print(f"wrote {out_path}")


if __name__ == "__main__":
    main()
