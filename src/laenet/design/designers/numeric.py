"""A numeric search over the weights of the population's reward terms: Optuna's TPE, ask/tell over a round.

Every scored candidate of the population (every designer's, the language model's included) is a trial of a
TPE sampler (``optuna.samplers.TPESampler``, multivariate and grouped, so that a term that is off has no
weight): for each term shape of the pool (:func:`~laenet.design.designers.terms.ranges_of`: the genes, then
every shape a candidate introduced) whether it is on, the magnitude of its weight (log scale, in the shape's
range) and, for a VaR, its quantile; the trial's value is the candidate's score, the mean episode latency
(minimised).  A round asks the sampler for its candidates one after the other; the asked trials stay pending,
so that the sampler's constant liar spreads them.  A proposal that repeats a candidate, has no term with a
negative weight (nothing that costs: a reward without one teaches nothing about latency) or more terms
than the language allows is told as failed and asked again.

The sampler is created afresh for every request, seeded with the run seed and the request's key, and fed the
trials in the population's order: its answers are a function of the journal, which holds the population, and
the state each request used (:meth:`SearchState.to_json`, in the request's prompt file), so that ``--resume``
asks exactly the same candidates again (tests/test_design_hybrid.py).
"""

from __future__ import annotations

import warnings
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import optuna
from optuna.distributions import BaseDistribution, CategoricalDistribution, FloatDistribution
from optuna.trial import Trial, TrialState, create_trial

from laenet.design.designers.terms import (
    make_spec,
    pool_from_json,
    pool_json,
    ranges_of,
    shape_of,
    structure_key,
    with_weight,
)
from laenet.model.reward_language import MAX_Q, MAX_TERMS, RewardSpec, Term, spec_of

STARTUP_TRIALS = 4  # scored trials before TPE models them (until then: independent random draws in the ranges)
SEARCH_MIN_Q = 0.5  # a VaR's quantile is searched in [0.5, 1]: from the median user to the worst
FRESH_TRIES = 30  # asks for a proposal that is new and valid before a repeated one is accepted
Pool = dict[str, tuple[Term, float, float]]

optuna.logging.set_verbosity(optuna.logging.WARNING)


@dataclass(frozen=True)
class Scored:
    """A candidate of the population: its name, spec and score (None: rejected or failed)."""

    name: str
    spec: RewardSpec
    latency_s: float | None


@dataclass(frozen=True)
class SearchState:
    """What a request of the search depends on: the pool of term shapes with their ranges, and the
    population (its scored candidates are the trials; all of them are not proposed again)."""

    pool: Pool
    population: tuple[Scored, ...]

    @classmethod
    def of(cls, population: Sequence[Scored]) -> SearchState:
        return cls(ranges_of([c.spec for c in population]), tuple(population))

    def to_json(self) -> dict[str, Any]:
        return {
            "pool": pool_json(self.pool),
            "population": [
                {"name": c.name, "spec": c.spec.to_json(), "latency_s": c.latency_s} for c in self.population
            ],
        }

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> SearchState:
        population = tuple(
            Scored(str(c["name"]), spec_of(c["spec"]), None if c["latency_s"] is None else float(c["latency_s"]))
            for c in data["population"]
        )
        return cls(pool_from_json(data["pool"]), population)


def _distributions(pool: Pool, params: Mapping[str, Any]) -> dict[str, BaseDistribution]:
    out: dict[str, BaseDistribution] = {}
    for shape, (template, low, high) in pool.items():
        out[f"on:{shape}"] = CategoricalDistribution((False, True))
        if params.get(f"on:{shape}"):
            out[f"w:{shape}"] = FloatDistribution(low, high, log=True)
            if template.reduce == "var":
                out[f"q:{shape}"] = FloatDistribution(SEARCH_MIN_Q, MAX_Q)
    return out


def encode(spec: RewardSpec, pool: Pool) -> dict[str, Any]:
    """A spec as the parameters of a trial over ``pool``: each shape on or off, its weight's magnitude and a
    VaR's quantile (clipped into the ranges; of two terms of one shape, the first)."""
    terms: dict[str, Term] = {}
    for term in spec.terms:
        if term.weight != 0:
            terms.setdefault(shape_of(term), term)
    params: dict[str, Any] = {}
    for shape, (template, low, high) in pool.items():
        found = terms.get(shape)
        params[f"on:{shape}"] = found is not None
        if found is not None:
            params[f"w:{shape}"] = min(high, max(low, abs(found.weight)))
            if template.reduce == "var":
                params[f"q:{shape}"] = min(MAX_Q, max(SEARCH_MIN_Q, found.q))
    return params


def _suggested(trial: Trial, pool: Pool) -> list[Term]:
    terms = []
    for shape, (template, low, high) in pool.items():
        if trial.suggest_categorical(f"on:{shape}", (False, True)):
            weight = trial.suggest_float(f"w:{shape}", low, high, log=True)
            q = trial.suggest_float(f"q:{shape}", SEARCH_MIN_Q, MAX_Q) if template.reduce == "var" else None
            terms.append(with_weight(template, weight, q=q))
    return terms


class NumericSearch:
    """TPE over the on/off switches, weights and quantiles of the population's term shapes."""

    name = "tpe"

    def __init__(self, seed: int = 0, startup_trials: int = STARTUP_TRIALS) -> None:
        self.seed = seed
        self.startup_trials = startup_trials

    def identity(self) -> dict[str, Any]:
        return {"search": self.name, "optuna": optuna.__version__, "seed": self.seed, "startup": self.startup_trials}

    def _sampler_seed(self, key: str) -> int:
        return (self.seed * 1_000_003 + zlib.crc32(key.encode("utf-8"))) % 2**32

    def ask(self, key: str, state: SearchState, k: int, taken: Sequence[RewardSpec] = ()) -> list[RewardSpec]:
        """``k`` new candidates for request ``key``, none the same reward as a candidate of the population, of
        ``taken`` or of each other (unless :data:`FRESH_TRIES` asks found none)."""
        if k <= 0:
            return []
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            sampler = optuna.samplers.TPESampler(
                seed=self._sampler_seed(key),
                n_startup_trials=self.startup_trials,
                multivariate=True,
                group=True,
                constant_liar=True,
            )
            study = optuna.create_study(direction="minimize", sampler=sampler)
        trials = []
        for candidate in state.population:
            if candidate.latency_s is None:
                continue
            params = encode(candidate.spec, state.pool)
            trials.append(
                create_trial(params=params, distributions=_distributions(state.pool, params), value=candidate.latency_s)
            )
        study.add_trials(trials)
        seen = {structure_key(c.spec) for c in state.population} | {structure_key(s) for s in taken}
        proposals = []
        for _ in range(k):
            spec = None
            for attempt in range(FRESH_TRIES):
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
                    trial = study.ask()
                    terms = _suggested(trial, state.pool)
                valid = 0 < len(terms) <= MAX_TERMS and any(t.weight < 0 for t in terms)
                if valid:
                    spec = make_spec(terms, f"numeric search ({self.name}), request {key}, trial {trial.number}")
                    if structure_key(spec) not in seen or attempt == FRESH_TRIES - 1:
                        break
                study.tell(trial, state=TrialState.FAIL)
                spec = None
            if spec is None:  # no valid proposal in FRESH_TRIES asks: the best candidate's terms, each reweighted
                spec = self._fallback(state, key)
            seen.add(structure_key(spec))
            proposals.append(spec)
        return proposals

    def _fallback(self, state: SearchState, key: str) -> RewardSpec:
        scored = [c for c in state.population if c.latency_s is not None]
        best = min(scored, key=lambda c: (c.latency_s, c.name)).spec if scored else None
        terms = list(best.terms[:MAX_TERMS]) if best is not None else [next(iter(state.pool.values()))[0]]
        return make_spec([with_weight(t, abs(t.weight) * 1.1) for t in terms], f"numeric search, request {key}")
