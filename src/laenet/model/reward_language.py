"""A typed reward language for LLM answers that cannot be invalid (docs/llara.md#structured-reward-answers).

A structured answer is a JSON object ``{"reasoning": ..., "terms": [...]}``; each term is
``weight * reduce(transforms(field / unit))``: a field of the step context (per user, or per episode), an
optional unit scaling (Mbit, km), up to :data:`MAX_TRANSFORMS` bounded unary transforms, a reduction over the
users (max, min, mean, sum, the value at risk ``VaR_q``, the worst user's value) and a bounded weight.  The
reward is the sum of the terms, and every term is a logged component.  ``bottleneck`` and the risk-aware
reward of eq. 44 are both answers of this language (:data:`BOTTLENECK_ANSWER`, :func:`risk_aware_answer`).

The language exists three times, generated from the same tables: as the pydantic model :class:`RewardSpec`
(the authority: the parent validates every answer with it, :func:`parse_answer`), as a JSON schema
(:func:`json_schema`, for an endpoint's ``response_format``) and as a GBNF grammar (:func:`gbnf_grammar`, for
llama.cpp servers), the last two enforced by the server while it decodes.

:func:`build_reward` makes the reward from laenet's own building blocks (the functions of this module and
:func:`laenet.model.rewards.value_at_risk`); no model-written code runs.  :func:`render` writes the same reward as a
standalone, readable Python module whose helper functions are the sources of those very building blocks, so
that ``laenet train --reward FILE.py:reward`` computes bit for bit what the built reward computes.
"""

from __future__ import annotations

import ast
import inspect
import json
import re
import textwrap
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal, TypeAlias

import torch
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from laenet.model.rewards import MBIT, RewardContext, value_at_risk

KM = 1.0e3
CLIP = 10.0  # the bound of the clip transform
MAX_TERMS = 8  # room for every named term of the searches' vocabulary at once (7)
MAX_TRANSFORMS = 2  # the depth bound: at most this many unary transforms per term
MAX_WEIGHT = 100.0
MIN_Q, MAX_Q = 0.05, 1.0
MAX_REASONING_CHARS = 300
MAX_NAME_CHARS = 24
MAX_STRUCTURED_ANSWER_CHARS = 8192  # a structured answer longer than this is refused unread (a code
# answer has its own, larger limit: laenet.design.sandbox.static_rules.MAX_CODE_ANSWER_CHARS)
NAME_PATTERN = r"^[a-z][a-z0-9_]*$"
MAX_REASON_CHARS = 300


# ------------------------------------------------------------------------------------- building blocks
def dist_decrease(ctx: RewardContext) -> torch.Tensor:
    """How much closer the serving UAV came to each user in this slot, m."""
    return ctx.dist_before - ctx.dist_after


def finished_now(ctx: RewardContext) -> torch.Tensor:
    """1 for each user whose upload completed in this slot, else 0."""
    return (ctx.finished & (ctx.backlog_before > 0)).to(ctx.rate.dtype)


def finished(ctx: RewardContext) -> torch.Tensor:
    """1 for each user whose upload is complete, else 0."""
    return ctx.finished.to(ctx.rate.dtype)


def remaining_share(ctx: RewardContext) -> torch.Tensor:
    """The share of its payload each user still has to upload, in [0, 1]."""
    return ctx.backlog_after / ctx.payload.clamp_min(1.0)


def slot_progress(ctx: RewardContext) -> torch.Tensor:
    """The slot's progress through the horizon, t / T."""
    return ctx.slot.to(ctx.rate.dtype) / ctx.horizon_slots


def per_slot(ctx: RewardContext) -> torch.Tensor:
    """1 in every slot (a weight below 0 makes every slot cost the same)."""
    return torch.ones_like(ctx.rate[:, 0])


def separation(ctx: RewardContext) -> torch.Tensor:
    """The fleet's separation violations after the move times the scenario's penalty (0 for one UAV)."""
    return ctx.separation_penalty * ctx.separation_violations.to(ctx.rate.dtype)


def busiest_uav_users(ctx: RewardContext) -> torch.Tensor:
    """The number of users of the UAV that serves the most users (N for one UAV)."""
    uavs = torch.arange(ctx.num_uavs, device=ctx.rate.device)
    return (ctx.serving[..., None] == uavs).sum(dim=1).amax(dim=-1).to(ctx.rate.dtype)


def log1p_positive(x: torch.Tensor) -> torch.Tensor:
    """log(1 + max(x, 0)): compresses large values, finite for every input."""
    return x.clamp_min(0.0).log1p()


def square(x: torch.Tensor) -> torch.Tensor:
    return x.square()


def negate(x: torch.Tensor) -> torch.Tensor:
    return x.neg()


def clip(x: torch.Tensor) -> torch.Tensor:
    """x clipped to [-CLIP, CLIP]."""
    return x.clamp(-CLIP, CLIP)


def worst_user(x: torch.Tensor, ctx: RewardContext) -> torch.Tensor:
    """The value of the user with the largest backlog at the start of the slot."""
    return x.gather(-1, ctx.backlog_before.argmax(dim=-1, keepdim=True))[..., 0]


@dataclass(frozen=True)
class FieldInfo:
    """A field of the language: what it means, its unit group, and the building block that computes it
    (None: the context's attribute of that name)."""

    meaning: str
    group: Literal["bits", "distance", "plain", "episode"]
    block: Callable[[RewardContext], torch.Tensor] | None = None


FIELDS: dict[str, FieldInfo] = {
    "backlog_before": FieldInfo("bits each user still had to upload at the start of the slot", "bits"),
    "backlog_after": FieldInfo("bits each user still has to upload at the end of the slot", "bits"),
    "bits_sent": FieldInfo("bits each user uploaded in this slot", "bits"),
    "rate": FieldInfo("each user's uplink rate in this slot, bit/s", "bits"),
    "payload": FieldInfo("each user's whole payload, bits", "bits"),
    "dist_before": FieldInfo("3-D distance from each user to its UAV at the start of the slot, m", "distance"),
    "dist_after": FieldInfo("3-D distance from each user to its UAV at the end of the slot, m", "distance"),
    "dist_decrease": FieldInfo("how much closer the UAV came to each user in this slot, m", "distance", dist_decrease),
    "finished": FieldInfo("1 for each user whose upload is complete, else 0", "plain", finished),
    "finished_now": FieldInfo("1 for each user whose upload completed in this slot, else 0", "plain", finished_now),
    "remaining_share": FieldInfo(
        "share of its payload each user still has to upload, 0 to 1", "plain", remaining_share
    ),
    "slot_progress": FieldInfo(
        "the slot's progress through the horizon, t / T (one value per episode)", "episode", slot_progress
    ),
    "per_slot": FieldInfo("1 in every slot (a negative weight charges every slot)", "episode", per_slot),
    "separation": FieldInfo(
        "separation violations of the UAV fleet times their penalty (one value per episode; 0 for one UAV)",
        "episode",
        separation,
    ),
    "busiest_uav_users": FieldInfo(
        "number of users of the UAV serving the most users (one value per episode)", "episode", busiest_uav_users
    ),
}
UNITS: dict[str, float | None] = {"none": None, "mbit": MBIT, "km": KM}
GROUP_UNITS: dict[str, tuple[str, ...]] = {
    "bits": ("mbit", "none"),
    "distance": ("km", "none"),
    "plain": ("none",),
    "episode": ("none",),
}
TRANSFORMS: dict[str, Callable[[torch.Tensor], torch.Tensor]] = {
    "log1p": log1p_positive,
    "square": square,
    "neg": negate,
    "clip": clip,
}
TRANSFORM_MEANINGS = {
    "log1p": "log(1 + max(x, 0))",
    "square": "x squared",
    "neg": "-x",
    "clip": f"x clipped to [-{CLIP:g}, {CLIP:g}]",
}
USER_REDUCTIONS = ("max", "min", "mean", "sum", "var", "worst")
REDUCTION_MEANINGS = {
    "max": "largest over the users",
    "min": "smallest over the users",
    "mean": "mean over the users",
    "sum": "sum over the users",
    "var": "value at risk: the q-quantile over the users",
    "worst": "the value of the user with the largest backlog at the start of the slot",
    "none": "for one-value-per-episode fields",
}
_REDUCE_METHODS = {"max": "amax", "min": "amin", "mean": "mean", "sum": "sum"}

if TYPE_CHECKING:  # a type checker sees plain names; pydantic validates (and the schema lists) the tables' keys
    FieldName: TypeAlias = str
    UnitName: TypeAlias = str
    TransformName: TypeAlias = str
    ReductionName: TypeAlias = str
else:
    FieldName = Literal[tuple(FIELDS)]
    UnitName = Literal[tuple(UNITS)]
    TransformName = Literal[tuple(TRANSFORMS)]
    ReductionName = Literal[(*USER_REDUCTIONS, "none")]


# ---------------------------------------------------------------------------------------------- model
class Term(BaseModel):
    """``weight * reduce(transforms(field / unit))``."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)

    name: str = Field(min_length=1, max_length=MAX_NAME_CHARS, pattern=NAME_PATTERN)
    weight: float = Field(ge=-MAX_WEIGHT, le=MAX_WEIGHT, allow_inf_nan=False)
    field: FieldName
    unit: UnitName
    transforms: tuple[TransformName, ...] = Field(max_length=MAX_TRANSFORMS)
    reduce: ReductionName
    q: float = Field(ge=MIN_Q, le=MAX_Q, allow_inf_nan=False)

    @model_validator(mode="after")
    def _consistent(self) -> Term:
        group = FIELDS[self.field].group
        if self.unit not in GROUP_UNITS[group]:
            raise ValueError(
                f"unit '{self.unit}' does not apply to field '{self.field}' (allowed: {', '.join(GROUP_UNITS[group])})"
            )
        if group == "episode" and self.reduce != "none":
            raise ValueError(f"field '{self.field}' has one value per episode: its reduce must be 'none'")
        if group != "episode" and self.reduce == "none":
            raise ValueError(
                f"field '{self.field}' has a value per user: reduce it with one of {', '.join(USER_REDUCTIONS)}"
            )
        return self


class RewardSpec(BaseModel):
    """A structured answer: a short reasoning and the reward's terms (summed)."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)

    reasoning: str = Field(max_length=MAX_REASONING_CHARS)
    terms: tuple[Term, ...] = Field(min_length=1, max_length=MAX_TERMS)

    @model_validator(mode="after")
    def _distinct(self) -> RewardSpec:
        names = [term.name for term in self.terms]
        if len(set(names)) != len(names):
            raise ValueError(f"term names must differ, got {', '.join(names)}")
        if all(term.weight == 0 for term in self.terms):
            raise ValueError("every weight is zero: the reward would be constant")
        return self

    def to_json(self) -> dict[str, Any]:
        return self.model_dump(mode="json")

    def describe(self) -> str:
        """One line: ``w*reduce(transforms(field/unit)) + ...``."""

        def one(t: Term) -> str:
            x = t.field + ("" if t.unit == "none" else f"/{t.unit}")
            for name in t.transforms:
                x = f"{name}({x})"
            reduce = {"none": "", "var": f"var_{t.q:g}"}.get(t.reduce, t.reduce)
            return f"{t.weight:g}*{reduce}({x})" if reduce else f"{t.weight:g}*{x}"

        return " + ".join(one(t) for t in self.terms)


def _term(
    name: str,
    weight: float,
    field: str,
    reduce: str,
    unit: str = "none",
    transforms: Sequence[str] = (),
    q: float = 0.75,
) -> dict[str, Any]:
    return {
        "name": name,
        "weight": weight,
        "field": field,
        "unit": unit,
        "transforms": list(transforms),
        "reduce": reduce,
        "q": q,
    }


# The named terms: the vocabulary that the built-in rewards' answers and the designers' searches share (weight
# +1 or -1: the sign of the term's effect; a designer scales it).  laenet.model.rewards spells the built-ins out
# for speed, and tests/test_reward_language.py ties each of them, bit for bit, to its answer here.
NAMED_TERMS: dict[str, dict[str, Any]] = {
    "max_backlog": _term("max_backlog", -1.0, "backlog_after", "max", "mbit"),  # bottleneck
    "tail_backlog": _term("tail_backlog", -1.0, "backlog_after", "var", "mbit"),  # eq. 44's VaR_q
    "mean_backlog": _term("mean_backlog", -1.0, "backlog_after", "mean", "mbit"),
    "throughput": _term("throughput", 1.0, "bits_sent", "sum", "mbit"),  # eq. 44's mu term
    "approach": _term("approach", 1.0, "dist_decrease", "worst"),  # eq. 44's gamma_d term
    "finished_bonus": _term("finished_bonus", 1.0, "finished_now", "sum"),  # a bonus per finished upload
    "slot_penalty": _term("slot_penalty", -1.0, "per_slot", "none"),  # a cost per slot
    "separation": _term("separation", -1.0, "separation", "none"),  # the fleet variants' penalty
}


def named_term(name: str, scale: float = 1.0, q: float | None = None) -> dict[str, Any]:
    """The named term ``name`` of :data:`NAMED_TERMS` with its weight times ``scale`` (and ``q`` for a VaR)."""
    base = NAMED_TERMS[name]
    term = {**base, "transforms": list(base["transforms"]), "weight": base["weight"] * scale}
    return term if q is None else {**term, "q": q}


BOTTLENECK_ANSWER = {
    "reasoning": "The worst user's remaining data decides the latency: minus the largest backlog, in Mbit.",
    "terms": [named_term("max_backlog")],
}


def risk_aware_answer(q: float = 0.75, mu: float = 0.5, gamma_d: float = 0.1) -> dict[str, Any]:
    """Eq. 44 as an answer: ``-VaR_q(d[t+1]) + mu sum_n min(d_n[t], alpha R_n[t]) + gamma_d Delta dist[t]``."""
    return {
        "reasoning": "Eq. 44: the tail of the backlogs, the throughput and the approach to the worst user.",
        "terms": [named_term("tail_backlog", q=q), named_term("throughput", mu), named_term("approach", gamma_d)],
    }


def fleet_answer(answer: Mapping[str, Any]) -> dict[str, Any]:
    """``answer`` with the separation penalty of the built-in rewards' fleet variant added."""
    return {**answer, "terms": [*answer["terms"], named_term("separation")]}


# ---------------------------------------------------------------------------------------------- parse
@dataclass(frozen=True)
class ParsedAnswer:
    """A validated answer (``spec``) or why it is rejected (``reason``, written for the model)."""

    spec: RewardSpec | None
    reason: str = ""


_FENCE = re.compile(r"```[ \t]*(?:json)?[^\n]*\n(.*?)(?:```|\Z)", re.S)


def _json_object(text: str) -> Any:
    """The JSON value of ``text``, of a fenced block in it, or of its outermost braces (a server that ignored
    the constraint may have wrapped the object in prose); raises ValueError."""
    candidates = [text.strip(), *(block.strip() for block in _FENCE.findall(text))]
    start, end = text.find("{"), text.rfind("}")
    if 0 <= start < end:
        candidates.append(text[start : end + 1])
    for candidate in candidates:
        try:
            return json.loads(candidate)
        except RecursionError:
            raise ValueError("the JSON is nested too deeply") from None
        except ValueError:
            continue
    raise ValueError("no JSON object found")


def _validation_reason(error: ValidationError) -> str:
    errors = error.errors()
    # a tuple whose items all failed also reports itself as too short: only the items' errors say why
    errors = [e for e in errors if "after validation" not in e["msg"]] or errors
    parts = []
    for item in errors[:3]:
        where = ".".join(str(p) for p in item["loc"]) or "answer"
        parts.append(f"{where}: {item['msg']}")
    more = f" (and {len(errors) - 3} more)" if len(errors) > 3 else ""
    return "; ".join(parts) + more


def parse_answer(text: str) -> ParsedAnswer:
    """Parse and validate a structured answer in this process; never raises on any input."""
    if not isinstance(text, str):
        return ParsedAnswer(None, "the answer is not text")
    if len(text) > MAX_STRUCTURED_ANSWER_CHARS:
        return ParsedAnswer(
            None,
            f"the answer is {len(text)} characters long, more than the limit of "
            f"{MAX_STRUCTURED_ANSWER_CHARS}: answer with the JSON object only",
        )
    if not text.strip():
        return ParsedAnswer(None, "the answer is empty: answer with the JSON object")
    try:
        data = _json_object(text)
    except ValueError as exc:
        return ParsedAnswer(
            None, f'not a JSON answer ({exc}): answer with one JSON object {{"reasoning": ..., "terms": [...]}}'
        )
    if not isinstance(data, dict):
        return ParsedAnswer(
            None, f'the answer is a JSON {type(data).__name__}, expected an object with "reasoning" and "terms"'
        )
    try:
        spec = RewardSpec.model_validate_json(json.dumps(data))
    except ValidationError as exc:
        return ParsedAnswer(None, _validation_reason(exc)[:MAX_REASON_CHARS])
    except RecursionError:
        return ParsedAnswer(None, "the JSON is nested too deeply")
    return ParsedAnswer(spec)


# ---------------------------------------------------------------------------------------------- build
def _field_value(term: Term, ctx: RewardContext) -> torch.Tensor:
    block = FIELDS[term.field].block
    x = getattr(ctx, term.field) if block is None else block(ctx)
    scale = UNITS[term.unit]
    return x if scale is None else x / scale


def _reduced(term: Term, x: torch.Tensor, ctx: RewardContext) -> torch.Tensor:
    if term.reduce == "none":
        return x
    if term.reduce == "var":
        return value_at_risk(x, term.q)
    if term.reduce == "worst":
        return worst_user(x, ctx)
    return getattr(x, _REDUCE_METHODS[term.reduce])(dim=-1)


def term_value(term: Term, ctx: RewardContext) -> torch.Tensor:
    """``weight * reduce(transforms(field / unit))``, shape (E,)."""
    x = _field_value(term, ctx)
    for name in term.transforms:
        x = TRANSFORMS[name](x)
    return term.weight * _reduced(term, x, ctx)


def build_reward(spec: RewardSpec) -> Callable[[RewardContext], tuple[torch.Tensor, dict[str, torch.Tensor]]]:
    """The reward of ``spec``: the sum of its terms, each also a component."""

    def reward(ctx: RewardContext) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        components = {term.name: term_value(term, ctx) for term in spec.terms}
        return sum(components.values()), components  # type: ignore[return-value]

    reward.__name__ = "structured_reward"
    return reward


# --------------------------------------------------------------------------------------------- render
def _expression(term: Term) -> str:
    block = FIELDS[term.field].block
    x = f"ctx.{term.field}" if block is None else f"{block.__name__}(ctx)"
    scale = {"mbit": "MBIT", "km": "KM"}.get(term.unit)
    if scale is not None:
        x = f"{x} / {scale}"
    for name in term.transforms:
        x = f"{TRANSFORMS[name].__name__}({x})"
    if term.reduce == "var":
        return f"value_at_risk({x}, {term.q!r})"
    if term.reduce == "worst":
        return f"worst_user({x}, ctx)"
    if term.reduce == "none":
        return x
    return f"({x}).{_REDUCE_METHODS[term.reduce]}(dim=-1)"


def _source(function: Callable[..., Any]) -> str:
    """A building block's source without annotations (candidate files take none)."""
    node = ast.parse(textwrap.dedent(inspect.getsource(function))).body[0]
    assert isinstance(node, ast.FunctionDef)
    node.returns = None
    for argument in node.args.args:
        argument.annotation = None
    return ast.unparse(node)


def render(spec: RewardSpec) -> str:
    """The reward of ``spec`` as a standalone module defining ``reward(ctx)`` (the same operations as
    :func:`build_reward`, so the same values bit for bit)."""
    blocks: list[Callable[..., Any]] = []
    for term in spec.terms:
        block = FIELDS[term.field].block
        used: list[Callable[..., Any]] = [block] if block is not None else []
        used += [TRANSFORMS[name] for name in term.transforms]
        reduction_blocks: dict[str, list[Callable[..., Any]]] = {"var": [value_at_risk], "worst": [worst_user]}
        used += reduction_blocks.get(term.reduce, [])
        blocks += [b for b in used if b not in blocks]
    constants = ["MBIT = 1000000.0", "KM = 1000.0"] + ([f"CLIP = {CLIP!r}"] if clip in blocks else [])
    reasoning = "".join(c if c.isprintable() else " " for c in spec.reasoning).strip() or "(none)"
    header = [
        '"""Reward written in laenet\'s reward language (docs/llara.md#structured-reward-answers):',
        f'{spec.describe()}."""',
        "",
        *textwrap.wrap(f"reasoning given with it: {reasoning}", 100, initial_indent="# ", subsequent_indent="# "),
    ]
    parts = ["\n".join([*header, "", "import math", "", "import torch", "", *constants])]
    parts += [_source(block) for block in blocks]
    body = ["def reward(ctx):", "    components = {"]
    body += [f"        {term.name!r}: {term.weight!r} * {_expression(term)}," for term in spec.terms]
    body += ["    }", "    return sum(components.values()), components"]
    parts.append("\n".join(body))
    return "\n\n\n".join(parts) + "\n"


def spec_of(answer: Mapping[str, Any]) -> RewardSpec:
    """A :class:`RewardSpec` from an answer laenet wrote itself (the built-ins' answers, a journal); raises
    ValidationError on anything else."""
    return RewardSpec.model_validate_json(json.dumps(answer))


# --------------------------------------------------------------------------------- schema and grammar
def _group_fields(group: str) -> list[str]:
    return [name for name, info in FIELDS.items() if info.group == group]


def _term_variants() -> list[tuple[list[str], tuple[str, ...], tuple[str, ...]]]:
    """(fields, units, reductions) of each kind of term: the consistency rules of :class:`Term` as data."""
    return [
        (_group_fields(group), GROUP_UNITS[group], ("none",) if group == "episode" else USER_REDUCTIONS)
        for group in ("bits", "distance", "plain", "episode")
    ]


def json_schema() -> dict[str, Any]:
    """The answer's JSON schema, self-contained (no ``$ref``), every property required and no other allowed,
    as OpenAI's strict structured outputs, vLLM, Ollama and llama.cpp's server accept it."""
    variants = []
    for fields, units, reductions in _term_variants():
        variants.append(
            {
                "type": "object",
                "additionalProperties": False,
                "required": ["name", "weight", "field", "unit", "transforms", "reduce", "q"],
                "properties": {
                    "name": {"type": "string", "pattern": NAME_PATTERN, "maxLength": MAX_NAME_CHARS},
                    "weight": {"type": "number", "minimum": -MAX_WEIGHT, "maximum": MAX_WEIGHT},
                    "field": {"type": "string", "enum": fields},
                    "unit": {"type": "string", "enum": list(units)},
                    "transforms": {
                        "type": "array",
                        "items": {"type": "string", "enum": list(TRANSFORMS)},
                        "maxItems": MAX_TRANSFORMS,
                    },
                    "reduce": {"type": "string", "enum": list(reductions)},
                    "q": {"type": "number", "minimum": MIN_Q, "maximum": MAX_Q},
                },
            }
        )
    return {
        "type": "object",
        "additionalProperties": False,
        "required": ["reasoning", "terms"],
        "properties": {
            "reasoning": {"type": "string", "maxLength": MAX_REASONING_CHARS},
            "terms": {"type": "array", "items": {"anyOf": variants}, "minItems": 1, "maxItems": MAX_TERMS},
        },
    }


def _q_rule() -> str:
    """The GBNF of ``q`` in [MIN_Q, MAX_Q] with up to three decimals, from the same bounds as :class:`Term`:
    ``0.0d`` with ``d`` at least MIN_Q's second decimal, ``0.d`` for every first decimal above MIN_Q's, and 1."""
    hundredths = round(MIN_Q * 100)
    if not (1 <= hundredths <= 99 and abs(MIN_Q * 100 - hundredths) < 1e-9 and MAX_Q == 1.0):
        raise ValueError("the grammar writes MIN_Q with two decimals in (0, 1) and MAX_Q = 1")
    tenth, hundredth = divmod(hundredths, 10)
    low = f'"0.{tenth}" [{hundredth}-9] [0-9]?'
    higher = f'"0." [{tenth + 1}-9] [0-9]? [0-9]?' if tenth < 9 else None
    return "(" + " | ".join(a for a in (low, higher, '"1.0"') if a) + ")"


def _alternatives(values: Sequence[str]) -> str:
    return " | ".join(f'"\\"{value}\\""' for value in values)


def _key(name: str) -> str:
    return f'"\\"{name}\\":" ws'


def gbnf_grammar() -> str:
    """The answer's GBNF grammar for llama.cpp servers: the JSON form with the keys in a fixed order, bounded
    whitespace, strings and numbers (weights below 100 in magnitude, ``q`` in [MIN_Q, 1]), so that every
    sentence it admits is a valid answer."""
    rules = [
        f'root ::= "{{" ws {_key("reasoning")} reasoning "," ws {_key("terms")} "[" ws term '
        f'("," ws term){{0,{MAX_TERMS - 1}}} "]" ws "}}"',
        f'reasoning ::= "\\"" [^"\\\\\\x00-\\x1F\\x7F]{{0,{MAX_REASONING_CHARS}}} "\\"" ws',
        f'name ::= "\\"" [a-z] [a-z0-9_]{{0,{MAX_NAME_CHARS - 1}}} "\\"" ws',
        'weight ::= "-"? [0-9] [0-9]? ("." [0-9] [0-9]? [0-9]?)? ws',
        f"q ::= {_q_rule()} ws",
        f'transforms ::= "[" ws ("]" | transform ("," ws transform){{0,{MAX_TRANSFORMS - 1}}} "]") ws',
        f"transform ::= ({_alternatives(list(TRANSFORMS))}) ws",
        "ws ::= [ \\n]{0,2}",
    ]
    bodies = []
    for index, (fields, units, reductions) in enumerate(_term_variants()):
        bodies.append(f"term{index}")
        rules.append(
            f'term{index} ::= {_key("field")} ({_alternatives(fields)}) ws "," ws {_key("unit")} '
            f'({_alternatives(units)}) ws "," ws {_key("transforms")} transforms "," ws '
            f"{_key('reduce')} ({_alternatives(reductions)}) ws"
        )
    rules.insert(
        1,
        f'term ::= "{{" ws {_key("name")} name "," ws {_key("weight")} weight "," ws '
        f'({" | ".join(bodies)}) "," ws {_key("q")} q "}}" ws',
    )
    return "\n".join(rules) + "\n"


def language_description() -> str:
    """The language for the prompt: the fields, units, transforms and reductions, one line each."""
    lines = ["Fields (per user unless marked one value per episode):"]
    lines += [
        f"- {name}: {info.meaning}"
        + (f" (unit: {' or '.join(GROUP_UNITS[info.group])})" if info.group in ("bits", "distance") else "")
        for name, info in FIELDS.items()
    ]
    lines.append(
        f"Units: mbit divides bits (and bit/s) by {MBIT:g}, km divides metres by {KM:g}, none keeps the value."
    )
    lines.append(
        f"Transforms (applied in order, at most {MAX_TRANSFORMS}): "
        + "; ".join(f"{name}: {meaning}" for name, meaning in TRANSFORM_MEANINGS.items())
    )
    lines.append(
        "Reductions over the users: " + "; ".join(f"{name}: {meaning}" for name, meaning in REDUCTION_MEANINGS.items())
    )
    lines.append(
        f"q (0.05 to 1) is the quantile of var and is ignored by the other reductions. Weights between "
        f"-{MAX_WEIGHT:g} and {MAX_WEIGHT:g}; at most {MAX_TERMS} terms; the reward is the sum of "
        "weight * reduce(transforms(field / unit)) over the terms."
    )
    return "\n".join(lines)


def example_answer(answer: Mapping[str, Any] = BOTTLENECK_ANSWER) -> str:
    """An answer as compact JSON text, as a model should write it."""
    return json.dumps(answer)
