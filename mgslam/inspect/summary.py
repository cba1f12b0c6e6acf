"""``mgslam graph summary``: variables, factors per kind and batch, errors, confidences, iSAM2."""

from __future__ import annotations

from typing import Any

import numpy as np

from mgslam.inspect.graph import BATCH_KINDS, GraphSnapshot
from mgslam.inspect.rebuild import edge_residuals


def _quantiles(x: np.ndarray) -> dict[str, float]:
    if len(x) == 0:
        return {"count": 0}
    q = np.quantile(x, [0.0, 0.1, 0.5, 0.9, 1.0])
    return {
        "count": int(len(x)),
        "mean": float(np.mean(x)),
        "min": float(q[0]),
        "p10": float(q[1]),
        "median": float(q[2]),
        "p90": float(q[3]),
        "max": float(q[4]),
    }


def _prior_kind(name: str) -> str:
    """Which tracker prior a batch name stands for."""
    if name.startswith("gauge"):
        return "gauge"
    if name.startswith("anchor"):
        return "anchor"
    if name.startswith("p") and name[1:].isdigit():
        return "depth"
    return "other"


def _by_kind(
    snap: GraphSnapshot, chi2: np.ndarray, edges_per_batch: np.ndarray
) -> tuple[dict[str, Any], dict[str, Any]]:
    """Batches, factors, edges and chi-square per batch kind, and per kind of prior."""
    kinds: dict[str, Any] = {}
    for kind in BATCH_KINDS:
        sel = snap.batch_kind == kind
        n_edges = int(edges_per_batch[sel].sum())
        kinds[kind] = {
            "batches": int(sel.sum()),
            "factors": int(snap.batch_factors[sel].sum()),
            "edges": n_edges,
            "chi2": float(chi2[sel].sum()),
            "chi2_per_edge": float(chi2[sel].sum() / n_edges) if n_edges else None,
        }
    priors: dict[str, Any] = {}
    for b in np.nonzero(snap.batch_kind == "prior")[0]:
        entry = priors.setdefault(
            _prior_kind(snap.batch_name[b]), {"batches": 0, "factors": 0, "chi2": 0.0}
        )
        entry["batches"] += 1
        entry["factors"] += int(snap.batch_factors[b])
        entry["chi2"] += float(chi2[b])
    return kinds, priors


def graph_summary(snap: GraphSnapshot, worst: int = 8) -> dict[str, Any]:
    """Everything ``graph summary`` prints, as plain data (errors in chi-square: 2 x gtsam's)."""
    a = snap.arrays
    chi2 = 2.0 * snap.batch_error
    edges_per_batch = np.bincount(snap.edge_batch, minlength=snap.num_batches)
    kinds, priors = _by_kind(snap, chi2, edges_per_batch)
    residuals = edge_residuals(snap)
    order = np.argsort(-chi2, kind="stable")
    worst_batches = [
        {
            "name": snap.batch_name[b],
            "kind": str(snap.batch_kind[b]),
            "edges": int(edges_per_batch[b]),
            "chi2": float(chi2[b]),
        }
        for b in order[:worst]
    ]
    weights = snap.edge_weight
    hist_max = max(1.0, float(weights.max())) if len(weights) else 1.0
    counts, edges = np.histogram(weights, bins=10, range=(0.0, hist_max))
    seconds = np.asarray(a["update_seconds"], dtype=np.float64)
    observed = snap.observed_patches()
    return {
        "snapshot": str(snap.path) if snap.path else None,
        "solver": snap.solver,
        "variables": {
            "poses": len(snap.frames) + len(snap.dropped_frames),
            "keyframe_poses": len(snap.frames),
            "dropped_anchored_poses": len(snap.dropped_frames),
            "inverse_depths": len(snap.patch_id),
            "inverse_depths_of_keyframes": int(snap.patch_alive.sum()),
            "inverse_depths_observed": len(observed),
            "depth_vectors": int(len(np.unique(snap.patch_host))),
        },
        "factors": {
            "batches": snap.num_batches,
            "factors": int(snap.batch_factors.sum()),
            "edges": snap.num_edges,
            "unmodelled": int(snap.batch_unmodelled.sum()),
        },
        "kinds": kinds,
        "priors": priors,
        "error": {
            "chi2": float(chi2.sum()),
            "gtsam_error": float(snap.batch_error.sum()),
            "edge_chi2": _quantiles(residuals.chi2[residuals.valid]),
            "residual_px": _quantiles(np.hypot(*residuals.residual[residuals.valid].T)),
            "invalid_edges": int((~residuals.valid).sum()),
        },
        "worst_batches": worst_batches,
        "confidence": {
            **_quantiles(weights),
            "histogram": {"edges": edges.tolist(), "counts": counts.tolist()},
        },
        "updates": {
            "count": len(seconds),
            "seconds_total": float(seconds.sum()),
            "ms": _quantiles(seconds * 1e3),
            "relinearized": _quantiles(np.asarray(a["update_relinearized"], dtype=float)),
            "cliques": _quantiles(np.asarray(a["update_cliques"], dtype=float)),
            "factors_added": int(np.sum(a.get("update_factors_added", 0))),
            "factors_removed": int(np.sum(a.get("update_factors_removed", 0))),
        },
    }


def _fmt(value: float | None, digits: int = 3) -> str:
    if value is None:
        return "-"
    return f"{value:.{digits}g}" if abs(value) < 1e5 else f"{value:.3e}"


def _stats_line(stats: dict[str, Any], unit: str = "") -> str:
    if not stats.get("count"):
        return "none"
    return (
        f"mean {_fmt(stats['mean'])}{unit}, median {_fmt(stats['median'])}, "
        f"p90 {_fmt(stats['p90'])}, max {_fmt(stats['max'])} (n={stats['count']})"
    )


def format_summary(s: dict[str, Any]) -> str:
    """The summary as the text ``graph summary`` prints."""
    v, f, e = s["variables"], s["factors"], s["error"]
    lines = [
        f"snapshot  {s['snapshot']}  (solver {s['solver']})",
        "",
        f"variables  {v['poses']} poses ({v['keyframe_poses']} keyframes, "
        f"{v['dropped_anchored_poses']} dropped frames kept by anchors), "
        f"{v['inverse_depths']} inverse depths in {v['depth_vectors']} vectors "
        f"({v['inverse_depths_of_keyframes']} of keyframes, "
        f"{v['inverse_depths_observed']} observed)",
        f"factors    {f['factors']} in {f['batches']} batches, {f['edges']} patch edges"
        + (f", {f['unmodelled']} not stored in the snapshot" if f["unmodelled"] else ""),
        "",
        f"{'kind':<8} {'batches':>8} {'factors':>8} {'edges':>8} {'chi2':>12} {'chi2/edge':>10}",
    ]
    for kind, k in s["kinds"].items():
        lines.append(
            f"{kind:<8} {k['batches']:>8} {k['factors']:>8} {k['edges']:>8} "
            f"{_fmt(k['chi2'], 6):>12} {_fmt(k['chi2_per_edge']):>10}"
        )
    lines.append(
        f"{'total':<8} {f['batches']:>8} {f['factors']:>8} {f['edges']:>8} {_fmt(e['chi2'], 6):>12}"
    )
    if s["priors"]:
        parts = [
            f"{name} {p['batches']} batches/{p['factors']} factors chi2 {_fmt(p['chi2'])}"
            for name, p in s["priors"].items()
        ]
        lines.append("priors     " + "; ".join(parts))
    lines += [
        "",
        f"weighted error  chi2 {_fmt(e['chi2'], 6)} (gtsam error {_fmt(e['gtsam_error'], 6)}); "
        f"{e['invalid_edges']} edges fail the depth test",
        f"edge chi2       {_stats_line(e['edge_chi2'])}",
        f"residual [px]   {_stats_line(e['residual_px'])}",
        "worst batches   "
        + ", ".join(
            f"{w['name']} ({w['kind']}, {w['edges']} edges) {_fmt(w['chi2'])}"
            for w in s["worst_batches"]
        ),
        "",
        f"confidence      {_stats_line(s['confidence'])}",
    ]
    hist = s["confidence"]["histogram"]
    top = max(hist["counts"]) if hist["counts"] and max(hist["counts"]) else 1
    for lo, hi, count in zip(hist["edges"][:-1], hist["edges"][1:], hist["counts"], strict=True):
        bar = "#" * round(40 * count / top)
        lines.append(f"  [{lo:4.2f}, {hi:4.2f})  {count:>7}  {bar}")
    u = s["updates"]
    lines += [
        "",
        f"updates         {u['count']} in {u['seconds_total']:.2f} s; "
        f"factors added {u['factors_added']}, removed {u['factors_removed']}",
        f"  time [ms]     {_stats_line(u['ms'])}",
        f"  relinearized  {_stats_line(u['relinearized'])}",
        f"  cliques       {_stats_line(u['cliques'])}",
    ]
    return "\n".join(lines)
