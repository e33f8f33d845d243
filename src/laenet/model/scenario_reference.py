"""``docs/scenario.md``, the reference of the scenario file, generated from the pydantic models of
:mod:`laenet.model.scenario` (their field types, defaults, constraints, descriptions and units).

Regenerate with ``python -m laenet.model.scenario_reference > docs/scenario.md``; a test checks that the
committed file equals :func:`render`, so the reference cannot drift from the schema.
"""

from __future__ import annotations

import types
import typing
from pathlib import Path

import annotated_types
from pydantic import BaseModel
from pydantic.fields import FieldInfo

from laenet.model.scenario import (
    HIGH_DEMAND,
    LOW_DEMAND,
    PRESETS,
    UAV,
    VLM,
    Area,
    Channel,
    FleetUAV,
    Objective,
    Scenario,
    User,
)
from laenet.model.vlm import BUILTIN_PROFILES

EXAMPLE = Path(__file__).resolve().parents[3] / "examples" / "custom_scenario.yaml"

SECTIONS: tuple[tuple[str, type[BaseModel], str], ...] = (
    ("top level", Scenario, "The keys of the file itself."),
    (
        "area",
        Area,
        "The rectangle the users live in and the UAV flies over (observations are normalised by its larger side).",
    ),
    ("uav", UAV, "Where the UAV starts and how fast it may fly; every slot's move is clipped to these limits."),
    (
        "uavs[k]",
        FleetUAV,
        "One UAV of a fleet (docs/fleets.md#fleet-k-uavs-beyond-the-paper): a field left out is "
        "taken from `uav`. Without `uavs` the fleet is the single `uav`.",
    ),
    (
        "channel",
        Channel,
        "The air-to-ground channel of eqs. 3-9 (see [docs/model.md]"
        "(model.md#22-channel-iii-c-channel-modeling)). A field given as `null` or left out takes "
        "the preset's value.",
    ),
    ("vlm", VLM, "The onboard vision-language model, entering only through its lookup tables (eqs. 7, 16-17)."),
    ("objective", Objective, "The weights of problem P0 (eq. 21)."),
    ("users[i]", User, "One ground user. The same fields describe `batches[b][i]` and `user_defaults`."),
)


def _type_name(annotation: object) -> str:
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin is typing.Literal:
        return "one of " + ", ".join(f"`{a}`" for a in args)
    if origin in (typing.Union, types.UnionType):
        named = [_type_name(a) for a in args if a is not type(None)]
        return " or ".join(named) + (" or null" if type(None) in args else "")
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return f"list of {_type_name(args[0])}"
        return "[" + ", ".join(_type_name(a) for a in args) + "]"
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return "mapping"
    return getattr(annotation, "__name__", str(annotation))


def _range(field: FieldInfo) -> str:
    bounds = []
    for item in field.metadata:
        for attr, sign in (("gt", ">"), ("ge", "≥"), ("lt", "<"), ("le", "≤")):
            if isinstance(item, getattr(annotated_types, attr.capitalize())):
                bounds.append(f"{sign} {getattr(item, attr):g}")
    return ", ".join(bounds) or "—"


def _default(field: FieldInfo) -> str:
    if field.is_required():
        return "required"
    value = field.default
    if value is None:
        return "none"
    if isinstance(value, BaseModel):
        return "see its section"
    if isinstance(value, tuple):
        return "[" + ", ".join(f"{v:g}" for v in value) + "]"
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return f"{value:g}"
    return f"`{value}`"


def _unit(field: FieldInfo) -> str:
    extra = field.json_schema_extra
    return str(extra.get("unit", "—")) if isinstance(extra, dict) else "—"


def field_table(model: type[BaseModel]) -> list[str]:
    """One row per field of ``model``: name, type, unit, default, range, meaning."""
    lines = ["| field | type | unit | default | range | meaning |", "|---|---|---|---|---|---|"]
    for name, field in model.model_fields.items():
        meaning = (field.description or "").replace("|", "\\|")
        lines.append(
            f"| `{name}` | {_type_name(field.annotation)} | {_unit(field)} | {_default(field)} | "
            f"{_range(field)} | {meaning} |"
        )
    return lines


def _presets() -> list[str]:
    keys = list(next(iter(PRESETS.values())))
    lines = ["| preset | " + " | ".join(f"`{k}`" for k in keys) + " |", "|---|" + "---|" * len(keys)]
    lines += [f"| `{name}` | " + " | ".join(f"{values[k]:g}" for k in keys) + " |" for name, values in PRESETS.items()]
    return lines


def _profiles() -> list[str]:
    lines = ["| profile | side (px) | accuracy | tokens/s | payload (bytes) |", "|---|---|---|---|---|"]
    for name, p in BUILTIN_PROFILES.items():
        for j in range(p.num_resolutions):
            lines.append(
                f"| `{name}` | {p.side[j]:g} | {p.accuracy[j]:.4f} | {p.tokens_per_s[j]:g} | {p.payload_bytes[j]:.0f} |"
            )
    return lines


LAYOUTS = f"""## Layouts: who the users are

A scenario gives exactly one of the following (anything else is an error naming the field):

- **`users`** (fixed layout): a list of `users[i]` entries. Every episode has these users; only the fading
  changes between episodes. The built-in `dist-i` and `dist-ii` are of this kind.
- **`batches`** (multi-round service, the paper's Fig. 9): a list of user lists, all of the same length. The
  UAV serves batch 0, then batch 1 from where it ended, and so on; `laenet solve` prints one table per batch.
  The built-in `multi-batch` is of this kind.
- **`layout: random`** with **`num_users`**: every episode draws its users uniformly in `area` at height 0,
  from the episode's seed (so every method sees the same users in episode k). The first
  `round(high_demand_fraction * num_users)` users are high-demand ({HIGH_DEMAND["queries"]} queries, accuracy
  {HIGH_DEMAND["min_accuracy"]}), the others low-demand ({LOW_DEMAND["queries"]} query, accuracy
  {LOW_DEMAND["min_accuracy"]}). Their `bandwidth_hz`, `max_power_w` and `downlink_s` come from
  **`user_defaults`**, a full `users[i]` entry whose `position` is required by the schema but ignored (write
  `[0, 0, 0]`); without `user_defaults` the defaults of `users[i]` apply. The built-in `random` is of this
  kind; `laenet solve random --seed K` solves the users of episode K.

```yaml
layout: random
num_users: 6
high_demand_fraction: 0.5
user_defaults: {{position: [0, 0, 0], bandwidth_hz: 2.0e6, max_power_w: 0.2, downlink_s: 0.1}}
```
"""


def render() -> str:
    """The whole of ``docs/scenario.md``."""
    lines = [
        "# Scenario files",
        "",
        "<!-- Generated by `python -m laenet.model.scenario_reference > docs/scenario.md` from the models in "
        "src/laenet/model/scenario.py; do not edit by hand. -->",
        "",
        "A scenario is a YAML mapping that describes one LAENet instance: the area, the UAV, the channel, "
        "the VLM, the objective and the users. Commands take a path or the name of a built-in scenario "
        "(`dist-i`, `dist-ii`, `multi-batch`, `random`, and the fleets `fleet-2`, `fleet-random`; their files are "
        "in `scenarios/`). Every field "
        "below has a default except the users' positions; a mistake ends with exit status 2 and one line "
        "naming the file, the field and the reason. Units are SI unless the table says otherwise "
        "(positions in metres, powers in watts, bandwidths in hertz, times in seconds).",
        "",
        "Contents: "
        + ", ".join(
            f"[{title}](#{title.replace('[', '').replace(']', '').replace(' ', '-')})" for title, _, _ in SECTIONS
        )
        + ", [layouts](#layouts-who-the-users-are), [channel presets](#channel-presets), "
        "[VLM profiles](#vlm-profiles), [a complete example](#a-complete-example).",
        "",
    ]
    for title, model, intro in SECTIONS:
        lines += [f"## {title}", "", intro, "", *field_table(model), ""]
    lines += [
        LAYOUTS,
        "## Channel presets",
        "",
        "Al-Hourani et al.'s fits at 2 GHz. The `paper` preset has no excess loss and equal path-loss "
        "exponents, so the LoS probability has no effect there; the others differ in both.",
        "",
        *_presets(),
        "",
        "## VLM profiles",
        "",
        "The built-in lookup tables (accuracy on TextVQA, decoding speed, raw 24-bit RGB payload); "
        "`vlm.profile` may also name a YAML or CSV file with the columns `side, accuracy, tokens_per_s, "
        "payload_bytes`, relative to the scenario file.",
        "",
        *_profiles(),
        "",
        "## A complete example",
        "",
        f"`examples/{EXAMPLE.name}` (solve it with `laenet solve examples/{EXAMPLE.name}`; the test suite loads it):",
        "",
        "```yaml",
        EXAMPLE.read_text().rstrip("\n"),
        "```",
        "",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    print(render(), end="")
