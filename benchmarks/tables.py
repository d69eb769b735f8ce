"""Write `docs/benchmarks.md`, the documentation's benchmarks page, from the committed
`benchmarks/*.json`.

Every figure on that page comes from a JSON written by one of the benchmark scripts;
nothing on it is typed by hand. Each section says what its script measures (the
script's docstring), gives the main figures of its JSON (ratios against the baseline
measured in the same run, as the JSON records them) and the date and machine the JSON
records. Run from the repository root after a benchmark has rewritten its JSON:

    .venv/bin/python benchmarks/tables.py            # writes docs/benchmarks.md
    .venv/bin/python benchmarks/tables.py --check    # exit 1 if the page is stale

`tests/test_benchmark_tables.py` checks that the committed page is what this script
writes now and that every `benchmarks/*.json` is on it. A new JSON needs a section
here (the script stops on one it does not know).
"""

import argparse
import ast
import hashlib
import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
PAGE = ROOT / "docs" / "benchmarks.md"
COMMAND = ".venv/bin/python benchmarks/tables.py"

# The JSONs below were written before the scripts recorded a date (and some before
# they recorded the machine). What the notes of those runs say is kept here, keyed by
# a digest of the JSON's content: a rerun changes the digest, so a note can never be
# shown beside figures it does not belong to (the page then says "not recorded").
NOTES = {
    "results.json": ("6db710bf6a4c", {"date": "2026-12-15"}),
    "greybox.json": ("05d01e151950", {"date": "2026-12-17"}),
    "scale.json": ("8b9469800efb", {"date": "2026-12-17", "machine": "2 CPUs, idle"}),
    "scale_reproduce.json": ("4d2518b9013a", {"date": "2026-12-23"}),
    "reproduce_profile.json": ("37c9d145f0c3", {"date": "2026-12-24"}),
    "adaptive.json": ("e523999abc7b", {"date": "2026-12-24"}),
    "silverbox.json": ("54cddba9db44", {"date": "2026-12-24"}),
}


def digest(data) -> str:
    """A digest of a JSON's content (not of its bytes: line endings do not count)."""
    text = json.dumps(data, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:12]


# -- numbers ---------------------------------------------------------------------------


def num(x, digits=3) -> str:
    """`x` to `digits` significant figures, exponents written 1.2e-05 -> 1.2e-5."""
    if x is None:
        return "n/a"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, int):
        return str(x)
    text = f"{x:#.{digits}g}".rstrip(".")  # keep the trailing zeros: 1.00, 0.450
    if "e" in text:
        mantissa, exponent = text.split("e")
        text = f"{mantissa}e{int(exponent)}"
    return text


def plain(x) -> str:
    """A setting or a target, as short as it goes: 300.0 -> 300, 0.3 -> 0.3."""
    return f"{x:g}" if isinstance(x, float) else str(x)


def sentence(text: str) -> str:
    """`text` with its first letter in lower case, unless it starts an acronym."""
    if len(text) > 1 and text[1].isupper():
        return text
    return text[:1].lower() + text[1:]


def ratio(x) -> str:
    if x is None:
        return "n/a"
    return f"{x:.1f}x" if abs(x) >= 10 else f"{x:.2f}x"


def met(flag) -> str:
    return "met" if flag else "not met"


def percent(x) -> str:
    return f"{100 * x:.1f} %"


def table(header, rows, align=None) -> list[str]:
    """A Markdown table; `align` is a string of "l" / "r", one per column (the first
    column left, the others right by default)."""
    align = align or "l" + "r" * (len(header) - 1)
    rule = ["---" if a == "l" else "---:" for a in align]
    lines = ["| " + " | ".join(header) + " |", "| " + " | ".join(rule) + " |"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return lines + [""]


# -- provenance ------------------------------------------------------------------------


def docstring(script: str) -> str:
    tree = ast.parse((HERE / script).read_text())
    return ast.get_docstring(tree) or ""


def describe_machine(m: dict) -> str:
    parts = []
    if m.get("platform"):
        parts.append(m["platform"])
    cpus = m.get("cpu_count", m.get("cpus"))
    if cpus:
        parts.append(f"{cpus} CPUs")
    if m.get("mem_total_gib"):
        parts.append(f"{m['mem_total_gib']} GiB")
    if m.get("device"):
        parts.append(f"device {m['device']}")
    versions = [
        f"{name} {m[key]}"
        for name, key in (
            ("Python", "python"),
            ("JAX", "jax"),
            ("jaxlib", "jaxlib"),
            ("SciPy", "scipy"),
            ("NumPy", "numpy"),
        )
        if m.get(key)
    ]
    parts += versions
    if m.get("load_average_start"):
        load = f"load average {m['load_average_start'][0]:.2f} at the start"
        if m.get("load_average_end"):
            load += f", {m['load_average_end'][0]:.2f} at the end"
        parts.append(load)
    if m.get("openblas_num_threads"):
        parts.append(f"OPENBLAS_NUM_THREADS={m['openblas_num_threads']}")
    return ", ".join(parts)


def provenance(name: str, data: dict, command: str) -> list[str]:
    """The lines saying where `benchmarks/NAME` comes from: its command, its date and
    machine as the JSON records them (or as the notes of its run say, marked so)."""
    note = {}
    if name in NOTES and NOTES[name][0] == digest(data):
        note = NOTES[name][1]
    date = data.get("date") or (data.get("machine") or {}).get("date")
    if date is None and "date" in note:
        date = (
            f"{note['date']} (from the notes of the run; the JSON does not record it)"
        )
    machine = data.get("machine")
    if machine:
        where = describe_machine(machine)
    elif "machine" in note:
        where = f"{note['machine']} (from the notes of the run; not in the JSON)"
    else:
        where = "not recorded in the JSON"
    lines = [
        f"- **Data:** `benchmarks/{name}`, written by {command}",
        f"- **Date:** {date or 'not recorded in the JSON'}",
        f"- **Machine:** {where}",
    ]
    if "wall_s" in data:
        lines.append(f"- **Wall time of the run:** {num(data['wall_s'])} s")
    return lines + [""]


def what_it_measures(script: str) -> list[str]:
    """The script's docstring: its summary line as text, the whole in a fold."""
    doc = docstring(script)
    summary = doc.split("\n\n")[0].replace("\n", " ")
    summary = summary.removeprefix("Benchmark: ")
    body = "\n".join("    " + line if line else "" for line in doc.splitlines())
    return [
        f"`benchmarks/{script}`: {sentence(summary)}",
        "",
        f'??? note "What `{script}` measures (its docstring)"',
        "",
        "    ```text",
        body,
        "    ```",
        "",
    ]


# -- the sections ----------------------------------------------------------------------


def plant(r) -> list[str]:
    n = r["batch"]
    return table(
        ["", f"time for {n} trajectories (s)", "ratio"],
        [
            ["jaxcmsd `jit(vmap(simulate_plant))`, run", num(r["jaxcmsd_run_s"]), ""],
            ["jaxcmsd, compile", num(r["jaxcmsd_compile_s"]), ""],
            [
                f"SciPy `solve_ivp(DOP853)` loop (timed on {r['scipy_runs_timed']},"
                f" scaled to {n})",
                num(r["scipy_s_for_batch"]),
                f"**{ratio(r['ratio'])}** (target {plain(r['target_ratio'])}x)",
            ],
        ],
    ) + [
        f"Largest difference between the two sides: {num(r['max_abs_difference'], 2)}"
        f" ({r['n_samples']} samples per trajectory).",
        "",
    ]


def rls(r) -> list[str]:
    padasip = (
        [
            [
                "padasip `FilterRLS`",
                num(r["padasip_s"]),
                ratio(r["padasip_s"] / r["jaxcmsd_s"]),
            ]
        ]
        if r.get("padasip_s")
        else [["padasip `FilterRLS`", "not run (padasip not installed)", ""]]
    )
    best = r["best_formulation"]
    return (
        [f"(a) One problem, {r['problem']}:", ""]
        + table(
            ["", "time (s)", "ratio to jaxcmsd"],
            [
                ["jaxcmsd `jit(rls)`", num(r["jaxcmsd_s"]), ""],
                ["jaxcmsd, compile", num(r["jaxcmsd_compile_s"]), ""],
                [
                    "NumPy, eq. (7) per sample (covariance form)",
                    num(r["numpy_eq7_s"]),
                    f"**{ratio(r['ratio_vs_numpy_eq7'])}**",
                ],
                [
                    "NumPy, information form per sample",
                    num(r["numpy_information_s"]),
                    ratio(r["ratio_vs_numpy_information"]),
                ],
                *padasip,
            ],
        )
        + [
            "Largest difference from eq. (7):"
            f" {num(r['max_abs_difference_vs_eq7'], 2)}.",
            "",
            f"(b) {r['batch']} such problems:",
            "",
        ]
        + table(
            ["formulation", "time (s)"],
            [[f"`{k}`", num(v)] for k, v in r["batch_s"].items()],
        )
        + table(
            [f"the faster (`{best}`)", ""],
            [
                ["sample updates per second", num(r["sample_updates_per_s"])],
                ["GFLOP/s", num(r["gflops"])],
                [
                    "float64 2048x2048 matmul, same run (GFLOP/s)",
                    num(r["matmul_gflops"]),
                ],
                ["fraction of the matmul", f"**{percent(r['fraction_of_matmul'])}**"],
                [
                    "fraction, strict flop count",
                    percent(r["fraction_of_matmul_strict"]),
                ],
            ],
        )
    )


def control(r) -> list[str]:
    d, mc, p = r["dare"], r["monte_carlo"], r["plant"]
    return (
        [f"(a) {d['problems']} random 4x2 DAREs:", ""]
        + table(
            ["", "time (s)", "ratio"],
            [
                ["jaxcmsd `jit(vmap(solve_dare))`", num(d["jax_s"]), ""],
                ["jaxcmsd, compile", num(d["jax_compile_s"]), ""],
                [
                    "SciPy `solve_discrete_are` loop",
                    num(d["scipy_s"]),
                    f"**{ratio(d['ratio'])}**",
                ],
            ],
        )
        + [
            "Largest relative difference of the solutions:"
            f" {num(d['max_relative_error'], 2)}.",
            "",
            "(b) Closed-loop Monte-Carlo on the identified model,"
            f" {mc['states']} states"
            f" x {mc['steps']} steps (statuses: {statuses(mc['statuses'])}):",
            "",
        ]
        + table(
            [
                "formulation",
                "time (s)",
                "GFLOP/s",
                "fraction of the matmul",
                "time over the fused form's",
            ],
            [
                [
                    "`PolynomialClosedLoop.rollout_batch` (fused)",
                    num(mc["fused_s"]),
                    num(mc["fused_gflops"]),
                    f"**{percent(mc['fused_fraction_of_matmul'])}**",
                    "",
                ],
                [
                    "`vmap(rollout_model)` (timed on"
                    f" {mc['vmap_states_timed']}, scaled)",
                    num(mc["vmap_rollout_model_s"]),
                    num(mc["vmap_gflops"]),
                    percent(mc["vmap_fraction_of_matmul"]),
                    "",
                ],
                [
                    f"NumPy, the fused arithmetic (timed on {mc['numpy_steps_timed']}"
                    " steps, scaled)",
                    num(mc["numpy_s"]),
                    "",
                    "",
                    f"**{ratio(mc['ratio_vs_numpy'])}**",
                ],
            ],
        )
        + [
            "Float64 2048x2048 matmul in the same run:"
            f" {num(r['matmul_gflops'])} GFLOP/s;"
            f" fused and generic costs agree to"
            f" {num(mc['max_relative_cost_difference_fused_vs_vmap'], 2)}.",
            "",
            f"(c) The true plant in closed loop, {p['states']} initial states"
            f" (statuses: {statuses(p['statuses'])}):",
            "",
        ]
        + table(
            ["", "time (s)", "ratio"],
            [
                ["jaxcmsd, one `vmap` batch", num(p["vmap_s"]), ""],
                [
                    "jaxcmsd, `lax.map(batch_size=256)`",
                    num(p["lax_map_batch_256_s"]),
                    "",
                ],
                [
                    "jaxcmsd, first call (compile included)",
                    num(p["jax_first_call_s"]),
                    "",
                ],
                [
                    f"SciPy `solve_ivp(DOP853)` loop (timed on {p['scipy_runs_timed']},"
                    " scaled)",
                    num(p["scipy_s_per_trajectory"] * p["states"]),
                    f"**{ratio(p['ratio'])}** (against the faster jaxcmsd row)",
                ],
            ],
        )
    )


def tuning(r) -> list[str]:
    t = r["tuning_step"]
    return (
        [
            f"(a) One tuning step (value and gradient), {t['states']} states x"
            f" {t['horizon_steps']} samples:",
            "",
        ]
        + table(
            ["integrator", "step (s)", "compile (s)"],
            [
                [
                    "`Integrator.fixed_step()` (Tsit5)",
                    num(t["step_s_fixed_tsit5"]),
                    num(t["compile_s_fixed_tsit5"]),
                ],
                [
                    "`Integrator()` (adaptive Dopri8)",
                    num(t["step_s_adaptive_dopri8"]),
                    num(t["compile_s_adaptive_dopri8"]),
                ],
            ],
        )
        + [
            f"The fixed step is **{ratio(t['speedup_vs_adaptive'])}** faster than the"
            f" adaptive one; their values differ by"
            f" {num(t['relative_value_difference'], 2)} (relative). A whole `tune_qr`"
            f" iteration with 1024 held-out states:"
            f" {num(t['tune_qr_iteration_s_with_1024_held_out'])} s.",
            "",
            "(b) Sweep throughput on fake CPU devices:",
            "",
        ]
        + table(
            ["devices", "time (s)", "runs per second", "ratio to 1 device"],
            [
                [
                    s["devices"],
                    num(s["seconds"]),
                    num(s["runs_per_s"]),
                    ratio(s["ratio_to_1_device"]),
                ]
                for s in r["sweep"]
            ],
        )
    )


def statuses(counts: dict) -> str:
    return ", ".join(f"{v} {k}" for k, v in counts.items())


def run_all(data) -> list[str]:
    lines = []
    for key, title, render in (
        ("plant", "batched plant simulation", plant),
        ("rls", "compiled RLS", rls),
        ("control", "DARE, closed-loop Monte-Carlo, true-plant closed loop", control),
        ("tuning", "the Q/R tuning step and sharded sweeps", tuning),
    ):
        if key not in data:
            continue
        r = data[key]
        lines += [f"### `{key}.py`: {title}", ""]
        lines += what_it_measures(f"{key}.py")
        if "wall_s" in r:
            device = f", on {r['device']}" if r.get("device") else ""
            lines += [
                f"Command: `{r.get('command', key)}`"
                f" ({num(r['wall_s'])} s wall{device}).",
                "",
            ]
        lines += render(r)
    return lines


def scaling(data) -> list[str]:
    stages = ("identify", "dare", "gains", "sweep")
    rows = data["rows"]

    def cell(row, stage, value, extra=None):
        s = row.get(stage) or {}
        if not s.get("fits", False):
            return "does not fit"
        text = num(s[value])
        return f"{text} ({num(s[extra])})" if extra else text

    lines = [f"System: `{data['system']}`.", "", "Time in s, run (compile):", ""]
    lines += table(
        ["N", "n", "p", "samples", *stages],
        [
            [
                r["N"],
                r["n"],
                r["p"],
                r["n_samples"],
                *(cell(r, s, "run_s", "compile_s") for s in stages),
            ]
            for r in rows
        ],
    )
    lines += ["Memory in MiB, peak RSS / XLA buffers:", ""]
    lines += table(
        ["N", "n", *stages],
        [
            [
                r["N"],
                r["n"],
                *(
                    f"{cell(r, s, 'peak_mib')} / {cell(r, s, 'xla_mib')}"
                    if (r.get(s) or {}).get("fits")
                    else "does not fit"
                    for s in stages
                ),
            ]
            for r in rows
        ],
    )
    ex = data["exponents"]

    def e(stage, key):
        v = ex.get(stage, {}).get(key)
        return num(v["exponent"], 3) if v else "n/a"

    lines += ["Growth exponents (least-squares slopes of log y against log n):", ""]
    lines += table(
        [
            "stage",
            "time, all n",
            "time, last three n",
            "XLA buffers, all n",
            "XLA buffers, last three n",
            "peak RSS, all n",
            "compile, all n",
        ],
        [
            [
                s,
                e(s, "time"),
                e(s, "time_last3"),
                e(s, "xla"),
                e(s, "xla_last3"),
                e(s, "peak"),
                e(s, "compile"),
            ]
            for s in stages
        ],
    )
    dom = data.get("dominant", {})
    if "run_s" in dom:
        d = dom["run_s"]
        lines += [
            f"Largest stage in time at N = {d['N']}: {d['stage']}"
            f" ({num(d['value'])} s, {percent(d['share'])} of the four);",
        ]
    if "peak_mib" in dom:
        d = dom["peak_mib"]
        lines += [
            f"in memory: {d['stage']} ({num(d['value'])} MiB peak,"
            f" {percent(d['share'])} of the four).",
        ]
    stops = data.get("stops_fitting_at_N") or {}
    lines += [
        "",
        "Stages that stopped fitting (time limit"
        f" {plain(data['time_limit_s'])} s, memory guard"
        f" {plain(data['mem_limit_gib'])} GiB):"
        f" {', '.join(f'{k} at N = {v}' for k, v in stops.items()) or 'none'}.",
        "",
    ]
    return lines


def silverbox(data) -> list[str]:
    t = data["targets"]
    narx = data["jaxcmsd_narx"]
    refined = narx["refined"]
    rows = [
        [
            f"jaxcmsd NARX, least squares ({narx['terms']} of {narx['candidates']}"
            " candidates)",
            num(narx["least_squares"]["full_mV"]),
            num(narx["least_squares"]["no_extrapolation_mV"]),
            narx["terms"],
            "",
        ],
        [
            "jaxcmsd NARX, refined (free-run error)",
            f"**{num(refined['full_mV'])}**",
            f"**{num(refined['no_extrapolation_mV'])}**",
            narx["terms"],
            num(narx["fit_s"]),
        ],
    ]
    peer = data.get("sysidentpy_frols")
    if peer:
        rows.append(
            [
                "SysIdentPy FROLS (its tutorial's settings)",
                num(peer["full_mV"]),
                num(peer["no_extrapolation_mV"]),
                peer["terms"],
                num(peer["fit_s"]),
            ]
        )
    grey = data.get("duffing_greybox")
    if grey:
        rows.append(
            [
                f"`systems.Duffing`, gray box ({grey['parameters']} parameters)",
                num(grey["full_mV"]),
                num(grey["no_extrapolation_mV"]),
                grey["parameters"],
                num(grey["fit_s"]),
            ]
        )
    rows.append(
        [
            "target",
            f"<= {plain(t['full_mV'])}",
            f"<= {plain(t['no_extrapolation_mV'])}",
            f"<= {t['terms']}",
            f"<= {plain(t['fit_s'])}",
        ]
    )
    lines = ["Free-run RMSE on the arrow test part, in mV:", ""]
    lines += table(
        ["model", "full arrow", "without extrapolation", "terms", "fit (s)"], rows
    )
    if peer:
        lines += [
            "Ratios SysIdentPy / jaxcmsd (refined): RMSE"
            f" {ratio(peer['full_mV'] / refined['full_mV'])} on the full arrow,"
            f" {ratio(peer['no_extrapolation_mV'] / refined['no_extrapolation_mV'])}"
            f" without extrapolation; fit time {ratio(peer['fit_s'] / narx['fit_s'])}.",
            "",
        ]
    res = narx.get("residuals", {})
    if res:
        lines += [
            "Where the refined model's error lies (mV): mean error on the test part"
            f" without extrapolation {num(res['no_extrapolation_mean_error_mV'])},"
            " RMS about that mean"
            f" {num(res['no_extrapolation_rms_about_the_mean_mV'])};"
            f" free run on its training record {num(res['training_free_run_mV'])},"
            f" on its validation record {num(res['validation_free_run_mV'])}; a linear"
            " FIR's residual on the test's low-amplitude samples (an estimate of the"
            f" disturbance) {num(res['fir_floor']['residual_rms_mV'])}.",
            "",
        ]
    return lines


def silverbox_variants(data) -> list[str]:
    lines = [f"As the JSON describes them: {data['what']}.", ""]
    lines += table(
        [
            "input lags",
            "input degree <=",
            "candidates",
            "full arrow (mV)",
            "without extrapolation (mV)",
            "validation (mV)",
            "fit (s)",
        ],
        [
            [
                r["settings"]["input_lags"],
                r["settings"]["max_input_degree"],
                r["candidates"],
                num(r["refined"]["full_mV"]),
                num(r["refined"]["no_extrapolation_mV"]),
                num(r["validation_free_run_mV"]),
                num(r["fit_s"]),
            ]
            for r in data["runs"]
        ],
    )
    return lines


def greybox(data) -> list[str]:
    s, b = data["single"], data["batch"]
    sj, ss = s["jaxcmsd"], s["scipy"]
    bj, bs = b["jaxcmsd"], b["scipy"]
    target = f"{plain(data['target_ratio'])}x"
    lines = [
        f"All {len(data['fields'])} parameters of `CMSDParams`, {data['n_samples']}"
        f" samples, starting at {data['start']}.",
        "",
        "(a) One noise-free fit:",
        "",
    ]
    lines += table(
        ["", "time (s)", "iterations", "max rel. error", "ratio SciPy / jaxcmsd"],
        [
            [
                f"SciPy `least_squares({ss['method']})` + `solve_ivp`",
                num(ss["seconds"]),
                f"{ss['njev']} (njev)",
                num(ss["max_relative_error"], 2),
                "",
            ],
            [
                "jaxcmsd `fit_parameters`, warm",
                num(sj["warm_s"]),
                sj["iterations"],
                num(sj["max_relative_error"], 2),
                f"**{ratio(s['ratio_warm'])}** (target {target}:"
                f" {met(s['target_met_warm'])})",
            ],
            [
                "jaxcmsd, first call (compile included)",
                num(sj["first_call_incl_compile_s"]),
                "",
                "",
                f"{ratio(s['ratio_incl_compile'])}"
                f" ({met(s['target_met_incl_compile'])})",
            ],
        ],
    )
    per = s["seconds_per_iteration"]
    lines += [
        f"Per iteration: SciPy {num(per['scipy'])} s, jaxcmsd {num(per['jaxcmsd'])} s.",
        "",
        f"(b) {b['datasets']} noisy datasets (noise std {plain(b['noise_std'])}):",
        "",
    ]
    lines += table(
        [
            "",
            "time (s)",
            "iterations",
            "max rel. error (median)",
            "ratio SciPy / jaxcmsd",
        ],
        [
            [
                "jaxcmsd `jit(vmap(fit))`, run",
                num(bj["run_s"]),
                f"mean {num(bj['iterations_mean'])}, max {bj['iterations_max']};"
                f" {bj['success']}/{b['datasets']} success",
                num(bj["max_relative_error_median"]),
                f"**{ratio(b['ratio_run'])}** ({met(b['target_met_run'])})",
            ],
            [
                "jaxcmsd, compile",
                num(bj["compile_s"]),
                "",
                "",
                f"{ratio(b['ratio_incl_compile'])} with the compile"
                f" ({met(b['target_met_incl_compile'])})",
            ],
            [
                f"SciPy, {bs['fits_timed']} fits timed",
                num(bs["timed_s"]),
                "",
                num(bs["max_relative_error_median"]),
                "",
            ],
            [
                f"SciPy, {b['datasets']} fits **extrapolated**",
                num(bs["batch_s_extrapolated"]),
                "",
                "",
                "",
            ],
        ],
    )
    lines += [
        f"On the {bs['fits_timed']} datasets both fitted, the estimates agree to"
        f" {num(b['max_abs_difference_relative_to_true'], 2)} relative to Table I"
        f" ({num(b['max_abs_difference_over_stderr'], 2)} of jaxcmsd's standard"
        " error).",
        "",
    ]
    return lines


def reproduce_profile(data) -> list[str]:
    cold, warm = data["cold"], data["warm"]
    classes = list(cold["seconds"])
    lines = [
        "Seconds of `jaxcmsd reproduce --processes 1`, by class of profiler sample:",
        "",
    ]
    lines += table(
        ["", "wall", *classes],
        [
            [
                "cold (empty cache)",
                num(cold["wall_s"]),
                *(num(cold["seconds"][c]) for c in classes),
            ],
            [
                "warm",
                num(warm["wall_s"]),
                *(num(warm["seconds"].get(c)) for c in classes),
            ],
        ],
    )
    r = data["ratios"]
    lines += table(
        ["ratio", "of the cold run"],
        [
            ["warm, measured", percent(r["measured_warm_over_cold"])],
            [
                "cold less the compiles the warm run saved",
                percent(r["cold_less_its_saved_compiles_over_cold"]),
            ],
            [
                "warm running + figures + other (the floor for any cache)",
                percent(r["warm_running_figures_other_over_cold"]),
            ],
        ],
    )
    lines += [
        f"Machine-speed probe (`benchmarks/probe.py`) before and after:"
        f" {num(data['probe_s'][0])} s and {num(data['probe_s'][1])} s.",
        "",
    ]
    return lines


def reproduce_cache(c) -> list[str]:
    rows = [
        ["cold", num(c["cold_s"]), "100 %"],
        ["warm", num(c["warm_s"]), f"**{percent(c['warm_over_cold'])}**"],
    ]
    if "warm_jax_only_s" in c:
        rows.append(
            [
                "warm, JAX's own caching alone",
                num(c["warm_jax_only_s"]),
                percent(c["warm_jax_only_over_cold"]),
            ]
        )
    entries = f"{c['cache_entries']} programs cached"
    if "cache_entries_with_callbacks" in c:
        entries += f" ({c['cache_entries_with_callbacks']} with host callbacks)"
    return table(["`jaxcmsd reproduce`", "time (s)", "of cold"], rows) + [
        f"{entries}, {num(c['cache_mb'])} MB.",
        "",
    ]


def scale(data) -> list[str]:
    lines = ["(1) `stream_sweep` throughput:", ""]
    lines += table(
        [
            "configuration",
            "runs",
            "runs per second",
            "ratio to 1 process, 1 device",
            "compile (s)",
            "peak RSS (MB)",
        ],
        [
            [
                k,
                r["runs"],
                num(r["runs_per_s"]),
                ratio(r["ratio"]),
                num(r["compile_s"]),
                num(r["peak_rss_mb"]),
            ]
            for k, r in data["throughput"].items()
        ],
    )
    lines += ["(2) Streaming sweeps of the model:", ""]
    lines += table(
        ["states", "steps", "devices", "time (s)", "runs per second", "peak RSS (MB)"],
        [
            [
                k,
                r["steps"],
                r["devices"],
                num(r["run_s"]),
                num(r["runs_per_s"]),
                num(r["peak_rss_mb"]),
            ]
            for k, r in data["streaming"].items()
        ],
    )
    lines += [
        "Peak memory of the larger over the smaller:"
        f" {num(data['memory_ratio_big_over_tenth'])}.",
        "",
    ]
    if data.get("reproduce_cache"):
        lines += ["(3) The persistent compilation cache:", ""]
        lines += reproduce_cache(data["reproduce_cache"])
    return lines


def scale_reproduce(data) -> list[str]:
    return reproduce_cache(data["reproduce_cache"])


def adaptive(data) -> list[str]:
    jf = data["jaxcmsd"]
    base = data["baseline"]
    rows = []
    for key, r in jf.items():
        label = {
            "float64": "jaxcmsd float64, run (stages unrolled, the default)",
            "float64, diffrax's step": (
                "jaxcmsd float64, run with diffrax's `Tsit5.step`"
            ),
        }.get(key, f"jaxcmsd {key}, run")
        rows.append(
            [label, num(r["samples_per_s_run"]), f"**{ratio(r['ratio_run'])}**"]
        )
        if key == "float64":
            rows.append(
                [
                    "jaxcmsd float64, first call (compile included)",
                    num(r["samples_per_s_incl_compile"]),
                    ratio(r["ratio_incl_compile"]),
                ]
            )
    extrapolated = " (extrapolated)" if base.get("extrapolated") else ""
    rows.append(
        [
            f"baseline: {base['what']}, {base['scenarios_timed']} scenarios"
            f" timed{extrapolated}",
            num(base["samples_per_s"]),
            "1x",
        ]
    )
    nn = data.get("numpy_newton")
    if nn:
        rows.append(
            [
                f"{nn['what']}",
                num(nn["samples_per_s"]),
                ratio(nn["samples_per_s"] / base["samples_per_s"]),
            ]
        )
    lines = [
        f"{data['scenarios']} scenarios x {data['samples_per_scenario']} samples"
        f" ({data['samples']} samples):",
        "",
    ]
    lines += table(
        ["configuration", "samples per second", "ratio to the baseline"], rows
    )
    agree = data["agreement"]
    lines += [
        f"Target {plain(data['target'])}x: {met(data['met'])}"
        f" (with the compile: {met(data['met_incl_compile'])})."
        f" On the {agree['scenarios']} scenarios both ran, the costs agree to"
        f" {num(agree['vs_numpy_newton']['max_relative_cost_difference'], 2)} with the"
        " NumPy loop doing jaxcmsd's redesign and to"
        f" {num(agree['vs_numpy_dare']['max_relative_cost_difference'], 2)} with"
        " SciPy's DARE.",
        "",
    ]
    return lines


def run(script: str, *args: str) -> str:
    """The command that writes a JSON, as Markdown."""
    return f"`{' '.join(['.venv/bin/python', f'benchmarks/{script}', *args])}`"


# Each section: its title, its script, and its JSONs as (file name, renderer, the
# command that writes it; None: the command the JSON records).
SILVERBOX_DATA = "../shared/data/silverbox/SNLS80mV.csv"
SECTIONS = [
    (
        "`run_all.py`: plant, RLS, control, tuning",
        "run_all.py",
        [("results.json", run_all, run("run_all.py"))],
    ),
    (
        "`scaling.py`: how each stage grows with the state dimension",
        "scaling.py",
        [("scaling.json", scaling, None)],
    ),
    (
        "`silverbox.py`: input-output identification on real data",
        "silverbox.py",
        [
            (
                "silverbox.json",
                silverbox,
                run("silverbox.py", "--data", SILVERBOX_DATA, "--json", "FILE"),
            ),
            (
                "silverbox_variants.json",
                silverbox_variants,
                "`benchmarks/silverbox.py`, one run per row (the JSON records each"
                " run's command)",
            ),
        ],
    ),
    (
        "`greybox.py`: gray-box fit of the CMSD's physical parameters",
        "greybox.py",
        [("greybox.json", greybox, run("greybox.py", "--json", "FILE"))],
    ),
    (
        "`adaptive.py`: the adaptive LQR against NumPy + SciPy",
        "adaptive.py",
        [("adaptive.json", adaptive, run("adaptive.py", "--json", "FILE"))],
    ),
    (
        "`scale.py`: processes, devices, streaming, the compilation cache",
        "scale.py",
        [
            ("scale.json", scale, run("scale.py", "--reproduce", "--json", "FILE")),
            (
                "scale_reproduce.json",
                scale_reproduce,
                run("scale.py", "--reproduce-only", "--json", "FILE"),
            ),
        ],
    ),
    (
        "`reproduce_profile.py`: where a cold and a warm `reproduce` spend their time",
        "reproduce_profile.py",
        [
            (
                "reproduce_profile.json",
                reproduce_profile,
                run("reproduce_profile.py", "--json", "FILE"),
            )
        ],
    ),
]

INTRO = """\
# Benchmarks

Each benchmark script in `benchmarks/` times jaxcmsd against a baseline measured
**in the same run** (a SciPy or NumPy loop, SysIdentPy, padasip) and records the
ratio in a JSON file committed beside it; the tables below are generated from those
files. A ratio is the baseline's time over jaxcmsd's (above 1: jaxcmsd is faster)
on the machine of that run; where only part of a baseline was timed and the rest
extrapolated, the row says so. Most runs were on a small 2-core CPU machine, where
timings move by up to about 2x from run to run with the machine's load: read the
figures as orders of magnitude, and the date and machine under each as part of the
figure.

How to run the benchmarks, what each one does in detail, and measurements that no
JSON holds are in `benchmarks/README.md` in the repository. After a rerun, regenerate
this page with `{command}`.
"""


def render() -> str:
    out = [
        f"<!-- Generated by `{COMMAND}` from benchmarks/*.json:"
        " do not edit by hand. -->",
        "",
        INTRO.format(command=COMMAND),
    ]
    known = {name for _, _, parts in SECTIONS for name, _, _ in parts}
    unknown = sorted(p.name for p in HERE.glob("*.json") if p.name not in known)
    if unknown:
        raise SystemExit(
            f"benchmarks/tables.py: no section for benchmarks/{unknown[0]}: add one to"
            " SECTIONS"
        )
    for title, script, parts in SECTIONS:
        out += [f"## {title}", ""]
        if script != "run_all.py":
            out += what_it_measures(script)
        else:
            doc = docstring(script).split("\n\n")[0].replace("\n", " ")
            out += [f"`benchmarks/run_all.py`: {sentence(doc)}", ""]
        for name, render_json, command in parts:
            path = HERE / name
            if not path.is_file():
                continue
            data = json.loads(path.read_text())
            command = command or f"`{data.get('command', f'benchmarks/{script}')}`"
            if len(parts) > 1:
                out += [f"### `{name}`", ""]
            out += provenance(name, data, command.replace("FILE", f"benchmarks/{name}"))
            out += render_json(data)
    text = "\n".join(out)
    while "\n\n\n" in text:
        text = text.replace("\n\n\n", "\n\n")
    return text.rstrip("\n") + "\n"


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--check",
        action="store_true",
        help="write nothing; exit 1 if docs/benchmarks.md is not what it would be",
    )
    args = parser.parse_args(argv)
    text = render()
    if args.check:
        if not PAGE.is_file() or PAGE.read_text() != text:
            print(f"{PAGE.relative_to(ROOT)} is stale: run {COMMAND}", file=sys.stderr)
            return 1
        return 0
    PAGE.write_text(text)
    print(f"wrote {PAGE.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
