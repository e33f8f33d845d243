"""The hybrid designer: a language model proposes structures, a numeric search tunes the whole population.

Each round, ``round(llm_share * K)`` of the K candidates come from the language model (an
:class:`~laenet.design.designers.llm_designer.LLMDesigner` with structured answers).  The first round asks it
the initial prompt; every later round shows it the population
(:func:`~laenet.design.designers.prompting.population_messages`: the best rewards with their latencies,
their agreement on the reference flights and each term's statistics over training) and asks for a structural
change: a term added or removed, a reduction or a transform
changed.  The other candidates come from :class:`~laenet.design.designers.numeric.NumericSearch` over the whole
population, the model's earlier proposals included, so that a term the model introduced is tuned and
combined with the others; the first round's numeric candidates are the ``bottleneck`` reward, eq. 44 and the
search's random start.  Share 0 is the numeric search alone (the designer named ``numeric``), share 1 the
model alone.

A model answer that fails validation is repaired by the model, as the LLM designer's are (the loop's repair
request).  An endpoint that fails during a request (unreachable, an HTTP error after the retries, a time
limit, a prompt that does not fit its context) leaves the request to the numeric side: the proposal says so
in its note, which the loop prints in one line and journals, and the run goes on.  Every request records
where each answer came from (``sources``) and the numeric search's state (``search``), so that a repair and a
resumed run ask exactly what an uninterrupted run asks.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from laenet.design.designers.base import Proposal, slot_of
from laenet.design.designers.evolve import BOTTLENECK, RISK_AWARE
from laenet.design.designers.llm_client import LLMConstraintError, LLMContextError, LLMEndpointError
from laenet.design.designers.llm_designer import LLMDesigner
from laenet.design.designers.numeric import NumericSearch, Scored, SearchState
from laenet.design.designers.prompting import CandidateFeedback
from laenet.design.designers.terms import spec_of_answer, spec_text, structure_key
from laenet.errors import LaenetError
from laenet.model.reward_language import RewardSpec

MODEL, NUMERIC = "model", "numeric"
SHOWN = 4  # best candidates the model is shown with their terms and statistics
DEFAULT_LLM_SHARE = 0.25


def model_slots(share: float, k: int) -> int:
    """The candidates of a round of ``k`` that the model writes: ``share * k`` rounded half up."""
    return min(k, math.floor(share * k + 0.5))


def population_of(candidates: Sequence[CandidateFeedback]) -> list[Scored]:
    """The structured candidates of ``candidates`` as the numeric search's population (code answers and
    answers that did not parse are left out)."""
    out = []
    for candidate in candidates:
        spec = spec_of_answer(candidate.code) if candidate.language == "json" else None
        if spec is not None:
            out.append(Scored(candidate.name, spec, candidate.latency_s))
    return out


class HybridDesigner:
    """Structures from a language model, weights from a numeric search over the population."""

    answer_kind = "structured"  # its answers are the reward language's

    def __init__(self, search: NumericSearch, model: LLMDesigner | None = None, llm_share: float = 0.0) -> None:
        if not 0.0 <= llm_share <= 1.0:
            raise LaenetError(f"--llm-share must be in [0, 1], got {llm_share}")
        if model is None and llm_share > 0:
            raise LaenetError("--llm-share above 0 needs a model (--local-model or --base-url)")
        self.search = search
        self.model = model
        self.llm_share = llm_share
        self.name = "hybrid" if model is not None else "numeric"

    def identity(self) -> dict[str, Any]:
        identity: dict[str, Any] = {"designer": self.name, "llm_share": self.llm_share, **self.search.identity()}
        if self.model is not None:
            identity["model"] = self.model.identity()
        return identity

    def usage(self) -> dict[str, Any]:
        return self.model.usage() if self.model is not None else {}

    # ------------------------------------------------------------------------------------------ requests
    def _from_model(self, ask: Callable[[], Proposal], what: str) -> tuple[Proposal | None, str | None]:
        """The model's proposal, or None and the note of why the numeric side takes its place."""
        try:
            return ask(), None
        except LLMConstraintError:
            raise  # the endpoint refuses the answer's form: a setting to change, not a failure to ride out
        except (LLMEndpointError, LLMContextError) as exc:
            return None, f"{what}: the model's endpoint failed ({exc}); the numeric search takes its candidates"

    def _propose(
        self, key: str, k: int, population: Sequence[Scored], ask_model: Callable[[int], Proposal], seeds: bool
    ) -> Proposal:
        n = model_slots(self.llm_share, k) if self.model is not None else 0
        proposal, note = self._from_model(lambda: ask_model(n), f"request {key}") if n else (None, None)
        model_answers = proposal.responses if proposal is not None else []
        taken = [s for s in (spec_of_answer(a) for a in model_answers) if s is not None]
        start: list[RewardSpec] = []
        if seeds:  # the first round starts the numeric side from the built-in rewards the model did not propose
            given = {structure_key(s) for s in taken}
            start = [g.spec(o) for g, o in ((BOTTLENECK, "seed: the bottleneck reward"), (RISK_AWARE, "seed: eq. 44"))]
            start = [s for s in start if structure_key(s) not in given][: k - len(model_answers)]
        state = SearchState.of(population)
        asked = self.search.ask(key, state, k - len(model_answers) - len(start), [*taken, *start])
        numeric_answers = [spec_text(s) for s in [*start, *asked]]
        prompt: dict[str, Any] = {
            "designer": self.name,
            "llm_share": self.llm_share,
            "sources": [MODEL] * len(model_answers) + [NUMERIC] * len(numeric_answers),
            "search": state.to_json(),
        }
        if proposal is not None:
            prompt["model"] = proposal.prompt
        if note is not None:
            prompt["model_failure"] = note
        return Proposal(prompt, [*model_answers, *numeric_answers], note)

    def initial(self, key: str, k: int) -> Proposal:
        model = self.model
        return self._propose(key, k, [], lambda n: model.initial(key, n) if model else _none(), seeds=True)

    def refine(
        self,
        key: str,
        round_index: int,
        feedback: Sequence[CandidateFeedback],
        k: int,
        population: Sequence[CandidateFeedback] = (),
    ) -> Proposal:
        model = self.model
        return self._propose(
            key,
            k,
            population_of(population),
            lambda n: model.restructure(round_index, population, n, SHOWN) if model else _none(),
            seeds=False,
        )

    def repair(self, key: str, prompt: Mapping[str, Any], answer: str, reason: str) -> Proposal:
        """The model repairs its own answer (its conversation continued with the reason); a numeric answer, or
        one the model cannot repair because its endpoint failed, is replaced by a new ask of the search."""
        source = prompt.get("source") or prompt["sources"][slot_of(key)]
        state = SearchState.from_json(prompt["search"])
        note = None
        if source == MODEL and self.model is not None:
            model = self.model
            repaired, note = self._from_model(lambda: model.repair(key, prompt["model"], answer, reason), key)
            if repaired is not None:
                return Proposal(
                    {"designer": self.name, "source": MODEL, "model": repaired.prompt, "search": prompt["search"]},
                    repaired.responses,
                )
        rejected = spec_of_answer(answer)
        (spec,) = self.search.ask(key, state, 1, [rejected] if rejected is not None else [])
        replaced: dict[str, Any] = {"designer": self.name, "source": NUMERIC, "search": prompt["search"]}
        if note is not None:
            replaced["model_failure"] = note
        return Proposal(replaced, [spec_text(spec)], note)


def _none() -> Proposal:
    raise AssertionError("no model to ask")
