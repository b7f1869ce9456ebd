from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from perloc.collect.panorama import (
    PanoramaError,
    TileGrid,
    black_fraction,
    decode_tile,
    equirect_rays,
    rays_to_equirect,
    read_panorama,
    read_tile_folder,
    stitch_tiles,
    zoom_sizes_13312,
    zoom_sizes_16384,
)
from tests.conftest import CASSETTES, load_cassette

ROBOLYST = "data/street_panoramas/robolyst_streetview/tiles/EVGmA-L6LuI_7-elZaDq1g/zoom3"


def test_grids_follow_the_sizes_given():
    gen13 = zoom_sizes_13312()
    assert [gen13[z][0] for z in range(6)] == [416, 832, 1664, 3328, 6656, 13312]
    assert (TileGrid(*gen13[5]).cols, TileGrid(*gen13[5]).rows) == (26, 13)
    assert (TileGrid(*gen13[3]).cols, TileGrid(*gen13[3]).rows) == (7, 4)
    gen16 = zoom_sizes_16384()
    assert (TileGrid(*gen16[5]).cols, TileGrid(*gen16[5]).rows) == (32, 16)
    assert (TileGrid(*gen16[0]).cols, TileGrid(*gen16[0]).rows) == (1, 1)
    # an unusual width gets its own grid: nothing comes from a table
    assert (TileGrid(5000, 2500).cols, TileGrid(5000, 2500).rows) == (10, 5)


@pytest.mark.shared
def test_stitch_real_zoom3_tiles_crops_the_padding(shared):
    folder = shared / ROBOLYST
    manifest = json.loads((folder / "tiles_manifest.json").read_text())
    assert len(manifest) == 32
    pano = read_tile_folder(folder, TileGrid(3328, 1664))
    assert pano.shape == (1664, 3328, 3)
    # the black right/bottom border of the mosaic is gone
    assert black_fraction(pano) < 0.01
    assert black_fraction(pano[:, -16:]) < 0.01 and black_fraction(pano[-16:]) < 0.01
    # and the crop is exact: the image wraps around seamlessly at 3328
    g = pano.astype(np.float64).mean(axis=2)
    seam = np.abs(g[:, -1] - g[:, 0]).mean()
    neighbours = np.abs(g[:, 1:] - g[:, :-1]).mean()
    assert seam < 3 * neighbours
    # columns right of 3328 in the mosaic repeat the start: a wrong width shows a jump
    wrong = read_tile_folder(folder, TileGrid(3456, 1664)).astype(np.float64).mean(axis=2)
    assert np.abs(wrong[:, -1] - wrong[:, 0]).mean() > 3 * neighbours


@pytest.mark.shared
def test_all_black_tiles_are_reported_not_stitched(shared):
    cassette = CASSETTES(shared) / "test_on_image_that_throws_UnidentifiedImageError_2.yaml"
    tiles = {}
    for it in load_cassette(cassette):
        x = int(it["request"]["uri"].split("x=")[1].split("&")[0])
        tiles[(x, 0)] = decode_tile(it["response"]["body"]["string"])
    with pytest.raises(PanoramaError, match="black"):
        stitch_tiles(tiles, TileGrid(1024, 512))


@pytest.mark.shared
def test_real_zoom1_tiles_stitch(shared):
    cassette = CASSETTES(shared) / "test_that_first_tile_can_be_saved.yaml"
    tiles = {}
    for it in load_cassette(cassette):
        x = int(it["request"]["uri"].split("x=")[1].split("&")[0])
        tiles[(x, 0)] = decode_tile(it["response"]["body"]["string"])
    pano = stitch_tiles(tiles, TileGrid(1024, 512))
    assert pano.shape == (512, 1024, 3)
    assert np.array_equal(pano[:, 512:], tiles[(1, 0)])


def test_bad_tiles_are_clear_errors():
    with pytest.raises(PanoramaError, match="not a decodable image"):
        decode_tile(b"<html>captcha</html>", name="x1_y0")
    ok, jpg = cv2.imencode(".jpg", np.zeros((512, 512, 3), np.uint8))
    with pytest.raises(PanoramaError, match="not a decodable image"):
        decode_tile(jpg.tobytes()[:100])
    ok, small = cv2.imencode(".jpg", np.zeros((256, 512, 3), np.uint8))
    with pytest.raises(PanoramaError, match="expected a 512x512 tile"):
        decode_tile(small.tobytes())
    with pytest.raises(PanoramaError, match="missing"):
        stitch_tiles({}, TileGrid(512, 256))


def test_read_panorama_checks_aspect(tmp_path):
    path = tmp_path / "square.png"
    cv2.imwrite(str(path), np.full((100, 100, 3), 128, np.uint8))
    with pytest.raises(PanoramaError, match="not equirectangular"):
        read_panorama(path)
    with pytest.raises(PanoramaError, match="not a readable image"):
        read_panorama(tmp_path / "missing.jpg")


def test_rays_and_pixels_are_inverse():
    w, h = 64, 32
    rays = equirect_rays(w, h)
    px, py = rays_to_equirect(rays, w, h)
    assert np.allclose(px, np.arange(w)[None, :], atol=1e-9)
    assert np.allclose(py, np.arange(h)[:, None], atol=1e-9)
    # the centre column looks forward (+y), a quarter to the right looks right (+x)
    assert rays[h // 2, w // 2, 1] > 0.99
    assert rays[h // 2, 3 * w // 4, 0] > 0.99
