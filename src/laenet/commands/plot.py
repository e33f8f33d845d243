"""``laenet plot``: learning curves of one or more training runs on one figure (from their metrics.csv)."""

from __future__ import annotations

import argparse
import csv
import math
from pathlib import Path

from laenet.errors import LaenetError

DEFAULT_COLUMNS = ("eval_latency_s", "episode_latency_s")
X_COLUMNS = ("global_step", "iteration", "wall_s")
SUFFIXES = (".png", ".pdf", ".svg")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "plot",
        help="learning curves of training runs (metrics.csv) on one figure",
        description="Draw a column of RUN_DIR/metrics.csv of every run against the environment "
        "steps, one line per run, into FILE (.png, .pdf or .svg). By default the "
        "deterministic evaluation latency (eval_latency_s) and the training episodes' "
        "latency (episode_latency_s), one panel each.",
    )
    p.add_argument("runs", nargs="+", type=Path, metavar="RUN_DIR", help="training run directories")
    p.add_argument("--out", required=True, type=Path, metavar="FILE", help="figure to write (.png, .pdf, .svg)")
    p.add_argument(
        "--column",
        action="append",
        default=None,
        metavar="NAME",
        help="metrics.csv column to draw (repeatable; default: eval_latency_s and episode_latency_s)",
    )
    p.add_argument("--x", choices=X_COLUMNS, default="global_step", help="x axis (default global_step)")
    p.set_defaults(func=run)


def read_metrics(run_dir: Path) -> list[dict[str, str]]:
    path = run_dir / "metrics.csv"
    if not path.is_file():
        raise LaenetError(f"{run_dir}: no metrics.csv (is it a 'laenet train' run directory?)")
    with path.open(newline="") as handle:
        return list(csv.DictReader(handle))


def series(rows: list[dict[str, str]], x: str, column: str) -> tuple[list[float], list[float]]:
    """The rows where ``column`` has a value (evaluations happen every few iterations)."""
    points = [(float(r[x]), float(r[column])) for r in rows if r.get(column) not in (None, "")]
    points = [(a, b) for a, b in points if math.isfinite(b)]
    return [a for a, _ in points], [b for _, b in points]


def run(args: argparse.Namespace) -> None:
    if args.out.suffix.lower() not in SUFFIXES:
        raise LaenetError(f"--out {args.out}: the figure must end in {', '.join(SUFFIXES)}")
    if not args.out.resolve().parent.is_dir():
        raise LaenetError(f"--out {args.out}: the folder {args.out.resolve().parent} does not exist")
    metrics = {run_dir: read_metrics(run_dir) for run_dir in args.runs}
    columns = args.column or list(DEFAULT_COLUMNS)
    for run_dir, rows in metrics.items():
        known = set(rows[0]) if rows else set()
        missing = [c for c in columns if c not in known]
        if missing:
            raise LaenetError(
                f"{run_dir}/metrics.csv has no column {', '.join(missing)} (it has: {', '.join(sorted(known))})"
            )

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(columns), figsize=(4.2 * len(columns), 3.2), squeeze=False)
    labels = unique_labels(args.runs)
    for ax, column in zip(axes[0], columns):
        for run_dir, rows in metrics.items():
            xs, ys = series(rows, args.x, column)
            ax.plot(xs, ys, marker="." if len(xs) < 30 else None, ms=3, lw=1.2, label=labels[run_dir])
        ax.set(xlabel=args.x.replace("_", " "), ylabel=column, title=column)
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    try:
        fig.savefig(args.out, dpi=150)
    except (OSError, ValueError) as exc:
        raise LaenetError(f"--out {args.out}: cannot write the figure ({exc})") from None
    finally:
        plt.close(fig)


def unique_labels(runs: list[Path]) -> dict[Path, str]:
    """The shortest trailing part of each run's path that tells the runs apart."""
    parts = [p.resolve().parts for p in runs]
    for depth in range(1, max(len(p) for p in parts) + 1):
        labels = ["/".join(p[-depth:]) for p in parts]
        if len(set(labels)) == len(labels):
            return dict(zip(runs, labels))
    return {r: str(r) for r in runs}
