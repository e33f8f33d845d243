"""Episode seeds: the ranges users name and the ones training plays never meet (docs/mdp.md#seeds).

Every random draw of an episode is keyed by its seed (:mod:`laenet.model.streams`).  Evaluations and random layouts use
the seeds a user names, in ``[EPISODE_SEED_MIN, EPISODE_SEED_MAX]`` plus
their number of episodes; training runs play seeds from :func:`training_episode_seed`, at or above ``2**62``.
"""

from __future__ import annotations

EPISODE_SEED_MIN = -(2**62)  # --seed of evaluations and layouts; seed + episodes stays below 2**62
EPISODE_SEED_MAX = 2**62 - 2**32
TRAINING_SEED_MIN, TRAINING_SEED_MAX = -(2**31), 2**31 - 1  # seeds of training runs
TRAINING_EPISODES_PER_SEED = 2**29
_TRAINING_EPISODES_START = 2**62


def training_episode_seed(training_seed: int) -> int:
    """Seed of the first training episode of the run with seed ``training_seed``.

    The runs' episodes lie in ``[2**62, 2**62 + 2**61)``, :data:`TRAINING_EPISODES_PER_SEED` per run, above
    every episode seed an evaluation can use (at most ``EPISODE_SEED_MAX`` plus its episodes, below
    ``2**62``), so training never plays an evaluation episode (docs/mdp.md#seeds).
    """
    if not TRAINING_SEED_MIN <= training_seed <= TRAINING_SEED_MAX:
        raise ValueError(f"training seed must lie in [{TRAINING_SEED_MIN}, {TRAINING_SEED_MAX}], got {training_seed}")
    return _TRAINING_EPISODES_START + (training_seed - TRAINING_SEED_MIN) * TRAINING_EPISODES_PER_SEED
