"""``FILE.py:FUNC`` reward references: one parser and one reader (:class:`laenet.model.rewards.RewardRef`) for
``laenet train``, ``train --isolated``, ``reproduce --llara-reward`` and design-reward's trainings."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import cast

import pytest
from cli_runner import run_cli

from laenet.design.evaluation import reward_source
from laenet.design.sandbox.check import MAX_CODE_ANSWER_CHARS
from laenet.errors import LaenetError
from laenet.experiments.common import BUDGETS, Context
from laenet.experiments.executor import Executor
from laenet.model.rewards import MAX_REWARD_BYTES, RewardRef, load_reward, reward_label

GOOD = "def reward(ctx):\n    return -ctx.backlog_after.sum(dim=-1)\n"


def bad_files(tmp_path: Path) -> dict[str, tuple[str, str]]:
    """``{case: (reference, words the one-line error must contain)}`` for each kind of user error."""
    good = tmp_path / "good.py"
    good.write_text(GOOD)
    big = tmp_path / "big.py"
    big.write_text("#" * (MAX_REWARD_BYTES + 1))
    latin = tmp_path / "latin.py"
    latin.write_bytes(b"# caf\xe9\n" + GOOD.encode())
    return {
        "missing file": (f"{tmp_path / 'nowhere.py'}:reward", "does not exist"),
        "no such function": (f"{good}:other", "has no function 'other'"),
        "file too big": (f"{big}:reward", "file larger than 256 KB"),
        "not UTF-8": (f"{latin}:reward", "not a UTF-8 text file (byte 0xe9"),
        "no function name": (f"{good}:", "expected FILE.py:FUNC"),
    }


CASES = ("missing file", "no such function", "file too big", "not UTF-8", "no function name")


def test_parse_splits_at_the_last_colon_and_labels_without_directories() -> None:
    ref = RewardRef.parse("C:/rewards/my_reward.py:reward")
    assert ref == RewardRef(Path("C:/rewards/my_reward.py"), "reward")
    assert str(ref) == "C:/rewards/my_reward.py:reward"
    assert ref.label == reward_label(str(ref)) == "my_reward.py:reward"
    assert reward_label("risk_aware") == "risk_aware"
    assert not RewardRef.is_ref("bottleneck") and RewardRef.is_ref("a.py:f")
    assert RewardRef.parse("a.py:f").absolute().file == Path("a.py").resolve()


def test_every_reward_design_reward_can_write_loads() -> None:
    """An accepted answer of MAX_CODE_ANSWER_CHARS characters of up to 4 UTF-8 bytes each fits the file limit."""
    assert 4 * MAX_CODE_ANSWER_CHARS <= MAX_REWARD_BYTES


def test_a_file_at_the_limit_loads(tmp_path: Path) -> None:
    path = tmp_path / "padded.py"
    path.write_text(GOOD + "#" * (MAX_REWARD_BYTES - len(GOOD) - 1) + "\n")
    assert path.stat().st_size == MAX_REWARD_BYTES
    assert callable(load_reward(f"{path}:reward"))


def reproduction_reward(spec: str) -> dict[str, str]:
    """The parameters ``laenet reproduce --llara-reward FILE.py:FUNC`` gives its ARPO-LLaRA trainings."""
    context = Context(Path("unused"), BUDGETS["tiny"], cast(Executor, None), seeds=1, llara_reward=spec)
    return context.reward_params("llara")


@pytest.mark.parametrize("case", CASES)
def test_every_reader_gives_the_same_error(case: str, tmp_path: Path) -> None:
    """load_reward (laenet train), reward_source (train --isolated, design-reward) and the reproduction's
    reward parameters read a reference by the same rule, so they fail with the same message."""
    spec, words = bad_files(tmp_path)[case]
    readers: list[Callable[[], object]] = [
        lambda: load_reward(spec),
        lambda: reward_source(spec, None),
        lambda: reproduction_reward(spec),
    ]
    if case == "no such function":  # only loading the module finds out; the others ship the source
        readers = readers[:1]
    messages = set()
    for read in readers:
        with pytest.raises(LaenetError) as info:
            read()
        messages.add(str(info.value))
    assert len(messages) == 1 and words in messages.pop()


def test_the_readers_agree_on_a_good_file(tmp_path: Path) -> None:
    spec, _ = bad_files(tmp_path)["no such function"]
    good = RewardRef.parse(spec).file
    assert reward_source(f"{good}:reward", None) == (GOOD, "reward")
    assert reproduction_reward(f"{good}:reward") == {
        "reward": "good.py",
        "reward_function": "reward",
        "reward_source": GOOD,
    }


@pytest.mark.parametrize("case", CASES)
def test_train_exits_2_with_one_line(case: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    spec, words = bad_files(tmp_path)[case]
    code, out, err = run_cli(capsys, "train", "dist-i", "--reward", spec, "--out", str(tmp_path / "run"))
    assert code == 2 and out == ""
    assert err.count("\n") == 1 and words in err and "Traceback" not in err
    assert not (tmp_path / "run" / "policy.pt").exists()


@pytest.mark.parametrize("case", [c for c in CASES if c != "no such function"])  # looked up in the workers
def test_reproduce_exits_2_with_one_line(case: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    spec, words = bad_files(tmp_path)[case]
    argv = ["reproduce", "--budget", "tiny", "--out", str(tmp_path / "out"), "--llara-reward", spec]
    code, _, err = run_cli(capsys, *argv)
    assert code == 2
    assert err.count("\n") == 1 and words in err and "Traceback" not in err


def test_a_model_written_reward_file_runs_in_no_process_of_laenet_without_the_opt_in(tmp_path, capsys):
    """A code answer's file (its first line says a model wrote it) is refused by every path that would run it
    outside the sandbox: load_reward, the Gymnasium env, reproduce's workers; --trust-model-code opts in."""
    from laenet.env.gym_env import UAVInferenceEnv
    from laenet.model.rewards import MODEL_WRITTEN, with_provenance

    model = tmp_path / "best_reward.py"
    model.write_text(with_provenance(GOOD, MODEL_WRITTEN))
    spec = f"{model}:reward"
    with pytest.raises(LaenetError, match="written by a language model, which runs only isolated"):
        load_reward(spec)
    with pytest.raises(LaenetError, match="written by a language model"):
        UAVInferenceEnv(scenario="dist-i", reward=spec)
    assert load_reward(spec, trust_model_code=True).__name__ == "reward"
    out = tmp_path / "reproduce"
    code, _, err = run_cli(
        capsys, "reproduce", "--quick", "--only", "convergence", "--llara-reward", spec, "--out", str(out)
    )
    assert code == 2 and "reproduce trains in its own processes, outside any sandbox" in err
    assert not out.exists()  # refused before anything is written
