"""Rendering the synthetic city: one zoom-2 panorama with its depth model, on one core.

The bar: at most 1 s per panorama (2048x1024 for the 16384 generation,
1664x832 for the 13312 one) including the 512x256 depth model. The peer in
the same run is OpenCV's JPEG encoder on the same image (what the server pays
for every panorama it serves anyway), so the ratio says how far rendering is
from the cheapest per-pixel work.

    python benchmarks/bench_render.py [--blocks 10] [--panoramas 8]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import cv2  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import median_time  # noqa: E402

from perloc.sim.city import City, CityConfig  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--blocks", type=int, default=10)
    parser.add_argument("--panoramas", type=int, default=8)
    args = parser.parse_args()
    cv2.setNumThreads(1)
    t0 = time.perf_counter()
    city = City(CityConfig(seed=0, blocks=(args.blocks, args.blocks)))
    nodes = city.nodes
    t_layout = time.perf_counter() - t0
    t0 = time.perf_counter()
    for k in range(len(city.config.captures)):
        city.scene(k)
    t_scene = time.perf_counter() - t0
    ids = list(nodes)[:: max(1, len(nodes) // args.panoramas)][: args.panoramas]
    render, depth, encode = [], [], []
    for pid in ids:
        t0 = time.perf_counter()
        image = city.render(pid, 2)
        render.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        city.depth_model(pid)
        depth.append(time.perf_counter() - t0)
        encode.append(median_time(lambda image=image: cv2.imencode(".jpg", image), 3))
    total = [r + d for r, d in zip(render, depth, strict=True)]
    med = statistics.median(total)
    print(f"city {args.blocks}x{args.blocks} blocks: {len(nodes)} panoramas in "
          f"{len(city.config.captures)} captures; layout {t_layout:.2f} s, "
          f"scenes (textures, walls) {t_scene:.1f} s once")
    print(f"zoom-2 panorama + depth model, one core, median of {len(ids)}: "
          f"{med * 1000:.0f} ms (render {statistics.median(render) * 1000:.0f} ms, "
          f"depth {statistics.median(depth) * 1000:.0f} ms); bar 1000 ms: "
          f"{'met' if med <= 1.0 else 'NOT met'}")
    print(f"peer: cv2.imencode JPEG of the same image {statistics.median(encode) * 1000:.0f} ms; "
          f"render+depth / encode = {med / statistics.median(encode):.1f}x")


if __name__ == "__main__":
    main()
