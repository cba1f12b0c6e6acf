"""Training of the LK head: a torch twin of ``HeadModel``, its likelihood loss and evaluation.

Loss per edge (``visible`` edges whose LK error is below ``NLL_PX``): the Gaussian negative
log-likelihood per axis of the remaining error ``gt - (lk + correction)`` under the predicted
log-variance, plus a binary cross-entropy of the inlier logit on every edge (inlier: visible
and LK within ``INLIER_PX``). The standardization of the features is fixed from the training
set before the first step.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch

from mgslam.atomic import atomic_open
from mgslam.frontend.patchnet.head import (
    INLIER_PX,
    MAX_CORRECTION,
    N_FEATURES,
    HeadModel,
    decode,
)
from mgslam.frontend.patchnet.head_data import EdgeData, generate, load_edges, save_edges

NLL_PX = 8.0


class HeadNet(torch.nn.Module):
    """MLP ``N_FEATURES -> hidden -> hidden -> 5`` with fixed input standardization."""

    def __init__(self, mean: np.ndarray, scale: np.ndarray, hidden: int = 64):
        super().__init__()
        self.register_buffer("mean", torch.as_tensor(mean, dtype=torch.float32))
        self.register_buffer("scale", torch.as_tensor(scale, dtype=torch.float32))
        self.body = torch.nn.Sequential(
            torch.nn.Linear(N_FEATURES, hidden),
            torch.nn.ReLU(),
            torch.nn.Linear(hidden, hidden),
            torch.nn.ReLU(),
            torch.nn.Linear(hidden, 5),
        )
        with torch.no_grad():  # start at: no correction, 1 px^2 variance, prior inlier rate
            last = self.body[-1]
            last.weight.mul_(0.1)
            last.bias.zero_()

    def forward(self, feats: torch.Tensor) -> torch.Tensor:
        return self.body((feats - self.mean) / self.scale)

    def export(self, meta: dict) -> HeadModel:
        """The numpy ``HeadModel`` with these weights."""
        layers = [
            (m.weight.detach().numpy().T.copy(), m.bias.detach().numpy().copy())
            for m in self.body
            if isinstance(m, torch.nn.Linear)
        ]
        return HeadModel(self.mean.numpy().copy(), self.scale.numpy().copy(), layers, meta)


def standardization(feats: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-feature mean and scale (std, at least 1e-3)."""
    return feats.mean(axis=0), np.maximum(feats.std(axis=0), 1e-3)


def head_loss(
    out: torch.Tensor, residual: torch.Tensor, visible: torch.Tensor
) -> tuple[torch.Tensor, dict]:
    """Gaussian NLL (per axis) of the corrected error plus the inlier BCE; and statistics."""
    corr = torch.clamp(out[:, :2], -MAX_CORRECTION, MAX_CORRECTION)
    logvar = torch.clamp(out[:, 2:4], -8.0, 8.0)
    lk_err = torch.linalg.norm(residual, dim=1)
    inlier = visible & (lk_err < INLIER_PX)
    use = visible & (lk_err < NLL_PX)
    e = residual - corr
    nll = 0.5 * (e * e * torch.exp(-logvar) + logvar).sum(dim=1)
    nll = nll[use].mean() if bool(use.any()) else out.sum() * 0.0
    bce = torch.nn.functional.binary_cross_entropy_with_logits(out[:, 4], inlier.float())
    loss = nll + bce
    with torch.no_grad():
        stats = {
            "loss": float(loss),
            "nll": float(nll),
            "bce": float(bce),
            "epe_lk": float(lk_err[inlier].mean()) if bool(inlier.any()) else 0.0,
            "epe": float(torch.linalg.norm(e, dim=1)[inlier].mean()) if bool(inlier.any()) else 0.0,
        }
    return loss, stats


def evaluate(model: HeadModel, data: EdgeData, sigma: float = 0.5) -> dict:
    """Held-out figures: endpoint errors of LK and LK + head on the inliers, NLL, calibration."""
    out = model(data.feats)
    corr, logvar, weights, conf = decode(out, sigma)
    lk_err = np.hypot(*data.residual.T)
    inlier = data.visible & (lk_err < INLIER_PX)
    use = data.visible & (lk_err < NLL_PX)
    e = data.residual - corr
    err = np.hypot(*e.T)
    nll = 0.5 * (e * e * np.exp(-logvar) + logvar).sum(axis=1)
    z = e[use] * np.exp(-0.5 * logvar[use])
    p = 1.0 / (1.0 + np.exp(-np.clip(out[:, 4], -30, 30)))
    pred = p > 0.5
    return {
        "edges": int(len(err)),
        "inliers": int(inlier.sum()),
        "epe_lk": float(lk_err[inlier].mean()),
        "epe_head": float(err[inlier].mean()),
        "median_epe_lk": float(np.median(lk_err[inlier])),
        "median_epe_head": float(np.median(err[inlier])),
        "nll": float(nll[use].mean()),
        "z_std": [float(v) for v in z.std(axis=0)],  # 1 if the variances are calibrated
        "inlier_accuracy": float((pred == inlier).mean()),
        "inlier_precision": float(inlier[pred].mean()) if pred.any() else 0.0,
    }


def cached_edges(
    out: Path,
    name: str,
    seeds: list[int],
    hosts: int,
    seed: int,
    size: tuple[int, int] = (640, 480),
    points: int = 160,
) -> EdgeData:
    """Edges of ``seeds`` from ``out`` (generated and saved on first use)."""
    w, h = size
    tag = f"s{'-'.join(map(str, seeds))}-h{hosts}-r{seed}-{w}x{h}-p{points}"
    path = out / f"edges-{name}-{tag}.npz"
    if path.is_file():
        return load_edges(path)
    out.mkdir(parents=True, exist_ok=True)
    data = generate(seeds, hosts, seed=seed, size=size, points=points)
    save_edges(path, data)
    return data


def train_head(
    train: EdgeData,
    heldout: EdgeData,
    out: Path,
    steps: int,
    batch: int = 2048,
    lr: float = 2e-3,
    seed: int = 0,
    hidden: int = 64,
    eval_every: int = 1,
    minutes: float = 20.0,
    meta: dict | None = None,
) -> HeadModel:
    """Train (resuming from ``out/head_last.pt``), logging every step to ``out/head_log.csv``."""
    torch.manual_seed(seed)
    last = out / "head_last.pt"
    mean, scale = standardization(train.feats)
    net = HeadNet(mean, scale, hidden)
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    step, log = 0, []
    if last.is_file():
        state = torch.load(last, weights_only=False)
        net.load_state_dict(state["net"])
        opt.load_state_dict(state["opt"])
        step, log = int(state["step"]), list(state["log"])
    feats = torch.from_numpy(train.feats)
    residual = torch.from_numpy(train.residual)
    visible = torch.from_numpy(train.visible)
    meta = dict(meta or {})
    t0 = time.perf_counter()
    last_save = t0
    while step < steps and time.perf_counter() - t0 < 60.0 * minutes:
        g = torch.Generator().manual_seed(seed * 100003 + step)
        idx = torch.randint(len(feats), (batch,), generator=g)
        for group in opt.param_groups:
            group["lr"] = lr * 0.5 * (1.0 + np.cos(np.pi * step / steps))
        loss, stats = head_loss(net(feats[idx]), residual[idx], visible[idx])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        step += 1
        row = {"step": step, **stats}
        if step % eval_every == 0 or step == steps:
            with torch.no_grad():
                held = evaluate(net.export(meta), heldout)
            row.update({f"heldout_{k}": held[k] for k in ("epe_lk", "epe_head", "nll")})
        log.append(row)
        if time.perf_counter() - last_save > 120.0 or step == steps:
            _save_state(last, net, opt, step, log)
            last_save = time.perf_counter()
    _save_state(last, net, opt, step, log)
    write_log(out / "head_log.csv", log)
    return net.export({**meta, "steps": step})


def _save_state(path: Path, net: HeadNet, opt, step: int, log: list[dict]) -> None:
    with atomic_open(path, "wb") as handle:
        torch.save(
            {"net": net.state_dict(), "opt": opt.state_dict(), "step": step, "log": log}, handle
        )


def write_log(path: Path, log: list[dict]) -> None:
    """One CSV row per step (held-out columns empty between evaluations)."""
    cols = [
        "step",
        "loss",
        "nll",
        "bce",
        "epe_lk",
        "epe",
        "heldout_epe_lk",
        "heldout_epe_head",
        "heldout_nll",
    ]
    lines = [",".join(cols)]
    for row in log:
        lines.append(",".join("" if row.get(c) is None else f"{row[c]:.5g}" for c in cols))
    with atomic_open(path, "w") as handle:
        handle.write("\n".join(lines) + "\n")


def dump_meta(meta: dict) -> str:
    return json.dumps(meta, indent=1, sort_keys=True)
