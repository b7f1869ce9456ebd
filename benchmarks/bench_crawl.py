"""Crawl throughput against the loopback server with 50 ms added to every reply.

The bar: requests per second at least 70% of the latency-bound ideal
(requests allowed in flight / 0.05 s) with 8 panoramas in flight. The server
runs in its own process (``perloc sim serve``), as it would for a user, and
its tiles are rendered by a first, latency-free crawl and cached on disk
(benchmarks/.cache), so that what is measured is the crawler, not the
renderer; cut-outs are off for the same reason (CPU work, see
bench_cutouts.py).

    python benchmarks/bench_crawl.py [--zoom 2] [--max-requests 16]
"""

from __future__ import annotations

from perloc.cpu import pin

pin()  # before numpy loads: the same kernels on every x86-64 CPU (perloc/cpu.py)

import argparse
import json
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

from perloc.collect.area import Circle
from perloc.collect.client import ClientConfig
from perloc.collect.crawler import CrawlConfig, crawl
from perloc.collect.dataset import ViewConfig
from perloc.sim.build import build_city
from perloc.sim.city import CityConfig

CACHE = Path(__file__).resolve().parent / ".cache" / "crawl"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _post(url: str, body: dict | None = None) -> None:
    data = json.dumps(body or {}).encode()
    urllib.request.urlopen(urllib.request.Request(url, data=data, method="POST")).read()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--zoom", type=int, default=2)
    parser.add_argument("--blocks", type=int, default=2)
    parser.add_argument("--max-requests", type=int, default=16)
    parser.add_argument("--panoramas-in-flight", type=int, default=8)
    parser.add_argument("--latency", type=float, default=0.05)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    folder = CACHE / f"city{args.blocks}"
    city = build_city(CityConfig(seed=3, blocks=(args.blocks, args.blocks)), folder)
    port = _free_port()
    server = subprocess.Popen([sys.executable, "-m", "perloc.cli", "sim", "serve", str(folder),
                               "--port", str(port)], stdout=subprocess.DEVNULL)
    base = f"http://127.0.0.1:{port}"
    try:
        for _ in range(100):
            try:
                urllib.request.urlopen(f"{base}/_perloc/faults").read()
                break
            except OSError:
                time.sleep(0.1)
        x0, y0, x1, y1 = city.extent
        lat, lng = city.to_latlng((x0 + x1) / 2, (y0 + y1) / 2)

        def one_crawl() -> tuple[float, int, int]:
            with tempfile.TemporaryDirectory() as tmp:
                config = CrawlConfig(
                    seeds=[f"{lat},{lng}"], area=Circle(lat, lng, 2000), history=True,
                    zoom=args.zoom, panoramas_in_flight=args.panoramas_in_flight,
                    views=ViewConfig(enabled=False), progress=False,
                    client=ClientConfig.for_base(base, max_requests=args.max_requests),
                )
                _post(f"{base}/_perloc/log/clear")
                t0 = time.perf_counter()
                summary = crawl(config, Path(tmp) / "ds")
                wall = time.perf_counter() - t0
            n = len(json.loads(urllib.request.urlopen(f"{base}/_perloc/log").read()))
            return n / wall, n, summary.counts.get("done", 0)

        print("warming the server's tile cache (renders each panorama once) ...", flush=True)
        one_crawl()
        _post(f"{base}/_perloc/faults", {"latency": args.latency})
        runs = [one_crawl() for _ in range(args.repeat)]
        rps = statistics.median(r[0] for r in runs)
        ideal = args.max_requests / args.latency
        print(f"{runs[0][2]} panoramas at zoom {args.zoom}, {runs[0][1]} requests per crawl, "
              f"{args.panoramas_in_flight} panoramas in flight, {args.max_requests} requests "
              f"allowed, {args.latency * 1000:.0f} ms per reply")
        print(f"median of {args.repeat}: {rps:.0f} requests/s; latency-bound ideal "
              f"{ideal:.0f}/s; ratio {rps / ideal:.2f} (bar 0.70: "
              f"{'met' if rps / ideal >= 0.7 else 'NOT met'})")
    finally:
        server.terminate()
        server.wait()


if __name__ == "__main__":
    sys.exit(main())
