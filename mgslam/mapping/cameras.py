"""What the map learns of each keyframe's camera: an exposure and a pose correction.

A real camera changes its exposure and white balance from frame to frame; the map models that
as an affine colour transform per keyframe, ``exp(gain) * rgb + bias`` (per channel, or one
gain and bias for all three), regularised towards identity. The tracker's keyframe poses are
refined by the photometric loss as a small camera-frame correction ``D`` (rotation vector and
translation), so the view matrix is ``D @ T_cw``, with a quadratic prior holding ``D`` near the
identity. Frames between keyframes take the exposure and the (world-frame) pose correction of
their nearest keyframe in time.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

EXPOSURE_MODES = ("none", "image", "channel")


def small_se3(xi: Tensor) -> Tensor:
    """4x4 rigid transform of a 6-vector (rotation vector, translation), differentiable at 0."""
    omega, v = xi[:3], xi[3:]
    theta2 = (omega * omega).sum()
    theta = torch.sqrt(theta2 + 1e-24)
    zero = omega.new_zeros(())
    k = torch.stack(
        [zero, -omega[2], omega[1], omega[2], zero, -omega[0], -omega[1], omega[0], zero]
    ).reshape(3, 3)
    small = theta2 < 1e-10
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / (theta2 + 1e-30))
    rot = torch.eye(3, dtype=xi.dtype, device=xi.device) + a * k + b * (k @ k)
    top = torch.cat([rot, v[:, None]], dim=1)
    bottom = torch.tensor([[0.0, 0.0, 0.0, 1.0]], dtype=xi.dtype, device=xi.device)
    return torch.cat([top, bottom], dim=0)


class CameraParams:
    """Per-view exposure and pose correction, with their own Adam optimizer."""

    def __init__(
        self,
        exposure: str = "channel",
        refine_poses: bool = True,
        lr_exposure: float = 0.01,
        lr_rotation: float = 1e-3,
        lr_translation: float = 1e-3,
        device: torch.device | str = "cpu",
    ):
        if exposure not in EXPOSURE_MODES:
            raise ValueError(f"exposure must be one of {EXPOSURE_MODES}, not {exposure!r}")
        self.exposure_mode = exposure
        self.refine_poses = refine_poses
        self.lrs = (lr_exposure, lr_rotation, lr_translation)
        self.device = torch.device(device)
        self.frames: list[int] = []
        self.timestamps: list[float] = []
        self._index: dict[int, int] = {}
        self.exposure = torch.zeros(0, 6, device=self.device)  # gain (3), bias (3)
        # pose corrections in units of one learning-rate step (Adam steps each by about 1)
        self.delta = torch.zeros(0, 6, dtype=torch.float64, device=self.device)
        self._optim: torch.optim.Optimizer | None = None
        self.unit = 1.0  # the scene depth: translations are relative to it

    def __len__(self) -> int:
        return len(self.frames)

    def add(self, frame: int, timestamp: float) -> None:
        if frame in self._index:
            return
        self._index[frame] = len(self.frames)
        self.frames.append(frame)
        self.timestamps.append(float(timestamp))
        dev = self.device
        self.exposure = torch.cat([self.exposure.detach(), torch.zeros(1, 6, device=dev)])
        self.delta = torch.cat(
            [self.delta.detach(), torch.zeros(1, 6, dtype=torch.float64, device=dev)]
        )
        self._optim = None  # rebuilt with the new rows on the next step

    def index(self, frame: int) -> int:
        return self._index[frame]

    # use in a training step --------------------------------------------------------------------
    def leaves(self) -> None:
        """Make the parameters leaves of the next graph (their optimizer rebuilt if needed)."""
        if self._optim is None:
            self.exposure = self.exposure.detach().requires_grad_(self.exposure_mode != "none")
            self.delta = self.delta.detach().requires_grad_(self.refine_poses)
            groups: list[dict[str, Any]] = []
            if self.exposure_mode != "none":
                groups.append({"params": [self.exposure], "lr": self.lrs[0]})
            if self.refine_poses:
                groups.append({"params": [self.delta], "lr": 1.0})
            self._optim = torch.optim.Adam(groups) if groups else None
            self._base_lrs = [g["lr"] for g in groups]

    def _xi(self, i: int | list[int]) -> Tensor:
        """Pose corrections (rotation vector rad, translation) of the views ``i``."""
        _, rot, trans = self.lrs
        scale = self.delta.new_tensor([rot] * 3 + [trans * self.unit] * 3)
        return self.delta[i] * scale

    def viewmat(self, frame: int, pose: np.ndarray) -> Tensor:
        """World-to-camera 4x4 (float32) of keyframe ``frame`` at camera-to-world ``pose``."""
        base = torch.as_tensor(np.linalg.inv(pose), dtype=torch.float64, device=self.device)
        if not self.refine_poses or frame not in self._index:
            return base.float()
        return (small_se3(self._xi(self._index[frame])) @ base).float()

    def expose(self, rgb: Tensor, frame: int) -> Tensor:
        """The rendered ``rgb`` (H, W, 3) as keyframe ``frame``'s camera records it."""
        if self.exposure_mode == "none" or frame not in self._index:
            return rgb
        return apply_exposure(rgb, self.exposure[self._index[frame]], self.exposure_mode)

    def prior(self, frames: Sequence[int], exposure_weight: float, pose_weight: float) -> Tensor:
        """Quadratic pull of the given views' exposures and corrections towards identity (pose
        translations in units of the scene depth)."""
        idx = [self._index[f] for f in frames if f in self._index]
        total = self.exposure.new_zeros(())
        if not idx:
            return total
        if self.exposure_mode != "none":
            total = total + exposure_weight * (self.exposure[idx] ** 2).sum()
        if self.refine_poses:
            d = self._xi(idx)
            scaled = torch.cat([d[:, :3], d[:, 3:] / self.unit], dim=1)
            total = total + pose_weight * (scaled**2).sum().float()
        return total

    def step(self, lr_scale: float = 1.0) -> None:
        if self._optim is None:
            return
        for group, base in zip(self._optim.param_groups, self._base_lrs, strict=True):
            group["lr"] = base * lr_scale
        self._optim.step()
        self._optim.zero_grad(set_to_none=True)

    def set_correction(self, frame: int, correction: np.ndarray) -> None:
        """Start keyframe ``frame``'s pose correction at the 4x4 camera-frame ``correction``."""
        import cv2

        rvec, _ = cv2.Rodrigues(np.asarray(correction[:3, :3], dtype=np.float64))
        xi = np.concatenate([rvec.ravel(), correction[:3, 3]])
        _, rot, trans = self.lrs
        scale = np.array([rot] * 3 + [trans * self.unit] * 3)
        with torch.no_grad():
            self.delta = self.delta.detach().clone()
            self.delta[self._index[frame]] = torch.as_tensor(xi / scale, dtype=torch.float64)
        self._optim = None

    def set_exposure(self, frame: int, gain: np.ndarray, bias: np.ndarray) -> None:
        """Start keyframe ``frame``'s exposure at per-channel ``gain`` and ``bias``."""
        row = np.concatenate([np.log(np.maximum(gain, 1e-6)), bias]).astype(np.float32)
        if self.exposure_mode == "image":
            row = np.array([row[0]] * 3 + [row[3]] * 3, dtype=np.float32)
        with torch.no_grad():
            self.exposure = self.exposure.detach().clone()
            self.exposure[self._index[frame]] = torch.as_tensor(row)
        self._optim = None

    # results ----------------------------------------------------------------------------------
    def refined_pose(self, frame: int, pose: np.ndarray) -> np.ndarray:
        """Camera-to-world pose of keyframe ``frame`` with its correction applied."""
        if frame not in self._index:
            return np.asarray(pose, dtype=np.float64)
        d = small_se3(self._xi(self._index[frame]).detach()).cpu().numpy()
        return np.asarray(pose, dtype=np.float64) @ np.linalg.inv(d)

    def gains_biases(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-view (V, 3) gains (multiplicative) and biases, as applied to the renders."""
        e = self.exposure.detach().cpu().numpy().astype(np.float64)
        if self.exposure_mode == "image":
            e = np.concatenate([np.repeat(e[:, :1], 3, 1), np.repeat(e[:, 3:4], 3, 1)], axis=1)
        if self.exposure_mode == "none":
            e = np.zeros_like(e)
        return np.exp(e[:, :3]), e[:, 3:]

    def records(self) -> list[dict[str, Any]]:
        gains, biases = self.gains_biases()
        return [
            {"frame": f, "timestamp": t, "gain": g.tolist(), "bias": b.tolist()}
            for f, t, g, b in zip(self.frames, self.timestamps, gains, biases, strict=True)
        ]


def apply_exposure(rgb: Tensor, params: Tensor, mode: str) -> Tensor:
    """``exp(gain) * rgb + bias`` with ``params`` = (gain (3), bias (3)); ``image`` mode uses the
    first gain and bias for every channel."""
    if mode == "image":
        return torch.exp(params[0]) * rgb + params[3]
    return torch.exp(params[:3]) * rgb + params[3:]


def nearest_index(timestamps: Sequence[float] | np.ndarray, t: float) -> int:
    """Index of the timestamp nearest to ``t`` (ties: the earlier)."""
    ts = np.asarray(timestamps, dtype=np.float64)
    return int(np.argmin(np.abs(ts - t)))
