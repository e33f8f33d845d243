"""Drawing the user layout and UAV paths in the top view (metres)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from laenet.scenario import Area, User

HIGH_DEMAND_COLOR = "#d62728"
LOW_DEMAND_COLOR = "#1f77b4"


def draw_layout(ax: Any, users: Sequence[User], area: Area, start: Sequence[float],
                marker_color: str | None = None, label: str | None = None) -> None:
    """Users (stars: high demand, M_n > 1; triangles: low demand), the start, the area, axes in metres."""
    for high in (True, False):
        chosen = [u for u in users if (u.queries > 1) == high]
        if not chosen:
            continue
        xy = np.array([u.position[:2] for u in chosen])
        ax.scatter(xy[:, 0], xy[:, 1], marker="*" if high else "^", s=90 if high else 40, zorder=5,
                   color=marker_color or (HIGH_DEMAND_COLOR if high else LOW_DEMAND_COLOR), edgecolor="k", lw=0.4,
                   label=label if label is not None else ("high-demand user" if high else "low-demand user"))
        label = "_nolegend_" if label is not None else None
    ax.scatter([start[0]], [start[1]], marker="o", s=40, color="#2ca02c", edgecolor="k", lw=0.4, zorder=6,
               label="start")
    ax.set_xlim(*area.x)
    ax.set_ylim(*area.y)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(alpha=0.3)


def draw_path(ax: Any, trajectory: np.ndarray, label: str, color: str, dashed: bool = False) -> None:
    """The horizontal path ``(slots + 1, 3)`` with a dot on every slot's position."""
    ax.plot(trajectory[:, 0], trajectory[:, 1], ls="--" if dashed else "-", marker=".", ms=2.5, color=color,
            label=label, lw=1.0)
