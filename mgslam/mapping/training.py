"""The mapper's training: steps over keyframe views, the final refinement, the keyframe PSNR.

``MapTraining`` is the half of ``Mapper`` that optimizes: one step renders a view (its pose
correction applied), applies the view's exposure, and takes the photometric loss with the scale,
needle and camera priors; Gaussians, exposures and pose corrections step together, and density
control runs between steps where the budget asks for it.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from mgslam.device import torch_threads
from mgslam.mapping.budget import Budget, Phase
from mgslam.mapping.density import anisotropy_penalty
from mgslam.mapping.losses import photometric_loss, psnr, scale_penalty
from mgslam.mapping.rasterizer import RenderOutput, render
from mgslam.mapping.views import View, scaled_intrinsics


class MapTraining:
    """Training methods of ``Mapper`` (which holds the map, views, cameras and configuration)."""

    cfg: dict[str, Any]
    views: list[View]
    halt: Any  # threading.Event: set on an interrupt

    def refine(
        self,
        iterations: int,
        seconds: float = 0.0,
        progress: bool = False,
        on_step: Any = None,
    ) -> None:
        """Final refinement over random keyframes of the whole map, coarse to fine.

        The budget is ``seconds`` of wall time when positive, else ``iterations`` steps. The
        first ``1 - final_fine_fraction`` of it trains at 1/``final_downscale`` resolution, the
        rest at full resolution. The learning rates decay exponentially over the whole budget, from
        ``final_lr_start`` to ``final_lr_end`` times the configured ones. Density control runs
        every ``densify_every`` steps over the first ``densify_until`` of the budget.
        ``on_step(mapper, step, loss)`` is called after every step (a held-out check, a log).
        """
        if not self.views or (iterations <= 0 and seconds <= 0):
            return
        t = time.perf_counter()
        fine = float(self.cfg.get("final_fine_fraction", 1.0))
        coarse = int(self.cfg["final_downscale"])
        phases = [(coarse, 1.0 - fine), (1, fine)] if coarse > 1 else [(1, 1.0)]
        bar = tqdm(
            total=round(seconds) if seconds > 0 else iterations,
            desc="map refinement",
            unit="s" if seconds > 0 else "step",
            disable=not progress,
            file=sys.stderr,
            bar_format="{l_bar}{bar}| {n:.0f}/{total_fmt} [{elapsed}<{remaining}{postfix}]",
        )
        lr_start = float(self.cfg.get("final_lr_start", 1.0))
        ratio = float(self.cfg.get("final_lr_end", 1.0)) / lr_start
        budget = Budget(iterations, seconds, float(self.cfg["densify_until"]))
        with torch_threads(self._threads("final_threads")):  # tracking has ended
            try:
                for factor, share in phases:
                    if share <= 0:
                        continue
                    # this phase's share of the whole budget's exponential decay
                    decay = (
                        lr_start * ratio**budget.spent,
                        lr_start * ratio ** (budget.spent + share),
                    )
                    self._optimize(self.views, factor, budget.phase(share), bar, decay, on_step)
            finally:  # an interrupt keeps the map as it stands, and its counts
                bar.close()
                self.stats.final_s += time.perf_counter() - t
                self.stats.final_steps += budget.done
            self.stats.keyframe_psnr = self.keyframe_psnr()

    def _render_view(
        self, act: Mapping[str, torch.Tensor], frame: int, downscale: int
    ) -> RenderOutput:
        """Render Gaussians ``act`` (activated) as keyframe ``frame`` sees them (its pose
        correction applied; the exposure is not)."""
        intr = scaled_intrinsics(self.intr, downscale)
        return render(
            act["means"], act["quats"], act["scales"], act["opacities"], act["colours"],
            viewmat=self.cameras.viewmat(frame, self.poses[frame]),
            K=torch.as_tensor(intr.K, dtype=torch.float32, device=self.device),
            width=intr.width, height=intr.height, background=self.background,
        )  # fmt: skip

    def _optimize(
        self,
        views: list[View],
        downscale: int,
        budget: Phase,
        bar: Any = None,
        decay: tuple[float, float] = (1.0, 1.0),
        on_step: Any = None,
    ) -> int:
        """Train on random ``views`` until ``budget`` is spent, the learning rates times a factor
        going exponentially from ``decay[0]`` to ``decay[1]`` over it; returns the steps taken."""
        intr = scaled_intrinsics(self.intr, downscale)
        c = self.cfg
        unit = self.scene_depth or 1.0
        ssim_w, scale_w = float(c["ssim_weight"]), float(c["scale_weight"])
        aniso_w, aniso_max = float(c["anisotropy_weight"]), self.density.cfg.max_anisotropy
        exposure_w, pose_w = float(c["exposure_prior"]), float(c["pose_prior"])
        every = int(c["densify_every"])
        order: list[int] = []
        last = time.perf_counter()
        done = 0
        while len(self.map) and not budget.over() and not self.halt.is_set():
            if not order:
                order = list(self.rng.permutation(len(views)))
            view = views[order.pop()]
            params = self.map.leaves()
            self.cameras.leaves()
            act = self.map.activated(params)
            out = self._render_view(act, view.frame, downscale)
            rgb = self.cameras.expose(out.rgb, view.frame)
            loss = photometric_loss(rgb, view.image(downscale), ssim_w)
            loss = loss + scale_w * scale_penalty(act["scales"], c["scale_threshold"] * unit, unit)
            if aniso_w > 0:
                loss = loss + aniso_w * anisotropy_penalty(act["scales"], aniso_max)
            loss = loss + self.cameras.prior([view.frame], exposure_w, pose_w)
            loss.backward()
            if budget.densify and budget.densifying():
                viewmat = self.cameras.viewmat(view.frame, self.poses[view.frame]).detach()
                self.density.accumulate(self.map, viewmat, intr.fx, intr.width)
            lr = decay[0] * (decay[1] / decay[0]) ** budget.local_progress()
            with self._lock:
                self.map.step(lr)
            self.cameras.step(lr)
            done += 1
            budget.count()
            if budget.densify and every > 0 and budget.done % every == 0 and budget.densifying():
                with self._lock:
                    self.density.round(self.map, unit)
            if on_step is not None:
                on_step(self, budget.done, float(loss.detach()))
            if bar is not None:
                now = time.perf_counter()
                bar.update(now - last if budget.seconds else 1)
                last = now
        with self._lock:
            self.stats.pruned += self.map.prune(c["prune_opacity"])
            self.density.hold_cap(self.map)
        return done

    def keyframe_psnr(self, downscale: int = 4, most: int = 8) -> float | None:
        """Mean PSNR of the map rendered at (at most ``most``, evenly spread) keyframes it was
        trained on, at 1/``downscale`` resolution."""
        if not self.views or len(self.map) == 0:
            return None
        snap = self.snapshot()
        pick = np.unique(np.linspace(0, len(self.views) - 1, min(most, len(self.views))).round())
        values = []
        for i in pick.astype(int):
            view = self.views[i]
            image = (
                view.image(downscale)
                if downscale in view.images
                else self._images_at(view, downscale)
            )
            with torch.no_grad():
                out = self._render_view(snap.__dict__, view.frame, downscale)
                rgb = self.cameras.expose(out.rgb, view.frame)
            values.append(psnr(rgb.clamp(0, 1), image))
        return float(np.mean(values))

    def _images_at(self, view: View, factor: int) -> torch.Tensor:
        return self._resize(view.images[1].cpu().numpy(), factor).float() / 255.0
