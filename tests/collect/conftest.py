from __future__ import annotations

import pytest

from perloc.sim.city import DEFAULT_CAPTURES, City, CityConfig
from perloc.sim.server import StreetViewServer

# two captures: every link kind (spatial, temporal) and a date filter, a third of the
# panoramas fewer than the default three
CRAWL_CITY = CityConfig(seed=21, blocks=(2, 1), captures=DEFAULT_CAPTURES[:2])


@pytest.fixture(scope="session")
def crawl_city() -> City:
    return City(CRAWL_CITY)


@pytest.fixture(scope="session")
def crawl_server(crawl_city, tmp_path_factory):
    """The loopback server with an on-disk tile cache shared by every crawl test."""
    cache = tmp_path_factory.mktemp("tile-cache")
    with StreetViewServer(crawl_city, cache_dir=cache) as server:
        yield server


def area_of(city: City) -> tuple[float, float, float]:
    """A circle over the western block and a bit of the eastern one."""
    x, y = city.pitch_x * 0.6, city.pitch_y * 0.5
    lat, lng = city.to_latlng(x, y)
    return lat, lng, 0.75 * city.pitch_x


def reachable_inside(city: City, seed: str, lat: float, lng: float, radius: float,
                     history: bool) -> set[str]:
    """Ground truth: panoramas inside the circle reachable from the seed through inside ones."""
    from perloc.collect.area import Circle

    area = Circle(lat, lng, radius)
    inside = {p for p in city.nodes if area.contains(*city.latlng(p))}
    seen, todo = {seed}, [seed]
    while todo:
        node = city.nodes[todo.pop()]
        for other in node.links + (node.history if history else []):
            if other in inside and other not in seen:
                seen.add(other)
                todo.append(other)
    return seen
