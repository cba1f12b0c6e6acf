"""Building blocks of the patch network, in plain torch (no torch_scatter, no CUDA extensions).

The module layout follows DPVO's (princeton-vl/DPVO, dpvo/extractor.py and dpvo/blocks.py) so
that parameter names and shapes match its released checkpoint; the code is written anew.
"""

from __future__ import annotations

import torch
from torch import nn


def _norm(kind: str, channels: int) -> nn.Module:
    """'instance' (no affine parameters, like DPVO's feature encoder) or 'none'."""
    if kind == "instance":
        return nn.InstanceNorm2d(channels)
    if kind == "none":
        return nn.Sequential()
    raise ValueError(f"unknown norm {kind!r}")


class ResidualBlock(nn.Module):
    """Two 3x3 convolutions with a residual connection (1x1 projection when strided)."""

    def __init__(self, in_planes: int, planes: int, norm: str, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(in_planes, planes, kernel_size=3, padding=1, stride=stride)
        self.conv2 = nn.Conv2d(planes, planes, kernel_size=3, padding=1)
        self.relu = nn.ReLU(inplace=True)
        self.norm1 = _norm(norm, planes)
        self.norm2 = _norm(norm, planes)
        self.downsample: nn.Module | None = None
        if stride != 1:
            self.norm3 = _norm(norm, planes)
            self.downsample = nn.Sequential(
                nn.Conv2d(in_planes, planes, kernel_size=1, stride=stride), self.norm3
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.relu(self.norm1(self.conv1(x)))
        y = self.relu(self.norm2(self.conv2(y)))
        if self.downsample is not None:
            x = self.downsample(x)
        return self.relu(x + y)


class Encoder(nn.Module):
    """Quarter-resolution encoder (DPVO's BasicEncoder4): 7x7/2 stem, two residual stages."""

    def __init__(self, output_dim: int, norm: str, dim: int = 32):
        super().__init__()
        self.norm1 = _norm(norm, dim)
        self.conv1 = nn.Conv2d(3, dim, kernel_size=7, stride=2, padding=3)
        self.relu1 = nn.ReLU(inplace=True)
        self.layer1 = nn.Sequential(ResidualBlock(dim, dim, norm), ResidualBlock(dim, dim, norm))
        self.layer2 = nn.Sequential(
            ResidualBlock(dim, 2 * dim, norm, stride=2), ResidualBlock(2 * dim, 2 * dim, norm)
        )
        self.conv2 = nn.Conv2d(2 * dim, output_dim, kernel_size=1)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(N, 3, H, W) -> (N, output_dim, ceil(H/4), ceil(W/4))."""
        x = self.relu1(self.norm1(self.conv1(x)))
        return self.conv2(self.layer2(self.layer1(x)))


class _ClipGradient(torch.autograd.Function):
    """Identity forward; backward zeroes NaNs and clamps the gradient to +-0.01."""

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        return x.view_as(x)

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        grad = torch.nan_to_num(grad, nan=0.0, posinf=0.0, neginf=0.0)
        return grad.clamp(-0.01, 0.01)


class GradientClip(nn.Module):
    """Parameter-free gradient clamp placed before the network's outputs (as in DPVO)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return _ClipGradient.apply(x)


class GatedResidual(nn.Module):
    """x + sigmoid(gate(x)) * mlp(x)."""

    def __init__(self, dim: int):
        super().__init__()
        self.gate = nn.Sequential(nn.Linear(dim, dim), nn.Sigmoid())
        self.res = nn.Sequential(nn.Linear(dim, dim), nn.ReLU(inplace=True), nn.Linear(dim, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.gate(x) * self.res(x)


def group_softmax(x: torch.Tensor, groups: torch.Tensor, count: int) -> torch.Tensor:
    """Softmax of ``x`` (E, D) over the rows sharing a group id (``groups`` (E,) in [0, count))."""
    index = groups[:, None].expand_as(x)
    peak = torch.full((count, x.shape[1]), -torch.inf, dtype=x.dtype, device=x.device)
    peak = peak.scatter_reduce(0, index, x, reduce="amax", include_self=True)
    e = torch.exp(x - peak[groups])
    total = torch.zeros((count, x.shape[1]), dtype=x.dtype, device=x.device).index_add(0, groups, e)
    return e / total[groups]


class SoftAgg(nn.Module):
    """Soft (attention-weighted) aggregation of edge features within groups, broadcast back."""

    def __init__(self, dim: int):
        super().__init__()
        self.f = nn.Linear(dim, dim)
        self.g = nn.Linear(dim, dim)
        self.h = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, ids: torch.Tensor) -> torch.Tensor:
        """``x`` (E, D); ``ids`` (E,) any integer labels of the groups."""
        _, groups = torch.unique(ids, return_inverse=True)
        count = int(groups.max()) + 1 if len(groups) else 0
        w = group_softmax(self.g(x), groups, count)
        y = torch.zeros((count, x.shape[1]), dtype=x.dtype, device=x.device)
        y = y.index_add(0, groups, self.f(x) * w)
        return self.h(y)[groups]


def temporal_neighbours(kk: torch.Tensor, jj: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """For each edge, the edge of the same patch with the previous / next target frame (or -1).

    Edges are grouped by patch ``kk`` and ordered by target ``jj`` (ties in input order).
    """
    n = len(kk)
    prev = torch.full((n,), -1, dtype=torch.long, device=kk.device)
    nxt = prev.clone()
    if n == 0:
        return prev, nxt
    order = torch.argsort(jj, stable=True)
    order = order[torch.argsort(kk[order], stable=True)]
    same = kk[order[1:]] == kk[order[:-1]]
    prev[order[1:][same]] = order[:-1][same]
    nxt[order[:-1][same]] = order[1:][same]
    return prev, nxt
