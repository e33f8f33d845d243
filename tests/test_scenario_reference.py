"""docs/scenario.md documents every field of the scenario schema and is what the generator writes."""

from __future__ import annotations

import re
from pathlib import Path

import yaml
from pydantic import BaseModel

import laenet.model.scenario as schema
from laenet.model.scenario import Scenario, load_scenario
from laenet.model.scenario_reference import EXAMPLE, render

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "scenario.md"


def _fields(model: type[BaseModel], prefix: str = "") -> list[tuple[str, str, type[BaseModel]]]:
    """(dotted path, field name, owning model) of every field, walking into nested models by their annotations."""
    found = []
    for name, field in model.model_fields.items():
        found.append((prefix + name, name, model))
        for inner in re.findall(r"laenet\.model\.scenario\.(\w+)", str(field.annotation)):
            nested = getattr(schema, inner)
            if nested is not model and not any(p.startswith(prefix + name + ".") for p, _, _ in found):
                found.extend(_fields(nested, prefix + name + "."))
    return found


def test_committed_reference_is_the_generated_one() -> None:
    assert DOC.read_text() == render(), "regenerate: python -m laenet.model.scenario_reference > docs/scenario.md"


def test_every_schema_field_has_a_documented_row_with_a_meaning() -> None:
    text = DOC.read_text()
    sections = {m.group(1): m.start() for m in re.finditer(r"^## (.+)$", text, flags=re.M)}
    paths = _fields(Scenario)
    assert len(paths) > 30  # the walk reached the nested models (area, uav, channel, users, ...)
    for path, name, model in paths:
        section = {"Scenario": "top level", "User": "users[i]", "FleetUAV": "uavs[k]"}.get(
            model.__name__, model.__name__.lower()
        )
        start = sections[section]
        end = min((s for s in sections.values() if s > start), default=len(text))
        rows = [line for line in text[start:end].splitlines() if line.startswith(f"| `{name}` |")]
        assert len(rows) == 1, f"{path}: no row in section '{section}'"
        meaning = rows[0].rstrip(" |").rsplit(" | ", 1)[-1]
        assert len(meaning) > 10, f"{path}: no meaning given"
    for key in ("user_defaults", "layout: random", "batches", "## A complete example"):
        assert key in text


def test_the_worked_example_is_complete_and_loads() -> None:
    scenario = load_scenario(EXAMPLE)
    data = yaml.safe_load(EXAMPLE.read_text())
    top = set(Scenario.model_fields) - {
        "batches",
        "layout",
        "num_users",
        "high_demand_fraction",
        "user_defaults",
        "uavs",
        "min_separation_m",
        "separation_penalty",
        "association",
    }
    assert top <= set(data), "the example spells out every field of a fixed single-UAV layout"
    assert scenario.name == "urban-block" and len(scenario.users or ()) == 6
