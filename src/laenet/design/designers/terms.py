"""The reward vocabulary of the LLM-free searches: the genes (named terms of the reward language with the range
their weights are drawn from) and the term shapes that the numeric search tunes
(docs/llara.md#designers-evolve-the-numeric-search-the-hybrid).

Every candidate of every designer is a :class:`~laenet.model.reward_language.RewardSpec`.  A term's *shape* is
what a weight does not change: its field, unit, transforms, reduction and the sign of its weight.  The
searches change weights (and a VaR's quantile) and switch shapes on and off; the language model changes the
shapes themselves.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from laenet.model.reward_language import (
    MAX_NAME_CHARS,
    MAX_WEIGHT,
    NAMED_TERMS,
    RewardSpec,
    Term,
    parse_answer,
    spec_of,
)

MIN_SEARCH_WEIGHT = 1e-3  # the smallest weight magnitude a search gives a term
SIGNIFICANT_DIGITS = 3  # weights are kept to 3 significant digits (a weight is a choice, not a measurement)


@dataclass(frozen=True)
class Gene:
    """A named term of the language (weight +1 or -1: its sign) and the range of its weight's magnitude."""

    name: str
    low: float
    high: float

    @property
    def term(self) -> Term:
        return term_of(NAMED_TERMS[self.name])


# the terms of the evolutionary baseline and the numeric search's start: the built-ins' terms and three shaping
# terms (an approach to the worst user, a bonus per finished upload, a cost per slot), with weight ranges
# around the scales of the built-in rewards
GENES: dict[str, Gene] = {
    gene.name: gene
    for gene in (
        Gene("max_backlog", 0.2, 2.0),
        Gene("tail_backlog", 0.2, 2.0),
        Gene("mean_backlog", 0.2, 2.0),
        Gene("throughput", 0.05, 1.0),
        Gene("approach", 0.01, 0.3),
        Gene("finished_bonus", 0.5, 20.0),
        Gene("slot_penalty", 0.1, 5.0),
    )
}
OBJECTIVE_GENES = ("max_backlog", "tail_backlog", "mean_backlog", "slot_penalty")  # a candidate keeps one of them


def term_of(data: Mapping[str, Any]) -> Term:
    """A :class:`Term` from its JSON form (validated as an answer's term is)."""
    return Term.model_validate_json(json.dumps(data))


def rounded(value: float) -> float:
    """``value`` to :data:`SIGNIFICANT_DIGITS` significant digits."""
    return float(f"{value:.{SIGNIFICANT_DIGITS}g}")


def shape_of(term: Term) -> str:
    """The term's shape as text: ``field/unit/transforms/reduce/sign`` (weight and q left out)."""
    sign = "+" if term.weight > 0 else "-"
    return f"{term.field}/{term.unit}/{'+'.join(term.transforms)}/{term.reduce}/{sign}"


def with_weight(term: Term, magnitude: float, q: float | None = None, name: str | None = None) -> Term:
    """``term`` with its weight's magnitude (sign kept) and, for a VaR, its quantile replaced."""
    sign = 1.0 if term.weight > 0 else -1.0
    changes: dict[str, Any] = {"weight": sign * min(MAX_WEIGHT, rounded(magnitude))}
    if q is not None and term.reduce == "var":
        changes["q"] = round(q, 2)
    if name is not None:
        changes["name"] = name
    return term.model_copy(update=changes)


def spec_text(spec: RewardSpec) -> str:
    """A spec as the answer text a designer gives (compact JSON, which :func:`parse_answer` reads back)."""
    return json.dumps(spec.to_json())


def make_spec(terms: Sequence[Term], reasoning: str) -> RewardSpec:
    """A validated spec of ``terms`` (names made distinct) with a reasoning of at most 300 characters."""
    names: set[str] = set()
    unique = []
    for term in terms:
        name, n = term.name, 1
        while name in names:
            n += 1
            name = f"{term.name[: MAX_NAME_CHARS - 3]}_{n}"
        names.add(name)
        unique.append(term if name == term.name else term.model_copy(update={"name": name}))
    return spec_of({"reasoning": reasoning[:300], "terms": [t.model_dump(mode="json") for t in unique]})


def spec_of_answer(text: str) -> RewardSpec | None:
    """The spec of a structured answer (None for anything else)."""
    return parse_answer(text).spec


def structure_key(spec: RewardSpec) -> tuple[tuple[str, float, float], ...]:
    """What makes two specs the same reward: each term's shape, weight and quantile (names and reasoning left
    out), in a fixed order."""
    return tuple(sorted((shape_of(t), t.weight, t.q if t.reduce == "var" else 0.0) for t in spec.terms))


def gene_of(term: Term) -> Gene | None:
    """The gene whose term has this shape, if any."""
    shape = shape_of(term)
    return next((gene for gene in GENES.values() if shape_of(gene.term) == shape), None)


def ranges_of(population: Sequence[RewardSpec]) -> dict[str, tuple[Term, float, float]]:
    """The pool of term shapes a numeric search tunes: the genes' shapes, then every other shape of the
    ``population`` in order of appearance, each with a template term and its weight range (a gene's own range;
    for a shape a designer introduced, one decade either side of the weight it first had)."""
    pool: dict[str, tuple[Term, float, float]] = {}
    for gene in GENES.values():
        pool[shape_of(gene.term)] = (gene.term, gene.low, gene.high)
    for spec in population:
        for term in spec.terms:
            shape = shape_of(term)
            if shape in pool or term.weight == 0:
                continue
            magnitude = abs(term.weight)
            low = max(MIN_SEARCH_WEIGHT, magnitude / 10)
            pool[shape] = (term, low, max(low * 1.01, min(MAX_WEIGHT, magnitude * 10)))
    return pool


def pool_json(pool: Mapping[str, tuple[Term, float, float]]) -> list[dict[str, Any]]:
    """The pool as JSON (for the journal): the shape, its template term and its range."""
    return [{"shape": s, "term": t.model_dump(mode="json"), "low": lo, "high": hi} for s, (t, lo, hi) in pool.items()]


def pool_from_json(data: Sequence[Mapping[str, Any]]) -> dict[str, tuple[Term, float, float]]:
    return {str(d["shape"]): (term_of(d["term"]), float(d["low"]), float(d["high"])) for d in data}
