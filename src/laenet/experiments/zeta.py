"""Fig. 8: latency and sum of transmit powers against the weight ζ = 100 ... 1000 at 2 MHz (distribution I).

ARPO fixes ``(r, P)`` at the start pose for every ζ; the trajectory policy then flies the evaluator's
episodes.  The static ARPO optimum ``tau*`` at the start pose is reported next to the flown latency.
"""

from __future__ import annotations

import math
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
    save_figure,
    sweep_policy,
    sweep_prefetch,
    within,
    write_csv,
)
from laenet.experiments.executor import Run
from laenet.model.scenario import Scenario, load_scenario
from laenet.optim.arpo import ResourceProblem, arpo

NAME = "zeta"
TITLE = "Weight ζ: latency and sum of powers (Fig. 8)"
ZETAS = tuple(range(100, 1001, 100))
BANDWIDTH_HZ = 2.0e6
ZETA_NEAR_ZERO = 1e-6


def zeta_for_power(problem: ResourceProblem, target_w: float, lo: float = 1e-3, hi: float = 1e5) -> float:
    """The ζ at which ARPO's sum of powers falls to ``target_w`` (bisection on log ζ; the sum falls with ζ)."""
    for _ in range(60):
        mid = math.sqrt(lo * hi)
        lo, hi = (mid, hi) if arpo(problem, mid).sum_power_w > target_w else (lo, mid)
    return hi


def base_scenario() -> Scenario:
    return load_scenario("dist-i").with_users(bandwidth_hz=BANDWIDTH_HZ)


def sweep_points() -> dict[int, tuple[Scenario, str]]:
    base = base_scenario()
    return {z: (base.with_updates(objective={"zeta": float(z)}), f"ζ = {z}") for z in ZETAS}


def prefetch(ctx: Context) -> list[Run]:
    return sweep_prefetch(ctx, sweep_points())


def run(ctx: Context) -> ExperimentResult:
    policy = sweep_policy(ctx)
    points = sweep_points()
    results = policy.evaluate(ctx, points)

    rows: list[dict[str, Any]] = []
    for z, (sc, _) in points.items():
        static = arpo(ResourceProblem.from_scenario(sc), float(z))
        mean_s, ci_s = mean_ci(results[z]["latency_s"])
        rows.append(
            {
                "zeta": z,
                "latency_mean_s": mean_s,
                "latency_ci95_s": ci_s,
                "sum_power_w": float(np.mean(results[z]["sum_power_w"])),
                "objective_mean": float(np.mean(results[z]["objective"])),
                "arpo_tau_s": static.tau_s,
                "arpo_sum_power_w": static.sum_power_w,
            }
        )
    zeta = np.array([r["zeta"] for r in rows])
    latency = np.array([r["latency_mean_s"] for r in rows])
    ci = np.array([r["latency_ci95_s"] for r in rows])
    power = np.array([r["sum_power_w"] for r in rows])

    fig, ax = figure("single", 2.4)
    ax.errorbar(zeta, latency, yerr=ci, color="#d62728", marker="o", ms=3, capsize=2, label="latency")
    ax.set_xlabel("Weight coefficient ζ (W$^{-1}$ s)")
    ax.set_ylabel("Latency (s)", color="#d62728")
    ax.grid(alpha=0.3)
    twin = ax.twinx()
    twin.plot(zeta, power, color="#1f77b4", marker="s", ms=3, label="sum of powers")
    twin.set_ylabel("Sum of transmit powers (W)", color="#1f77b4")
    lines = ax.get_legend_handles_labels(), twin.get_legend_handles_labels()
    ax.legend(lines[0][0] + lines[1][0], lines[0][1] + lines[1][1], loc="center right")
    result = ExperimentResult(
        NAME,
        TITLE,
        figures=[save_figure(fig, ctx.out, f"{NAME}/fig8_zeta")],
        csvs=[write_csv(ctx.out, f"{NAME}/zeta.csv", rows)],
    )

    at = {r["zeta"]: r for r in rows}
    setting = (
        f"dist-i at 2 MHz, 0.1 W; {policy.description}; {ctx.budget.episodes} episodes per point; "
        f"{ctx.resources} resources"
    )
    result.comparisons += [
        Comparison(
            "sum of powers at ζ = 100",
            "≈ 0.20 W",
            fmt(at[100]["sum_power_w"], "W", 3),
            setting,
            value=within(at[100]["sum_power_w"], 0.20),
            tolerance=TOLERANCE_TEXT,
        ),
        Comparison(
            "sum of powers at ζ = 1000",
            "< 0.07 W",
            fmt(at[1000]["sum_power_w"], "W", 3),
            setting,
            value=at[1000]["sum_power_w"] < 0.07,
            tolerance="below the paper's bound",
        ),
        Comparison(
            "latency at ζ = 100",
            "≈ 8.5 s",
            fmt(at[100]["latency_mean_s"], "s"),
            setting,
            value=within(at[100]["latency_mean_s"], 8.5),
            tolerance=TOLERANCE_TEXT,
        ),
        Comparison(
            "latency at ζ = 700",
            "≈ 10 s",
            fmt(at[700]["latency_mean_s"], "s"),
            setting,
            value=within(at[700]["latency_mean_s"], 10.0),
            tolerance=TOLERANCE_TEXT,
        ),
        Comparison(
            "power falls and latency rises with ζ",
            "yes",
            "yes" if bool(np.all(np.diff(power) < 0) and np.all(np.diff(latency) > 0)) else "no",
            setting,
            trend=bool(np.all(np.diff(power) < 0) and np.all(np.diff(latency) > 0)),
        ),
    ]
    result.tables.append(
        {
            "title": "Flown latency and ARPO's static optimum at the start pose",
            "columns": ["ζ", "latency (s)", "sum P (W)", "ARPO τ* at start (s)", "ARPO sum P (W)"],
            "rows": [
                [
                    str(r["zeta"]),
                    pm(r),
                    f"{r['sum_power_w']:.4f}",
                    f"{r['arpo_tau_s']:.2f}",
                    f"{r['arpo_sum_power_w']:.4f}",
                ]
                for r in rows
            ],
        }
    )
    result.settings = {
        "scenario": "dist-i",
        "bandwidth_hz": BANDWIDTH_HZ,
        "zeta": list(ZETAS),
        "policy": policy.description,
        "episodes": ctx.budget.episodes,
    }
    if ctx.resources == "path":
        result.notes.append(
            "Resources: the flown latency and sum of powers are those of path-aware ARPO on the path "
            "flown (--resources path); the two ARPO columns of the table stay the paper's ARPO at "
            "the start pose, for reference."
        )
    problem = ResourceProblem.from_scenario(base_scenario())
    near_zero = arpo(problem, ZETA_NEAR_ZERO)
    z07 = zeta_for_power(problem, 0.07)
    result.notes.append(
        f"Scale of ζ: with ARPO at the start pose the sum of powers is at most {near_zero.sum_power_w:.3f} W for any "
        f"ζ > 0 (τ* = τ_min = {near_zero.tau_s:.2f} s; the users far from the UAV get nearly all of it) and falls to "
        f"0.07 W already at ζ ≈ {z07:.0f} (τ* = {arpo(problem, z07).tau_s:.2f} s), where the paper needs ζ ≈ 1000. "
        "The shape (power falling, latency rising and flattening) is the paper's; why the ζ axis is compressed is "
        "not identified: solving ARPO nearer the users lowers ΣP, a farther pose or a larger payload raises it, and "
        "no ζ > 0 reaches the paper's ≈ 0.20 W at the start pose "
        "(docs/results/reproduction.md#the-ζ-axis-what-was-ruled-out)."
    )
    return result
