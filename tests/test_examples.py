"""Every script in examples/ runs as a user would run it, with small budgets, and prints what it promises."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from laenet.model.rewards import load_reward
from laenet.model.scenario import load_scenario

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
LATENCY = r"latency (\d+\.\d+) ± (\d+\.\d+) s"


def run_example(name: str, *args: str) -> str:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run(
        [sys.executable, str(EXAMPLES / name), *args],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
        cwd=EXAMPLES.parent,
    )
    assert done.returncode == 0, done.stderr
    return done.stdout


def test_every_example_is_covered() -> None:
    tested = {
        "custom_scenario.yaml",
        "train_and_evaluate.py",
        "custom_reward.py",
        "sb3_ppo.py",
        "gymnasium_env.py",
        "pettingzoo_fleet.py",
        "torchrl_ppo.py",
    }
    assert {p.name for p in EXAMPLES.iterdir() if p.suffix in (".py", ".yaml")} == tested


def test_train_and_evaluate_from_python(tmp_path: Path) -> None:
    out = run_example("train_and_evaluate.py", "--steps", "4096", "--episodes", "10", "--out", str(tmp_path / "run"))
    assert re.search(r"trained ppo: 2 iterations, 4096 steps", out)
    assert (tmp_path / "run" / "policy.pt").is_file()
    rows = re.findall(r"(\S+): " + LATENCY, out)
    assert [r[0] for r in rows] == ["ppo", "gh"] and all(float(r[1]) > 0 for r in rows)


def test_custom_reward_trains_and_loads_as_a_reward_spec() -> None:
    reward = load_reward(f"{EXAMPLES / 'custom_reward.py'}:reward")
    assert reward.__name__ == "reward"
    out = run_example("custom_reward.py", "--steps", "2048")
    assert "reward/mean_backlog" in out and "reward/finish_bonus" in out
    assert len(re.findall(LATENCY, out)) == 2


@pytest.mark.filterwarnings("ignore")
def test_gymnasium_id() -> None:
    out = run_example("gymnasium_env.py")
    match = re.search(r"episode 7: latency (\d+\.\d+) s, return (-?\d+\.\d+), (\d+) unfinished users, (\d+) slots", out)
    assert match and 0 < float(match.group(1)) and 1 <= int(match.group(4)) <= 50


def test_sb3_on_the_adapter() -> None:
    out = run_example("sb3_ppo.py", "--steps", "1024", "--episodes", "10")
    assert "SB3 PPO: 1024 steps" in out
    assert [r[0] for r in re.findall(r"(\S+): " + LATENCY, out)] == ["sb3-ppo", "gh"]


def test_custom_scenario_is_valid() -> None:
    scenario = load_scenario(EXAMPLES / "custom_scenario.yaml")
    assert scenario.channel.preset == "urban" and scenario.channel.los_a == 9.61  # the preset filled it in


def test_readme_python_snippet_runs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The README's Python API snippet, with one PPO iteration and five evaluation episodes."""
    text = (EXAMPLES.parent / "README.md").read_text()
    code = re.search(r"## Python API.*?```python\n(.*?)```", text, flags=re.S).group(1)
    small = code.replace("PPOConfig(total_steps=65_536)", "PPOConfig(total_steps=4096, eval_episodes=4)").replace(
        "episodes=200", "episodes=5"
    )
    assert small.count("4096") == 1 and small.count("episodes=5") == 2
    monkeypatch.chdir(EXAMPLES.parent)
    namespace: dict = {}
    exec(
        compile(small.replace('out_dir="runs/custom"', f'out_dir="{tmp_path / "custom"}"'), "README.md", "exec"),
        namespace,
    )
    assert (tmp_path / "custom" / "policy.pt").is_file()
    assert namespace["result"].global_step == 4096


def test_pettingzoo_fleet() -> None:
    out = run_example("pettingzoo_fleet.py")
    assert "agents: uav_0, uav_1;" in out and "Passed Parallel API test" in out
    match = re.search(
        r"episode 7: latency (\d+\.\d+) s, team return (-?\d+\.\d+), (\d+) unfinished users, "
        r"(\d+) separation violations, (\d+) slots",
        out,
    )
    assert match and float(match.group(1)) > 0 and 1 <= int(match.group(5)) <= 80


def test_torchrl_ppo() -> None:
    pytest.importorskip("torchrl", reason="the optional torchrl extra is not installed")
    out = run_example("torchrl_ppo.py", "--steps", "1024", "--episodes", "5")
    assert "rollout: batch [8, 50]" in out and "TorchRL PPO: 1024 steps in 1 iterations" in out
    assert [r[0] for r in re.findall(r"(\S+): " + LATENCY, out)] == ["torchrl-ppo", "gh"]
