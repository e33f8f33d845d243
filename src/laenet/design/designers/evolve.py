"""The LLM-free designer: an evolutionary search over weighted sums of the reward language's named terms.

A :class:`Genome` is a non-negative weight per gene of :data:`~laenet.design.designers.terms.GENES` (zero
switches a gene off) and the quantile ``q`` of the value-at-risk gene.  :meth:`Genome.spec` makes it a
:class:`~laenet.model.reward_language.RewardSpec`, so an evolved candidate is a structured answer like any
other: validated, built from laenet's own blocks, trained in one go with its round and journaled as data
(docs/llara.md#structured-reward-answers); :func:`genome_of` reads a genome back from a spec.

:class:`EvolveDesigner` plays the designer's part in the loop of :mod:`laenet.design.loop`: the first round is
the hand-made ``bottleneck`` reward, the paper's risk-aware reward (eq. 44) and random genomes; every later
round breeds offspring of the scored candidates it is shown (binary tournament on the score, uniform
crossover, log-normal weight mutation, switching genes on and off, moving ``q``).  Its random numbers are
seeded by the run seed and the request's key, so a resumed run breeds exactly the same offspring.  It is the
baseline that the other designers have to beat with the same budget.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from laenet.design.designers.base import Proposal
from laenet.design.designers.prompting import CandidateFeedback
from laenet.design.designers.terms import (
    GENES,
    OBJECTIVE_GENES,
    Gene,
    gene_of,
    make_spec,
    rounded,
    spec_of_answer,
    spec_text,
    with_weight,
)
from laenet.model.reward_language import RewardSpec

QUANTILES = (0.5, 0.75, 1.0)
DEFAULT_Q = 0.75
SWITCH_PROBABILITY = 1.0 / len(GENES)
MUTATE_PROBABILITY = 0.5
WEIGHT_SIGMA = 0.5  # log-normal step of a weight mutation
QUANTILE_PROBABILITY = 0.3
CROSSOVER_PROBABILITY = 0.5
FRESH_TRIES = 50  # attempts at an offspring not seen before
VAR_GENE = "tail_backlog"


@dataclass(frozen=True)
class Genome:
    """Weights of the genes (absent or zero: off) and the VaR quantile."""

    weights: tuple[tuple[str, float], ...]
    q: float = DEFAULT_Q

    @classmethod
    def of(cls, weights: Mapping[str, float], q: float = DEFAULT_Q) -> Genome:
        """A genome with the genes in :data:`GENES` order, zero weights dropped, 3 significant digits, and
        ``q`` at its default when the VaR gene is off (where it means nothing)."""
        kept = tuple((name, rounded(weights[name])) for name in GENES if weights.get(name, 0.0) > 0)
        return cls(kept, q if VAR_GENE in dict(kept) else DEFAULT_Q)

    @property
    def active(self) -> dict[str, float]:
        return dict(self.weights)

    def describe(self) -> str:
        parts = [f"{w:g}*{name}" + (f"(q={self.q:g})" if name == VAR_GENE else "") for name, w in self.weights]
        return " + ".join(parts)

    def spec(self, reasoning: str = "") -> RewardSpec:
        """The genome as a reward-language answer: one term per active gene, its weight scaled."""
        terms = [with_weight(GENES[name].term, w, q=self.q) for name, w in self.weights]
        return make_spec(terms, reasoning or f"evolved: {self.describe()}")


BOTTLENECK = Genome.of({"max_backlog": 1.0})
RISK_AWARE = Genome.of({"tail_backlog": 1.0, "throughput": 0.5, "approach": 0.1}, q=0.75)  # eq. 44 defaults


def genome_of(spec: RewardSpec | None) -> Genome | None:
    """The genome of a spec made of genes only (each at most once), or None for any other spec."""
    if spec is None:
        return None
    weights: dict[str, float] = {}
    q = DEFAULT_Q
    for term in spec.terms:
        gene = gene_of(term)
        if gene is None or term.transforms != gene.term.transforms or gene.name in weights:
            return None
        weights[gene.name] = abs(term.weight)
        if gene.name == VAR_GENE:
            q = term.q
    return Genome.of(weights, q) if weights else None


def _log_uniform(rng: np.random.Generator, gene: Gene) -> float:
    return float(math.exp(rng.uniform(math.log(gene.low), math.log(gene.high))))


def _with_objective(weights: dict[str, float], rng: np.random.Generator) -> dict[str, float]:
    if not any(weights.get(name, 0.0) > 0 for name in OBJECTIVE_GENES):
        name = OBJECTIVE_GENES[int(rng.integers(len(OBJECTIVE_GENES)))]
        weights[name] = _log_uniform(rng, GENES[name])
    return weights


def random_genome(rng: np.random.Generator) -> Genome:
    """Each gene on with probability 1/2 and a log-uniform weight, ``q`` uniform over :data:`QUANTILES`."""
    weights = {name: _log_uniform(rng, gene) for name, gene in GENES.items() if rng.random() < 0.5}
    return Genome.of(_with_objective(weights, rng), float(rng.choice(QUANTILES)))


def mutate(genome: Genome, rng: np.random.Generator) -> Genome:
    """Switch genes on or off, rescale active weights log-normally, sometimes move ``q``."""
    weights = genome.active
    for name, gene in GENES.items():
        if rng.random() < SWITCH_PROBABILITY:
            if name in weights:
                del weights[name]
            else:
                weights[name] = _log_uniform(rng, gene)
        elif name in weights and rng.random() < MUTATE_PROBABILITY:
            weights[name] *= float(math.exp(rng.normal(0.0, WEIGHT_SIGMA)))
    q = genome.q
    if rng.random() < QUANTILE_PROBABILITY:
        q = float(rng.choice([v for v in QUANTILES if v != q]))
    return Genome.of(_with_objective(weights, rng), q)


def crossover(a: Genome, b: Genome, rng: np.random.Generator) -> Genome:
    """Each gene's weight (or its absence) and ``q`` from either parent with equal probability."""
    wa, wb = a.active, b.active
    weights = {name: (wa if rng.random() < 0.5 else wb).get(name, 0.0) for name in GENES}
    return Genome.of(_with_objective(weights, rng), a.q if rng.random() < 0.5 else b.q)


def _answer(genome: Genome, origin: str) -> str:
    return spec_text(genome.spec(f"{origin}: {genome.describe()}"))


class EvolveDesigner:
    """Genetic search over :data:`GENES` weightings, with the interface of every designer."""

    name = "evolve"
    answer_kind = "structured"  # its answers are the reward language's

    def __init__(self, seed: int = 0) -> None:
        self.seed = seed

    def _rng(self, key: str) -> np.random.Generator:
        return np.random.default_rng([self.seed, zlib.crc32(key.encode("utf-8"))])

    def identity(self) -> dict[str, Any]:
        return {"designer": self.name, "seed": self.seed}

    def usage(self) -> dict[str, int]:
        return {}

    def initial(self, key: str, k: int) -> Proposal:
        """The bottleneck reward, eq. 44 and random genomes."""
        rng = self._rng(key)
        genomes = [BOTTLENECK, RISK_AWARE][:k]
        origins = ["seed: the hand-made bottleneck reward", "seed: the risk-aware reward of eq. 44"][:k]
        while len(genomes) < k:
            genome = random_genome(rng)
            if genome not in genomes:
                genomes.append(genome)
                origins.append("seed: random genome")
        prompt = {"designer": self.name, "operator": "initial population", "seed": self.seed}
        return Proposal(prompt, [_answer(g, o) for g, o in zip(genomes, origins)])

    def refine(
        self,
        key: str,
        round_index: int,
        feedback: Sequence[CandidateFeedback],
        k: int,
        population: Sequence[CandidateFeedback] = (),
    ) -> Proposal:
        """``k`` offspring of the scored candidates of ``feedback``, none a copy of a parent or a sibling."""
        scored = sorted((c for c in feedback if c.latency_s is not None), key=lambda c: (c.latency_s, c.name))
        pool = [
            {"name": c.name, "latency_s": c.latency_s, "genome": _genome_json(g)}
            for c in scored
            if (g := genome_of(spec_of_answer(c.code))) is not None
        ]
        prompt = {
            "designer": self.name,
            "operator": "offspring of the scored pool",
            "round": round_index,
            "seed": self.seed,
            "pool": pool,
        }
        return Proposal(prompt, self._offspring(pool, k, self._rng(key)))

    def repair(self, key: str, prompt: Mapping[str, Any], answer: str, reason: str) -> Proposal:
        """A new offspring of the same pool in place of one that was rejected."""
        return Proposal(
            {**prompt, "operator": f"replacement of a rejected offspring ({reason})"},
            self._offspring(prompt.get("pool", []), 1, self._rng(key)),
        )

    def _offspring(self, pool: Sequence[Mapping[str, Any]], k: int, rng: np.random.Generator) -> list[str]:
        parents = [(str(p["name"]), _genome_from_json(p["genome"])) for p in pool]  # best first
        seen = {genome for _, genome in parents}
        answers = []
        for _ in range(k):
            for _ in range(FRESH_TRIES):
                child, origin = self._breed(parents, rng)
                if child not in seen:
                    break
            seen.add(child)
            answers.append(_answer(child, origin))
        return answers

    @staticmethod
    def _breed(parents: Sequence[tuple[str, Genome]], rng: np.random.Generator) -> tuple[Genome, str]:
        if not parents:
            return random_genome(rng), "random genome (no scored parent)"

        def tournament() -> tuple[str, Genome]:
            i, j = rng.integers(len(parents), size=2)
            return parents[min(i, j)]  # the pool is sorted best first

        name_a, a = tournament()
        if len(parents) > 1 and rng.random() < CROSSOVER_PROBABILITY:
            name_b, b = tournament()
            return mutate(crossover(a, b, rng), rng), f"offspring of {name_a} x {name_b}"
        return mutate(a, rng), f"mutant of {name_a}"


def _genome_json(genome: Genome) -> dict[str, Any]:
    return {"weights": genome.active, "q": genome.q}


def _genome_from_json(data: Mapping[str, Any]) -> Genome:
    return Genome.of({str(k): float(v) for k, v in data["weights"].items()}, float(data["q"]))
