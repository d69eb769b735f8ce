"""Benchmark: where a cold and a warm `jaxcmsd reproduce` spend their time.

`jaxcmsd reproduce --processes 1` is run twice on a new compilation cache
directory (``JAXCMSD_CACHE_DIR``): cold (the cache empty, then filled) and warm
(every large program found), each under the sampling profiler py-spy (an optional
benchmark dependency: ``pip install py-spy``), 50 samples a second, idle time
included (py-spy merges the samples of every Python thread; the run computes on
one). Every sample is put in one class by the functions on its stack, the first
that matches in this order:

- ``cache load``: reading a compiled program from the persistent cache;
- ``XLA compile``: XLA compiling a program;
- ``lowering``: JAX turning a traced program into StableHLO;
- ``tracing``: JAX tracing Python into a jaxpr;
- ``figures``: matplotlib;
- ``running``: waiting for a compiled program (and eager array operations);
- ``other``: the rest (imports, Python between the calls, writing files).

What the persistent cache can save is the XLA compile: tracing and lowering happen
in every process (a program is looked up by its lowered text), and running the
programs is the reproduction's work. So the cold run less the compiles the warm
run skipped (the cold run's XLA compile and cache loads less the warm run's) is
what a warm run can take at best, and ``warm running + figures + other`` what it
would take even if tracing and lowering were free. The script prints both, as
fractions of the cold run, beside the measured ratio.

Run: `.venv/bin/python benchmarks/reproduce_profile.py [--json F]` (about two
minutes cold and one and a half warm on a 2-core machine; the machine's speed is
probed before and after, `benchmarks/probe.py`).
"""

import argparse
import collections
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
RATE = 50
# (class, names of functions on the stack), first match wins.
CLASSES = (
    ("cache load", ("get_executable_and_time", "deserialize_executable",
                    "_cache_read")),
    ("XLA compile", ("backend_compile", "compile_or_get_cached")),
    ("lowering", ("lower_jaxpr_to_module", "jaxpr_subcomp",
                  "lower_sharding_computation", "_cached_lowering_to_hlo")),
    ("tracing", ("trace_to_jaxpr", "trace_to_jaxpr_dynamic", "_create_pjit_jaxpr",
                 "make_jaxpr", "trace_to_subjaxpr")),
)  # fmt: skip
ORDER = ("cache load", "XLA compile", "lowering", "tracing", "figures", "running",
         "other")  # fmt: skip
_RUNNING = ("_pjit_call_impl", "ExecuteReplicated", "block_until_ready",
            "__array__", "device_get", "_JitWrapper.__call__", "apply_primitive",
            "_value")  # fmt: skip
_FUNC = re.compile(r"^(.*?) \(.*\)$")
_STAGE = re.compile(r"jaxcmsd/paper/(_\w+)\.py")


def classify(frames: list[str]) -> str:
    names = []
    for f in frames:
        m = _FUNC.match(f)
        names.append(m.group(1) if m else f)
    # Every dotted part of every name ("ExecuteReplicated.__call__", "_cpp_pjit.
    # <locals>.cache_miss") and the names themselves.
    tails = {part for n in names for part in n.split(".")} | set(names)
    for cls, markers in CLASSES:
        if any(m in tails for m in markers):
            return cls
    if any("matplotlib" in f for f in frames):
        return "figures"
    if any(m in tails for m in _RUNNING):
        return "running"
    return "other"


def summarise(raw: Path) -> dict:
    """Seconds per class, and per class within each stage of the paper's pipeline
    (the innermost ``jaxcmsd/paper`` module on the stack)."""
    total = collections.Counter()
    stages = collections.defaultdict(collections.Counter)
    for line in raw.read_text().splitlines():
        if not line.strip():
            continue
        stack, n = line.rsplit(" ", 1)
        frames = stack.split(";")
        cls = classify(frames)
        seconds = int(n) / RATE
        total[cls] += seconds
        found = [m.group(1) for f in frames if (m := _STAGE.search(f))]
        stages[found[-1] if found else "(outside the stages)"][cls] += seconds
    return {
        "seconds": {c: round(total[c], 2) for c in ORDER},
        "sampled_s": round(sum(total.values()), 2),
        "by_module": {
            s: {c: round(v, 2) for c, v in sorted(d.items(), key=lambda x: -x[1])}
            for s, d in sorted(stages.items(), key=lambda x: -sum(x[1].values()))
        },
    }


def _probe() -> float:
    out = subprocess.run([sys.executable, str(HERE / "probe.py")], text=True,
                         capture_output=True, check=True).stdout  # fmt: skip
    return float(out.split()[-1])


def profile_run(py_spy: str, exe: Path, cache: Path, out: Path, raw: Path) -> dict:
    env = dict(os.environ, JAXCMSD_CACHE_DIR=str(cache))
    start = time.perf_counter()
    subprocess.run(
        [py_spy, "record", "--idle", "-r", str(RATE), "-f", "raw", "-o", str(raw),
         "--", str(exe), "reproduce", "--processes", "1", "--out", str(out)],
        env=env, check=True, capture_output=True, text=True,
    )  # fmt: skip
    wall = time.perf_counter() - start
    report = json.loads((out / "report.json").read_text())
    return {"wall_s": round(wall, 2), "timings_total_s": report["timings"]["total"],
            **summarise(raw)}  # fmt: skip


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", type=Path, help="write the results here")
    args = parser.parse_args()
    load_start = os.getloadavg()
    py_spy = shutil.which("py-spy") or str(Path(sys.executable).parent / "py-spy")
    if not Path(py_spy).exists():
        sys.exit("reproduce_profile.py needs py-spy: pip install py-spy")
    exe = Path(sys.executable).parent / "jaxcmsd"
    if not exe.exists():
        sys.exit(f"reproduce_profile.py needs the jaxcmsd command next to "
                 f"{sys.executable} (pip install -e .)")  # fmt: skip
    with tempfile.TemporaryDirectory(prefix="jaxcmsd-profile-") as tmp:
        tmp = Path(tmp)
        probe_before = _probe()
        cold = profile_run(py_spy, exe, tmp / "cache", tmp / "cold", tmp / "cold.txt")
        warm = profile_run(py_spy, exe, tmp / "cache", tmp / "warm", tmp / "warm.txt")
        probe_after = _probe()
    c, w = cold["seconds"], warm["seconds"]
    # Every compile the warm run skipped is the cold run's compile less what the
    # warm run still compiled (small programs below the cache's threshold).
    saved = c["XLA compile"] - w["XLA compile"] + c["cache load"] - w["cache load"]
    bounds = {
        "measured_warm_over_cold": round(warm["wall_s"] / cold["wall_s"], 3),
        "cold_less_its_saved_compiles_over_cold": round(
            (cold["sampled_s"] - saved) / cold["sampled_s"], 3),
        "warm_running_figures_other_over_cold": round(
            (w["running"] + w["figures"] + w["other"]) / cold["sampled_s"], 3),
    }  # fmt: skip
    result = {"probe_s": [probe_before, probe_after], "cold": cold, "warm": warm,
              "ratios": bounds}  # fmt: skip
    print(f"probe {probe_before:.2f} s before, {probe_after:.2f} s after")
    print(f"{'seconds':14s} {'cold':>8s} {'warm':>8s}")
    for k in ORDER:
        print(f"{k:14s} {c[k]:8.1f} {w[k]:8.1f}")
    print(f"{'sampled':14s} {cold['sampled_s']:8.1f} {warm['sampled_s']:8.1f}")
    print(f"{'wall':14s} {cold['wall_s']:8.1f} {warm['wall_s']:8.1f}")
    for k, v in bounds.items():
        print(f"{k}: {v:.3f}")
    if args.json:
        from _machine import machine  # beside this script; imports jax and scipy

        result["machine"] = machine(load_start, os.getloadavg())
        args.json.write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
