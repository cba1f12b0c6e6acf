"""Training data and objective of the patch network on the synthetic renderer.

Frames are rendered in small clusters along synthetic camera paths (mgslam.data.synthetic);
ground-truth flow of a patch centre comes from the host's rendered depth and the two
ground-truth poses, with an occlusion test against the target's depth. A training example is a
frame pair with patch centres and noisy initial guesses (the frontend's reprojections); the loss
is the endpoint error of every update step plus a binary cross-entropy on the confidence.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from tqdm import tqdm

from mgslam.camera import Intrinsics
from mgslam.data.synthetic import build_scene, camera_path, render_view, synthetic_intrinsics
from mgslam.frontend.flow import LKFlow
from mgslam.frontend.patchnet.correlation import patch_grid
from mgslam.frontend.patchnet.learned_flow import image_tensor
from mgslam.frontend.patchnet.network import RES, PatchNet

CLUSTER = (0, 1, 3, 6)  # frame offsets rendered around each anchor (3.3 cm apart at 400 frames)
PATH_FRAMES = 400


@dataclass
class FrameSet:
    """Rendered frames: grey (N, H, W) uint8, depth (N, H, W) float32 m, poses (N, 4, 4) T_wc.

    ``groups`` (N,) labels frames of one cluster (pairs are drawn within a cluster).
    """

    grey: np.ndarray
    depth: np.ndarray
    poses: np.ndarray
    groups: np.ndarray
    intrinsics: Intrinsics

    def pairs(self) -> np.ndarray:
        """All ordered (host, target) index pairs within clusters, host != target."""
        out = []
        for g in np.unique(self.groups):
            idx = np.nonzero(self.groups == g)[0]
            out += [(a, b) for a in idx for b in idx if a != b]
        return np.asarray(out, dtype=np.int64).reshape(-1, 2)


def render_frames(
    seeds: list[int],
    anchors: int,
    width: int,
    height: int,
    paths: tuple[str, ...] = ("loop", "line"),
    progress: bool = True,
) -> FrameSet:
    """Render ``anchors`` clusters per (seed, path): room and path both from the seed."""
    k = synthetic_intrinsics(width, height)
    grey, depth, poses, groups = [], [], [], []
    jobs = []
    for seed in seeds:
        for kind in paths:
            traj = camera_path(kind, PATH_FRAMES, 15.0, seed)
            starts = np.linspace(0, PATH_FRAMES - 1 - max(CLUSTER), anchors).astype(int)
            for a in starts:
                jobs.append((seed, traj.poses[[a + o for o in CLUSTER]]))
    scenes: dict[int, object] = {}
    bar = tqdm(total=len(jobs) * len(CLUSTER), desc="rendering", unit="frame", disable=not progress)
    with bar:
        for g, (seed, cluster) in enumerate(jobs):
            scene = scenes.setdefault(seed, build_scene(seed))
            for pose in cluster:
                rgb, d = render_view(scene, pose, k, supersample=1)
                grey.append(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY))
                depth.append(d.astype(np.float32))
                poses.append(pose)
                groups.append(g)
                bar.update()
    return FrameSet(np.stack(grey), np.stack(depth), np.stack(poses), np.asarray(groups), k)


def save_frames(path: Path, frames: FrameSet) -> None:
    from mgslam.atomic import atomic_open

    k = frames.intrinsics
    with atomic_open(path, "wb") as handle:
        np.savez(
            handle,
            grey=frames.grey,
            depth=frames.depth,
            poses=frames.poses,
            groups=frames.groups,
            intrinsics=np.array([k.fx, k.fy, k.cx, k.cy, k.width, k.height]),
        )


def load_frames(path: Path) -> FrameSet:
    with np.load(path) as z:
        fx, fy, cx, cy, w, h = z["intrinsics"]
        k = Intrinsics(fx=fx, fy=fy, cx=cx, cy=cy, width=int(w), height=int(h))
        return FrameSet(z["grey"], z["depth"], z["poses"], z["groups"], k)


def gt_flow(
    depth_host: np.ndarray,
    pose_host: np.ndarray,
    pose_target: np.ndarray,
    depth_target: np.ndarray,
    k: Intrinsics,
    points: np.ndarray,
    margin: float = 2.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (M, 2) of host ``points`` (M, 2, integer pixels) in the target, and a valid mask.

    Invalid: no depth, behind the target camera, outside the target (``margin`` px) or occluded
    (target depth more than 3 % nearer than the transported point).
    """
    xi = np.clip(np.rint(points[:, 0]).astype(int), 0, k.width - 1)
    yi = np.clip(np.rint(points[:, 1]).astype(int), 0, k.height - 1)
    z = depth_host[yi, xi].astype(np.float64)
    cam = np.stack([(points[:, 0] - k.cx) / k.fx * z, (points[:, 1] - k.cy) / k.fy * z, z], 1)
    rel = np.linalg.inv(pose_target) @ pose_host
    q = cam @ rel[:3, :3].T + rel[:3, 3]
    zt = q[:, 2]
    ok = (z > 0) & (zt > 1e-3)
    zs = np.where(ok, zt, 1.0)
    uv = np.stack([k.fx * q[:, 0] / zs + k.cx, k.fy * q[:, 1] / zs + k.cy], 1)
    ok &= (uv[:, 0] >= margin) & (uv[:, 0] <= k.width - 1 - margin)
    ok &= (uv[:, 1] >= margin) & (uv[:, 1] <= k.height - 1 - margin)
    ut = np.clip(np.rint(uv[:, 0]).astype(int), 0, k.width - 1)
    vt = np.clip(np.rint(uv[:, 1]).astype(int), 0, k.height - 1)
    seen = depth_target[vt, ut].astype(np.float64)
    ok &= seen > zt * 0.97
    return uv, ok


def sample_centres(grey: np.ndarray, count: int, rng: np.random.Generator, border: int = 4):
    """Integer patch centres: the frontend's rule (strongest gradient of 3x random candidates)."""
    h, w = grey.shape
    n = 3 * count
    xs = rng.integers(border, w - border, size=n)
    ys = rng.integers(border, h - border, size=n)
    g = grey.astype(np.float64)
    gx = np.abs(g[ys, np.minimum(xs + 2, w - 1)] - g[ys, np.maximum(xs - 2, 0)])
    gy = np.abs(g[np.minimum(ys + 2, h - 1), xs] - g[np.maximum(ys - 2, 0), xs])
    keep = np.argsort(-(gx + gy), kind="stable")[:count]
    return np.stack([xs[keep], ys[keep]], 1).astype(np.float64)


@dataclass
class PairBatch:
    """Pairs (B) of host/target images with per-pair patches (M each)."""

    hosts: torch.Tensor  # (B, 3, H, W)
    targets: torch.Tensor  # (B, 3, H, W)
    centres: torch.Tensor  # (B, M, 2) host pixels
    truth: torch.Tensor  # (B, M, 2) target pixels
    valid: torch.Tensor  # (B, M) bool
    guess: torch.Tensor  # (B, M, 2) initial target pixels


def perturb(truth: np.ndarray, rng: np.random.Generator, sigma_max: float) -> np.ndarray:
    """Initial guesses: gaussian error of a random scale per pair, 10 % wide outliers."""
    sigma = rng.uniform(0.3, sigma_max)
    guess = truth + rng.normal(0.0, sigma, truth.shape)
    wild = rng.random(len(truth)) < 0.1
    guess[wild] = truth[wild] + rng.uniform(-3 * sigma_max, 3 * sigma_max, (wild.sum(), 2))
    return guess


def make_batch(
    frames: FrameSet,
    pairs: np.ndarray,
    patches: int,
    rng: np.random.Generator,
    sigma_max: float = 4.0,
    crop: tuple[int, int] | None = None,
) -> PairBatch:
    """One batch of the index ``pairs`` (B, 2) with ``patches`` centres per pair.

    With ``crop`` (w, h), host and target are cut to the same random window (coordinates are
    the window's); edges whose truth leaves the window are marked invalid.
    """
    hs, ts, cs, gts, vs, gs = [], [], [], [], [], []
    full_h, full_w = frames.grey.shape[1:]
    cw, ch = crop if crop is not None else (full_w, full_h)
    cw, ch = min(cw, full_w), min(ch, full_h)
    for a, b in pairs:
        x0 = int(rng.integers(0, full_w - cw + 1))
        y0 = int(rng.integers(0, full_h - ch + 1))
        host = frames.grey[a][y0 : y0 + ch, x0 : x0 + cw]
        target = frames.grey[b][y0 : y0 + ch, x0 : x0 + cw]
        c = sample_centres(host, patches, rng)
        offset = np.array([x0, y0], dtype=np.float64)
        uv, ok = gt_flow(
            frames.depth[a],
            frames.poses[a],
            frames.poses[b],
            frames.depth[b],
            frames.intrinsics,
            c + offset,
        )
        uv = uv - offset
        ok &= (uv[:, 0] >= 2) & (uv[:, 0] <= cw - 3) & (uv[:, 1] >= 2) & (uv[:, 1] <= ch - 3)
        hs.append(image_tensor(host))
        ts.append(image_tensor(target))
        cs.append(c)
        gts.append(uv)
        vs.append(ok)
        gs.append(perturb(uv, rng, sigma_max))
    f = lambda x: torch.from_numpy(np.stack(x)).float()  # noqa: E731
    return PairBatch(
        torch.cat(hs), torch.cat(ts), f(cs), f(gts), torch.from_numpy(np.stack(vs)), f(gs)
    )


def run_network(
    net: PatchNet, batch: PairBatch, iterations: int
) -> tuple[list[torch.Tensor], torch.Tensor]:
    """Targets (B*M, 2) full-resolution pixels after each step, and the final weights (B*M, 2).

    Edges of one pair share host/target ids, each patch is its own ``kk`` (as the adapter does).
    """
    b, m, _ = batch.centres.shape
    fmap, imap = net.encode(torch.cat([batch.hosts, batch.targets]))
    host_f, target_f = fmap[:b], fmap[b:]
    gmaps, ctxs = [], []
    for i in range(b):
        g, c = net.patch_features(host_f[i], imap[i], batch.centres[i] / RES)
        gmaps.append(g)
        ctxs.append(c)
    gmap, ctx = torch.cat(gmaps), torch.cat(ctxs)
    pyramid = [lvl.contiguous(memory_format=torch.channels_last) for lvl in net.pyramid(target_f)]
    frames = torch.arange(b).repeat_interleave(m)
    ii = 2 * frames
    jj = 2 * frames + 1
    kk = torch.arange(b * m)
    net_state = torch.zeros(b * m, net.DIM)
    centre = batch.guess.reshape(-1, 2) / RES
    outputs = []
    weight = torch.zeros(b * m, 2)
    for _ in range(iterations):
        centre = centre.detach()
        coords = patch_grid(centre, net.P)
        net_state, delta, weight = net.step(
            net_state, ctx, gmap, pyramid, frames, coords, ii, jj, kk
        )
        centre = centre + delta
        outputs.append(centre * RES)
    return outputs, weight


def loss_fn(
    outputs: list[torch.Tensor], weight: torch.Tensor, batch: PairBatch, gamma: float = 0.8
) -> tuple[torch.Tensor, dict[str, float]]:
    """Sum over steps of gamma^(K-k) * mean endpoint error (px, valid edges, clipped at 32 px)
    plus 0.1 * BCE of the confidence against 'final error below 1 px and not occluded'."""
    truth = batch.truth.reshape(-1, 2)
    valid = batch.valid.reshape(-1)
    k = len(outputs)
    flow_loss = torch.zeros(())
    for i, out in enumerate(outputs):
        err = (out - truth).norm(dim=1).clamp(max=32.0)
        flow_loss = flow_loss + gamma ** (k - 1 - i) * err[valid].mean()
    final = (outputs[-1] - truth).norm(dim=1).detach()
    label = ((final < 1.0) & valid).float()[:, None].expand_as(weight)
    conf_loss = torch.nn.functional.binary_cross_entropy(weight.clamp(1e-6, 1 - 1e-6), label)
    loss = flow_loss + 0.1 * conf_loss
    init = (batch.guess.reshape(-1, 2) - truth).norm(dim=1)[valid]
    return loss, {
        "loss": float(loss.detach()),
        "epe": float(final[valid].mean()),
        "epe_init": float(init.mean()),
        "conf_bce": float(conf_loss.detach()),
    }


def evaluate_epe(
    net: PatchNet,
    frames: FrameSet,
    iterations: int,
    patches: int = 96,
    sigma_max: float = 4.0,
    seed: int = 1234,
    lk_configs: tuple[tuple[int, int], ...] = ((15, 1), (21, 3)),
) -> dict[str, dict[str, float]]:
    """Endpoint errors (px) of the network and of LK on every pair of ``frames``, same guesses.

    Per method: mean and median EPE over non-occluded edges, share of edges under 1 px, and the
    mean confidence of edges under / over 1 px.
    """
    rng = np.random.default_rng(seed)
    errs: dict[str, list[np.ndarray]] = {"init": [], "learned": []}
    confs: dict[str, list[np.ndarray]] = {"learned": []}
    for w, lv in lk_configs:
        errs[f"lk{w}x{lv}"] = []
        confs[f"lk{w}x{lv}"] = []
    lks = {f"lk{w}x{lv}": LKFlow(window=w, levels=lv) for w, lv in lk_configs}
    net.eval()
    for a, b in frames.pairs():
        batch = make_batch(frames, np.array([[a, b]]), patches, rng, sigma_max)
        v = batch.valid[0].numpy()
        truth = batch.truth[0].numpy()
        guess = batch.guess[0].numpy()
        with torch.inference_mode():
            outs, wgt = run_network(net, batch, iterations)
        pred = outs[-1].numpy()
        errs["init"].append(np.linalg.norm(guess - truth, axis=1)[v])
        errs["learned"].append(np.linalg.norm(pred - truth, axis=1)[v])
        confs["learned"].append(wgt.mean(1).numpy()[v])
        for name, lk in lks.items():
            res = lk.track(frames.grey[a], frames.grey[b], batch.centres[0].numpy(), guess)
            errs[name].append(np.linalg.norm(res.targets - truth, axis=1)[v])
            confs[name].append(res.confidence[v])
    out = {}
    for name, chunks in errs.items():
        e = np.concatenate(chunks)
        row = {
            "mean_epe": float(np.mean(np.minimum(e, 32.0))),
            "median_epe": float(np.median(e)),
            "under_1px": float(np.mean(e < 1.0)),
            "edges": int(len(e)),
        }
        if name in confs:
            c = np.concatenate(confs[name])
            row["conf_good"] = float(c[e < 1.0].mean()) if (e < 1.0).any() else float("nan")
            row["conf_bad"] = float(c[e >= 1.0].mean()) if (e >= 1.0).any() else float("nan")
        out[name] = row
    return out
