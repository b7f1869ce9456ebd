"""``perloc query``: rank the database places for query photos with a trained model."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from perloc.errors import PerlocError
from perloc.learn.model import Model, load_model


class QueryError(PerlocError):
    """Query images that cannot be used."""


@dataclass
class Match:
    rank: int
    image: str
    lat: float
    lng: float
    score: float

    def to_json(self) -> dict:
        return {"rank": self.rank, "image": self.image,
                "lat": None if np.isnan(self.lat) else self.lat,
                "lng": None if np.isnan(self.lng) else self.lng, "score": self.score}


def read_query_images(paths: list[str | Path]) -> list[np.ndarray]:
    images = []
    for p in paths:
        if not Path(p).is_file():
            raise QueryError(f"{p}: no such file")
        image = cv2.imdecode(np.fromfile(str(p), np.uint8), cv2.IMREAD_COLOR)
        if image is None:
            raise QueryError(f"{p}: not a readable image")
        images.append(image)
    return images


def query_images(model: Model | str | Path, paths: list[str | Path], top: int = 10,
                 calibration: str | None = None) -> list[list[Match]]:
    """Encode the query photos with the model's encoder, score them together, rank."""
    if not isinstance(model, Model):
        model = load_model(model)
    if top < 1:
        raise QueryError(f"--top {top}: must be at least 1")
    encoder = model.database.encoding.encoder()
    if encoder.kind == "import":
        raise QueryError(f"{model.database.encoding.folder}: imported descriptors have no "
                         "encoder; score precomputed query descriptors with Model.query")
    images = read_query_images(paths)
    queries = encoder.encode_images(images)
    idx, scores = model.query(queries, top=top, calibration=calibration)
    names = model.database.names
    shown = np.unique(idx)
    where = dict(zip(shown.tolist(), model.latlng(shown), strict=True))
    return [[Match(r + 1, names[j], float(where[j][0]), float(where[j][1]), float(s))
             for r, (j, s) in enumerate(zip(row, srow, strict=True))]
            for row, srow in zip(idx, scores, strict=True)]


def format_matches(path: str | Path, matches: list[Match]) -> str:
    lines = [f"{path}"]
    for m in matches:
        pos = "" if np.isnan(m.lat) else f"{m.lat:.6f},{m.lng:.6f}"
        lines.append(f"  {m.rank:3d}  {m.score:.6f}  {pos:>22}  {m.image}")
    return "\n".join(lines)
