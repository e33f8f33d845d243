"""Pydantic's validation errors as one line each, ``field.path: reason``, in laenet's words (the scenario
files' messages, docs/mdp.md#input-validation)."""

from __future__ import annotations

import typing
from typing import Any

from pydantic import BaseModel

from laenet.errors import did_you_mean


def _format_loc(loc: tuple[object, ...]) -> str:
    parts: list[str] = []
    for item in loc:
        if isinstance(item, int):
            parts.append(f"[{item}]")
        else:
            parts.append(("." if parts else "") + str(item))
    return "".join(parts) or "(top level)"


def _inner_model(annotation: object) -> type[BaseModel] | None:
    """The model class inside an annotation such as ``tuple[User, ...] | None``."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    for arg in typing.get_args(annotation):
        model = _inner_model(arg)
        if model is not None:
            return model
    return None


def _fields_at(root: type[BaseModel], loc: tuple[object, ...]) -> list[str]:
    """The valid field names of the mapping at ``loc`` of ``root`` (list indices skipped), for "did you mean"."""
    model: type[BaseModel] | None = root
    for item in loc:
        if isinstance(item, int):
            continue
        field = model.model_fields.get(str(item)) if model is not None else None
        model = _inner_model(field.annotation) if field is not None else None
        if model is None:
            return []
    return list(model.model_fields) if model is not None else []


def describe_error(error: Any, root: type[BaseModel]) -> str:
    """One pydantic error of validating ``root`` as ``field.path: reason`` (an unknown field with a "did you
    mean" among the fields allowed there)."""
    loc = tuple(x for x in error["loc"] if not (isinstance(x, str) and x.startswith("function-after")))
    if error["type"] == "extra_forbidden":
        key, parent = (str(loc[-1]), loc[:-1]) if loc else ("?", ())
        where = f"{_format_loc(parent)}: " if parent else ""
        return f"{where}unknown field '{key}'{did_you_mean(key, _fields_at(root, parent))}"
    msg = str(error["msg"]).removeprefix("Value error, ")
    value = error.get("input")
    if (
        isinstance(value, (bool, int, float, str))
        and error["type"] not in ("value_error", "assertion_error")
        and len(repr(value)) <= 40
    ):
        msg = f"{msg}, got {value!r}"
    return f"{_format_loc(loc)}: {msg}" if loc else msg
