from __future__ import annotations

import cv2
import numpy as np
import pytest

from perloc.collect.cutouts import CutoutPlan, default_views
from tests.conftest import SHARED

REAL_PANO = "data/street_panoramas/fuenwang_Equirec2Perspec/src/image.jpg"


@pytest.fixture(scope="session")
def real_views(tmp_path_factory) -> list:
    """Perspective views (640x480) of the real panorama: 12 yaws at pitch 4."""
    from tests.conftest import shared_dir

    shared = shared_dir()
    pano = cv2.imread(str(shared / REAL_PANO))
    small = cv2.resize(pano, (3328, 1664), interpolation=cv2.INTER_AREA)
    plan = CutoutPlan(3328, 1664)
    return [plan.cut_image(small, 0.0, v) for v in default_views(12, (4.0,), 90, (640, 480))]


@pytest.fixture(scope="session")
def view_folder(real_views, tmp_path_factory):
    folder = tmp_path_factory.mktemp("views")
    for i, v in enumerate(real_views):
        cv2.imwrite(str(folder / f"view_{i:02d}.jpg"), v)
    return folder


def nordland(kind: str, n: int = 40) -> list[np.ndarray]:
    folder = SHARED / "data/nordland_seqslam_64x32/datasets/nordland_trimmed" / kind
    files = sorted(folder.glob("images-*.png"))[200:200 + n]
    return [cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) for f in files]
