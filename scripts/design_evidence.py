"""Table of reward-design runs over loop seeds, with 95 % confidence intervals (docs/results/reward-design.md, reward
design with real models).

Reads the ``summary.json`` and ``journal.jsonl`` of finished ``laenet design-reward`` runs and groups them by
designer, model and answer format (from the journal's settings); over a group's trained candidates it also
gives Kendall's tau between their agreement on the reference flights and minus their latency.  Per group it
prints each run (loop seed, valid answers / answers per round, tokens, time in requests, wall time, best
latency, the ``bottleneck`` baseline on the same final seeds, trainings) and the mean over the runs with the
half width of the Student-t 95 % interval.  With ``--against GROUP`` every group is also compared with that
group (e.g. the evolve designer) seed by seed: the mean of the paired differences of the best latencies.
The wall time of a run is the time from its ``heldout.key`` (written when the run starts) to its
``summary.json`` (written when it ends): a resumed run's is wrong.  ``--save FILE`` writes the records read
from the folders (a JSON list), and ``--records FILE`` adds such a list: runs whose folders are gone.

    python scripts/design_evidence.py [RUN_DIR...] [--records FILE] [--save FILE] [--against evolve/-/code] [--json]
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import scipy.stats

from laenet.design.evaluation import HELDOUT_FILE
from laenet.design.journal import JOURNAL_FILE, SUMMARY_FILE
from laenet.experiments.common import mean_ci


def run_record(folder: Path) -> dict[str, Any]:
    """The numbers of one finished design run in ``folder``."""
    summary = json.loads((folder / SUMMARY_FILE).read_text())
    with open(folder / JOURNAL_FILE, encoding="utf-8") as journal:
        settings = json.loads(journal.readline())["settings"]
    designer = settings["designer"]
    usage = summary["usage"]
    return {
        "run": folder.name,
        "group": f"{designer['designer']}/{designer.get('model', '-')}/{settings['config']['answer']}",
        "seed": settings["config"]["seed"],
        "valid_per_round": [f"{r['valid']}/{r['answers']}" for r in summary["rounds"]],
        "execute_rate": summary["execute_rate"],
        "trained": summary["trained"],
        "answers": summary["answers"],
        "prompt_tokens": usage.get("prompt_tokens", 0),  # no usage: the evolve designer asks no model
        "completion_tokens": usage.get("completion_tokens", 0),
        "request_s": usage.get("seconds", 0.0),
        "wall_s": (folder / SUMMARY_FILE).stat().st_mtime - (folder / HELDOUT_FILE).stat().st_mtime,
        "best": summary["best"]["name"] if summary["best"] else None,
        "best_latency_s": summary["best"]["latency_s"] if summary["best"] else None,
        "bottleneck_latency_s": summary["baseline"]["latency_s"] if summary["baseline"] else None,
        "trainings": summary["trainings"],
        "agreement_latency": [
            [c["agreement"], c["latency_s"]]
            for r in summary["rounds"]
            for c in r["candidates"]
            if c.get("agreement") is not None and c["latency_s"] is not None
        ],
    }


def interval(values: Sequence[float | None]) -> dict[str, float | int] | None:
    """Mean and 95 % half width of the finite values (None where there are none)."""
    finite = [float(v) for v in values if v is not None and np.isfinite(v)]
    if not finite:
        return None
    mean, half = mean_ci(finite)
    return {"mean": mean, "ci95": half, "n": len(finite)}


MEASURES = (
    "execute_rate",
    "prompt_tokens",
    "completion_tokens",
    "request_s",
    "wall_s",
    "best_latency_s",
    "bottleneck_latency_s",
)


def group_table(records: list[dict[str, Any]], against: str | None) -> dict[str, Any]:
    """Per group: its runs, the mean and interval of each measure, and the paired comparisons."""
    groups: dict[str, list[dict[str, Any]]] = {}
    for record in sorted(records, key=lambda r: (r["group"], r["seed"])):
        groups.setdefault(record["group"], []).append(record)
    reference = {r["seed"]: r["best_latency_s"] for r in groups.get(against, [])} if against else {}
    table = {}
    for name, runs in groups.items():
        entry: dict[str, Any] = {"runs": runs, **{m: interval([r[m] for r in runs]) for m in MEASURES}}
        entry["best_minus_bottleneck_s"] = interval(
            [
                r["best_latency_s"] - r["bottleneck_latency_s"]
                for r in runs
                if r["best_latency_s"] is not None and r["bottleneck_latency_s"] is not None
            ]
        )
        pairs = [pair for r in runs for pair in r.get("agreement_latency", [])]
        if len(pairs) >= 3:  # does the agreement on the reference flights (before training) predict the score?
            tau = scipy.stats.kendalltau([a for a, _ in pairs], [-latency for _, latency in pairs])
            entry["agreement_vs_minus_latency"] = {"tau": float(tau.statistic), "p": float(tau.pvalue), "n": len(pairs)}
        if against and name != against:
            paired = [
                r["best_latency_s"] - reference[r["seed"]]
                for r in runs
                if r["best_latency_s"] is not None and reference.get(r["seed"]) is not None
            ]
            entry[f"best_minus_{against}_s"] = interval(paired)
        table[name] = entry
    return table


def shown(value: dict[str, float | int] | None, digits: int = 2) -> str:
    if value is None:
        return "-"
    if value["n"] < 2:
        return f"{value['mean']:.{digits}f} (n=1, no interval)"
    return f"{value['mean']:.{digits}f} ± {value['ci95']:.{digits}f} (n={value['n']})"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="*", type=Path, help="folders of finished design-reward runs")
    parser.add_argument("--records", type=Path, action="append", default=[], help="a JSON list of run records")
    parser.add_argument("--save", type=Path, help="write the records of the folders to this JSON file")
    parser.add_argument("--against", help="group to compare with seed by seed, e.g. evolve/-/code")
    parser.add_argument("--json", action="store_true", help="print the table as one JSON object")
    args = parser.parse_args()
    records = [run_record(folder) for folder in args.runs if (folder / SUMMARY_FILE).is_file()]
    if args.save:
        args.save.write_text(json.dumps(records, indent=1) + "\n")
    for file in args.records:
        records += json.loads(file.read_text())
    table = group_table(records, args.against)
    if args.json:
        print(json.dumps(table, indent=1))
        return
    for name, entry in table.items():
        print(f"## {name}")
        for run in entry["runs"]:
            print(
                f"  seed {run['seed']} ({run['run']}): valid {' / '.join(run['valid_per_round'])}, "
                f"trained {run['trained']}, "
                f"tokens {run['prompt_tokens']} + {run['completion_tokens']}, requests {run['request_s']:.0f} s, "
                f"wall {run['wall_s']:.0f} s, best {run['best']} {run['best_latency_s']:.3f} s, "
                f"bottleneck {run['bottleneck_latency_s']:.3f} s, trainings {run['trainings']}"
            )
        for key, value in entry.items():
            if key == "agreement_vs_minus_latency":
                print(f"  {key}: Kendall tau {value['tau']:.2f} (p = {value['p']:.2g}, {value['n']} candidates)")
            elif key != "runs":
                print(f"  {key}: {shown(value, 0 if key.endswith('tokens') else 3)}")


if __name__ == "__main__":
    main()
