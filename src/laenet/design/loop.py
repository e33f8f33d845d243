"""LLM-augmented reward design (paper §V-B, Algorithm 2): generate, check, train, score, refine, select.

:func:`design_reward` runs Algorithm 2 with any :class:`~laenet.design.designers.base.Designer`:
:class:`~laenet.design.designers.llm_designer.LLMDesigner` (an OpenAI-compatible
model, eqs. 37 and 39) or :class:`laenet.design.designers.evolve.EvolveDesigner` (the LLM-free baseline).

1. Round 0 asks the designer for K candidates (``F_Gen``, eq. 37); round i > 0 shows it the scores of the
   previous round, the errors of its rejected candidates and the archive of the best so far (``F_Ref``,
   eq. 39).
2. Every answer is checked (:mod:`laenet.design.sandbox.check`, in an isolated child); a rejected one is asked
   again, with the reason, up to ``retries`` times.  A structured answer (``answer="structured"``,
   :mod:`laenet.model.reward_language`) is parsed and validated in this process instead, its reward built
   from laenet's own blocks, and its returns on the reference flights of :mod:`laenet.design.reference`
   compared with their latencies (with ``precheck``, a reward that prefers a slower flight is rejected).
3. Every accepted candidate trains PPO on the training seed in an isolated child and is scored by its
   policy's mean latency on held-out episodes, computed by a fresh process that never imported it
   (``F_Eval``, eq. 38, :mod:`laenet.design.evaluation`); a training that fails rejects it.  Nothing a
   candidate's child reports is trusted (docs/trust-boundary.md#trust-boundary).  Structured candidates run no model
   code: a round of them trains in one go (:mod:`laenet.design.round_training`), on the same held-out episodes.
4. After the last round the ``finalists`` best of the archive are retrained on ``final_seeds`` seeds and the
   lowest mean latency wins (eq. 40); the built-in ``bottleneck`` reward is trained with the same budget and
   seeds as the baseline.  The winner is written as ``DIR/best_reward.py`` (function ``reward``).

The output folder holds the journal: ``journal.jsonl`` (one JSON event a line: the settings, every request,
check, training and the result), ``prompts/<key>.json`` (each prompt with its answers), ``candidates/<id>.py``
(each candidate's code), ``runs/<id>-s<seed>/`` (the PPO runs) and ``llm_cache/``.  Every step first looks
for its event in the journal, so a run resumed after a crash or Ctrl-C repeats no finished work and, since
every step is deterministic given the journal, ends with the same result as an uninterrupted one.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import asdict
from functools import partial
from pathlib import Path
from typing import Any

from laenet.design.answer_kinds import AnswerKind, CodeAnswers, StructuredAnswers
from laenet.design.config import DesignConfig
from laenet.design.designers.base import Designer, Proposal, candidate_key, slot_of
from laenet.design.designers.prompting import CandidateFeedback, baseline_code
from laenet.design.evaluation import (
    Runner,
    TrainingJob,
    TrainingOutcome,
    heldout_secret,
    heldout_seed,
    reflection_notes,
)
from laenet.design.journal import (
    BASELINE,
    BEST_FILE,
    SUMMARY_FILE,
    DesignResult,
    Finalist,
    Journal,
    round_statistics,
)
from laenet.design.reference import reference_flights
from laenet.design.round_training import RoundRunner
from laenet.design.sandbox.check import CheckResult, default_isolation, write_reward_module
from laenet.design.sandbox.isolation import Isolation
from laenet.design.sandbox.limits import SandboxLimits
from laenet.errors import LaenetError
from laenet.model.rewards import LAENET_WRITTEN, MODEL_WRITTEN, provenance_of, with_provenance
from laenet.model.scenario import Scenario
from laenet.progress import Progress

LLM_CACHE_DIR = "llm_cache"


# ------------------------------------------------------------------------------------------------ loop
def _feedback(name: str, code: str, outcome: TrainingOutcome, **shown: Any) -> CandidateFeedback:
    if outcome.latency_s is None:
        return CandidateFeedback(name, code, error=outcome.error or "training failed", **shown)
    return CandidateFeedback(
        name,
        code,
        latency_s=outcome.latency_s,
        components=outcome.components,
        latency_curve=outcome.latency_curve,
        notes=reflection_notes(outcome.components),
        term_stats=outcome.term_stats,
        **shown,
    )


def _row(
    name: str,
    stage: str,
    latency_s: float | None = None,
    error: str | None = None,
    heldout_episodes: int = 0,
    agreement: float | None = None,
) -> dict[str, Any]:
    return {
        "candidate": name,
        "stage": stage,
        "latency_s": latency_s,
        "error": error,
        "heldout_episodes": heldout_episodes,
        "agreement": agreement,
    }


class _DesignRun:
    """One run of Algorithm 2 over a journal; every step is recalled from the journal when it is there."""

    def __init__(
        self,
        scenario: Scenario,
        designer: Designer,
        config: DesignConfig,
        journal: Journal,
        progress: Progress,
        answers: AnswerKind,
    ) -> None:
        self.scenario = scenario
        self.designer = designer
        self.config = config
        self.journal = journal
        self.answers = answers
        self.progress = progress
        self.scenario_json = scenario.model_dump(mode="json")
        self.codes: dict[str, str] = {}
        self.population: list[CandidateFeedback] = []  # every candidate of every round so far, in order
        self.heldout_seed = heldout_seed(heldout_secret(journal.folder))  # never in a request to a candidate

    # ---------------------------------------------------------------------------------------- steps
    def ask(self, key: str, make: Callable[[], Proposal]) -> Proposal:
        """The designer's answers to request ``key``, from the journal or asked now and journaled."""
        event = self.journal.find("request", key)
        if event is not None:
            data = json.loads(self.journal.read_file(event))
            return Proposal(data["prompt"], data["responses"], event.get("note"))
        before = self.designer.usage()
        proposal = make()
        after = self.designer.usage()
        if proposal.note is not None:
            self.progress.message(proposal.note)
        file = self.journal.write(
            f"prompts/{key}.json",
            json.dumps(
                {
                    "key": key,
                    "designer": self.designer.name,
                    "prompt": proposal.prompt,
                    "responses": proposal.responses,
                },
                indent=1,
                allow_nan=False,
            )
            + "\n",
        )
        self.journal.add(
            "request",
            key,
            file=file,
            responses=len(proposal.responses),
            usage={k: after[k] - before.get(k, 0) for k in after},
            **({"note": proposal.note} if proposal.note is not None else {}),
        )
        return proposal

    def check(self, answers: Sequence[tuple[str, str]]) -> dict[str, CheckResult]:
        """Check ``(candidate id, answer)`` pairs with the run's answer kind, recording each verdict, what the
        check found and the code file."""
        results: dict[str, CheckResult] = {}
        todo = []
        for name, answer in answers:
            event = self.journal.find("check", name)
            if event is None:
                todo.append((name, answer))
                continue
            code = candidate_code(self.journal.read_file(event)) if event.get("file") else ""
            results[name] = CheckResult(event["ok"], event["reason"], code, event["stage"])
            self.answers.remember(name, event)
        if todo:
            self.progress.begin(f"checking {len(todo)} candidate(s)", len(todo))
        for (name, _), (result, extra) in zip(todo, self.answers.check([a for _, a in todo])):
            text = with_provenance(result.code, self.answers.provenance) if result.code else None
            file = self.journal.write(f"candidates/{name}.py", text) if text else None
            self.journal.add("check", name, ok=result.ok, stage=result.stage, reason=result.reason, file=file, **extra)
            results[name] = result
            self.answers.remember(name, extra)
            tau = extra.get("agreement")
            shown = f"; agreement tau {tau:.2f}" if tau is not None else ""
            self.progress.advance(f"{name}: " + ("accepted" if result.ok else f"rejected ({result.reason})") + shown)
        for name, result in results.items():
            self.codes[name] = result.code
        return results

    def job(self, candidate: str, seed: int) -> TrainingJob:
        """The training of a checked candidate (loaded from its file) or of the baseline on ``seed``."""
        code = None if candidate == BASELINE else self.codes[candidate]
        file = (self.journal.folder / "candidates" / f"{candidate}.py").resolve()
        reward = BASELINE if code is None else f"{file}:reward"
        key = f"{candidate}/s{seed}"
        spec = None if code is None else self.answers.spec(candidate)
        return TrainingJob(
            key=key,
            candidate=candidate,
            seed=seed,
            reward=reward,
            scenario=self.scenario_json,
            config=self.config.evaluation,
            code=code,
            spec=spec,
            run_dir=str((self.journal.folder / "runs" / f"{candidate}-s{seed}").resolve()),
            heldout_seed=self.heldout_seed,
        )

    def train(self, jobs: Sequence[TrainingJob], title: str) -> dict[str, TrainingOutcome]:
        """Outcomes of ``jobs``, from the journal or trained now (each journaled as it finishes)."""
        outcomes = {}
        for job in jobs:
            event = self.journal.find("training", job.key)
            if event is not None:
                outcomes[job.key] = TrainingOutcome.from_json(event["outcome"])
        todo = [job for job in jobs if job.key not in outcomes]
        if not todo:
            return outcomes
        self.progress.begin(f"{title}: training {len(todo)} reward(s)", len(todo))

        def done(outcome: TrainingOutcome) -> None:
            self.journal.add("training", outcome.key, outcome=outcome.to_json())
            score = f"{outcome.latency_s:.3f} s" if outcome.latency_s is not None else outcome.error
            self.progress.advance(f"{outcome.key}: {score}")

        outcomes.update(self.answers.runner.run(todo, done))
        return outcomes

    # ---------------------------------------------------------------------------------------- rounds
    def round(
        self, index: int, feedback: Sequence[CandidateFeedback]
    ) -> tuple[list[CandidateFeedback], list[dict[str, Any]]]:
        """One round: ask for K candidates, check them (with repairs), train and score the accepted ones."""
        cfg, key = self.config, f"r{index}"
        proposal = self.ask(
            key,
            partial(self.designer.initial, key, cfg.candidates)
            if index == 0
            else partial(self.designer.refine, key, index - 1, feedback, cfg.candidates, tuple(self.population)),
        )
        if len(proposal.responses) != cfg.candidates:
            raise LaenetError(f"request {key} gave {len(proposal.responses)} answers, expected {cfg.candidates}")
        latest = {
            slot: (candidate_key(index, slot, 0), proposal.prompt, answer)
            for slot, answer in enumerate(proposal.responses)
        }
        verdicts = self.check([(name, answer) for name, _, answer in latest.values()])
        attempts = [name for name, _, _ in latest.values()]
        for attempt in range(1, cfg.retries + 1):
            rejected = [slot for slot, (name, _, _) in latest.items() if not verdicts[name].ok]
            if not rejected:
                break
            for slot in rejected:
                name, prompt, answer = latest[slot]
                new = candidate_key(index, slot, attempt)
                repaired = self.ask(new, partial(self.designer.repair, new, prompt, answer, verdicts[name].reason))
                latest[slot] = (new, repaired.prompt, repaired.responses[0])
                attempts.append(new)
            verdicts.update(self.check([(latest[slot][0], latest[slot][2]) for slot in rejected]))
        accepted = [name for name in attempts if verdicts[name].ok]
        outcomes = self.train([self.job(name, cfg.seed) for name in accepted], f"round {index}")
        results, rows = [], []
        for name in sorted(attempts, key=_attempt_order):
            verdict = verdicts[name]
            shown = self.shown(name, verdict.code)
            if not verdict.ok:
                results.append(CandidateFeedback(name, shown.pop("code"), error=f"rejected: {verdict.reason}", **shown))
                rows.append(_row(name, verdict.stage, error=verdict.reason, agreement=shown["agreement"]))
                continue
            outcome = outcomes[f"{name}/s{cfg.seed}"]
            results.append(_feedback(name, shown.pop("code"), outcome, **shown))
            rows.append(
                _row(
                    name,
                    "trained" if outcome.latency_s is not None else "training",
                    outcome.latency_s,
                    outcome.error,
                    outcome.heldout_episodes,
                    shown["agreement"],
                )
            )
        return results, rows

    def shown(self, name: str, code: str) -> dict[str, Any]:
        """How a candidate is shown to the designer (the answer kind's view of it)."""
        return self.answers.shown(name, code)

    def finalists(self, archive: Sequence[CandidateFeedback]) -> tuple[list[Finalist], Finalist]:
        """The top of the archive and the baseline, trained on every final seed (eq. 40's scores)."""
        cfg = self.config
        names = [c.name for c in archive[: cfg.finalists]]
        seeds = cfg.final_seed_list
        jobs = [self.job(name, seed) for name in [*names, BASELINE] for seed in seeds]
        outcomes = self.train(jobs, "final selection")

        def scored(name: str) -> Finalist:
            runs = [outcomes[f"{name}/s{seed}"] for seed in seeds]
            per_seed = {run.seed: run.latency_s for run in runs}
            failed = next((run for run in runs if run.latency_s is None), None)
            if failed is not None:
                return Finalist(name, None, per_seed, f"seed {failed.seed}: {failed.error}")
            return Finalist(name, sum(r.latency_s for r in runs if r.latency_s is not None) / len(runs), per_seed)

        return [scored(name) for name in names], scored(BASELINE)

    def run(self) -> DesignResult:
        cfg = self.config
        scored: dict[str, CandidateFeedback] = {}
        archive: list[CandidateFeedback] = []
        feedback: list[CandidateFeedback] = []
        rounds = []
        for index in range(cfg.rounds):
            results, rows = self.round(index, feedback)
            rounds.append(rows)
            self.population += results
            scored.update({c.name: c for c in results if c.latency_s is not None})
            archive = sorted(scored.values(), key=lambda c: (c.latency_s, c.name))[: cfg.archive_size]
            in_round = {c.name for c in results}
            feedback = results + [c for c in archive if c.name not in in_round]
            best = min((r["latency_s"] for r in rows if r["latency_s"] is not None), default=None)
            stats = round_statistics(rows)
            tau = stats["agreement"]
            self.progress.message(
                f"round {index}: {stats['valid']} of {len(rows)} answer(s) valid (execute rate "
                f"{stats['execute_rate']:.0%}), {stats['trained']} scored"
                + (f", best {best:.3f} s" if best is not None else "")
                + (f", mean agreement tau {tau:.2f}" if tau is not None else "")
            )
        if not archive:
            self.progress.message(
                f"no candidate could be trained in {cfg.rounds} round(s); the baseline stands "
                f"(the reasons are in {self.journal.path})"
            )
        finalists, baseline = self.finalists(archive)
        ranked = [f for f in finalists if f.latency_s is not None]
        if archive and not ranked:
            raise LaenetError(f"every finalist failed on a final seed ({finalists[0].error}); see {self.journal.path}")
        if not ranked and baseline.latency_s is None:
            raise LaenetError(
                f"no candidate could be trained and the baseline failed ({baseline.error}); see {self.journal.path}"
            )
        best = winner(ranked, baseline)
        self.write_best(best, baseline)
        usage: dict[str, int] = {}
        for event in self.journal.of_kind("request"):
            for name, value in event["usage"].items():
                usage[name] = usage.get(name, 0) + value
        result = DesignResult(
            out_dir=self.journal.folder,
            designer=self.designer.name,
            best=best,
            baseline=baseline,
            finalists=finalists,
            rounds=rounds,
            usage=usage,
            trainings=len(self.journal.of_kind("training")),
        )
        summary = result.summary()
        self.journal.write(SUMMARY_FILE, json.dumps(summary, indent=2) + "\n")
        if self.journal.find("result", "final") is None:
            self.journal.add("result", "final", best=asdict(best), baseline=asdict(baseline))
        return result

    def write_best(self, best: Finalist, baseline: Finalist) -> None:
        seeds = ", ".join(f"{s}: {v:.3f} s" for s, v in best.per_seed.items() if v is not None)
        base = baseline.latency_s if baseline.latency_s is not None else float("nan")
        budget = f"{self.config.evaluation.train_steps} steps, {self.config.evaluation.num_envs} envs"
        if best.name == BASELINE:
            selected = (
                f"No candidate of 'laenet design-reward' (designer {self.designer.name}) beat the bottleneck reward "
                f"on {self.scenario.name}: this is the bottleneck reward.\n"
                f"Mean episode latency {base:.3f} s over training seeds ({seeds}) ({budget})."
            )
        else:
            selected = (
                f"Reward {best.name} selected by 'laenet design-reward' (designer {self.designer.name}) on "
                f"{self.scenario.name}.\n"
                f"Mean episode latency {best.latency_s:.3f} s over training seeds ({seeds}); the bottleneck "
                f"reward gets {base:.3f} s with the same budget ({budget})."
            )
        model_written = best.name != BASELINE and self.answers.provenance == MODEL_WRITTEN
        use = f"laenet train SCENARIO --reward {self.journal.folder / BEST_FILE}:reward"
        header = selected + (
            f"\nWritten by a language model: {use} trains it isolated (docs/trust-boundary.md#trust-boundary)."
            if model_written
            else f"\nUse it with: {use}"
        )
        code = baseline_code() if best.name == BASELINE else self.codes[best.name]
        provenance = MODEL_WRITTEN if model_written else LAENET_WRITTEN
        write_reward_module(code, self.journal.folder / BEST_FILE, provenance, header=header)


def winner(ranked: Sequence[Finalist], baseline: Finalist) -> Finalist:
    """The finalist of lowest mean latency (ties: the higher archive rank), unless it does not beat the
    baseline: a candidate that loses to, or ties, the bottleneck reward is never the result (eq. 40 with the
    baseline among the candidates)."""
    if not ranked:
        return baseline
    best = min(ranked, key=lambda f: f.latency_s if f.latency_s is not None else float("inf"))
    if baseline.latency_s is not None and best.latency_s is not None and best.latency_s >= baseline.latency_s:
        return baseline
    return best


def candidate_code(text: str) -> str:
    """A candidate file's code, without the provenance line laenet wrote above it."""
    provenance = provenance_of(text)
    return text if provenance is None else provenance.body


def _attempt_order(name: str) -> tuple[int, int]:
    """``r1c2`` < ``r1c2a1`` < ``r1c3``: by slot, then attempt."""
    return slot_of(name), int(name.split("c", 1)[1].partition("a")[2] or 0)


def design_reward(
    scenario: Scenario,
    designer: Designer,
    config: DesignConfig,
    out_dir: str | Path,
    runner: Runner,
    resume: bool = False,
    progress: Progress | None = None,
    check_workers: int | None = None,
    isolation: Isolation | None = None,
    round_runner: Runner | None = None,
) -> DesignResult:
    """Run Algorithm 2 into ``out_dir`` (new or empty, or an earlier run of the same settings with ``resume``).

    ``runner`` trains code candidates (see :func:`laenet.design.evaluation.make_runner`), ``round_runner``
    structured ones (default: a :class:`~laenet.design.round_training.RoundRunner` of one worker); both are
    closed here.  ``check_workers`` check processes check code answers at a time (default: one per CPU),
    isolated by ``isolation`` (default: bubblewrap, required; never started for structured answers).
    """
    settings = {
        "scenario": scenario.model_dump(mode="json"),
        "designer": designer.identity(),
        "config": asdict(config),
        "ppo": config.evaluation.ppo_config(config.seed).to_dict(),
    }
    kind = getattr(designer, "answer_kind", None)
    if kind is not None and kind != config.answer:
        runner.close()
        raise LaenetError(f"designer {designer.name} answers {kind}: DesignConfig(answer={kind!r})")
    round_runner = round_runner or RoundRunner(1)
    try:
        journal = Journal(Path(out_dir), settings, resume)
        limits = SandboxLimits(
            time_s=config.check_time_s, num_users=scenario.num_users_per_episode, static_rules=config.static_rules
        )
        answers: AnswerKind
        if config.answer == "structured":
            gamma = config.evaluation.ppo_config(config.seed).gamma
            answers = StructuredAnswers(
                round_runner, limits, partial(reference_flights, scenario, gamma), config.precheck
            )
        else:
            answers = CodeAnswers(runner, limits, check_workers, isolation or default_isolation())
        return _DesignRun(
            scenario, designer, config, journal, progress or Progress("design-reward", enabled=False), answers
        ).run()
    finally:
        runner.close()
        round_runner.close()
