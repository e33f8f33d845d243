"""The limits and sample sizes of a candidate's runtime check (:class:`SandboxLimits`), without torch, so that
the command line takes its defaults from here."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class SandboxLimits:
    """Limits and sample sizes of the runtime check; ``num_users`` should be the scenario's N.

    ``static_rules=False`` skips stage 2, so that tests can show that the isolation holds on its own.
    """

    time_s: float = 2.0  # wall time for the static rules, running the module and every call, once ready
    memory_mb: int = 512  # address space the candidate may add to the ready process
    startup_s: float = 300.0  # for starting the process (importing torch), not charged to the candidate
    num_envs: int = 8
    num_users: int = 4
    seed: int = 0
    static_rules: bool = True
