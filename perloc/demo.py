"""``make demo``: the main job on the built-in synthetic world.

Builds a small seeded city, serves it on loopback with the Street View
protocol, finds a panorama by position, downloads its metadata and tiles,
stitches them, decodes its depth model, and cuts the perspective views with
pixel-aligned depth, for each capture date of that place.
"""

from __future__ import annotations

import urllib.request
from pathlib import Path

from perloc.collect import streetview as sv
from perloc.collect.cutouts import CutoutPlan, default_views, depth_to_png, view_stem
from perloc.collect.depth import decode_depth_payload
from perloc.collect.panorama import TileGrid, decode_tile, stitch_tiles
from perloc.io import write_image, write_npy
from perloc.sim.build import build_city
from perloc.sim.city import CityConfig
from perloc.sim.server import StreetViewServer

DEMO_ZOOM = 2


def _get(url: str) -> bytes:
    with urllib.request.urlopen(url, timeout=60) as reply:
        return reply.read()


def run_demo(out: Path, seed: int = 0, blocks: tuple[int, int] = (2, 2)) -> list[Path]:
    out = Path(out)
    city = build_city(CityConfig(seed=seed, blocks=blocks), out / "city", n_queries=0)
    print(f"city:     {len(city.nodes)} panoramas in {len(city.config.captures)} captures "
          f"({blocks[0]}x{blocks[1]} blocks) -> {out / 'city'}")
    written: list[Path] = []
    with StreetViewServer(city, cache_dir=out / "city" / "cache") as server:
        print(f"server:   {server.url} (Street View protocol on loopback)")
        x0, y0, x1, y1 = city.extent
        lat, lng = city.to_latlng((x0 + x1) / 2, y0 + city.pitch_y / 2)
        found = sv.parse_search(_get(sv.search_url(lat, lng, 30, base=server.url)))
        if found.pano is None:
            raise RuntimeError("the demo city has no panorama near its centre")
        place = [found.pano.pano_id] + [h.pano_id for h in found.pano.history]
        for pano_id in place:
            meta = sv.parse_photometa(_get(sv.photometa_url(pano_id, base=server.url))).pano
            width, height = meta.size_at(DEMO_ZOOM)
            grid = TileGrid(width, height)
            tiles = {(x, y): decode_tile(_get(sv.tile_url(pano_id, x, y, DEMO_ZOOM,
                                                           base=server.url)))
                     for x, y in grid.tiles()}
            pano = stitch_tiles(tiles, grid)
            model = decode_depth_payload(meta.depth_payload)
            stem = f"{meta.date}_{pano_id}"
            written.append(write_image(out / "panoramas" / f"{stem}.jpg", pano))
            plan = CutoutPlan(width, height)
            for view in default_views(size=(640, 480)):
                name = out / "cutouts" / view_stem(stem, view)
                written.append(write_image(f"{name}.jpg", plan.cut_image(pano, meta.heading,
                                                                          view)))
                depth = plan.cut_depth(model, meta.heading, view)
                written.append(write_npy(f"{name}_depth.npy", depth))
                written.append(write_image(f"{name}_depth.png", depth_to_png(depth)))
            print(f"panorama: {pano_id} {meta.date} {width}x{height}, {len(meta.links)} links, "
                  f"{model.planes.shape[0]} depth planes -> 24 views with depth")
    print(f"output:   {out / 'panoramas'} and {out / 'cutouts'}")
    return written
