"""What every designer of the reward-design loop (:mod:`laenet.design.loop`) is: a :class:`Designer` that
answers requests with a :class:`Proposal`, one answer per candidate; and the names of the candidates
(:func:`candidate_key`), which the loop gives and a designer may read back (:func:`slot_of`)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

from laenet.design.designers.prompting import CandidateFeedback


@dataclass(frozen=True)
class Proposal:
    """What a designer was asked (a JSON-able record of its prompt) and its answers, one per candidate;
    ``note`` is a line the loop shows and journals (e.g. that the model's endpoint failed this round)."""

    prompt: dict[str, Any]
    responses: list[str]
    note: str | None = None


def candidate_key(round_index: int, slot: int, attempt: int) -> str:
    """``r1c2`` (round 1, slot 2), ``r1c2a1`` (its first repair)."""
    return f"r{round_index}c{slot}" + (f"a{attempt}" if attempt else "")


def slot_of(key: str) -> int:
    """The slot of a candidate's key (:func:`candidate_key`)."""
    return int(key.split("c", 1)[1].partition("a")[0])


class Designer(Protocol):
    """Writes candidate rewards as answers that the loop's answer kind reads (code or the reward language).

    ``key`` names the request in the journal (``r0``, ``r1c2a1``, ...); a designer that draws random numbers
    seeds them with it, so that a resumed run gets the same answers.  ``refine`` is shown ``feedback`` (the
    previous round's candidates and the archive of the best so far) and the whole ``population`` (every
    candidate of every round so far, in order).
    """

    name: str

    def identity(self) -> dict[str, Any]:
        """What decides the answers (compared when a run is resumed)."""
        ...

    def initial(self, key: str, k: int) -> Proposal: ...

    def refine(
        self,
        key: str,
        round_index: int,
        feedback: Sequence[CandidateFeedback],
        k: int,
        population: Sequence[CandidateFeedback] = (),
    ) -> Proposal: ...

    def repair(self, key: str, prompt: Mapping[str, Any], answer: str, reason: str) -> Proposal: ...

    def usage(self) -> dict[str, int]: ...
