"""The two kinds of answer a designer gives the reward-design loop, as two strategies behind one interface.

:class:`CodeAnswers` are Python rewards a language model wrote: checked in isolated children (static rules,
a limited run on sample contexts), trained and scored in isolated children too (docs/trust-boundary.md#trust-boundary).
:class:`StructuredAnswers` are answers of the reward language (:mod:`laenet.model.reward_language`), from a
model or from laenet's own searches: parsed and validated in this process, built from laenet's own blocks,
ranked on the reference flights (:mod:`laenet.design.reference`) and trained a round in one go
(:mod:`laenet.design.round_training`).  The loop (:mod:`laenet.design.loop`) asks its :class:`AnswerKind` to
check answers, recall checks from the journal, show candidates to the designer, and which runner trains them.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any, Protocol

from laenet.design.evaluation import Runner
from laenet.design.reference import ReferenceFlights, agreement
from laenet.design.sandbox.check import CheckResult, check_contexts, check_responses
from laenet.design.sandbox.isolation import Isolation
from laenet.design.sandbox.limits import SandboxLimits
from laenet.design.sandbox.untrusted import unicode_problem
from laenet.errors import LaenetError
from laenet.model.reward_language import build_reward, parse_answer, render
from laenet.model.rewards import LAENET_WRITTEN, MODEL_WRITTEN, split_reward


@dataclass(frozen=True)
class StructuredVerdict:
    """What the check of a structured answer found besides its verdict: the answer as data, its returns on
    the reference flights, their rank agreement with latency and its clearest inversion (None for answers
    that did not parse)."""

    spec: dict[str, Any] | None = None
    agreement: float | None = None
    inversion: str | None = None
    returns: list[float] | None = None


class AnswerKind(Protocol):
    """How the loop checks, trains and shows one kind of answer."""

    name: str
    provenance: str  # who wrote the candidates' code files: the model, or laenet from the answer's data
    runner: Runner  # trains the accepted candidates (and the baseline)

    def check(self, answers: Sequence[str]) -> list[tuple[CheckResult, dict[str, Any]]]:
        """A verdict per answer and what the journal's check event records besides it."""
        ...

    def remember(self, name: str, extra: Mapping[str, Any]) -> None:
        """Keep what the check of candidate ``name`` found (from :meth:`check`, or a journal event)."""
        ...

    def spec(self, name: str) -> dict[str, Any] | None:
        """The answer as data, for a training that builds it (None: a code answer, trained from its file)."""
        ...

    def shown(self, name: str, code: str) -> dict[str, Any]:
        """How candidate ``name`` is shown to the designer: its ``code`` (or data), ``language``,
        ``agreement`` and ``inversion``."""
        ...


class CodeAnswers:
    """Python rewards, checked in isolated children (in parallel) and trained in isolated children."""

    name = "code"
    provenance = MODEL_WRITTEN

    def __init__(self, runner: Runner, limits: SandboxLimits, workers: int | None, isolation: Isolation) -> None:
        self.runner = runner
        self.limits = limits
        self.workers = workers
        self.isolation = isolation

    def check(self, answers: Sequence[str]) -> list[tuple[CheckResult, dict[str, Any]]]:
        if not answers:
            return []
        return [(v, {}) for v in check_responses(list(answers), self.limits, self.workers, self.isolation)]

    def remember(self, name: str, extra: Mapping[str, Any]) -> None:
        pass

    def spec(self, name: str) -> dict[str, Any] | None:
        return None

    def shown(self, name: str, code: str) -> dict[str, Any]:
        return {"code": code, "language": "python", "agreement": None, "inversion": None}


class StructuredAnswers:
    """Answers of the reward language: validated and built here, ranked on the reference flights (flown when
    the first answer needs them), trained a round in one go; with ``precheck``, a reward that prefers a slower
    reference flight is rejected before training."""

    name = "structured"
    provenance = LAENET_WRITTEN

    def __init__(
        self, runner: Runner, limits: SandboxLimits, flights: Callable[[], ReferenceFlights], precheck: bool
    ) -> None:
        self.runner = runner
        self.limits = limits
        self.precheck = precheck
        self._fly = flights
        self._flights: ReferenceFlights | None = None
        self.verdicts: dict[str, StructuredVerdict] = {}

    def flights(self) -> ReferenceFlights:
        if self._flights is None:
            self._flights = self._fly()
        return self._flights

    def check_one(self, answer: str) -> tuple[CheckResult, StructuredVerdict]:
        """Parse and validate a structured answer here, build its reward from laenet's blocks, exercise it on
        the sample contexts and rank the reference flights with it (no model code runs)."""
        if problem := unicode_problem(answer):
            return CheckResult(False, problem, "", "parse"), StructuredVerdict()
        parsed = parse_answer(answer)
        if parsed.spec is None:
            return CheckResult(False, parsed.reason, "", "parse"), StructuredVerdict()
        reward = build_reward(parsed.spec)
        code = render(parsed.spec)
        data = parsed.spec.to_json()
        for label, ctx in check_contexts(self.limits).items():
            try:
                split_reward(reward(ctx), ctx.rate.shape[0], f"the reward on the '{label}' sample")
            except LaenetError as exc:
                return CheckResult(False, str(exc), code, "runtime"), StructuredVerdict(data)
        found = agreement(reward, self.flights())
        verdict = StructuredVerdict(data, found.tau, found.inversion, found.returns)
        if self.precheck and found.inversion is not None:
            return CheckResult(False, f"precheck: {found.inversion}", code, "precheck"), verdict
        return CheckResult(True, "", code, "passed"), verdict

    def check(self, answers: Sequence[str]) -> list[tuple[CheckResult, dict[str, Any]]]:
        return [(result, asdict(verdict)) for result, verdict in map(self.check_one, answers)]

    def remember(self, name: str, extra: Mapping[str, Any]) -> None:
        self.verdicts[name] = StructuredVerdict(
            extra.get("spec"), extra.get("agreement"), extra.get("inversion"), extra.get("returns")
        )

    def spec(self, name: str) -> dict[str, Any] | None:
        verdict = self.verdicts.get(name)
        return None if verdict is None else verdict.spec

    def shown(self, name: str, code: str) -> dict[str, Any]:
        verdict = self.verdicts.get(name, StructuredVerdict())
        return {
            "code": json.dumps(verdict.spec) if verdict.spec is not None else "",
            "language": "json",
            "agreement": verdict.agreement,
            "inversion": verdict.inversion,
        }
