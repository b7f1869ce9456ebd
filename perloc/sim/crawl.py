"""A synthetic city as a dataset: built, served on loopback over the Street View protocol,
and crawled like any area (what the demo, the benchmark and perloc scale start from)."""

from __future__ import annotations

import os
from pathlib import Path

from perloc.collect.area import Circle
from perloc.collect.client import ClientConfig
from perloc.collect.crawler import CrawlConfig, crawl, resume
from perloc.collect.dataset import ViewConfig
from perloc.collect.state import STATE_FILE
from perloc.locks import writing
from perloc.sim.build import build_city
from perloc.sim.city import CityConfig
from perloc.sim.server import StreetViewServer


def crawl_city(out: Path, city_config: CityConfig, zoom: int, n_queries: int,
               views: ViewConfig, render_workers: int | None = None,
               writer: str = "perloc demo") -> Path:
    """Build the city (and ``n_queries`` query photos) into ``OUT/city``, serve it on
    loopback and crawl it with its history into ``OUT/dataset`` (resumed if begun); return
    the dataset folder. ``render_workers``: processes rendering the query photos and the
    server's panoramas (default: one per core); ``writer``: who holds ``OUT``'s lock."""
    out = Path(out)
    with writing(out, writer):
        city_dir = out / "city"
        if (city_dir / "city.json").is_file() and n_queries and \
                (city_dir / "queries.csv").is_file():
            n_queries = 0  # the query photos are there already
        workers = render_workers or os.cpu_count() or 1
        city = build_city(city_config, city_dir, n_queries=n_queries, query_pano_width=2048,
                          workers=workers)
        bx, by = city_config.blocks
        print(f"city:    {len(city.nodes)} panoramas in {len(city.config.captures)} captures "
              f"({bx}x{by} blocks, seed {city_config.seed}) -> {city_dir}")
        dataset = out / "dataset"
        # rendering in one process per core: the crawl waits for the renderer, not the network
        with StreetViewServer(city, cache_dir=city_dir / "cache",
                              render_workers=workers) as server:
            print(f"server:  {server.url} (Street View protocol on loopback)")
            # the server renders on first request, several panoramas at once: be patient
            client = ClientConfig.for_base(server.url, timeout=120.0)
            if (dataset / STATE_FILE).exists():
                # the same city, served again (on another port): what failed is tried again
                summary = resume(dataset, client, moved=True, retry_failed=True)
            else:
                x0, y0, x1, y1 = city.extent
                lat, lng = city.to_latlng((x0 + x1) / 2, (y0 + y1) / 2)
                radius = 0.5 * ((x1 - x0) ** 2 + (y1 - y0) ** 2) ** 0.5 + 20
                config = CrawlConfig(seeds=[f"{lat},{lng}"], area=Circle(lat, lng, radius),
                                     history=True, zoom=zoom, views=views, client=client)
                summary = crawl(config, dataset)
        print(f"dataset: {summary}")
        return dataset
