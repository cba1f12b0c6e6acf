"""The learned patch flow: the patch network behind the frontend's ``PatchFlow`` interface.

Per call, every edge (host frame, target frame, patch centre, current reprojection) becomes one
edge of the network's update: the host's patch features are correlated around the reprojection
in the target's feature pyramid, the update operator predicts a delta and a confidence, and the
estimate is re-centred for the next of ``iterations`` steps.

Caches (all keyed by frame id; entries of frames no longer in ``images`` are evicted):
- per frame: the feature pyramid (and, for the few newest frames, the context map);
- per patch ``(host, centre)``: its patch features and context vector;
- per edge ``(host, target, centre)``: the recurrent hidden state, so that re-predicting an
  edge continues from its previous state as DPVO's update does.

The network sees grey images replicated to three channels (DPVO was trained on RGB). Each patch
is moved rigidly to its reprojection (the interface carries the centre's reprojection only, not
the patch's in-plane rotation or scale).
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import torch

from mgslam.frontend.flow_types import FlowResult
from mgslam.frontend.patchnet.correlation import patch_grid
from mgslam.frontend.patchnet.network import RES, PatchNet

_KEY_SCALE = 256.0  # centres are keyed at 1/256 pixel


@dataclass
class _FrameFeatures:
    image: np.ndarray  # the array the features were computed from (identity check)
    pyramid: list[torch.Tensor]  # per level (C, h, w)
    imap: torch.Tensor | None  # (dim, h, w) context map, dropped for older frames


def image_tensor(image: np.ndarray) -> torch.Tensor:
    """Grey (H, W) or RGB (H, W, 3) uint8 -> (1, 3, H, W) float in [0, 255]."""
    t = torch.from_numpy(np.ascontiguousarray(image)).float()
    if t.ndim == 2:
        t = t[None].expand(3, -1, -1)
    else:
        t = t.permute(2, 0, 1)
    return t[None].contiguous()


class LearnedFlow:
    """``PatchFlow`` backed by a ``PatchNet``; ``iterations`` update steps per call."""

    def __init__(
        self,
        net: PatchNet,
        iterations: int = 1,
        context_frames: int = 3,
        device: torch.device | str = "cpu",
    ):
        self.device = torch.device(device)
        self.net = net.to(self.device).eval()
        self.iterations = max(1, int(iterations))
        self.context_frames = max(1, int(context_frames))
        self._frames: dict[int, _FrameFeatures] = {}
        self._context_order: OrderedDict[int, None] = OrderedDict()
        self._patches: dict[tuple[int, int, int], tuple[torch.Tensor, torch.Tensor]] = {}
        self._hidden: dict[tuple[int, int, int, int], torch.Tensor] = {}

    # caches -----------------------------------------------------------------------------------
    def _evict(self, images: Mapping[int, np.ndarray]) -> None:
        live = set(images)
        for f in [f for f in self._frames if f not in live]:
            del self._frames[f]
            self._context_order.pop(f, None)
        self._patches = {k: v for k, v in self._patches.items() if k[0] in live}
        self._hidden = {k: v for k, v in self._hidden.items() if k[0] in live and k[1] in live}

    def _features(self, frame: int, image: np.ndarray, need_context: bool) -> _FrameFeatures:
        cached = self._frames.get(frame)
        if (
            cached is not None
            and cached.image is image
            and (cached.imap is not None or not need_context)
        ):
            return cached
        fmap, imap = self.net.encode(image_tensor(image).to(self.device))
        # channels-last storage: the correlation gathers whole feature vectors
        levels = [
            lvl[0].permute(1, 2, 0).contiguous().permute(2, 0, 1) for lvl in self.net.pyramid(fmap)
        ]
        feats = _FrameFeatures(image, levels, imap[0])
        if cached is not None and cached.image is not image:  # a new image under an old id
            self._patches = {k: v for k, v in self._patches.items() if k[0] != frame}
            self._hidden = {k: v for k, v in self._hidden.items() if frame not in k[:2]}
        self._frames[frame] = feats
        self._context_order[frame] = None
        self._context_order.move_to_end(frame)
        while len(self._context_order) > self.context_frames:
            old, _ = self._context_order.popitem(last=False)
            if old in self._frames:
                self._frames[old].imap = None
        return feats

    def _patch(
        self, images: Mapping[int, np.ndarray], host: int, key: tuple[int, int]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        cached = self._patches.get((host, *key))
        if cached is not None and self._frames.get(host) is not None:
            if self._frames[host].image is images[host]:
                return cached
        feats = self._features(host, images[host], need_context=True)
        centre = torch.tensor([[key[0], key[1]]], dtype=torch.float32, device=self.device)
        centre = centre / (_KEY_SCALE * RES)
        gmap, ctx = self.net.patch_features(feats.pyramid[0], feats.imap, centre)
        self._patches[(host, *key)] = (gmap[0], ctx[0])
        return gmap[0], ctx[0]

    # PatchFlow --------------------------------------------------------------------------------
    def predict(
        self,
        images: Mapping[int, np.ndarray],
        hosts: np.ndarray,
        targets: np.ndarray,
        centres: np.ndarray,
        reprojections: np.ndarray,
    ) -> FlowResult:
        hosts = np.asarray(hosts, dtype=np.int64).reshape(-1)
        targets = np.asarray(targets, dtype=np.int64).reshape(-1)
        centres = np.asarray(centres, dtype=np.float64).reshape(-1, 2)
        guess = np.asarray(reprojections, dtype=np.float64).reshape(-1, 2)
        n = len(hosts)
        if n == 0:
            return FlowResult(np.zeros((0, 2)), np.zeros(0))
        self._evict(images)
        with torch.inference_mode():
            return self._predict(images, hosts, targets, centres, guess)

    def _predict(
        self,
        images: Mapping[int, np.ndarray],
        hosts: np.ndarray,
        targets: np.ndarray,
        centres: np.ndarray,
        guess: np.ndarray,
    ) -> FlowResult:
        n = len(hosts)
        keys = [(int(k[0]), int(k[1])) for k in np.rint(centres * _KEY_SCALE).astype(np.int64)]
        frames = sorted(set(targets.tolist()))
        slot = {f: i for i, f in enumerate(frames)}
        pyramid_src = [self._features(f, images[f], need_context=False).pyramid for f in frames]
        if len(frames) == 1:
            pyramid = [level[None] for level in pyramid_src[0]]
        else:
            pyramid = [
                torch.stack(levels).contiguous(memory_format=torch.channels_last)
                for levels in zip(*pyramid_src, strict=True)
            ]
        patch_index: dict[tuple[int, int, int], int] = {}
        kk = np.empty(n, dtype=np.int64)
        gmaps, ctxs = [], []
        for e in range(n):
            pk = (int(hosts[e]), *keys[e])
            if pk not in patch_index:
                patch_index[pk] = len(gmaps)
                g, c = self._patch(images, int(hosts[e]), keys[e])
                gmaps.append(g)
                ctxs.append(c)
            kk[e] = patch_index[pk]
        dev = self.device
        kk_t = torch.from_numpy(kk).to(dev)
        gmap = torch.stack(gmaps)[kk_t]
        ctx = torch.stack(ctxs)[kk_t]
        dim = self.net.DIM
        hidden_keys = [(int(hosts[e]), int(targets[e]), *keys[e]) for e in range(n)]
        zero = torch.zeros(dim, device=dev)
        net = torch.stack([self._hidden.get(k, zero) for k in hidden_keys])
        ii = torch.from_numpy(hosts).to(dev)
        jj = torch.from_numpy(targets).to(dev)
        index = torch.tensor([slot[int(t)] for t in targets], dtype=torch.long, device=dev)
        centre = torch.from_numpy(guess).float().to(dev) / RES
        weight = torch.zeros(n, 2, device=dev)
        for _ in range(self.iterations):
            coords = patch_grid(centre, self.net.P)
            net, delta, weight = self.net.step(net, ctx, gmap, pyramid, index, coords, ii, jj, kk_t)
            centre = centre + delta
        for e, k in enumerate(hidden_keys):
            self._hidden[k] = net[e].clone()
        out = centre.double().cpu().numpy() * RES
        conf = weight.double().mean(dim=1).cpu().numpy()
        ok = np.isfinite(out).all(axis=1) & np.isfinite(conf)
        out = np.where(ok[:, None], out, guess)
        conf = np.where(ok, np.clip(conf, 0.0, 1.0), 0.0)
        return FlowResult(out, conf)
