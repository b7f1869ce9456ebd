"""``perloc features``: extract local features of every image into one HDF5 file, on Dask.

The default scheduler is a local cluster sized to the machine; pass the
address of an existing Dask scheduler to run the same job there. Results do
not depend on the number of workers: each image's features are computed
alone and stored under its name. Images already in the file are skipped, so
an interrupted run resumes. Unreadable images are reported and skipped.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from perloc.features.sift import SiftConfig, extract
from perloc.features.store import FeatureStore
from perloc.parallel import close_client, make_client

BATCH = 8


@dataclass
class ExtractSummary:
    path: Path
    extracted: int
    skipped_done: int
    failed: list[tuple[str, str]] = field(default_factory=list)

    def __str__(self) -> str:
        text = (f"{self.path}: {self.extracted} images extracted, {self.skipped_done} already "
                f"done, {len(self.failed)} unreadable")
        for name, reason in self.failed[:10]:
            text += f"\n  skipped {name}: {reason}"
        return text


def _extract_batch(root: str, names: list[str], config: SiftConfig) -> list[tuple]:
    """Runs on a worker: read and describe a few images (errors are returned, not raised)."""
    cv2.setNumThreads(1)
    sift = cv2.SIFT_create()
    out = []
    for name in names:
        path = os.path.join(root, name)
        try:
            data = np.fromfile(path, np.uint8)
        except OSError as exc:
            out.append((name, None, None, f"cannot read ({exc.strerror})"))
            continue
        image = cv2.imdecode(data, cv2.IMREAD_GRAYSCALE) if data.size else None
        if image is None:
            out.append((name, None, None, "not a decodable image (corrupt, truncated or empty)"))
            continue
        kp, desc = extract(image, config, sift)
        out.append((name, kp, desc, None))
    return out


def extract_features(root: str | Path, names: list[str], out: str | Path,
                     config: SiftConfig | None = None, scheduler: str | None = None,
                     n_workers: int | None = None, progress: bool = True) -> ExtractSummary:
    """Extract what ``out`` lacks; ``config=None`` keeps the settings of an existing file."""
    out = Path(out)
    if config is None and out.is_file():
        with FeatureStore(out) as existing:
            config = SiftConfig.from_json(existing.config)
    config = config or SiftConfig()
    out.parent.mkdir(parents=True, exist_ok=True)
    store = FeatureStore(out, "a", config=config.to_json())
    try:
        todo = [n for n in names if n not in store]
        summary = ExtractSummary(out, 0, len(names) - len(todo))
        if not todo:
            return summary
        from dask.distributed import as_completed

        client, cluster = make_client(scheduler, n_workers)
        try:
            batches = [todo[i:i + BATCH] for i in range(0, len(todo), BATCH)]
            futures = client.map(_extract_batch, [str(root)] * len(batches), batches,
                                 [config] * len(batches), pure=False)
            bar = tqdm(total=len(todo), desc="features", unit="img", disable=not progress)
            for k, future in enumerate(as_completed(futures)):
                for name, kp, desc, error in future.result():
                    if error:
                        summary.failed.append((name, error))
                    else:
                        store.put(name, kp, desc)
                        summary.extracted += 1
                    bar.update(1)
                if k % 16 == 15:
                    store.flush()  # what is flushed survives an interruption
                future.release()
            bar.close()
        finally:
            close_client(client, cluster)
        summary.failed.sort()
        return summary
    finally:
        store.close()
