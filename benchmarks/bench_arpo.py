"""ARPO throughput: single instances, a batch of instances at once, and the generic SLSQP solver.

Run ``python benchmarks/bench_arpo.py`` (``--help`` for the sizes); prints one JSON object.  Every rate is
the median over ``--repeats`` timed runs after one warm-up run, measured with ``time.perf_counter``.
Instances are dist-i-like: N users placed uniformly in the 1 km square, the UAV at a random pose, the
llava-hr-paper table with random accuracy demands, 1-2 MHz bands, P^max = 0.1 W and zeta uniform in
[100, 1000] (an interior optimum, so the root finder does real work).  Targets (issue "System model and
ARPO"): batched >= 1000x the generic solver, a single instance < 100 us.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from collections.abc import Callable

import numpy as np

from laenet.model.channel import ChannelParams
from laenet.model.scenario import Channel, User, users_to_arrays
from laenet.model.vlm import BUILTIN_PROFILES
from laenet.optim.arpo import (
    ResourceProblem,
    allocate_power,
    allocate_power_single,
    arpo,
    generic_power_allocation,
    select_resolutions,
)


def make_problems(count: int, n_users: int, seed: int) -> tuple[list[ResourceProblem], np.ndarray]:
    rng = np.random.default_rng(seed)
    profile = BUILTIN_PROFILES["llava-hr-paper"]
    channel = ChannelParams.from_config(Channel())
    problems = []
    for _ in range(count):
        users = [
            User(
                position=(rng.uniform(-500, 500), rng.uniform(-500, 500), 0.0),
                queries=int(rng.integers(1, 3)),
                min_accuracy=float(rng.choice([0.5, 0.6, 0.64, 0.67])),
                bandwidth_hz=float(rng.uniform(1e6, 2e6)),
                max_power_w=0.1,
                downlink_s=0.1,
            )
            for _ in range(n_users)
        ]
        pose = np.array([rng.uniform(-500, 500), rng.uniform(-500, 500), rng.uniform(50, 300)])
        problems.append(ResourceProblem.at_pose(users_to_arrays(users), profile, 10.0, channel, pose))
    return problems, rng.uniform(100.0, 1000.0, count)


def stack(problems: list[ResourceProblem]) -> dict[str, np.ndarray]:
    """P2 inputs of every instance at ARPO's resolutions, stacked to arrays (B, N)."""
    rows = []
    for p in problems:
        r = select_resolutions(p)
        rows.append((p.payload(r), p.bandwidth_hz, p.gain, p.gamma(r), p.max_power_w))
    keys = ("payload", "bandwidth", "gain", "gamma", "max_power")
    return {k: np.array([row[i] for row in rows]) for i, k in enumerate(keys)}


def median_time(fn: Callable[[], object], repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--users", type=int, default=4)
    parser.add_argument("--batch", type=int, default=10_000, help="instances solved at once")
    parser.add_argument("--single", type=int, default=2_000, help="instances solved one by one")
    parser.add_argument("--generic", type=int, default=200, help="instances for the SLSQP solver")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    problems, zetas = make_problems(args.batch, args.users, args.seed)
    arrays = stack(problems)
    sigma2 = problems[0].sigma2
    lists = [{k: v[b].tolist() for k, v in arrays.items()} for b in range(args.single)]

    def run_batched() -> object:
        return allocate_power(
            arrays["payload"], arrays["bandwidth"], arrays["gain"], sigma2, arrays["gamma"], arrays["max_power"], zetas
        )

    def run_single() -> object:
        return [
            allocate_power_single(
                x["payload"], x["bandwidth"], x["gain"], sigma2, x["gamma"], x["max_power"], float(zetas[b])
            )
            for b, x in enumerate(lists)
        ]

    def run_arpo() -> object:
        return [arpo(problems[b], float(zetas[b])) for b in range(args.single)]

    def run_generic() -> list[tuple[float, np.ndarray]]:
        return [
            generic_power_allocation(
                arrays["payload"][b],
                arrays["bandwidth"][b],
                arrays["gain"][b],
                sigma2,
                arrays["gamma"][b],
                arrays["max_power"][b],
                float(zetas[b]),
            )
            for b in range(args.generic)
        ]

    t_batched = median_time(run_batched, args.repeats)
    t_single = median_time(run_single, args.repeats)
    t_arpo = median_time(run_arpo, args.repeats)
    t_generic = median_time(run_generic, max(1, args.repeats // 2))

    batched_rate = args.batch / t_batched
    single_rate = args.single / t_single
    arpo_rate = args.single / t_arpo
    generic_rate = args.generic / t_generic

    # the numbers are only worth timing if the solvers agree
    sol = run_batched()
    ref = run_generic()
    tau_gap = max(abs(sol.tau[b] - t) / t for b, (t, _) in enumerate(ref))  # type: ignore[attr-defined]
    obj_gap = max(
        (sol.objective[b] - (t + zetas[b] * p.sum())) / (t + zetas[b] * p.sum())  # type: ignore[attr-defined]
        for b, (t, p) in enumerate(ref)
    )
    interior = float(np.mean(sol.tau > stack_tau_min(arrays, sigma2) * (1 + 1e-9)))  # type: ignore[attr-defined]

    print(
        json.dumps(
            {
                "users_per_instance": args.users,
                "batched": {
                    "instances": args.batch,
                    "seconds": t_batched,
                    "instances_per_s": batched_rate,
                    "us_per_instance": 1e6 / batched_rate,
                },
                "single_allocate_power_single": {
                    "instances": args.single,
                    "solves_per_s": single_rate,
                    "us_per_instance": 1e6 / single_rate,
                },
                "single_arpo_resource_problem": {
                    "instances": args.single,
                    "solves_per_s": arpo_rate,
                    "us_per_instance": 1e6 / arpo_rate,
                },
                "generic_slsqp": {
                    "instances": args.generic,
                    "solves_per_s": generic_rate,
                    "us_per_instance": 1e6 / generic_rate,
                },
                "speedup_batched_vs_generic": batched_rate / generic_rate,
                "speedup_single_vs_generic": single_rate / generic_rate,
                "speedup_arpo_vs_generic": arpo_rate / generic_rate,
                "targets": {
                    "batched_vs_generic_at_least_1000x": batched_rate / generic_rate >= 1000.0,
                    "single_under_100_us": 1e6 / single_rate < 100.0,
                    "arpo_under_100_us": 1e6 / arpo_rate < 100.0,
                },
                "check": {
                    "max_rel_tau_gap_vs_slsqp": tau_gap,
                    "max_rel_objective_excess_vs_slsqp": obj_gap,
                    "fraction_interior_optimum": interior,
                },
                "timing": {
                    "clock": "time.perf_counter",
                    "statistic": "median",
                    "repeats": args.repeats,
                    "warm_up_runs": 1,
                },
                "machine": {
                    "python": platform.python_version(),
                    "numpy": np.__version__,
                    "processor": platform.machine(),
                },
            },
            indent=2,
        )
    )


def stack_tau_min(arrays: dict[str, np.ndarray], sigma2: float) -> np.ndarray:
    rate = arrays["bandwidth"] * np.log2(1.0 + arrays["max_power"] * arrays["gain"] / sigma2)
    return (arrays["payload"] / rate + arrays["gamma"]).max(axis=-1)


if __name__ == "__main__":
    main()
