"""VLM profiles: accuracy, decoding speed and payload per input resolution (eqs. 13-15,
docs/model.md#24-vlm-inference-iii-d).

A profile is a lookup table over the supported resolutions ``R^res = {r^(1), ..., r^(J)}``, sorted by
side.  The built-in ``llava-hr-paper`` is the table the paper prints (§VII-B); ``llava-hr-table1`` uses the
LLaVA-HR paper's 23.5 tokens/s at 768 px.  User tables come from YAML or CSV with the columns ``side,
accuracy, tokens_per_s, payload_bytes`` and need not be monotone.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from laenet.errors import LaenetError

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
        """Eq. 15: ``T_proc(r) = E[|A_pred|] / v(r)`` for every resolution, seconds, shape (J,)."""
        return output_tokens / self.tokens_per_s

    def payload_bits(self, queries: np.ndarray) -> np.ndarray:
        """Eq. 8: ``D_n(r) = 8 * payload_bytes(r) * M_n`` bits, shape (N, J) for queries of shape (N,)."""
        return 8.0 * np.asarray(queries, dtype=np.float64)[:, None] * self.payload_bytes[None, :]

    def feasible(self, min_accuracy: np.ndarray) -> np.ndarray:
        """C1: mask (N, J) of the resolutions whose accuracy meets each user's ``A_n^min``."""
        return self.accuracy[None, :] >= np.asarray(min_accuracy, dtype=np.float64)[:, None] - 1e-12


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


def _rows_from_file(path: Path) -> list[dict[str, object]]:
    if path.suffix == ".csv":
        with path.open(newline="") as fh:
            return list(csv.DictReader(fh))
    data = yaml.safe_load(path.read_text())
    if isinstance(data, dict):
        data = data.get("resolutions")
    if not isinstance(data, list):
        raise ValueError("expected a list of rows (or a mapping with 'resolutions: [...]')")
    return data


def profile_from_rows(rows: list[dict[str, object]], name: str) -> VLMProfile:
    """Build a profile from rows with the keys ``side, accuracy, tokens_per_s, payload_bytes``."""
    if not rows:
        raise ValueError("the table has no rows")
    table: dict[str, list[float]] = {c: [] for c in _COLUMNS}
    for i, row in enumerate(rows):
        if not isinstance(row, dict):
            raise ValueError(f"row {i} is not a mapping")
        missing = [c for c in _COLUMNS if c not in row]
        if missing:
            raise ValueError(f"row {i} lacks {', '.join(missing)}")
        unknown = sorted(set(row) - set(_COLUMNS))
        if unknown:
            raise ValueError(f"row {i} has unknown column(s) {', '.join(unknown)}")
        for c in _COLUMNS:
            try:
                table[c].append(float(row[c]))  # type: ignore[arg-type]
            except (TypeError, ValueError):
                raise ValueError(f"row {i}: {c} = {row[c]!r} is not a number") from None
    arr = {c: np.array(v) for c, v in table.items()}
    if np.any(arr["side"] <= 0) or np.any(arr["tokens_per_s"] <= 0) or np.any(arr["payload_bytes"] <= 0):
        raise ValueError("side, tokens_per_s and payload_bytes must be positive")
    if np.any((arr["accuracy"] < 0) | (arr["accuracy"] > 1)):
        raise ValueError("accuracy must lie in [0, 1]")
    if len(set(arr["side"].tolist())) != len(arr["side"]):
        raise ValueError("each side may appear only once")
    order = np.argsort(arr["side"])
    return VLMProfile(name=name, **{c: arr[c][order] for c in _COLUMNS})


def load_profile(spec: str) -> VLMProfile:
    """A built-in profile by name or a user table from a YAML/CSV file.

    Raises :class:`laenet.scenario.LaenetError` with the reason when the table cannot be used.
    """
    if spec in BUILTIN_PROFILES:
        return BUILTIN_PROFILES[spec]
    path = Path(spec)
    if not path.is_file():
        raise LaenetError(f"'{spec}' is neither a built-in profile ({', '.join(BUILTIN_PROFILES)}) nor a file")
    try:
        return profile_from_rows(_rows_from_file(path), name=path.stem)
    except (ValueError, yaml.YAMLError, csv.Error) as exc:
        raise LaenetError(f"{path}: {exc}") from None
