"""Perspective cut-outs: perloc's CutoutPlan against py360convert's e2p, in one run.

The crawler's case: a batch of panoramas of the same size, the 24 default views
(12 yaws x pitches 4 and 28, 90 deg HFOV, 1024x768) from each. perloc computes
the sampling maps once per (pitch, size) and reuses them for every yaw and
panorama; py360convert builds its sampler per call. Also reported: one
panorama on its own, map computation included.

    python benchmarks/bench_cutouts.py [--panoramas N] [--repeat R]
"""

from __future__ import annotations

from perloc.cpu import pin

pin()  # before numpy loads: the same kernels on every x86-64 CPU (perloc/cpu.py)

import argparse
import math
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import SHARED, median_time  # noqa: E402

from perloc.collect.cutouts import CutoutPlan, default_views  # noqa: E402


def load_panoramas(n: int) -> tuple[list[np.ndarray], str]:
    real = SHARED / "data/street_panoramas/fuenwang_Equirec2Perspec/src/image.jpg"
    if real.is_file():
        base = cv2.imread(str(real))
        source = f"real panorama {base.shape[1]}x{base.shape[0]} (../shared)"
    else:
        from perloc.sim.render import render_panorama
        from perloc.sim.street import street_scene

        base, _ = render_panorama(street_scene(0), (0, 0, 2.5), 0.0, 6656, 3328)
        source = "synthetic street panorama 6656x3328"
    # distinct panoramas of the same size: rolled copies (different content per column)
    panos = [np.ascontiguousarray(np.roll(base, i * base.shape[1] // n, axis=1)) for i in range(n)]
    return panos, source


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--panoramas", type=int, default=4)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    import py360convert

    panos, source = load_panoramas(args.panoramas)
    headings = [17.0 + 83.0 * i for i in range(len(panos))]
    views = default_views()
    h, w = panos[0].shape[:2]

    def vfov(view):
        return 2 * math.degrees(math.atan(math.tan(math.radians(view.fov / 2)) * view.height
                                          / view.width))

    def theirs_batch():
        for pano, heading in zip(panos, headings, strict=True):
            for v in views:
                u = (v.yaw - heading + 180) % 360 - 180
                py360convert.e2p(pano, (v.fov, vfov(v)), u, v.pitch, (v.height, v.width),
                                 mode="bilinear")

    plan = CutoutPlan(w, h)

    def ours_batch():
        for pano, heading in zip(panos, headings, strict=True):
            plan.cut(pano, heading, views)

    def ours_single():
        CutoutPlan(w, h).cut(panos[0], headings[0], views)

    def theirs_single():
        for v in views:
            u = (v.yaw - headings[0] + 180) % 360 - 180
            py360convert.e2p(panos[0], (v.fov, vfov(v)), u, v.pitch, (v.height, v.width),
                             mode="bilinear")

    t_ours = median_time(ours_batch, args.repeat)
    t_theirs = median_time(theirs_batch, args.repeat)
    t_ours1 = median_time(ours_single, args.repeat, warmup=0)
    t_theirs1 = median_time(theirs_single, args.repeat)
    n = len(panos)
    print(f"input: {source}; {n} panoramas x {len(views)} views of 1024x768, "
          f"cv2 threads {cv2.getNumThreads()}, median of {args.repeat}")
    print(f"batch  perloc      {t_ours / n * 1000:8.1f} ms/panorama")
    print(f"batch  py360convert {t_theirs / n * 1000:7.1f} ms/panorama")
    print(f"batch  speed-up vs py360convert: {t_theirs / t_ours:.1f}x")
    print(f"single perloc (maps included) {t_ours1 * 1000:8.1f} ms/panorama")
    print(f"single py360convert           {t_theirs1 * 1000:8.1f} ms/panorama")
    print(f"single speed-up vs py360convert: {t_theirs1 / t_ours1:.1f}x")


if __name__ == "__main__":
    main()
