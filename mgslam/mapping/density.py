"""Adaptive density control of the Gaussian map (in the manner of 3DGS).

Each training step adds every Gaussian's view-space positional gradient (the gradient of its
mean, converted to normalized image coordinates by the Gaussian's depth and the focal length)
to a running mean over the views that saw it. Every so many steps, Gaussians whose mean
gradient is large are cloned (small ones: a copy in place, which the optimizer pulls apart) or
split (large ones: two samples from the Gaussian at 1/1.6 of its scale); Gaussians that became
transparent, oversized in the world, or are needle-shaped beyond any use are removed, and the
count is held under a cap by dropping the least opaque.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from mgslam.mapping.gaussians import GaussianMap
from mgslam.mapping.rasterizer import quat_to_rotmat

SPLIT_SHRINK = 1.6  # 3DGS: split Gaussians take 1/1.6 of the parent's scale


@dataclass
class DensityConfig:
    grad_threshold: float = 1e-3  # mean view-space gradient (normalized coordinates) to densify
    clone_scale: float = 0.01  # largest scale (x scene depth) below which a Gaussian is cloned
    max_scale: float = 0.5  # Gaussians larger than this (x scene depth) are removed
    max_anisotropy: float = 20.0  # largest / smallest scale above which the penalty applies
    min_opacity: float = 0.005
    cap: int = 300_000  # most Gaussians the map may hold


@dataclass
class DensityStats:
    cloned: int = 0
    split: int = 0
    pruned_transparent: int = 0
    pruned_large: int = 0
    pruned_cap: int = 0
    rounds: int = 0


class DensityControl:
    """Gradient statistics of one map and the clone / split / prune rounds they drive."""

    def __init__(self, config: DensityConfig, generator: torch.Generator | None = None):
        self.cfg = config
        self.stats = DensityStats()
        self.generator = generator
        self._grad_sum = torch.zeros(0)
        self._count = torch.zeros(0)

    def _fit(self, n: int, device: torch.device) -> None:
        if len(self._grad_sum) != n or self._grad_sum.device != device:
            self._grad_sum = torch.zeros(n, device=device)
            self._count = torch.zeros(n, device=device)

    @torch.no_grad()
    def accumulate(self, gmap: GaussianMap, viewmat: Tensor, fx: float, width: int) -> None:
        """Add this step's view-space gradients (call after ``backward``, before the step)."""
        grad = gmap.params["means"].grad
        if grad is None:
            return
        self._fit(len(gmap), grad.device)
        means = gmap.params["means"].detach()
        z = (means @ viewmat[:3, :3].T + viewmat[:3, 3])[:, 2].clamp_min(1e-6)
        # d(normalized x)/d(mean) ~ (2 / width) * fx / z, so the gradient in normalized image
        # coordinates is the mean's gradient times z / fx * width / 2
        norm = grad.norm(dim=1) * z * (width / (2.0 * fx))
        seen = norm > 0
        self._grad_sum += torch.where(seen, norm, torch.zeros_like(norm))
        self._count += seen.float()

    @torch.no_grad()
    def round(self, gmap: GaussianMap, scene_depth: float, densify: bool = True) -> None:
        """One clone / split / prune round; resets the statistics."""
        c = self.cfg
        n = len(gmap)
        if n == 0:
            return
        self._fit(n, gmap.params["means"].device)
        self.stats.rounds += 1
        scales = torch.exp(gmap.params["log_scales"].detach())
        largest = scales.max(dim=1).values
        if densify and n < c.cap:
            mean_grad = self._grad_sum / self._count.clamp_min(1.0)
            hot = mean_grad >= c.grad_threshold
            room = c.cap - n
            small = hot & (largest <= c.clone_scale * scene_depth)
            big = hot & ~small
            small = _limit(small, mean_grad, room)
            big = _limit(big, mean_grad, max(0, room - int(small.sum())))
            self._clone(gmap, small)
            clones = big.new_zeros(len(gmap) - n)  # the clones just appended are not split
            self._split(gmap, torch.cat([big, clones]))
        self.stats.pruned_transparent += gmap.prune(c.min_opacity)
        scales = torch.exp(gmap.params["log_scales"].detach())
        self.stats.pruned_large += gmap.keep(scales.max(dim=1).values <= c.max_scale * scene_depth)
        self.hold_cap(gmap)
        self._grad_sum = torch.zeros(len(gmap), device=gmap.params["means"].device)
        self._count = torch.zeros_like(self._grad_sum)

    @torch.no_grad()
    def hold_cap(self, gmap: GaussianMap) -> None:
        """Drop the least opaque Gaussians beyond the cap."""
        if len(gmap) <= self.cfg.cap:
            return
        opacity = gmap.params["opacity_logits"].detach()
        keep = torch.zeros(len(gmap), dtype=torch.bool, device=opacity.device)
        keep[torch.topk(opacity, self.cfg.cap).indices] = True
        self.stats.pruned_cap += gmap.keep(keep)
        self._grad_sum = torch.zeros(0)

    def _clone(self, gmap: GaussianMap, mask: Tensor) -> None:
        if not bool(mask.any()):
            return
        gmap.duplicate(mask)
        self.stats.cloned += int(mask.sum())

    def _split(self, gmap: GaussianMap, mask: Tensor) -> None:
        if not bool(mask.any()):
            return
        p = gmap.params
        scales = torch.exp(p["log_scales"].detach()[mask])
        rot = quat_to_rotmat(p["quats"].detach()[mask])
        offsets = []
        for _ in range(2):
            noise = torch.randn(scales.shape, generator=self.generator).to(scales.device)
            offsets.append((rot @ (noise * scales)[..., None])[..., 0])
        shrink = torch.log(torch.tensor(SPLIT_SHRINK, device=scales.device))
        # the parent becomes the first child, a duplicate the second
        gmap.duplicate(mask)
        n_new = int(mask.sum())
        parents = torch.nonzero(mask).squeeze(1)
        children = torch.arange(len(gmap) - n_new, len(gmap), device=parents.device)
        means = gmap.params["means"].detach().clone()
        log_scales = gmap.params["log_scales"].detach().clone()
        means[parents] += offsets[0]
        means[children] += offsets[1]
        log_scales[parents] -= shrink
        log_scales[children] -= shrink
        gmap.params["means"] = means
        gmap.params["log_scales"] = log_scales
        self.stats.split += n_new


def _limit(mask: Tensor, score: Tensor, most: int) -> Tensor:
    """``mask`` reduced to its ``most`` highest-scoring entries."""
    count = int(mask.sum())
    if count <= most:
        return mask
    out = torch.zeros_like(mask)
    if most > 0:
        idx = torch.nonzero(mask).squeeze(1)
        out[idx[torch.topk(score[idx], most).indices]] = True
    return out


def anisotropy_penalty(scales: Tensor, max_ratio: float) -> Tensor:
    """Mean excess of each Gaussian's largest-to-smallest scale ratio over ``max_ratio``."""
    if scales.numel() == 0:
        return scales.sum()
    ratio = scales.max(dim=1).values / scales.min(dim=1).values.clamp_min(1e-12)
    return torch.relu(ratio - max_ratio).mean()
