"""Contact sheet: frames of a few episodes with their ground-truth markers, to look at the data.

Each row is one episode (its task and instruction above it), each column a frame spread evenly over
the episode. Markers: every object centre (a ring in the object's colour, its name on the first
column), the target object (a larger red square), the end effector (a yellow cross). Frames are
shown upright with pixel centres at integer coordinates, the convention of the readers.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from predroute.data.schema import Episode
from predroute.io import save_figure

_OBJECT_COLOURS = ("#00e5ff", "#76ff03", "#ff9100", "#e040fb", "#ffffff", "#1de9b6", "#ffea00", "#2979ff")


def frame_indices(length: int, n: int) -> np.ndarray:
    """n frame indices spread evenly over [0, length - 1] (first and last included)."""
    return np.unique(np.linspace(0, length - 1, num=min(n, length)).round().astype(int))


def contact_sheet(episodes: Sequence[Episode], out: str | os.PathLike, frames: int = 6,
                  titles: Sequence[str] | None = None) -> Path:
    """Write a PNG contact sheet of `episodes` (rows) x `frames` (columns) with gt markers; atomic."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    out = Path(out)
    rows = max(len(episodes), 1)
    fig = Figure(figsize=(1.9 * frames, 2.1 * rows), dpi=110)
    FigureCanvasAgg(fig)
    axes = fig.subplots(rows, frames, squeeze=False)
    for r, ep in enumerate(episodes):
        ts = frame_indices(len(ep), frames)
        for c, ax in enumerate(axes[r]):
            ax.set_axis_off()
            if c >= len(ts):
                continue
            _draw_frame(ax, ep, int(ts[c]), names=c == 0)
        title = titles[r] if titles is not None else f"task {ep.task_id}: {ep.instruction}"
        axes[r][0].set_title(title[:90] + ("" if ep.gt is not None else "   [no ground truth]"), loc="left",
                             fontsize=7, x=0.0)
    fig.tight_layout(pad=0.4, h_pad=0.8, w_pad=0.2)
    save_figure(fig, out, dpi=fig.dpi)
    return out


def _draw_frame(ax, ep: Episode, t: int, names: bool) -> None:
    ax.imshow(ep.agentview[t], interpolation="nearest")  # pixel (r, c) centred at x=c, y=r
    ax.text(1, 1, f"t={t}", color="white", fontsize=6, va="top", ha="left",
            bbox=dict(facecolor="black", alpha=0.5, pad=1, linewidth=0))
    gt = ep.gt
    if gt is None:
        return
    H, W = ep.agentview.shape[1:3]
    for k, (row, col) in enumerate(gt.object_centers_px[t]):
        if gt.visible is not None and not gt.visible[t, k]:
            continue
        colour = _OBJECT_COLOURS[k % len(_OBJECT_COLOURS)]
        if k == gt.target_index:
            ax.scatter([col], [row], s=70, marker="s", facecolors="none", edgecolors="red", linewidths=1.4)
        ax.scatter([col], [row], s=22, marker="o", facecolors="none", edgecolors=colour, linewidths=1.0)
        if names:
            ax.text(col + 2, row - 2, gt.object_names[k], color=colour, fontsize=5)
    er, ec = gt.eef_px[t]
    ax.scatter([ec], [er], s=40, marker="x", color="yellow", linewidths=1.3)
    ax.set_xlim(-0.5, W - 0.5)
    ax.set_ylim(H - 0.5, -0.5)  # markers outside the frame must not stretch the image
