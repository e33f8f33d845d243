"""Fig. 10: latency against the maximum transmit power P^max and the bandwidth B (distribution I, ζ = 0)."""

from __future__ import annotations

from typing import Any

import numpy as np

from laenet.experiments.common import (
    TOLERANCE_TEXT,
    Comparison,
    Context,
    ExperimentResult,
    figure,
    fmt,
    mean_ci,
    pm,
    reduction_percent,
    save_figure,
    sweep_policy,
    sweep_prefetch,
    within,
    write_csv,
)
from laenet.experiments.executor import Run
from laenet.model.scenario import Scenario, load_scenario

NAME = "power_bandwidth"
TITLE = "Maximum power and bandwidth (Fig. 10)"
POWERS_W = (0.1, 0.2, 0.3, 0.4, 0.5)
BANDWIDTHS_HZ = (1.0e6, 2.0e6, 3.0e6)
BANDWIDTH_COLORS = ("#1f77b4", "#ff7f0e", "#2ca02c")


def sweep_points() -> dict[tuple[float, float], tuple[Scenario, str]]:
    base = load_scenario("dist-i")
    return {
        (b, p): (base.with_users(bandwidth_hz=b, max_power_w=p), f"B = {b / 1e6:g} MHz, P = {p:g} W")
        for b in BANDWIDTHS_HZ
        for p in POWERS_W
    }


def prefetch(ctx: Context) -> list[Run]:
    return sweep_prefetch(ctx, sweep_points())


def run(ctx: Context) -> ExperimentResult:
    policy = sweep_policy(ctx)
    results = policy.evaluate(ctx, sweep_points())
    rows: list[dict[str, Any]] = []
    for (b, p), evaluation in results.items():
        latency, ci = mean_ci(evaluation["latency_s"])
        rows.append(
            {
                "bandwidth_mhz": b / 1e6,
                "max_power_w": p,
                "latency_mean_s": latency,
                "latency_ci95_s": ci,
                "unfinished": int(np.sum(evaluation["unfinished"])),
            }
        )
    table = {(r["bandwidth_mhz"], r["max_power_w"]): r for r in rows}

    fig, ax = figure("single", 2.4)
    width = 0.025
    for k, (b, color) in enumerate(zip(BANDWIDTHS_HZ, BANDWIDTH_COLORS)):
        mhz = b / 1e6
        x = np.array(POWERS_W) + (k - 1) * width
        ax.bar(
            x,
            [table[(mhz, p)]["latency_mean_s"] for p in POWERS_W],
            width=width,
            color=color,
            yerr=[table[(mhz, p)]["latency_ci95_s"] for p in POWERS_W],
            capsize=1.5,
            label=f"B = {mhz:g} MHz",
        )
    ax.set_xticks(POWERS_W, [f"{p:g}" for p in POWERS_W])
    ax.set_xlabel("Maximum transmit power $P_n^{max}$ (W)")
    ax.set_ylabel("Latency (s)")
    ax.grid(axis="y", alpha=0.3)
    ax.legend()
    result = ExperimentResult(
        NAME,
        TITLE,
        figures=[save_figure(fig, ctx.out, f"{NAME}/fig10_power_bandwidth")],
        csvs=[write_csv(ctx.out, f"{NAME}/power_bandwidth.csv", rows)],
    )

    setting = f"dist-i, ζ = 0; {policy.description}; {ctx.budget.episodes} episodes per point"
    wide, strong = table[(3.0, 0.1)]["latency_mean_s"], table[(1.0, 0.5)]["latency_mean_s"]
    by_power = all(
        np.all(np.diff([table[(b / 1e6, p)]["latency_mean_s"] for p in POWERS_W]) < 0) for b in BANDWIDTHS_HZ
    )
    by_bandwidth = all(
        np.all(np.diff([table[(b / 1e6, p)]["latency_mean_s"] for b in BANDWIDTHS_HZ]) < 0) for p in POWERS_W
    )
    result.comparisons += [
        Comparison(
            "latency at B = 3 MHz, P^max = 0.1 W",
            "6.48 s",
            fmt(wide, "s"),
            setting,
            value=within(wide, 6.48),
            tolerance=TOLERANCE_TEXT,
        ),
        Comparison(
            "latency at B = 1 MHz, P^max = 0.5 W",
            "10.29 s",
            fmt(strong, "s"),
            setting,
            value=within(strong, 10.29),
            tolerance=TOLERANCE_TEXT,
        ),
        Comparison(
            "bandwidth dominates: 3 MHz / 0.1 W beats 1 MHz / 0.5 W",
            "yes",
            "yes" if wide < strong else "no",
            setting,
            trend=wide < strong,
        ),
        Comparison(
            "latency falls with P^max and with B",
            "yes",
            f"with P^max: {'yes' if by_power else 'no'}, with B: {'yes' if by_bandwidth else 'no'}",
            setting,
            trend=by_power and by_bandwidth,
        ),
    ]
    result.notes.append(
        f"Ours are {reduction_percent(6.48, wide):.0f} % and {reduction_percent(10.29, strong):.0f} % below the "
        f"paper's two values; their ratio is {wide / strong:.2f} here and {6.48 / 10.29:.2f} in the paper."
    )
    result.tables.append(
        {
            "title": "Latency (s, mean ± 95 % CI)",
            "columns": ["P^max (W)", *[f"B = {b / 1e6:g} MHz" for b in BANDWIDTHS_HZ]],
            "rows": [[f"{p:g}", *[pm(table[(b / 1e6, p)]) for b in BANDWIDTHS_HZ]] for p in POWERS_W],
        }
    )
    result.settings = {
        "scenario": "dist-i",
        "powers_w": list(POWERS_W),
        "bandwidths_hz": list(BANDWIDTHS_HZ),
        "policy": policy.description,
        "episodes": ctx.budget.episodes,
    }
    return result
