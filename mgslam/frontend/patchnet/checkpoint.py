"""Loading and saving patch network checkpoints: DPVO's release (``dpvo.pth``) and our own.

DPVO's release is a bare state_dict saved from ``nn.DataParallel`` (every key prefixed
``module.``) and may hold ``update.lmbda``, which DPVO drops on loading; we do the same. Our own
checkpoints are a dict ``{"format": FORMAT, "config": ..., "state_dict": ..., "meta": ...}``;
training checkpoints add ``"optimizer"`` and ``"progress"``.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from mgslam.atomic import atomic_open
from mgslam.errors import MgslamError
from mgslam.frontend.patchnet.network import PatchNet, PatchNetConfig

FORMAT = "mgslam-patchnet-1"
_DROPPED = ("update.lmbda",)


def clean_state_dict(state: Mapping[str, Any]) -> dict[str, torch.Tensor]:
    """Strip ``module.`` prefixes and drop keys DPVO ignores."""
    out = {}
    for key, value in state.items():
        name = key[len("module.") :] if key.startswith("module.") else key
        if name in _DROPPED:
            continue
        out[name] = value
    return out


def infer_config(state: Mapping[str, torch.Tensor]) -> PatchNetConfig:
    """The network sizes a bare state_dict was saved from (DPVO's patch size, radius, levels)."""
    base = PatchNetConfig()
    try:
        cfg = PatchNetConfig(
            dim=int(state["update.norm.weight"].shape[0]),
            feature_dim=int(state["patchify.fnet.conv2.weight"].shape[0]),
            encoder_dim=int(state["patchify.fnet.conv1.weight"].shape[0]),
            patch_size=base.patch_size,
            radius=base.radius,
            levels=base.levels,
        )
        corr_in = int(state["update.corr.0.weight"].shape[1])
    except (KeyError, AttributeError, IndexError) as exc:
        raise ValueError(f"not a patch network state_dict (no {exc})") from None
    if corr_in != cfg.corr_dim:
        raise ValueError(f"correlation input width {corr_in}, DPVO's layout needs {cfg.corr_dim}")
    return cfg


def _read(path: Path) -> Any:
    if not path.is_file():
        raise MgslamError(
            "patch network checkpoint not found (train one with tools/train_patchnet.py, or "
            "pass --weights)",
            path,
        )
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many kinds for a corrupt or foreign file
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise MgslamError(f"cannot read patch network checkpoint: {first}", path) from None


def load_checkpoint(path: str | Path) -> tuple[PatchNet, dict[str, Any]]:
    """The network (eval mode, CPU) in ``path`` and its metadata (source "dpvo" or "mgslam")."""
    path = Path(path)
    blob = _read(path)
    if not isinstance(blob, Mapping):
        raise MgslamError("not a patch network checkpoint (expected a dict of tensors)", path)
    try:
        if blob.get("format") == FORMAT:
            cfg = PatchNetConfig.from_dict(blob["config"])
            state = clean_state_dict(blob["state_dict"])
            meta = dict(blob.get("meta", {}))
            meta.setdefault("source", "mgslam")
        else:
            state = clean_state_dict(blob)
            cfg = infer_config(state)
            meta = {"source": "dpvo"}
    except (KeyError, TypeError, ValueError) as exc:
        raise MgslamError(f"not a patch network checkpoint: {exc}", path) from None
    net = PatchNet(cfg)
    try:
        result = net.load_state_dict(_as_tensors(state, path), strict=False)
    except RuntimeError as exc:  # size mismatches
        detail = [ln.strip() for ln in str(exc).splitlines() if "size mismatch" in ln]
        raise MgslamError(
            f"checkpoint does not fit the patch network: {detail[0] if detail else exc}", path
        ) from None
    if result.missing_keys or result.unexpected_keys:
        parts = []
        if result.missing_keys:
            parts.append(f"missing {', '.join(result.missing_keys[:3])}")
        if result.unexpected_keys:
            parts.append(f"unexpected {', '.join(result.unexpected_keys[:3])}")
        raise MgslamError(f"checkpoint does not fit the patch network: {'; '.join(parts)}", path)
    net.eval()
    return net, meta


def _as_tensors(state: Mapping[str, Any], path: Path) -> dict[str, torch.Tensor]:
    """Float tensors of ``state`` (shapes are checked by load_state_dict)."""
    out = {}
    for key, value in state.items():
        if not isinstance(value, torch.Tensor):
            raise MgslamError(f"checkpoint entry {key!r} is not a tensor", path)
        out[key] = value.float()
    return out


def save_checkpoint(
    path: str | Path,
    net: PatchNet,
    meta: Mapping[str, Any] | None = None,
    optimizer: torch.optim.Optimizer | None = None,
    progress: Mapping[str, Any] | None = None,
) -> None:
    """Write ``net`` (plus, for resuming, optimizer state and progress) atomically to ``path``."""
    blob: dict[str, Any] = {
        "format": FORMAT,
        "config": net.cfg.to_dict(),
        "state_dict": {k: v.detach().cpu() for k, v in net.state_dict().items()},
        "meta": dict(meta or {}),
    }
    if optimizer is not None:
        blob["optimizer"] = optimizer.state_dict()
    if progress is not None:
        blob["progress"] = dict(progress)
    with atomic_open(Path(path), "wb") as handle:
        torch.save(blob, handle)


def load_training_state(path: str | Path) -> dict[str, Any]:
    """The raw dict of a training checkpoint (for resuming: state_dict, optimizer, progress)."""
    path = Path(path)
    blob = _read(path)
    if not isinstance(blob, Mapping) or blob.get("format") != FORMAT:
        raise MgslamError("not an mgslam patch network training checkpoint", path)
    return dict(blob)
