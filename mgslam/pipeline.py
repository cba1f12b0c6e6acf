"""Parts of the pipeline built from their config sections, above the layers they combine.

The frontend's samplers know nothing of the map; the render-guided one lives in the mapping
layer, so the choice between them is made here, above both.
"""

from __future__ import annotations

from typing import Any

from mgslam.errors import MgslamError
from mgslam.frontend.sampler import PatchSampler, RandomSampler
from mgslam.mapping.render_sampler import RenderGuidedSampler


def make_sampler(kind: str, border: int, seed: int, mapper: Any = None) -> PatchSampler:
    """``random``, or ``render`` (render-guided; needs the running ``mapper``)."""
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
    raise MgslamError(f"sampler {kind!r} is not available (known: random, render)")
