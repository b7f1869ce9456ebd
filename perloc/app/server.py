"""``perloc serve``: a local web page and JSON API that localize photos with one model.

The model (and its localizer: features, shortlist, verification, pose, confidence) is
loaded once per worker process; each request is one photo. Routes:

    GET  /                      the page (Leaflet map, drop photos, see the answers)
    POST /api/localize          multipart ``image``; ``shortlist``, ``top`` -> the answer
    GET  /api/health            {"status": "ok", ...}
    GET  /api/model             what the model is: encoding, calibration, images, area
    GET  /api/thumbnail/{i}     database view ``i`` as a JPEG thumbnail (by index only)
    GET  /api/streets.geojson   the city's streets; /api/panoramas.geojson its panoramas
    GET  /docs, /openapi.json   the API's OpenAPI schema (FastAPI)

Bad input gets a 4xx with ``{"error": "..."}``; nothing else of the server's insides
reaches the client. Uploads are bounded in bytes and pixels before they are decoded.
"""

from __future__ import annotations

import asyncio
import contextlib
import io
import json
import os
import signal
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Annotated

import cv2
import faiss
import numpy as np
import uvicorn
from fastapi import FastAPI, File, Request, UploadFile
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from PIL import Image, UnidentifiedImageError
from threadpoolctl import threadpool_limits

from perloc import __version__
from perloc.errors import ConfigError, PerlocError
from perloc.geo.prior import Prior
from perloc.layout import PANORAMAS_GEOJSON, STREETS_FILE
from perloc.localize import Localizer

STATIC = Path(__file__).parent / "static"
ENV_CONFIG = "PERLOC_SERVE"  # the app's settings for uvicorn's worker processes


class PhotoError(PerlocError):
    """An upload that cannot be localized; ``status`` is the HTTP status to answer."""

    def __init__(self, message: str, status: int = 400) -> None:
        super().__init__(message)
        self.status = status


@dataclass(frozen=True)
class ServeConfig:
    model: str
    dataset: str | None = None
    max_upload_mb: float = 20.0
    max_pixels: int = 50_000_000
    token: str | None = None
    top: int = 10  # database views returned per answer
    streets: str | None = None  # a GeoJSON of street lines (default: the synthetic city's)
    threads: int = 1  # compute threads of each worker process (OpenCV, BLAS, faiss)

    def to_env(self) -> str:
        return json.dumps(asdict(self))

    @classmethod
    def from_env(cls) -> ServeConfig:
        return cls(**json.loads(os.environ[ENV_CONFIG]))


def read_upload(data: bytes, config: ServeConfig) -> np.ndarray:
    """The BGR pixels of an uploaded photo, its size checked before it is decoded."""
    if not data:
        raise PhotoError("the upload is empty: send an image file in the 'image' field")
    if len(data) > config.max_upload_mb * 2**20:
        raise PhotoError(f"the upload is {len(data) / 2**20:.1f} MB, over the server's "
                         f"limit of {config.max_upload_mb:g} MB", 413)
    try:
        with Image.open(io.BytesIO(data)) as probe:  # reads the header only
            width, height = probe.size
            if width * height > config.max_pixels:
                raise PhotoError(f"the image is {width} x {height} = "
                                 f"{width * height / 1e6:.0f} MP, over the server's limit of "
                                 f"{config.max_pixels / 1e6:g} MP", 413)
            probe.load()  # truncated or corrupt data fails here
            rgb = np.asarray(probe.convert("RGB"))
    except UnidentifiedImageError:
        raise PhotoError("not an image perloc can read (send JPEG, PNG or another common "
                         "format)", 415) from None
    except (OSError, ValueError, Image.DecompressionBombError) as exc:
        raise PhotoError(f"the image is truncated or corrupt ({exc})") from None
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)


def limit_threads(threads: int):
    """Cap this process's compute threads (OpenCV, BLAS/OpenMP, faiss): a worker process
    per core then scales with the cores instead of competing for them."""
    cv2.setNumThreads(threads)
    faiss.omp_set_num_threads(threads)
    return threadpool_limits(threads)


class LocalizeService:
    """The loaded model and localizer; one photo at a time per process, on one thread of
    its own (``executor``), with ``config.threads`` compute threads: processes run side
    by side (``--workers``, one per core by default).

    One thread does all the work so that its memory comes from one malloc arena: with a
    thread pool, each thread's arena keeps its peak, and memory grows with the requests."""

    def __init__(self, config: ServeConfig) -> None:
        self.config = config
        self._limits = limit_threads(config.threads)
        self.localizer = Localizer(config.model, dataset=config.dataset)
        self.model = self.localizer.model
        self._lock = threading.Lock()
        self.executor = ThreadPoolExecutor(1, thread_name_prefix="perloc-localize")
        db = self.model.database
        self.names = list(db.names)
        self.latlng = np.asarray(self.localizer.latlng, np.float64)
        self.root = self.localizer.dataset

    def describe(self) -> dict:
        finite = np.isfinite(self.latlng).all(axis=1)
        area = None
        if finite.any():
            lat, lng = self.latlng[finite, 0], self.latlng[finite, 1]
            area = {"south": float(lat.min()), "west": float(lng.min()),
                    "north": float(lat.max()), "east": float(lng.max())}
        loc = self.localizer
        return {"model": str(self.model.folder), "encoding": self.model.database.name,
                "calibration": self.model.default_calibration, "images": len(self.names),
                "area": area, "confidence": loc.confidence is not None,
                "depth": bool(loc.has_depth), "shortlist": loc.config.shortlist}

    def localize(self, image: np.ndarray, photo: str, shortlist: int | None = None,
                 top: int | None = None, near=None) -> dict:
        loc = self.localizer
        if shortlist is not None:
            if not 1 <= shortlist <= 500:
                raise PhotoError(f"shortlist {shortlist}: use 1..500")
            loc = loc.with_config(shortlist=shortlist)
        top = self.config.top if top is None else top
        if not 0 <= top <= 100:
            raise PhotoError(f"top {top}: use 0..100")
        t = time.perf_counter()
        with self._lock:
            answer = loc.localize(image, photo, near=near)
        d = answer.to_json()
        d["timings"] = {**answer.timings, "localize": time.perf_counter() - t}
        supports = {s.image: s for s in answer.supports}
        views = []
        for rank, index in enumerate((answer.ranking or answer.shortlist)[:top], start=1):
            name = self.names[index]
            s = supports.get(name)
            lat, lng = self.latlng[index]
            views.append({"rank": rank, "index": int(index), "image": name,
                          "lat": float(lat) if np.isfinite(lat) else None,
                          "lng": float(lng) if np.isfinite(lng) else None,
                          "score": s.score if s else None, "inliers": s.inliers if s else 0})
        d["top"] = views
        d["matches"] = {"query": answer.inlier_query_xy, "database": answer.inlier_database_xy}
        return d

    def thumbnail(self, index: int, width: int = 320) -> bytes:
        if not 0 <= index < len(self.names) or self.root is None:
            raise PhotoError(f"no database image {index}", 404)
        path = Path(self.root) / self.names[index]
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise PhotoError(f"database image {index} is not on disk", 404)
        scale = width / image.shape[1]
        if scale < 1:
            image = cv2.resize(image, (width, round(image.shape[0] * scale)),
                               interpolation=cv2.INTER_AREA)
        return cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 85])[1].tobytes()

    def geojson(self, which: str) -> dict:
        """The dataset's panoramas, or the streets (``--streets``, else the synthetic
        city's beside the dataset, as ``make demo`` lays them out); empty when absent."""
        if which == "panoramas":
            path = Path(self.root) / PANORAMAS_GEOJSON if self.root else None
        elif self.config.streets:
            path = Path(self.config.streets)
        else:
            path = Path(self.root).parent / "city" / STREETS_FILE if self.root else None
        if path is None or not path.is_file():
            return {"type": "FeatureCollection", "features": []}
        return json.loads(path.read_text())


def create_app(config: ServeConfig, service: LocalizeService | None = None):
    """The FastAPI application (``service`` loads the model unless given)."""
    service = service or LocalizeService(config)
    app = FastAPI(title="perloc", version=_version(),
                  description="Where was this photo taken? Visual place recognition with "
                              "per-location classifiers, verification and a calibrated "
                              "probability.")

    @app.exception_handler(PhotoError)
    async def photo_error(request: Request, exc: PhotoError):
        return JSONResponse({"error": str(exc)}, status_code=exc.status)

    @app.exception_handler(RequestValidationError)
    async def bad_request(request: Request, exc: RequestValidationError):
        problems = "; ".join(f"{'.'.join(str(x) for x in e['loc'])}: {e['msg']}"
                             for e in exc.errors())
        return JSONResponse({"error": f"bad request ({problems}): send the photo as "
                                      "multipart form data in the 'image' field"},
                            status_code=422)

    @app.exception_handler(Exception)
    async def internal_error(request: Request, exc: Exception):
        return JSONResponse({"error": "internal error (see the server's log)"},
                            status_code=500)

    @app.middleware("http")
    async def require_token(request: Request, call_next):
        if config.token and request.url.path.startswith("/api/"):
            given = request.headers.get("Authorization", "").removeprefix("Bearer ").strip() \
                or request.query_params.get("token", "")
            if given != config.token:
                return JSONResponse({"error": "this server needs its token (--token): send "
                                              "'Authorization: Bearer TOKEN'"}, status_code=401)
        length = request.headers.get("Content-Length")
        if length and length.isdigit() and int(length) > (config.max_upload_mb + 1) * 2**20:
            return JSONResponse({"error": f"the upload is {int(length) / 2**20:.1f} MB, over "
                                          f"the server's limit of {config.max_upload_mb:g} MB"},
                                status_code=413)
        return await call_next(request)

    @app.get("/", include_in_schema=False)
    def page():
        return FileResponse(STATIC / "index.html")

    app.mount("/static", StaticFiles(directory=STATIC), name="static")

    @app.get("/api/health")
    def health() -> dict:
        return {"status": "ok", "images": len(service.names)}

    @app.get("/api/model")
    def model() -> dict:
        return service.describe()

    def answer(data: bytes, photo: str, shortlist: int | None, top: int | None,
               near: str | None) -> dict:
        t = time.perf_counter()
        pixels = read_upload(data, config)
        decode = time.perf_counter() - t
        try:  # a prior: "LAT,LNG,RADIUS_M", or "exif" (the photo's own GPS fix, if any)
            prior = (Prior.from_exif(data) if near == "exif" else
                     Prior.parse(near) if near else None)
        except ConfigError as exc:
            raise PhotoError(f"near {exc.value}: {exc.reason}") from None
        answer = service.localize(pixels, photo, shortlist, top, prior)
        answer["timings"]["decode"] = decode
        answer["timings"]["total"] = time.perf_counter() - t
        return answer

    @app.post("/api/localize")
    async def localize(image: Annotated[UploadFile, File(description="the photo")],
                       shortlist: int | None = None, top: int | None = None,
                       near: str | None = None) -> dict:
        data = await image.read(int((config.max_upload_mb + 1) * 2**20))
        return await asyncio.get_running_loop().run_in_executor(
            service.executor, answer, data, image.filename or "photo", shortlist, top, near)

    @app.get("/api/thumbnail/{index}")
    def thumbnail(index: int):
        return Response(service.thumbnail(index), media_type="image/jpeg")

    @app.get("/api/streets.geojson")
    def streets() -> dict:
        return service.geojson("streets")

    @app.get("/api/panoramas.geojson")
    def panoramas() -> dict:
        return service.geojson("panoramas")

    return app


def app_from_env():
    """The application of a uvicorn worker process (``--workers``)."""
    return create_app(ServeConfig.from_env())


def _version() -> str:
    return __version__


LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")


def serve(config: ServeConfig, host: str = "127.0.0.1", port: int = 8000,
          workers: int = 1) -> None:
    """Run the server until SIGINT/SIGTERM (requests in flight finish)."""
    if host not in LOOPBACK_HOSTS and not config.token:
        print(f"perloc serve: warning: listening on {host} without --token: anyone who "
              "can reach this port can use the model (there is no authentication)",
              file=sys.stderr)
    if workers > 1:
        os.environ[ENV_CONFIG] = config.to_env()
        uvicorn.run("perloc.app.server:app_from_env", factory=True, host=host, port=port,
                    workers=workers, log_level="warning", timeout_graceful_shutdown=30)
    else:
        server = GracefulServer(uvicorn.Config(create_app(config), host=host, port=port,
                                                log_level="warning",
                                                timeout_graceful_shutdown=30))
        server.run()


class GracefulServer(uvicorn.Server):
    """uvicorn's server, ending with exit code 0 after SIGINT/SIGTERM once the requests in
    flight have finished (uvicorn itself raises the signal again at the end)."""

    @contextlib.contextmanager
    def capture_signals(self):
        previous = {sig: signal.signal(sig, self.handle_exit)
                    for sig in (signal.SIGINT, signal.SIGTERM)}
        try:
            yield
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
