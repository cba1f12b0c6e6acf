"""The patch network: DPVO's architecture (feature/context encoders, correlation, update operator).

``PatchNet(PatchNetConfig())`` has the parameter names and shapes of DPVO's released ``dpvo.pth``
(after stripping its ``module.`` prefix); smaller variants (``PatchNetConfig.small()``) keep the
same interface. Coordinates inside the network are in feature-map pixels (image pixels / 4).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

from mgslam.frontend.patchnet.blocks import (
    Encoder,
    GatedResidual,
    GradientClip,
    SoftAgg,
    temporal_neighbours,
)
from mgslam.frontend.patchnet.correlation import correlate, extract_patches, sample

RES = 4  # feature maps are a quarter of the image resolution


@dataclass(frozen=True)
class PatchNetConfig:
    """Sizes of the network; the defaults are DPVO's."""

    dim: int = 384  # hidden state / context width
    feature_dim: int = 128  # correlation feature width
    encoder_dim: int = 32  # base width of both encoders
    patch_size: int = 3
    radius: int = 3  # correlation radius (7x7 window)
    levels: tuple[int, ...] = (1, 4)  # correlation pyramid: average-pooling factors

    @classmethod
    def small(cls) -> PatchNetConfig:
        """A CPU-trainable variant with the same interface."""
        return cls(dim=96, feature_dim=32, encoder_dim=16)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["levels"] = list(self.levels)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> PatchNetConfig:
        d = dict(d)
        d["levels"] = tuple(d.get("levels", (1, 4)))
        return cls(**d)

    @property
    def corr_dim(self) -> int:
        return len(self.levels) * (2 * self.radius + 1) ** 2 * self.patch_size**2


class Patchifier(nn.Module):
    """Feature (``fnet``, instance-normalised) and context (``inet``) encoders."""

    def __init__(self, cfg: PatchNetConfig):
        super().__init__()
        self.fnet = Encoder(cfg.feature_dim, "instance", cfg.encoder_dim)
        self.inet = Encoder(cfg.dim, "none", cfg.encoder_dim)

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``images`` (N, 3, H, W) in [0, 255] -> feature and context maps at 1/4 resolution."""
        x = 2.0 * (images / 255.0) - 0.5  # DPVO's input normalisation
        return self.fnet(x) / 4.0, self.inet(x) / 4.0


class Update(nn.Module):
    """The recurrent update operator: per edge a flow delta (2) and a confidence (2)."""

    def __init__(self, cfg: PatchNetConfig):
        super().__init__()
        dim = cfg.dim
        self.c1 = nn.Sequential(nn.Linear(dim, dim), nn.ReLU(inplace=True), nn.Linear(dim, dim))
        self.c2 = nn.Sequential(nn.Linear(dim, dim), nn.ReLU(inplace=True), nn.Linear(dim, dim))
        self.norm = nn.LayerNorm(dim, eps=1e-3)
        self.agg_kk = SoftAgg(dim)
        self.agg_ij = SoftAgg(dim)
        self.gru = nn.Sequential(
            nn.LayerNorm(dim, eps=1e-3),
            GatedResidual(dim),
            nn.LayerNorm(dim, eps=1e-3),
            GatedResidual(dim),
        )
        self.corr = nn.Sequential(
            nn.Linear(cfg.corr_dim, dim),
            nn.ReLU(inplace=True),
            nn.Linear(dim, dim),
            nn.LayerNorm(dim, eps=1e-3),
            nn.ReLU(inplace=True),
            nn.Linear(dim, dim),
        )
        self.d = nn.Sequential(nn.ReLU(inplace=False), nn.Linear(dim, 2), GradientClip())
        self.w = nn.Sequential(
            nn.ReLU(inplace=False), nn.Linear(dim, 2), GradientClip(), nn.Sigmoid()
        )

    def forward(
        self,
        net: torch.Tensor,
        inp: torch.Tensor,
        corr: torch.Tensor,
        ii: torch.Tensor,
        jj: torch.Tensor,
        kk: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One step over the edges (host ``ii``, target ``jj``, patch ``kk``), all (E,).

        ``net`` (E, dim) hidden state, ``inp`` (E, dim) patch context, ``corr`` (E, corr_dim).
        Returns the new hidden state, the delta (E, 2) in feature pixels and weights (E, 2).
        """
        net = self.norm(net + inp + self.corr(corr))
        prev, nxt = temporal_neighbours(kk, jj)
        zero = net.new_zeros((1, net.shape[1]))
        padded = torch.cat([net, zero])  # index -1 reads the zero row
        net = net + self.c1(padded[prev])
        padded = torch.cat([net, zero])
        net = net + self.c2(padded[nxt])
        net = net + self.agg_kk(net, kk)
        net = net + self.agg_ij(net, ii * 12345 + jj)
        net = self.gru(net)
        return net, self.d(net), self.w(net)


class PatchNet(nn.Module):
    """Encoders + update operator; the correlation needs no parameters."""

    def __init__(self, cfg: PatchNetConfig | None = None):
        super().__init__()
        self.cfg = cfg or PatchNetConfig()
        self.P = self.cfg.patch_size
        self.DIM = self.cfg.dim
        self.RES = RES
        self.patchify = Patchifier(self.cfg)
        self.update = Update(self.cfg)

    def encode(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(N, 3, H, W) images in [0, 255] -> fmap (N, feature_dim, h, w), imap (N, dim, h, w)."""
        return self.patchify(images)

    def pyramid(self, fmap: torch.Tensor) -> list[torch.Tensor]:
        """Correlation pyramid of feature maps (N, C, h, w): one average-pooled map per level."""
        return [
            fmap if s == 1 else nn.functional.avg_pool2d(fmap, s, stride=s) for s in self.cfg.levels
        ]

    def patch_features(
        self, fmap: torch.Tensor, imap: torch.Tensor, centres: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Patch features (M, C, P, P) and contexts (M, dim) of one frame at ``centres`` (M, 2).

        ``fmap`` (C, h, w) and ``imap`` (dim, h, w); ``centres`` in feature pixels.
        """
        gmap = extract_patches(fmap, centres, self.P)
        ctx = sample(imap, centres).T
        return gmap, ctx

    def correlation(
        self,
        gmap: torch.Tensor,
        pyramid: list[torch.Tensor],
        frames: torch.Tensor,
        coords: torch.Tensor,
    ) -> torch.Tensor:
        """(E, corr_dim) correlation features in DPVO's layout (dx, dy, row, col, level).

        ``gmap`` (E, C, P, P) per-edge patch features; ``pyramid`` levels of the target maps
        (F, C, h_l, w_l); ``frames`` (E,) target index; ``coords`` (E, 2, P, P) feature pixels.
        """
        vols = [
            correlate(gmap, level, frames, coords / s, self.cfg.radius)
            for level, s in zip(pyramid, self.cfg.levels, strict=True)
        ]
        return torch.stack(vols, dim=-1).reshape(len(gmap), -1)

    def step(
        self,
        net: torch.Tensor,
        ctx: torch.Tensor,
        gmap: torch.Tensor,
        pyramid: list[torch.Tensor],
        frames: torch.Tensor,
        coords: torch.Tensor,
        ii: torch.Tensor,
        jj: torch.Tensor,
        kk: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Correlate at ``coords`` and run the update: (hidden, delta (E, 2), weight (E, 2))."""
        corr = self.correlation(gmap, pyramid, frames, coords)
        return self.update(net, ctx, corr, ii, jj, kk)
