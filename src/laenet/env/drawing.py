"""Drawing the user layout and UAV paths in the top view (metres)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from matplotlib.patches import Rectangle

from laenet.model.scenario import Area, User

HIGH_DEMAND_COLOR = "#d62728"
LOW_DEMAND_COLOR = "#1f77b4"
START_COLOR = "#2ca02c"
MARGIN = 0.05  # share of the area's side shown beyond each edge, so that paths along an edge are not clipped


def draw_layout(
    ax: Any,
    users: Sequence[User],
    area: Area,
    start: Sequence[float],
    marker_color: str | None = None,
    label: str | None = None,
) -> None:
    """Users (stars: high demand, M_n > 1; triangles: low demand), the start, the area, axes in metres."""
    for high in (True, False):
        chosen = [u for u in users if (u.queries > 1) == high]
        if not chosen:
            continue
        xy = np.array([u.position[:2] for u in chosen])
        ax.scatter(
            xy[:, 0],
            xy[:, 1],
            marker="*" if high else "^",
            s=90 if high else 40,
            zorder=5,
            color=marker_color or (HIGH_DEMAND_COLOR if high else LOW_DEMAND_COLOR),
            edgecolor="k",
            lw=0.4,
            label=label if label is not None else ("high-demand user" if high else "low-demand user"),
        )
        label = "_nolegend_" if label is not None else None
    ax.scatter(
        [start[0]],
        [start[1]],
        marker="o",
        s=40,
        color=START_COLOR,
        edgecolor="k",
        lw=0.4,
        zorder=6,
        label="start",
        clip_on=False,
    )
    pad = MARGIN * area.size
    ax.add_patch(
        Rectangle(
            (area.x[0], area.y[0]),
            area.x[1] - area.x[0],
            area.y[1] - area.y[0],
            fill=False,
            lw=0.6,
            ls=":",
            color="0.4",
            zorder=1,
        )
    )
    ax.set_xlim(area.x[0] - pad, area.x[1] + pad)
    ax.set_ylim(area.y[0] - pad, area.y[1] + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(alpha=0.3)


def legend_below(ax: Any, ncol: int = 3) -> None:
    """One entry per label, under the axes, so that the legend covers neither paths nor users."""
    handles, labels = ax.get_legend_handles_labels()
    unique = dict(zip(labels, handles))
    ax.legend(
        unique.values(),
        unique.keys(),
        loc="upper center",
        bbox_to_anchor=(0.5, -0.16),
        ncol=ncol,
        fontsize=6,
        frameon=False,
        handletextpad=0.3,
        columnspacing=0.8,
    )


def draw_path(ax: Any, trajectory: np.ndarray, label: str, color: str, dashed: bool = False) -> None:
    """The horizontal path ``(slots + 1, 3)`` with a dot on every slot's position."""
    ax.plot(
        trajectory[:, 0],
        trajectory[:, 1],
        ls="--" if dashed else "-",
        marker=".",
        ms=2.5,
        color=color,
        label=label,
        lw=1.0,
    )
