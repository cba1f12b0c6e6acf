"""Factor-graph inspection on a short synthetic run: snapshot rebuild, summary, dot, plots."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from mgslam.backend.snapshot import SNAPSHOT_VERSION, load_snapshot
from mgslam.cli.main import main
from mgslam.errors import MgslamError
from mgslam.inspect.dot import graph_dot
from mgslam.inspect.graph import GraphSnapshot
from mgslam.inspect.plots import hessian_blocks, variable_order
from mgslam.inspect.rebuild import edge_residuals, rebuilt_errors


@pytest.fixture(scope="module")
def run_dir(synthetic_run_dir: Path) -> Path:
    return synthetic_run_dir


@pytest.fixture(scope="module")
def snap(run_dir: Path) -> GraphSnapshot:
    return GraphSnapshot.load(run_dir)


def with_loop(snap: GraphSnapshot, noise: float = 0.7) -> GraphSnapshot:
    """The snapshot plus a loop batch from the last keyframe's patches into the first one."""
    a = {k: v.copy() for k, v in snap.arrays.items()}
    host, target = int(snap.frames[-1]), int(snap.frames[0])
    prow = np.nonzero(snap.patch_host == host)[0][:12]
    poses = {int(f): p for f, p in zip(snap.frames, snap.poses, strict=True)}
    from mgslam.factors.reprojection import reprojection_residuals

    zero = np.zeros((len(prow), 2))
    res, *_, ok = reprojection_residuals(
        poses[host],
        poses[target],
        snap.patch_inv_depth[prow],
        snap.calib,
        snap.patch_centre[prow],
        zero,
    )
    assert ok.all()
    rng = np.random.default_rng(0)
    flow = res + rng.normal(0.0, noise, res.shape)  # res is the reprojection (targets were 0)
    weight = rng.uniform(0.3, 0.9, len(prow))
    b = len(a["batch_name"])
    r = np.hypot(*(flow - res).T) * np.sqrt(weight)
    huber = float(a["huber"])
    error = np.where(r <= huber, 0.5 * r**2, 0.5 * huber * r).sum()
    rows = {
        "batch_name": np.array([f"l{host}-{target}"]),
        "batch_kind": np.array([2], dtype=np.int8),
        "batch_host": [host],
        "batch_target": [target],
        "batch_factors": [1],
        "batch_pending": [False],
        "batch_error": [error],
        "batch_unmodelled": [0],
    }
    for key, value in rows.items():
        a[key] = np.concatenate([a[key], np.asarray(value, dtype=a[key].dtype)])
    n = len(prow)
    edges = {
        "edge_batch": np.full(n, b),
        "edge_host": np.full(n, host),
        "edge_target": np.full(n, target),
        "edge_patch": snap.patch_id[prow],
        "edge_flow": flow,
        "edge_guess": flow,
        "edge_weight": weight,
        "edge_kind": np.full(n, 2),
    }
    for key, value in edges.items():
        a[key] = np.concatenate([a[key], np.asarray(value, dtype=a[key].dtype)])
    return GraphSnapshot(a, snap.path)


# snapshot ---------------------------------------------------------------------------------------


def test_snapshot_reload_rebuilds_the_same_graph_error(snap: GraphSnapshot) -> None:
    assert int(snap.arrays["version"]) == SNAPSHOT_VERSION == 2
    assert snap.num_edges > 0 and len(snap.frames) >= 3
    assert not snap.batch_unmodelled.any()
    kinds = set(snap.batch_kind.tolist())
    assert {"window", "prior"} <= kinds
    rebuilt = rebuilt_errors(snap)
    # the backend's error of every batch at the saved estimate, recomputed from the stored arrays
    np.testing.assert_allclose(rebuilt, snap.batch_error, rtol=1e-9, atol=1e-12)
    assert rebuilt.sum() > 0
    # the NumPy per-edge errors add up to the GTSAM pair factors' errors
    per_edge = edge_residuals(snap).error
    pair = snap.batch_kind != "prior"
    sums = np.bincount(snap.edge_batch, weights=per_edge, minlength=snap.num_batches)
    np.testing.assert_allclose(sums[pair], rebuilt[pair], rtol=1e-9, atol=1e-12)
    # the error depends on the stored estimate: moving one keyframe changes it
    values = snap.values()
    import gtsam

    from mgslam.backend.solvers import X

    moved = snap.poses[-1].copy()
    moved[:3, 3] += 0.05
    values.update(X(int(snap.frames[-1])), gtsam.Pose3(moved))
    assert rebuilt_errors(snap, values).sum() > rebuilt.sum() * 1.01


def test_snapshot_holds_what_the_tools_need(snap: GraphSnapshot, run_dir: Path) -> None:
    a = snap.arrays
    assert np.all(np.diff(snap.timestamps) > 0)
    assert all(Path(p).is_file() for p in snap.paths)
    names = snap.batch_name
    assert "gauge" in names and any(n.startswith("p") for n in names)
    assert len(a["prior_distance_value"]) == 1 and len(a["prior_pose_frame"]) >= 1
    # every depth-prior row names a stored patch slot
    assert len(a["prior_depth_mean"]) == len(snap.patch_id)
    assert len(a["update_seconds"]) > 0 and a["update_cliques"].max() > 0
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["keyframes"] == len(snap.frames)
    assert summary["window_frames"] == {"optimization": 10, "patch_lifetime": 13}


def test_load_snapshot_errors_name_the_file(tmp_path: Path, snap: GraphSnapshot) -> None:
    old = tmp_path / "old.npz"
    np.savez(old, version=np.array(1), frames=np.zeros(0))
    with pytest.raises(MgslamError, match="version 1") as info:
        load_snapshot(old)
    assert str(old) in str(info.value)
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip")
    with pytest.raises(MgslamError, match="unreadable") as info:
        load_snapshot(junk)
    assert str(junk) in str(info.value)
    partial = tmp_path / "partial.npz"
    arrays = {k: v for k, v in snap.arrays.items() if k != "edge_flow"}
    np.savez(partial, **arrays)
    with pytest.raises(MgslamError, match="edge_flow"):
        load_snapshot(partial)
    with pytest.raises(MgslamError, match="no factor-graph snapshot"):
        GraphSnapshot.load(tmp_path)


# summary and dot ----------------------------------------------------------------------------------


def test_graph_summary_json(run_dir: Path, snap: GraphSnapshot, capsys) -> None:
    assert main(["graph", "summary", str(run_dir), "--json", "-"]) == 0
    s = json.loads(capsys.readouterr().out)
    v = s["variables"]
    assert v["poses"] == len(snap.frames) + len(snap.dropped_frames)
    assert v["inverse_depths"] == len(snap.patch_id)
    assert sum(k["edges"] for k in s["kinds"].values()) == snap.num_edges
    assert sum(k["batches"] for k in s["kinds"].values()) == snap.num_batches
    assert s["error"]["chi2"] == pytest.approx(2 * snap.batch_error.sum())
    assert sum(p["batches"] for p in s["priors"].values()) == s["kinds"]["prior"]["batches"]
    assert s["confidence"]["count"] == snap.num_edges
    assert sum(s["confidence"]["histogram"]["counts"]) == snap.num_edges
    assert s["updates"]["count"] == len(snap.arrays["update_seconds"])
    assert s["updates"]["cliques"]["max"] > 0
    assert main(["graph", "summary", str(run_dir)]) == 0
    text = capsys.readouterr().out
    assert "relinearized" in text and "window" in text and "confidence" in text


def test_graph_dot(run_dir: Path, snap: GraphSnapshot, capsys) -> None:
    assert main(["graph", "dot", str(run_dir)]) == 0
    dot = capsys.readouterr().out
    assert dot.startswith("digraph") and dot.rstrip().endswith("}")
    nodes = [line for line in dot.splitlines() if line.strip().startswith("f") and "->" not in line]
    assert len(nodes) == len(snap.frames)
    edges = [line for line in dot.splitlines() if "->" in line]
    pair = np.unique(snap.edge_batch)
    assert len(edges) == len(pair)
    first, last = int(snap.frames[1]), int(snap.frames[4])
    assert main(["graph", "dot", str(run_dir), "--frames", f"{first}:{last}"]) == 0
    part = capsys.readouterr().out
    assert part.count("[label=") - part.count("->") == 4
    assert main(["graph", "dot", str(run_dir), "--frames", "9999:"]) == 2
    assert "no keyframes" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["graph", "dot", str(run_dir), "--frames", "7"])


def test_loop_batches_are_highlighted(snap: GraphSnapshot, tmp_path: Path) -> None:
    looped = with_loop(snap)
    b = looped.num_batches - 1
    np.testing.assert_allclose(rebuilt_errors(looped)[b], looped.batch_error[b], rtol=1e-9)
    dot = graph_dot(looped)
    name = f"l{int(snap.frames[-1])}-{int(snap.frames[0])}"
    line = next(x for x in dot.splitlines() if name in x)
    assert "#d62728" in line and "bold" in line and "12 |" in line
    assert sum("#d62728" in x for x in dot.splitlines() if "->" in x) == 1
    from mgslam.inspect.summary import graph_summary

    s = graph_summary(looped)
    assert s["kinds"]["loop"] == {**s["kinds"]["loop"], "batches": 1, "edges": 12}
    # loop edges couple the last keyframe's patch depths with the first pose
    pose_col, depth_col, _ = variable_order(looped)
    patch = np.nonzero(snap.patch_host == int(snap.frames[-1]))[0][0]
    block = (depth_col[patch], pose_col[int(snap.frames[0])])
    assert block in set(zip(*hessian_blocks(looped)[:2], strict=True))
    assert block not in set(zip(*hessian_blocks(snap)[:2], strict=True))
    from mgslam.inspect.plots import write_plots

    for path in write_plots(looped, tmp_path / "plots"):
        assert cv2.imread(str(path)) is not None


# plots and residuals ------------------------------------------------------------------------------


def test_graph_plot(run_dir: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "plots"
    assert main(["graph", "plot", str(run_dir), "--out", str(out)]) == 0
    for name in ("sparsity.png", "batch_error.png", "trajectory.png"):
        image = cv2.imread(str(out / name))
        assert image is not None and image.shape[0] > 300 and image.std() > 5
    assert capsys.readouterr().out.count("wrote") == 3


def test_graph_residuals(run_dir: Path, snap: GraphSnapshot, tmp_path: Path, capsys) -> None:
    frame = int(snap.frames[-3])
    out = tmp_path / "res.png"
    assert main(["graph", "residuals", str(run_dir), str(frame), "--out", str(out)]) == 0
    drawn = cv2.imread(str(out))
    assert drawn is not None
    counted = int(capsys.readouterr().out.split("(")[1].split()[0])
    assert counted == int(np.sum(snap.edge_target == frame)) > 0
    dropped = int(snap.dropped_frames[0]) if len(snap.dropped_frames) else 10**6
    assert main(["graph", "residuals", str(run_dir), str(frame), "--out", str(out)]) == 2
    assert "use --overwrite" in capsys.readouterr().err
    again = [str(run_dir), str(dropped), "--out", str(out), "--overwrite"]
    assert main(["graph", "residuals", *again]) == 2
    assert "not a keyframe" in capsys.readouterr().err
    # a missing image: one line says so and the arrows go on a grey canvas
    a = dict(snap.arrays)
    a["frame_path"] = np.array([str(tmp_path / "gone.png")] * len(snap.frames))
    npz = tmp_path / "graph.npz"
    np.savez(npz, **a)
    assert main(["graph", "residuals", str(npz), str(frame), "--out", str(out), "--overwrite"]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "missing" in err[0] and "gone.png" in err[0]


# view ---------------------------------------------------------------------------------------------


def test_view_without_rerun_says_how_to_install(run_dir: Path, monkeypatch, capsys) -> None:
    monkeypatch.setitem(sys.modules, "rerun", None)  # import rerun raises ImportError
    assert main(["view", str(run_dir)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pip install 'mgslam[view]'" in err[0]


def test_view_saves_a_recording(run_dir: Path, tmp_path: Path) -> None:
    pytest.importorskip("rerun", reason="rerun-sdk (the optional 'view' extra) is not installed")
    out = tmp_path / "run.rrd"
    assert main(["view", str(run_dir), "--out", str(out)]) == 0
    assert out.stat().st_size > 10_000
