"""``laenet plot``: learning curves from the metrics.csv of run directories."""

from __future__ import annotations

from pathlib import Path

import pytest
from cli_runner import run_cli

from laenet.commands.plot import read_metrics, series, unique_labels

HEADER = "iteration,global_step,wall_s,eval_latency_s,episode_latency_s,entropy\n"


def make_run(folder: Path, rows: list[str]) -> Path:
    folder.mkdir(parents=True)
    (folder / "metrics.csv").write_text(HEADER + "".join(r + "\n" for r in rows))
    return folder


def test_series_keeps_the_rows_that_have_the_column(tmp_path: Path) -> None:
    run = make_run(tmp_path / "a", ["0,0,0.0,18.6,,", "1,1024,2.0,,17.5,1.4", "2,2048,4.1,12.1,16.0,1.3"])
    rows = read_metrics(run)
    assert series(rows, "global_step", "eval_latency_s") == ([0.0, 2048.0], [18.6, 12.1])
    assert series(rows, "wall_s", "episode_latency_s") == ([2.0, 4.1], [17.5, 16.0])


def test_plot_writes_png_and_pdf(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    runs = [make_run(tmp_path / name / "run", ["0,0,0.0,18.6,,", "1,1024,2.0,12.0,17.5,1.4"]) for name in "ab"]
    assert unique_labels(runs) == {runs[0]: "a/run", runs[1]: "b/run"}
    code, _, err = run_cli(capsys, "plot", *map(str, runs), "--out", str(tmp_path / "curves.png"))
    assert code == 0 and err == "" and (tmp_path / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    code, _, _ = run_cli(
        capsys, "plot", str(runs[0]), "--column", "entropy", "--x", "wall_s", "--out", str(tmp_path / "entropy.pdf")
    )
    assert code == 0 and (tmp_path / "entropy.pdf").read_bytes()[:5] == b"%PDF-"


@pytest.mark.parametrize(
    "args, message",
    [
        (["--column", "nope"], "has no column nope"),
        (["--out-is-bad"], "the figure must end in .png, .pdf, .svg"),
    ],
)
def test_plot_user_errors_are_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], message: str
) -> None:
    run = make_run(tmp_path / "run", ["0,0,0.0,18.6,,"])
    out = str(tmp_path / ("curves.txt" if args == ["--out-is-bad"] else "curves.png"))
    extra = [] if args == ["--out-is-bad"] else args
    code, _, err = run_cli(capsys, "plot", str(run), *extra, "--out", out)
    assert code == 2 and message in err and err.count("\n") == 1
    code, _, err = run_cli(capsys, "plot", str(tmp_path / "missing"), "--out", str(tmp_path / "c.png"))
    assert code == 2 and "no metrics.csv" in err
