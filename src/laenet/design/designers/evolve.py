"""The LLM-free designer: an evolutionary search over weighted sums of built-in reward terms.

A :class:`Genome` is a non-negative weight per term of :data:`TERMS` (zero switches a term off) and the
quantile ``q`` of the value-at-risk term.  :func:`render` writes a genome as the Python source of a
``reward(ctx)`` with the weights as module constants, so an evolved candidate goes through exactly the path
of an LLM answer (checks, candidate file, training, journal) and :func:`genome_of` reads it back from the code.

:class:`EvolveDesigner` plays the designer's part in the loop of :mod:`laenet.design.loop`: the first round is
the hand-made ``bottleneck`` reward, the paper's risk-aware reward (eq. 44) and random genomes; every later
round breeds offspring of the scored candidates it is shown (binary tournament on the score, uniform
crossover, log-normal weight mutation, switching terms on and off, moving ``q``).  Its random numbers are
seeded by the run seed and the request's key, so a resumed run breeds exactly the same offspring.  It is the
baseline that an LLM designer has to beat with the same budget.
"""

from __future__ import annotations

import ast
import math
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from laenet.design.designers.base import Proposal
from laenet.design.designers.prompting import CandidateFeedback


@dataclass(frozen=True)
class Term:
    """A reward term: its source expression (a tensor of shape (E,)), and the range random weights come from."""

    expression: str
    low: float
    high: float


TERMS: dict[str, Term] = {
    "max_backlog": Term("-ctx.backlog_after.max(dim=-1).values / MBIT", 0.2, 2.0),
    "tail_backlog": Term("-value_at_risk(ctx.backlog_after, Q) / MBIT", 0.2, 2.0),
    "mean_backlog": Term("-ctx.backlog_after.mean(dim=-1) / MBIT", 0.2, 2.0),
    "throughput": Term("ctx.bits_sent.sum(dim=-1) / MBIT", 0.05, 1.0),
    "approach": Term("(ctx.dist_before.gather(-1, worst) - ctx.dist_after.gather(-1, worst))[..., 0]", 0.01, 0.3),
    "finished_bonus": Term("(ctx.finished & (ctx.backlog_before > 0)).sum(dim=-1).to(ctx.rate.dtype)", 0.5, 20.0),
    "slot_penalty": Term("-torch.ones_like(ctx.rate[:, 0])", 0.1, 5.0),
}
OBJECTIVE_TERMS = ("max_backlog", "tail_backlog", "mean_backlog", "slot_penalty")  # a genome keeps one of them
QUANTILES = (0.5, 0.75, 1.0)
DEFAULT_Q = 0.75
SWITCH_PROBABILITY = 1.0 / len(TERMS)
MUTATE_PROBABILITY = 0.5
WEIGHT_SIGMA = 0.5  # log-normal step of a weight mutation
QUANTILE_PROBABILITY = 0.3
CROSSOVER_PROBABILITY = 0.5
FRESH_TRIES = 50  # attempts at an offspring not seen before


@dataclass(frozen=True)
class Genome:
    """Weights of the terms (absent or zero: off) and the VaR quantile."""

    weights: tuple[tuple[str, float], ...]
    q: float = DEFAULT_Q

    @classmethod
    def of(cls, weights: Mapping[str, float], q: float = DEFAULT_Q) -> Genome:
        """A genome with the terms in :data:`TERMS` order, zero weights dropped, 3 significant digits, and
        ``q`` at its default when the VaR term is off (where it means nothing)."""
        kept = tuple((name, float(f"{weights[name]:.3g}")) for name in TERMS if weights.get(name, 0.0) > 0)
        return cls(kept, q if "tail_backlog" in dict(kept) else DEFAULT_Q)

    @property
    def active(self) -> dict[str, float]:
        return dict(self.weights)

    def describe(self) -> str:
        parts = [f"{w:g}*{name}" + (f"(q={self.q:g})" if name == "tail_backlog" else "") for name, w in self.weights]
        return " + ".join(parts)


BOTTLENECK = Genome.of({"max_backlog": 1.0})
RISK_AWARE = Genome.of({"tail_backlog": 1.0, "throughput": 0.5, "approach": 0.1}, q=0.75)  # eq. 44 defaults

_HEADER = '''"""Evolved reward (laenet design-reward --designer evolve): {description}."""

import math

import torch

MBIT = 1.0e6
'''
_VALUE_AT_RISK = '''

def value_at_risk(values, q):
    """Empirical q-quantile along the last axis: inf{tau : (1/N) sum_n 1{v_n <= tau} >= q}."""
    k = max(1, math.ceil(q * values.shape[-1] - 1e-12))
    return values.sort(dim=-1).values[..., k - 1]
'''


def render(genome: Genome) -> str:
    """The genome as the source of a standalone ``reward(ctx)`` returning ``(rewards, components)``."""
    active = genome.active
    lines = [_HEADER.format(description=genome.describe())]
    if "tail_backlog" in active:
        lines.append(f"Q = {genome.q!r}\n")
    lines.append(f"WEIGHTS = {tuple(active.items())!r}  # (term, weight) pairs: a constant, not a dict\n")
    if "tail_backlog" in active:
        lines.append(_VALUE_AT_RISK)
    body = ["", "", "def reward(ctx):"]
    if "approach" in active:
        body.append("    worst = ctx.backlog_before.argmax(dim=-1, keepdim=True)  # the bottleneck user")
    body.append("    terms = {")
    body += [f'        "{name}": {TERMS[name].expression},' for name in active]
    body += [
        "    }",
        "    weights = dict(WEIGHTS)",
        "    components = {name: weights[name] * value for name, value in terms.items()}",
        "    return sum(components.values()), components",
        "",
    ]
    return "".join(lines) + "\n".join(body)


def genome_of(code: str) -> Genome | None:
    """The genome of code written by :func:`render`, or None for any other code."""
    try:
        tree = ast.parse(code)
    except SyntaxError:
        return None
    constants = {}
    for node in tree.body:
        if isinstance(node, ast.Assign) and len(node.targets) == 1 and isinstance(node.targets[0], ast.Name):
            try:
                constants[node.targets[0].id] = ast.literal_eval(node.value)
            except ValueError:
                continue
    pairs = constants.get("WEIGHTS")
    try:
        weights = dict(pairs) if isinstance(pairs, tuple) else None
    except (TypeError, ValueError):
        return None
    if not weights or not set(weights) <= set(TERMS):
        return None
    q = constants.get("Q", DEFAULT_Q)
    return Genome.of({str(k): float(v) for k, v in weights.items()}, float(q))


def _log_uniform(rng: np.random.Generator, term: Term) -> float:
    return float(math.exp(rng.uniform(math.log(term.low), math.log(term.high))))


def _with_objective(weights: dict[str, float], rng: np.random.Generator) -> dict[str, float]:
    if not any(weights.get(name, 0.0) > 0 for name in OBJECTIVE_TERMS):
        name = OBJECTIVE_TERMS[int(rng.integers(len(OBJECTIVE_TERMS)))]
        weights[name] = _log_uniform(rng, TERMS[name])
    return weights


def random_genome(rng: np.random.Generator) -> Genome:
    """Each term on with probability 1/2 and a log-uniform weight, ``q`` uniform over :data:`QUANTILES`."""
    weights = {name: _log_uniform(rng, term) for name, term in TERMS.items() if rng.random() < 0.5}
    return Genome.of(_with_objective(weights, rng), float(rng.choice(QUANTILES)))


def mutate(genome: Genome, rng: np.random.Generator) -> Genome:
    """Switch terms on or off, rescale active weights log-normally, sometimes move ``q``."""
    weights = genome.active
    for name, term in TERMS.items():
        if rng.random() < SWITCH_PROBABILITY:
            if name in weights:
                del weights[name]
            else:
                weights[name] = _log_uniform(rng, term)
        elif name in weights and rng.random() < MUTATE_PROBABILITY:
            weights[name] *= float(math.exp(rng.normal(0.0, WEIGHT_SIGMA)))
    q = genome.q
    if rng.random() < QUANTILE_PROBABILITY:
        q = float(rng.choice([v for v in QUANTILES if v != q]))
    return Genome.of(_with_objective(weights, rng), q)


def crossover(a: Genome, b: Genome, rng: np.random.Generator) -> Genome:
    """Each term's weight (or its absence) and ``q`` from either parent with equal probability."""
    wa, wb = a.active, b.active
    weights = {name: (wa if rng.random() < 0.5 else wb).get(name, 0.0) for name in TERMS}
    return Genome.of(_with_objective(weights, rng), a.q if rng.random() < 0.5 else b.q)


def _fenced(genome: Genome, origin: str) -> str:
    return f"{origin}: {genome.describe()}\n\n```python\n{render(genome)}```\n"


class EvolveDesigner:
    """Genetic search over :data:`TERMS` weightings, with the interface of an LLM designer."""

    name = "evolve"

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
        return Proposal(prompt, [_fenced(g, o) for g, o in zip(genomes, origins)])

    def refine(self, key: str, round_index: int, feedback: Sequence[CandidateFeedback], k: int) -> Proposal:
        """``k`` offspring of the scored candidates of ``feedback``, none a copy of a parent or a sibling."""
        scored = sorted((c for c in feedback if c.latency_s is not None), key=lambda c: (c.latency_s, c.name))
        pool = [
            {"name": c.name, "latency_s": c.latency_s, "genome": _genome_json(g)}
            for c in scored
            if (g := genome_of(c.code)) is not None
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
            answers.append(_fenced(child, origin))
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
