"""The one place that builds the pipeline from a config, above the layers it combines.

``build_pipeline`` makes the backend, the tracker (with its patch flow and sampler), the mapper
and the loop closer and wires the keyframe listeners; ``mgslam.slam.run_slam`` runs it. The
frontend's samplers know nothing of the map: the render-guided one lives in the mapping layer,
so the choice between them (``make_sampler``) is made here, above both.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from mgslam.backend import make_backend
from mgslam.backend.solvers import GraphBackend
from mgslam.camera import Intrinsics
from mgslam.config import Config
from mgslam.device import resolve_device
from mgslam.errors import MgslamError
from mgslam.frontend.flow import make_flow
from mgslam.frontend.patchnet import runs_on_torch
from mgslam.frontend.sampler import PatchSampler, RandomSampler
from mgslam.frontend.tracker import KeyframeListener, Tracker
from mgslam.mapping.render_sampler import RenderGuidedSampler


def needs_torch(config: Mapping[str, Any]) -> bool:
    """Whether a part of the configured pipeline runs on torch (mapping, a torch patch flow,
    the CLIP loop closer)."""
    flow = config["flow"]
    return bool(
        config["mapping"]["enabled"]
        or config["loop"]["enabled"]
        or runs_on_torch(flow["kind"], flow)
    )


@dataclass
class Pipeline:
    """The parts of one run: ``mapper`` and ``closer`` are None where the config turns them off."""

    backend: GraphBackend
    tracker: Tracker
    mapper: Any = None  # mgslam.mapping.mapper.Mapper (imported only where mapping is on)
    closer: Any = None  # mgslam.loop.closer.LoopCloser (likewise for loop closure)


def build_pipeline(
    config: Config,
    intrinsics: Intrinsics,
    listeners: Sequence[KeyframeListener] = (),
    frame_rate: float | None = None,
) -> Pipeline:
    """The configured backend, tracker, mapper and loop closer; keyframes go to the mapper, the
    closer, then ``listeners``. ``frame_rate`` (Hz) sizes the tracker's window."""
    front, back, seed = config["frontend"], config["backend"], config["run"]["seed"]
    flow = config["flow"]
    uses_torch = config["mapping"]["enabled"] or runs_on_torch(flow["kind"], flow)
    # torch (about a second to import) only where a part runs on it: tracking-only start-up
    device = resolve_device(str(config["run"].get("device", "cpu"))) if uses_torch else "cpu"
    backend = make_backend(back["kind"], back)
    mapper = None
    if config["mapping"]["enabled"]:
        from mgslam.mapping.mapper import Mapper

        mapper = Mapper(config["mapping"], intrinsics, seed=seed, device=device)
    tracker = Tracker(
        config.typed().frontend,
        intrinsics,
        backend,
        make_flow(flow, device),
        make_sampler(front["sampler"], front["border"], seed, mapper),
        huber=back["huber"] * intrinsics.pixel_scale,
        depth_prior_rel=back["depth_prior_sigma"],
        pose_prior_sigma=back["pose_prior_sigma"],
        scale_prior_sigma=back["scale_prior_sigma"],
        frame_rate=frame_rate,
    )
    if mapper is not None:
        tracker.keyframe_listeners.append(mapper.listener)
    closer = None
    if config["loop"]["enabled"]:
        from mgslam.loop.closer import LoopCloser

        closer = LoopCloser(config["loop"], intrinsics)
        tracker.keyframe_listeners.append(closer.on_keyframe)
    tracker.keyframe_listeners.extend(listeners)
    return Pipeline(backend, tracker, mapper, closer)


def make_sampler(kind: str, border: int, seed: int, mapper: Any = None) -> PatchSampler:
    """``random``, ``render`` (render-guided; needs the running ``mapper``) or ``auto`` (render
    where a mapper runs, else random)."""
    if kind == "auto":
        kind = "render" if mapper is not None else "random"
    if kind == "random":
        return RandomSampler(border=border, seed=seed)
    if kind == "render":
        if mapper is None:
            raise MgslamError("sampler 'render' needs the Gaussian map (mapping.enabled true)")
        c = mapper.cfg
        return RenderGuidedSampler(
            mapper.render_rgb,
            border=border,
            seed=seed,
            cells=(c["sampler_cells_x"], c["sampler_cells_y"]),
            radius=c["sampler_radius"],
            downscale=c["sampler_downscale"],
        )
    raise MgslamError(f"sampler {kind!r} is not available (known: random, render, auto)")
