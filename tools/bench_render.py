"""Time the torch Gaussian rasterizer: ms per forward and per backward pass.

    nice -n 10 .venv/bin/python tools/bench_render.py [--counts 10000 50000 200000]
        [--sizes 640x480 320x240] [--repeat 3] [--tile 4] [--json FILE]

The scene: Gaussians spread uniformly over the view frustum at depths 1.5-6 m with random
rotations, scales giving footprints of about 1-6 px at 640x480 (like a mapped room), opacity
0.2-1. Backward is timed for a loss that touches rgb, depth and alpha.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mgslam.mapping.rasterizer import TILE_SIZE, render  # noqa: E402


def scene(n: int, width: int, height: int, seed: int = 0) -> dict[str, torch.Tensor]:
    """``n`` random Gaussians in front of a camera at the origin looking down +z."""
    g = torch.Generator().manual_seed(seed)
    f = 525.0 * width / 640.0
    z = 1.5 + 4.5 * torch.rand(n, generator=g)
    u = torch.rand(n, generator=g) * width
    v = torch.rand(n, generator=g) * height
    means = torch.stack([(u - width / 2) * z / f, (v - height / 2) * z / f, z], 1)
    # 0.5-3 px standard deviation at 640x480 (scaled down with the image like the scene)
    px = 0.5 + 2.5 * torch.rand(n, 3, generator=g)
    scales = px * z[:, None] / 525.0
    return {
        "means": means,
        "quats": torch.randn(n, 4, generator=g),
        "scales": scales,
        "opacities": 0.2 + 0.8 * torch.rand(n, generator=g),
        "colours": torch.rand(n, 3, generator=g),
        "K": torch.tensor([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0, 0, 1.0]]),
    }


def bench(n: int, width: int, height: int, repeat: int, tile: int) -> dict[str, float]:
    s = scene(n, width, height)
    params = {
        k: s[k].clone().requires_grad_()
        for k in ("means", "quats", "scales", "opacities", "colours")
    }
    view = torch.eye(4)
    fwd, bwd, fcpu, bcpu = [], [], [], []
    for _ in range(repeat + 1):  # the first pass warms up
        c0 = time.process_time()
        t0 = time.perf_counter()
        out = render(
            **params,
            viewmat=view,
            K=s["K"],
            width=width,
            height=height,
            background=torch.zeros(3),
            tile_size=tile,
        )
        t1 = time.perf_counter()
        c1 = time.process_time()
        loss = out.rgb.sum() + 0.1 * out.depth.sum() + out.alpha.sum()
        loss.backward()
        t2 = time.perf_counter()
        c2 = time.process_time()
        fwd.append(t1 - t0)
        bwd.append(t2 - t1)
        fcpu.append(c1 - c0)
        bcpu.append(c2 - c1)
        for p in params.values():
            p.grad = None
    fwd, bwd = sorted(fwd[1:]), sorted(bwd[1:])
    fcpu, bcpu = sorted(fcpu[1:]), sorted(bcpu[1:])
    return {
        "gaussians": n,
        "width": width,
        "height": height,
        "forward_ms": 1e3 * fwd[len(fwd) // 2],
        "backward_ms": 1e3 * bwd[len(bwd) // 2],
        # CPU time of this process (all its threads): the figure to trust on a shared machine
        "forward_cpu_ms": 1e3 * fcpu[len(fcpu) // 2],
        "backward_cpu_ms": 1e3 * bcpu[len(bcpu) // 2],
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--counts", type=int, nargs="+", default=[10_000, 50_000, 200_000])
    ap.add_argument("--sizes", nargs="+", default=["640x480", "320x240"])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--tile", type=int, default=TILE_SIZE)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    rows = []
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, tile {args.tile}")
    print(
        f"{'gaussians':>10} {'size':>9} {'forward ms':>11} {'backward ms':>12} "
        f"{'fwd cpu ms':>11} {'bwd cpu ms':>11}"
    )
    for size in args.sizes:
        width, height = (int(x) for x in size.lower().split("x"))
        for n in args.counts:
            r = bench(n, width, height, args.repeat, args.tile)
            rows.append(r)
            print(
                f"{n:>10} {size:>9} {r['forward_ms']:>11.1f} {r['backward_ms']:>12.1f} "
                f"{r['forward_cpu_ms']:>11.1f} {r['backward_cpu_ms']:>11.1f}",
                flush=True,
            )
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
