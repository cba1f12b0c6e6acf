"""Image losses and metrics of the mapper: L1, SSIM, PSNR and the scale regularizer."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor

_C1 = 0.01**2
_C2 = 0.03**2


def _window(
    size: int, sigma: float, channels: int, dtype: torch.dtype, device: torch.device | None = None
) -> tuple[Tensor, Tensor]:
    """The separable Gaussian window: (C, 1, 1, size) and (C, 1, size, 1) kernels."""
    x = torch.arange(size, dtype=dtype, device=device) - (size - 1) / 2
    g = torch.exp(-(x**2) / (2 * sigma**2))
    g = g / g.sum()
    row = g.reshape(1, 1, 1, size).expand(channels, 1, 1, size).contiguous()
    return row, row.reshape(channels, 1, size, 1)


def _blur(x: Tensor, window: tuple[Tensor, Tensor]) -> Tensor:
    c = x.shape[1]
    return F.conv2d(F.conv2d(x, window[0], groups=c), window[1], groups=c)


def ssim(a: Tensor, b: Tensor, size: int = 11, sigma: float = 1.5) -> Tensor:
    """Mean SSIM of two (H, W, C) images in [0, 1] (Gaussian window, as 3DGS; valid region).

    The 2D window is applied as two 1D convolutions (it is separable).
    """
    x = a.permute(2, 0, 1)[None]
    y = b.permute(2, 0, 1)[None]
    c = x.shape[1]
    # the five local moments in one pass: x, y, x^2, y^2, xy stacked along channels
    window = _window(size, sigma, 5 * c, a.dtype, a.device)
    stats = _blur(torch.cat([x, y, x * x, y * y, x * y], dim=1), window)
    mu_x, mu_y, exx, eyy, exy = stats.split(c, dim=1)
    sxx = exx - mu_x**2
    syy = eyy - mu_y**2
    sxy = exy - mu_x * mu_y
    num = (2 * mu_x * mu_y + _C1) * (2 * sxy + _C2)
    den = (mu_x**2 + mu_y**2 + _C1) * (sxx + syy + _C2)
    return (num / den).mean()


def l1(a: Tensor, b: Tensor) -> Tensor:
    return (a - b).abs().mean()


def photometric_loss(render: Tensor, image: Tensor, ssim_weight: float = 0.2) -> Tensor:
    """The paper's colour loss: (1 - lambda) L1 + lambda (1 - SSIM)."""
    return (1.0 - ssim_weight) * l1(render, image) + ssim_weight * (1.0 - ssim(render, image))


def scale_penalty(scales: Tensor, threshold: float, unit: float = 1.0) -> Tensor:
    """Mean over Gaussians of the squared excess of each scale over ``threshold``, in ``unit``s."""
    if scales.numel() == 0:
        return scales.sum()
    excess = torch.relu(scales - threshold) / unit
    return (excess**2).sum(dim=1).mean()


def psnr(a: Tensor, b: Tensor) -> float:
    """PSNR in dB of two images in [0, 1]."""
    mse = float(((a - b) ** 2).mean())
    return float("inf") if mse <= 0 else -10.0 * math.log10(mse)
