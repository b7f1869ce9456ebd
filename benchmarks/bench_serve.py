"""``perloc serve`` under load: HTTP overhead, concurrency, throughput per worker, memory.

The model and dataset are bench_localize's (a small demo city, FV128, built once into
benchmarks/.cache/localize); the photos are 640x480 JPEGs rendered from that city as the
demo's queries are (2048-px panoramas), cached.

1. Warm latency of one photo through HTTP (``POST /api/localize`` to ``perloc serve
   --workers 1`` in its own process, one request at a time) against the same call in
   process (``LocalizeService.localize`` on the decoded upload), alternating photo by
   photo; the median of the per-photo ratios (bar: HTTP at most 1.2x).
2. 8 concurrent clients x ``--requests`` each (default 200) against ``--workers 1`` and
   ``--workers 2``: errors (bar: none), p50/p95 latency, throughput and its ratio from 1
   to 2 workers (bar: at least 1.6x on 2 cores).
3. Memory: the server's RSS (all its processes) after the first 50 requests and after
   1,000 (bar: within 10%).

    python benchmarks/bench_serve.py [--requests 200] [--clients 8] [--photos 16]
"""

from __future__ import annotations

from perloc.cpu import pin

pin()  # before numpy loads: the same kernels on every x86-64 CPU (perloc/cpu.py)

import argparse
import json
import signal
import socket
import statistics
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import cv2
import psutil

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_localize import CACHE, dataset_folder  # noqa: E402

from perloc.layout import MODELS  # noqa: E402


def jpeg_photos(dataset: Path, n: int) -> list[bytes]:
    from perloc.sim.build import load_city

    folder = CACHE / "serve_photos"
    folder.mkdir(parents=True, exist_ok=True)
    files = sorted(folder.glob("*.jpg"))
    if len(files) < n:
        city, _ = load_city(dataset.parent / "city")
        for q in city.queries(n, size=(640, 480), pano_width=2048, stream=7):
            cv2.imwrite(str(folder / f"{q.name}.jpg"), q.image, [cv2.IMWRITE_JPEG_QUALITY, 95])
        files = sorted(folder.glob("*.jpg"))
    return [f.read_bytes() for f in files[:n]]


def multipart(content: bytes) -> tuple[bytes, dict]:
    boundary = "perloc-bench"
    body = (f"--{boundary}\r\nContent-Disposition: form-data; name=\"image\"; "
            f"filename=\"photo.jpg\"\r\nContent-Type: image/jpeg\r\n\r\n").encode() + \
        content + f"\r\n--{boundary}--\r\n".encode()
    return body, {"Content-Type": f"multipart/form-data; boundary={boundary}"}


class Served:
    def __init__(self, model: Path, workers: int) -> None:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            self.port = s.getsockname()[1]
        self.url = f"http://127.0.0.1:{self.port}"
        self.proc = subprocess.Popen([sys.executable, "-m", "perloc.cli", "serve", str(model),
                                      "--port", str(self.port), "--workers", str(workers)],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        deadline = time.monotonic() + 180
        while True:
            try:
                urllib.request.urlopen(self.url + "/api/health", timeout=5).read()
                break
            except OSError:
                if time.monotonic() > deadline or self.proc.poll() is not None:
                    raise RuntimeError("perloc serve did not start") from None
                time.sleep(0.3)

    def localize(self, content: bytes) -> tuple[int, float]:
        body, headers = multipart(content)
        req = urllib.request.Request(self.url + "/api/localize", data=body, headers=headers)
        t = time.perf_counter()
        try:
            with urllib.request.urlopen(req, timeout=300) as r:
                r.read()
                status = r.status
        except urllib.error.HTTPError as e:
            status = e.code
        except OSError:
            status = 0
        return status, time.perf_counter() - t

    def rss(self) -> int:
        p = psutil.Process(self.proc.pid)
        return sum(q.memory_info().rss for q in [p, *p.children(recursive=True)])

    def stop(self) -> None:
        self.proc.send_signal(signal.SIGINT)
        try:
            self.proc.wait(60)
        except subprocess.TimeoutExpired:
            self.proc.kill()


def warm_latency(model: Path, photos: list[bytes], repeat: int) -> dict:
    """The same photo in process, then through HTTP, photo after photo: a slow spell of
    the shared machine hits both sides alike. The ratio is the median of the photos'."""
    from perloc.app.server import LocalizeService, ServeConfig, read_upload

    config = ServeConfig(model=str(model))
    service = LocalizeService(config)  # the server's settings: one compute thread
    served = Served(model, 1)
    inproc, http = [], []
    try:
        service.localize(read_upload(photos[0], config), "warm")
        served.localize(photos[0])
        for _ in range(repeat):
            for content in photos:
                t = time.perf_counter()
                service.localize(read_upload(content, config), "photo")
                inproc.append(time.perf_counter() - t)
                status, seconds = served.localize(content)
                assert status == 200, status
                http.append(seconds)
    finally:
        served.stop()
    a, b = statistics.median(inproc), statistics.median(http)
    ratio = statistics.median(h / i for h, i in zip(http, inproc, strict=True))
    return {"in_process_ms": 1000 * a, "http_ms": 1000 * b, "ratio": ratio}


def load(model: Path, photos: list[bytes], workers: int, clients: int, requests: int,
         memory: bool) -> dict:
    served = Served(model, workers)
    latencies, errors, marks = [], [], {}
    lock = threading.Lock()
    done = [0]

    def client(k: int) -> None:
        for i in range(requests):
            status, seconds = served.localize(photos[(k * requests + i) % len(photos)])
            with lock:
                latencies.append(seconds)
                if status != 200:
                    errors.append(status)
                done[0] += 1
                if memory and done[0] in (50, 1000):
                    marks[done[0]] = served.rss()

    try:
        for content in photos[:2 * workers]:  # every worker warm
            served.localize(content)
        t = time.perf_counter()
        threads = [threading.Thread(target=client, args=(k,)) for k in range(clients)]
        for th in threads:
            th.start()
        for th in threads:
            th.join()
        wall = time.perf_counter() - t
    finally:
        served.stop()
    latencies.sort()
    n = len(latencies)
    out = {"workers": workers, "requests": n, "errors": len(errors),
           "p50_ms": 1000 * latencies[n // 2], "p95_ms": 1000 * latencies[int(0.95 * n) - 1],
           "throughput_per_s": n / wall, "seconds": wall}
    if memory and 1000 in marks:
        out["rss_after_50_mib"] = marks[50] / 2**20
        out["rss_after_1000_mib"] = marks[1000] / 2**20
        out["rss_growth"] = marks[1000] / marks[50] - 1
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset")
    ap.add_argument("--requests", type=int, default=200, help="per client")
    ap.add_argument("--clients", type=int, default=8)
    ap.add_argument("--photos", type=int, default=16)
    ap.add_argument("--repeat", type=int, default=2)
    args = ap.parse_args()
    dataset, where = dataset_folder(args.dataset)
    model = dataset / MODELS / "fv128"
    photos = jpeg_photos(dataset, args.photos)
    print(f"dataset: {where}; {len(photos)} photos 640x480", flush=True)
    warm = warm_latency(model, photos, args.repeat)
    print(f"warm latency: in process {warm['in_process_ms']:.0f} ms, through HTTP "
          f"{warm['http_ms']:.0f} ms: {warm['ratio']:.2f}x (bar 1.2x)", flush=True)
    runs = []
    for workers in (1, 2):
        r = load(model, photos, workers, args.clients, args.requests,
                 memory=workers == 1 and args.clients * args.requests >= 1000)
        runs.append(r)
        print(f"--workers {workers}: {r['requests']} requests from {args.clients} clients, "
              f"{r['errors']} errors, p50 {r['p50_ms']:.0f} ms, p95 {r['p95_ms']:.0f} ms, "
              f"{r['throughput_per_s']:.2f} photos/s", flush=True)
        if "rss_growth" in r:
            print(f"memory: {r['rss_after_50_mib']:.0f} MiB after 50 requests, "
                  f"{r['rss_after_1000_mib']:.0f} MiB after 1,000: "
                  f"{100 * r['rss_growth']:+.1f}% (bar 10%)", flush=True)
    ratio = runs[1]["throughput_per_s"] / runs[0]["throughput_per_s"]
    print(f"throughput 1 -> 2 workers: {ratio:.2f}x (bar 1.6x)")
    print(json.dumps({"warm": warm, "load": runs, "scaling": ratio}))


if __name__ == "__main__":
    main()
