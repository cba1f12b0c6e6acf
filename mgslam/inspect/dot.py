"""``mgslam graph dot``: the pose-level factor graph in Graphviz DOT.

Keyframes are nodes; every pair batch (host -> target) is an edge labelled with its patch-edge
count and mean confidence. Loop batches are drawn red and bold, frozen ones grey, window ones
blue; frames with a pose prior (the gauge) are drawn double.
"""

from __future__ import annotations

import numpy as np

from mgslam.errors import MgslamError
from mgslam.inspect.graph import GraphSnapshot, describe_frames

STYLE = {
    "window": 'color="#1f77b4"',
    "frozen": 'color="#999999"',
    "loop": 'color="#d62728", penwidth=2.5, style=bold, fontcolor="#d62728", constraint=false',
}


def parse_frames(text: str) -> tuple[int | None, int | None]:
    """``A:B`` (either side may be empty) as inclusive frame bounds; ValueError if malformed."""
    if ":" not in text:
        raise ValueError(f"expected A:B, got {text!r}")
    lo, hi = text.split(":", 1)
    first = int(lo) if lo.strip() else None
    last = int(hi) if hi.strip() else None
    if first is not None and last is not None and last < first:
        raise ValueError(f"empty range {text!r}")
    return first, last


def graph_dot(snap: GraphSnapshot, first: int | None = None, last: int | None = None) -> str:
    """DOT text of the keyframes in ``[first, last]`` and the batches between them."""
    frames = snap.frames
    keep = np.ones(len(frames), dtype=bool)
    if first is not None:
        keep &= frames >= first
    if last is not None:
        keep &= frames <= last
    if not keep.any():
        raise MgslamError(
            f"no keyframes in frames {'' if first is None else first}:"
            f"{'' if last is None else last} (keyframes: {describe_frames(frames)})",
            snap.path,
        )
    shown = {int(f) for f in frames[keep]}
    prior_frames = {int(f) for f in snap.arrays["prior_pose_frame"]}
    lines = [
        "digraph mgslam {",
        '  graph [rankdir=LR, fontname="Helvetica", fontsize=10, labelloc=t, '
        f'label="{len(shown)} keyframes; edges: patch edges | mean confidence; '
        'blue window, grey frozen, red loop"];',
        '  node [shape=circle, fontname="Helvetica", fontsize=9, width=0.5, fixedsize=false];',
        '  edge [fontname="Helvetica", fontsize=8, arrowsize=0.6];',
    ]
    for row in np.nonzero(keep)[0]:
        f = int(frames[row])
        stamp = snap.timestamps[row]
        patches = int(np.sum(snap.patch_host == f))
        shape = ", shape=doublecircle" if f in prior_frames else ""
        label = f"{f}\\n{stamp:.2f} s\\n{patches} p" if np.isfinite(stamp) else f"{f}"
        lines.append(f'  f{f} [label="{label}"{shape}];')
    counts = np.bincount(snap.edge_batch, minlength=snap.num_batches)
    for b in range(snap.num_batches):
        kind = str(snap.batch_kind[b])
        host, target = int(snap.batch_host[b]), int(snap.batch_target[b])
        if kind == "prior" or host not in shown or target not in shown or counts[b] == 0:
            continue
        conf = float(snap.edge_weight[snap.edge_batch == b].mean())
        lines.append(
            f'  f{host} -> f{target} [label="{counts[b]} | {conf:.2f}", '
            f'tooltip="{snap.batch_name[b]}", {STYLE.get(kind, "")}];'
        )
    lines.append("}")
    return "\n".join(lines) + "\n"
