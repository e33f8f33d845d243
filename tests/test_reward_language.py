"""The typed reward language: the built-in rewards as answers, validation, rendering, schema and grammar."""

from __future__ import annotations

import dataclasses
import json
import re

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from laenet.design.sandbox.check import static_check
from laenet.design.sandbox.samples import sample_contexts
from laenet.env.core import BatchedUAVEnv
from laenet.model.reward_language import (
    BOTTLENECK_ANSWER,
    FIELDS,
    GROUP_UNITS,
    MAX_Q,
    MAX_STRUCTURED_ANSWER_CHARS,
    MAX_TERMS,
    MAX_TRANSFORMS,
    MIN_Q,
    NAMED_TERMS,
    TRANSFORMS,
    USER_REDUCTIONS,
    build_reward,
    fleet_answer,
    gbnf_grammar,
    json_schema,
    parse_answer,
    render,
    risk_aware_answer,
    spec_of,
)
from laenet.model.rewards import (
    RewardContext,
    bottleneck_reward,
    load_reward,
    risk_aware_reward,
    uav_bottleneck_reward,
    value_at_risk,
)
from laenet.model.scenario import load_scenario


def env_contexts(name: str, steps: int = 12, seed: int = 3) -> list[RewardContext]:
    """Contexts of real steps of a scenario under random actions (fleets included)."""
    env = BatchedUAVEnv(load_scenario(name), 6, seed=seed)
    env.reset(seed=seed)
    gen = torch.Generator().manual_seed(seed)
    shape = (6, env.num_uavs, 3) if env.num_uavs > 1 else (6, 3)
    return [env.step(2 * torch.rand(shape, generator=gen, dtype=torch.float64) - 1).ctx for _ in range(steps)]


def all_contexts() -> list[RewardContext]:
    return [
        *sample_contexts(8, 5, seed=1).values(),
        *env_contexts("dist-i"),
        *env_contexts("fleet-2"),
        *env_contexts("fleet-random"),
    ]


@pytest.mark.parametrize("q, mu, gamma_d", [(0.75, 0.5, 0.1), (0.5, 1.3, 0.02), (1.0, 0.0, 0.3)])
def test_the_built_in_rewards_are_answers_of_the_language(q, mu, gamma_d):
    bottleneck = build_reward(spec_of(fleet_answer(BOTTLENECK_ANSWER)))
    risk = build_reward(spec_of(fleet_answer(risk_aware_answer(q, mu, gamma_d))))
    for ctx in all_contexts():
        got, parts = bottleneck(ctx)
        want, _ = bottleneck_reward(ctx)
        assert torch.equal(got, want)  # scaling commutes with max exactly
        got, parts = risk(ctx)
        want, wanted = risk_aware_reward(ctx, q, mu, gamma_d)
        # sum(x / 1e6) and sum(x) / 1e6 differ in the last bits only
        torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(parts["tail_backlog"], wanted["tail_backlog"], rtol=0, atol=0)
        torch.testing.assert_close(parts["approach"], wanted["approach"], rtol=0, atol=0)
        assert set(parts) == {"tail_backlog", "throughput", "approach", "separation"}


def test_every_built_in_reward_is_checked_against_the_language():
    """The vocabulary exists once: each built-in of laenet.model.rewards is an answer of the language (bottleneck
    and its fleet variant bit for bit, eq. 44 to the last bits: see above), and so is each UAV's column of
    uav_bottleneck: the language's max_backlog term on the backlogs of that UAV's users alone."""
    max_backlog = build_reward(spec_of(BOTTLENECK_ANSWER))
    for ctx in all_contexts():
        rewards, parts = uav_bottleneck_reward(ctx)
        if ctx.num_uavs == 1:
            assert torch.equal(rewards, max_backlog(ctx)[0]) and torch.equal(rewards, bottleneck_reward(ctx)[0])
            continue
        for k in range(ctx.num_uavs):
            own = dataclasses.replace(ctx, backlog_after=torch.where(ctx.serving == k, ctx.backlog_after, 0.0))
            assert torch.equal(parts["max_backlog"][:, k], max_backlog(own)[0]), k
        assert torch.equal(parts["separation"], -ctx.separation_penalty * ctx.uav_violations.double())
    assert set(NAMED_TERMS) >= {t["name"] for t in risk_aware_answer()["terms"]} | {"max_backlog", "separation"}


def test_the_fleet_terms_by_hand():
    ctx = env_contexts("fleet-2", steps=3)[-1]
    spec = spec_of(
        {
            "reasoning": "",
            "terms": [
                {
                    "name": "sep",
                    "weight": -2.0,
                    "field": "separation",
                    "unit": "none",
                    "transforms": [],
                    "reduce": "none",
                    "q": 0.5,
                },
                {
                    "name": "busy",
                    "weight": 1.0,
                    "field": "busiest_uav_users",
                    "unit": "none",
                    "transforms": [],
                    "reduce": "none",
                    "q": 0.5,
                },
            ],
        }
    )
    _, parts = build_reward(spec)(ctx)
    counts = torch.stack([(ctx.serving == k).sum(dim=1) for k in range(ctx.num_uavs)], dim=1)
    assert torch.equal(parts["busy"], counts.max(dim=1).values.double())
    assert torch.equal(parts["sep"], -2.0 * ctx.separation_penalty * ctx.separation_violations.double())


def term_strategy() -> st.SearchStrategy[dict]:
    def term(field: str, data: st.DataObject) -> dict:
        group = FIELDS[field].group
        return {
            "name": data.draw(st.from_regex(r"[a-z][a-z0-9_]{0,8}", fullmatch=True)),
            "weight": data.draw(st.floats(-100, 100, allow_nan=False)),
            "field": field,
            "unit": data.draw(st.sampled_from(GROUP_UNITS[group])),
            "transforms": data.draw(st.lists(st.sampled_from(list(TRANSFORMS)), max_size=MAX_TRANSFORMS)),
            "reduce": "none" if group == "episode" else data.draw(st.sampled_from(USER_REDUCTIONS)),
            "q": data.draw(st.floats(0.05, 1.0)),
        }

    return st.builds(lambda f, d: (f, d), st.sampled_from(list(FIELDS)), st.data()).map(lambda fd: term(*fd))


@settings(max_examples=40, deadline=None)
@given(st.lists(term_strategy(), min_size=1, max_size=MAX_TERMS, unique_by=lambda t: t["name"]), st.text(max_size=60))
def test_rendered_python_computes_the_built_reward_bit_for_bit(tmp_path_factory, terms, reasoning):
    if all(t["weight"] == 0 for t in terms):
        terms[0]["weight"] = 1.0
    spec = spec_of({"reasoning": reasoning, "terms": terms})
    code = render(spec)
    assert static_check(code) is None  # the sandbox's rules hold for what laenet writes
    path = tmp_path_factory.mktemp("rendered") / "reward.py"
    path.write_text(code, encoding="utf-8")
    rendered, built = load_reward(f"{path}:reward"), build_reward(spec)
    for ctx in [*sample_contexts(4, 3, seed=2).values(), env_contexts("fleet-2", steps=2)[-1]]:
        (a, pa), (b, pb) = rendered(ctx), built(ctx)
        assert torch.equal(a, b) and pa.keys() == pb.keys()
        assert all(torch.equal(pa[k], pb[k]) for k in pa)
        assert a.shape == (ctx.rate.shape[0],) and bool(torch.isfinite(a).all())


def term(**changes: object) -> dict:
    return {
        "name": "t",
        "weight": -1.0,
        "field": "backlog_after",
        "unit": "mbit",
        "transforms": [],
        "reduce": "max",
        "q": 0.75,
        **changes,
    }


def answer(*terms: dict, reasoning: str = "r") -> str:
    return json.dumps({"reasoning": reasoning, "terms": list(terms)})


@pytest.mark.parametrize(
    "text, reason",
    [
        ("", "empty"),
        ("I think the reward should be the backlog.", "not a JSON answer"),
        ("[1, 2]", "JSON list"),
        ("[" * 4000 + "]" * 4000, "nested too deeply|JSON list"),
        ("x" * (MAX_STRUCTURED_ANSWER_CHARS + 1), "characters long"),
        (answer(term(weight=1e9)), r"weight: Input should be less than or equal to 100"),
        (answer(term(weight="1")), r"weight: Input should be a valid number"),
        (
            '{"reasoning": "r", "terms": [{"name": "t", "weight": NaN, "field": "rate", "unit": "none", '
            '"transforms": [], "reduce": "max", "q": 0.5}]}',
            "weight: Input should be a finite number",
        ),
        (answer(term(field="__class__")), "field: Input should be"),
        (answer(term(field="rate; import os")), "field: Input should be"),
        (answer(term(unit="km")), "unit 'km' does not apply to field 'backlog_after'"),
        (answer(term(field="per_slot", unit="none")), "its reduce must be 'none'"),
        (answer(term(reduce="none")), "reduce it with one of"),
        (answer(term(transforms=["log1p", "square", "clip"])), "at most 2 items"),
        (answer(term(transforms=["exp"])), "transforms.0: Input should be"),
        (answer(term(q=0.0)), "q: Input should be greater than or equal to 0.05"),
        (answer(term(name="Bad Name")), "name: String should match pattern"),
        (answer(term(), term()), "term names must differ"),
        (answer(term(weight=0.0)), "every weight is zero"),
        (answer(*[term(name=f"t{i}") for i in range(MAX_TERMS + 1)]), f"at most {MAX_TERMS} items"),
        (answer(term(code="import os")), "code: Extra inputs are not permitted"),
        ('{"reasoning": "r"}', "terms: Field required"),
        (answer(term(), reasoning="x" * 400), "reasoning: String should have at most 300 characters"),
    ],
)
def test_hostile_and_malformed_answers_are_rejected_with_a_reason(text, reason):
    parsed = parse_answer(text)
    assert parsed.spec is None and re.search(reason, parsed.reason), parsed.reason
    assert len(parsed.reason) <= 300


def test_an_answer_wrapped_in_prose_by_a_server_that_ignored_the_constraint_is_read():
    text = "Here is my reward:\n```json\n" + answer(term()) + "\n```\nHope it helps."
    assert parse_answer(text).spec == spec_of(json.loads(answer(term())))


def test_the_schema_and_grammar_admit_the_built_ins_and_encode_the_rules():
    schema = json_schema()
    assert "$ref" not in json.dumps(schema) and schema["additionalProperties"] is False
    variants = schema["properties"]["terms"]["items"]["anyOf"]
    assert {f for v in variants for f in v["properties"]["field"]["enum"]} == set(FIELDS)
    for v in variants:
        assert set(v["required"]) == set(v["properties"])
        fields = v["properties"]["field"]["enum"]
        assert set(v["properties"]["unit"]["enum"]) == set(GROUP_UNITS[FIELDS[fields[0]].group])
    grammar = gbnf_grammar()
    rules = dict(line.split(" ::= ", 1) for line in grammar.splitlines())
    assert {"root", "term", "reasoning", "weight", "q", "ws"} <= set(rules)
    assert all(f'"\\"{name}\\""' in grammar for name in FIELDS)
    # every rule that is referenced is defined
    referenced = set(
        re.findall(
            r"(?<![\"\w\\])([a-z][a-z0-9]*)(?![\"\w])",
            " ".join(re.sub(r'"(?:[^"\\]|\\.)*"|\[(?:[^\]\\]|\\.)*\]', " ", body) for body in rules.values()),
        )
    )
    assert referenced <= set(rules), referenced - set(rules)


def test_value_at_risk_is_the_rewards_module_function():
    spec = spec_of(risk_aware_answer())
    assert "def value_at_risk(values, q):" in render(spec)
    x = torch.tensor([[3.0, 1.0, 2.0, 4.0]])
    assert value_at_risk(x, 0.75).item() == 3.0


def test_the_grammar_admits_exactly_the_quantiles_the_model_accepts():
    """q's GBNF rule, read as a regular expression, admits a decimal string iff the model's bounds do (every
    string of one to three decimals in [0, 1.999] tried): the grammar and :class:`Term` state one limit."""
    rule = dict(line.split(" ::= ", 1) for line in gbnf_grammar().splitlines())["q"].removesuffix(" ws")
    pattern = re.compile(
        "".join(
            re.escape(part[1:-1]) if part.startswith('"') else part
            for part in re.findall(r'"[^"]*"|\[[^\]]*\]|[()|?]', rule)
        )
    )
    for digits in range(1, 4):
        for value in range(2 * 10**digits):
            text = f"{value // 10**digits}.{value % 10**digits:0{digits}d}"
            admitted = pattern.fullmatch(text) is not None
            assert admitted == (MIN_Q <= float(text) <= MAX_Q) or (admitted is False and text.startswith("1.")), text
    assert pattern.fullmatch(f"{MIN_Q:.2f}") and not pattern.fullmatch(f"{MIN_Q - 0.01:.2f}")
