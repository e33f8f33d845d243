"""``DIR/report.md`` and a self-contained ``DIR/report.html`` (figures embedded as base64 PNG) from the
``result.json`` of every experiment found in DIR: the paper's numbers next to ours, settings, notes."""

from __future__ import annotations

import base64
import html
import json
from pathlib import Path
from typing import Any

from laenet.experiments.common import ExperimentResult
from laenet.files import atomic_write_text

PAPER = (
    "Efficient Onboard Vision-Language Inference in UAV-Enabled Low-Altitude Economy Networks via "
    "LLM-Enhanced Optimization"
)
ORDER = ("convergence", "trajectories", "zeta", "multi_round", "power_bandwidth", "resolution", "complexity", "fleet")

AGREES = (
    "Two verdicts per row. 'trend agrees': the direction matches (the sign of a gain, the sense of a "
    "trend; for the learning-speed rows, only when the 95 % CI over training seeds of the difference "
    "excludes 0). 'value within tolerance': our number is within the tolerance given in the last column "
    "of the paper's number (±10 % unless said otherwise). '—': no verdict of that kind applies (no "
    "direction to compare, no number to match, or not resolved)."
)

# headlines of the studies of docs/results/beyond-the-paper.md "Beyond the paper" (laenet sweep, modest budgets)
BEYOND_THE_PAPER = (
    "Path-aware resources (laenet sweep, Fig. 8 settings at 2 MHz, 50 episodes): with (r, P) chosen for the "
    "path flown, ARPO-GH's objective falls by 34-40 % on distribution I and 24-32 % on distribution II at "
    "ζ = 500-1000; the joint offline plan, its powers chosen on fading draws of its own, is lower still (23 % "
    "below path-aware ARPO-GH on distribution I, 7-8 % on distribution II, 10-12 % on average over 10 random "
    "layouts at ζ = 500-1000). The new objective bound lies below every method in every episode; the best method "
    "stays 39-76 % above it at ζ = 500-1000. The quick budget's Fig. 8 in path mode: ARPO-GH's objective 19-40 % "
    "lower, with both latency and power lower.",
    "RP readings (laenet sweep, 100 episodes, ζ = 0): GH beats our RP (random power and resolution) by 78 %, "
    "but RP's random walk with ARPO's full-power resources by 25.9 % on distribution I (paper: 27.4 %) and "
    "5.0 % on distribution II; a longer horizon instead of the tail rule changes RP by < 2 %.",
    "Eq. 44's weights (q in {0.5, 0.75, 1}, mu in {0, 0.5, 2}, gamma_d in {0, 0.1, 1} on distributions I, II "
    "and random layouts, 3 seeds of 12 288 steps; 8 of them again at 65 536 steps): with gamma_d = 1 (a strong "
    "pull toward the most backlogged user) LLaRA beats ARPO-PPO by 4.5-5.6 % on random layouts at 12 288 steps "
    "and by 5 % on distribution I and 8 % on random layouts at 65 536 (95 % CIs over seeds below 0); the "
    "paper's weights only on random layouts at 65 536 steps (6 %). An advantage in learning speed: both reach "
    "the offline plan at the quick budget's 200 000 steps; q = 1, mu = gamma_d = 0 reproduces ARPO-PPO exactly.",
    "Calibration of Figs. 8 and 10 (beta0 in {-60, -50, -40} dB, fading on/off, P in W or mW, payload "
    "compression 1-30x, ζ = 100-1000): no reading reproduces Fig. 8; compression shortens the latency but lowers "
    "ΣP too, only raw images at beta0 = -60 dB reach its 0.20 W (with 36 s of latency), and its latency grows "
    "1.3-3.6x from ζ = 100 to 700 in every reading (paper: 1.18x). Fig. 10 is closest with the default reading "
    "(raw RGB, -50 dB, Rayleigh: 13-14 % below the paper, with its ratio 0.63); every compression moves it away.",
)

DIFFERENCES = (
    "The paper leaves the model partly open (user coordinates, RP's exact definition, where ARPO is solved, the "
    "fading, the PPO budget); laenet fixes these choices and docs/model.md explains them. Every number here "
    "comes from that fixed model, so agreement in trends matters more than agreement in digits.",
    "ARPO fixes (r, P) once per episode at the UAV's initial position, as §IV of the paper does (\"given the "
    'initial UAV position at the start of the uplink session, ARPO chooses slot-invariant (r, P)"). The ζ '
    "sweep has the paper's shape on a compressed ζ axis, and the cause is not identified. Ruled out by "
    "recomputation with laenet solve (dist-i at 2 MHz, 0.1 W): the pose (solving ARPO at the users' "
    "centroid at 50 m lowers ΣP, 0.031 W against 0.061 W at the start at ζ = 100; a farther pose raises it, "
    "0.083 W from (500, -500, 300)), the payload (3 queries per user raise it, 0.078 W) and the ζ scale (for "
    "every ζ > 0, ΣP at the start pose is at most 0.178 W, below the paper's ≈ 0.20 W at ζ = 100).",
    "RP draws a random feasible resolution and a uniform random power in (0, P^max] and flies a random walk. "
    "Its numbers are driven by the random power with the rule for unfinished uploads (data left at the "
    "horizon is charged at the ergodic rate of the final position, docs/model.md): on the same random walk "
    "with P = P^max, RP takes 29.38 ± 1.16 s on dist-i with no unfinished user (200 episodes), against "
    "57.77 ± 7.63 s and 70 unfinished users with the random power. Every gain over RP is therefore larger "
    "than the paper's.",
    "The learned methods: PPO with the settings of docs/llara.md, the budget shown and several seeds. In our quick and "
    "full runs ARPO-PPO, trained long enough, matches the offline near-optimal plan and comes within 1-2 % of "
    "the latency lower bound on distribution I, so no method can beat it by the paper's 11.7-13.7 %; the "
    "paper reports one training run per method and no reference optimum. Fig. 5's last two rows judge "
    "learning speed and stability with 95 % CIs over the training seeds; the notes of Figs. 6-7 give every "
    "method's gap to the offline plan and to the bound.",
    "Latencies include Rayleigh fading drawn per slot and user, averaged over the evaluator's episodes with 95 % "
    "confidence intervals (docs/mdp.md); the paper gives no intervals.",
    *BEYOND_THE_PAPER,
)


def load_results(out: Path) -> list[ExperimentResult]:
    found = {p.parent.name: ExperimentResult.load(p) for p in out.glob("*/result.json")}
    return [found[name] for name in ORDER if name in found]


def _verdict(agrees: bool | None) -> str:
    """``yes`` / ``no`` / ``—`` for a verdict that holds, fails or does not apply."""
    return {True: "yes", False: "no", None: "—"}[agrees]


def _md_table(columns: list[str], rows: list[list[str]]) -> list[str]:
    def cell(text: str) -> str:
        return str(text).replace("|", "\\|").replace("\n", " ")

    lines = ["| " + " | ".join(cell(c) for c in columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(cell(c) for c in row) + " |" for row in rows]
    return lines


def figure_ref(result: ExperimentResult) -> str:
    """``Fig. 5`` from ``Convergence (Fig. 5)``: the short name of an experiment in the summary table."""
    return result.title.rsplit("(", 1)[-1].rstrip(")") if "(" in result.title else result.title


def comparison_rows(results: list[ExperimentResult]) -> list[list[str]]:
    return [
        [
            figure_ref(r),
            c.quantity,
            c.paper,
            c.ours,
            _verdict(c.trend),
            _verdict(c.value),
            c.tolerance if c.value is not None else "—",
            c.setting + (f" ({c.note})" if c.note else ""),
        ]
        for r in results
        for c in r.comparisons
    ]


COMPARISON_COLUMNS = [
    "figure",
    "quantity",
    "paper",
    "ours",
    "trend agrees",
    "value within tolerance",
    "tolerance",
    "setting",
]
VERDICT_COLUMNS = (4, 5)


def ran_line(r: ExperimentResult) -> str:
    """Wall time of the experiment and the run time of the runs it used (its trainings ran before it)."""
    return (
        f"Ran in {r.seconds:.0f} s of wall time after its prefetched runs; its {r.runs} runs took "
        f"{r.run_seconds:.0f} s of run time when they were executed."
    )


NUMBERS_TITLE = "The paper's numbers next to ours"
DIFFERENCES_TITLE = "Where and why the numbers differ"


def _html_heading(title: str) -> str:
    return f'<h2 id="{anchor(title)}">{html.escape(title)}</h2>'


def anchor(title: str) -> str:
    """GitHub's anchor of a heading."""
    kept = "".join(ch for ch in title.lower() if ch.isalnum() or ch in " -_")
    return kept.replace(" ", "-")


def contents(results: list[ExperimentResult]) -> list[tuple[str, str]]:
    """(title, anchor) of every section of the report, for the table of contents."""
    titles = [NUMBERS_TITLE, DIFFERENCES_TITLE, *[r.title for r in results]]
    return [(t, anchor(t)) for t in titles]


HISTORY_COLUMNS = ["finished", "command", "wall time", "runs"]


def _meta_lines(meta: dict[str, Any]) -> list[str]:
    return [f"- {key}: {value}" for key, value in meta.items()]


def _history_rows(history: list[dict[str, Any]]) -> list[list[str]]:
    return [[str(h.get(c, "")) for c in HISTORY_COLUMNS] for h in history]


def write_markdown(out: Path, results: list[ExperimentResult], history: list[dict[str, Any]]) -> Path:
    lines = [
        f"# Reproduction of “{PAPER}”",
        "",
        "Last invocation:",
        "",
        *_meta_lines(history[-1]),
        "",
        "Every invocation into this folder (each experiment section says which budget made it):",
        "",
        *_md_table(HISTORY_COLUMNS, _history_rows(history)),
        "",
        "Contents:",
        "",
        *[f"- [{t}](#{a})" for t, a in contents(results)],
        "",
        f"## {NUMBERS_TITLE}",
        "",
        AGREES,
        "",
        *_md_table(COMPARISON_COLUMNS, comparison_rows(results)),
        "",
        f"## {DIFFERENCES_TITLE}",
        "",
        *[f"- {d}" for d in DIFFERENCES],
        "",
    ]
    for r in results:
        lines += [f"## {r.title}", ""]
        if r.status != "ok":
            lines += [f"**Not reproduced**: {r.error}", ""]
            continue
        lines += [ran_line(r) + " Settings: " + ", ".join(f"{k} = {v}" for k, v in r.settings.items()), ""]
        lines += [f"![{Path(f).name}]({f}.png)" for f in r.figures] + [""]
        lines += [
            "Figures as PDF: " + ", ".join(f"[{Path(f).name}.pdf]({f}.pdf)" for f in r.figures),
            "CSV: " + ", ".join(f"[{Path(c).name}]({c})" for c in r.csvs),
            "",
        ]
        for table in r.tables:
            lines += [f"**{table['title']}**", "", *_md_table(table["columns"], table["rows"]), ""]
        lines += [f"- {n}" for n in r.notes] + ([""] if r.notes else [])
    path = out / "report.md"
    atomic_write_text(path, "\n".join(lines) + "\n")
    return path


STYLE = """
body { font-family: system-ui, sans-serif; max-width: 60rem; margin: 2rem auto; padding: 0 1rem; color: #222; }
table { border-collapse: collapse; margin: 0.5rem 0 1rem; font-size: 0.9rem; }
th, td { border: 1px solid #ccc; padding: 0.25rem 0.5rem; text-align: left; vertical-align: top; }
th { background: #f3f3f3; }
img { max-width: 100%; display: block; margin: 0.5rem 0; }
.failed { color: #b00; font-weight: bold; }
td.yes { color: #060; } td.no { color: #b00; }
"""

# Sets <body data-figures="ok"> once every <img> has decoded (data-figures="missing N" otherwise): the
# browser test reads it from the DOM.
CHECK_SCRIPT = """
window.addEventListener('load', function () {
  var images = Array.prototype.slice.call(document.images);
  var broken = images.filter(function (img) { return !(img.complete && img.naturalWidth > 0); });
  document.body.setAttribute('data-figures', broken.length === 0 ? 'ok' : 'missing ' + broken.length);
  document.body.setAttribute('data-figure-count', String(images.length));
});
"""


def _html_table(columns: list[str], rows: list[list[str]], verdict_columns: tuple[int, ...] = ()) -> str:
    head = "".join(f"<th>{html.escape(str(c))}</th>" for c in columns)
    body = []
    for row in rows:
        cells = []
        for i, value in enumerate(row):
            cls = f' class="{value}"' if i in verdict_columns and value in ("yes", "no") else ""
            cells.append(f"<td{cls}>{html.escape(str(value))}</td>")
        body.append("<tr>" + "".join(cells) + "</tr>")
    return f"<table><tr>{head}</tr>{''.join(body)}</table>"


def write_html(out: Path, results: list[ExperimentResult], history: list[dict[str, Any]]) -> Path:
    esc = html.escape
    parts = [
        f"<h1>Reproduction of “{esc(PAPER)}”</h1>",
        "<p>Last invocation:</p>",
        "<ul>" + "".join(f"<li>{esc(k)}: {esc(str(v))}</li>" for k, v in history[-1].items()) + "</ul>",
        "<p>Every invocation into this folder (each experiment section says which budget made it):</p>",
        _html_table(HISTORY_COLUMNS, _history_rows(history)),
        "<p>Contents:</p><ul>"
        + "".join(f'<li><a href="#{a}">{esc(t)}</a></li>' for t, a in contents(results))
        + "</ul>",
        _html_heading(NUMBERS_TITLE),
        f"<p>{esc(AGREES)}</p>",
        _html_table(COMPARISON_COLUMNS, comparison_rows(results), verdict_columns=VERDICT_COLUMNS),
        _html_heading(DIFFERENCES_TITLE),
        "<ul>" + "".join(f"<li>{esc(d)}</li>" for d in DIFFERENCES) + "</ul>",
    ]
    for r in results:
        parts.append(_html_heading(r.title))
        if r.status != "ok":
            parts.append(f'<p class="failed">Not reproduced: {esc(r.error)}</p>')
            continue
        parts.append(
            f"<p>{esc(ran_line(r))} Settings: " + esc(", ".join(f"{k} = {v}" for k, v in r.settings.items())) + "</p>"
        )
        for fig in r.figures:
            data = base64.b64encode((out / f"{fig}.png").read_bytes()).decode()
            parts.append(f'<img alt="{esc(Path(fig).name)}" src="data:image/png;base64,{data}">')
        for table in r.tables:
            parts.append(f"<h3>{esc(table['title'])}</h3>" + _html_table(table["columns"], table["rows"]))
        if r.notes:
            parts.append("<ul>" + "".join(f"<li>{esc(n)}</li>" for n in r.notes) + "</ul>")
        parts.append(
            "<p>CSV (next to this report): " + ", ".join(f'<a href="{esc(c)}">{esc(c)}</a>' for c in r.csvs) + "</p>"
        )
    page = (
        f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8"><title>laenet reproduction</title>'
        f"<style>{STYLE}</style><script>{CHECK_SCRIPT}</script></head><body>{''.join(parts)}</body></html>\n"
    )
    path = out / "report.html"
    atomic_write_text(path, page)
    return path


def write_report(out: Path, meta: dict[str, Any]) -> tuple[Path, Path]:
    """Both reports from every experiment result in ``out``; ``meta`` describes this invocation and is added
    to the invocation history in ``out/reproduce.json``."""
    path = out / "reproduce.json"
    history = json.loads(path.read_text()) if path.is_file() else []
    history.append(meta)
    atomic_write_text(path, json.dumps(history, indent=2))
    results = load_results(out)
    return write_markdown(out, results, history), write_html(out, results, history)
