"""Paired: PPO iterations (dist-i, bottleneck) with :func:`laenet.rl.agent.tanh` (``2 sigmoid(2x) - 1``) against
``torch.tanh``, the two trainers alternated in one process (one torch thread), for the design round's layout and
the default one at P = 1 and 8 members; the ratio is the geometric mean of torch's over the sigmoid form's
iteration time with a 95 % Student-t interval on the log ratios, and a Wilcoxon signed-rank p-value.

    python benchmarks/bench_tanh.py [PAIRS]    # one JSON line per point, then the whole report
"""

import json
import os
import statistics
import sys
import time

import numpy as np
import scipy.stats
import torch

from laenet.design.config import EvaluationConfig
from laenet.model.rewards import bottleneck_reward
from laenet.model.scenario import load_scenario
from laenet.rl import agent
from laenet.rl.config import PPOConfig
from laenet.rl.ppo import PPOTrainer
from laenet.rl.rollout import Member

torch.set_num_threads(1)

custom = agent.tanh


def plain(x):
    return torch.tanh(x)


out = {"load_start": os.getloadavg(), "points": []}
pairs = int(sys.argv[1]) if len(sys.argv) > 1 else 8
for layout, config in (
    ("design (32 envs)", EvaluationConfig(train_steps=20_000).ppo_config(0)),
    ("default", PPOConfig()),
):
    for members in (1, 8):
        tr = {}
        for name, fn in (("custom", custom), ("torch", plain)):
            agent.tanh = fn
            t = PPOTrainer(
                load_scenario("dist-i"), None, config, members=[Member(bottleneck_reward, s) for s in range(members)]
            )
            t.run_iteration()
            tr[name] = t
        times = {"custom": [], "torch": []}
        for i in range(pairs):
            order = ("custom", "torch") if i % 2 == 0 else ("torch", "custom")
            for name in order:
                agent.tanh = custom if name == "custom" else plain
                b = time.perf_counter()
                tr[name].run_iteration()
                times[name].append(time.perf_counter() - b)
        ratio = np.array(times["torch"]) / np.array(times["custom"])
        lr = np.log(ratio)
        half = scipy.stats.t.ppf(0.975, len(lr) - 1) * lr.std(ddof=1) / np.sqrt(len(lr))
        out["points"].append(
            {
                "layout": layout,
                "members": members,
                "custom_s": statistics.fmean(times["custom"]),
                "torch_s": statistics.fmean(times["torch"]),
                "torch_over_custom_geomean": float(np.exp(lr.mean())),
                "ci95": [float(np.exp(lr.mean() - half)), float(np.exp(lr.mean() + half))],
                "wilcoxon_p": float(scipy.stats.wilcoxon(times["torch"], times["custom"]).pvalue),
            }
        )
        print(json.dumps(out["points"][-1]), flush=True)
agent.tanh = custom
out["load_end"] = os.getloadavg()
print(json.dumps(out))
