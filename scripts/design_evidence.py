"""Table and figure of reward-design runs over loop seeds, with 95 % confidence intervals
(docs/results/reward-design.md: reward design with real models; the designers compared).

Reads the ``summary.json`` and ``journal.jsonl`` of finished ``laenet design-reward`` runs and groups them by
scenario and designer (from the journal's settings: ``evolve``, ``numeric``, ``hybrid/MODEL/share S``,
``llm/MODEL/ANSWER``); over a group's trained candidates it also gives Kendall's tau between their agreement on
the reference flights and minus their latency.  Per group it prints each run (loop seed, valid answers /
answers per round, tokens, time in requests, wall time, best latency, the ``bottleneck`` baseline on the same
final seeds, trainings, endpoint failures) and the mean over the runs with the half width of the Student-t
95 % interval.  With ``--against GROUP`` every group is also compared with that group of the same scenario
(e.g. ``evolve``) seed by seed: the mean of the paired differences of the best latencies, and the trainings
each run needed until a round candidate scored at or below that group's final best of the same seed (its
``trainings_to_reach``; the round scores are single-seed scores of the round seed, the final best a mean
over the final seeds).  ``--figure FILE`` draws the best round score so far against the trainings, the mean
over the seeds of each group, one panel per scenario.  The wall time of a run is the time from its
``heldout.key`` (written when the run starts) to its ``summary.json`` (written when it ends): a resumed run's
is wrong.  ``--save FILE`` writes the records read from the folders (a JSON list), and ``--records FILE`` adds
such a list: runs whose folders are gone.  For a hybrid run the plain listing also says how many of the
search's candidates of each round hold a term shape the model introduced, and which of them the winner holds.
``--full`` tabulates the winners trained at the full budget against ``bottleneck``, paired by seed (``--save``
then writes their records).

    python scripts/design_evidence.py [RUN_DIR...] [--records FILE] [--save FILE] [--against evolve] \\
        [--figure FILE.png] [--json | --markdown]
    python scripts/design_evidence.py --full FOLDER_OR_RECORDS [--save FILE]
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import scipy.stats

from laenet.design.designers.terms import GENES, shape_of, spec_of_answer
from laenet.design.evaluation import HELDOUT_FILE
from laenet.design.journal import BASELINE, JOURNAL_FILE, SUMMARY_FILE
from laenet.experiments.common import mean_ci


def group_name(settings: dict[str, Any]) -> str:
    """A run's group: its designer, with the model and the share or answer kind where it has them."""
    designer = settings["designer"]
    name = designer["designer"]
    if name == "hybrid":
        return f"hybrid/{designer['model']['model']}/share {designer['llm_share']:g}"
    if name == "llm":
        return f"llm/{designer.get('model', '-')}/{settings['config']['answer']}"
    return str(name)


def best_so_far(journal: list[dict[str, Any]]) -> list[float | None]:
    """After each training of the run (in the order they finished), the best round score so far (None before
    the first): the trainings of the final selection and of the baseline add no new round score."""
    seed = int(journal[0]["settings"]["config"]["seed"])
    curve: list[float | None] = []
    best: float | None = None
    for event in journal:
        if event["event"] != "training":
            continue
        outcome = event["outcome"]
        in_round = outcome["candidate"] != BASELINE and outcome["key"] == f"{outcome['candidate']}/s{seed}"
        if in_round and outcome["latency_s"] is not None:
            best = outcome["latency_s"] if best is None else min(best, outcome["latency_s"])
        curve.append(best)
    return curve


def scores_by_source(folder: Path, journal: list[dict[str, Any]]) -> dict[str, list[float | None]]:
    """A hybrid run's round scores by who wrote the slot (``model`` or ``numeric``: each round request's
    ``sources``; a slot's score is its last attempt's, None when none trained); empty for the other designers."""
    seed = int(journal[0]["settings"]["config"]["seed"])
    scores = {
        e["outcome"]["candidate"]: e["outcome"]["latency_s"]
        for e in journal
        if e["event"] == "training" and e["key"] == f"{e['outcome']['candidate']}/s{seed}"
    }
    out: dict[str, list[float | None]] = {}
    for event in journal:
        if event["event"] != "request" or "c" in event["key"]:  # a round's request (a repair's key is r1c2a1)
            continue
        for slot, source in enumerate(json.loads((folder / event["file"]).read_text())["prompt"].get("sources", [])):
            name = f"{event['key']}c{slot}"
            attempts = sorted(k for k in scores if k == name or k.startswith(f"{name}a"))
            out.setdefault(source, []).append(scores[attempts[-1]] if attempts else None)
    return out


def model_shapes(folder: Path, journal: list[dict[str, Any]], best: str | None) -> dict[str, Any]:
    """What the search of a hybrid run took up from the model: per round, how many of the search's candidates
    hold a term shape (:func:`~laenet.design.designers.terms.shape_of`, no gene's) that the model's answers of
    an earlier round introduced, and the model's shapes in the winner (a round candidate ``rRcS``); empty for
    the other designers."""
    genes = {shape_of(gene.term) for gene in GENES.values()}
    introduced: set[str] = set()
    per_round: list[str] = []
    answers: dict[str, tuple[str, Any]] = {}
    for event in journal:
        if event["event"] != "request" or "c" in event["key"]:  # a round's request, not a repair's
            continue
        prompt = json.loads((folder / event["file"]).read_text())
        sources = prompt["prompt"].get("sources")
        if sources is None or prompt["prompt"].get("designer") != "hybrid":
            return {}
        specs = [spec_of_answer(text) for text in prompt["responses"]]
        searched = [spec for spec, source in zip(specs, sources) if source == "numeric" and spec is not None]
        held = sum(1 for spec in searched if any(shape_of(t) in introduced for t in spec.terms))
        per_round.append(f"{held}/{len(searched)}")
        for slot, (spec, source) in enumerate(zip(specs, sources)):
            answers[f"{event['key']}c{slot}"] = (source, spec)
        for spec, source in zip(specs, sources):
            if source == "model" and spec is not None:
                introduced |= {shape_of(t) for t in spec.terms} - genes
    source, spec = answers.get(best or "", (None, None))
    return {
        "search_holding_model_shapes": per_round,
        "winner_source": source,
        "winner_model_shapes": [] if spec is None else [shape_of(t) for t in spec.terms if shape_of(t) in introduced],
    }


def run_record(folder: Path) -> dict[str, Any]:
    """The numbers of one finished design run in ``folder``."""
    summary = json.loads((folder / SUMMARY_FILE).read_text())
    journal = [json.loads(line) for line in (folder / JOURNAL_FILE).read_text(encoding="utf-8").splitlines()]
    settings = journal[0]["settings"]
    usage = summary["usage"]
    return {
        "run": folder.name,
        "scenario": settings["scenario"]["name"],
        "group": group_name(settings),
        "seed": settings["config"]["seed"],
        "valid_per_round": [f"{r['valid']}/{r['answers']}" for r in summary["rounds"]],
        "execute_rate": summary["execute_rate"],
        "trained": summary["trained"],
        "answers": summary["answers"],
        "prompt_tokens": usage.get("prompt_tokens", 0),  # no usage: the searches ask no model
        "completion_tokens": usage.get("completion_tokens", 0),
        "request_s": usage.get("seconds", 0.0),
        "wall_s": (folder / SUMMARY_FILE).stat().st_mtime - (folder / HELDOUT_FILE).stat().st_mtime,
        "best": summary["best"]["name"] if summary["best"] else None,
        "best_latency_s": summary["best"]["latency_s"] if summary["best"] else None,
        "bottleneck_latency_s": summary["baseline"]["latency_s"] if summary["baseline"] else None,
        "trainings": summary["trainings"],
        "endpoint_failures": sum(1 for e in journal if e["event"] == "request" and e.get("note")),
        "best_so_far": best_so_far(journal),
        "scores_by_source": scores_by_source(folder, journal),
        "model_shapes": model_shapes(folder, journal, summary["best"]["name"] if summary["best"] else None),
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


def trainings_to_reach(curve: Sequence[float | None], target: float) -> int | None:
    """The number of trainings after which the best round score so far is at or below ``target``."""
    return next((i + 1 for i, v in enumerate(curve) if v is not None and v <= target), None)


MEASURES = (
    "execute_rate",
    "prompt_tokens",
    "completion_tokens",
    "request_s",
    "wall_s",
    "best_latency_s",
    "bottleneck_latency_s",
    "trainings",
)


def group_table(records: list[dict[str, Any]], against: str | None) -> dict[str, Any]:
    """Per scenario and group: its runs, the mean and interval of each measure, and the paired comparisons."""
    groups: dict[str, list[dict[str, Any]]] = {}
    for record in sorted(records, key=lambda r: (r.get("scenario", "-"), r["group"], r["seed"])):
        groups.setdefault(f"{record.get('scenario', '-')}: {record['group']}", []).append(record)
    table = {}
    for name, runs in groups.items():
        scenario = runs[0].get("scenario", "-")
        entry: dict[str, Any] = {"runs": runs, **{m: interval([r.get(m) for r in runs]) for m in MEASURES}}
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
        reference = {r["seed"]: r for r in groups.get(f"{scenario}: {against}", [])} if against else {}
        if reference:
            paired = [
                r["best_latency_s"] - reference[r["seed"]]["best_latency_s"]
                for r in runs
                if r["best_latency_s"] is not None and reference.get(r["seed"], {}).get("best_latency_s") is not None
            ]
            entry[f"best_minus_{against}_s"] = interval(paired) if name != f"{scenario}: {against}" else None
            reach = []
            for r in runs:
                ref = reference.get(r["seed"])
                if ref is not None and ref["best_latency_s"] is not None and "best_so_far" in r:
                    needed = trainings_to_reach(r["best_so_far"], ref["best_latency_s"])
                    reach.append({"seed": r["seed"], "trainings": needed, "of_reference": ref["trainings"]})
            entry[f"trainings_to_reach_{against}"] = reach
        table[name] = entry
    return table


def shown(value: dict[str, float | int] | None, digits: int = 2) -> str:
    if value is None:
        return "-"
    if value["n"] < 2:
        return f"{value['mean']:.{digits}f} (n=1, no interval)"
    return f"{value['mean']:.{digits}f} ± {value['ci95']:.{digits}f} (n={value['n']})"


def markdown(table: dict[str, Any], against: str | None) -> str:
    """The table as Markdown: a row per scenario and group, the seeds' values in brackets."""
    head = [
        "scenario: group",
        "runs",
        "best latency (s)",
        f"best minus {against} (s), paired by seed" if against else "",
        f"trainings to reach {against}'s final best" if against else "",
        "best minus bottleneck (s)",
        "tokens (prompt + completion) a run",
        "wall time a run (s)",
        "round scores (s) of the model's / the search's candidates: mean (best), all seeds",
    ]
    head = [h for h in head if h]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]

    def seeds(runs: list[dict[str, Any]], key: str, digits: int = 2) -> str:
        return ", ".join("-" if r.get(key) is None else f"{r[key]:.{digits}f}" for r in runs)

    for name, entry in table.items():
        runs = entry["runs"]
        row = [name, str(len(runs)), f"{shown(entry['best_latency_s'])} ({seeds(runs, 'best_latency_s')})"]
        if against:
            row.append(shown(entry.get(f"best_minus_{against}_s")))
            reach = entry.get(f"trainings_to_reach_{against}", [])
            row.append(", ".join(f"{v['trainings'] or 'not'} of {v['of_reference']}" for v in reach) or "-")
        row.append(shown(entry["best_minus_bottleneck_s"]))
        tokens = [f"{r['prompt_tokens']} + {r['completion_tokens']}" for r in runs]
        row.append(", ".join(tokens) if any(r["prompt_tokens"] for r in runs) else "none")
        row.append(seeds(runs, "wall_s", 0))
        by_source = [
            [v for r in runs for v in r.get("scores_by_source", {}).get(source, []) if v is not None]
            for source in ("model", "numeric")
        ]
        row.append(
            " / ".join(f"{np.mean(v):.2f} ({min(v):.2f}; {len(v)})" for v in by_source) if all(by_source) else "-"
        )
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def full_records(source: Path) -> list[dict[str, Any]]:
    """The full-budget evaluations: from a folder, each ``laenet evaluate --json`` output named
    ``SCENARIO-LABEL-sSEED.eval.json`` (with its training's ``.train.json`` beside it, when there), or a JSON
    list saved from such a folder with ``--save``."""
    if source.is_file():
        return list(json.loads(source.read_text()))
    records = []
    for file in sorted(source.glob("*.eval.json")):
        stem = file.name.removesuffix(".eval.json")
        rest, _, seed = stem.rpartition("-s")
        scenario = "-".join(rest.split("-")[:2])
        evaluation = json.loads(file.read_text())
        train = source / f"{stem}.train.json"
        training = json.loads(train.read_text()) if train.is_file() and train.stat().st_size else {}
        records.append(
            {
                "run": stem,
                "scenario": scenario,
                "label": rest[len(scenario) + 1 :],
                "seed": int(seed),
                "latency_mean_s": evaluation["latency_mean_s"],
                "latency_ci95_s": evaluation["latency_ci95_s"],
                "episodes": evaluation["episodes"],
                "steps": training.get("steps"),
                "train_wall_s": training.get("wall_s"),
            }
        )
    return records


def full_budget(records: list[dict[str, Any]]) -> str:
    """The winners trained at the full budget as Markdown: per scenario and reward the mean latency over the
    training seeds with its 95 % interval, and the difference to ``bottleneck`` paired by seed."""
    scores: dict[tuple[str, str], dict[int, float]] = {}
    for record in records:
        scores.setdefault((record["scenario"], record["label"]), {})[int(record["seed"])] = record["latency_mean_s"]
    lines = ["| scenario | reward | seeds | latency (s), mean over seeds | minus bottleneck (s), paired by seed |"]
    lines.append("|---|---|---|---|---|")
    for (scenario, label), by_seed in sorted(scores.items()):
        base = scores.get((scenario, BASELINE), {})
        paired = [v - base[s] for s, v in by_seed.items() if s in base] if label != BASELINE else []
        values = ", ".join(f"{by_seed[s]:.3f}" for s in sorted(by_seed))
        lines.append(
            f"| {scenario} | {label} | {len(by_seed)} | {shown(interval(list(by_seed.values())), 3)} ({values}) "
            f"| {shown(interval(paired), 3) if paired else '-'} |"
        )
    return "\n".join(lines)


def figure(records: list[dict[str, Any]], path: Path) -> None:
    """Best round score so far against trainings: the mean over the seeds of each group, a panel per scenario."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenarios = sorted({r.get("scenario", "-") for r in records})
    fig, axes = plt.subplots(1, len(scenarios), figsize=(6 * len(scenarios), 4), squeeze=False)
    for ax, scenario in zip(axes[0], scenarios):
        groups: dict[str, list[list[float | None]]] = {}
        for r in records:
            if r.get("scenario", "-") == scenario and r.get("best_so_far"):
                groups.setdefault(r["group"], []).append(r["best_so_far"])
        for group, curves in sorted(groups.items()):
            length = min(len(c) for c in curves)
            values = np.array([[np.nan if v is None else v for v in c[:length]] for c in curves], dtype=float)
            ax.plot(np.arange(1, length + 1), np.nanmean(values, axis=0), label=f"{group} ({len(curves)} seeds)")
        ax.set_title(scenario)
        ax.set_xlabel("trainings")
        ax.set_ylabel("best round score so far (s)")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("runs", nargs="*", type=Path, help="folders of finished design-reward runs")
    parser.add_argument("--records", type=Path, action="append", default=[], help="a JSON list of run records")
    parser.add_argument("--save", type=Path, help="write the records of the folders to this JSON file")
    parser.add_argument("--against", help="group to compare with seed by seed, e.g. evolve")
    parser.add_argument("--figure", type=Path, help="draw the best score so far against trainings (PNG, PDF, SVG)")
    parser.add_argument("--json", action="store_true", help="print the table as one JSON object")
    parser.add_argument("--markdown", action="store_true", help="print the summary table as Markdown")
    parser.add_argument(
        "--full",
        type=Path,
        help="folder of full-budget evaluations (or their records saved with --save): print their table and stop",
    )
    args = parser.parse_args()
    if args.full:
        full = full_records(args.full)
        if args.save:
            args.save.write_text(json.dumps(full, indent=1) + "\n")
        print(full_budget(full))
        return
    records = [run_record(folder) for folder in args.runs if (folder / SUMMARY_FILE).is_file()]
    if args.save:
        args.save.write_text(json.dumps(records, indent=1) + "\n")
    for file in args.records:
        records += json.loads(file.read_text())
    table = group_table(records, args.against)
    if args.figure:
        figure(records, args.figure)
    if args.json:
        print(json.dumps(table, indent=1))
        return
    if args.markdown:
        print(markdown(table, args.against))
        return
    for name, entry in table.items():
        print(f"## {name}")
        for run in entry["runs"]:
            print(
                f"  seed {run['seed']} ({run['run']}): valid {' / '.join(run['valid_per_round'])}, "
                f"trained {run['trained']}, "
                f"tokens {run['prompt_tokens']} + {run['completion_tokens']}, requests {run['request_s']:.0f} s, "
                f"wall {run['wall_s']:.0f} s, best {run['best']} {run['best_latency_s']:.3f} s, "
                f"bottleneck {run['bottleneck_latency_s']:.3f} s, trainings {run['trainings']}, "
                f"endpoint failures {run.get('endpoint_failures', 0)}"
            )
            if shapes := run.get("model_shapes"):
                print(
                    f"    search candidates holding a shape the model introduced, per round: "
                    f"{', '.join(shapes['search_holding_model_shapes'])}; the winner ({shapes['winner_source']}) "
                    f"holds {shapes['winner_model_shapes'] or 'none'}"
                )
        for key, value in entry.items():
            if key == "agreement_vs_minus_latency":
                print(f"  {key}: Kendall tau {value['tau']:.2f} (p = {value['p']:.2g}, {value['n']} candidates)")
            elif key.startswith("trainings_to_reach"):
                print(
                    f"  {key}: "
                    + ", ".join(f"seed {v['seed']}: {v['trainings']} of {v['of_reference']}" for v in value)
                )
            elif key != "runs":
                print(f"  {key}: {shown(value, 0 if key.endswith('tokens') else 3)}")


if __name__ == "__main__":
    main()
