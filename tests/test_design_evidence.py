"""scripts/design_evidence.py on small hand-built run folders: what a hybrid's search took up from the model,
and the full-budget table paired by seed."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest

from laenet.design.designers.terms import GENES, make_spec, spec_text, term_of
from laenet.model.reward_language import Term

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def evidence() -> ModuleType:
    spec = importlib.util.spec_from_file_location("design_evidence", ROOT / "scripts" / "design_evidence.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _answer(*terms: Term) -> str:
    return spec_text(make_spec(terms, "test"))


# a shape no gene has: the smallest remaining share, as a cost
NEW = term_of(
    {
        "name": "least_left",
        "weight": -2.0,
        "field": "remaining_share",
        "unit": "none",
        "transforms": [],
        "reduce": "min",
        "q": 0.75,
    }
)
MAX = GENES["max_backlog"].term
APPROACH = GENES["approach"].term


def _hybrid_run(folder: Path, rounds: list[tuple[list[str], list[str]]]) -> list[dict[str, Any]]:
    """A journal of round requests (``sources``, ``responses``) with their prompt files, as the hybrid writes
    them; a repair's request (``r1c0a1``) is among them and must be skipped."""
    (folder / "prompts").mkdir(parents=True)
    journal: list[dict[str, Any]] = [{"event": "run", "key": "settings", "settings": {}}]
    keys = [f"r{i}" for i in range(len(rounds))]
    keys.insert(2, "r1c0a1")
    for key in keys:
        if "c" in key:
            sources, responses = ["model"], [_answer(NEW)]
        else:
            sources, responses = rounds[int(key[1:])]
        data = {"prompt": {"designer": "hybrid", "sources": sources}, "responses": responses}
        (folder / "prompts" / f"{key}.json").write_text(json.dumps(data))
        journal.append({"event": "request", "key": key, "file": f"prompts/{key}.json"})
    return journal


def test_the_search_candidates_holding_a_model_shape_are_counted_from_the_round_after_it(
    evidence: ModuleType, tmp_path: Path
) -> None:
    rounds = [
        # round 0: the model introduces NEW; the search's candidates cannot hold it yet
        (["model", "numeric", "numeric"], [_answer(MAX, NEW), _answer(MAX, NEW), _answer(MAX)]),
        # round 1: one of the two search candidates holds it; the model's own answer is not counted
        (["model", "numeric", "numeric"], [_answer(MAX, NEW), _answer(MAX, APPROACH), _answer(MAX, NEW)]),
        # round 2: an invalid search answer is left out of the count
        (["model", "numeric", "numeric"], [_answer(APPROACH, MAX), _answer(MAX, NEW), "not json"]),
    ]
    journal = _hybrid_run(tmp_path, rounds)
    shapes = evidence.model_shapes(tmp_path, journal, "r1c2")
    assert shapes["search_holding_model_shapes"] == ["0/2", "1/2", "1/1"]
    assert shapes["winner_source"] == "numeric"
    assert shapes["winner_model_shapes"] == ["remaining_share/none//min/-"]
    # a winner without the model's shapes, and the baseline as the winner
    assert evidence.model_shapes(tmp_path, journal, "r1c1")["winner_model_shapes"] == []
    assert evidence.model_shapes(tmp_path, journal, "bottleneck")["winner_source"] is None


def test_a_run_of_another_designer_has_no_model_shapes(evidence: ModuleType, tmp_path: Path) -> None:
    (tmp_path / "prompts").mkdir()
    data = {"prompt": {"designer": "numeric", "sources": ["numeric"]}, "responses": [_answer(MAX)]}
    (tmp_path / "prompts" / "r0.json").write_text(json.dumps(data))
    journal = [{"event": "request", "key": "r0", "file": "prompts/r0.json"}]
    assert evidence.model_shapes(tmp_path, journal, "r0c0") == {}


def _evaluation(folder: Path, stem: str, latency: float) -> None:
    (folder / f"{stem}.eval.json").write_text(
        json.dumps({"latency_mean_s": latency, "latency_ci95_s": 0.01, "episodes": 1000})
    )


def test_the_full_budget_table_pairs_by_seed_and_reads_its_saved_records(evidence: ModuleType, tmp_path: Path) -> None:
    for seed, value in enumerate([10.0, 10.2, 10.1]):
        _evaluation(tmp_path, f"dist-i-bottleneck-s{seed}", value)
    for seed, value in enumerate([10.1, 10.4]):  # seed 2 unfinished: paired over seeds 0 and 1 only
        _evaluation(tmp_path, f"dist-i-hybrid-smollm2-s0-s{seed}", value)
    (tmp_path / "dist-i-hybrid-smollm2-s0-s0.train.json").write_text(json.dumps({"steps": 499712, "wall_s": 8.0}))
    records = evidence.full_records(tmp_path)
    hybrid = [r for r in records if r["label"] == "hybrid-smollm2-s0"]
    assert sorted(r["seed"] for r in hybrid) == [0, 1]
    assert {r["scenario"] for r in records} == {"dist-i"}
    assert next(r for r in hybrid if r["seed"] == 0)["train_wall_s"] == 8.0
    table = evidence.full_budget(records)
    row = next(line for line in table.splitlines() if "hybrid-smollm2-s0" in line)
    # latencies 10.1, 10.4: t(1) half width 12.706 * 0.15 = 1.906; differences 0.1, 0.2: 12.706 * 0.05 = 0.635
    assert "| 2 | 10.250 ± 1.906 (n=2) (10.100, 10.400) | 0.150 ± 0.635 (n=2) |" in row
    saved = tmp_path / "records.json"
    saved.write_text(json.dumps(records))
    assert evidence.full_budget(evidence.full_records(saved)) == table
