"""The designer that asks a language model: the initial, refinement and repair prompts of §V-B (eqs. 37, 39)
sent to an OpenAI-compatible endpoint through :class:`~laenet.design.designers.llm_client.LLMClient`."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping, Sequence
from dataclasses import asdict
from typing import Any

from laenet.design.designers.base import Proposal
from laenet.design.designers.llm_client import Constraint, LLMClient
from laenet.design.designers.prompting import (
    CandidateFeedback,
    PromptSet,
    initial_messages,
    population_messages,
    refinement_messages,
    repair_messages,
)
from laenet.design.sandbox.static_rules import MAX_CODE_ANSWER_CHARS
from laenet.design.sandbox.untrusted import valid_text
from laenet.model.scenario import Scenario


class LLMDesigner:
    """Candidates from an OpenAI-compatible model: initial, refinement and repair prompts of §V-B."""

    name = "llm"

    def __init__(
        self,
        client: LLMClient,
        scenario: Scenario,
        prompts: PromptSet,
        top_k: int = 2,
        insights: str | None = None,
        constraint: Constraint | None = None,
    ) -> None:
        self.client = client
        self.scenario = scenario
        self.prompts = prompts
        self.top_k = top_k
        self.insights = insights
        self.constraint = constraint  # the form the server must give structured answers

    def identity(self) -> dict[str, Any]:
        texts = json.dumps(asdict(self.prompts), sort_keys=True).encode("utf-8")
        identity = {
            "designer": self.name,
            "model": self.client.config.model,
            "temperature": self.client.config.temperature,
            "top_k": self.top_k,
            "insights": self.insights,
            "prompts_sha256": hashlib.sha256(texts).hexdigest(),
        }
        if self.constraint is not None:
            identity["constraint"] = {"kind": self.constraint.kind, "sha256": self.constraint.fingerprint()}
        return identity

    def _ask(self, messages: list[dict[str, str]], k: int) -> Proposal:
        prompt: dict[str, Any] = {
            "model": self.client.config.model,
            "temperature": self.client.config.temperature,
            "messages": messages,
        }
        if self.constraint is not None:
            prompt["constraint"] = self.constraint.kind
        return Proposal(prompt, self.client.sample(messages, k, self.constraint))

    def initial(self, key: str, k: int) -> Proposal:
        return self._ask(initial_messages(self.scenario, self.prompts), k)

    def refine(
        self,
        key: str,
        round_index: int,
        feedback: Sequence[CandidateFeedback],
        k: int,
        population: Sequence[CandidateFeedback] = (),
    ) -> Proposal:
        return self._ask(
            refinement_messages(self.scenario, feedback, round_index, self.top_k, self.insights, self.prompts), k
        )

    def restructure(self, round_index: int, population: Sequence[CandidateFeedback], k: int, shown: int) -> Proposal:
        """``k`` structural changes of the population's best rewards (the hybrid designer's request): the
        ``shown`` best with their scores, agreement and term statistics (:func:`population_messages`)."""
        return self._ask(
            population_messages(self.scenario, population, round_index, shown, self.insights, self.prompts), k
        )

    def repair(self, key: str, prompt: Mapping[str, Any], answer: str, reason: str) -> Proposal:
        return self._ask(repair_messages(prompt["messages"], quoted_answer(answer), reason, self.prompts), 1)

    def usage(self) -> dict[str, float]:
        return asdict(self.client.usage)


def quoted_answer(answer: str) -> str:
    """A rejected answer as the repair prompt quotes it back: valid Unicode text (lone surrogates replaced) of
    at most :data:`MAX_CODE_ANSWER_CHARS` characters, the longest answer the check reads."""
    text = valid_text(answer)
    if len(text) <= MAX_CODE_ANSWER_CHARS:
        return text
    return f"{text[:MAX_CODE_ANSWER_CHARS]}\n[... cut: the answer was {len(text)} characters long]"
