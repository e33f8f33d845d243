"""What every designer of the reward-design loop (:mod:`laenet.design.loop`) is: a :class:`Designer` that
answers requests with a :class:`Proposal`, one answer per candidate."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

from laenet.design.designers.prompting import CandidateFeedback


@dataclass(frozen=True)
class Proposal:
    """What a designer was asked (a JSON-able record of its prompt) and its answers, one per candidate."""

    prompt: dict[str, Any]
    responses: list[str]


class Designer(Protocol):
    """Writes candidate rewards as answers that :func:`laenet.design.sandbox.check.check_response` can read.

    ``key`` names the request in the journal (``r0``, ``r1c2a1``, ...); a designer that draws random numbers
    seeds them with it, so that a resumed run gets the same answers.
    """

    name: str

    def identity(self) -> dict[str, Any]:
        """What decides the answers (compared when a run is resumed)."""
        ...

    def initial(self, key: str, k: int) -> Proposal: ...

    def refine(self, key: str, round_index: int, feedback: Sequence[CandidateFeedback], k: int) -> Proposal: ...

    def repair(self, key: str, prompt: Mapping[str, Any], answer: str, reason: str) -> Proposal: ...

    def usage(self) -> dict[str, int]: ...
