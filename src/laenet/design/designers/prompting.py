"""Prompts of LLM-augmented reward design (paper §V-B): role, task, requirements, refinement and repair.

The texts live in ``laenet/design/designers/prompts/*.txt`` as :class:`string.Template` templates (``$name``
placeholders, ``$$`` for a literal dollar sign).  A user can replace any of them by putting a file of the same
name (``role.txt``, ``task.txt``, ``requirements.txt``, ``refinement.txt``, ``repair.txt``,
``task_compact.txt``, ``requirements_compact.txt``) in a folder passed to :func:`load_prompts`; the
placeholders an override may use are those of :data:`PLACEHOLDERS`.

The compact prompt (``load_prompts(compact=True)``, for small models with a short context, see
docs/llara.md#llm-requests) replaces the task and the requirements by ``task_compact.txt`` and
``requirements_compact.txt``: a short background, the fields of the reward context one line each, and a
one-shot example of a complete answer (:func:`baseline_code`) instead of the system model and the sources.
The structured prompt (``load_prompts(structured=True)``, for ``--answer structured``) replaces the role, the
task and the requirements by ``role_structured.txt``, ``task_structured.txt`` and
``requirements_structured.txt``: the compact task, the reward language of
:mod:`laenet.model.reward_language` and the bottleneck reward as a one-shot JSON answer.

The initial prompt is ``[system: role, user: task + requirements]`` (:func:`initial_messages`); a refinement
prompt is ``[system: role, user: task + requirements + feedback]`` (:func:`refinement_messages`), one user
message so that servers whose chat templates demand alternating roles accept it.  A rejected answer is asked
again by continuing its conversation with ``[assistant: answer, user: repair]`` (:func:`repair_messages`).
The task embeds the real source of :class:`~laenet.model.rewards.RewardContext` and of the built-in ``bottleneck``
reward, read with :func:`inspect.getsource`.
"""

from __future__ import annotations

import ast
import inspect
import json
import math
import re
import textwrap
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from string import Template

import numpy as np

from laenet.errors import LaenetError
from laenet.model.reward_language import MAX_TERMS, MAX_TRANSFORMS, example_answer, language_description
from laenet.model.rewards import MBIT as REWARD_MBIT
from laenet.model.rewards import RewardContext, bottleneck_reward
from laenet.model.scenario import HIGH_DEMAND, LOW_DEMAND, Scenario, User
from laenet.optim.arpo import ResourceProblem, arpo

Message = dict[str, str]

TASK_PLACEHOLDERS = frozenset(
    {"scenario", "context_source", "example_source", "context_fields", "example_answer", "language", "example_json"}
)
PLACEHOLDERS: dict[str, frozenset[str]] = {
    "role": frozenset(),
    "task": TASK_PLACEHOLDERS,
    "requirements": frozenset(),
    "refinement": frozenset({"round", "scores", "top_candidates", "rejected", "insights", "top_k"}),
    "population": frozenset({"round", "population", "others", "rejected", "insights"}),
    "repair": frozenset({"reason"}),
    "task_compact": TASK_PLACEHOLDERS,
    "requirements_compact": frozenset(),
    "role_structured": frozenset(),
    "task_structured": TASK_PLACEHOLDERS,
    "requirements_structured": frozenset({"max_terms", "max_transforms"}),
}
COMPACT = {"task": "task_compact", "requirements": "requirements_compact"}  # the compact prompt's templates
STRUCTURED = {"role": "role_structured", "task": "task_structured", "requirements": "requirements_structured"}
MAX_SERIES_POINTS = 10
MBIT = 1.0e6


@dataclass(frozen=True)
class PromptSet:
    """The prompt templates in use (raw text with ``$placeholders``)."""

    role: str
    task: str
    requirements: str
    refinement: str
    repair: str
    population: str = ""


@dataclass(frozen=True)
class CandidateFeedback:
    """What the refinement prompt reports about one candidate of the previous round.

    Exactly one of ``latency_s`` (the trained policy's mean episode latency, lower is better) and ``error``
    (why the candidate was rejected or why its training failed) is set.  ``components`` maps each reward
    component to its per-episode mean sampled over training (first to last); ``latency_curve`` is the mean
    episode latency at the same points, when the trainer measures it; ``notes`` are findings about those
    statistics (a component's share of the reward, a constant or dominating component), one line each.
    """

    name: str
    code: str
    latency_s: float | None = None
    error: str | None = None
    components: Mapping[str, Sequence[float]] = field(default_factory=dict)
    latency_curve: Sequence[float] = ()
    notes: Sequence[str] = ()
    language: str = "python"  # of ``code``: "json" for a structured answer
    agreement: float | None = None  # Kendall's tau of its returns on the reference flights with minus latency
    inversion: str | None = None  # the clearest pair of reference flights it ranks against their latencies
    term_stats: Mapping[str, Mapping[str, float | None]] = field(default_factory=dict)  # per component: its
    # mean, spread and correlation with the episode latency over training (evaluation.term_statistics)

    def __post_init__(self) -> None:
        if (self.latency_s is None) == (self.error is None):
            raise ValueError(f"candidate {self.name}: give exactly one of latency_s and error")
        if self.latency_s is not None and not math.isfinite(self.latency_s):
            raise ValueError(f"candidate {self.name}: latency_s must be finite, got {self.latency_s}")


def _identifiers(template: str) -> tuple[set[str], int | None]:
    """Placeholders of a template and the line of the first malformed ``$`` (None if there is none)."""
    names: set[str] = set()
    for match in Template.pattern.finditer(template):
        if match.group("invalid") is not None:
            return names, template.count("\n", 0, match.start("invalid")) + 1
        name = match.group("named") or match.group("braced")
        if name:
            names.add(name)
    return names, None


def _validated(name: str, text: str, source: str) -> str:
    names, bad_line = _identifiers(text)
    if bad_line is not None:
        raise LaenetError(
            f"prompt file {source}: line {bad_line}: a '$' must start a placeholder "
            f"such as $scenario (write $$ for a literal dollar sign)"
        )
    unknown = sorted(names - PLACEHOLDERS[name])
    if unknown:
        allowed = ", ".join(f"${p}" for p in sorted(PLACEHOLDERS[name])) or "none"
        raise LaenetError(f"prompt file {source}: unknown placeholder ${unknown[0]} (allowed: {allowed})")
    return text


def load_prompts(override_dir: str | Path | None = None, compact: bool = False, structured: bool = False) -> PromptSet:
    """The built-in prompts, each replaced by ``override_dir/<name>.txt`` where that file exists; with
    ``compact``, the compact task and requirements; with ``structured``, the structured role, task and
    requirements."""
    builtin = resources.files("laenet.design.designers") / "prompts"
    texts = {name: (builtin / f"{name}.txt").read_text(encoding="utf-8") for name in PLACEHOLDERS}
    if override_dir is not None:
        folder = Path(override_dir)
        if not folder.is_dir():
            raise LaenetError(f"prompt folder '{folder}' does not exist")
        expected = {f"{name}.txt" for name in PLACEHOLDERS}
        for path in sorted(folder.glob("*.txt")):
            if path.name not in expected:
                raise LaenetError(
                    f"prompt folder '{folder}': unknown file '{path.name}' (expected {', '.join(sorted(expected))})"
                )
            try:
                texts[path.stem] = _validated(path.stem, path.read_text(encoding="utf-8"), str(path))
            except (OSError, UnicodeDecodeError) as exc:
                raise LaenetError(f"prompt file {path}: cannot read it ({exc})") from None
    variant = STRUCTURED if structured else COMPACT if compact else {}
    chosen = {
        name: texts[variant.get(name, name)]
        for name in ("role", "task", "requirements", "refinement", "repair", "population")
    }
    return PromptSet(**chosen)


def _fmt(value: float) -> str:
    return f"{value:.4g}"


def _user_line(index: int, user: User, side: float, payload_bits: float, power_w: float, fixed_s: float) -> str:
    x, y, h = user.position
    return (
        f"- user {index}: position ({_fmt(x)}, {_fmt(y)}, {_fmt(h)}) m, {user.queries} image(s) at {int(side)} px "
        f"-> D = {payload_bits / MBIT:.2f} Mbit, B = {user.bandwidth_hz / 1e6:.3g} MHz, "
        f"P = {power_w:.3g} W (max {user.max_power_w:.3g} W), T_proc + T_down = {fixed_s:.3f} s"
    )


def _user_set_lines(scenario: Scenario, users: tuple[User, ...]) -> list[str]:
    problem = ResourceProblem.from_scenario(scenario, users=users)
    allocation = arpo(problem, scenario.objective.zeta)
    fixed = problem.gamma(allocation.resolution_index)
    payload = problem.payload(allocation.resolution_index)
    return [
        _user_line(n, user, allocation.resolution_side[n], payload[n], allocation.power_w[n], fixed[n])
        for n, user in enumerate(users)
    ]


def _demand_line(scenario: Scenario, label: str, demand: Mapping[str, float]) -> str:
    profile = scenario.profile()
    index = int(np.argmax(profile.accuracy >= demand["min_accuracy"] - 1e-12))
    payload = float(profile.payload_bits(np.array([demand["queries"]]))[0, index])
    fixed = float(profile.processing_time(scenario.vlm.output_tokens)[index])
    return (
        f"- {label} users: {int(demand['queries'])} image(s), accuracy >= {demand['min_accuracy']} -> "
        f"{int(profile.side[index])} px, D = {payload / MBIT:.2f} Mbit, T_proc = {fixed:.3f} s"
    )


def describe_scenario(scenario: Scenario) -> str:
    """The scenario's constants and users as text for the task prompt, with ARPO's fixed resources."""
    uav, channel = scenario.uav, scenario.channel
    assert channel.los_a is not None and channel.los_b is not None  # filled from the preset on validation
    lines = [
        f"- Area: x in [{_fmt(scenario.area.x[0])}, {_fmt(scenario.area.x[1])}] m, "
        f"y in [{_fmt(scenario.area.y[0])}, {_fmt(scenario.area.y[1])}] m.",
        f"- UAV start ({', '.join(_fmt(v) for v in uav.start)}) m, altitude in [{_fmt(uav.altitude[0])}, "
        f"{_fmt(uav.altitude[1])}] m, V_xy^max = {_fmt(uav.max_speed_xy)} m/s, V_z^max = {_fmt(uav.max_speed_z)} m/s.",
        f"- Slot alpha = {_fmt(scenario.slot_s)} s, horizon T = {scenario.horizon_slots} slots.",
        f"- Channel: (a, b) = ({_fmt(channel.los_a)}, {_fmt(channel.los_b)}), "
        f"gamma_LoS = {_fmt(channel.pathloss_exp_los)}, gamma_NLoS = {_fmt(channel.pathloss_exp_nlos)}, "
        f"beta0 = {_fmt(channel.beta0_db)} dB, sigma^2 = {_fmt(channel.noise_dbm)} dBm, {channel.fading} fading.",
    ]
    if scenario.layout == "random":
        lines.append(
            f"- Users: {scenario.num_users} users placed uniformly at random in the area in every "
            f"episode, {scenario.high_demand_fraction:.0%} of them high-demand; transmit powers from ARPO."
        )
        lines.append(_demand_line(scenario, "high-demand", HIGH_DEMAND))
        lines.append(_demand_line(scenario, "low-demand", LOW_DEMAND))
        return "\n".join(lines)
    user_sets = scenario.fixed_user_sets
    if len(user_sets) == 1:
        lines.append(f"- Users (N = {len(user_sets[0])}); resolutions and powers from ARPO at the UAV start:")
        lines.extend("  " + line for line in _user_set_lines(scenario, user_sets[0]))
    else:
        lines.append(
            f"- The users come in {len(user_sets)} batches; an episode serves one batch. Resolutions and "
            "powers from ARPO at the UAV start:"
        )
        for b, users in enumerate(user_sets):
            lines.append(f"- batch {b}:")
            lines.extend("  " + line for line in _user_set_lines(scenario, users))
    return "\n".join(lines)


def _fill(template: str, values: Mapping[str, object]) -> str:
    text = Template(template).substitute(values)
    return re.sub(r"\n{3,}", "\n\n", text).strip() + "\n"


def baseline_code() -> str:
    """The built-in ``bottleneck`` reward as a standalone module defining ``reward(ctx)`` that passes the
    checks (the compact prompt's example, and the design's result when no candidate survives)."""
    function = ast.parse(textwrap.dedent(inspect.getsource(bottleneck_reward))).body[0]
    assert isinstance(function, ast.FunctionDef)
    function.name, function.returns = "reward", None
    for argument in function.args.args:
        argument.annotation = None
    if ast.get_docstring(function) is not None:
        function.body = function.body[1:]
    return f"import torch\n\nMBIT = {REWARD_MBIT!r}\n\n{ast.unparse(function)}\n"


def context_fields() -> str:
    """The fields of :class:`RewardContext`, one line each with the comment of its source."""
    lines = []
    for line in inspect.getsource(RewardContext).splitlines():
        match = re.match(r"\s+(\w+): ([\w.]+)(?: = [\w.]+)?\s*(?:#\s*(.*))?$", line)
        if match:
            lines.append(f"- ctx.{match[1]}: {match[3] or match[2]}")
    return "\n".join(lines)


def _task(prompts: PromptSet, scenario: Scenario) -> str:
    task = _fill(
        prompts.task,
        {
            "scenario": describe_scenario(scenario),
            "context_source": inspect.getsource(RewardContext).strip(),
            "example_source": inspect.getsource(bottleneck_reward).strip(),
            "context_fields": context_fields(),
            "example_answer": "The worst user's remaining data decides the latency, so the reward is minus the "
            f"largest backlog, in Mbit.\n\n```python\n{baseline_code()}```",
            "language": language_description(),
            "example_json": example_answer(),
        },
    )
    limits = {"max_terms": str(MAX_TERMS), "max_transforms": str(MAX_TRANSFORMS)}
    return task + "\n" + _fill(prompts.requirements, limits)


def initial_messages(scenario: Scenario, prompts: PromptSet | None = None) -> list[Message]:
    """The chat messages that ask for the first round of candidate rewards (role, task, requirements)."""
    prompts = prompts or load_prompts()
    return [
        {"role": "system", "content": _fill(prompts.role, {})},
        {"role": "user", "content": _task(prompts, scenario)},
    ]


def _series(values: Sequence[float]) -> str:
    points = list(values)
    if len(points) > MAX_SERIES_POINTS:
        picks = np.linspace(0, len(points) - 1, MAX_SERIES_POINTS).round().astype(int)
        points = [points[i] for i in picks]
    shown = ", ".join(_fmt(v) for v in points)
    return (
        f"[{shown}] (min {_fmt(min(values))}, mean {_fmt(sum(values) / len(values))}, "
        f"max {_fmt(max(values))}, last {_fmt(values[-1])})"
    )


def _candidate_block(rank: int, candidate: CandidateFeedback) -> str:
    assert candidate.latency_s is not None
    lines = [
        f"## Candidate {candidate.name}: rank {rank}, mean episode latency {candidate.latency_s:.3f} s",
        f"```{candidate.language}",
        candidate.code.strip(),
        "```",
    ]
    if candidate.components or candidate.latency_curve:
        lines.append("Training statistics (per-episode means sampled over training, first to last):")
        lines.extend(f"- {name}: {_series(values)}" for name, values in candidate.components.items() if values)
        if candidate.latency_curve:
            lines.append(f"- episode latency (s): {_series(candidate.latency_curve)}")
    if candidate.notes:
        lines.append("Analysis:")
        lines.extend(f"- {note}" for note in candidate.notes)
    return "\n".join(lines)


def _reference_note(candidate: CandidateFeedback) -> str:
    """What the reference flights showed of a candidate's reward, for its score line."""
    parts = []
    if candidate.agreement is not None:
        parts.append(
            f"rank agreement of its returns with the latency of reference flights: Kendall tau = "
            f"{candidate.agreement:.2f} (1 is perfect)"
        )
    if candidate.inversion is not None:
        parts.append(candidate.inversion)
    return f" ({'; '.join(parts)})" if parts else ""


def refinement_messages(
    scenario: Scenario,
    feedback: Sequence[CandidateFeedback],
    round_index: int,
    top_k: int = 2,
    insights: str | None = None,
    prompts: PromptSet | None = None,
) -> list[Message]:
    """The chat messages that ask for refined candidates after a round (the paper's ``F_Ref``).

    ``feedback`` holds the candidates to report (those of round ``round_index``, scored and rejected, and any
    earlier best the caller wants kept in view); the ``top_k`` best are shown with their code and training
    statistics, all with their score or error; ``insights`` are the optional human hints.
    """
    if not feedback:
        raise ValueError("refinement needs the feedback of at least one candidate")
    prompts = prompts or load_prompts()
    scored = sorted(
        (c for c in feedback if c.latency_s is not None), key=lambda c: math.inf if c.latency_s is None else c.latency_s
    )
    failed = [c for c in feedback if c.error is not None]
    score_lines = [f"{rank}. {c.name}: {c.latency_s:.3f} s{_reference_note(c)}" for rank, c in enumerate(scored, 1)]
    score_lines += [f"- {c.name}: no score (see below)" for c in failed]
    top = scored[:top_k]
    values = {
        "round": str(round_index),
        "top_k": str(len(top) or top_k),
        "scores": "## Scores of all candidates (best first)\n" + "\n".join(score_lines),
        "top_candidates": "\n\n".join(_candidate_block(rank, c) for rank, c in enumerate(top, 1))
        or "No candidate of this round could be trained: fix the errors below and write a new reward.",
        "rejected": ("## Rejected or failed candidates\n" + "\n".join(f"- {c.name}: {c.error}" for c in failed))
        if failed
        else "",
        "insights": f"## Human insights\n{insights.strip()}" if insights and insights.strip() else "",
    }
    refinement = _fill(prompts.refinement, values)
    return [
        {"role": "system", "content": _fill(prompts.role, {})},
        {"role": "user", "content": _task(prompts, scenario) + "\n" + refinement},
    ]


def _terms_json(candidate: CandidateFeedback) -> str:
    """A structured candidate's terms as compact JSON (its reasoning left out), or its code."""
    try:
        data = json.loads(candidate.code)
    except ValueError:
        return candidate.code.strip()
    return json.dumps(data.get("terms", data)) if isinstance(data, dict) else candidate.code.strip()


def _statistic(value: float | None, signed: bool = False) -> str:
    if value is None:
        return "n/a"
    return f"{value:+.2f}" if signed else _fmt(value)


def _population_block(rank: int, total: int, candidate: CandidateFeedback) -> str:
    assert candidate.latency_s is not None
    tau = (
        f"; agreement with the reference flights: Kendall tau {candidate.agreement:.2f}"
        if candidate.agreement is not None
        else ""
    )
    lines = [f"## {candidate.name}: {candidate.latency_s:.3f} s (rank {rank} of {total}{tau})", _terms_json(candidate)]
    if candidate.term_stats:
        lines.append("Terms over training (per-episode sum: mean, spread, correlation with the episode latency):")
        lines += [
            f"- {name}: mean {_statistic(s.get('mean'))}, spread {_statistic(s.get('spread'))}, "
            f"correlation {_statistic(s.get('correlation'), signed=True)}"
            for name, s in candidate.term_stats.items()
        ]
    return "\n".join(lines)


def population_messages(
    scenario: Scenario,
    population: Sequence[CandidateFeedback],
    round_index: int,
    shown: int = 4,
    insights: str | None = None,
    prompts: PromptSet | None = None,
) -> list[Message]:
    """The chat messages that ask for a structural change of the population's best rewards (the hybrid
    designer): the ``shown`` best candidates with their terms, scores, agreement on the reference flights and
    term statistics, the others' scores in one line, and the rejected ones with their reasons."""
    prompts = prompts or load_prompts(structured=True)
    scored = sorted((c for c in population if c.latency_s is not None), key=lambda c: (c.latency_s, c.name))
    failed = [c for c in population if c.error is not None][-shown:]
    others = ", ".join(f"{c.name} {c.latency_s:.2f} s" for c in scored[shown:])
    values = {
        "round": str(round_index),
        "population": "\n\n".join(_population_block(r, len(scored), c) for r, c in enumerate(scored[:shown], 1))
        or "No candidate could be trained yet.",
        "others": f"Other scores: {others}." if others else "",
        "rejected": ("## Rejected or failed candidates\n" + "\n".join(f"- {c.name}: {c.error}" for c in failed))
        if failed
        else "",
        "insights": f"## Human insights\n{insights.strip()}" if insights and insights.strip() else "",
    }
    return [
        {"role": "system", "content": _fill(prompts.role, {})},
        {"role": "user", "content": _task(prompts, scenario) + "\n" + _fill(prompts.population, values)},
    ]


def repair_messages(
    messages: Sequence[Message], answer: str, reason: str, prompts: PromptSet | None = None
) -> list[Message]:
    """The conversation that asks again for a rejected ``answer`` to ``messages``, telling why it was rejected."""
    prompts = prompts or load_prompts()
    return [
        *messages,
        {"role": "assistant", "content": answer},
        {"role": "user", "content": _fill(prompts.repair, {"reason": reason})},
    ]
