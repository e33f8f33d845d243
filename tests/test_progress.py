"""Long jobs print line-based progress (counts and an ETA) when their output goes to a file, not a terminal."""

from __future__ import annotations

import io
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from laenet.progress import Progress, clock, is_terminal

LINE = r"\[{job}\] {stage}: (\d+)/(\d+) \((\d+) %\), \d+:\d\d elapsed, ETA (\d+:\d\d|\?)"


def test_clock_and_terminal_detection() -> None:
    assert [clock(9), clock(69), clock(3 * 3600 + 5)] == ["0:09", "1:09", "3:00:05"]
    assert not is_terminal(io.StringIO())


def test_lines_every_unit_with_counts_and_a_zero_eta_at_the_end() -> None:
    out = io.StringIO()
    lines = Progress("job", live=False, stream=out)
    lines.begin("stage", 3)
    for text in ("a", "b", "c"):
        lines.advance(text)
    rows = out.getvalue().splitlines()
    assert len(rows) == 3
    found = [re.match(LINE.format(job="job", stage="stage") + r": (\w)$", r).groups() for r in rows]
    assert [(f[0], f[1], f[2], f[4]) for f in found] == [
        ("1", "3", "33", "a"),
        ("2", "3", "67", "b"),
        ("3", "3", "100", "c"),
    ]
    assert found[2][3] == "0:00"


def test_rate_limited_lines_keep_the_first_and_the_last() -> None:
    out = io.StringIO()
    lines = Progress("job", every_s=3600, live=False, stream=out)
    lines.begin("iterations", 50, done=10)  # resumed: 10 of 50 already done
    for done in range(11, 51):
        lines.advance(done=done)
    rows = out.getvalue().splitlines()
    assert [re.search(r"(\d+)/50", r).group(1) for r in rows] == ["11", "50"]


def test_runs_found_on_disk_are_counted_and_left_out_of_the_eta() -> None:
    out = io.StringIO()
    lines = Progress("reproduce", live=False, stream=out)
    lines.begin("zeta")  # the total grows as the experiment submits runs
    lines.add_total(2)
    lines.add_total(1)
    lines.advance("cached: a", cached=True)
    lines.advance("done: b")
    lines.finish("ok")
    rows = out.getvalue().splitlines()
    assert rows[0] == "[reproduce] zeta: starting"
    assert re.match(LINE.format(job="reproduce", stage="zeta") + r": cached: a \(1 cached\)$", rows[1])
    assert re.match(r"\[reproduce\] zeta: 2/3 \(67 %\), \d+:\d\d elapsed, ETA \d+:\d\d: done: b \(1 cached\)$", rows[2])
    assert rows[3] == "[reproduce] zeta: ok"


def test_every_text_is_cleaned_and_a_disabled_reporter_prints_nothing() -> None:
    out = io.StringIO()
    shown = Progress("job", live=False, clean=lambda text: text.replace("\x1b", " "), stream=out)
    shown.begin("st\x1bage", 1)
    shown.advance("a\x1b[2Jb")
    shown.message("m\x1b")
    assert "\x1b" not in out.getvalue() and "[job] st age: 1/1" in out.getvalue()
    silent = io.StringIO()
    quiet = Progress("job", enabled=False, stream=silent)
    with quiet:
        quiet.begin("stage", 2)
        quiet.advance("a")
        quiet.message("b")
        quiet.finish("ok")
    assert silent.getvalue() == "" and quiet.done == 1


def test_the_live_bar_keeps_messages_and_units_when_asked() -> None:
    out = io.StringIO()
    with Progress("design-reward", live=True, keep_units=True, stream=out) as bar:
        bar.begin("round 0: training 2 reward(s)", 2)
        bar.advance("r0c0: 12.5 s")
        bar.message("round 0: 2 of 2 answer(s) valid")
    text = out.getvalue()
    assert "r0c0: 12.5 s" in text and "round 0: 2 of 2 answer(s) valid" in text


def run_to_file(tmp_path: Path, *argv: str) -> str:
    """``laenet ARGV`` with stdout and stderr redirected to one file, as under nohup; returns the file."""
    log = tmp_path / "log.txt"
    with log.open("w") as handle:
        done = subprocess.run(
            [sys.executable, "-m", "laenet.cli", *argv],
            stdout=handle,
            stderr=subprocess.STDOUT,
            timeout=600,
            env={**os.environ, "OMP_NUM_THREADS": "1"},
        )
    text = log.read_text()
    assert done.returncode == 0, text
    return text


def test_train_prints_progress_lines_to_a_file(tmp_path: Path) -> None:
    text = run_to_file(
        tmp_path,
        "train",
        "dist-i",
        "--reward",
        "bottleneck",
        "--steps",
        "600",
        "--envs",
        "16",
        "--out",
        str(tmp_path / "run"),
    )
    assert "--steps 600 is rounded to 2 iteration(s) of 16 envs x 16 slots = 512 steps" in text
    found = re.findall(LINE.format(job="train ppo", stage="iterations") + r": step (\d+), eval latency", text)
    assert found[0][:2] == ("1", "2") and found[-1][:3] == ("2", "2", "100") and found[-1][4] == "512"
    assert "trained ppo on dist-i" in text


@pytest.mark.filterwarnings("ignore")
def test_reproduce_prints_a_line_per_run(tmp_path: Path) -> None:
    text = run_to_file(
        tmp_path, "reproduce", "--budget", "tiny", "--only", "zeta", "--workers", "1", "--out", str(tmp_path / "out")
    )
    found = re.findall(LINE.format(job="reproduce", stage="zeta") + r": done: ζ = (\d+)", text)
    assert [int(f[0]) for f in found] == list(range(1, len(found) + 1)) and len(found) >= 5
    assert found[-1][2] == "100" and "[reproduce] zeta: ok" in text


@pytest.mark.slow  # a whole design run with its isolated children (about 50 s); the CI's slow step runs it
def test_design_reward_prints_a_line_per_training(tmp_path: Path) -> None:
    text = run_to_file(
        tmp_path,
        "design-reward",
        "dist-i",
        "--designer",
        "evolve",
        "--rounds",
        "1",
        "--candidates",
        "2",
        "--finalists",
        "1",
        "--final-seeds",
        "1",
        "--train-steps",
        "1024",
        "--envs",
        "16",
        "--eval-episodes",
        "8",
        "--workers",
        "1",
        "--out",
        str(tmp_path / "d"),
    )
    stage = r"\[design-reward\] (?:round 0|final selection): training \d+ reward\(s\)"
    trainings = re.findall(stage + r": (\d+)/(\d+) \(\d+ %\)", text)
    assert trainings and all(int(done) <= int(total) for done, total in trainings)
    assert any(done == total for done, total in trainings)
    assert re.search(
        r"^\[design-reward\] round 0: 2 of 2 answer\(s\) valid \(execute rate 100%\), 2 scored", text, flags=re.M
    )


def test_optimize_trajectory_prints_its_steps(tmp_path: Path) -> None:
    text = run_to_file(tmp_path, "optimize-trajectory", "dist-i", "--iterations", "3", "--episodes", "5", "--compare")
    found = re.findall(LINE.format(job="optimize-trajectory", stage="steps") + r": (\w+)", text)
    assert [f[0] for f in found] == ["1", "2", "3", "4", "5", "6"]
    assert [f[4] for f in found] == ["planned", "evaluated", "lower", "evaluated", "evaluated", "evaluated"]
