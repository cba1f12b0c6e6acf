"""The Gaussian map: parameters, their Adam state, and each Gaussian's anchor keyframe.

Parameters are kept raw (means, wxyz quaternions, log scales, opacity logits, RGB colours
without spherical harmonics); ``activated()`` gives what the rasterizer takes. Every Gaussian
remembers the keyframe that created it; ``follow_poses`` moves the Gaussians of keyframes whose
pose estimate changed (after a loop closure) rigidly with that change.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from mgslam.mapping.ply import write_ply

PARAMS = ("means", "quats", "log_scales", "opacity_logits", "colours")


@dataclass
class MapSnapshot:
    """Activated, detached copies of the map's parameters (safe to render from another thread)."""

    means: Tensor
    quats: Tensor
    scales: Tensor
    opacities: Tensor
    colours: Tensor

    def __len__(self) -> int:
        return len(self.means)


def rotmat_to_quat(rot: np.ndarray) -> np.ndarray:
    """wxyz quaternion of a rotation matrix."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(rot).as_quat()
    return np.array([w, x, y, z])


def quat_multiply(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton products a * b of wxyz quaternions (broadcasting)."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        dim=-1,
    )


class GaussianMap:
    """N Gaussians with Adam moments; learning rates per parameter group."""

    def __init__(
        self,
        lrs: Mapping[str, float],
        betas: tuple[float, float] = (0.9, 0.999),
        device: torch.device | str = "cpu",
    ):
        self.lrs = dict(lrs)
        self.betas = betas
        self.device = torch.device(device)
        dev = self.device
        self.params: dict[str, Tensor] = {
            "means": torch.zeros(0, 3, device=dev),
            "quats": torch.zeros(0, 4, device=dev),
            "log_scales": torch.zeros(0, 3, device=dev),
            "opacity_logits": torch.zeros(0, device=dev),
            "colours": torch.zeros(0, 3, device=dev),
        }
        # the keyframe that created each Gaussian
        self.anchor = torch.zeros(0, dtype=torch.long, device=dev)
        self._m = {k: torch.zeros_like(v) for k, v in self.params.items()}
        self._v = {k: torch.zeros_like(v) for k, v in self.params.items()}
        self.steps = 0

    def __len__(self) -> int:
        return len(self.anchor)

    # content ----------------------------------------------------------------------------------
    def add(
        self,
        means: Tensor,
        scales: Tensor,
        colours: Tensor,
        anchor: int,
        opacity: float = 0.5,
        quats: Tensor | None = None,
    ) -> None:
        """Append Gaussians created by keyframe ``anchor``."""
        n = len(means)
        if n == 0:
            return
        dev = self.device
        if quats is None:
            quats = torch.zeros(n, 4)
            quats[:, 0] = 1.0
        logit = float(np.log(opacity / (1.0 - opacity)))
        new = {
            "means": means.to(dev).float(),
            "quats": quats.to(dev).float(),
            "log_scales": torch.log(scales.to(dev).float().clamp_min(1e-8)),
            "opacity_logits": torch.full((n,), logit, device=dev),
            "colours": colours.to(dev).float().clamp(0, 1),
        }
        for k, v in new.items():
            self.params[k] = torch.cat([self.params[k].detach(), v])
            self._m[k] = torch.cat([self._m[k], torch.zeros_like(v)])
            self._v[k] = torch.cat([self._v[k], torch.zeros_like(v)])
        made_by = torch.full((n,), int(anchor), dtype=torch.long, device=dev)
        self.anchor = torch.cat([self.anchor, made_by])

    def add_raw(self, params: Mapping[str, Tensor], anchor: int) -> None:
        """Append Gaussians given as raw parameters (``PARAMS``, as ``save_ply`` writes them)."""
        n = len(params["means"])
        for k in PARAMS:
            v = params[k].to(self.device).float()
            self.params[k] = torch.cat([self.params[k].detach(), v])
            self._m[k] = torch.cat([self._m[k], torch.zeros_like(v)])
            self._v[k] = torch.cat([self._v[k], torch.zeros_like(v)])
        made_by = torch.full((n,), int(anchor), dtype=torch.long, device=self.device)
        self.anchor = torch.cat([self.anchor, made_by])

    def keep(self, mask: Tensor) -> int:
        """Keep only the Gaussians where ``mask``; returns how many were removed."""
        removed = int((~mask).sum())
        if removed:
            for k in PARAMS:
                self.params[k] = self.params[k].detach()[mask]
                self._m[k] = self._m[k][mask]
                self._v[k] = self._v[k][mask]
            self.anchor = self.anchor[mask]
        return removed

    def duplicate(self, mask: Tensor) -> None:
        """Append copies of the Gaussians where ``mask`` (same anchors, fresh Adam moments)."""
        for k in PARAMS:
            v = self.params[k].detach()
            self.params[k] = torch.cat([v, v[mask]])
            self._m[k] = torch.cat([self._m[k], torch.zeros_like(v[mask])])
            self._v[k] = torch.cat([self._v[k], torch.zeros_like(v[mask])])
        self.anchor = torch.cat([self.anchor, self.anchor[mask]])

    def prune(self, min_opacity: float) -> int:
        """Remove Gaussians whose opacity fell below ``min_opacity``."""
        return self.keep(torch.sigmoid(self.params["opacity_logits"].detach()) >= min_opacity)

    def follow_poses(self, old: Mapping[int, np.ndarray], new: Mapping[int, np.ndarray]) -> int:
        """Move each anchor keyframe's Gaussians by its pose change new @ old^-1; returns moved."""
        moved = 0
        for kf, pose in new.items():
            if kf not in old:
                continue
            delta = np.asarray(pose) @ np.linalg.inv(np.asarray(old[kf]))
            if np.abs(delta - np.eye(4)).max() < 1e-9:
                continue
            sel = self.anchor == kf
            if not bool(sel.any()):
                continue
            dev = self.device
            rot = torch.as_tensor(delta[:3, :3], dtype=torch.float32, device=dev)
            t = torch.as_tensor(delta[:3, 3], dtype=torch.float32, device=dev)
            q = torch.as_tensor(rotmat_to_quat(delta[:3, :3]), dtype=torch.float32, device=dev)
            with torch.no_grad():
                self.params["means"][sel] = self.params["means"][sel] @ rot.T + t
                self.params["quats"][sel] = quat_multiply(q, self.params["quats"][sel])
                self._m["means"][sel] = self._m["means"][sel] @ rot.T
            moved += int(sel.sum())
        return moved

    # optimization -----------------------------------------------------------------------------
    def leaves(self) -> dict[str, Tensor]:
        """The parameters as fresh leaf tensors requiring gradients."""
        self.params = {k: v.detach().requires_grad_(True) for k, v in self.params.items()}
        return self.params

    def activated(self, params: Mapping[str, Tensor] | None = None) -> dict[str, Tensor]:
        p = self.params if params is None else params
        return {
            "means": p["means"],
            "quats": p["quats"],
            "scales": torch.exp(p["log_scales"]),
            "opacities": torch.sigmoid(p["opacity_logits"]),
            "colours": p["colours"],
        }

    @torch.no_grad()
    def step(self, lr_scale: float = 1.0) -> None:
        """One Adam step on the gradients held by the leaf parameters, every learning rate times
        ``lr_scale``; colours stay in [0, 1]."""
        self.steps += 1
        b1, b2 = self.betas
        c1 = 1.0 - b1**self.steps
        c2 = 1.0 - b2**self.steps
        for k, p in self.params.items():
            if p.grad is None or self.lrs.get(k, 0.0) == 0.0:
                continue
            g = p.grad
            self._m[k].mul_(b1).add_(g, alpha=1 - b1)
            self._v[k].mul_(b2).addcmul_(g, g, value=1 - b2)
            denom = (self._v[k] / c2).sqrt_().add_(1e-15)
            p.addcdiv_(self._m[k], denom, value=-self.lrs[k] * lr_scale / c1)
            p.grad = None
        self.params["colours"].clamp_(0.0, 1.0)

    # outputs ----------------------------------------------------------------------------------
    def snapshot(self) -> MapSnapshot:
        with torch.no_grad():
            a = self.activated({k: v.detach().clone() for k, v in self.params.items()})
        return MapSnapshot(**a)

    def save_ply(self, path: str) -> None:
        p = {k: v.detach().cpu().numpy() for k, v in self.params.items()}
        q = p["quats"] / np.maximum(np.linalg.norm(p["quats"], axis=1, keepdims=True), 1e-12)
        write_ply(path, p["means"], q, p["log_scales"], p["opacity_logits"], p["colours"])
