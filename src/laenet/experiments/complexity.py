"""§VI: ARPO's solve time against the number of users N = 2 ... 1024.

Single instances (:func:`laenet.optim.arpo.arpo`, resolution step + Proposition 1 on Python floats) and a batch of
instances solved at once by the vectorised :func:`laenet.optim.arpo.allocate_power`, on random layouts with
ζ > 0 so that the bisection runs.  The paper's bound is ``O((log(1/ε) + L + 1) N)``: linear in N.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from matplotlib.ticker import NullFormatter

from laenet.experiments.common import Comparison, Context, ExperimentResult, figure, save_figure, write_csv
from laenet.experiments.executor import Run
from laenet.experiments.tasks import scenario_params, timing_task
from laenet.model.scenario import load_scenario

NAME = "complexity"
TITLE = "ARPO complexity (§VI)"
ZETA = 100.0
INSTANCES = 8  # distinct random layouts per N, cycled through
FIT_FROM_USERS = 16  # below this, constant per-call overheads dominate


def run(ctx: Context) -> ExperimentResult:
    base = scenario_params(load_scenario("random"))
    b = ctx.budget
    runs = [
        Run(
            timing_task,
            {
                "scenario": base,
                "users": n,
                "zeta": ZETA,
                "seed": 0,
                "instances": INSTANCES,
                "repeats": b.complexity_repeats,
                "batch": b.complexity_batch,
            },
            f"time ARPO, N = {n}",
        )
        for n in b.complexity_users
    ]
    rows: list[dict[str, Any]] = ctx.map(runs)
    users = np.array([r["users"] for r in rows], dtype=np.float64)
    single = np.array([r["arpo_s"] for r in rows])
    batched = np.array([r["batch_per_instance_s"] for r in rows])
    fit = users >= FIT_FROM_USERS
    slope = float(np.polyfit(np.log(users[fit]), np.log(single[fit]), 1)[0]) if fit.sum() >= 2 else float("nan")
    slope_batch = float(np.polyfit(np.log(users[fit]), np.log(batched[fit]), 1)[0]) if fit.sum() >= 2 else float("nan")

    fig, ax = figure("single", 2.4)
    ax.loglog(users, 1e3 * single, marker="o", ms=3, color="#d62728", label="ARPO, one instance")
    ax.loglog(
        users,
        1e3 * batched,
        marker="s",
        ms=3,
        color="#1f77b4",
        label=f"batched, per instance ({rows[0]['batch_instances']} at once)",
    )
    ax.loglog(users, 1e3 * single[-1] * users / users[-1], ls=":", color="0.4", label="∝ N")
    ax.set_xscale("log", base=2)
    ax.set_xticks(users, [str(int(n)) for n in users])
    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.set_xlabel("Number of users N")
    ax.set_ylabel("Solve time (ms)")
    ax.grid(alpha=0.3, which="both")
    ax.legend()
    table_rows = [
        {k: r[k] for k in ("users", "arpo_s", "arpo_s_min", "batch_instances", "batch_per_instance_s")} for r in rows
    ]
    result = ExperimentResult(
        NAME,
        TITLE,
        figures=[save_figure(fig, ctx.out, f"{NAME}/complexity")],
        csvs=[write_csv(ctx.out, f"{NAME}/complexity.csv", table_rows)],
    )
    result.comparisons.append(
        Comparison(
            "growth of ARPO's solve time with N",
            "O((log(1/ε) + L + 1) N), linear",
            f"∝ N^{slope:.2f} (one instance), N^{slope_batch:.2f} (batched), fitted for N ≥ {FIT_FROM_USERS}",
            f"random layouts, ζ = {ZETA:g}, median of {b.complexity_repeats} solves; {rows[0]['machine']}",
            trend=bool(slope > 0) if np.isfinite(slope) else None,
            value=bool(abs(slope - 1.0) <= 0.3) if np.isfinite(slope) else None,
            tolerance="exponent 1 ± 0.3",
        )
    )
    result.tables.append(
        {
            "title": "Solve time (µs)",
            "columns": ["N", "one instance (µs)", "batched, per instance (µs)"],
            "rows": [
                [str(r["users"]), f"{1e6 * r['arpo_s']:.1f}", f"{1e6 * r['batch_per_instance_s']:.1f}"] for r in rows
            ],
        }
    )
    result.settings = {
        "resources": "start whatever --resources (the solve time of the paper's ARPO at one pose)",
        "users": list(b.complexity_users),
        "zeta": ZETA,
        "repeats": b.complexity_repeats,
        "batch": b.complexity_batch,
        "machine": rows[0]["machine"],
    }
    result.notes.append(
        "Timings run in the executor's workers, in parallel with each other; they are cached "
        "with the other runs, so a resumed reproduction shows the times of the first machine."
    )
    return result
