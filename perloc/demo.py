"""``make demo``: the main job on the built-in synthetic world.

Builds a small seeded city, serves it on loopback with the Street View
protocol, and crawls it with ``perloc collect`` (with history) into a
geo-referenced dataset of panoramas, depth models and perspective views.
Rerunning reuses what is done: the server's rendered tiles are cached in the
city folder and the crawl resumes (a finished crawl only rewrites its tables).
"""

from __future__ import annotations

from pathlib import Path

from perloc.collect.area import Circle
from perloc.collect.client import ClientConfig
from perloc.collect.crawler import CrawlConfig, crawl, resume
from perloc.collect.dataset import ViewConfig
from perloc.collect.state import STATE_FILE
from perloc.sim.build import build_city
from perloc.sim.city import CityConfig
from perloc.sim.server import StreetViewServer

DEMO_CITY = CityConfig(seed=0, blocks=(2, 2))
DEMO_VIEWS = ViewConfig(size=(640, 480), depth=True)


def run_demo(out: Path, city_config: CityConfig = DEMO_CITY, zoom: int = 2,
             n_queries: int = 0, views: ViewConfig = DEMO_VIEWS) -> Path:
    """Build, serve and crawl the demo city; return the dataset folder."""
    out = Path(out)
    city_dir = out / "city"
    city = build_city(city_config, city_dir, n_queries=n_queries)
    bx, by = city_config.blocks
    print(f"city:    {len(city.nodes)} panoramas in {len(city.config.captures)} captures "
          f"({bx}x{by} blocks, seed {city_config.seed}) -> {city_dir}")
    dataset = out / "dataset"
    with StreetViewServer(city, cache_dir=city_dir / "cache") as server:
        print(f"server:  {server.url} (Street View protocol on loopback)")
        # the server renders on first request, several panoramas at once: be patient
        client = ClientConfig.for_base(server.url, timeout=120.0)
        if (dataset / STATE_FILE).exists():
            summary = resume(dataset, client)
        else:
            x0, y0, x1, y1 = city.extent
            lat, lng = city.to_latlng((x0 + x1) / 2, (y0 + y1) / 2)
            radius = 0.5 * ((x1 - x0) ** 2 + (y1 - y0) ** 2) ** 0.5 + 20
            config = CrawlConfig(seeds=[f"{lat},{lng}"], area=Circle(lat, lng, radius),
                                 history=True, zoom=zoom, views=views, client=client)
            summary = crawl(config, dataset)
    print(f"dataset: {summary}")
    return dataset
