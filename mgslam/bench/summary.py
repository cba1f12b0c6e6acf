"""The benchmark's table: medians over trials per (sequence, system), and its markdown form."""

from __future__ import annotations

import statistics
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

SYSTEMS = ("ours", "ours-noloop", "orb-vo", "dso", "colmap")
# peers without loop closure, compared with ours without it (the others with ours with it)
ODOMETRY = ("orb-vo", "dso")


def _median(values: Iterable[Any]) -> float | None:
    numbers = [float(v) for v in values if isinstance(v, int | float) and np.isfinite(v)]
    return statistics.median(numbers) if numbers else None


def summarize(records: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per (sequence, system): medians over the trials, our ATE/time over theirs.

    ``ours`` gives the loop-closure ATE, PSNR, speed, loop corrections and memory;
    ``ours-noloop`` its ATE and speed without loop closure (shown on the ``ours`` row). A peer's
    ATE ratio compares like with like: odometry (``ODOMETRY``) against ours without loop
    closure, the rest against ours with it. Missing figures are None.
    """
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in records:
        groups.setdefault((r["sequence"], r["system"]), []).append(r)
    sequences = list(dict.fromkeys(r["sequence"] for r in records))
    rows: list[dict[str, Any]] = []
    for seq in sequences:
        med: dict[str, dict[str, Any]] = {}
        for system in SYSTEMS:
            trials = groups.get((seq, system))
            if not trials:
                continue
            good = [t for t in trials if not t.get("error")]
            stage_names = sorted({k for t in good for k in (t.get("stages_ms") or {})})
            med[system] = {
                "sequence": seq,
                "system": system,
                "trials": len(trials),
                "failed": len(trials) - len(good),
                "ate": _median(t.get("ate") for t in good),
                "psnr": _median(t.get("psnr") for t in good),
                "fps": _median(t.get("fps") for t in good),
                "update_ms": _median(t.get("backend_ms") for t in good),
                "time_s": _median(t.get("time_s") for t in good),
                "registered": _median(t.get("registered") for t in good),
                "frames": _median(t.get("frames") for t in good),
                "images": _median(t.get("images") for t in good),
                "peak_memory_mb": _median(t.get("peak_memory_mb") for t in good),
                "loops": _median(t.get("loops") for t in good),
                "correction_median_s": _median(t.get("correction_median_s") for t in good),
                "correction_max_s": _median(t.get("correction_max_s") for t in good),
                "stages_ms": {
                    k: _median((t.get("stages_ms") or {}).get(k) for t in good) for k in stage_names
                },
                "errors": sorted({str(t["error"]) for t in trials if t.get("error")}),
            }
        ours = med.get("ours")
        if ours is not None and "ours-noloop" in med:
            ours["ate_noloop"] = med["ours-noloop"]["ate"]
            ours["fps_noloop"] = med["ours-noloop"]["fps"]
        for system in SYSTEMS:
            if system not in med or (system == "ours-noloop" and ours is not None):
                continue
            row = med[system]
            if ours is not None and system not in ("ours", "ours-noloop"):
                own = med.get("ours-noloop", ours) if system in ODOMETRY else ours
                row["ate_ratio"] = _ratio(own["ate"], row["ate"])
                row["time_ratio"] = _ratio(own["time_s"], row["time_s"])
            rows.append(row)
    return rows


def _ratio(a: float | None, b: float | None) -> float | None:
    return a / b if a is not None and b is not None and b > 0 else None


def _fmt(value: Any, digits: int) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


COLUMNS = (
    "sequence",
    "system",
    "ATE loop [m]",
    "ATE no loop [m]",
    "PSNR [dB]",
    "posed",
    "FPS loop",
    "FPS no loop",
    "iSAM2 update [ms]",
    "loop correction [s]",
    "time [s]",
    "ms/frame by stage",
    "peak mem [MiB]",
    "ATE ours/this",
    "time ours/this",
)


def _correction(row: dict[str, Any]) -> str:
    """'median / max' of a keyframe's whole loop correction, '-' without loops."""
    median, worst = row.get("correction_median_s"), row.get("correction_max_s")
    return "-" if median is None else f"{median:.2f} / {worst:.2f}"


def format_table(rows: Sequence[dict[str, Any]]) -> str:
    """The summary rows as one markdown table ('-' where a figure is missing)."""
    lines = ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    for row in rows:
        stages = row.get("stages_ms") or {}
        stage_text = ", ".join(
            f"{k} {v:.0f}"
            for k, v in sorted(stages.items(), key=lambda kv: -(kv[1] or 0))
            if v is not None
        )
        posed = "-"
        given = row.get("images") or row.get("frames")  # COLMAP sees only the keyframes
        if row.get("registered") is not None and given:
            posed = f"{row['registered']:.0f}/{given:.0f}"
        if row["system"] == "ours":
            ate_loop, ate_noloop = row["ate"], row.get("ate_noloop")
            fps_loop, fps_noloop = row.get("fps"), row.get("fps_noloop")
        else:  # ours without loop closure (when ours is absent) and the peers
            ate_loop, ate_noloop = None, row["ate"]
            fps_loop, fps_noloop = None, row.get("fps")
        name = row["system"] + (f" ({row['failed']} failed)" if row.get("failed") else "")
        cells = [
            row["sequence"],
            name,
            _fmt(ate_loop, 4),
            _fmt(ate_noloop, 4),
            _fmt(row.get("psnr"), 2),
            posed,
            _fmt(fps_loop, 2),
            _fmt(fps_noloop, 2),
            _fmt(row.get("update_ms"), 1),
            _correction(row),
            _fmt(row.get("time_s"), 1),
            stage_text or "-",
            _fmt(row.get("peak_memory_mb"), 0),
            _fmt(row.get("ate_ratio"), 2),
            _fmt(row.get("time_ratio"), 2),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def records_json(records: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Records without tracebacks and keyframe lists (for a compact JSON dump)."""
    drop = ("traceback", "keyframes", "posed_timestamps")
    return [{k: v for k, v in r.items() if k not in drop} for r in records]
