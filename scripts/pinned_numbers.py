"""Pin the numbers a refactoring must not change, through the command line only, so that two versions of laenet
(before and after a change, whatever their module layout) can be compared on one machine and one venv.

Pinned: ARPO's solutions (``laenet solve --json``, ζ 0 and 500, every built-in fixed scenario), the baselines'
latencies (``laenet evaluate --json``, rp / gh / hover, 64 episodes), a fixed-seed training (``laenet train``,
8192 slots: the SHA-256 of policy.pt's tensors and of metrics.csv without its timing columns) and the scores of a
reward-design run of the evolutionary designer (``laenet design-reward --designer evolve``, a fixed held-out
secret).  Exact equality is asked for everything; ``--tolerance`` relaxes the trainings' and design scores'
comparison to a relative tolerance on their numbers (for a change that moves floating-point rounding only).

    python scripts/pinned_numbers.py --out before.json          # on the code before a change
    python scripts/pinned_numbers.py --compare before.json      # after it: exit 1 names what differs
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import io
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import torch

TIMING = ("wall_s", "steps_per_s", "sps", "rollout_s", "update_s", "eval_s", "time_s")
SCENARIOS = ("dist-i", "dist-ii", "multi-batch", "fleet-2")


def laenet(*args: str) -> Any:
    env = {**os.environ, "LAENET_HELDOUT_SECRET": "pinned-numbers", "OMP_NUM_THREADS": "1"}
    done = subprocess.run(["laenet", *args], capture_output=True, text=True, env=env, check=False)
    if done.returncode != 0:
        raise SystemExit(f"laenet {' '.join(args)} failed:\n{done.stderr}")
    return json.loads(done.stdout) if "--json" in args else None


def without(data: Any, keys: tuple[str, ...]) -> Any:
    """``data`` without the keys that differ from run to run (versions, wall times, paths)."""
    if isinstance(data, dict):
        return {k: without(v, keys) for k, v in data.items() if k not in keys}
    if isinstance(data, list):
        return [without(v, keys) for v in data]
    return data


def training(folder: Path) -> dict[str, Any]:
    laenet(
        "train", "dist-i", "--reward", "risk_aware", "--steps", "8192", "--envs", "32", "--quiet", "--out", str(folder)
    )
    state = torch.load(folder / "policy.pt", map_location="cpu", weights_only=True)
    digest = hashlib.sha256()

    def walk(value: Any, name: str) -> None:
        if isinstance(value, dict):
            for key in sorted(value):
                walk(value[key], f"{name}.{key}")
        elif isinstance(value, torch.Tensor):
            digest.update(name.encode() + value.detach().contiguous().numpy().tobytes())

    walk(state, "policy")
    rows = list(csv.DictReader(io.StringIO((folder / "metrics.csv").read_text())))
    kept = [{k: v for k, v in row.items() if not any(k.endswith(t) or k == t for t in TIMING)} for row in rows]
    return {"policy_sha256": digest.hexdigest(), "metrics": kept}


def design(folder: Path) -> dict[str, Any]:
    args = ["design-reward", "dist-i", "--designer", "evolve", "--rounds", "2", "--candidates", "2"]
    args += ["--train-steps", "1024", "--envs", "16", "--eval-episodes", "16", "--workers", "1", "--quiet", "--json"]
    summary = laenet(*args, "--out", str(folder))
    return {
        "best": summary["best"]["latency_s"],
        "baseline": summary["baseline"]["latency_s"],
        "rounds": [[row["latency_s"] for row in r["candidates"]] for r in summary["rounds"]],
    }


def record() -> dict[str, Any]:
    out: dict[str, Any] = {}
    volatile = ("laenet_version", "version", "wall_s", "seconds", "scenario_sha256", "run_dir", "out_dir")
    for scenario in SCENARIOS:
        for zeta in ("0", "500"):
            out[f"solve {scenario} zeta={zeta}"] = without(
                laenet("solve", scenario, "--zeta", zeta, "--json"), volatile
            )
        for policy in ("rp", "gh", "hover"):
            report = laenet("evaluate", scenario, "--policy", policy, "--episodes", "64", "--json")
            out[f"evaluate {scenario} {policy}"] = without(report, volatile)
    with tempfile.TemporaryDirectory() as tmp:
        out["train dist-i risk_aware 8192"] = training(Path(tmp) / "run")
        out["design-reward dist-i evolve"] = design(Path(tmp) / "design")
    return out


def close(a: Any, b: Any, tolerance: float) -> bool:
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(close(a[k], b[k], tolerance) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(close(x, y, tolerance) for x, y in zip(a, b))
    try:
        x, y = float(a), float(b)
    except (TypeError, ValueError):
        return a == b
    return x == y or abs(x - y) <= tolerance * max(abs(x), abs(y))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", help="write the pinned numbers to this JSON file")
    parser.add_argument("--compare", help="compare with this JSON file; exit 1 on a difference")
    parser.add_argument("--tolerance", type=float, default=0.0, help="relative tolerance of the trainings' numbers")
    args = parser.parse_args()
    now = record()
    if args.out:
        Path(args.out).write_text(json.dumps(now, indent=1, sort_keys=True) + "\n")
    if args.compare:
        before = json.loads(Path(args.compare).read_text())
        differ = sorted(
            k
            for k in set(before) | set(now)
            if not (
                k in before
                and k in now
                and (
                    close(before[k], now[k], args.tolerance)
                    if k.startswith(("train", "design"))
                    else before[k] == now[k]
                )
            )
        )
        print(json.dumps({"equal": sorted(set(before) & set(now) - set(differ)), "differ": differ}, indent=1))
        sys.exit(1 if differ else 0)


if __name__ == "__main__":
    main()
