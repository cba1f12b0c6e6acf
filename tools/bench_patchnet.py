"""Patch network CPU speed: feature encoding, the frontend's per-frame flow, a DPVO window update.

    .venv/bin/python tools/bench_patchnet.py [--variant dpvo|small] [--weights FILE]
        [--patches 96] [--window 10] [--size 640x480] [--threads 1]

Prints milliseconds for: encoding one frame (both encoders); the flow the frontend asks for per
frame (``window`` host frames x ``patches`` patches into the newest frame, one predict call per
host, as the tracker calls it, caches warm); and one update step of DPVO's window graph (every
patch of the ``window`` frames into every frame of the window, in one batch).
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import torch

from mgslam.errors import MgslamError
from mgslam.frontend.patchnet.checkpoint import load_checkpoint
from mgslam.frontend.patchnet.correlation import patch_grid
from mgslam.frontend.patchnet.learned_flow import LearnedFlow, image_tensor
from mgslam.frontend.patchnet.network import RES, PatchNet, PatchNetConfig


def timed(fn, repeat: int) -> float:
    """Median milliseconds of ``repeat`` calls (after one warm-up call)."""
    fn()
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1e3 * float(np.median(times))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--variant", choices=("dpvo", "small"), default="dpvo")
    p.add_argument("--weights", help="checkpoint (default: random weights of --variant)")
    p.add_argument("--patches", type=int, default=96)
    p.add_argument("--window", type=int, default=10)
    p.add_argument("--size", default="640x480", help="image WIDTHxHEIGHT")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--repeat", type=int, default=3)
    args = p.parse_args()
    torch.set_num_threads(max(1, args.threads))
    try:
        w, h = (int(v) for v in args.size.lower().split("x"))
    except ValueError:
        print(
            f"bench_patchnet: error: --size must be WIDTHxHEIGHT, not {args.size!r}",
            file=sys.stderr,
        )
        return 2
    try:
        if args.weights:
            net, _ = load_checkpoint(args.weights)
        else:
            torch.manual_seed(0)
            net = PatchNet(PatchNetConfig() if args.variant == "dpvo" else PatchNetConfig.small())
    except MgslamError as exc:
        print(f"bench_patchnet: error: {exc}", file=sys.stderr)
        return 2
    net.eval()
    rng = np.random.default_rng(0)
    n, m = args.window, args.patches
    base = rng.integers(0, 256, (h + 40, w + 40), dtype=np.uint8)
    images = {i: np.ascontiguousarray(base[i : i + h, 2 * i : 2 * i + w]) for i in range(n + 1)}
    centres = {i: rng.uniform(8, [w - 9, h - 9], (m, 2)) for i in range(n + 1)}
    flow = LearnedFlow(net, iterations=1)
    newest = n

    def encode() -> None:
        with torch.inference_mode():
            net.encode(image_tensor(images[0]))

    def frontend_flow() -> None:
        for host in range(n):
            c = centres[host]
            flow.predict(images, np.full(m, host), np.full(m, newest), c, c + 2.0 * (newest - host))

    with torch.inference_mode():
        fmaps, imaps = zip(*(net.encode(image_tensor(images[i])) for i in range(n)), strict=True)
        fmap = torch.cat(fmaps)
        pyramid = [lvl.contiguous(memory_format=torch.channels_last) for lvl in net.pyramid(fmap)]
        g, ctx = zip(
            *(
                net.patch_features(
                    fmaps[i][0], imaps[i][0], torch.from_numpy(centres[i]).float() / RES
                )
                for i in range(n)
            ),
            strict=True,
        )
        gmap_p, ctx_p = torch.cat(g), torch.cat(ctx)  # (n*m, ...)
        kk = torch.arange(n * m).repeat_interleave(n)
        jj = torch.arange(n).repeat(n * m)
        ii = kk // m
        gmap, context = gmap_p[kk], ctx_p[kk]
        coords = patch_grid(
            torch.from_numpy(np.concatenate([centres[i] for i in range(n)])).float()[kk] / RES,
            net.P,
        )
        hidden = torch.zeros(len(kk), net.DIM)

    def window_update() -> None:
        with torch.inference_mode():
            net.step(hidden, context, gmap, pyramid, jj, coords, ii, jj, kk)

    ms_encode = timed(encode, args.repeat)
    ms_frontend = timed(frontend_flow, args.repeat)
    ms_window = timed(window_update, args.repeat)
    params = sum(p.numel() for p in net.parameters())
    print(
        f"patch network {net.cfg.dim}/{net.cfg.feature_dim}/{net.cfg.encoder_dim} "
        f"({params / 1e6:.2f} M parameters), {w}x{h}, torch threads {torch.get_num_threads()}"
    )
    print(f"{'what':<52} {'ms':>9}")
    print(f"{'encode one frame (fnet + inet)':<52} {ms_encode:>9.1f}")
    label = f"frontend flow: {n} hosts x {m} patches -> new frame"
    print(f"{label:<52} {ms_frontend:>9.1f}")
    label = f"window update: {n * m} patches x {n} frames ({len(kk)} edges)"
    print(f"{label:<52} {ms_window:>9.1f}")
    print(f"per new frame (encode + frontend flow): {ms_encode + ms_frontend:.1f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
