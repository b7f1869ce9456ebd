"""Rendering the synthetic city: one zoom-2 panorama with its depth model, on one core.

The bar: at most 1 s per panorama (2048x1024 for the 16384 generation,
1664x832 for the 13312 one) including the 512x256 depth model. The peer in
the same run is OpenCV's JPEG encoder on the same image (what the server pays
for every panorama it serves anyway), so the ratio says how far rendering is
from the cheapest per-pixel work.

The server's rendering in a pool of processes is measured against one process
on the same panoramas (bar: 1.8x on 2 cores).

A query photo (640x480, 50-70 degrees) renders only the part of a 2048x1024
panorama its cut reads; measured against rendering the whole panorama and
cutting it (what it cost before, the same bytes: checked here), with the JPEG
encode of the photo as the per-pixel peer.

    python benchmarks/bench_render.py [--blocks 10] [--panoramas 8] [--workers 2]
"""

from __future__ import annotations

from perloc.cpu import pin

pin()  # before numpy loads: the same kernels on every x86-64 CPU (perloc/cpu.py)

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
    parser.add_argument("--pool-panoramas", type=int, default=8,
                        help="panoramas timed for the server's process pool")
    parser.add_argument("--workers", type=int, default=2, help="render processes")
    parser.add_argument("--photos", type=int, default=8, help="query photos timed")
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
    query_photos(city, args.photos)
    pool_scaling(city, list(nodes), args.pool_panoramas, args.workers)


def query_photos(city: City, n: int) -> None:
    import numpy as np

    import perloc.sim.queries as sim_queries  # where a query photo's window is chosen

    specs = city.query_specs(n)
    window, whole, encode, same = [], [], [], 0
    keep = sim_queries.sampled_window
    for spec in specs:
        city.scene(spec.condition)  # the lighting's scene is built once, outside the timing
    for spec in specs:
        t0 = time.perf_counter()
        photo = city.render_query(spec, pano_width=2048).image
        window.append(time.perf_counter() - t0)
        sim_queries.sampled_window = lambda *a, **k: None  # the whole panorama, then the cut
        try:
            t0 = time.perf_counter()
            before = city.render_query(spec, pano_width=2048).image
            whole.append(time.perf_counter() - t0)
        finally:
            sim_queries.sampled_window = keep
        same += bool(np.array_equal(photo, before))
        encode.append(median_time(lambda p=photo: cv2.imencode(".jpg", p), 3))
    w, f, e = (statistics.median(t) for t in (window, whole, encode))
    print(f"query photo 640x480, one core, median of {n}: {w * 1000:.0f} ms from the part of "
          f"the panorama its cut reads, {f * 1000:.0f} ms from the whole 2048x1024 panorama: "
          f"{f / w:.1f}x faster, {same} of {n} photos byte-identical; peer cv2.imencode JPEG "
          f"of the photo {e * 1000:.1f} ms ({w / e:.0f}x)")


def pool_scaling(city: City, ids: list[str], n: int, workers: int) -> None:
    """Tiles of ``n`` zoom-2 panoramas served by a CityService rendering in one process
    against ``workers`` processes, asked for by 8 threads at once as the crawler does."""
    from concurrent.futures import ThreadPoolExecutor

    from perloc.sim.server import CityService, render_tiles

    picks = ids[1 :: max(1, len(ids) // (2 * n + 2))]
    warm, timed = picks[:workers], picks[workers: workers + n]
    results = {}
    for label, k in (("one process", 0), (f"{workers} processes", workers)):
        service = CityService(city, render_workers=k)
        try:
            with ThreadPoolExecutor(8) as threads:  # the pool's workers build their city
                list(threads.map(lambda p, s=service: s.tile(p, 0, 0, 2), warm))
                t0 = time.perf_counter()
                list(threads.map(lambda p, s=service: s.tile(p, 0, 0, 2), timed))
                results[label] = time.perf_counter() - t0
        finally:
            service.close()
        service._tiles = None  # noqa: SLF001 - the next service renders anew
    one, pooled = results["one process"], results[f"{workers} processes"]
    t0 = time.perf_counter()
    for p in timed[: max(2, n // 4)]:
        render_tiles(city, p, 2)
    sequential = (time.perf_counter() - t0) / max(2, n // 4)
    print(f"server rendering, {len(timed)} zoom-2 panoramas requested by 8 threads: one "
          f"process {len(timed) / one:.2f} panoramas/s (its threads overlap where numpy "
          f"releases the GIL), {workers} processes {len(timed) / pooled:.2f}/s: "
          f"{one / pooled:.2f}x (bar 1.8x on 2 cores: "
          f"{'met' if one / pooled >= 1.8 else 'NOT met'}); against one panorama at a time "
          f"({1 / sequential:.2f}/s): {sequential * len(timed) / pooled:.2f}x")


if __name__ == "__main__":
    main()
