"""``mgslam graph plot``: sparsity pattern, per-batch error over time, trajectory with loops."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure

from mgslam.atomic import atomic_open
from mgslam.errors import MgslamError
from mgslam.eval.plot import AXIS_NAMES, top_view_axes
from mgslam.inspect.graph import BATCH_KINDS, GraphSnapshot
from mgslam.inspect.rebuild import edge_residuals

KIND_COLOURS = {"window": "tab:blue", "frozen": "0.55", "loop": "tab:red", "prior": "tab:green"}
PLOT_NAMES = ("sparsity.png", "batch_error.png", "trajectory.png")


def save_figure(fig: Figure, path: Path) -> None:
    """Write ``fig`` as PNG atomically; MgslamError naming the file if that fails."""
    try:
        with atomic_open(path, "wb") as handle:
            fig.savefig(handle, format="png")
    except OSError as exc:
        raise MgslamError(f"cannot write plot: {exc.strerror or exc}", path) from None


def _new_figure(width: float, height: float) -> Figure:
    fig = Figure(figsize=(width, height), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def variable_order(snap: GraphSnapshot) -> tuple[dict[int, int], np.ndarray, int]:
    """Scalar column of each pose (6 wide, frame order) and of each patch's inverse depth
    (grouped by host frame, after all poses); returns (pose start, depth column, size)."""
    pose_frames = sorted({int(f) for f in snap.frames} | {int(f) for f in snap.dropped_frames})
    pose_col = {f: 6 * i for i, f in enumerate(pose_frames)}
    start = 6 * len(pose_frames)
    order = np.lexsort((snap.patch_slot, snap.patch_host))
    depth_col = np.empty(len(snap.patch_id), dtype=np.int64)
    depth_col[order] = start + np.arange(len(order))
    return pose_col, depth_col, start + len(order)


def hessian_blocks(snap: GraphSnapshot) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, int]:
    """Non-zero blocks of the information matrix J^T J, in scalar rows and columns.

    Returns ``(rows, cols, extents, size, pose_size)``: the start row and column and the
    (height, width) of every non-zero block, the matrix size and the number of pose scalars.
    """
    pose_col, depth_col, size = variable_order(snap)
    blocks: list[tuple[int, int, int, int]] = []

    def pose_pair(fa: int, fb: int) -> None:
        for a, b in ((fa, fa), (fb, fb), (fa, fb), (fb, fa)):
            if a in pose_col and b in pose_col:
                blocks.append((pose_col[a], pose_col[b], 6, 6))

    a = snap.arrays
    for b in np.unique(snap.edge_batch):
        host, target = int(snap.batch_host[b]), int(snap.batch_target[b])
        pose_pair(host, target)
    prow = snap.patch_rows(snap.edge_patch)
    for col, host, target in zip(depth_col[prow], snap.edge_host, snap.edge_target, strict=True):
        blocks.append((col, col, 1, 1))
        for f in (int(host), int(target)):
            if f in pose_col:
                blocks.append((col, pose_col[f], 1, 6))
                blocks.append((pose_col[f], col, 6, 1))
    for f in a["prior_pose_frame"]:
        if int(f) in pose_col:
            blocks.append((pose_col[int(f)], pose_col[int(f)], 6, 6))
    for fa, fb in a["prior_distance_frames"].reshape(-1, 2):
        pose_pair(int(fa), int(fb))
    rows = {
        (int(h), int(s)): r
        for r, (h, s) in enumerate(zip(snap.patch_host, snap.patch_slot, strict=True))
    }
    for f, slot in zip(a["prior_depth_frame"], a["prior_depth_slot"], strict=True):
        r = rows.get((int(f), int(slot)))
        if r is not None:
            blocks.append((depth_col[r], depth_col[r], 1, 1))
    arr = np.array(blocks, dtype=np.int64).reshape(-1, 4)
    return arr[:, 0], arr[:, 1], arr[:, 2:], size, 6 * len(pose_col)


def plot_sparsity(snap: GraphSnapshot, path: Path, bins: int = 600) -> None:
    """The information matrix's non-zero pattern (binned to ``bins`` pixels) and its pose block."""
    r, c, extent, size, n_pose = hessian_blocks(snap)
    fig = _new_figure(13.0, 6.4)
    full, poses = fig.subplots(1, 2, width_ratios=(1.0, 1.0))
    scale = min(1.0, bins / max(size, 1))
    grid = np.zeros((max(1, int(np.ceil(size * scale))),) * 2, dtype=bool)
    for (i, j), (h, w) in zip(zip(r, c, strict=True), extent, strict=True):
        grid[
            int(i * scale) : int(np.ceil((i + h) * scale)),
            int(j * scale) : int(np.ceil((j + w) * scale)),
        ] = True
    full.imshow(~grid, cmap="gray", interpolation="nearest", extent=(0, size, size, 0))
    full.axhline(n_pose, color="tab:red", lw=0.6)
    full.axvline(n_pose, color="tab:red", lw=0.6)
    full.set_title(
        f"information matrix J^T J: {size} scalars ({n_pose} pose, {size - n_pose} inverse depth), "
        f"{np.mean(grid):.1%} of bins filled",
        fontsize=9,
    )
    full.set_xlabel("variable (poses | inverse depths by host frame)")
    pose_grid = np.zeros((max(n_pose, 6), max(n_pose, 6)))
    loop_pairs = set()
    for b in np.nonzero(snap.batch_kind == "loop")[0]:
        loop_pairs.add((int(snap.batch_host[b]), int(snap.batch_target[b])))
    pose_col, _, _ = variable_order(snap)
    for (i, j), (h, w) in zip(zip(r, c, strict=True), extent, strict=True):
        if i < n_pose and j < n_pose:
            pose_grid[i : i + h, j : j + w] = 1.0
    for fa, fb in loop_pairs:
        if fa in pose_col and fb in pose_col:
            for i, j in ((pose_col[fa], pose_col[fb]), (pose_col[fb], pose_col[fa])):
                pose_grid[i : i + 6, j : j + 6] = 2.0
    cmap = _pose_cmap()
    poses.imshow(pose_grid, cmap=cmap, vmin=0, vmax=2, interpolation="nearest")
    frames = sorted(pose_col, key=pose_col.get)
    step = max(1, len(frames) // 12)
    ticks = [pose_col[f] + 3 for f in frames[::step]]
    poses.set_xticks(ticks, [str(f) for f in frames[::step]], fontsize=7)
    poses.set_yticks(ticks, [str(f) for f in frames[::step]], fontsize=7)
    poses.set_title(f"pose block ({len(frames)} poses; loop blocks red)", fontsize=9)
    poses.set_xlabel("frame")
    save_figure(fig, path)


def _pose_cmap():
    from matplotlib.colors import ListedColormap

    return ListedColormap(["white", "black", "tab:red"])


def plot_batch_errors(snap: GraphSnapshot, path: Path) -> None:
    """Chi-square per edge of every pair batch against its target keyframe's time, by kind."""
    res = edge_residuals(snap)
    stamp = dict(zip(snap.frames.tolist(), snap.timestamps.tolist(), strict=True))
    dropped = snap.arrays["dropped_timestamp"].tolist()
    stamp.update(zip(snap.dropped_frames.tolist(), dropped, strict=True))
    fig = _new_figure(11.0, 6.0)
    top, bottom = fig.subplots(2, 1, sharex=True, height_ratios=(2.0, 1.0))
    counts = np.bincount(snap.edge_batch, minlength=snap.num_batches)
    sums = np.bincount(snap.edge_batch, weights=res.chi2, minlength=snap.num_batches)
    t0 = float(np.nanmin(snap.timestamps)) if len(snap.timestamps) else 0.0
    for kind in BATCH_KINDS[:3]:
        sel = np.nonzero((snap.batch_kind == kind) & (counts > 0))[0]
        if len(sel) == 0:
            continue
        t = np.array([stamp.get(int(snap.batch_target[b]), np.nan) for b in sel]) - t0
        top.scatter(
            t,
            sums[sel] / counts[sel],
            s=10 + 2 * np.sqrt(counts[sel]),
            color=KIND_COLOURS[kind],
            alpha=0.7,
            label=f"{kind} ({len(sel)} batches)",
            edgecolors="none",
        )
    top.set_yscale("symlog", linthresh=1e-2)
    top.set_ylabel("chi2 per edge (batch mean)")
    top.grid(True, lw=0.3)
    top.legend(loc="upper left", fontsize=8)
    top.set_title(
        f"per-batch weighted error at the final estimate: "
        f"total chi2 {2 * snap.batch_error.sum():.4g} "
        f"over {snap.num_edges} edges",
        fontsize=10,
    )
    # total chi2 per target keyframe, stacked by kind
    targets = sorted(set(snap.batch_target[counts > 0].tolist()))
    x = np.array([stamp.get(f, np.nan) for f in targets]) - t0
    base = np.zeros(len(targets))
    width = 0.8 * (np.nanmin(np.diff(x)) if len(x) > 1 else 1.0)
    for kind in BATCH_KINDS[:3]:
        height = np.array(
            [sums[(snap.batch_target == f) & (snap.batch_kind == kind)].sum() for f in targets]
        )
        if height.any():
            bottom.bar(x, height, width, bottom=base, color=KIND_COLOURS[kind], label=kind)
            base += height
    bottom.set_ylabel("chi2 per target frame")
    bottom.set_xlabel("time of the batch's target keyframe [s]")
    bottom.grid(True, lw=0.3)
    save_figure(fig, path)


def plot_trajectory(snap: GraphSnapshot, path: Path, max_points: int = 20000) -> None:
    """Top view of the keyframes, the batches between them (loops red) and the patch points."""
    if len(snap.frames) == 0:
        raise MgslamError("nothing to plot: the snapshot has no keyframes", snap.path)
    xyz = snap.poses[:, :3, 3]
    a, b = top_view_axes(xyz)
    fig = _new_figure(9.0, 8.0)
    ax = fig.subplots()
    points = snap.world_points(snap.observed_patches())
    points = points[np.isfinite(points).all(axis=1)][:, [a, b]]
    # the view: the keyframes and the central half of the points, with a margin
    lo, hi = xyz[:, [a, b]].min(axis=0), xyz[:, [a, b]].max(axis=0)
    if len(points):
        lo = np.minimum(lo, np.percentile(points, 25, axis=0))
        hi = np.maximum(hi, np.percentile(points, 75, axis=0))
    pad = 0.15 * max(float(np.max(hi - lo)), 1e-3)
    lo, hi = lo - pad, hi + pad
    if len(points):
        points = points[np.all((points >= lo) & (points <= hi), axis=1)]
        points = points[:: max(1, len(points) // max_points)]
        ax.scatter(
            points[:, 0], points[:, 1], s=1, color="0.7", label=f"{len(points)} patch points"
        )
    counts = np.bincount(snap.edge_batch, minlength=snap.num_batches)
    for kind, width in (("frozen", 0.4), ("window", 0.4), ("loop", 2.0)):
        segs = []
        for bi in np.nonzero((snap.batch_kind == kind) & (counts > 0))[0]:
            h, t = int(snap.batch_host[bi]), int(snap.batch_target[bi])
            if snap.has_pose(h) and snap.has_pose(t):
                p, q = snap.pose(h)[:3, 3], snap.pose(t)[:3, 3]
                segs.append([(p[a], p[b]), (q[a], q[b])])
        if segs:
            ax.add_collection(
                LineCollection(
                    segs,
                    colors=KIND_COLOURS[kind],
                    linewidths=width,
                    label=f"{kind} batches ({len(segs)})",
                    zorder=3 if kind == "loop" else 2,
                )
            )
    ax.plot(xyz[:, a], xyz[:, b], "-o", color="black", lw=1.0, ms=2.5, label="keyframes", zorder=4)
    ax.plot(xyz[0, a], xyz[0, b], "s", color="tab:green", ms=7, label="first keyframe", zorder=5)
    ax.set_xlabel(f"{AXIS_NAMES[a]} [m]")
    ax.set_ylabel(f"{AXIS_NAMES[b]} [m]")
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal", adjustable="box")
    ax.grid(True, lw=0.3)
    ax.legend(loc="best", fontsize=8)
    loops = int(np.sum((snap.batch_kind == "loop") & (counts > 0)))
    ax.set_title(f"{len(snap.frames)} keyframes, {loops} loop batches (top view)", fontsize=10)
    save_figure(fig, path)


def write_plots(snap: GraphSnapshot, out_dir: Path) -> list[Path]:
    """All three plots into ``out_dir``; returns their paths."""
    out_dir = Path(out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise MgslamError(
            f"cannot create the output folder: {exc.strerror or exc}", out_dir
        ) from None
    paths = [out_dir / name for name in PLOT_NAMES]
    plot_sparsity(snap, paths[0])
    plot_batch_errors(snap, paths[1])
    plot_trajectory(snap, paths[2])
    return paths
