"""`report.md`: the numbers of `report.json` as tables a reader can check, paper
beside ours, with the disagreements stated."""

from ._constants import STATE_NAMES, TABLE3_ITERATIONS

__all__ = ["report_markdown"]


def _g(x, digits=4) -> str:
    if isinstance(x, str):
        return x
    if x == 0:
        return "0"
    return f"{x:.{digits}g}"


def _table(header, rows) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def _table2_section(t2) -> str:
    rows = []
    for state, r in t2["rows"].items():
        rows.append(
            [
                state,
                _g(r["paper"]["mse"]),
                _g(r["paper"]["vaf"], 6),
                _g(r["one_step"]["mse"]),
                _g(r["one_step"]["vaf"], 8),
                _g(r["free_run"]["mse"]),
                _g(r["free_run"]["vaf"], 6),
                _g(t2["state_variance"][state]),
            ]
        )
    x2 = t2["rows"]["x2"]["paper"]
    implied = x2["mse"] / (1 - x2["vaf"] / 100)
    return (
        _table(
            [
                "state",
                "paper MSE",
                "paper VAF %",
                "ours 1-step MSE",
                "ours 1-step VAF %",
                "ours free-run MSE",
                "ours free-run VAF %",
                "var(state)",
            ],
            rows,
        )
        + f"\nThe paper's x2 row (MSE {_g(x2['mse'])}, VAF {x2['vaf']} %) would need "
        f"var(x2 error) / var(x2) = {_g(1 - x2['vaf'] / 100)}, i.e. var(x2) ~ "
        f"{_g(implied)}, but var(x2) here is {_g(t2['state_variance']['x2'])}: "
        "Table II is not self-consistent (ERRATA note 9). Ours are reported both "
        "one step ahead and in free run; the quadratic structure cannot represent "
        "the cubic springs (ERRATA note 8), which shows in free run.\n"
    )


def _table3_section(t3) -> str:
    ks = t3["iterations"]
    rows = []
    for r in t3["rows"]:
        paper_vals = r.get("paper")
        rows.append(
            [r["name"]]
            + ([_g(v) for v in paper_vals] if paper_vals else ["-"] * 3)
            + [_g(v) for v in r["ours"]]
        )
    head = (
        ["coefficient"]
        + [f"paper k={k}" for k in TABLE3_ITERATIONS]
        + [f"ours k={k}" for k in ks]
    )
    printed = ", ".join(
        f"{b['printed_label']} = {_g(b['paper'][-1])}" for b in t3["b1_as_printed"]
    )
    return _table(head, rows) + f"\n{t3['note']} Printed B1 at k=3000: {printed}.\n"


def _diagnostics_section(diag) -> str:
    out = []
    for conv in ("printed", "table3"):
        d = diag[conv]
        out.append(
            f"- **{conv} convention:** rank {d['rank']} of {d['n_columns']}, "
            f"condition {d['condition']}; collinear: "
            + "; ".join(g["relation"] for g in d["collinear_groups"])
        )
    return "\n".join(out) + "\n\n" + diag["explanation"] + "\n"


def _b0_section(t3) -> str:
    rows = {r["name"]: r["ours"][-1] for r in t3["rows"]}
    lines = []
    for r in range(1, 5):
        b1, b2 = rows[f"b0_{r}1"], rows[f"b0_{r}2"]
        lines.append([f"row {r}", _g(b1), _g(b2), _g(b1 + 0.6 * b2)])
    return _table(
        ["B0", "b0_r1 (ours)", "b0_r2 (ours)", "b0_r1 + 0.6 b0_r2 (identified)"], lines
    )


def _beyond_section(b) -> str:
    rows = []
    for key in ("degree3_unique_B1", "paper_structure"):
        e = b[key]
        v = e["validation"]
        rows.append(
            [key, e["n_params"], e["rank"], _g(e["condition"])]
            + [_g(v[s]["free_run"]["vaf"], 8) for s in STATE_NAMES]
            + [_g(e["B0_relative_error"], 3)]
        )
    ex = b["excitation"]
    return (
        "Identification on a random-phase multisine per channel "
        f"({ex['n_tones']} tones up to {ex['f_max']} Hz, peak {ex['amplitude']}, "
        f"N = {ex['n_samples']}), judged in free run on a second multisine "
        f"({b['convention']} convention). B0 error is relative (Frobenius) to the "
        "exact ZOH discretisation of the linearised plant.\n\n"
        + _table(
            ["structure", "params/state", "rank", "condition"]
            + [f"free-run VAF {s} %" for s in STATE_NAMES]
            + ["B0 rel. error"],
            rows,
        )
    )


def _mean_std(e) -> str:
    return f"{_g(e['mean'], 6)} ± {_g(e['std'], 2)} ({_g(e['truth'], 6)})"


def _noise_section(ns) -> str:
    rows = [
        [
            _g(r["noise_std"]),
            r["forgetting"],
            r["realisations"],
            r["failed"],
            _g(r["B0_bias_rel"], 3),
            _g(r["B0_spread_rel"], 3),
            _mean_std(r["b0_21"]),
        ]
        for r in ns["rows"]
    ]
    return (
        ns["note"]
        + "\n\n"
        + _table(
            [
                "noise std",
                "forgetting",
                "runs",
                "failed",
                "B0 bias (rel.)",
                "B0 spread (rel.)",
                "b0_21 mean ± std (truth)",
            ],
            rows,
        )
    )


def _se(se, factor=1.0) -> str:
    return "undetermined" if se is None else _g(factor * se, 2)


def _greybox_section(gb) -> str:
    fields = list(gb["recovery"]["printed"]["true"])
    rec = gb["recovery"]
    rows = [
        [
            c,
            r["status"],
            r["steps"],
            _g(r["max_relative_error"], 2),
            _g(r["seconds"], 3),
        ]
        for c, r in rec.items()
    ]
    out = [
        gb["method"] + "\n\nNoise-free recovery of Table I from a start 30 % off:\n\n",
        _table(["convention", "status", "steps", "max rel. error", "s"], rows),
    ]
    ny, cov, t3 = gb["noisy"], gb["coverage"], gb["table3_plant"]
    out.append(
        f"\nOne noisy experiment (noise std {_g(ny['noise_std'])}, the first "
        "replicate; the initial state fitted too), and the coverage "
        f"of the nominal 95 % intervals over {cov['replicates']} replicates "
        f"({cov['samples']} samples each, {cov['failed']} failed):\n\n"
    )
    out.append(
        _table(
            ["parameter", "true", "estimate ± 1.96 se", "coverage", "spread / se"],
            [
                [
                    f,
                    _g(ny["true"][f]),
                    f"{_g(ny['estimate'][f], 5)} ± {_se(ny['stderr'][f], 1.96)}",
                    _g(cov["coverage"][f], 3),
                    _g(cov["spread_over_stderr"][f], 3),
                ]
                for f in fields
            ],
        )
    )
    out.append("\nThe plant the paper's Table III model implies:\n\n")
    out.append(
        _table(
            ["parameter", "Table I (printed)", "fitted to Table III's model", "se"],
            [
                [f, _g(t3["start"][f]), _g(t3["fitted"][f], 4), _se(t3["stderr"][f])]
                for f in fields
            ],
        )
    )
    out.append("\n" + t3["finding"] + "\n")
    return "".join(out)


def _matrix(m, digits=4) -> str:
    return "<br>".join("[" + ", ".join(_g(v, digits) for v in row) + "]" for row in m)


def _control_section(report) -> str:
    k1, k2 = report["K1"], report["K2"]
    out = [
        _table(
            ["K1", "value"],
            [
                ["paper (printed)", _matrix(k1["paper"])],
                ["dlqr on Table III (k = 3000)", _matrix(k1["from_table3_matrices"])],
                [
                    "dlqr on our paper-structure model, paper's experiment",
                    _matrix(k1["from_our_paper_experiment_model"]),
                ],
                [
                    "dlqr on our paper-structure model, multisine",
                    _matrix(k1["from_our_multisine_paper_structure_model"]),
                ],
                [
                    "dlqr on our degree-3 model, multisine",
                    _matrix(k1["from_our_degree3_model"]),
                ],
            ],
        ),
        "\nMax |K1 (Table III) - K1 (paper)| = "
        f"{_g(k1['max_abs_error_vs_paper'], 3)}. {k1['note']}\n",
        f"\nK2 (ours, from the printed K1) vs the paper's: max |difference| = "
        f"{_g(k2['max_abs_difference'], 3)}; max |B0^T C_2| = "
        f"{_g(k2['range_of_B0_residual'], 3)}. {k2['note']}\n\n",
        _table(
            ["K2 row", "paper", "ours"],
            [
                [
                    str(i + 1),
                    _matrix([k2["paper"][i]], 3),
                    _matrix([k2["ours_from_printed_k1"][i]], 3),
                ]
                for i in range(2)
            ],
        ),
    ]
    cl = report["closed_loop"]
    out.append(
        f"\n### Closed loop on the true plant ({cl['convention']} convention, "
        f"X0 = {cl['x0']}, {cl['n_steps']} steps)\n\n"
        f"Cost {cl['cost']}. Independent check for the printed K1: cost "
        f"{cl['independent_check']['cost']}, max |u| "
        f"{cl['independent_check']['max_abs_u']}.\n\n"
    )
    out.append(
        _table(
            ["design", "status", "cost", "max abs u1", "max abs u2", "final max abs x"],
            [
                [
                    name,
                    r["status"],
                    _g(r["cost"], 6),
                    _g(r["max_abs_u"][0]),
                    _g(r["max_abs_u"][1]),
                    _g(r["final_max_abs_x"], 3),
                ]
                for name, r in cl["runs"].items()
            ],
        )
    )
    roa = report["region_of_attraction"]
    g = roa["grid"]
    out.append(
        f"\n### Region of attraction ({g['n']}x{g['n']} grid over "
        f"[-{g['extent']}, {g['extent']}]^2 of (x1, x2) at rest, "
        f"{roa['horizon_s']} s; converged = {roa['converged']})\n\n"
    )
    out.append(
        _table(
            ["design", "fraction converged", "within [-4, 4]^2", "statuses"],
            [
                [
                    r["design"],
                    f"{100 * r['fraction']:.1f} %",
                    f"{100 * r['fraction_within_4']:.1f} %",
                    ", ".join(f"{k}: {v}" for k, v in r["counts"].items()),
                ]
                for r in roa["rows"]
            ],
        )
    )
    out.append(f"\nIndependent check: {roa['independent_check']}.\n")
    out.append(f"\n{roa['finding']}\n")
    return "".join(out)


def _tuning_section(report: dict) -> str:
    setup = report["tuning_setup"]
    out = [
        f"Design {setup['design']}. Baseline {setup['baseline']}; tuned: "
        f"{setup['parametrisation']}, {setup['optimizer']}, {setup['iterations']} "
        f"iterations, {setup['n_train']} training, {setup['n_test']} validation and "
        f"{setup['n_test']} test initial states {setup['initial_states']}, "
        f"|u| <= {setup['u_max']}, "
        f"{setup['horizon_s']} s, {setup['convention']} plant, {setup['seeds']} "
        f"seeds. {setup['values']}; {setup['selection']}.\n\n",
        _table(
            [
                "objective",
                "K1 alone",
                "baseline K1 + K2",
                "tuned K1 + K2",
                "improvement (mean +- sd over seeds)",
                "range",
            ],
            [
                [
                    r["objective"],
                    _g(r["baseline_k1"], 5),
                    _g(r["baseline"], 5),
                    _g(r["tuned"], 5),
                    f"{r['improvement_pct']:.2f} +- {r['spread_pct']:.2f} %",
                    f"{r['improvement_pct_range'][0]:.2f} .. "
                    f"{r['improvement_pct_range'][1]:.2f} %",
                ]
                for r in report["tuning"]
            ],
        ),  # fmt: skip
        f"\n{setup['finding']}\n",
    ]
    return "".join(out)


def _output_feedback_section(of: dict) -> str:
    out = [
        f"The sensor measures {', '.join(of['measured'])} with {of['noise_std_m']} m "
        f"noise; the observer: {of['observer']}. Grid {of['grid']}, "
        f"{of['horizon_s']} s; a run is held when max |x_N| < "
        f"{of['held_if_max_abs_final_state_below']}.\n\n",
        _table(
            ["design", "feedback", "fraction held", "statuses"],
            [
                [r["design"], r["feedback"], f"{100 * r['fraction']:.1f} %",
                 ", ".join(f"{k} {v}" for k, v in r["counts"].items())]
                for r in of["rows"]
            ],
        ),  # fmt: skip
        "\nFrom the paper's initial state:\n\n",
        _table(
            ["run", "status", "cost", "max abs(u)", "estimate RMS after 1 s"],
            [
                [name, r["status"], _g(r["cost"], 5), _g(r["max_abs_u"]),
                 ", ".join(f"{k} {_g(v, 3)}"
                           for k, v in r.get("estimate_rms_after_1s", {}).items())]
                for name, r in of["paper_x0_run"].items()
            ],
        ),  # fmt: skip
        f"\n{of['finding']}\n",
    ]
    return "".join(out)


def _adaptive_section(ad: dict) -> str:
    out = [
        f"{ad['scenario']}. Cost: {ad['cost']}. Controllers: "
        + "; ".join(f"{k}: {v}" for k, v in ad["controllers"].items())
        + ".\n\n",
        _table(
            ["change", "controller", "mean cost", "mean cost after the change",
             "max abs(u)", "mean of max abs(u)", "statuses", "final gain error",
             "rejected redesigns"],
            [
                [r["change"], r["controller"], _g(r["mean_cost"], 5),
                 _g(r["mean_cost_after_change"], 4), _g(r["max_abs_u"]),
                 _g(r["mean_max_abs_u"]),
                 ", ".join(f"{k} {v}" for k, v in r["counts"].items()),
                 "" if r["final_gain_error"] is None else _g(r["final_gain_error"], 3),
                 "" if r.get("rejected_redesigns") is None
                 else _g(r["rejected_redesigns"], 3)]
                for r in ad["rows"]
            ],
        ),  # fmt: skip
        f"\n{ad['finding']}\n",
    ]
    tu = ad.get("tuning")
    if tu:
        out.append(
            f"\nTuning the tuner: {tu['parameters']}; objective {tu['objective']}; "
            f"{tu['optimizer']}, {tu['iterations']} iterations, {tu['n_train']} "
            f"training and {tu['n_test']} held-out scenarios per seed.\n\n"
        )
        out.append(_table(
            ["seed", "held-out baseline", "held-out tuned", "change", "forgetting",
             "dither"],
            [
                [s["seed"], _g(s["held_out_baseline"], 4), _g(s["held_out_tuned"], 4),
                 f"{c:+.1f} %", _g(s["forgetting"], 5), _g(s["dither"], 3)]
                for s, c in zip(tu["seeds"], tu["held_out_change_percent"])
            ],
        ))  # fmt: skip
    return "".join(out)


def report_markdown(report: dict) -> str:
    """Render `report` (as written to `report.json`) as Markdown."""
    t = report["timings"]
    parts = [
        "# jaxcmsd: reproduction of the CMSD polynomial identification paper\n",
        f"Generated by `jaxcmsd reproduce` (jaxcmsd {report['versions']['jaxcmsd']}, "
        f"JAX {report['versions']['jax']}, {report['versions']['default_float']}); "
        f"total {t['total']:.1f} s. Every number below comes from this run.\n",
        "## Table II: performance indicators (paper vs ours)\n",
    ]
    for conv in ("printed", "table3"):
        parts.append(f"### {conv} convention\n")
        parts.append(_table2_section(report["table2"][conv]))
    parts.append("## Table III: RLS estimates at the paper's iterations\n")
    parts.append(
        "The printed convention (m2 = 2) gives second-mass coefficients four times "
        "smaller than Table III; the table3 convention (m2 = 0.5) matches them "
        "(ERRATA note 4). Our B0 differs from the paper's in both: see the "
        "diagnostics.\n"
    )
    for conv in ("table3", "printed"):
        parts.append(f"### {conv} convention\n")
        parts.append(_table3_section(report["table3"][conv]))
    parts.append("## Diagnostics of the paper's experiment\n")
    parts.append(_diagnostics_section(report["diagnostics"]))
    parts.append(
        "\nB0 estimated from the paper's experiment (table3 convention, "
        "last iteration):\n\n"
    )
    parts.append(_b0_section(report["table3"]["table3"]))
    parts.append(
        "\n## Beyond the paper: persistently exciting input, degree-3 structure\n"
    )
    parts.append(_beyond_section(report["beyond_paper"]))
    parts.append("\n## Measurement noise and forgetting\n")
    parts.append(_noise_section(report["noise_study"]))
    if "greybox" in report:
        parts.append("\n## Gray-box: the physical parameters from data\n")
        parts.append(_greybox_section(report["greybox"]))
    if "K1" in report:
        parts.append("\n## Control: K1, K2, closed loops (eq. (18), (20), (23))\n")
        parts.append(_control_section(report))
    if "tuning" in report:
        parts.append("\n## Tuning Q, R by gradient descent (test set)\n")
        parts.append(_tuning_section(report))
    if "output_feedback" in report:
        parts.append("\n## Output feedback: an observer on the displacements\n")
        parts.append(_output_feedback_section(report["output_feedback"]))
    if "adaptive" in report:
        parts.append("\n## Adaptive LQR: identify and control in one scan\n")
        parts.append(_adaptive_section(report["adaptive"]))
    parts.append("\n## Figures\n")
    for name, f in report["figures"].items():
        parts.append(f"![{name}]({f})\n")
    parts.append("\n## Timings (s)\n")
    parts.append(_table(["stage", "seconds"], [[k, v] for k, v in t.items()]))
    return "\n".join(parts)
