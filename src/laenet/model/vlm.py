"""VLM profiles: accuracy, decoding speed and payload per input resolution (eqs. 7, 16-17,
docs/model.md#24-vlm-inference-iii-d).

A profile is a lookup table over the supported resolutions ``R^res = {r^(1), ..., r^(J)}``, sorted by
side.  The built-in ``llava-hr-paper`` is the table the paper prints (§VII-B); ``llava-hr-table1`` uses the
LLaVA-HR paper's 23.5 tokens/s at 768 px.  User tables come from YAML or CSV with the columns ``side,
accuracy, tokens_per_s, payload_bytes`` and need not be monotone.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from laenet.errors import LaenetError, did_you_mean
from laenet.files import parse_yaml, read_text_file

BYTES_PER_PIXEL = 3  # raw 24-bit RGB (docs/model.md#24-vlm-inference-iii-d)


@dataclass(frozen=True)
class VLMProfile:
    """Lookup tables of one VLM, arrays of shape (J,) sorted by resolution side."""

    name: str
    side: np.ndarray
    accuracy: np.ndarray
    tokens_per_s: np.ndarray
    payload_bytes: np.ndarray

    @property
    def num_resolutions(self) -> int:
        return int(self.side.shape[0])

    def processing_time(self, output_tokens: float) -> np.ndarray:
        """Eq. 17: ``T_proc(r) = E[|A_pred|] / v(r)`` in seconds for every resolution, shape (J,), with
        ``output_tokens`` E[|A_pred|] (tokens) and the table's speeds v(r) (tokens/s)."""
        return output_tokens / self.tokens_per_s

    def compressed(self, ratio: float) -> VLMProfile:
        """The profile with every image sent ``ratio`` (>= 1) times smaller than its table payload (1: itself)."""
        return self if ratio == 1 else replace(self, payload_bytes=self.payload_bytes / ratio)

    def payload_bits(self, queries: np.ndarray) -> np.ndarray:
        """Eq. 7: ``D_n(r) = 8 * payload_bytes(r) * M_n`` in bits, shape (..., J), for numbers of queries ``queries``
        M_n (a count) of any shape (...), e.g. (N,) or (episodes, N)."""
        return 8.0 * np.asarray(queries, dtype=np.float64)[..., None] * self.payload_bytes

    def feasible(self, min_accuracy: np.ndarray) -> np.ndarray:
        """C1: mask (..., J) of the resolutions whose accuracy meets each user's ``A_n^min`` (``min_accuracy``, a
        fraction in [0, 1], any shape (...))."""
        return self.accuracy >= np.asarray(min_accuracy, dtype=np.float64)[..., None] - 1e-12


def _paper_table(speed_768: float, name: str) -> VLMProfile:
    side = np.array([384, 768, 1024, 1536], dtype=np.float64)
    return VLMProfile(
        name=name,
        side=side,
        accuracy=np.array([0.5963, 0.6436, 0.6711, 0.6796]),
        tokens_per_s=np.array([23.8, speed_768, 19.7, 12.6]),
        payload_bytes=BYTES_PER_PIXEL * side**2,
    )


BUILTIN_PROFILES = {
    "llava-hr-paper": _paper_table(19.9, "llava-hr-paper"),
    "llava-hr-table1": _paper_table(23.5, "llava-hr-table1"),
}

_COLUMNS = ("side", "accuracy", "tokens_per_s", "payload_bytes")
MAX_RESOLUTIONS = 1000


def _rows_from_file(path: Path) -> list[dict[str, object]]:
    text = read_text_file(path)
    if path.suffix == ".csv":
        try:
            return list(csv.DictReader(io.StringIO(text)))
        except csv.Error as exc:
            raise ValueError(f"malformed CSV ({exc})") from None
    data = parse_yaml(text, str(path))
    if isinstance(data, dict):
        data = data.get("resolutions")
    if not isinstance(data, list):
        raise ValueError("expected a list of rows (or a mapping with 'resolutions: [...]')")
    return data


def _row_problems(i: int, row: object) -> list[str]:
    """What is wrong with row ``i`` of a table, one entry per problem."""
    if not isinstance(row, dict):
        return [f"row {i} is not a mapping"]
    problems = [f"row {i} lacks {c}" for c in _COLUMNS if c not in row]
    problems += [f"row {i}: unknown column '{c}'{did_you_mean(str(c), _COLUMNS)}" for c in row if c not in _COLUMNS]
    for c in _COLUMNS:
        if c not in row:
            continue
        try:
            value = float(row[c])
        except (TypeError, ValueError):
            problems.append(f"row {i}: {c} = {row[c]!r} is not a number")
            continue
        if not math.isfinite(value):
            problems.append(f"row {i}: {c} = {row[c]!r} is not a finite number")
        elif c == "accuracy" and not 0 <= value <= 1:
            problems.append(f"row {i}: accuracy = {value:g} must lie in [0, 1]")
        elif c != "accuracy" and value <= 0:
            problems.append(f"row {i}: {c} = {value:g} must be positive")
    return problems


def profile_from_rows(rows: list[dict[str, object]], name: str) -> VLMProfile:
    """Build a profile from rows with the keys ``side, accuracy, tokens_per_s, payload_bytes``; a ValueError
    lists every problem, one per line."""
    if not rows:
        raise ValueError("the table has no rows")
    if len(rows) > MAX_RESOLUTIONS:
        raise ValueError(f"the table has {len(rows)} rows, at most {MAX_RESOLUTIONS} are supported")
    problems = [problem for i, row in enumerate(rows) for problem in _row_problems(i, row)]
    if problems:
        raise ValueError("\n".join(problems))
    arr = {c: np.array([float(row[c]) for row in rows]) for c in _COLUMNS}  # type: ignore[arg-type]
    if len(set(arr["side"].tolist())) != len(arr["side"]):
        raise ValueError("each side may appear only once")
    order = np.argsort(arr["side"])
    return VLMProfile(name=name, **{c: arr[c][order] for c in _COLUMNS})


def load_profile(spec: str) -> VLMProfile:
    """A built-in profile by name or a user table from a YAML/CSV file.

    Raises :class:`laenet.errors.LaenetError` with the reasons (one line each) when the table cannot be used.
    """
    if spec in BUILTIN_PROFILES:
        return BUILTIN_PROFILES[spec]
    path = Path(spec)
    if not path.is_file():
        raise LaenetError(
            f"'{spec}' is neither a built-in profile ({', '.join(BUILTIN_PROFILES)}) nor a file"
            f"{did_you_mean(spec, BUILTIN_PROFILES)}"
        )
    try:
        return profile_from_rows(_rows_from_file(path), name=path.stem)
    except ValueError as exc:
        raise LaenetError("\n".join(f"{path}: {line}" for line in str(exc).splitlines())) from None
