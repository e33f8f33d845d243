"""``laenet evaluate`` beyond tests/test_cli_evaluate.py: the device check and agreement with ``laenet solve``."""

from __future__ import annotations

import json

import pytest
import torch

from laenet.cli import main


def run_cli(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    try:
        main(list(argv))
        code = 0
    except SystemExit as exc:
        code = int(exc.code or 0)
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.parametrize("scenario", ["dist-i", "dist-ii"])
def test_hover_without_fading_is_the_arpo_latency_at_the_start(capsys: pytest.CaptureFixture[str],
                                                              scenario: str) -> None:
    """With the UAV at its start and no fading every episode is ARPO's static problem (SPEC §5, §6)."""
    code, out, err = run_cli(capsys, "solve", scenario, "--json")
    assert code == 0, err
    tau = json.loads(out)["tau_s"]
    code, out, err = run_cli(capsys, "evaluate", scenario, "--policy", "hover", "--fading", "none", "--episodes",
                             "3", "--json")
    assert code == 0, err
    summary = json.loads(out)
    print(scenario, "solve tau", tau, "evaluate hover", summary["latency_mean_s"])
    assert summary["latency_mean_s"] == pytest.approx(tau, rel=1e-12)
    assert summary["latency_ci95_s"] == pytest.approx(0.0, abs=1e-9)
    assert summary["unfinished"] == 0


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the message on machines without CUDA")
def test_cuda_without_a_device_is_a_user_error(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = run_cli(capsys, "evaluate", "dist-i", "--policy", "gh", "--episodes", "2", "--device", "cuda")
    assert code == 2 and out == ""
    assert len(err.strip().splitlines()) == 1 and "CUDA" in err


@pytest.mark.parametrize(("argv", "fragment"), [
    (["--policy", "gh", "--device", "tpu"], "--device"),
    (["--policy", "gh", "--plot", "no/such/folder/fig.png"], "does not exist"),
    (["--policy", "gh", "--episodes", "-3"], "--episodes"),
])
def test_more_bad_input_exits_2_with_one_line(capsys: pytest.CaptureFixture[str], argv: list[str],
                                              fragment: str) -> None:
    code, out, err = run_cli(capsys, "evaluate", "dist-i", *argv)
    assert code == 2 and out == ""
    assert len(err.strip().splitlines()) == 1 and fragment in err
