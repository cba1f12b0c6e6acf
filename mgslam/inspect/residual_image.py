"""``mgslam graph residuals``: one keyframe's patch residuals drawn on its image.

Every edge measured in the keyframe's image (its target) is an arrow from the patch's
reprojection at the final estimate to the flow target, coloured by the flow confidence.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from mgslam.inspect.graph import GraphSnapshot, note
from mgslam.inspect.plots import save_figure
from mgslam.inspect.rebuild import edge_residuals


def draw_residuals(snap: GraphSnapshot, frame: int, out: Path, scale: float = 1.0) -> int:
    """Write the residual picture of keyframe ``frame`` to ``out``; returns the edges drawn.

    ``scale`` lengthens the arrows (1: true length in pixels). A missing image is noted in one
    line on stderr and the arrows are drawn on a grey canvas.
    """
    snap.keyframe_row(frame)  # MgslamError when not a keyframe
    image, missing = snap.image(frame)
    if missing:
        note(f"{missing}; drawing on a grey canvas")
    res = edge_residuals(snap)
    rows = np.nonzero((snap.edge_target == frame) & res.valid)[0]
    fig = Figure(figsize=(snap.width / 60 + 1.5, snap.height / 60 + 0.6), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_axes((0.02, 0.03, 0.84, 0.9))
    ax.imshow(image, interpolation="nearest")
    own = snap.patch_rows(snap.patch_id[snap.patch_host == frame])
    ax.scatter(
        *snap.patch_centre[own].T, s=6, marker="+", color="white", lw=0.6, label="its patches"
    )
    loop = np.isin(snap.edge_batch[rows], np.nonzero(snap.batch_kind == "loop")[0])
    if len(rows):
        start = res.reprojection[rows]
        delta = snap.edge_flow[rows] - start
        arrows = ax.quiver(
            start[:, 0],
            start[:, 1],
            delta[:, 0] * scale,
            delta[:, 1] * scale,
            snap.edge_weight[rows],
            cmap="viridis",
            clim=(0.0, 1.0),
            angles="xy",
            scale_units="xy",
            scale=1.0,
            width=0.003,
            headwidth=4,
            headlength=4,
        )
        ax.scatter(*start.T, s=4, c=snap.edge_weight[rows], cmap="viridis", vmin=0, vmax=1)
        if loop.any():
            ax.scatter(
                *snap.edge_flow[rows[loop]].T,
                s=18,
                facecolors="none",
                edgecolors="tab:red",
                lw=0.8,
                label="loop edges",
            )
        bar = fig.add_axes((0.88, 0.1, 0.025, 0.75))
        fig.colorbar(arrows, cax=bar, label="confidence")
    ax.set_xlim(-0.5, snap.width - 0.5)
    ax.set_ylim(snap.height - 0.5, -0.5)
    ax.set_xticks([])
    ax.set_yticks([])
    norms = np.hypot(*res.residual[rows].T) if len(rows) else np.zeros(0)
    median = float(np.median(norms)) if len(norms) else 0.0
    hosts = len(np.unique(snap.edge_host[rows]))
    ax.set_title(
        f"keyframe {frame}: {len(rows)} edges from {hosts} hosts, median residual "
        f"{median:.2f} px" + (f", arrows x{scale:g}" if scale != 1 else ""),
        fontsize=9,
    )
    ax.legend(loc="lower right", fontsize=7, framealpha=0.6)
    save_figure(fig, Path(out))
    return len(rows)
